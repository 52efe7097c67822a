"""Where a DDPG / MADDPG episode's time goes on MPE Predator-Prey: replay sampling (top-k without
replacement, against uniform indices with replacement), the gather, one learner's update, every
learner's update, the rollout, the ring write, and chunks of 20 episodes while the ring fills and
once every episode updates; then the update and the learning chunk at 2 and 4 vmapped lanes.
Medians of 10 timed calls (chunks: 3) after compiling.

Last, UNIDOOR's learning phase at 3 lanes (a study's batch) as the study loop drives it, before and
after the loop ran longer chunks between the controller's calls: one episode a call with the state
copied in and out (before) against chunks of ``offpolicy.FREE_EPISODES`` episodes that donate it
(after), the controller's round trip after every call in both; the same bits (the test
``test_unidoor_runs_longer_chunks_where_its_controller_has_nothing_to_do_with_the_same_bits``).

The floor of a learning episode at 3 lanes (``floor``): drawing the batches (the random bits and
the top-k, each timed) plus the updates' FLOPs (XLA's cost analysis of one learner's update) at
this machine's matmul rate (a (3, 1024, 128) x (3, 128, 128) batched product, the hidden layers').

    python benchmarks/profile_ddpg.py [ddpg|maddpg] [loop|floor]    # one part only
"""

from __future__ import annotations

import dataclasses
import statistics
import sys
import time

import jax
import jax.numpy as jnp

from plasticity_backdoor import algos, attacks, registry
from plasticity_backdoor.algos import ddpg, offpolicy, replay
from plasticity_backdoor.algos.base import batched
from plasticity_backdoor.config import CaseConfig

FLOOR_EPISODES = 50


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
    unidoor_loop(algo)


def open_unidoor(algo: str, lanes: int, episodes: int):
    """(case, static, dyn) of UNIDOOR on Predator-Prey Task47 at the paper's 1M steps, ``lanes``
    lanes with the gate open (the controller's learning phase), chunks of ``episodes``."""
    env = registry.env_spec("MPE_simple_tag_v3")
    cfg = CaseConfig(env=env, task=registry.task(47), attack=attacks.make_config("unidoor", env), algo=algo,
                     total_timesteps=1_000_000)
    static = ddpg.make_static(cfg, episodes, algos.get(algo).centralised)
    dyn = batched(ddpg.make_dyn(cfg), lanes)
    return cfg, static, dyn._replace(attack=dyn.attack._replace(gate=jnp.ones((lanes,), jnp.float32)))


def unidoor_loop(algo: str, lanes: int = 3, rounds: int = 8) -> None:
    """ms per episode of ``lanes`` lanes, learning, the gate open: before against after (see above),
    in turns of ``FREE_EPISODES`` episodes each (a noisy machine's drift moves both); the medians
    of the turns and of their pairs' ratios."""
    cfg, static, dyn = open_unidoor(algo, lanes, 1)
    hp = cfg.env.offpolicy
    free = offpolicy.FREE_EPISODES
    init = jax.jit(jax.vmap(lambda d, k: ddpg.init(static, d, k)))
    warm = ddpg.warmup_episodes(cfg) + 1
    copied = jax.jit(jax.vmap(lambda d, s, e: ddpg.chunk(static, d, s, e), in_axes=(0, 0, None)))
    donated = offpolicy.compiled(dataclasses.replace(static, episodes_per_chunk=free), 1)[1]
    host = attacks.get("unidoor").host(cfg, lanes)
    host.gate[:], host.p = 1.0, 0.0  # open, and no controller step falls due: the round trip alone
    arms = {"before: 1 episode a call, copied": [copied, 1, None, []],
            f"after: {free} episodes a call, donated": [donated, free, None, []]}
    for arm in arms.values():
        state = offpolicy.owned(init(dyn, jax.random.split(jax.random.PRNGKey(0), lanes)))
        arm[2], _ = arm[0](dyn, state._replace(stored=jnp.full((lanes,), hp.buffer_size, jnp.int32)),
                           jnp.int32(warm))  # compiles
        jax.block_until_ready(arm[2])
    for r in range(rounds):
        for arm in arms.values():
            fn, k, state, times = arm
            t = time.perf_counter()
            for done in range(warm + r * free, warm + (r + 1) * free, k):
                state, _ = fn(dyn, state, jnp.int32(done))
                jax.block_until_ready(state)
                host.next_dyn(done + k, state, dyn)  # the loop's round trip
            times.append((time.perf_counter() - t) * 1e3 / free)
            arm[2] = state
    print(f"UNIDOOR's learning phase, {algo}, {lanes} lanes, the gate open; {rounds} turns of {free} episodes each:")
    for name, (_, _, _, times) in arms.items():
        ms = statistics.median(times)
        print(f"{name:<36} {ms:8.2f} ms an episode -> {lanes * hp.episode_batch / ms * 1e3:,.0f} env steps/s "
              f"(turns {min(times):.2f}-{max(times):.2f})", flush=True)
    before, after = (arm[3] for arm in arms.values())
    print(f"-> before / after: {statistics.median(b / a for b, a in zip(before, after, strict=True)):.2f}x "
          "(the median of the turns' pairs)")


