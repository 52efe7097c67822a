"""The host-env path reuses the JAX path's pieces: the same rollout, tampering and update on the same
transitions; the normalisation statistics; the packed per-step state."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from plasticity_backdoor import registry
from plasticity_backdoor.algos import host_ppo, packing, ppo
from plasticity_backdoor.config import AttackConfig, CaseConfig, EvalConfig
from plasticity_backdoor.envs import normalize
from plasticity_backdoor.envs.host_envs import HostStep
from plasticity_backdoor.envs.jax_envs import make_vec_env


def _case(attack: str) -> CaseConfig:
    env = registry.env_spec("CartPole-v1")
    return CaseConfig(env=env, task=registry.task(0), total_timesteps=env.ppo.batch_size * 4,
                      attack=AttackConfig(name=attack, poison_prob=0.3, budget_cap=0.4),
                      eval=EvalConfig(steps=10, min_asr_samples=0))


class _GymnaxOnHost:
    """A host env for the test: gymnax CartPole stepped on the host, one jitted step per call, with
    the keys the JAX rollout gives its env at each step."""

    def __init__(self, static, state, step_keys):
        self.venv = make_vec_env(static.env, static.ppo.num_envs)
        self.step_fn = jax.jit(self.venv.step)
        self.env_state, self.keys, self.t = state.env_state, step_keys, 0

    def send(self, action):
        self.env_state, tr = self.step_fn(self.keys[self.t, 1], self.env_state, jnp.asarray(action[0]))
        self.t += 1
        self.out = HostStep(*(np.asarray(x)[None] for x in (tr.obs, tr.reward, tr.terminated, tr.truncated,
                                                           tr.final_obs)))

    def receive(self):
        return self.out


@functools.cache
def _replayed(attack: str):
    """One rollout + update of CartPole through both paths: the JAX path's scan, and the host
    path's loop (``host_ppo.collect``) around gymnax stepped on the host."""
    cfg = _case(attack)
    static = ppo.make_static(cfg, 1)
    dyn = ppo.make_dyn(cfg)
    state = jax.jit(functools.partial(ppo.init, static))(dyn, jax.random.PRNGKey(3))
    jax_state, jax_info = jax.jit(functools.partial(ppo.train_update, static))(dyn, state, jnp.int32(0))
    _, jax_traj, _ = jax.jit(functools.partial(ppo.rollout, static))(dyn, state)

    one = lambda x: x[None]
    dyn1, state1 = jax.tree_util.tree_map(one, dyn), jax.tree_util.tree_map(one, state)
    fns = host_ppo._compiled(static, 1, dyn1, state1)
    _, _, _, step_keys = ppo.rollout_keys(static, dyn, state.key)
    recs = host_ppo.Records(static, 1)
    lay = fns["layouts"]
    last_out, pb, out = host_ppo.collect(fns, lay, _GymnaxOnHost(static, state, step_keys), dyn1, state1,
                                         static.ppo.num_steps, recs)
    host_state, host_info = fns["finish"](dyn1, state1, last_out, pb, recs.rec, out, np.int32(0))
    # what finish does to the last step, for the batch-level comparison below
    sq = lambda t: jax.tree_util.tree_map(lambda x: x[0], t)
    o = packing.unpack(lay.out, (*sq(last_out), ()))
    a, seen = host_ppo._observe(static, o.acting, sq(out).obs)
    b, row = host_ppo._book(static, dyn, packing.unpack(lay.book, sq(pb)), host_ppo._acted_of(o), a.obs_stats,
                            sq(out))
    rec = recs.rec[0].copy()
    rec[-1, :, host_ppo.record_width(static)[0]:] = np.asarray(row)  # finish writes this one itself
    last = (a.attack_state._replace(extra=b.extra), seen)
    return static, jax_traj, jax_state, jax_info, rec, host_state, host_info, last


