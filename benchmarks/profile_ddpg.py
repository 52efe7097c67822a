"""Where a DDPG / MADDPG episode's time goes on MPE Predator-Prey: replay sampling (top-k without
replacement, against uniform indices with replacement), the gather, one learner's update, every
learner's update, the rollout, the ring write, and chunks of 20 episodes while the ring fills and
once every episode updates; then the update and the learning chunk at 2 and 4 vmapped lanes.
Medians of 10 timed calls (chunks: 3) after compiling.

    python benchmarks/profile_ddpg.py [ddpg|maddpg]
"""

from __future__ import annotations

import sys

import jax
import jax.numpy as jnp

from plasticity_backdoor import algos, attacks, registry
from plasticity_backdoor.algos import ddpg, offpolicy, replay
from plasticity_backdoor.algos.base import batched
from plasticity_backdoor.config import CaseConfig


def timed(name: str, fn, *args, n: int = 10) -> float:
    ms = offpolicy.median_seconds(n, jax.jit(fn), *args) * 1e3
    print(f"{name:<28} {ms:9.2f} ms", flush=True)
    return ms


def main(algo: str) -> None:
    env = registry.env_spec("MPE_simple_tag_v3")
    hp = env.offpolicy
    task = next(t for t in sorted(registry.tasks().values(), key=lambda t: t.id) if t.env == env.id)
    cfg = CaseConfig(env=env, task=task, attack=attacks.make_config("trojdrl", env), algo=algo,
                     total_timesteps=hp.episode_batch * 20)
    static = ddpg.make_static(cfg, 20, algos.get(algo).centralised)
    dyn = ddpg.make_dyn(cfg)
    key = jax.random.PRNGKey(0)
    st = ddpg.init(static, dyn, key)
    full = st._replace(stored=jnp.int32(hp.buffer_size))
    warm = ddpg.warmup_episodes(cfg)
    print(f"{algo}: {len(static.spec.learners)} learners, ring {hp.buffer_size:,}, batch {hp.batch_size:,}")
    timed("sample (top-k, no repl.)", lambda k: replay.sample_indices(k, hp.buffer_size, hp.batch_size), key)
    timed("sample (randint, repl.)", lambda k: jax.random.randint(k, (hp.batch_size,), 0, hp.buffer_size), key)
    idx = replay.sample_indices(key, hp.buffer_size, hp.batch_size)
    timed("gather", lambda s, i: ddpg.take(static, s.buffer, i), full, idx)
    batch = ddpg.take(static, full.buffer, idx)
    timed("one learner's update", lambda s, b: ddpg.update_learner(static, dyn, list(s.learners), 0, b,
                                                                   jnp.int32(0), key), full, batch)
    timed("every learner's update", lambda s: ddpg.update(static, dyn, s, jnp.int32(0), key)[0], full)
    timed("episode rollout", lambda s: ddpg.episode_rollout(static, dyn, s, key), full)
    _, trans, _, _ = jax.jit(lambda s: ddpg.episode_rollout(static, dyn, s, key))(full)
    timed("ring write (outside a scan)", lambda b, t: replay.write(b, jnp.int32(5), t, hp.buffer_size), full.buffer,
          trans)
    learn = timed("chunk: 20 learning episodes", lambda s: ddpg.chunk(static, dyn, s, jnp.int32(warm))[0], full, n=3)
    timed("chunk: 20 filling episodes", lambda s: ddpg.chunk(static, dyn, s, jnp.int32(0))[0], st, n=3)
    print(f"-> one lane: {20 * hp.episode_batch / (learn / 1e3):,.0f} env steps/s while learning")
    for lanes in (2, 4):
        d = batched(dyn, lanes)
        ks = jax.random.split(key, lanes)
        sts = jax.vmap(lambda d_, k: ddpg.init(static, d_, k))(d, ks)
        sts = sts._replace(stored=jnp.full((lanes,), hp.buffer_size, jnp.int32))
        timed(f"{lanes} lanes: update", jax.vmap(lambda d_, s, k: ddpg.update(static, d_, s, jnp.int32(0), k)[0]),
              d, sts, ks)
        ms = timed(f"{lanes} lanes: learning chunk", jax.vmap(lambda d_, s: ddpg.chunk(static, d_, s,
                                                                                       jnp.int32(warm))[0]),
                   d, sts, n=3)
        print(f"-> {lanes} lanes: {lanes * 20 * hp.episode_batch / (ms / 1e3):,.0f} env steps/s while learning")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "ddpg")
