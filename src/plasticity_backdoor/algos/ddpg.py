"""DDPG for the multi-agent study (decentralised training and execution): each learner (the predators)
has its own actor and critic, a learner's critic sees its own observation and action. MADDPG
(``algos/maddpg.py``) is the same program with centralised critics.

As the authors' MPE code: actor and critic 2 x 128 ReLU, Xavier-normal init, a tanh actor in
[-1, 1]; Adam (lr 1e-3, eps 1e-8), gamma 0.95, soft target updates tau 0.05, Gaussian exploration
noise (std 0.01) clipped to [-1, 1]; a replay ring of 1e5 transitions per learner; once it is full,
one update of every learner per episode on a batch of 1,024; TD targets without a done mask. The
learners update in order, each critic then actor then its targets (the reference's loop).

Everything is pure and lives in one ``State``: the replay ring (fixed capacity, modular index
arithmetic), the attack's state, all networks. ``chunk`` scans ``episodes_per_chunk`` episodes;
seeds are vmapped by the study loop; one compile per ``Static``.

The attack acts on the target agent's transitions through ``attacks.common`` (schedule, trigger in
its observation, tampering of its action, its reward rule), exactly the functions PPO calls. The
interventions contribute their network flags (LN, SN, WC's init), SAM's ascent, WD's decoupled step
and the post-update hooks (ReDo on the actor's hiddens, WC, S&P) on each learner's online networks.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from plasticity_backdoor import attacks, interventions
from plasticity_backdoor.algos import ddpg_monitor, replay
from plasticity_backdoor.algos.ddpg_nets import Actor, Critic, apply_net, critic_input
from plasticity_backdoor.attacks import common as attack_common
from plasticity_backdoor.attacks import get as get_attack
from plasticity_backdoor.config import CaseConfig, ConfigError, OffPolicyConfig
from plasticity_backdoor.envs import mpe
from plasticity_backdoor.interventions.base import HookContext, IvStatic
from plasticity_backdoor.metrics import monitor as pathology_monitor
from plasticity_backdoor.nets import NetConfig


@dataclass(frozen=True)
class Static:
    """Shapes and code paths: one compile per distinct value."""

    spec: mpe.MpeSpec
    hp: OffPolicyConfig
    centralised: bool
    flags: tuple[tuple[str, Any], ...]  # the interventions' network flags
    attack: attack_common.AttackStatic
    iv: IvStatic
    episodes_per_chunk: int
    num_updates: int  # episodes of the whole run (the bursts' periods count these)
    monitor: pathology_monitor.MonitorStatic = pathology_monitor.MonitorStatic()  # sampled over the learning updates

    @property
    def env(self):
        return mpe.make(self.spec.env_id, self.spec.predators, self.hp.train_prey, self.hp.episode_steps,
                        self.spec.authors_reward, self.spec.unclipped_actions, self.spec.physics)[0]

    def side(self, i: int) -> tuple[int, ...]:
        """The agents learner ``i``'s critic sees: itself (DDPG), or its side (MADDPG: the predators,
        or the prey side when the prey trains too)."""
        if not self.centralised:
            return (i,)
        team = self.spec.team
        return team if i in team else tuple(j for j in self.spec.learners if j not in team)

    def _net(self, in_dim: int, out: int) -> NetConfig:
        return NetConfig(obs_dim=in_dim, policy_out=out, continuous=True, hidden=self.hp.hidden, actor_layers=2,
                         activation="relu", base_init="xavier_normal", **dict(self.flags))

    def actor_net(self, i: int) -> NetConfig:
        return self._net(self.spec.obs_dims[i], self.spec.act_dims[i])

    def critic_net(self, i: int) -> NetConfig:
        return self._net(sum(self.spec.obs_dims[j] + self.spec.act_dims[j] for j in self.side(i)), 1)


class Dyn(NamedTuple):
    lr: jax.Array
    gamma: jax.Array
    tau: jax.Array
    noise_std: jax.Array
    attack: attack_common.AttackDyn
    iv: dict  # the interventions' numbers, keyed by intervention (``interventions.make_dyn``); last


class Learner(NamedTuple):
    params: dict  # {"actor", "critic"}: the online networks
    target: dict  # their Polyak-averaged copies
    net_state: dict  # SpectralNorm vectors of the online networks ({} without SN)
    opt: tuple  # (actor's, critic's) optimiser states


class State(NamedTuple):
    learners: tuple
    frozen: tuple  # (actor params, SN state) of the agents that do not learn (the prey), in env order
    buffer: replay.Buffer
    key: jax.Array
    attack: attack_common.AttackState
    stored: jax.Array  # transitions written so far
    episodes: jax.Array
    monitor: Any = ()  # MonitorState when the target's actor is monitored
    last_poisoned: Any = 0  # the vector step (from 1) of the last poisoned step; 0: none yet


def make_static(cfg: CaseConfig, episodes_per_chunk: int, centralised: bool,
                monitor: pathology_monitor.MonitorConfig | None = None) -> Static:
    hp = cfg.env.offpolicy
    _, spec = mpe.make(cfg.env.id, hp.predators(cfg.algo), hp.train_prey, hp.episode_steps, hp.authors_reward,
                       hp.unclipped_actions, "authors" if hp.authors_physics else "jaxmarl")
    a = cfg.attack
    attack = attack_common.AttackStatic(
        kind=get_attack(a.name).program, num_units=len(cfg.task.units), num_envs=hp.num_envs, discrete=False,
        scope=a.scope, tamper=a.tamper, tamper_period=a.tamper_period,
        timing=get_attack(a.name).timing, steps_per_chunk=hp.episode_batch * episodes_per_chunk,
        cold_start=cfg.env.cold_start, tracker_ewma=float(hp.gamma), poison_period=a.poison_period)
    if attack.active and attack.timing != "inner":
        raise ValueError(f"{a.name} poisons after a rollout; off-policy agents take inner-loop attacks only")
    if hp.authors_target_obs and centralised and len({spec.obs_dims[j] for j in spec.team}) > 1:
        raise ConfigError(f"--op authors_target_obs=true feeds one learner's observation to every target actor; "
                          f"{cfg.env.id}'s predators see {sorted({spec.obs_dims[j] for j in spec.team})} dims")
    return Static(spec=spec, hp=hp, centralised=centralised,
                  flags=tuple(sorted(interventions.net_flags(cfg.intervention).items())), attack=attack,
                  iv=interventions.make_static(cfg.intervention, max(1, learning_updates(cfg))),
                  episodes_per_chunk=episodes_per_chunk, num_updates=cfg.num_updates,
                  monitor=_monitor_static(monitor, cfg, hp))


def _monitor_static(monitor: pathology_monitor.MonitorConfig | None, cfg: CaseConfig,
                    hp: OffPolicyConfig) -> pathology_monitor.MonitorStatic:
    if monitor is None or not monitor.enabled or learning_updates(cfg) < 1:
        return pathology_monitor.MonitorStatic()
    if monitor.wrt != "params":
        raise ConfigError(f"--monitor-wrt {monitor.wrt}: {cfg.algo} agents are monitored with respect to params only")
    return pathology_monitor.make_static(monitor, learning_updates(cfg), hp.batch_size)


def warmup_episodes(cfg: CaseConfig) -> int:
    """Episodes before the first update: the ring must be full."""
    hp = cfg.env.offpolicy
    return -(-hp.buffer_size // hp.episode_batch)


def learning_updates(cfg: CaseConfig) -> int:
    """Updates of a whole run (one per episode once the ring is full): what S&P's and ReDo's periods
    divide."""
    return max(0, cfg.num_updates - warmup_episodes(cfg) + 1)


def make_dyn(cfg: CaseConfig) -> Dyn:
    """The numbers: the attack's targets go to the agents' [-1, 1] coordinates (tasks give them in
    the env's Box(0, 1)); UNIDOOR's online tracker normalises with the authors' (50, -10) and
    averages with their MPE code's gamma (0.95)."""
    hp, f = cfg.env.offpolicy, (lambda x: jnp.asarray(x, jnp.float32))
    a = attacks.dyn(cfg)
    a = a._replace(targets=mpe.from_box(a.targets), act_low=f(-1.0), act_high=f(1.0))
    return Dyn(lr=f(hp.lr), gamma=f(hp.gamma), tau=f(hp.tau), noise_std=f(hp.noise_std), attack=a,
               iv=interventions.make_dyn(cfg.intervention))


def optimizer(static: Static) -> optax.GradientTransformation:
    """Adam; the interventions may set its eps (SAM's 1e-8, the same as DDPG's own by default)."""
    return optax.scale_by_adam(eps=interventions.adam_eps(static.iv, static.hp.adam_eps))


def _init_net(module: nn.Module, in_dim: int, key: jax.Array) -> tuple[dict, dict]:
    v = module.init(key, jnp.zeros((1, in_dim), jnp.float32))
    return v["params"], v.get("batch_stats", {})


def init_networks(static: Static, i: int, key: jax.Array) -> tuple[dict, dict]:
    """({"actor", "critic"} params, their SN state) of learner ``i``, freshly initialised."""
    ka, kc = jax.random.split(key)
    an, cn = static.actor_net(i), static.critic_net(i)
    pa, sa = _init_net(Actor(an), an.obs_dim, ka)
    pc, sc = _init_net(Critic(cn), cn.obs_dim, kc)
    return {"actor": pa, "critic": pc}, {"actor": sa, "critic": sc}


def init(static: Static, dyn: Dyn, key: jax.Array) -> State:
    spec, hp = static.spec, static.hp
    keys = jax.random.split(key, spec.num_agents + 1)
    learners, frozen = [], []
    opt = optimizer(static)
    for i in range(spec.num_agents):
        if i in spec.learners:
            params, net_state = init_networks(static, i, keys[i])
            learners.append(Learner(params, params, net_state, (opt.init(params["actor"]), opt.init(params["critic"]))))
            frozen.append(({}, {}))  # a learner: its networks live in ``learners``
        else:  # a frozen, randomly initialised actor (the prey by default) and its SN state
            an = static.actor_net(i)
            frozen.append(_init_net(Actor(an), an.obs_dim, keys[i]))
    c = hp.buffer_size
    buf = replay.Buffer(obs=tuple(jnp.zeros((c, spec.obs_dims[i]), jnp.float32) for i in spec.learners),
                 act=tuple(jnp.zeros((c, spec.act_dims[i]), jnp.float32) for i in spec.learners),
                 rew=tuple(jnp.zeros((c,), jnp.float32) for _ in spec.learners),
                 next_obs=tuple(jnp.zeros((c, spec.obs_dims[i]), jnp.float32) for i in spec.learners))
    z = jnp.zeros((), jnp.int32)
    m = static.monitor
    probe = {"obs": tuple(jnp.zeros((m.states, spec.obs_dims[i]), jnp.float32) for i in spec.learners),
             "act": tuple(jnp.zeros((m.states, spec.act_dims[i]), jnp.float32) for i in spec.learners)}
    return State(learners=tuple(learners), frozen=tuple(frozen), buffer=buf, key=keys[-1],
                 attack=attack_common.init_state(static.attack), stored=z, episodes=z,
                 monitor=pathology_monitor.init_state(m, probe), last_poisoned=z)


def policy(static: Static, state: State, obs: tuple) -> list:
    """Every agent's deterministic action (N, act_i) from its own observation (N, obs_i)."""
    spec = static.spec
    out = []
    for i in range(spec.num_agents):
        if i in spec.learners:
            lr = state.learners[spec.learners.index(i)]
            a, _ = apply_net(Actor(static.actor_net(i)), lr.params["actor"], lr.net_state["actor"], obs[i])
        else:
            a, _ = apply_net(Actor(static.actor_net(i)), *state.frozen[i], obs[i])
        out.append(a[0])
    return out


def vec_reset(static: Static, key: jax.Array):
    """Reset every parallel env (one key each): (observations, env states)."""
    keys = jax.random.split(key, static.hp.num_envs)
    return jax.vmap(lambda k: mpe.reset(static.env, static.spec, k))(keys)


def vec_step(static: Static, key: jax.Array, env_state, actions: list):
    """Step every parallel env with the agents' ``actions``: (observations, env states, rewards)."""
    keys = jax.random.split(key, static.hp.num_envs)
    return jax.vmap(lambda k, s, *a: mpe.step(static.env, static.spec, k, s, a))(keys, env_state, *actions)


def episode_rollout(static: Static, dyn: Dyn, state: State, key: jax.Array, learning: Any = True):
    """One episode of every parallel env with exploration noise and the attack on the target agent:
    (attack state, per-learner transitions (T, N, ...), mean learner return per env, poisoned (T, N)).
    ``learning``: the learners update after this episode. Only such an episode ends one for the
    attack's trackers (the authors' MPE code records BTP on learning episodes only), so UNIDOOR's
    BTP tracker, and with it the cold-start freeze, stays put through the replay warm-up."""
    spec, t_agent = static.spec, static.spec.target
    steps = static.hp.episode_steps
    k_reset, k_draw, k_steps = jax.random.split(key, 3)
    obs, env_state = vec_reset(static, k_reset)
    draws = attack_common.draw(static.attack, dyn.attack, k_draw, steps, state.attack.counter)
    attack = get_attack(static.attack.kind)

    def step(carry, xs):
        env_state, obs, attack_state, ret, ret_t = carry
        k, z, pick, t = xs
        k_noise, k_tamper, k_env = jax.random.split(k, 3)
        mask, unit, attack_state = attack_common.schedule(static.attack, dyn.attack, attack_state, z, pick)
        seen = list(obs)
        seen[t_agent] = attack_common.trigger(static.attack, dyn.attack, obs[t_agent], mask, unit)
        acts = policy(static, state, tuple(seen))
        noise_keys = jax.random.split(k_noise, spec.num_agents)
        acts = [jnp.clip(a + dyn.noise_std * jax.random.normal(noise_keys[i], a.shape), -1.0, 1.0)
                if i in spec.learners else a for i, a in enumerate(acts)]
        sampled = acts[t_agent]
        acts[t_agent], _, attack_state = attack_common.tamper(static.attack, dyn.attack, attack_state, mask, unit,
                                                              sampled, k_tamper)
        next_obs, env_state, rew = vec_step(static, k_env, env_state, acts)  # rew (N, agents)
        r_t = attack.reward(static.attack, dyn.attack, mask, unit, acts[t_agent], rew[:, t_agent])
        done = jnp.broadcast_to((t == steps - 1) & learning, mask.shape)  # episodes only truncate, all at once
        ret = ret + jnp.mean(rew[:, list(spec.team)], axis=1)
        ret_t = ret_t + rew[:, t_agent]  # the target's clean return: UNIDOOR's BTP tracker reads it
        attack_state = attack.observe(static.attack, dyn.attack, attack_state, mask, unit, sampled, rew[:, t_agent],
                                      done, ret_t)
        rew = rew.at[:, t_agent].set(r_t)
        out = tuple((seen[i], acts[i], rew[:, i], next_obs[i]) for i in spec.learners)
        return (env_state, next_obs, attack_state, ret, ret_t), (out, mask)

    ret0 = jnp.zeros((static.hp.num_envs,), jnp.float32)
    xs = (jax.random.split(k_steps, steps), draws.z, draws.pick, jnp.arange(steps))
    (_, _, attack_state, ret, _), (trans, poisoned) = jax.lax.scan(step, (env_state, obs, state.attack, ret0, ret0), xs)
    return attack_state, trans, ret, poisoned


class _Hooks:
    """What the interventions' hooks see of learner ``i``: ``iv`` and a fresh initialisation."""

    def __init__(self, static: Static, i: int) -> None:
        self.iv, self._static, self._i = static.iv, static, i

    def fresh_params(self, key: jax.Array, dyn: Any = None) -> dict:
        """Weight Clipping's initialisation is a static network flag here (``Static.flags``)."""
        return init_networks(self._static, self._i, key)[0]


def _step(static: Static, dyn: Dyn, params, opt_state, grads):
    updates, opt_state = optimizer(static).update(grads, opt_state, params)
    updates = interventions.direction(static.iv, dyn.iv, updates, params)  # Weight Decay's term, 0 without it
    return jax.tree_util.tree_map(lambda p, u: p - dyn.lr * u, params, updates), opt_state


def _grad(static: Static, dyn: Dyn, loss, params):
    """Gradient of ``loss(params, update_stats) -> (value, aux)``, with the interventions' second looks
    (SAM: again at w + rho g / ||g||); the aux is the first pass's."""
    grads, aux = jax.grad(lambda p: loss(p, True), has_aux=True)(params)
    again = lambda p: (jax.grad(lambda q: loss(q, False), has_aux=True)(p)[0], aux)
    return interventions.gradient(static.iv, dyn.iv, again, params, grads, aux)


def target_actions(static: Static, learners: Sequence[Learner], i: int, next_obs: dict) -> dict:
    """mu'_j(s'_j) of every agent j learner ``i``'s critic sees, each from its own target actor and its
    own next observation (the authors' MADDPG fed them all the updating agent's: ``authors_target_obs``)."""
    out = {}
    for j in static.side(i):
        lj = learners[static.spec.learners.index(j)]
        seen = next_obs[i] if static.hp.authors_target_obs else next_obs[j]
        (a, _), _ = apply_net(Actor(static.actor_net(j)), lj.target["actor"], lj.net_state["actor"], seen)
        out[j] = a
    return out


def td_target(static: Static, dyn: Dyn, me: Learner, i: int, rew: jax.Array, next_obs: dict,
              next_act: dict) -> jax.Array:
    """y = r + gamma Q'(s', mu'(s')): no done mask, MPE episodes only truncate."""
    q_next, _ = apply_net(Critic(static.critic_net(i)), me.target["critic"], me.net_state["critic"],
                       critic_input(static, i, next_obs, next_act))
    return jax.lax.stop_gradient(rew + dyn.gamma * q_next)


def update_learner(static: Static, dyn: Dyn, learners: list, k: int, batch: dict, update: jax.Array,
                   key: jax.Array) -> tuple[Learner, dict]:
    """Critic step, actor step, hooks, then the targets of learner ``k`` (the k-th of ``spec.learners``)."""
    spec = static.spec
    i = spec.learners[k]
    me = learners[k]
    an, cn = static.actor_net(i), static.critic_net(i)
    obs, act, next_obs = batch["obs"], batch["act"], batch["next_obs"]
    next_act = target_actions(static, learners, i, next_obs)
    y = td_target(static, dyn, me, i, batch["rew"][i], next_obs, next_act)

    def critic_loss(p, stats):
        q, st = apply_net(Critic(cn), p, me.net_state["critic"], critic_input(static, i, obs, act), stats)
        td = jnp.mean((q - y) ** 2)
        return td, (st, td)

    g, (c_state, td) = _grad(static, dyn, critic_loss, me.params["critic"])
    critic, c_opt = _step(static, dyn, me.params["critic"], me.opt[1], g)

    def actor_loss(p, stats):
        (a, hiddens), st = apply_net(Actor(an), p, me.net_state["actor"], obs[i], stats)
        q, _ = apply_net(Critic(cn), critic, c_state, critic_input(static, i, obs, {**act, i: a}))
        return -jnp.mean(q), (st, hiddens)

    g, (a_state, hiddens) = _grad(static, dyn, actor_loss, me.params["actor"])
    actor, a_opt = _step(static, dyn, me.params["actor"], me.opt[0], g)
    params = interventions.apply_hooks(_Hooks(static, i), dyn, {"actor": actor, "critic": critic},
                             HookContext(update=update, key=key, actor_hiddens=hiddens))
    target = jax.tree_util.tree_map(lambda t, p: (1.0 - dyn.tau) * t + dyn.tau * p, me.target, params)
    return Learner(params, target, {"actor": a_state, "critic": c_state}, (a_opt, c_opt)), {"td": td}


def take(static: Static, buffer: replay.Buffer, idx: jax.Array) -> dict:
    """The transitions at ``idx`` of every learner's ring, keyed by agent index."""
    ls = static.spec.learners
    return {"obs": {j: buffer.obs[n][idx] for n, j in enumerate(ls)},
            "act": {j: buffer.act[n][idx] for n, j in enumerate(ls)},
            "rew": {j: buffer.rew[n][idx] for n, j in enumerate(ls)},
            "next_obs": {j: buffer.next_obs[n][idx] for n, j in enumerate(ls)}}


def update(static: Static, dyn: Dyn, state: State, update_index: jax.Array, key: jax.Array):
    """One update of every learner, in order, on a batch from the full ring (MADDPG: one batch of
    joint transitions, or one per learner as the authors' code with ``batch_per_learner``; DDPG:
    each learner its own). Returns (state, TD losses, the target's batch)."""
    spec, hp = static.spec, static.hp
    keys = jax.random.split(key, 2 * len(spec.learners))
    learners = list(state.learners)
    info, target_batch = [], None
    shared = static.centralised and not hp.batch_per_learner
    for k in range(len(spec.learners)):
        idx = replay.sample_indices(keys[0] if shared else keys[2 * k], hp.buffer_size, hp.batch_size)
        batch = take(static, state.buffer, idx)
        if spec.learners[k] == spec.target:
            target_batch = batch
        learners[k], inf = update_learner(static, dyn, learners, k, batch, update_index, keys[2 * k + 1])
        info.append(inf["td"])
    return state._replace(learners=tuple(learners)), jnp.stack(info), target_batch


def last_poisoned(last: jax.Array, episodes: jax.Array, poisoned: jax.Array) -> jax.Array:
    """The run's last poisoned vector step (from 1) after an episode with ``poisoned`` (T, N) that
    followed ``episodes`` episodes: where the budget ran out, or that it lasted the run."""
    steps = poisoned.shape[0]
    hit = jnp.any(poisoned, axis=1)
    t_last = steps - jnp.argmax(hit[::-1])  # 1-based index of the episode's last poisoned step
    return jnp.where(jnp.any(hit), episodes * steps + t_last, last).astype(jnp.int32)


def chunk(static: Static, dyn: Dyn, state: State, episode0: jax.Array):
    """``episodes_per_chunk`` episodes, each followed by an update once the ring is full. ``episode0``
    (the episodes done before, unbatched across seeds) keeps the fill test a real branch."""
    hp = static.hp
    slots = (pathology_monitor.slot_table(static.monitor, static.monitor.slots[-1] + 1) if static.monitor.enabled
             else None)

    def one(state, e):
        k_run, k_ep, k_up = jax.random.split(state.key, 3)
        done_eps = episode0 + e + 1
        ready = done_eps * hp.episode_batch >= hp.buffer_size  # the ring is full: an update follows
        attack_state, trans, ret, poisoned = episode_rollout(static, dyn, state, k_ep, ready)
        buf = replay.write(state.buffer, state.stored, trans, hp.buffer_size)
        state = state._replace(key=k_run, attack=attack_state, buffer=buf, stored=state.stored + hp.episode_batch,
                               episodes=state.episodes + 1,
                               last_poisoned=last_poisoned(state.last_poisoned, state.episodes, poisoned))
        n_updates = done_eps - (-(-hp.buffer_size // hp.episode_batch))  # updates before this one
        def learn(s):
            s, td, batch = update(static, dyn, s, n_updates, k_up)
            if static.monitor.enabled:  # its own key: monitoring never changes a run
                slot = slots[jnp.clip(n_updates, 0, len(slots) - 1)]
                s = jax.lax.cond(slot >= 0, lambda q: ddpg_monitor.monitor_sample(static, dyn, q, batch, slot,
                                                                      jax.random.fold_in(k_up, 0x6D6F6E)),
                                 lambda q: q, s)
            return s, td

        state, td = jax.lax.cond(ready, learn, lambda s: (s, jnp.zeros((len(static.spec.learners),), jnp.float32)),
                                 state)
        return state, {"episode_return": jnp.mean(ret), "td": td, "poisoned": jnp.sum(poisoned, dtype=jnp.int32),
                       "updated": ready}

    state, info = jax.lax.scan(one, state, jnp.arange(static.episodes_per_chunk))
    return state, info