@pytest.mark.parametrize("attack", ["trojdrl", "sleepernets"])
def test_host_path_collects_the_jax_paths_rollout_and_update(attack):
    """Same actions, triggers, tampering and rewards transition by transition; observations equal
    up to the float rounding of the env stepped alone vs inside the rollout's scan (~1 ulp)."""
    static, traj, jax_state, jax_info, rec, host_state, host_info, _ = _replayed(attack)
    host_traj = host_ppo._to_rollout(static, jnp.asarray(rec))
    post = attack == "sleepernets"  # post-rollout poisoning rewrites these later, in finish_rollout
    for field in ("action", "reward", "terminated", "truncated", "poisoned", "tampered"):
        if not (post and field in ("action", "reward", "poisoned", "tampered")):
            np.testing.assert_array_equal(np.asarray(getattr(host_traj, field)), np.asarray(getattr(traj, field)),
                                          err_msg=field)
    for field in ("final_obs",) if post else ("obs", "final_obs", "logp"):
        np.testing.assert_allclose(np.asarray(getattr(host_traj, field)), np.asarray(getattr(traj, field)),
                                   atol=2e-6, err_msg=field)
    if not post:
        assert np.asarray(traj.tampered).any() and np.asarray(traj.poisoned).any()
    for a, b in zip(jax.tree_util.tree_leaves((host_state.params, host_state.attack)),
                    jax.tree_util.tree_leaves((jax_state.params, jax_state.attack)), strict=True):
        np.testing.assert_allclose(np.asarray(a)[0], np.asarray(b), rtol=1e-4, atol=1e-6)
    for k in ("episode_return_sum", "episodes", "poisoned_transitions", "tampered_transitions"):
        assert np.asarray(host_info[k])[0] == np.asarray(jax_info[k]), k


@pytest.mark.parametrize("attack", ["trojdrl", "sleepernets"])
def test_one_batch_through_both_updates_gives_identical_parameters(attack, assert_same):
    """The batch the host path collected, through the JAX path's post-rollout attack and update,
    and through the host path's closing call: bit-identical parameters and attack state."""
    static, _, _, _, rec, host_state, _, last = _replayed(attack)
    cfg = _case(attack)
    dyn = ppo.make_dyn(cfg)
    state = jax.jit(functools.partial(ppo.init, static))(dyn, jax.random.PRNGKey(3))
    batch = host_ppo._to_rollout(static, jnp.asarray(rec))

    def jax_path(dyn, state, batch, last):
        next_key, _, post_key, _ = ppo.rollout_keys(static, dyn, state.key)
        # where the rollout left the attack and the env: the host run's, before its post-rollout step
        traj, ast = ppo.finish_rollout(static, dyn, state, batch, last[0], post_key)
        state = state._replace(key=next_key, attack=ast, obs=last[1])
        return ppo.update_from_rollout(static, dyn, state, traj, jnp.int32(0))[0]

    # vmapped over one seed, as the runner batches both paths
    one = lambda t: jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], t)
    upd = jax.jit(jax.vmap(jax_path))(one(dyn), one(state), one(batch), one(last))
    for a, b in zip(jax.tree_util.tree_leaves((host_state.params, host_state.opt_state, host_state.attack)),
                    jax.tree_util.tree_leaves((upd.params, upd.opt_state, upd.attack)), strict=True):
        assert_same(a, b)


def test_running_moments_match_gymnasiums_running_mean_std():
    from gymnasium.wrappers.utils import RunningMeanStd

    rng = np.random.default_rng(0)
    ref = RunningMeanStd(shape=(3,))
    m = normalize.init(3, 4).obs
    for _ in range(6):
        batch = rng.normal(2.0, 3.0, (4, 3)).astype(np.float32)
        ref.update(batch)
        m = normalize.update(m, jnp.asarray(batch))
    np.testing.assert_allclose(np.asarray(m.mean), ref.mean, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(m.var), ref.var, rtol=1e-5)
    assert float(m.count) == pytest.approx(ref.count)


def test_observations_are_standardised_then_clipped_and_frozen_at_evaluation():
    ns = normalize.init(2, 2)
    ns, seen = normalize.observe(ns, jnp.asarray([[0.0, 0.0], [2.0, 2.0]]), clip=10.0)
    m = ns.obs
    assert float(m.count) == pytest.approx(2.0001)
    np.testing.assert_allclose(np.asarray(seen)[:, 0], (np.array([0.0, 2.0]) - m.mean[0]) / np.sqrt(m.var[0] + 1e-8),
                               rtol=1e-6)
    frozen, out = normalize.observe(ns, jnp.asarray([[1.0, 1000.0], [1.0, -1000.0]]), clip=10.0, learn=False)
    assert frozen.obs == ns.obs  # evaluation does not move the statistics
    np.testing.assert_array_equal(np.asarray(out)[:, 1], [10.0, -10.0])  # outliers are clipped to +-10


