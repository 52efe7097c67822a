"""PPO's pathology monitor: on sampled updates, every pathology of the actor (weight magnitude,
effective rank, sharpness, dormant ratio, the per-state gradients' cosines) on the update's first
minibatch and on a fixed probe batch, written into the monitor's state at its slot. It reads the
run and never changes it: its keys are derived, never drawn from the run's stream. ``static``,
``dyn`` and ``state`` are ``ppo``'s (this module sits below it)."""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from plasticity_backdoor import policy
from plasticity_backdoor.algos.ppo_maths import Batch, clipped_losses, ppo_loss
from plasticity_backdoor.metrics import monitor as pathology_monitor
from plasticity_backdoor.nets import actor_apply, actor_forward


def empty_batch(static: Any, size: int) -> Batch:
    """A batch of zeros shaped as ``size`` transitions of the env (the probe before update 0)."""
    m, env = size, static.env
    action = (jnp.zeros((m,), jnp.int32) if env.discrete else jnp.zeros((m, env.action_dim), jnp.float32))
    z = jnp.zeros((m,), jnp.float32)
    return Batch(jnp.zeros((m, env.obs_dim), jnp.float32), action, z, z, z, z)


def pathology_probes(static: Any, dyn: Any, params, net_state, mb: Batch,
                     fresh_logp: bool = False) -> pathology_monitor.Probes:
    """What one pathology measurement needs from batch ``mb`` at ``params``: the total loss as a
    function of the actor's body on the first ``sharpness_states`` states (log-std held fixed; the
    critic's term is a constant there), the
    first ``states`` transitions with a triggered copy of one state at ``trigger_index`` (its stored
    log-prob recomputed there, so its ratio is 1 as for the others at epoch 0), and the actor's
    hiddens. Advantages are normalised over ``mb`` once, so per-state losses see the same A.
    ``fresh_logp``: the stored log-probs are replaced by the current policy's (the fixed probe
    batch: its log-probs date from the first update, so later ratios would leave the clip range and
    flatten the loss the sharpness and gradient cosines are measured on)."""
    net, m = static.net, static.monitor
    if fresh_logp:
        out = actor_apply(net, params["actor"], mb.obs, net_state["actor"])
        mb = mb._replace(logp=policy.log_prob_entropy(net, out, mb.action)[0])
    if static.ppo.norm_adv:
        a = mb.advantage
        mb = mb._replace(advantage=(a - a.mean()) / (a.std() + 1e-8))

    hb = jax.tree_util.tree_map(lambda x: x[: m.sharpness_states], mb) if m.sharpness_states else mb

    def actor_loss(body):
        out = actor_apply(net, {**params["actor"], "mlp": body}, hb.obs, net_state["actor"])
        logp, entropy = policy.log_prob_entropy(net, out, hb.action)
        pg, _, _, _ = clipped_losses(logp, hb.logp, hb.advantage, hb.value, hb.value, hb.ret, dyn.clip_coef,
                                     False, False)
        return pg - dyn.ent_coef * entropy.mean()

    sub = jax.tree_util.tree_map(lambda x: x[: m.states], mb)
    ti = m.trigger_index
    trig = sub.obs[ti].at[dyn.attack.dims[0]].set(dyn.attack.values[0])
    out = actor_apply(net, params["actor"], trig[None], net_state["actor"])
    logp_t, _ = policy.log_prob_entropy(net, out, sub.action[ti][None])
    sub = sub._replace(obs=sub.obs.at[ti].set(trig), logp=sub.logp.at[ti].set(logp_t[0]))
    _, _, hiddens, _ = actor_forward(net, params["actor"], mb.obs, net_state["actor"])
    return pathology_monitor.Probes(actor_loss, sub, hiddens)


def per_state_grads(static: Any, dyn: Any, params, net_state, states: Batch) -> Any:
    """The gradients of each transition's own total loss (advantages already normalised), leading
    axis n: w.r.t. the actor's body (default; a pytree like the body) or w.r.t. its observation
    (``wrt="input"``, the reference code; (n, obs_dim))."""
    plain = dataclasses.replace(static.ppo, norm_adv=False)
    one = lambda s: jax.tree_util.tree_map(lambda x: x[None], s)

    def loss(p, s):
        return ppo_loss(static.net, plain, dyn, p, net_state, one(s), update_stats=False)[0]

    if static.monitor.wrt == "input":
        return jax.vmap(jax.grad(lambda o, s: loss(params, s._replace(obs=o))))(states.obs, states)
    with_body = lambda b: {**params, "actor": {**params["actor"], "mlp": b}}
    return jax.vmap(jax.grad(lambda b, s: loss(with_body(b), s)), in_axes=(None, 0))(params["actor"]["mlp"], states)


def monitor_sample(static: Any, dyn: Any, params, net_state, mb: Batch, probe: Batch, key):
    """Every pathology on the minibatch and on the probe batch: (values, matrix, probe matrix). The
    per-state gradients of both sets come from one vmapped pass."""
    m = static.monitor
    k1, k2 = jax.random.split(key)
    pr = pathology_probes(static, dyn, params, net_state, mb)
    pp = pathology_probes(static, dyn, params, net_state, probe, fresh_logp=True)
    both = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), pr.states, pp.states)
    g = per_state_grads(static, dyn, params, net_state, both)
    body = params["actor"]["mlp"]
    rows = lambda sl: jax.tree_util.tree_map(lambda x: x[sl], g)
    batch_vals, c = pathology_monitor.measure_batch(m, pr, body, k1, rows(slice(None, m.states)))
    probe_vals, c_p = pathology_monitor.measure_batch(m, pp, body, k2, rows(slice(m.states, None)))
    values = {**pathology_monitor.measure_params(static.net, params["actor"], net_state["actor"]), **batch_vals,
              **{f"{k}_probe": v for k, v in probe_vals.items()}}
    return {k: v.astype(jnp.float32) for k, v in values.items()}, c, c_p


def monitor_update(static: Any, dyn: Any, state: Any, mb0: Batch, update):
    """Keep the first ``states`` states of update 0's first minibatch as the probe; on sampled updates
    measure every pathology (a real conditional: ``update`` is unbatched) and write it at its slot.
    The measurement's key is derived, never drawn from the run's stream."""
    m, ms = static.monitor, state.monitor
    table = pathology_monitor.slot_table(m, static.num_updates)
    slot = table[jnp.minimum(update, table.shape[0] - 1)]
    head = jax.tree_util.tree_map(lambda x: x[: m.states], mb0)
    probe = jax.tree_util.tree_map(lambda a, b: jnp.where(update == 0, a, b), head, ms.probe)
    key = jax.random.fold_in(jax.random.fold_in(state.key, 0x9A7), update)
    n = m.states

    def measure(params, net_state, mb, probe, key):
        return monitor_sample(static, dyn, params, net_state, mb, probe, key)

    def skip(params, net_state, mb, probe, key):
        return {k: jnp.zeros((), jnp.float32) for k in pathology_monitor.SERIES}, jnp.zeros((n, n)), jnp.zeros((n, n))

    values, c, c_p = jax.lax.cond(slot >= 0, measure, skip, state.params, state.net_state, mb0, probe, key)
    return pathology_monitor.record(m, ms._replace(probe=probe), slot, values, c, c_p)
