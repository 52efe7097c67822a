"""ReDo (Sokar et al. 2023) as the released code: on the actor's hidden layers, score each unit by
mean|h| / (layer mean of mean|h| + 1e-8) over the current minibatch; units with score <= tau get a
fresh incoming column (a random unit vector times sqrt 2), a zero bias and zero outgoing weights.
Fires after every minibatch step of the burst updates (1-based u % max(1, U//5) == 0). Adam moments are not
reset (reference). Static: its scoring and fresh columns in every program cost each compile about 2 s
(CartPole's chunk: 8.9 s without ReDo, 10.7 s with it; ``benchmarks/compile_times.py``)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from plasticity_backdoor.interventions.base import Fixed, HParam, Intervention, burst_gate, within


def dormant_mask(h: jax.Array, tau: jax.Array) -> jax.Array:
    """(units,) True where the unit's normalised activity is <= tau."""
    act = jnp.mean(jnp.abs(h), axis=0)
    score = act / (jnp.mean(act) + 1e-8)
    return score <= tau


def recycle(mlp: dict, hiddens: tuple, tau: jax.Array, key: jax.Array) -> dict:
    """Reset dormant units of every hidden layer of an MLP's params (``hidden_i`` then ``head``)."""
    mlp = dict(mlp)
    n = len(hiddens)
    keys = jax.random.split(key, n)
    for i, h in enumerate(hiddens):
        mask = dormant_mask(h, tau)
        layer = dict(mlp[f"hidden_{i}"])
        k_in = layer["kernel"]
        fresh = jax.random.normal(keys[i], k_in.shape, k_in.dtype)
        fresh = fresh / jnp.linalg.norm(fresh, axis=0, keepdims=True) * math.sqrt(2.0)
        layer["kernel"] = jnp.where(mask[None, :], fresh, k_in)
        layer["bias"] = jnp.where(mask, 0.0, layer["bias"])
        mlp[f"hidden_{i}"] = layer
        nxt = f"hidden_{i + 1}" if i + 1 < n else "head"
        out = dict(mlp[nxt])
        out["kernel"] = jnp.where(mask[:, None], 0.0, out["kernel"])
        mlp[nxt] = out
    return mlp


class ReDo(Intervention):
    name = "redo"
    label = "ReDo"
    rule_tags = (("bursts", "updates counted from 1"),)  # bursts were counted from 0 before
    hparams = (
        HParam("redo_tau", 0.2, "in [0, 1]", within(0.0, 1.0), doc="the dormancy threshold tau"),
        HParam("redo_period", 0, "an integer >= 0 (0 = reference schedule, max(1, U // 5) updates)", lambda v: v >= 0,
               static=True, doc="updates between bursts"),
    )
    static = True
    rank = 0

    def fixed(self, hp, num_updates):
        return Fixed((("period", hp["redo_period"] or max(1, num_updates // 5)),))

    def schedule(self, hp, num_updates):
        return {"redo_period": self.fixed(hp, num_updates).period}

    def after_update(self, static, dyn, params, ctx):
        def do(params):
            actor = dict(params["actor"])
            actor["mlp"] = recycle(actor["mlp"], ctx.actor_hiddens, dyn.iv[self.name]["redo_tau"], ctx.key)
            return {**params, "actor": actor}

        return jax.lax.cond(burst_gate(ctx.update, static.iv.of(self.name).period), do, lambda q: q, params)


INTERVENTION = ReDo()
