"""PPO's maths on arrays, apart from any network or env: generalised advantage estimation and the
clipped surrogate and value losses (with the log-ratio cap that keeps a near-deterministic provider
finite under TM-Post). ``ppo.py`` calls them; tests pin them against plain loops."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


def gae(rewards, values, last_value, terminated, truncated, final_values, gamma, lam):
    """Generalised advantage estimation over (T, N) arrays.

    Terminated steps do not bootstrap; truncated steps bootstrap from V(final observation), and the
    advantage recursion stops at every episode end.
    """
    done = jnp.logical_or(terminated, truncated)
    next_values = jnp.concatenate([values[1:], last_value[None]], axis=0)
    boot = jnp.where(done, 0.0, next_values) + jnp.where(truncated, final_values, 0.0)
    delta = rewards + gamma * boot - values
    cont = 1.0 - done.astype(jnp.float32)

    def back(adv_next, x):
        d, c = x
        adv = d + gamma * lam * c * adv_next
        return adv, adv

    _, adv = jax.lax.scan(back, jnp.zeros_like(last_value), (delta, cont), reverse=True)
    return adv, adv + values


LOGRATIO_MAX = 20.0  # the PPO ratio's log is capped here (``clipped_losses``)


class Batch(NamedTuple):
    """One minibatch of a rollout: what the loss reads per transition."""

    obs: jax.Array
    action: jax.Array
    logp: jax.Array
    value: jax.Array
    advantage: jax.Array
    ret: jax.Array


def clipped_losses(logp, old_logp, advantage, value, old_value, ret, clip_coef, norm_adv: bool,
                   clip_vloss: bool):
    """PPO's clipped surrogate and (clipped) value loss on one minibatch.

    pg = mean(max(-A r, -A clip(r, 1-c, 1+c))), r = exp(logp - old_logp), A normalised per
    minibatch; v = 0.5 mean(max((V-R)^2, (V_old + clip(V-V_old, -c, c) - R)^2)).

    The log-ratio's value is capped at ``LOGRATIO_MAX`` before ``exp``, its gradient kept: in
    float32 exp overflows past 88, and a near-deterministic Gaussian policy (a trained provider under
    TM-Post) moving its mean toward a tampered a† whose stored log-prob is a†'s own gets there within
    a few minibatches; -A r is then inf and every parameter NaN. The cap binds only where the ratio
    exceeds e^20; there that transition dominates the gradient either way, and after the global-norm
    clip the step is its direction at the clip's length, as in exact arithmetic. Below the cap the
    value and the gradient are the plain formula's, bit for bit.
    """
    raw = logp - old_logp
    logratio = raw - jax.lax.stop_gradient(jnp.maximum(raw - LOGRATIO_MAX, 0.0))
    ratio = jnp.exp(logratio)
    adv = advantage
    if norm_adv:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    pg1 = -adv * ratio
    pg2 = -adv * jnp.clip(ratio, 1.0 - clip_coef, 1.0 + clip_coef)
    pg_loss = jnp.maximum(pg1, pg2).mean()
    v_unclipped = (value - ret) ** 2
    if clip_vloss:
        v_clipped = old_value + jnp.clip(value - old_value, -clip_coef, clip_coef)
        v_loss = 0.5 * jnp.maximum(v_unclipped, (v_clipped - ret) ** 2).mean()
    else:
        v_loss = 0.5 * v_unclipped.mean()
    approx_kl = ((ratio - 1.0) - logratio).mean()
    clipfrac = (jnp.abs(ratio - 1.0) > clip_coef).astype(jnp.float32).mean()
    return pg_loss, v_loss, approx_kl, clipfrac
