"""DDPG's pathology monitor, on the attacked agent's actor (the target learner): on sampled updates
its loss -Q(s, mu(s)) is measured on the update's batch and on a fixed probe (sharpness, dormant
units, the per-state gradients' cosines, the weights), and written at the monitor's slot. It reads
the run and never changes it. ``static``, ``dyn`` and ``state`` are ``ddpg``'s (this module sits
below it)."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from plasticity_backdoor.algos.ddpg_nets import Actor, Critic, apply_net, critic_input
from plasticity_backdoor.metrics import monitor as pathology_monitor
from plasticity_backdoor.metrics import pathologies


def _q_of_actor(static: Any, state: Any, body: dict, obs: dict, act: dict) -> tuple[jax.Array, tuple]:
    """(Q(s, mu_body(s)) per state, the actor's hiddens) for the target learner, with the
    critic it has now; the other agents' actions are the stored ones (MADDPG)."""
    i = static.spec.target
    me = state.learners[static.spec.learners.index(i)]
    actor = {**me.params["actor"], "mlp": body}
    (a, hiddens), _ = apply_net(Actor(static.actor_net(i)), actor, me.net_state["actor"], obs[i])
    q, _ = apply_net(Critic(static.critic_net(i)), me.params["critic"], me.net_state["critic"],
                  critic_input(static, i, obs, {**act, i: a}))
    return q, hiddens


def _measure(static: Any, dyn: Any, state: Any, batch: dict, key: jax.Array):
    """The batch's pathologies of the target's actor loss -Q(s, mu(s)): sharpness (top Hessian
    eigenvalue over the batch, or its first ``sharpness_states``), dormant units, and the cosines of
    the first ``states`` per-state gradients with one state triggered."""
    m, i = static.monitor, static.spec.target
    body = state.learners[static.spec.learners.index(i)].params["actor"]["mlp"]
    cut = (lambda x: x[: m.sharpness_states]) if m.sharpness_states else (lambda x: x)
    hb = {k: {j: cut(v) for j, v in d.items()} for k, d in batch.items() if k in ("obs", "act")}
    actor_loss = lambda b: -jnp.mean(_q_of_actor(static, state, b, hb["obs"], hb["act"])[0])
    sharp = pathologies.sharpness(actor_loss, body, key, m.iters, m.sharpness_tol)
    _, hiddens = _q_of_actor(static, state, body, batch["obs"], batch["act"])
    sub = {k: {j: v[: m.states] for j, v in d.items()} for k, d in batch.items() if k in ("obs", "act")}
    sub["obs"][i] = sub["obs"][i].at[m.trigger_index, dyn.attack.dims[0]].set(dyn.attack.values[0])

    def one(obs, act):
        add = lambda d: {j: v[None] for j, v in d.items()}
        return jax.grad(lambda b: -_q_of_actor(static, state, b, add(obs), add(act))[0][0])(body)

    c = pathologies.cosine_matrix(jax.vmap(one)(sub["obs"], sub["act"]))
    return {"sharpness": sharp.value, "sharpness_residual": sharp.residual, "sharpness_iters": sharp.iterations,
            "dormant_ratio": pathologies.dormant_ratio(hiddens, m.tau),
            **pathologies.matrix_summary(c, m.trigger_index)}, c


def monitor_sample(static: Any, dyn: Any, state: Any, batch: dict, slot: jax.Array, key: jax.Array) -> Any:
    """Measure the target's actor on this update's batch and on the fixed probe (the first
    ``states`` transitions of the first sampled batch), and record them at ``slot``."""
    m, spec = static.monitor, static.spec
    ms = state.monitor
    first = {"obs": tuple(batch["obs"][j][: m.states] for j in spec.learners),
             "act": tuple(batch["act"][j][: m.states] for j in spec.learners)}
    probe = jax.tree_util.tree_map(lambda p, f: jnp.where(slot == 0, f, p), ms.probe, first)
    as_batch = {"obs": dict(zip(spec.learners, probe["obs"], strict=True)),
                "act": dict(zip(spec.learners, probe["act"], strict=True))}
    k1, k2 = jax.random.split(key)
    vals, c = _measure(static, dyn, state, batch, k1)
    pvals, cp = _measure(static, dyn, state, as_batch, k2)
    me = state.learners[spec.learners.index(spec.target)]
    params = pathology_monitor.measure_params(static.actor_net(spec.target), me.params["actor"], me.net_state["actor"])
    values = {**params,
              **vals, **{f"{k}_probe": v for k, v in pvals.items()}}
    values = {k: v.astype(jnp.float32) for k, v in values.items()}
    return state._replace(monitor=pathology_monitor.record(m, ms._replace(probe=probe), slot, values, c, cp))
