"""Where a PPO update's time goes on CartPole Task0 (TrojDRL): the 128-step rollout vs the
epochs x minibatches update, per intervention, in milliseconds (compilation excluded).

    python benchmarks/profile_update.py none layer_norm sam
"""

from __future__ import annotations

import sys
import time

import jax
import jax.numpy as jnp

from plasticity_backdoor import attacks, interventions, registry
from plasticity_backdoor.algos import ppo
from plasticity_backdoor.config import CaseConfig


def profile(spec: str, repeats: int = 100) -> tuple[float, float]:
    env = registry.env_spec("CartPole-v1")
    cfg = CaseConfig(env=env, task=registry.task(0), attack=attacks.make_config("trojdrl", env),
                     intervention=interventions.config(spec), total_timesteps=1024 * 100)
    static, dyn = ppo.make_static(cfg, 1), ppo.make_dyn(cfg)
    state = ppo.init(static, dyn, jax.random.PRNGKey(0))
    roll = jax.jit(lambda s: ppo.rollout(static, dyn, s))
    upd = jax.jit(lambda s, tr: ppo.update_from_rollout(static, dyn, s, tr, jnp.int32(1)))
    after, traj, _ = roll(state)
    jax.block_until_ready(upd(after, traj))
    t = time.perf_counter()
    for _ in range(repeats):
        out = roll(state)
    jax.block_until_ready(out)
    t_roll = (time.perf_counter() - t) / repeats
    t = time.perf_counter()
    for _ in range(repeats):
        out = upd(after, traj)
    jax.block_until_ready(out)
    return 1e3 * t_roll, 1e3 * (time.perf_counter() - t) / repeats


if __name__ == "__main__":
    for spec in sys.argv[1:] or ["none"]:
        r, u = profile(spec)
        print(f"{spec:16s} rollout {r:6.2f} ms  update {u:6.2f} ms  total {r + u:6.2f} ms")
