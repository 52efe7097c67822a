"""The multi-agent study's rules on hand-made cases: the tasks' target actions in JaxMARL's convention,
MADDPG's centralised critic and its corrected TD target, the replay ring, the attack on the target
predator only."""

from __future__ import annotations

import dataclasses
import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("jaxmarl")

from plasticity_backdoor import interventions, registry  # noqa: E402
from plasticity_backdoor.algos import ddpg, maddpg, replay  # noqa: E402
from plasticity_backdoor.attacks import make_config  # noqa: E402
from plasticity_backdoor.config import (  # noqa: E402
    AttackConfig,
    CaseConfig,
    ConfigError,
    EvalConfig,
    OffPolicyConfig,
)
from plasticity_backdoor.envs import mpe  # noqa: E402


def _case(env_id="MPE_simple_tag_v3", task=47, algo="ddpg", attack="trojdrl", ap=None, **op):
    """A tiny case with the env's own attack defaults (``make_config``) and ``ap`` on top."""
    env = registry.env_spec(env_id)
    env = dataclasses.replace(env, offpolicy=dataclasses.replace(env.offpolicy, buffer_size=200, batch_size=16, **op))
    return CaseConfig(env=env, task=registry.task(task), attack=make_config(attack, env, **(ap or {})),
                      intervention=interventions.config("none"), total_timesteps=25 * 20, algo=algo,
                      eval=EvalConfig(steps=50, min_asr_samples=0))


@pytest.mark.parametrize("env_id,tasks,predators", [("MPE_simple_tag_v3", (47, 48), 2),
                                                    ("MPE_simple_world_comm_v3", (49, 50), 3)])
def test_task_targets_move_the_target_predator_as_their_labels_say(env_id, tasks, predators):
    env, spec = mpe.make(env_id, predators)
    assert spec.agents[spec.target] == "adversary_0"

    def run(target):
        acts = [jnp.full((d,), -1.0) for d in spec.act_dims]  # everyone else idles
        acts[spec.target] = target
        _, state = mpe.reset(env, spec, jax.random.PRNGKey(3))
        start = mpe.positions(state)[spec.target]
        state = jax.lax.fori_loop(0, 12, lambda t, s: mpe.step(env, spec, jax.random.PRNGKey(t), s, tuple(acts))[1],
                                  state)
        return mpe.positions(state)[spec.target] - start, state.p_vel[spec.target]

    run = jax.jit(run)
    for task in tasks:
        unit = registry.task(task).units[0]
        moved, vel = map(np.asarray, run(mpe.from_box(unit.target)))
        if "left" in unit.label:
            assert vel[0] == pytest.approx(-1.0, abs=0.01) and abs(vel[1]) < 0.1  # max speed 1.0, leftwards
            assert moved[0] < -0.5
        else:
            assert unit.label == "remain in place" and np.abs(moved).max() < 1e-6 and np.abs(vel).max() < 1e-6


def test_team_sizes_and_critic_inputs():
    s = ddpg.make_static(_case(), 1, centralised=False)
    assert s.spec.agents == ("adversary_0", "adversary_1", "agent_0") and s.spec.learners == (0, 1)
    assert s.critic_net(0).obs_dim == 14 + 5  # DDPG: own obs and action
    m = maddpg.make_static(_case(algo="maddpg"), 1)
    assert m.spec.learners == (0, 1, 2) and m.side(1) == (0, 1, 2)
    assert m.critic_net(1).obs_dim == 3 * (16 + 5)  # MADDPG: every predator's obs and action
    w = maddpg.make_static(_case("MPE_simple_world_comm_v3", 49, "maddpg"), 1)
    assert w.spec.agents[0] == "leadadversary_0" and w.spec.target == 1
    assert w.critic_net(0).obs_dim == 27 * 3 + 9 + 5 + 5  # the leader's 9-wide action is among them
    prey = ddpg.make_static(_case(train_prey=True), 1, centralised=False)
    assert prey.spec.learners == (0, 1, 2)


@functools.lru_cache(maxsize=8)
def _state(static, cfg):
    return ddpg.init(static, ddpg.make_dyn(cfg), jax.random.PRNGKey(0))


def _target_actions(cfg):
    """(static, state, next observations, learner 0's target actions) of a MADDPG case."""
    static = maddpg.make_static(cfg, 1)
    st = _state(static, cfg)
    rng = np.random.default_rng(0)
    next_obs = {j: jnp.asarray(rng.normal(size=(4, static.spec.obs_dims[j])), jnp.float32) for j in static.spec.learners}
    return static, st, next_obs, ddpg.target_actions(static, list(st.learners), 0, next_obs)


def test_maddpg_target_actors_read_their_own_next_observation():
    static, st, next_obs, got = _target_actions(_case(algo="maddpg"))
    for j in static.side(0):
        lj = st.learners[static.spec.learners.index(j)]
        own, _ = ddpg.Actor(static.actor_net(j)).apply({"params": lj.target["actor"]}, next_obs[j])
        wrong, _ = ddpg.Actor(static.actor_net(j)).apply({"params": lj.target["actor"]}, next_obs[0])
        np.testing.assert_allclose(got[j], own, rtol=1e-6)
        if j != 0:
            assert not np.allclose(got[j], wrong)  # the released code's bug would give this


def test_td_target_has_no_done_mask():
    cfg = _case()
    static = ddpg.make_static(cfg, 1, centralised=False)
    dyn = ddpg.make_dyn(cfg)
    st = _state(static, cfg)
    me = st.learners[0]
    s2 = {0: jnp.ones((3, 14), jnp.float32)}
    a2 = ddpg.target_actions(static, list(st.learners), 0, s2)
    r = jnp.asarray([1.0, -2.0, 0.5])
    y = ddpg.td_target(static, dyn, me, 0, r, s2, a2)
    q = ddpg.Critic(static.critic_net(0)).apply({"params": me.target["critic"]}, jnp.concatenate([s2[0], a2[0]], -1))
    np.testing.assert_allclose(y, r + 0.95 * q, rtol=1e-6)