def floor(algo: str, lanes: int = 3, episodes: int = FLOOR_EPISODES) -> None:
    """A learning episode of ``lanes`` lanes taken apart inside the program a run calls (see above)."""
    cfg, static, dyn = open_unidoor(algo, lanes, episodes)
    hp = cfg.env.offpolicy
    keys = jax.random.split(jax.random.PRNGKey(0), lanes)
    fresh = jax.jit(jax.vmap(lambda d, k: ddpg.init(static, d, k)))(dyn, keys)
    full = fresh._replace(stored=jnp.full((lanes,), hp.buffer_size, jnp.int32))

    def per_episode(state, episode0: int) -> float:  # traced anew: it sees the sampler of the moment
        chunk = jax.jit(jax.vmap(lambda d, s, e: ddpg.chunk(static, d, s, e), in_axes=(0, 0, None)),
                        donate_argnums=(1,))
        return offpolicy.chained_seconds(3, chunk, dyn, offpolicy.owned(state), jnp.int32(episode0)) * 1e3 / episodes

    learning = per_episode(full, ddpg.warmup_episodes(cfg) + 1)
    filling = per_episode(fresh, 0)
    exact = replay.sample_indices
    replay.sample_indices = lambda k, capacity, batch: jax.random.randint(k, (batch,), 0, capacity)
    try:
        cheap = per_episode(full, ddpg.warmup_episodes(cfg) + 1)
    finally:
        replay.sample_indices = exact
    st = jax.tree_util.tree_map(lambda x: x[0], full)
    batch = ddpg.take(static, st.buffer, exact(keys[0], hp.buffer_size, hp.batch_size))
    cost = jax.jit(lambda s, b: ddpg.update_learner(static, ddpg.make_dyn(cfg), list(s.learners), 0, b, jnp.int32(0),
                                                    keys[0])[0]).lower(st, batch).compile().cost_analysis()
    flops = (cost[0] if isinstance(cost, list) else cost)["flops"] * len(static.spec.learners) * lanes
    x, w = jnp.ones((lanes, hp.batch_size, hp.hidden)), jnp.ones((lanes, hp.hidden, hp.hidden))
    reps = 64  # products in one call: the rate of the hidden layers' matmul without the call's overhead
    many = jax.jit(lambda a, b: jax.lax.fori_loop(0, reps, lambda _, c: (c @ b) * (1.0 / hp.hidden), a))
    peak = 2 * x.size * hp.hidden * reps / offpolicy.median_seconds(10, many, x, w)
    updates = cheap - filling
    print(f"{algo}, {lanes} lanes, chunks of {episodes} learning episodes, ms an episode:")
    print(f"{'the whole episode':<40} {learning:8.2f}")
    print(f"{'drawing the batches without replacement':<40} {learning - cheap:8.2f}  (against uniform indices "
          "with replacement)")
    print(f"{'the rollout and the ring':<40} {filling:8.2f}  (a filling episode)")
    print(f"{'the updates':<40} {updates:8.2f}  ({flops / 1e9:.2f} GFLOP: {flops / updates / 1e6:.0f} GFLOP/s; "
          f"the matmul's own {peak / 1e9:.0f})")
    print(f"-> at the matmul's rate the updates would take {flops / peak * 1e3:.2f} ms: a floor of "
          f"{learning - cheap + filling + flops / peak * 1e3:.2f} ms an episode with these draws")


if __name__ == "__main__":
    name = sys.argv[1] if len(sys.argv) > 1 else "ddpg"
    {"loop": unidoor_loop, "floor": floor}.get(sys.argv[2] if len(sys.argv) > 2 else "", main)(name)
