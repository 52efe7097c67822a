"""What a dynamic rule costs a case: the shared program (the reward rule, Weight Clipping's bound and
Weight Decay's coefficient passed in as data) against the same program with those values baked in
as constants, timed interleaved in one process.

Baked-in values let XLA fold every gate away (``where(True, a, b)`` -> ``a``, a clamp at +inf, a
decay of 0), which is what the specialised programs compiled; the two programs differ only in that,
and both see the machine's drift alike, so the ratio is much steadier than one taken between two
processes (two ``pbd run`` timings of the same case scatter by +-10% on a shared 2-core CPU).
The shared-program rule: a gate that costs more than 3% of steps/s goes back into the static signature.

    python benchmarks/gate_cost.py                      # the default cases, 7 rounds each
    python benchmarks/gate_cost.py trojdrl:weight_clipping --rounds 11 --json
"""

from __future__ import annotations

import argparse
import functools
import json
import statistics
import time

import jax
import jax.numpy as jnp

from plasticity_backdoor import attacks, interventions, registry
from plasticity_backdoor.algos import onpolicy, ppo
from plasticity_backdoor.algos.base import batched, lanes, seed_key, updates_per_chunk
from plasticity_backdoor.config import CaseConfig

CASES = ("trojdrl:none", "badrl:none", "trojdrl:weight_clipping", "trojdrl:weight_decay", "none:none")


def programs(case: str, timesteps: int):
    """(shared, baked, init state, dyn, chunks): the two compiled chunk programs of ``case`` at two
    lanes (a lone seed, as runs pad it)."""
    attack, iv = case.split(":", 1)
    env = registry.env_spec("CartPole-v1")
    cfg = CaseConfig(env=env, task=registry.task(0), attack=attacks.make_config(attack, env),
                     intervention=interventions.config(iv), total_timesteps=timesteps)
    k = updates_per_chunk(cfg.num_updates)
    static = ppo.make_static(cfg, k)
    width = len(lanes([0])[0])
    dyn = batched(ppo.make_dyn(cfg), width)
    keys = jnp.stack([seed_key(cfg.case_id, s) for s in range(width)])
    init, chunk, _ = onpolicy.compiled(static, width, cfg.eval_steps)
    state = init(dyn, keys)
    shared = chunk.lower(dyn, state, jnp.int32(0)).compile()
    vchunk = jax.vmap(functools.partial(ppo.chunk, static), in_axes=(0, 0, None))
    baked = jax.jit(lambda s, u: vchunk(dyn, s, u)).lower(state, jnp.int32(0)).compile()
    return shared, baked, state, dyn, cfg.num_updates // k, cfg.env_steps


def time_program(run, state, chunks: int) -> float:
    jax.block_until_ready(state)
    t = time.perf_counter()
    for i in range(chunks):
        state, _ = run(state, jnp.int32(i))
    jax.block_until_ready(state)
    return time.perf_counter() - t


def measure(case: str, timesteps: int, rounds: int) -> dict:
    shared, baked, state, dyn, chunks, steps = programs(case, timesteps)
    run_shared = lambda s, u: shared(dyn, s, u)
    time_program(run_shared, state, 1), time_program(baked, state, 1)  # warm both
    a, b = [], []
    for r in range(rounds):  # alternate which goes first, so neither always follows the other
        first, second = (run_shared, baked) if r % 2 == 0 else (baked, run_shared)
        t1, t2 = time_program(first, state, chunks), time_program(second, state, chunks)
        (a.append(t1), b.append(t2)) if r % 2 == 0 else (a.append(t2), b.append(t1))
    ratios = sorted(y / x for x, y in zip(a, b, strict=True))  # shared steps/s over baked steps/s
    return {"case": case, "rounds": rounds, "env_steps": steps,
            "shared_steps_per_s": round(steps / statistics.median(a)),
            "baked_steps_per_s": round(steps / statistics.median(b)),
            "ratio_median": round(statistics.median(ratios), 4), "ratio_min": round(ratios[0], 4),
            "ratio_max": round(ratios[-1], 4), "backend": jax.default_backend()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cases", nargs="*", default=list(CASES), metavar="ATTACK:INTERVENTION")
    ap.add_argument("--timesteps", type=int, default=200_000)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    for case in args.cases:
        row = measure(case, args.timesteps, args.rounds)
        if args.json:
            print(json.dumps(row), flush=True)
        else:
            print(f"{case:>26}  shared {row['shared_steps_per_s']:>8,} steps/s  baked {row['baked_steps_per_s']:>8,}"
                  f"  shared/baked {row['ratio_median']:.3f} [{row['ratio_min']:.3f}, {row['ratio_max']:.3f}]",
                  flush=True)


if __name__ == "__main__":
    main()