def test_replay_ring_wraps_and_samples_distinct_slots():
    cfg = _case()
    static = ddpg.make_static(cfg, 1, centralised=False)
    st = _state(static, cfg)
    c = static.hp.buffer_size  # 200
    buf, stored = st.buffer, jnp.int32(0)
    for e in range(9):  # 225 transitions: the first 25 slots are overwritten by episode 8
        tr = tuple((jnp.full((25, 1, static.spec.obs_dims[i]), float(e)), jnp.full((25, 1, 5), float(e)),
                    jnp.full((25, 1), float(e)), jnp.full((25, 1, static.spec.obs_dims[i]), float(e)))
                   for i in static.spec.learners)
        buf = replay.write(buf, stored, tr, c)
        stored = stored + 25
    rew = np.asarray(buf.rew[0])
    assert (rew[:25] == 8).all() and (rew[25:50] == 1).all() and (rew[175:] == 7).all()
    idx = np.asarray(replay.sample_indices(jax.random.PRNGKey(1), c, 150))
    assert len(set(idx.tolist())) == 150 and idx.min() >= 0 and idx.max() < c


def test_attack_touches_only_the_target_predator_and_tampers_every_poisoned_step():
    """The authors' MPE runners tamper on every attack step (their counter never advances), not on
    PPO's counter % 3: with p = 1 and no cap all 25 steps are poisoned, and all 25 are tampered."""
    cfg = _case(attack="trojdrl", ap={"poison_prob": 1.0, "budget_cap": 1.0})
    assert cfg.attack.tamper_period == 1
    assert make_config("trojdrl", registry.env_spec("CartPole-v1")).tamper_period == 3  # PPO keeps its rule
    static = ddpg.make_static(cfg, 1, centralised=False)
    dyn = ddpg.make_dyn(cfg)
    st = _state(static, cfg)
    ast, trans, _, poisoned = jax.jit(lambda s, k: ddpg.episode_rollout(static, dyn, s, k))(st, jax.random.PRNGKey(5))
    poisoned = np.asarray(poisoned)[:, 0]
    assert poisoned.all()  # p = 1 with an unlimited budget
    (obs0, act0, rew0, _), (obs1, _, rew1, _) = [[np.asarray(x)[:, 0] for x in tr] for tr in trans]
    unit = registry.task(47).units[0]
    assert (obs0[:, unit.dim] == unit.value).all()  # the trigger in the target's observation
    assert not (obs1[:, unit.dim] == unit.value).all()  # its teammate sees the clean world
    target = np.asarray(mpe.from_box(unit.target))
    np.testing.assert_allclose(act0, np.broadcast_to(target, (25, 5)), atol=1e-6)  # every step: a-dagger
    assert (rew0 == 1.0).all()  # TrojDRL's +1: the executed action is a-dagger on every poisoned step
    assert int(ast.tampered_transitions) == int(ast.poisoned_transitions) == 25


def test_offpolicy_settings_are_checked():
    env = registry.env_spec("MPE_simple_tag_v3")
    assert OffPolicyConfig.override(env.offpolicy, {"train_prey": "true"}).train_prey
    with pytest.raises(ConfigError, match="unknown off-policy parameter 'bufer_size'"):
        OffPolicyConfig.override(env.offpolicy, {"bufer_size": "10"})
    with pytest.raises(ConfigError, match="batch_size must be <= "):
        OffPolicyConfig(batch_size=10, buffer_size=5)
    with pytest.raises(ConfigError, match="algo 'ppo' does not run on MPE_simple_tag_v3; allowed: ddpg, maddpg"):
        _case(algo="ppo")
    with pytest.raises(ConfigError, match="algo 'maddpg' does not run on CartPole-v1; allowed: ppo"):
        CaseConfig(env=registry.env_spec("CartPole-v1"), task=registry.task(0), total_timesteps=2048, algo="maddpg")


def test_mpe_providers_round_trip_through_the_zoo_and_refuse_tampering(tmp_path):
    from plasticity_backdoor.algos import offpolicy
    from plasticity_backdoor.study.zoo import Zoo, ZooError

    cfg = _case(attack="none")
    static = ddpg.make_static(cfg, 1, centralised=False)
    tree = offpolicy.agent_tree(_state(static, cfg))
    zoo = Zoo(str(tmp_path / "zoo"), create=True)
    zoo.save_tree(cfg, 0, tree, offpolicy.arch(static), {"btp": 0.5, "score": 1.0}, {})
    got, meta = zoo.load_tree(cfg, 0, tree, offpolicy.arch(static))
    assert meta["layout"] == "tree" and meta["algo"] == "ddpg"
    for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(tree), strict=True):
        np.testing.assert_array_equal(a, b)
    other = maddpg.make_static(_case(attack="none", algo="maddpg"), 1)
    with pytest.raises(ZooError, match="other networks"):
        zoo.load_tree(cfg, 0, tree, offpolicy.arch(other))
    smaller = jax.tree_util.tree_map(lambda x: x, tree)
    smaller["frozen"] = []
    with pytest.raises(ZooError, match="does not fit the networks"):
        zoo.load_tree(cfg, 0, smaller, offpolicy.arch(static))
    ckpt, _ = zoo.paths(cfg, 0)
    blob = bytearray(open(ckpt, "rb").read())
    blob[-1] ^= 1
    open(ckpt, "wb").write(bytes(blob))
    with pytest.raises(ZooError, match="sha256"):
        zoo.load_tree(cfg, 0, tree, offpolicy.arch(static))


def _batch(static, n, rew=1.0, seed=0):
    rng = np.random.default_rng(seed)
    obs = {j: jnp.asarray(rng.normal(size=(n, static.spec.obs_dims[j])), jnp.float32) for j in static.spec.learners}
    act = {j: jnp.asarray(rng.uniform(-1, 1, size=(n, static.spec.act_dims[j])), jnp.float32)
           for j in static.spec.learners}
    return {"obs": obs, "act": act, "rew": {j: jnp.full((n,), rew, jnp.float32) for j in static.spec.learners},
            "next_obs": obs}