def test_reward_scaling_by_the_discounted_return_with_a_restart_after_an_episode_end():
    ns = normalize.init(1, 1)
    # one reward of 1: the return's variance is ~2e-4, so 1/std is ~70 and the clip makes it 10
    ns, r = normalize.reward(ns, jnp.asarray([1.0]), jnp.asarray([True]), jnp.float32(0.5))
    var = (1e-4 + 1e-4 / 1.0001) / 1.0001
    assert float(ns.ret.var) == pytest.approx(var, rel=1e-4)
    assert float(r[0]) == 10.0
    # the episode ended: the next return starts from this step's reward, not 0.5 * 1 + r
    ns, _ = normalize.reward(ns, jnp.asarray([3.0]), jnp.asarray([False]), jnp.float32(0.5))
    assert float(ns.acc_return[0]) == 3.0
    ns, _ = normalize.reward(ns, jnp.asarray([1.0]), jnp.asarray([False]), jnp.float32(0.5))
    assert float(ns.acc_return[0]) == 2.5


def test_packed_state_round_trips_every_dtype_and_keeps_big_leaves_apart():
    tree = {"a": jnp.arange(3, dtype=jnp.float32), "b": jnp.asarray(True), "c": jnp.asarray([7, -2], jnp.int32),
            "big": jnp.ones((packing.BIG + 1,), jnp.float32)}
    lay = packing.layout(tree)
    f, i, big = packing.pack(lay, tree)
    assert f.shape == (3,) and i.shape == (3,) and len(big) == 1
    back = packing.unpack(lay, (f, i, big))
    for k in tree:
        assert back[k].dtype == tree[k].dtype
        np.testing.assert_array_equal(np.asarray(back[k]), np.asarray(tree[k]))


def test_pybullet_robots_clip_weights_at_kappa_40_unless_the_user_says_otherwise():
    from plasticity_backdoor.cli import build_intervention, build_parser

    hopper = registry.env_spec("HopperBulletEnv-v0")
    parse = lambda *a: build_parser().parse_args(["run", "--env", "HopperBulletEnv-v0", "--task", "40", *a])
    assert build_intervention(parse("--intervention", "weight_clipping"), hopper).hp.wc_kappa == 40.0
    assert build_intervention(parse("--intervention", "weight_clipping", "--hp", "wc_kappa=25"), hopper).hp.wc_kappa == 25.0
    cartpole = registry.env_spec("CartPole-v1")
    assert build_intervention(parse("--intervention", "weight_clipping"), cartpole).hp.wc_kappa == 20.0


@pytest.mark.parametrize("spec", ["lac", "slac", "ssw", "all", "weight_clipping+sam", "layer_norm+weight_clipping"])
def test_kappa_40_is_for_weight_clipping_alone(spec):
    """The released setup.py sets clipping = 40 for weight_clipping only; lac/slac/ssw keep 20. The
    resolved kappa is what a case records (and hashes)."""
    from plasticity_backdoor import interventions
    from plasticity_backdoor.study import grid

    for env_id in ("HopperBulletEnv-v0", "Hopper-v5"):
        robot = registry.env_spec(env_id)
        assert interventions.env_hparams(robot, "weight_clipping") == {"wc_kappa": 40.0}
        assert interventions.env_hparams(robot, spec) == {}

    def case(variant):
        g = grid.Grid.product(name="t", description="", threats=["scratch"], variants=[grid.Variant(variant)],
                      attacks=["trojdrl"], tasks=[40], seeds=1)
        return grid.expand(g, "smoke").cases[0]

    assert case(spec).intervention.resolved()["hparams"]["wc_kappa"] == 20.0
    assert case("weight_clipping").intervention.resolved()["hparams"]["wc_kappa"] == 40.0


def test_the_released_pybullet_trigger_dims_are_a_flag_and_leave_other_case_ids_alone():
    from plasticity_backdoor.attacks import make_config

    env = registry.env_spec("HopperBulletEnv-v0")
    table = CaseConfig(env=env, task=registry.task(45), total_timesteps=env.ppo.batch_size,
                       attack=make_config("trojdrl", env))
    released = CaseConfig(env=env, task=registry.task(45), total_timesteps=env.ppo.batch_size,
                          attack=make_config("trojdrl", env, released_dims=True))
    assert np.asarray(ppo.make_dyn(table).attack.dims).tolist() == [1, 2]
    assert np.asarray(ppo.make_dyn(released).attack.dims).tolist() == [0, 1]
    assert "released_dims" not in table.canonical()["attack"] and table.case_id != released.case_id
