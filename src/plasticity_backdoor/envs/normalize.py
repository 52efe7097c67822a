"""Observation and reward normalisation of the PyBullet tasks, as pure JAX functions.

The reference wraps each env in NormalizeObservation, an observation clip of +-10, NormalizeReward
and a reward clip of +-10 (gym's running mean/variance with the parallel-variance update, eps 1e-8,
initial count 1e-4). Gymnasium's vector wrappers only accept next-step autoreset, while PPO here
needs same-step autoreset for the final observation; and the statistics belong to the agent: they
are saved with a released checkpoint, frozen during evaluation and kept per seed. So they live in
the case state and are updated inside the jitted host step, one batch of N envs at a time.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

EPS = 1e-8
REWARD_CLIP = 10.0


class Moments(NamedTuple):
    mean: jax.Array
    var: jax.Array
    count: jax.Array


class NormState(NamedTuple):
    """Running statistics of observations and of the discounted return, plus that return per env."""

    obs: Moments
    ret: Moments
    acc_return: jax.Array  # (N,) discounted return of the running episodes
    prev_done: jax.Array  # (N,) the previous step ended an episode: its return starts afresh


def init(obs_dim: int, num_envs: int) -> NormState:
    m = lambda shape: Moments(jnp.zeros(shape, jnp.float32), jnp.ones(shape, jnp.float32),
                              jnp.asarray(1e-4, jnp.float32))
    return NormState(m((obs_dim,)), m(()), jnp.zeros((num_envs,), jnp.float32), jnp.zeros((num_envs,), bool))


def update(m: Moments, batch: jax.Array) -> Moments:
    """Merge a batch (leading axis) into the running moments (Chan et al.'s parallel update)."""
    b_mean, b_var = jnp.mean(batch, axis=0), jnp.var(batch, axis=0)
    b_count = jnp.asarray(batch.shape[0], jnp.float32)
    delta = b_mean - m.mean
    total = m.count + b_count
    mean = m.mean + delta * b_count / total
    m2 = m.var * m.count + b_var * b_count + jnp.square(delta) * m.count * b_count / total
    return Moments(mean, m2 / total, total)


def scale_obs(m: Moments, obs: jax.Array, clip: float) -> jax.Array:
    return jnp.clip((obs - m.mean) / jnp.sqrt(m.var + EPS), -clip, clip)


def observe(ns: NormState, obs: jax.Array, clip: float, learn: bool = True) -> tuple[NormState, jax.Array]:
    """Normalise a batch of observations (N, D), first adding it to the statistics when ``learn``."""
    stats = update(ns.obs, obs) if learn else ns.obs
    return ns._replace(obs=stats), scale_obs(stats, obs, clip)


def reward(ns: NormState, r: jax.Array, done: jax.Array, gamma: jax.Array) -> tuple[NormState, jax.Array]:
    """Scale rewards by the running std of the discounted return (not centred), then clip to +-10.
    With same-step autoreset a new episode's return starts on the step after the one that ended."""
    acc = ns.acc_return * gamma * (1.0 - ns.prev_done.astype(jnp.float32)) + r
    ret = update(ns.ret, acc)
    scaled = jnp.clip(r / jnp.sqrt(ret.var + EPS), -REWARD_CLIP, REWARD_CLIP)
    return ns._replace(ret=ret, acc_return=acc, prev_done=done), scaled
