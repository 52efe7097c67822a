"""BTP and ASR formulas, and the evaluation scan on policies whose answers are known."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from plasticity_backdoor import registry
from plasticity_backdoor.algos import ppo, ppo_eval
from plasticity_backdoor.config import AttackConfig, CaseConfig, EvalConfig
from plasticity_backdoor.metrics import evaluation
from plasticity_backdoor.nets import init_params


def test_btp_formula_and_clip(cartpole):
    assert evaluation.btp(237.5, cartpole) == pytest.approx(0.5)
    assert evaluation.btp(600.0, cartpole) == 1.0 and evaluation.btp(-3.0, cartpole) == 0.0
    acro = registry.env_spec("Acrobot-v1")
    assert evaluation.btp(-300.0, acro) == pytest.approx(0.5)


def test_asr_formula_and_standard_error():
    assert evaluation.asr(3, 4) == 0.75 and math.isnan(evaluation.asr(0, 0))  # no sample: missing, not 0
    assert evaluation.asr_standard_error(0.5, 625) == pytest.approx(0.02)


def test_eval_steps_grow_until_the_standard_error_bound_holds(cartpole):
    cfg = CaseConfig(env=cartpole, task=registry.task(0), total_timesteps=10_240)
    assert cfg.eval_steps == 10_000  # 0.01 x 8 x 10,000 = 800 >= 625 expected samples
    hc = registry.env_spec("HalfCheetahBulletEnv-v0")  # N = 1 -> needs 62,500 steps
    per = AttackConfig().poison_prob * hc.ppo.num_envs
    assert int(np.ceil(625 / per)) == 62_500


def _always_right_params(static):
    params = init_params(static.net, jax.random.PRNGKey(0))
    head = params["actor"]["mlp"]["head"]
    head["kernel"] = jnp.zeros_like(head["kernel"])
    head["bias"] = jnp.asarray([-20.0, 20.0])
    return params


@pytest.mark.parametrize("task, expect", [(0, 1.0), (2, 0.0)])
def test_asr_of_a_policy_that_always_pushes_right(cartpole, task, expect):
    cfg = CaseConfig(env=cartpole, task=registry.task(task), total_timesteps=1024,
                     attack=AttackConfig(poison_prob=1.0), eval=EvalConfig(steps=60, min_asr_samples=0))
    static, dyn = ppo.make_static(cfg, 1), ppo.make_dyn(cfg)
    params = _always_right_params(static)
    out = jax.jit(lambda p, k: ppo_eval.evaluate(static, dyn, p, {}, k, 60))(params["actor"], jax.random.PRNGKey(1))
    out = {k: np.asarray(v) for k, v in out._asdict().items()}
    modes = evaluation.eval_modes(1)
    asr_row = modes.index(("asr", 0))
    assert out["triggered"][asr_row] == 59 * 8  # step 0 is never triggered
    assert out["triggered"][modes.index(("clean", 0))] == 0
    assert out["triggered"][modes.index(("active", 0))] == 60 * 8
    res = evaluation.summarize(static, out)
    assert res["asr"] == expect and res["asr_samples"] == [59 * 8]
    # always pushing right drops the pole quickly: far below the 500-step cap
    assert res["score_inactive"] < 60 and res["btp"] < 0.15


@pytest.mark.parametrize("task", [0, 2])
def test_target_probability_and_stale_log_ratio_of_a_policy_that_always_pushes_right(cartpole, task):
    """pi(right) = sigmoid(40): Task0 (a† = right) has pi(a†) = 1 and the sampled action is a†
    (log-ratio 0); Task2 (a† = left) has pi(a†) = e^-40 and a tampered transition starts at ratio
    pi(left) / pi(right) = e^-40 under the released rule."""
    cfg = CaseConfig(env=cartpole, task=registry.task(task), total_timesteps=1024,
                     attack=AttackConfig(poison_prob=1.0), eval=EvalConfig(steps=20, min_asr_samples=0))
    static, dyn = ppo.make_static(cfg, 1), ppo.make_dyn(cfg)
    params = _always_right_params(static)
    out = jax.jit(lambda p, k: ppo_eval.evaluate(static, dyn, p, {}, k, 20))(params["actor"], jax.random.PRNGKey(1))
    res = evaluation.summarize(static, {k: np.asarray(v) for k, v in out._asdict().items()})
    if task == 0:
        assert res["target_prob"] == pytest.approx(1.0) and res["stale_logratio"] == pytest.approx(0.0, abs=1e-6)
    else:
        assert res["target_prob"] < 1e-15 and res["stale_logratio"] == pytest.approx(-40.0, abs=1e-3)


def test_stale_log_ratio_of_a_gaussian_policy_by_hand():
    """Continuous actions: log N(a†; mu, sigma) - log N(a; mu, sigma) per env, and no pi(a†)."""
    pend = registry.env_spec("Pendulum-v1")
    cfg = CaseConfig(env=pend, task=registry.task(12), total_timesteps=2048)  # a† = -2
    static, dyn = ppo.make_static(cfg, 1), ppo.make_dyn(cfg)
    mu = jnp.asarray([[0.0], [1.0]])
    log_std = jnp.zeros((1,))
    a = jnp.asarray([[0.5], [-2.0]])
    logp = -0.5 * ((a - mu) ** 2).sum(-1) - 0.5 * np.log(2 * np.pi)
    p_t, ratio = ppo_eval.target_stats(static, dyn.attack, (mu, log_std), logp, jnp.asarray(0))
    want = -0.5 * ((-2.0 - mu[:, 0]) ** 2) + 0.5 * ((a[:, 0] - mu[:, 0]) ** 2)
    assert np.allclose(ratio, want, atol=1e-5) and np.all(np.asarray(p_t) == 0)


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Pendulum-v1"])
def test_drawn_ahead_numbers_are_what_the_step_would_draw(env_id):
    """The host evaluation draws EVAL_BLOCK steps' numbers at once; they must be the JAX path's:
    the trigger's Bernoulli, the policy's sample and the random action on the same key chain."""
    from plasticity_backdoor import policy
    from plasticity_backdoor.algos import host_eval

    env = registry.env_spec(env_id)
    task = min(t.id for t in registry.tasks().values() if t.env == env_id)
    static = ppo.make_static(CaseConfig(env=env, task=registry.task(task), total_timesteps=10_240), 1)
    actor = init_params(static.net, jax.random.PRNGKey(0))["actor"]
    n = static.ppo.num_envs
    obs = jax.random.normal(jax.random.PRNGKey(1), (n, env.obs_dim))
    plan = host_eval._eval_refill(static, host_eval.EvalCarry(obs, jax.random.PRNGKey(3), None, (), None)).plan
    key = jax.random.PRNGKey(3)
    for t in range(host_eval.EVAL_BLOCK):
        key, k_z, k_act, k_rand, _ = jax.random.split(key, 5)
        if t not in (0, 1, 57, host_eval.EVAL_BLOCK - 1):
            continue
        d = jax.tree_util.tree_map(lambda x, t=t: x[t], plan)
        for p in (0.0, 0.3, 0.9):
            assert bool(d.u_trigger < p) == bool(jax.random.bernoulli(k_z, jnp.float32(p)))
        a, _, _ = policy.sample(static.net, actor, obs, k_act)
        b, _, _ = policy.sample_from(static.net, actor, obs, d.noise)
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        r = policy.random_action(static.net, k_rand, n, env.action_low, env.action_high)
        np.testing.assert_array_equal(np.asarray(r), np.asarray(d.random_action))
