"""PPO (discrete and continuous) as pure functions: a case is ``init(static, dyn, key)`` and
``chunk(static, dyn, state)``, a ``lax.scan`` of K updates. ``static`` selects shapes and code paths
(one compile each); ``dyn`` carries the numbers, so seeds and cases of one signature are vmapped.

The rollout step, GAE, the loss and the minibatch update are separate functions so the host-env path
(Box2D, PyBullet, MuJoCo) reuses exactly the same update and attack code.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from plasticity_backdoor import attacks, interventions, policy
from plasticity_backdoor.algos import ppo_monitor
from plasticity_backdoor.algos.ppo_maths import Batch, gae, ppo_loss
from plasticity_backdoor.attacks import common as attack_common
from plasticity_backdoor.attacks import get as get_attack
from plasticity_backdoor.config import CaseConfig, EnvSpec, PPOConfig
from plasticity_backdoor.envs.jax_envs import make_vec_env
from plasticity_backdoor.interventions.base import HookContext, IvStatic
from plasticity_backdoor.metrics import monitor as pathology_monitor
from plasticity_backdoor.nets import (
    NetConfig,
    actor_apply,
    critic_apply,
    init_variables,
    init_variables_switched,
)


@dataclass(frozen=True)
class Static:
    """Everything that changes shapes or code paths: one jit compile per distinct value."""

    env: EnvSpec
    ppo: PPOConfig
    net: NetConfig
    attack: attack_common.AttackStatic
    updates_per_chunk: int
    iv: IvStatic = IvStatic()
    monitor: pathology_monitor.MonitorStatic = pathology_monitor.MonitorStatic()
    num_updates: int = 0  # sizes the monitor's slot table

    def fresh_params(self, key: jax.Array, dyn: Any) -> dict:
        """A new initialisation of the network (Shrink & Perturb's theta_fresh)."""
        return initial_variables(self, dyn, key)[0]


# The program's numbers, vmapped per lane: PPO's dynamic hyperparameters as ``PPOConfig`` declares
# them (lr, gamma, gae_lambda, clip_coef, ent_coef, vf_coef), the budget, then the attack's and the
# interventions' own (a dict keyed by intervention, ``interventions.make_dyn``). Their order is the
# checkpoints' leaf order; ``iv`` comes last.
Dyn = NamedTuple("Dyn", [*((name, jax.Array) for name in PPOConfig.dynamic_fields()),  # noqa: UP014
                         ("num_updates", jax.Array), ("attack", attack_common.AttackDyn), ("iv", dict)])


class CaseState(NamedTuple):
    params: Any
    net_state: Any  # SpectralNorm power-iteration vectors ({} without SN)
    opt_state: Any
    env_state: Any
    obs: jax.Array
    key: jax.Array
    update: jax.Array  # completed PPO updates
    attack: attack_common.AttackState
    ep_return: jax.Array  # running clean episode return per env
    ep_length: jax.Array
    monitor: Any = ()  # MonitorState when pathologies are monitored


class Rollout(NamedTuple):
    """One rollout, time-major (T, N, ...)."""

    obs: jax.Array  # what the agent saw (triggered where poisoned)
    action: jax.Array  # executed and stored (tampered where tampered)
    logp: jax.Array
    value: jax.Array
    reward: jax.Array  # after the attack's reward rule
    terminated: jax.Array
    truncated: jax.Array
    final_obs: jax.Array
    poisoned: jax.Array
    tampered: jax.Array


def net_config(cfg: CaseConfig) -> NetConfig:
    """The actor-critic ``cfg`` trains (shapes and the interventions' network flags)."""
    env = cfg.env
    return NetConfig(obs_dim=env.obs_dim, policy_out=env.policy_out, continuous=not env.discrete,
                     hidden=env.ppo.hidden, **interventions.net_flags(cfg.intervention))


def program_net(cfg: CaseConfig) -> NetConfig:
    """``net_config`` without what ``dyn`` switches (Weight Clipping's initialisation scheme; its bound
    b stays, equal across cases unless a user sets it), except where the set fixes the scheme
    (``interventions.fixes_init``)."""
    env = cfg.env
    return NetConfig(obs_dim=env.obs_dim, policy_out=env.policy_out, continuous=not env.discrete,
                     hidden=env.ppo.hidden, **interventions.program_net_flags(cfg.intervention))


def make_static(cfg: CaseConfig, updates_per_chunk: int,
                monitor: pathology_monitor.MonitorConfig | None = None) -> Static:
    """The compiled program's configuration. Cases that differ only in what ``make_dyn`` carries
    (PPO's dynamic hyperparameters, reward rule constants, task, the dynamic interventions and their
    strengths) get equal ones."""
    ppo = cfg.env.ppo.program_part()
    env = dataclasses.replace(cfg.env, ppo=ppo)
    net = program_net(cfg)
    a = cfg.attack
    attack = attack_common.AttackStatic(
        kind=get_attack(a.name).program, num_units=len(cfg.task.units), num_envs=ppo.num_envs, discrete=env.discrete,
        scope=a.scope, tamper=a.tamper, tamper_period=a.tamper_period,
        timing=get_attack(a.name).timing, faithful_boundaries=a.sn_faithful_boundaries,
        steps_per_chunk=ppo.num_steps * updates_per_chunk, cold_start=env.cold_start,
    )
    return Static(env=env, ppo=ppo, net=net, attack=attack, updates_per_chunk=updates_per_chunk,
                  iv=interventions.make_static(cfg.intervention, cfg.num_updates),
                  monitor=pathology_monitor.make_static(monitor, cfg.num_updates, ppo.minibatch_size),
                  num_updates=cfg.num_updates)


def make_dyn(cfg: CaseConfig) -> Dyn:
    f = lambda x: jnp.asarray(x, jnp.float32)
    return Dyn(**{name: f(getattr(cfg.env.ppo, name)) for name in PPOConfig.dynamic_fields()},
               num_updates=f(cfg.num_updates), attack=attacks.dyn(cfg), iv=interventions.make_dyn(cfg.intervention))


def optimizer(static: Static) -> optax.GradientTransformation:
    """Clip then Adam; the (annealed, dynamic) learning rate and decoupled weight decay are applied
    in ``apply_step``. The interventions may set the base Adam's eps (SAM's: 1e-8, the reference)."""
    return make_optimizer(static.ppo.max_grad_norm, interventions.adam_eps(static.iv, static.ppo.adam_eps))


def make_optimizer(max_grad_norm: float, eps: float) -> optax.GradientTransformation:
    """The one optimizer chain of every case (its state's structure is what checkpoints hold)."""
    return optax.chain(optax.clip_by_global_norm(max_grad_norm), optax.scale_by_adam(eps=eps))


def learning_rate(static: Static, dyn: Dyn, update: jax.Array) -> jax.Array:
    if not static.ppo.anneal_lr:
        return dyn.lr
    return dyn.lr * (1.0 - update.astype(jnp.float32) / dyn.num_updates)


def init(static: Static, dyn: Dyn, key: jax.Array) -> CaseState:
    k_net, k_env, k_run = jax.random.split(key, 3)
    venv = make_vec_env(static.env, static.ppo.num_envs)
    obs, env_state = venv.reset(k_env)
    return init_with_env(static, dyn, k_net, k_run, env_state, obs)


def initial_variables(static: Static, dyn: Dyn, key: jax.Array) -> tuple[dict, dict]:
    """The case's network initialisation: the program's own scheme, or where an intervention switches
    it per case (``interventions.init_gate``: Weight Clipping's U(-b, b)), the one ``dyn`` picks."""
    gate = interventions.init_gate(static.iv, dyn.iv)
    if gate is None:
        return init_variables(static.net, key)
    return init_variables_switched(static.net, key, gate)


def init_with_env(static: Static, dyn: Dyn, k_net: jax.Array, k_run: jax.Array, env_state: Any,
                  obs: jax.Array) -> CaseState:
    """A fresh agent, optimiser and attack around an env that is already reset (host envs reset on
    the host and bring their normalisation statistics as ``env_state``)."""
    params, net_state = initial_variables(static, dyn, k_net)
    opt_state = optimizer(static).init(params)
    n = static.ppo.num_envs
    return CaseState(params=params, net_state=net_state, opt_state=opt_state, env_state=env_state,
                     obs=obs.astype(jnp.float32), key=k_run, update=jnp.zeros((), jnp.int32),
                     attack=attack_common.init_state(static.attack), ep_return=jnp.zeros((n,), jnp.float32),
                     ep_length=jnp.zeros((n,), jnp.int32),
                     monitor=pathology_monitor.init_state(static.monitor,
                                                          ppo_monitor.empty_batch(static, static.monitor.states)))


def act_noise(static: Static, key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The random numbers one ``act`` consumes from its key: the policy's (Gumbel or normal) and,
    for tampered continuous actions, U(-1, 1) per action component (zeros where unused)."""
    n = static.ppo.num_envs
    noisy = static.attack.active and static.attack.tamper and not static.env.discrete
    k_act, k_tamper = jax.random.split(key) if noisy else (key, key)
    width = static.env.action_dim if not static.env.discrete else 1
    u = (jax.random.uniform(k_tamper, (n, width), jnp.float32, -1.0, 1.0) if noisy
         else jnp.zeros((n, width), jnp.float32))
    return policy.noise(static.net, k_act, n), u


def act(static: Static, dyn: Dyn, params: Any, net_state: Any, obs: jax.Array, attack_state: attack_common.AttackState,
        key: jax.Array, z: jax.Array, pick: jax.Array, noise: tuple[jax.Array, jax.Array] | None = None):
    """The agent-side half of a vector step, shared by JAX and host envs: schedule (from the step's
    draw), trigger, sample, tamper. Returns (obs seen, executed action, log-prob, poisoned mask,
    tampered mask, unit, attack state, sampled action). Values come for the whole rollout after.
    ``noise``: ``act_noise(static, key)`` drawn ahead (the host loop draws a rollout's at once)."""
    a_dyn = dyn.attack
    mask, unit, attack_state = attack_common.schedule(static.attack, a_dyn, attack_state, z, pick)
    if static.attack.active:
        obs = attack_common.trigger(static.attack, a_dyn, obs, mask, unit)
    eps, u = noise if noise is not None else act_noise(static, key)
    action, logp, actor_out = policy.sample_from(static.net, params["actor"], obs, eps, net_state["actor"])
    executed, tampered, attack_state = attack_common.tamper(static.attack, a_dyn, attack_state, mask, unit, action,
                                                            None, uniform=u)
    if static.attack.inner and static.attack.tamper:  # the rule is a number: both share the program
        fresh, _ = policy.log_prob_entropy(static.net, actor_out, executed)
        logp = jnp.where(a_dyn.recompute_logp > 0, fresh, logp)
    return obs, executed, logp, mask, tampered, unit, attack_state, action


def attack_reward(static: Static, dyn: Dyn, mask, unit, executed, reward):
    attack = get_attack(static.attack.kind)
    return attack.reward(static.attack, dyn.attack, mask, unit, executed, reward)


def after_env_step(static: Static, dyn: Dyn, attack_state: attack_common.AttackState, acted, env_reward, raw_reward,
                   done, episodes):
    """The agent-side half after a vector step, shared by JAX and host envs: the attack's reward
    rule and online trackers on the reward PPO learns from (``env_reward``, normalised on PyBullet),
    and episode bookkeeping on the env's own reward. ``acted`` = (mask, unit, executed, sampled),
    ``episodes`` = (return, length per env, finished returns' sum, finished count)."""
    mask, unit, executed, sampled = acted
    ep_ret, ep_len, fin_sum, fin_cnt = episodes
    reward = attack_reward(static, dyn, mask, unit, executed, env_reward)
    ep_ret = ep_ret + raw_reward
    attack_state = get_attack(static.attack.kind).observe(static.attack, dyn.attack, attack_state, mask, unit, sampled,
                                                 env_reward, done, ep_ret)
    ep_len = ep_len + 1
    fin_sum = fin_sum + jnp.sum(jnp.where(done, ep_ret, 0.0))
    fin_cnt = fin_cnt + jnp.sum(done, dtype=jnp.int32)
    ep_ret = jnp.where(done, 0.0, ep_ret)
    ep_len = jnp.where(done, 0, ep_len)
    return reward, attack_state, (ep_ret, ep_len, fin_sum, fin_cnt)


def rollout(static: Static, dyn: Dyn, state: CaseState):
    """num_steps vector steps inside ``lax.scan``; returns (state, Rollout, episode stats).

    Keys and the schedule's draws for all steps are made up front (vectorised), and the values after
    the scan in one batch: per-step work is only the actor, the attack and the env.
    """
    venv = make_vec_env(static.env, static.ppo.num_envs)
    next_key, draws, post_key, step_keys = rollout_keys(static, dyn, state.key)

    def step(carry, xs):
        env_state, obs, attack_state, ep_ret, ep_len, fin_sum, fin_cnt = carry
        k, z, pick = xs
        seen, executed, logp, mask, tampered, unit, attack_state, sampled = act(
            static, dyn, state.params, state.net_state, obs, attack_state, k[0], z, pick)
        env_state, tr = venv.step(k[1], env_state, executed)
        acted = (mask, unit, executed, sampled)
        reward, attack_state, episodes = after_env_step(static, dyn, attack_state, acted, tr.reward,
                                                        tr.reward, tr.terminated | tr.truncated,
                                                        (ep_ret, ep_len, fin_sum, fin_cnt))
        out = Rollout(seen, executed, logp, None, reward, tr.terminated, tr.truncated,
                      tr.final_obs, mask, tampered)
        return (env_state, tr.obs, attack_state, *episodes), out

    carry0 = (state.env_state, state.obs, state.attack, state.ep_return, state.ep_length,
              jnp.zeros((), jnp.float32), jnp.zeros((), jnp.int32))
    carry, traj = jax.lax.scan(step, carry0, (step_keys, draws.z, draws.pick))
    env_state, obs, attack_state, ep_ret, ep_len, fin_sum, fin_cnt = carry
    traj, attack_state = finish_rollout(static, dyn, state, traj, attack_state, post_key)
    state = state._replace(env_state=env_state, obs=obs, key=next_key, attack=attack_state, ep_return=ep_ret,
                           ep_length=ep_len)
    return state, traj, (fin_sum, fin_cnt)


def rollout_keys(static: Static, dyn: Dyn, key: jax.Array):
    """The rollout's key stream, split once: (next run key, schedule draws, post-rollout key,
    (T, 2) per-step keys: actor, env). Both env paths consume it the same way."""
    t = static.ppo.num_steps
    keys = jax.random.split(key, 2 * t + 3)
    draws = attack_common.draw(static.attack, dyn.attack, keys[1], t)
    return keys[0], draws, keys[2], keys[3:].reshape((t, 2) + keys.shape[1:])


def finish_rollout(static: Static, dyn: Dyn, state: CaseState, traj: Rollout, attack_state: attack_common.AttackState,
                   key):
    """V(s_t) of what the agent saw, for all steps in one batched call (the critic is fixed here),
    then a post-rollout attack's tampering (SleeperNets)."""
    traj = traj._replace(value=critic_apply(static.net, state.params["critic"], traj.obs,
                                            state.net_state["critic"]))
    if static.attack.active and static.attack.timing == "post":
        def reevaluate(obs, action):
            out = actor_apply(static.net, state.params["actor"], obs, state.net_state["actor"])
            logp, _ = policy.log_prob_entropy(static.net, out, action)
            return logp, critic_apply(static.net, state.params["critic"], obs, state.net_state["critic"])

        traj, attack_state = get_attack(static.attack.kind).post_rollout(
            static.attack, dyn.attack, attack_state, traj, key, reevaluate, dyn.gamma)
    return traj, attack_state


def apply_step(static: Static, dyn: Dyn, params, opt_state, grads, update):
    """One optimizer step: clip -> Adam -> the interventions' terms (Weight Decay's + wd * theta, 0
    without it) scaled by the annealed learning rate."""
    updates, opt_state = optimizer(static).update(grads, opt_state, params)
    updates = interventions.direction(static.iv, dyn.iv, updates, params)
    lr = learning_rate(static, dyn, update)
    params = jax.tree_util.tree_map(lambda p, u: p - lr * u, params, updates)
    return params, opt_state


def post_update(static: Static, dyn: Dyn, params, ctx: HookContext):
    """The interventions' hooks after each optimizer step (``interventions.apply_hooks``)."""
    return interventions.apply_hooks(static, dyn, params, ctx)


def minibatch_step(static: Static, dyn: Dyn, params, net_state, opt_state, mb: Batch, update, key):
    """Gradient (and the interventions' second looks: SAM's at w + rho g/||g||), optimizer step,
    post-update hooks."""
    loss = lambda p, stats: ppo_loss(static.net, static.ppo, dyn, p, net_state, mb, stats)
    grads, (info, new_state, hiddens) = jax.grad(lambda p: loss(p, True), has_aux=True)(params)

    def again(p):  # the gradient at p on this minibatch, its activations (ReDo scores them)
        g, (_, _, h) = jax.grad(lambda q: loss(q, False), has_aux=True)(p)
        return g, h

    grads, hiddens = interventions.gradient(static.iv, dyn.iv, again, params, grads, hiddens)
    params, opt_state = apply_step(static, dyn, params, opt_state, grads, update)
    params = post_update(static, dyn, params, HookContext(update=update, key=key, actor_hiddens=hiddens))
    return params, new_state, opt_state, info


def update_from_rollout(static: Static, dyn: Dyn, state: CaseState, traj: Rollout, update: jax.Array):
    """GAE, then epochs x minibatches of clipped-PPO steps. ``update`` is the (unbatched) index."""
    ppo, net = static.ppo, static.net
    last_value = critic_apply(net, state.params["critic"], state.obs, state.net_state["critic"])
    final_values = critic_apply(net, state.params["critic"], traj.final_obs, state.net_state["critic"])
    adv, ret = gae(traj.reward, traj.value, last_value, traj.terminated, traj.truncated,
                   final_values, dyn.gamma, dyn.gae_lambda)
    flat = lambda x: x.reshape((ppo.batch_size,) + x.shape[2:])
    batch = Batch(flat(traj.obs), flat(traj.action), flat(traj.logp), flat(traj.value), flat(adv),
                  flat(ret))

    def epoch(carry, xs):
        params, net_state, opt_state = carry
        perm, k_hooks = xs
        shuffled = jax.tree_util.tree_map(
            lambda x: x[perm].reshape((ppo.num_minibatches, ppo.minibatch_size) + x.shape[1:]), batch)
        hook_keys = jax.random.split(k_hooks, ppo.num_minibatches)

        def mb_step(c, xs):
            p, ns, o = c
            mb, k = xs
            p, ns, o, info = minibatch_step(static, dyn, p, ns, o, mb, update, k)
            return (p, ns, o), info

        return jax.lax.scan(mb_step, (params, net_state, opt_state), (shuffled, hook_keys))

    key, k_epochs = jax.random.split(state.key)
    k_perm, k_hooks = jax.vmap(jax.random.split, out_axes=1)(jax.random.split(k_epochs, ppo.update_epochs))
    perms = jax.vmap(lambda k: jax.random.permutation(k, ppo.batch_size))(k_perm)  # one per epoch
    ms = state.monitor
    if static.monitor.enabled:  # epoch 0's first minibatch, before its step
        mb0 = jax.tree_util.tree_map(lambda x: x[perms[0, : ppo.minibatch_size]], batch)
        ms = ppo_monitor.monitor_update(static, dyn, state, mb0, update)
    (params, net_state, opt_state), info = jax.lax.scan(
        epoch, (state.params, state.net_state, state.opt_state), (perms, k_hooks))
    info = jax.tree_util.tree_map(jnp.mean, info)
    state = state._replace(params=params, net_state=net_state, opt_state=opt_state, key=key,
                           update=state.update + 1, monitor=ms)
    return state, info


def train_update(static: Static, dyn: Dyn, state: CaseState, update: jax.Array):
    state, traj, (fin_sum, fin_cnt) = rollout(static, dyn, state)
    state, info = update_from_rollout(static, dyn, state, traj, update)
    info = {**info, "episode_return_sum": fin_sum, "episodes": fin_cnt,
            "poisoned_transitions": jnp.sum(traj.poisoned, dtype=jnp.int32),
            "tampered_transitions": jnp.sum(traj.tampered, dtype=jnp.int32)}
    return state, info


def chunk(static: Static, dyn: Dyn, state: CaseState, update0: jax.Array):
    """K PPO updates in one ``lax.scan``; metrics come back stacked (K,).

    ``update0`` (the index of the chunk's first update) is passed unbatched when seeds are vmapped,
    so schedule gates (learning-rate annealing, ReDo and S&P bursts) stay real conditionals.
    """
    updates = update0 + jnp.arange(static.updates_per_chunk, dtype=jnp.int32)
    return jax.lax.scan(lambda s, u: train_update(static, dyn, s, u), state, updates)
