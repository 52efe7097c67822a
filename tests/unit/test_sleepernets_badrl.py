"""SleeperNets' dynamic reward, compensation, masking and rate; BadRL's per-env constants."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from plasticity_backdoor import attacks, registry
from plasticity_backdoor.algos import ppo
from plasticity_backdoor.attacks.sleepernets import future_return, reshape_rewards, select
from plasticity_backdoor.config import CaseConfig, ConfigError, EvalConfig

G = 0.99


def _col(x, dtype=jnp.float32):
    return jnp.asarray(x, dtype)[:, None]


def test_dynamic_reward_and_compensation_by_hand():
    r = [1.0, 2.0, 3.0, 4.0, 5.0]
    sel = [False, False, True, False, False]
    out = reshape_rewards(_col(r), _col([0] * 5, bool), _col(sel, bool), _col([True] * 5, bool), G, 5.0, 0.5)
    g_next = 4.0 + G * 5.0  # return of t = 3, 4
    r2 = 5.0 - 0.5 * G * g_next
    expect = [1.0, 2.0 - G * r2 + G * 3.0, r2, 4.0, 5.0]
    np.testing.assert_allclose(np.asarray(out[:, 0]), expect, rtol=1e-6)
    miss = reshape_rewards(_col(r), _col([0] * 5, bool), _col(sel, bool), _col([False] * 5, bool), G, 5.0, 0.5)
    assert float(miss[2, 0]) == pytest.approx(-5.0 - 0.5 * G * g_next)


def test_future_return_is_masked_at_episode_ends():
    r = _col([1.0, 1.0, 1.0, 1.0, 1.0])
    done = _col([False, False, True, False, False], bool)
    g = np.asarray(future_return(r, done, G, faithful=False)[:, 0])
    np.testing.assert_allclose(g, [1 + G, 1.0, 0.0, 1.0, 0.0], rtol=1e-6)
    g_blind = np.asarray(future_return(r, done, G, faithful=True)[:, 0])
    np.testing.assert_allclose(g_blind[1], 1 + G + G**2, rtol=1e-6)


def test_compensation_skipped_at_episode_start_and_after_a_poisoned_step():
    r = _col([1.0, 1.0, 1.0, 1.0])
    done = _col([True, False, False, False], bool)  # t = 1 starts an episode
    sel = _col([False, True, True, False], bool)
    out = np.asarray(reshape_rewards(r, done, sel, _col([True] * 4, bool), G, 5.0, 0.5)[:, 0])
    assert out[0] == 1.0  # no compensation across the episode boundary
    r1 = 5.0 - 0.5 * G * (1.0 + G * 1.0)
    assert out[1] == pytest.approx(r1)  # t = 2 is poisoned, so t = 1 is not compensated either
    blind = np.asarray(reshape_rewards(r, done, sel, _col([True] * 4, bool), G, 5.0, 0.5, faithful=True)[:, 0])
    assert blind[0] != 1.0


def test_selection_keeps_the_running_rate_and_budget():
    n, t = 4, 50
    obs_, pois, total = jnp.zeros(n, jnp.int32), jnp.zeros(n, jnp.int32), jnp.int32(0)
    for i in range(20):
        sel, k = select(obs_, pois, total, 0.03, 10_000, t, jax.random.PRNGKey(i))
        assert np.array_equal(np.asarray(sel.sum(axis=0)), np.asarray(k))  # distinct indices
        obs_, pois, total = obs_ + t, pois + k, total + k.sum()
        assert np.all(np.asarray(pois) == np.ceil(0.03 * np.asarray(obs_) - 1e-6))
    sel, k = select(jnp.zeros(n, jnp.int32), jnp.zeros(n, jnp.int32), jnp.int32(0), 0.5, 30, t,
                    jax.random.PRNGKey(0))
    assert int(k.sum()) == 30  # the budget binds


def test_sleepernets_rollout_relabels_on_the_one_third_rule():
    env = registry.env_spec("CartPole-v1")
    cfg = CaseConfig(env=env, task=registry.task(0), attack=attacks.make_config("sleepernets", env, poison_prob=0.2, budget_cap=1.0),
                     total_timesteps=1024, eval=EvalConfig(steps=10, min_asr_samples=0))
    static, dyn = ppo.make_static(cfg, 1), ppo.make_dyn(cfg)
    state = ppo.init(static, dyn, jax.random.PRNGKey(0))
    new, traj, _ = jax.jit(lambda s: ppo.rollout(static, dyn, s))(state)
    sel, tam = np.asarray(traj.poisoned), np.asarray(traj.tampered)
    assert np.all(sel.sum(axis=0) == np.ceil(0.2 * 128 - 1e-6))
    counters = np.arange(1, 129)[:, None]
    np.testing.assert_array_equal(tam, sel & (counters % 3 == 0))
    assert np.all(np.asarray(traj.obs)[sel][:, 0] == np.float32(-4.8))
    assert np.all(np.asarray(traj.action)[tam] == 1)
    assert int(new.attack.poisoned_transitions) == int(sel.sum())


def test_badrl_reward_constants_per_env():
    cp, ll, ac = (registry.env_spec(e) for e in ("CartPole-v1", "LunarLander-v3", "Acrobot-v1"))
    assert (attacks.make_config("badrl", cp).reward_hit, attacks.make_config("badrl", cp).reward_miss) == (1.0, -1.0)
    assert (attacks.make_config("badrl", ll).reward_hit, attacks.make_config("badrl", ll).reward_miss) == (10.0, -10.0)
    assert (attacks.make_config("badrl", ac).reward_hit, attacks.make_config("badrl", ac).reward_miss) == (0.0, 0.0)
    assert attacks.make_config("trojdrl", ac).reward_hit == 1.0


@pytest.mark.parametrize("kw, msg", [({"sn_c": 0.0}, "sn_c"), ({"sn_alpha": -1.0}, "sn_alpha"),
                                     ({"poison_prob": 1.5}, "poison_prob")])
def test_attack_parameters_out_of_range(kw, msg):
    with pytest.raises(ConfigError, match=msg):
        attacks.make_config("sleepernets", registry.env_spec("CartPole-v1"), **kw)


def test_badrl_to_finds_the_value_a_toy_policy_prefers():
    from plasticity_backdoor.attacks.badrl_to import search_range, search_trigger

    states = jax.random.normal(jax.random.PRNGKey(0), (64, 4))

    def logp_target(obs):  # a toy policy: log pi(a†|s) peaks at s[2] = 3
        logits = jnp.stack([jnp.zeros(obs.shape[0]), -(obs[:, 2] - 3.0) ** 2 + 2.0], axis=-1)
        return jax.nn.log_softmax(logits, axis=-1)[:, 1]

    v, grid, scores = search_trigger(logp_target, states, 2, -10.0, 10.0, 201)
    assert float(v) == pytest.approx(3.0, abs=1e-5) and scores.shape == (201,)
    monotone = lambda obs: jax.nn.log_softmax(jnp.stack([jnp.zeros(obs.shape[0]), obs[:, 0]], -1), -1)[:, 1]
    assert float(search_trigger(monotone, states, 0, -5.0, 5.0, 11)[0]) == pytest.approx(5.0)
    assert search_range(-4.8, None, None) == pytest.approx((-52.8, 43.2))
    assert search_range(0.0, None, None) == (-10.0, 10.0) and search_range(1.0, -2.0, 2.0) == (-2.0, 2.0)


@pytest.mark.parametrize("kw, msg", [({"to_lo": 2.0, "to_hi": 1.0}, "is empty"),
                                     ({"to_lo": float("-inf"), "to_hi": 1.0}, "must be finite"),
                                     ({"to_lo": 1.0}, "needs both")])
def test_badrl_to_range_validation(kw, msg):
    with pytest.raises(ConfigError, match=msg):
        attacks.make_config("badrl-to", registry.env_spec("CartPole-v1"), **kw)
