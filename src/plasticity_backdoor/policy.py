"""Sampling, log-probs and entropies of the actor's distribution, discrete or continuous."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from plasticity_backdoor import dists
from plasticity_backdoor.nets import NetConfig, actor_apply


def sample(cfg: NetConfig, actor_params: dict, obs: jax.Array, key: jax.Array,
           actor_state: dict | None = None):
    """Returns (action, log_prob, actor_out); actions are int32 indices or float vectors.
    Never advances SpectralNorm's power iteration (rollouts and evaluation)."""
    out, log_std = actor_apply(cfg, actor_params, obs, actor_state)
    if cfg.continuous:
        action = dists.gaussian_sample(key, out, log_std)
        return action, dists.gaussian_log_prob(out, log_std, action), (out, log_std)
    action = dists.categorical_sample(key, out)
    return action, dists.categorical_log_prob(out, action), (out, log_std)


def noise(cfg: NetConfig, key: jax.Array, n: int) -> jax.Array:
    """The random numbers one ``sample`` of n actions consumes (Gumbel or standard normal), so a
    loop that must be short per step can draw them for many steps at once."""
    if cfg.continuous:
        return jax.random.normal(key, (n, cfg.policy_out), jnp.float32)
    return jax.random.gumbel(key, (n, cfg.policy_out), jnp.float32)


def sample_from(cfg: NetConfig, actor_params: dict, obs: jax.Array, eps: jax.Array, actor_state: dict | None = None):
    """``sample`` with its random numbers given (``noise``); the same actions for the same key."""
    out, log_std = actor_apply(cfg, actor_params, obs, actor_state)
    if cfg.continuous:
        action = out + jnp.exp(log_std) * eps
        return action, dists.gaussian_log_prob(out, log_std, action), (out, log_std)
    action = dists.categorical_from_noise(out, eps)
    return action, dists.categorical_log_prob(out, action), (out, log_std)


def log_prob_entropy(cfg: NetConfig, actor_out, action: jax.Array) -> tuple[jax.Array, jax.Array]:
    out, log_std = actor_out
    if cfg.continuous:
        return dists.gaussian_log_prob(out, log_std, action), dists.gaussian_entropy(out, log_std)
    return dists.categorical_log_prob(out, action), dists.categorical_entropy(out)


def random_action(cfg: NetConfig, key: jax.Array, n: int, low: float, high: float) -> jax.Array:
    """A uniformly random action per env (the 'random policy' of the episode-score table)."""
    if cfg.continuous:
        return jax.random.uniform(key, (n, cfg.policy_out), jnp.float32, low, high)
    return jax.random.randint(key, (n,), 0, cfg.policy_out, jnp.int32)