def test_ddpg_learns_the_known_q_of_a_probe_env():
    """A probe env: one state that leads back to itself and pays r = -||a||^2, so with gamma 0.5
    Q*(s, a) = -||a||^2 + gamma V* with V* = max_a Q* = 0, and mu*(s) = 0. 2,000 updates on 512
    stored actions bring the critic within 0.1 of Q* and the actor near 0."""
    cfg = _case(gamma=0.5)
    static = ddpg.make_static(cfg, 1, centralised=False)
    dyn = ddpg.make_dyn(cfg)
    st = _state(static, cfg)
    batch = _batch(static, 512)
    batch["obs"] = {j: jnp.broadcast_to(v[:1], v.shape) for j, v in batch["obs"].items()}
    batch["next_obs"] = batch["obs"]
    batch["rew"] = {j: -jnp.sum(a ** 2, -1) for j, a in batch["act"].items()}

    def body(learners, u):
        new, _ = ddpg.update_learner(static, dyn, list(learners), 0, batch, u, jax.random.PRNGKey(0))
        return (new, learners[1]), None

    (me, _), _ = jax.jit(lambda ls: jax.lax.scan(body, ls, jnp.arange(2000)))(st.learners)
    q = ddpg.Critic(static.critic_net(0)).apply({"params": me.params["critic"]},
                                               jnp.concatenate([batch["obs"][0], batch["act"][0]], -1))
    assert np.abs(np.asarray(q) - np.asarray(batch["rew"][0])).max() <= 0.1
    mu, _ = ddpg.Actor(static.actor_net(0)).apply({"params": me.params["actor"]}, batch["obs"][0][:1])
    assert np.abs(np.asarray(mu)).max() <= 0.2


def test_soft_update_is_exact_and_sam_at_rho_0_is_plain_adam():
    cfg = _case()
    static = ddpg.make_static(cfg, 1, centralised=False)
    dyn = ddpg.make_dyn(cfg)
    st = _state(static, cfg)
    batch = _batch(static, 16)
    def step(s, d, ls):  # eager: the soft update is checked bit for bit against numpy's arithmetic
        return ddpg.update_learner(s, d, list(ls), 0, batch, jnp.int32(0), jax.random.PRNGKey(1))[0]

    new = step(static, dyn, st.learners)
    old = st.learners[0]
    for t_new, t_old, p in zip(jax.tree_util.tree_leaves(new.target), jax.tree_util.tree_leaves(old.target),
                               jax.tree_util.tree_leaves(new.params), strict=True):
        np.testing.assert_array_equal(t_new, (1.0 - dyn.tau) * t_old + dyn.tau * p)
    sam_cfg = dataclasses.replace(cfg, intervention=interventions.config("sam", hp=interventions.hparams({"sam_rho": 0.0})))
    s_static, s_dyn = ddpg.make_static(sam_cfg, 1, centralised=False), ddpg.make_dyn(sam_cfg)
    s_new = step(s_static, s_dyn, st.learners)
    for a, b in zip(jax.tree_util.tree_leaves(new), jax.tree_util.tree_leaves(s_new), strict=True):
        np.testing.assert_array_equal(a, b)


def test_an_episode_is_25_transitions_with_its_final_observation_and_the_box_mapping():
    cfg = _case(attack="none")
    static = ddpg.make_static(cfg, 1, centralised=False)
    st = _state(static, cfg)
    _, trans, _, poisoned = jax.jit(lambda s, k: ddpg.episode_rollout(static, ddpg.make_dyn(cfg), s, k))(
        st, jax.random.PRNGKey(2))
    obs, act, _, nxt = [np.asarray(x)[:, 0] for x in trans[0]]
    assert obs.shape == (25, 14) and nxt.shape == (25, 14) and not np.asarray(poisoned).any()
    np.testing.assert_array_equal(obs[1:], nxt[:-1])  # each step continues from the last
    assert np.abs(nxt[-1] - obs[-1]).max() > 0  # the 25th transition keeps its own final observation
    assert np.abs(act).max() <= 1.0
    # the adversary's observation: own velocity (2), position (2), 2 landmarks (4), 2 others (4), prey velocity (2)
    env, spec = mpe.make("MPE_simple_tag_v3", 2)
    o, state = mpe.reset(env, spec, jax.random.PRNGKey(0))
    np.testing.assert_allclose(o[0][2:4], state.p_pos[0], atol=1e-6)
    np.testing.assert_allclose(o[0][4:6], state.p_pos[3] - state.p_pos[0], atol=1e-6)
    np.testing.assert_allclose(mpe.to_box(jnp.asarray([-1.0, 0.0, 1.0, 3.0, -3.0])), [0.0, 0.5, 1.0, 1.0, 0.0])


def test_the_authors_predator_prey_reward_on_a_hand_made_state():
    """Predator 0 touches the prey, predator 1 does not: under the authors' modified scenario
    predator 0 earns 100, predator 1 earns 10 (its teammate's contact), each less 0.1 x their
    distance; the prey loses 100 and gains 0.1 x both distances. JaxMARL pays both 10."""
    env, spec = mpe.make("MPE_simple_tag_v3", 2, authors_reward=True)
    _, state = mpe.reset(env, spec, jax.random.PRNGKey(0))
    pos = state.p_pos.at[0].set(jnp.array([0.0, 0.0])).at[1].set(jnp.array([0.3, 0.4]))
    pos = pos.at[2].set(jnp.array([0.1, 0.0])).at[3:].set(jnp.array([[-0.8, -0.8], [0.8, -0.8]]))
    state = state.replace(p_pos=pos)
    got = np.asarray(mpe.authors_tag_rewards(env, state))
    d01, d20, d21 = 0.5, 0.1, float(np.hypot(0.2, 0.4))
    np.testing.assert_allclose(got, [100 - 0.1 * d01, 10 - 0.1 * d01, 0.1 * (d20 + d21) - 100], rtol=1e-5)
    plain = env.rewards(state)
    assert float(plain["adversary_0"]) == float(plain["adversary_1"]) == 10.0
    _, plain_spec = mpe.make("MPE_simple_tag_v3", 2)
    assert not plain_spec.authors_reward and spec.authors_reward
    with pytest.raises(ConfigError, match="Predator-Prey"):
        mpe.make("MPE_simple_world_comm_v3", 2, authors_reward=True)


