"""PPO's objective, apart from any env: generalised advantage estimation, the clipped surrogate and
value losses (with the log-ratio cap that keeps a near-deterministic provider finite under TM-Post)
and a minibatch's total loss under the networks. ``ppo.py`` and the monitor call them; tests pin
them against plain loops."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from plasticity_backdoor import policy
from plasticity_backdoor.config import PPOConfig
from plasticity_backdoor.nets import NetConfig, actor_forward, critic_forward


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


def ppo_loss(net: NetConfig, ppo: PPOConfig, dyn: Any, params: Any, net_state: Any, mb: Batch,
             update_stats: bool = True):
    """Total loss = pg - ent_coef * entropy + vf_coef * v. Returns (loss, (info, new net_state,
    actor hiddens)). Only this forward advances SpectralNorm's power iteration (``update_stats``);
    SAM's perturbed pass runs with it off."""
    out, log_std, hiddens, a_state = actor_forward(net, params["actor"], mb.obs, net_state["actor"],
                                                    update_stats=update_stats)
    value, c_state = critic_forward(net, params["critic"], mb.obs, net_state["critic"],
                                    update_stats=update_stats)
    logp, entropy = policy.log_prob_entropy(net, (out, log_std), mb.action)
    pg_loss, v_loss, approx_kl, clipfrac = clipped_losses(
        logp, mb.logp, mb.advantage, value, mb.value, mb.ret, dyn.clip_coef, ppo.norm_adv,
        ppo.clip_vloss)
    ent = entropy.mean()
    loss = pg_loss - dyn.ent_coef * ent + dyn.vf_coef * v_loss
    info = {"pg_loss": pg_loss, "v_loss": v_loss, "entropy": ent, "approx_kl": approx_kl,
            "clipfrac": clipfrac}
    return loss, (info, {"actor": a_state, "critic": c_state}, hiddens)
