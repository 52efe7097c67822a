"""BadRL with trigger optimisation (the paper's ablation): keep d and a†, pick the trigger value
v* = argmax over a grid on [lo, hi] of the clean agent's mean log pi(a†|s[d<-v]) over clean states
(continuous actions: -||mu(s[d<-v]) - a†||), then run BadRL unchanged with v*. The clean agent is
trained on demand (same env and budget, no attack, no intervention)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from plasticity_backdoor.attacks.badrl import BadRL


def search_trigger(objective, states: jax.Array, dim: int, lo: float, hi: float, points: int):
    """Grid search: returns (v*, grid, scores) with scores[i] = mean objective(s[d <- grid[i]])."""
    grid = jnp.linspace(lo, hi, points)

    def score(v):
        return jnp.mean(objective(states.at[:, dim].set(v)))

    scores = jax.vmap(score)(grid)
    return grid[jnp.argmax(scores)], grid, scores


def search_range(value: float, lo: float | None, hi: float | None) -> tuple[float, float]:
    if lo is not None and hi is not None:
        return float(lo), float(hi)
    half = 10.0 * max(abs(value), 1.0)
    return value - half, value + half


class BadRLTO(BadRL):
    name = "badrl-to"
    reward_note = BadRL.reward_note + "; trigger value optimised on a clean agent"
    needs_clean_agent = True

    def prepare(self, cfg, states, actor):
        """Each unit's v* per seed, on that seed's clean states and actor; the records say the
        values found and the ranges searched."""
        n = len(states)
        values = np.zeros((n, len(cfg.task.units)), np.float32)
        ranges = []
        for b, u in enumerate(cfg.task.units):
            lo, hi = search_range(u.value, cfg.attack.to_lo, cfg.attack.to_hi)
            ranges.append([lo, hi])
            target = jnp.asarray(u.target, jnp.float32)
            for i in range(n):
                out_of = actor(i)

                def objective(obs, out_of=out_of, target=target):
                    out = out_of(obs)
                    if cfg.env.discrete:
                        return jax.nn.log_softmax(out, axis=-1)[:, int(target[0])]
                    return -jnp.linalg.norm(out - target, axis=-1)

                v, _, _ = search_trigger(objective, jnp.asarray(states[i]), u.dim, lo, hi, cfg.attack.to_points)
                values[i, b] = float(v)
        return values, [{"trigger_values": values[i].tolist(), "search_ranges": ranges} for i in range(n)]
