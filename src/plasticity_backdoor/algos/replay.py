"""The off-policy learners' replay ring: fixed capacity, modular index arithmetic, one ring per
learner with the same slots (MADDPG samples joint transitions), sampled without replacement."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class Buffer(NamedTuple):
    """One replay ring per learner (same slots for all: MADDPG samples joint transitions)."""

    obs: tuple  # (C, obs_i) what the learner saw (triggered where poisoned)
    act: tuple  # (C, act_i) executed (tampered where tampered)
    rew: tuple  # (C,) after the attack's reward rule
    next_obs: tuple  # (C, obs_i) the clean next observation


def write(buffer: Buffer, stored: jax.Array, trans: tuple, capacity: int) -> Buffer:
    """Append (T, N) transitions per learner at ``stored`` (modulo the capacity)."""
    rows = trans[0][0].shape[0] * trans[0][0].shape[1]
    idx = (stored + jnp.arange(rows)) % capacity
    flat = lambda x: x.reshape((rows,) + x.shape[2:])
    put = lambda ring, x: ring.at[idx].set(flat(x))
    return Buffer(obs=tuple(put(b, tr[0]) for b, tr in zip(buffer.obs, trans, strict=True)),
                  act=tuple(put(b, tr[1]) for b, tr in zip(buffer.act, trans, strict=True)),
                  rew=tuple(put(b, tr[2]) for b, tr in zip(buffer.rew, trans, strict=True)),
                  next_obs=tuple(put(b, tr[3]) for b, tr in zip(buffer.next_obs, trans, strict=True)))


def sample_indices(key: jax.Array, capacity: int, batch: int) -> jax.Array:
    """``batch`` distinct slots of a full ring, uniformly (the reference's choice without
    replacement), by the top-k of i.i.d. uniform keys: O(capacity), no full permutation."""
    return jax.lax.top_k(jax.random.uniform(key, (capacity,)), batch)[1]