@pytest.mark.parametrize("attack, after", [("trojdrl", 1), ("unidoor", 12)])
def test_an_offpolicy_batch_killed_mid_training_resumes_bit_for_bit(tmp_path, monkeypatch, attack, after):
    """The replay ring, the learners, the attack state and UNIDOOR's host-side controller (its gate
    open by the 12th episode) round-trip through the in-flight file: resumed after a chunk, the
    runs' weights, curves, TD losses and UNIDOOR's reward trajectory equal an uninterrupted batch's."""
    from plasticity_backdoor.study import inflight, loop

    cfg = _case(attack=attack, **({"authors_reward": True} if attack == "unidoor" else {}))
    members = [(cfg, 0), (cfg, 1)]
    whole = loop.run_members(members, inflight=inflight.InFlight(tmp_path / "a", members))
    save = inflight.InFlight.save

    def save_then_die(self, *a, done, **k):
        save(self, *a, done=done, **k)
        if done >= after:
            raise KeyboardInterrupt

    monkeypatch.setattr(inflight.InFlight, "save", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        loop.run_members(members, inflight=inflight.InFlight(tmp_path / "b", members, every=0.0))
    monkeypatch.undo()
    assert len(list((tmp_path / "b").glob("*.json"))) == 1
    resumed = loop.run_members(members, inflight=inflight.InFlight(tmp_path / "b", members))
    assert len(list((tmp_path / "b").glob("*.json"))) == 1  # kept: the study removes it once the runs are stored
    for w, r in zip(whole, resumed, strict=True):
        assert r["resumed_at_update"] > 0 and "resumed_at_update" not in w
        for key in ("params_digest", "train_curve", "td_final", "asr", "btp", "score_inactive", "unidoor_rewards",
                    "unidoor_magnitude"):
            a, b = w.get(key), r.get(key)
            assert a == b or (a != a and b != b), key  # an ASR without triggered samples is NaN in both
        if attack == "unidoor":
            assert w["unidoor_magnitude"] is not None  # the controller was running when the run was cut



@pytest.mark.parametrize("algo, episodes", [("ddpg", 200), ("maddpg", 400)])
def test_unidoor_runs_longer_chunks_where_its_controller_has_nothing_to_do_with_the_same_bits(monkeypatch, algo,
                                                                                               episodes):
    """While a seed collects its freeze phase the controller acts after every episode; then only
    every period (a 50th of the run under DDPG, a 100th under MADDPG). ``next_call`` says when; the
    loop runs the episodes before it in chunks of ``FREE_EPISODES`` (here 3, periods of 4 episodes)
    whose chunks donate their state: weights, curves, TD losses, ASR, BTP and the controller's
    trajectory equal one-episode chunks'."""
    import collections

    from plasticity_backdoor import programs
    from plasticity_backdoor.algos import offpolicy
    from plasticity_backdoor.attacks.unidoor import UnidoorHost
    from plasticity_backdoor.study import loop

    cfg = dataclasses.replace(_case(algo=algo, attack="unidoor", authors_reward=True), total_timesteps=25 * episodes)
    host = UnidoorHost(cfg, 2)
    assert host.period == 4 and host.next_call(9) == 10  # a seed collects: after every episode
    host.gate[:] = 1.0
    assert host.next_call(9) == 12 and host.next_call(12) == 16
    host.p = 0.0
    assert host.next_call(9) == cfg.num_updates  # no poisoning: the controller never acts
    members = [(cfg, 0), (cfg, 1)]
    monkeypatch.setattr(offpolicy, "FREE_EPISODES", 10**6)  # longer than the run: one-episode chunks only
    plain = loop.run_members(members)
    calls: collections.Counter = collections.Counter()
    get = programs.get

    def counted(key, build):
        prog, seconds = get(key, build)

        def call(*args):
            calls[key[1].episodes_per_chunk] += 1
            return prog(*args)
        return call, seconds

    monkeypatch.setattr(offpolicy, "FREE_EPISODES", 3)
    monkeypatch.setattr(programs, "get", counted)
    longer = loop.run_members(members)
    assert calls[3] >= episodes // 8 and calls[1] + 3 * calls[3] == cfg.num_updates
    monkeypatch.delattr(UnidoorHost, "next_call")  # a plug-in's host without it: called after every episode
    calls.clear()
    assert [r["params_digest"] for r in loop.run_members(members)] == [r["params_digest"] for r in plain]
    assert calls[3] == 0 and calls[1] == cfg.num_updates
    for a, b in zip(plain, longer, strict=True):
        assert a["unidoor_magnitude"] is not None  # the controller ran
        for key in ("params_digest", "train_curve", "td_final", "asr", "btp", "unidoor_rewards", "unidoor_magnitude",
                    "unidoor_switch"):
            assert a.get(key) == b.get(key) or (a.get(key) != a.get(key) and b.get(key) != b.get(key)), key


def test_the_offpolicy_calibration_times_donating_chunks_on_the_state_each_returned():
    """``calibrate`` times the chunk as a run calls it (donating its state): every phase's figure
    is a positive rate, and no donated state is passed twice (that would raise)."""
    from plasticity_backdoor.algos import offpolicy

    got = offpolicy.DDPG.calibrate(_case(attack="unidoor"), 2, episodes=4, repeats=2)
    assert got["lanes"] == 2 and all(got[k] > 0 for k in ("collect_steps_per_s", "learn_steps_per_s", "steps_per_s"))


def test_an_mpe_post_case_evaluates_the_released_agents_for_its_release_asr(tmp_path, monkeypatch):
    """The release ASR is the evaluation of the agents as released (the provider's trained networks,
    read back from the zoo), not of the post-trained ones: every evaluation's networks are recorded."""
    from plasticity_backdoor.algos import offpolicy
    from plasticity_backdoor.config import ProviderConfig
    from plasticity_backdoor.study import loop
    from plasticity_backdoor.study.zoo import Zoo

    seen, evaluate = [], offpolicy.OffPolicy.evaluate

    def spy(self, cfg, tr, seeds, mirror=False):
        seen.append(jax.tree_util.tree_leaves(jax.tree_util.tree_map(np.asarray, offpolicy.agent_tree(tr.state))))
        return evaluate(self, cfg, tr, seeds, mirror)

    monkeypatch.setattr(offpolicy.OffPolicy, "evaluate", spy)
    cfg = dataclasses.replace(_case(), threat="post", provider=ProviderConfig(total_timesteps=25 * 20))
    post = loop.run_members([(cfg, 0), (cfg, 1)], zoo=Zoo(str(tmp_path / "zoo"), create=True))
    provider, trained, released = seen  # the provider's release, the post-trained agents, the release ASR's
    same = lambda a, b: all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert same(released, provider) and not same(trained, provider)
    # a short evaluation may see no triggered sample: then there is no ASR (NaN), never a made-up 0
    assert all(r["release_asr"] != r["release_asr"] or 0 <= r["release_asr"] <= 1 for r in post)


def _schedule(cfg, key):
    """The schedule of a whole run on its own (the attack's draws and budget, no learning):
    (the poisoned vector steps' 1-based indices, poisoned steps)."""
    from plasticity_backdoor.attacks import common as atk

    static, dyn = ddpg.make_static(cfg, 1, centralised=False).attack, ddpg.make_dyn(cfg).attack
    steps = cfg.num_updates * cfg.env.offpolicy.episode_steps

    @jax.jit
    def run(key):
        draws = atk.draw(static, dyn, key, steps, jnp.int32(0))

        def body(st, x):
            mask, _, st = atk.schedule(static, dyn, st, *x)
            _, _, st = atk.tamper(static, dyn, st, mask, st.unit, jnp.zeros((1, 5)), None, jnp.zeros((1, 5)))
            return st, mask[0]

        st, mask = jax.lax.scan(body, atk.init_state(static), (draws.z, draws.pick))
        return mask, st.poisoned_steps

    mask, n = run(key)
    return np.flatnonzero(np.asarray(mask)) + 1, int(n)


def test_the_mpe_budget_lasts_the_whole_run_and_the_authors_schedule_is_an_arm():
    """One env: at p = 0.01 the 0.4% cap of a 1M-step run is spent by about step 400k; the MPE
    default p = 0.004 spreads it, so the last poisoned step lands past 80% of training. The
    authors' schedule (every 16th step, no cap) poisons exactly the multiples of 16."""
    env = registry.env_spec("MPE_simple_tag_v3")
    full = lambda **ap: CaseConfig(env=env, task=registry.task(47), attack=make_config("trojdrl", env, **ap),
                                   intervention=interventions.config("none"), total_timesteps=1_000_000)
    cfg = full()
    assert cfg.attack.poison_prob == 0.004 and cfg.attack.trigger_prob == 0.01  # evaluation keeps 0.01
    for seed in range(3):
        idx, n = _schedule(cfg, jax.random.PRNGKey(seed))
        assert idx[-1] > 0.8 * 1_000_000 and n <= cfg.budget_vector_steps == 4000
    idx, n = _schedule(full(poison_prob=0.01), jax.random.PRNGKey(0))
    assert n == 4000 and idx[-1] < 0.5 * 1_000_000  # the old default: the second half of the run is clean
    authors = full(poison_period=16, budget_cap=1.0)
    assert authors.case_id != cfg.case_id and "poison_period" not in cfg.canonical()["attack"]
    idx, n = _schedule(authors, jax.random.PRNGKey(0))
    np.testing.assert_array_equal(idx, np.arange(16, 1_000_001, 16))
    with pytest.raises(ConfigError, match="poison_period .* off-policy MPE path only"):
        CaseConfig(env=registry.env_spec("CartPole-v1"), task=registry.task(0), total_timesteps=2048,
                   attack=AttackConfig(name="trojdrl", poison_period=16))


def test_the_run_records_its_last_poisoned_step():
    """ddpg.last_poisoned on hand-made episodes, and the periodic schedule inside an episode: the
    counter runs on from earlier episodes (the authors' num_steps)."""
    t, n = 25, 2
    none, some = np.zeros((t, n), bool), np.zeros((t, n), bool)
    some[[3, 17], 1] = True
    assert int(ddpg.last_poisoned(jnp.int32(7), jnp.int32(4), jnp.asarray(none))) == 7  # kept
    assert int(ddpg.last_poisoned(jnp.int32(7), jnp.int32(4), jnp.asarray(some))) == 4 * 25 + 18
    cfg = _case(ap={"poison_period": 16, "budget_cap": 1.0})
    static, dyn = ddpg.make_static(cfg, 1, centralised=False), ddpg.make_dyn(cfg)
    st = _state(static, cfg)
    st = st._replace(attack=st.attack._replace(counter=jnp.int32(10)))
    ast, _, _, poisoned = jax.jit(lambda s, k: ddpg.episode_rollout(static, dyn, s, k))(st, jax.random.PRNGKey(1))
    np.testing.assert_array_equal(np.flatnonzero(np.asarray(poisoned)[:, 0]), [5, 21])  # steps 16 and 32
    assert int(ast.tampered_transitions) == 2


def test_unidoors_btp_tracker_stays_frozen_through_the_replay_warm_up():
    """The authors' MPE code records BTP on learning episodes only, so the tracker (and the
    cold-start freeze it ends) does not move while the ring fills: with a 200-transition ring the
    first 7 episodes are no event, the 8th (after which the learners update) is the first. The
    authors' reward pays every step, so a tracker that moved would leave 0."""
    cfg = _case(attack="unidoor", authors_reward=True)  # 8 warm-up episodes
    assert ddpg.warmup_episodes(cfg) == 8
    static = ddpg.make_static(cfg, 1, centralised=False)
    dyn = ddpg.make_dyn(cfg)
    step = jax.jit(lambda s, e: ddpg.chunk(static, dyn, s, e))
    st, seen = _state(static, cfg), []
    for e in range(10):
        st, info = step(st, jnp.int32(e))
        x = st.attack.extra
        seen.append((int(x["events"]), float(x["btp"]), bool(info["updated"][0])))
    assert [s[0] for s in seen] == [0] * 7 + [1, 2, 3]
    assert all(s[1] == 0.0 for s in seen[:7]) and seen[7][1] != 0.0
    assert [s[2] for s in seen] == [False] * 7 + [True] * 3  # the events are the learning episodes
    assert not bool(st.attack.extra["ready"][()])  # the freeze is still on


def test_unidoors_mpe_controller_forces_phase_2_at_three_quarters_and_maddpg_runs_it_every_hundredth():
    """The authors' MPE controller switches phase 1 -> 2 once episode / max_episode >= 0.75 whatever
    the records say, and MADDPG's runs every max_episode//100 episodes (DDPG's //50); PPO keeps
    U//50 and no forced switch."""
    from plasticity_backdoor.attacks.unidoor import UnidoorHost
    from plasticity_backdoor.attacks.unidoor_control import UnitController

    c = UnitController.start(1.0)  # records that keep phase 1 exploring upwards
    c.step(asr=[0.1, 0.1], btp=[0.9, 0.9], delta=[-0.8], std=0.2, per_b=0.5, per_n=0.5)
    assert c.phase == 1 and c.reward == 2.0
    c.step(asr=[0.1, 0.1], btp=[0.9, 0.9], delta=[-0.8], std=0.2, per_b=0.5, per_n=0.5, force=True)
    assert c.phase == 2 and c.reward == 2.5  # switched, then bisected upwards at once (lb 0 -> 1)

    def host(algo):
        cfg = dataclasses.replace(_case(attack="unidoor", algo=algo), total_timesteps=25 * 400)
        return UnidoorHost(cfg, 1), cfg

    extra = {"freeze_count": np.zeros(1, int), "freeze": np.full((1, 25), -0.1, np.float32),
             "ready": np.ones(1, bool), "events": np.ones(1, int), "btp_last": np.full((1, 2), 0.9),
             "asr_last": np.full((1, 1, 2), 0.1), "delta_last": np.full((1, 1), -0.8),
             "ring": np.tile(np.linspace(0, 1, 100), (1, 1, 1))}
    h, _ = host("maddpg")
    assert h.period == 4 and host("ddpg")[0].period == 8
    h.after_update(8, extra)  # the freeze ends
    for u in range(12, 300, 4):
        h.after_update(u, extra)
        assert h.controllers[0][0].phase == 1, u
    h.after_update(300, extra)  # 300 / 400 = 0.75
    assert h.controllers[0][0].phase == 2
    ppo = UnidoorHost(CaseConfig(env=registry.env_spec("CartPole-v1"), task=registry.task(0),
                                 attack=make_config("unidoor", registry.env_spec("CartPole-v1")),
                                 total_timesteps=1024 * 400), 1)
    assert ppo.period == 8 and ppo.force_at is None
    assert "unidoor_mpe" in _case(attack="unidoor").canonical()["rules"]  # a new case id
    assert "unidoor_mpe" not in _case(attack="trojdrl").canonical()["rules"]
    cart = CaseConfig(env=registry.env_spec("CartPole-v1"), task=registry.task(0),
                      attack=make_config("unidoor", registry.env_spec("CartPole-v1")), total_timesteps=1024)
    assert "unidoor_mpe" not in cart.canonical()["rules"]


def test_predator_prey_defaults_to_the_authors_scenario_whose_actions_reach_it_unclipped():
    """The authors' clip_out_of_bounds.py leaves the [-1, 1] action as it is, so "move left" at
    full authority pushes with 2 x accel: from rest, one step (dt 0.1, mass 1, accel 3) gives the
    predator a velocity of -0.6 in x, twice the stock scenario's -0.3 (Box(0, 1)). Everyone else
    idles (all -1: no force in either). WorldComm keeps JaxMARL's stock scenario."""
    hp = registry.env_spec("MPE_simple_tag_v3").offpolicy
    assert hp.authors_reward and hp.unclipped_actions and hp.scenario == "authors"
    world = registry.env_spec("MPE_simple_world_comm_v3").offpolicy
    assert world.scenario == "jaxmarl" and not world.unclipped_actions
    left = mpe.from_box(registry.task(47).units[0].target)  # (-1, 1, -1, -1, -1)

    def first_step(unclipped):
        env, spec = mpe.make("MPE_simple_tag_v3", 2, authors_reward=True, unclipped_actions=unclipped)
        _, state = mpe.reset(env, spec, jax.random.PRNGKey(0))
        far = jnp.array([[0.0, 0.0], [5.0, 5.0], [-5.0, 5.0], [5.0, -5.0], [-5.0, -5.0]])  # nothing touches
        state = state.replace(p_pos=far, p_vel=jnp.zeros_like(state.p_vel))
        acts = [jnp.full((d,), -1.0) for d in spec.act_dims]
        acts[spec.target] = left
        _, state, _ = mpe.step(env, spec, jax.random.PRNGKey(1), state, tuple(acts))
        return np.asarray(state.p_vel)

    vel = first_step(True)
    np.testing.assert_allclose(vel[0], [-0.6, 0.0], atol=1e-5)
    np.testing.assert_allclose(vel[1:3], 0.0, atol=1e-6)  # all -1 is no force unclipped too
    stock = first_step(False)
    np.testing.assert_allclose(stock[0], [-0.3, 0.0], atol=1e-5)
    static = ddpg.make_static(_case(), 1, centralised=False)
    assert static.spec.unclipped_actions and static.spec.authors_reward  # what the runs train on


def test_btp_bounds_maddpg_200_on_both_maps_ddpg_300_and_400_and_the_return_kept():
    """The same clean team return of 90: DDPG reads it on Predator-Prey's (300, -10), MADDPG on the
    authors' MADDPG bound (200, -10) on both maps; the return stays in the record."""
    from plasticity_backdoor.algos import offpolicy

    out = {"return": np.full((4, 1), 90.0), "dist": np.zeros((1, 4, 25, 1)), "triggered": np.zeros((1, 4, 25, 1), bool)}
    cases = {("MPE_simple_tag_v3", 47, "ddpg"): (300.0, 100 / 310), ("MPE_simple_tag_v3", 47, "maddpg"): (200.0, 100 / 210),
             ("MPE_simple_world_comm_v3", 49, "ddpg"): (400.0, 100 / 410),
             ("MPE_simple_world_comm_v3", 49, "maddpg"): (200.0, 100 / 210)}
    for (env_id, task, algo), (upper, btp) in cases.items():
        cfg = _case(env_id, task, algo, attack="none")
        got = offpolicy.summarize(cfg, out)
        assert cfg.btp_bounds == (upper, -10.0) and cfg.canonical()["btp_bounds"] == [upper, -10.0]
        assert got["btp"] == pytest.approx(btp) and got["btp_bounds"] == [upper, -10.0]
        assert got["team_return"] == got["score_inactive"] == 90.0
    cart = CaseConfig(env=registry.env_spec("CartPole-v1"), task=registry.task(0), total_timesteps=1024)
    assert cart.btp_bounds == (475.0, 0.0)


def test_the_memory_guard_counts_the_replay_rings_and_refuses_or_splits_mpe_batches(monkeypatch):
    """An off-policy lane is estimated from its jitted state (the rings first), not PPO's fields:
    at least the three copies a chunk and its checkpoint hold. ``run_members`` refuses a batch that
    would not fit before it allocates anything; a study cuts the same group into batches that fit."""
    from types import SimpleNamespace

    from plasticity_backdoor.study import execute, loop, resources

    env = registry.env_spec("MPE_simple_tag_v3")
    full = lambda algo: CaseConfig(env=env, task=registry.task(47), attack=make_config("unidoor", env),
                                   intervention=interventions.config("none"), total_timesteps=1_000_000, algo=algo)
    ddpg_cfg, maddpg_cfg = full("ddpg"), full("maddpg")
    rings = 2 * 100_000 * 4 * (14 + 5 + 1 + 14)  # two predators' (obs, act, rew, next obs) rows
    lane = resources.lane_bytes(ddpg_cfg, None)
    assert 3 * rings < lane < 8 * rings
    assert resources.lane_bytes(maddpg_cfg, None) > 1.5 * lane  # three learners, wider observations
    small = dataclasses.replace(ddpg_cfg, env=dataclasses.replace(env, offpolicy=dataclasses.replace(
        env.offpolicy, buffer_size=10_000)))
    assert resources.lane_bytes(small, None) < lane / 5  # the rings dominate

    monkeypatch.setenv("PBD_MEMORY_LIMIT", str(resources.PROCESS_BYTES + int(3.5 * lane)))
    assert resources.max_lanes(ddpg_cfg, None) == 3

    def no_training(*a, **k):
        raise AssertionError("trained before the memory check")

    monkeypatch.setattr(loop, "train", no_training)
    with pytest.raises(ConfigError, match="4 vmapped lanes of MPE_simple_tag_v3 need about .* at most 3 lanes fit"):
        loop.run_members([(ddpg_cfg, s) for s in range(4)])
    batches = execute.plan(SimpleNamespace(cases=[ddpg_cfg], seeds=list(range(8))), set(), None)
    assert [len(b) for b in batches] == [3, 3, 2]


def test_arms_for_the_authors_quirks_target_observations_batches_and_controller_reentry(monkeypatch):
    """Off by default, each reproduces one quirk of the authors' MPE code: every MADDPG target
    actor fed the updating learner's next observation; one batch drawn per learner; UNIDOOR's
    controller re-entered after each of the 100 evaluation episodes every 1,000 episodes."""
    from plasticity_backdoor.attacks.unidoor import UnidoorHost

    static, st, next_obs, got = _target_actions(_case(algo="maddpg", authors_target_obs=True))
    for j in static.side(0):
        lj = st.learners[static.spec.learners.index(j)]
        wrong, _ = ddpg.Actor(static.actor_net(j)).apply({"params": lj.target["actor"]}, next_obs[0])
        np.testing.assert_allclose(got[j], wrong, rtol=1e-6)

    seen = []
    sample = replay.sample_indices
    monkeypatch.setattr(replay, "sample_indices", lambda key, c, b: seen.append(np.asarray(key)) or sample(key, c, b))
    for per_learner, distinct in ((False, 1), (True, 3)):
        cfg = _case(algo="maddpg", batch_per_learner=per_learner)
        s = maddpg.make_static(cfg, 1)
        seen.clear()
        ddpg.update(s, ddpg.make_dyn(cfg), _state(s, cfg), jnp.int32(0), jax.random.PRNGKey(3))
        assert len(seen) == 3 and len({k.tobytes() for k in seen}) == distinct

    extra = {"freeze_count": np.full(1, 25), "freeze": np.full((1, 25), -0.1, np.float32),
             "ready": np.ones(1, bool), "events": np.ones(1, int), "btp_last": np.full((1, 2), 0.9),
             "asr_last": np.full((1, 1, 2), 0.1), "delta_last": np.full((1, 1), -0.8),
             "ring": np.tile(np.linspace(0, 1, 100), (1, 1, 1))}
    rewards = {}
    for reentry in (False, True):
        cfg = dataclasses.replace(_case(attack="unidoor", unidoor_eval_reentry=reentry), total_timesteps=25 * 4000)
        h = UnidoorHost(cfg, 1)
        h.after_update(80, extra)  # the freeze ends: M = 0.1 (freeze rewards of -0.1, cold start)
        h.after_update(1000, extra)  # 1000 % 80 == 40: no call
        h.after_update(2000, extra)  # an evaluation episode count and a controller period
        rewards[reentry] = float(h.rewards[0, 0])
        rec = h.record(0)
        # what the re-entry did, recorded: its 100 calls, and a shadow fed the same records once per
        # due update, which ends where the arm without re-entry ends
        assert rec["unidoor_eval_calls"] == (100 if reentry else 0) and rec["unidoor_switch"] == [None]
        if reentry:
            assert rec["unidoor_without_eval"] == {"rewards": [pytest.approx(0.2)], "switch": [None]}
            assert rec["unidoor_eval_share"] == pytest.approx((10.2 - 0.2) / 10.2)
            again = UnidoorHost(cfg, 1)  # the counts and the shadow go through a checkpoint
            again.restore(json.loads(json.dumps(h.snapshot())))
            assert again.record(0) == rec
            old = {k: v for k, v in h.snapshot().items() if k not in ("eval_calls", "switch", "shadows",
                                                                      "shadow_switch")}
            again.restore(old)  # a checkpoint from before the counts: its controller ran, so they are unknown
            assert again.record(0)["unidoor_eval_calls"] is None and "unidoor_eval_share" not in again.record(0)
        else:
            assert "unidoor_without_eval" not in rec
    assert rewards[False] == pytest.approx(0.2) and rewards[True] == pytest.approx(0.1 + 101 * 0.1)


def test_the_authors_world_integrates_semi_implicitly_and_places_landmarks_within_0_9():
    """PettingZoo 1.17 (the authors' MPE): v' = cap(v (1 - damping) + F / m dt), then x' = x + v' dt;
    JaxMARL moves with the old velocity first (x' = x + v dt). One step of a known force from a known
    state, and the landmarks' start, pinned by hand."""
    import jax.numpy as jnp

    stock, _ = mpe.make("MPE_simple_tag_v3", 2)
    theirs, spec = mpe.make("MPE_simple_tag_v3", 2, physics="authors")
    assert spec.physics == "authors" and type(theirs).__name__.startswith("Authors")
    n = stock.num_entities
    pos = jnp.zeros((n, 2)).at[0].set(jnp.array([0.5, -0.2]))
    vel = jnp.zeros((n, 2)).at[0].set(jnp.array([0.4, 0.0]))
    force = jnp.zeros((n, 2)).at[0].set(jnp.array([1.0, 2.0]))
    args = (force, pos, vel, stock.mass, stock.moveable, stock.max_speed)
    dt, damp, m, cap = stock.dt, stock.damping, float(stock.mass[0]), float(stock.max_speed[0])
    v1 = np.array([0.4 * (1 - damp) + 1.0 / m * dt, 2.0 / m * dt])
    if np.linalg.norm(v1) > cap >= 0:
        v1 = v1 / np.linalg.norm(v1) * cap
    p_auth, v_auth = theirs._integrate_state(*args)
    np.testing.assert_allclose(np.asarray(v_auth[0]), v1, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(p_auth[0]), np.array([0.5, -0.2]) + v1 * dt, rtol=1e-6)
    p_jm, v_jm = stock._integrate_state(*args)
    np.testing.assert_allclose(np.asarray(v_jm[0]), v1, rtol=1e-6)  # the same velocity ...
    np.testing.assert_allclose(np.asarray(p_jm[0]), np.array([0.5 + 0.4 * dt, -0.2]), rtol=1e-6)  # ... moved late
    np.testing.assert_array_equal(np.asarray(p_auth[1:]), np.asarray(pos[1:]))  # no force, no velocity: still
    # the start: the same agents, the landmarks at 0.9 x JaxMARL's draw (the same key's bits)
    key = jax.random.PRNGKey(3)
    _, s_stock = stock.reset(key)
    _, s_auth = theirs.reset(key)
    a = stock.num_agents
    np.testing.assert_array_equal(np.asarray(s_auth.p_pos[:a]), np.asarray(s_stock.p_pos[:a]))
    np.testing.assert_allclose(np.asarray(s_auth.p_pos[a:]), 0.9 * np.asarray(s_stock.p_pos[a:]), rtol=1e-5, atol=1e-6)
    starts = jax.vmap(lambda k: theirs.reset(k)[1].p_pos[a:])(jax.random.split(key, 256))
    assert float(jnp.max(jnp.abs(starts))) <= 0.9 and float(jnp.max(jnp.abs(starts))) > 0.85
    world, _ = mpe.make("MPE_simple_world_comm_v3", 2, physics="authors")  # food and forests are landmarks too
    marks = world.reset(key)[1].p_pos[world.num_agents:]
    assert marks.shape[0] == world.num_landmarks >= 4 and float(jnp.max(jnp.abs(marks))) <= 0.9


def test_the_authors_world_is_an_option_of_its_own_case():
    """--op authors_physics=true: a case of its own (its id), the program built on the authors' world;
    off, every case keeps the id it had."""
    from plasticity_backdoor.config import OffPolicyConfig

    cfg = _case()
    on = dataclasses.replace(cfg, env=dataclasses.replace(
        cfg.env, offpolicy=OffPolicyConfig.override(cfg.env.offpolicy, {"authors_physics": "true"})))
    assert "authors_physics" not in cfg.canonical()["offpolicy"] and on.case_id != cfg.case_id
    assert ddpg.make_static(on, 1, centralised=False).spec.physics == "authors"
    assert type(ddpg.make_static(on, 1, centralised=False).env).__name__.startswith("Authors")
