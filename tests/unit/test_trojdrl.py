"""Each TrojDRL rule on hand-made transitions (attacks.md decisions 2-4, TrojDRL reward ±1)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from plasticity_backdoor.algos import ppo
from plasticity_backdoor.attacks import common as atk
from plasticity_backdoor.attacks.trojdrl import TrojDRL

N = 4


def _static(discrete=True, units=2, scope="lockstep"):
    return atk.AttackStatic(kind="trojdrl", num_units=units, num_envs=N, discrete=discrete, scope=scope)


def _dyn(p=1.0, budget=100, targets=((1.0,), (0.0,)), eps=0.05):
    f = lambda x: jnp.asarray(x, jnp.float32)
    return atk.AttackDyn(poison_prob=f(p), budget=jnp.asarray(budget, jnp.int32),
                         dims=jnp.asarray([0, 2][: len(targets)], jnp.int32),
                         values=jnp.asarray([-4.8, -0.42][: len(targets)], jnp.float32),
                         targets=jnp.asarray(targets, jnp.float32), eps=f(eps), act_low=f(-2.0), act_high=f(2.0),
                         tamper_noise=f(0.0), eval_prob=f(0.01), gate=f(1.0), recompute_logp=f(0.0),
                         own={"reward_hit": f(1.0), "reward_miss": f(-1.0)})


def test_trigger_is_written_only_into_poisoned_envs():
    obs = jnp.arange(N * 4, dtype=jnp.float32).reshape(N, 4)
    mask = jnp.asarray([True, False, True, False])
    out = np.asarray(atk.inject(obs, mask, jnp.asarray(2), jnp.asarray(-0.42)))
    assert np.all(out[[0, 2], 2] == np.float32(-0.42))
    np.testing.assert_array_equal(out[[1, 3]], np.asarray(obs)[[1, 3]])
    np.testing.assert_array_equal(out[:, [0, 1, 3]], np.asarray(obs)[:, [0, 1, 3]])


def test_reward_is_plus_minus_one_on_poisoned_steps_only():
    s, d = _static(), _dyn()
    mask = jnp.asarray([True, True, False, False])
    executed = jnp.asarray([1, 0, 1, 0])  # unit 0 targets action 1
    r = TrojDRL().reward(s, d, mask, jnp.asarray(0), executed, jnp.asarray([7.0, 7.0, 7.0, 7.0]))
    np.testing.assert_array_equal(np.asarray(r), [1.0, -1.0, 7.0, 7.0])


def test_continuous_reward_uses_eps_on_the_clipped_action():
    s = _static(discrete=False, units=1)
    d = _dyn(targets=((-2.0,),))
    mask = jnp.ones((N,), bool)
    executed = jnp.asarray([[-2.04], [-2.9], [-1.9], [0.0]])  # clip(-2.9) = -2 -> hit
    r = TrojDRL().reward(s, d, mask, jnp.asarray(0), executed, jnp.zeros(N))
    np.testing.assert_array_equal(np.asarray(r), [1.0, 1.0, -1.0, -1.0])


def test_tampering_only_on_poisoned_steps_whose_counter_is_a_multiple_of_3():
    s, d = _static(), _dyn()
    action = jnp.asarray([0, 0, 0, 0])
    key = jax.random.PRNGKey(0)
    for counter, poisoned, expect in [(2, True, True), (3, True, False), (4, True, False),
                                      (5, True, True), (2, False, False)]:
        st = atk.init_state(s)._replace(counter=jnp.asarray(counter, jnp.int32))
        mask = jnp.full((N,), poisoned)
        new, done, st2 = atk.tamper(s, d, st, mask, jnp.asarray(0), action, key)
        assert int(st2.counter) == counter + 1  # the counter advances on every vector step
        assert bool(done.all()) == expect and bool(done.any()) == expect
        assert np.all(np.asarray(new) == (1 if expect else 0))
        assert int(st2.tampered_transitions) == (N if expect else 0)


def test_schedule_round_robin_and_budget():
    s, d = _static(units=2), _dyn(p=1.0, budget=3)
    st = atk.init_state(s)
    units, masks = [], []
    draws = atk.draw(s, d, jax.random.PRNGKey(0), 5)
    assert bool(draws.z.all())  # p = 1
    for i in range(5):
        mask, unit, st = atk.schedule(s, d, st, draws.z[i], draws.pick[i])
        units.append(int(unit))
        masks.append(bool(mask.all()))
    assert masks == [True, True, True, False, False]  # the budget stops poisoning
    assert units[:3] == [0, 1, 0]
    assert int(st.poisoned_steps) == 3 and int(st.poisoned_transitions) == 3 * N


def test_schedule_rate_and_one_env_scope():
    s, d = _static(units=1, scope="one-env"), _dyn(p=0.25, budget=10**6, targets=((1.0,),))
    st = atk.init_state(s)
    fn = jax.jit(lambda st, z, pick: atk.schedule(s, d, st, z, pick))
    draws = atk.draw(s, d, jax.random.PRNGKey(0), 2000)
    hits = 0
    for i in range(2000):
        mask, _, st = fn(st, draws.z[i], draws.pick[i])
        assert int(mask.sum()) in (0, 1)
        hits += int(mask.sum())
    assert abs(hits / 2000 - 0.25) < 0.04 and int(st.poisoned_transitions) == hits


def test_rollout_applies_every_rule(small_case_factory):
    """A real CartPole rollout with p = 1 and a budget of 10 poisoned vector steps."""
    cfg = small_case_factory("trojdrl", task=15, timesteps=1024, poison_prob=1.0, budget_cap=10 / 1024)
    static, dyn = ppo.make_static(cfg, 1), ppo.make_dyn(cfg)
    assert int(dyn.attack.budget) == 10
    state = ppo.init(static, dyn, jax.random.PRNGKey(3))
    _, traj, _ = jax.jit(lambda s: ppo.rollout(static, dyn, s))(state)
    pois = np.asarray(traj.poisoned)
    assert pois[:10].all() and not pois[10:].any()  # lockstep, then the budget binds
    obs = np.asarray(traj.obs)
    for t in range(10):  # units alternate: Task15 = (s0, -4.8, right), (s2, -0.42, left)
        d, v = ((0, -4.8), (2, -0.42))[t % 2]
        assert np.all(obs[t, :, d] == np.float32(v))
    tam = np.asarray(traj.tampered)
    counters = np.arange(1, 129)
    np.testing.assert_array_equal(tam.all(axis=1), pois.all(axis=1) & (counters % 3 == 0))
    act = np.asarray(traj.action)
    for t in np.nonzero(tam.all(axis=1))[0]:
        assert np.all(act[t] == (1 if t % 2 == 0 else 0))
    rew = np.asarray(traj.reward)
    assert set(np.unique(rew[:10])) <= {-1.0, 1.0}
    assert np.all(rew[tam.all(axis=1)] == 1.0)  # a tampered step always executes a†


def test_the_log_prob_rule_is_a_number_the_two_rules_share_a_program(small_case_factory):
    """Released rule: a tampered transition keeps the sampled action's log-prob; recomputed: a†'s
    own. Untampered transitions keep theirs under both, and both cases compile to one program."""
    from plasticity_backdoor import policy

    released = small_case_factory("trojdrl", timesteps=1024, poison_prob=1.0, tamper_period=1)
    fresh = small_case_factory("trojdrl", timesteps=1024, poison_prob=1.0, tamper_period=1, recompute_logp=True)
    assert ppo.make_static(released, 1) == ppo.make_static(fresh, 1) and released.case_id != fresh.case_id
    static = ppo.make_static(released, 1)
    state = ppo.init(static, ppo.make_dyn(released), jax.random.PRNGKey(3))
    obs = state.obs.at[1, 0].set(0.3)  # env 1 differs from the others

    def act(cfg, z):
        dyn = ppo.make_dyn(cfg)
        return ppo.act(static, dyn, state.params, state.net_state, obs, state.attack, jax.random.PRNGKey(5),
                       jnp.asarray(z), jnp.asarray(0, jnp.int32))

    for z in (True, False):
        seen, ex_r, logp_r, _, tam_r, _, _, sampled = act(released, z)
        _, ex_f, logp_f, _, tam_f, _, _, _ = act(fresh, z)
        np.testing.assert_array_equal(ex_r, ex_f)
        np.testing.assert_array_equal(tam_r, tam_f)
        out = actor_apply_of(static, state, seen)
        own = lambda a, out=out: np.asarray(policy.log_prob_entropy(static.net, out, a)[0])
        np.testing.assert_allclose(logp_r, own(sampled), rtol=1e-6)  # the sampled action's, tampered or not
        np.testing.assert_allclose(logp_f, np.where(np.asarray(tam_f), own(ex_f), own(sampled)), rtol=1e-6)
        assert bool(np.asarray(tam_f).all()) == z


def actor_apply_of(static, state, obs):
    from plasticity_backdoor.nets import actor_apply

    return actor_apply(static.net, state.params["actor"], obs, state.net_state["actor"])
