"""Throughput of the training loop (``pbd bench``): the full TrojDRL case on CartPole Task0 with
1 seed and with K seeds vmapped, and a bare PPO (attack none) through the same code, in one process.

Compilation is excluded (AOT before timing); each figure is the median of ``repeats`` timed runs.
"""

from __future__ import annotations

import statistics
import sys
import time

import jax
import jax.numpy as jnp

from plasticity_backdoor import registry
from plasticity_backdoor.algos import ppo
from plasticity_backdoor.config import AttackConfig, CaseConfig
from plasticity_backdoor.study import runner


def measure(cfg: CaseConfig, seeds: int, repeats: int) -> dict:
    """Env steps per second (all seeds together) of the jitted training chunks."""
    k = runner.updates_per_chunk(cfg.num_updates)
    static = ppo.make_static(cfg, k)
    dyn = runner.batched(ppo.make_dyn(cfg), seeds)
    keys = jnp.stack([runner.seed_key(cfg.case_id, s) for s in range(seeds)])
    init, chunk, _ = runner.compiled(static, seeds, cfg.eval_steps)
    state0 = init(dyn, keys)
    chunk_c = chunk.lower(dyn, state0, jnp.int32(0)).compile()
    times = []
    for _ in range(repeats):
        state = init(dyn, keys)
        jax.block_until_ready(state)
        t = time.perf_counter()
        for i in range(cfg.num_updates // k):
            state, _ = chunk_c(dyn, state, jnp.int32(i * k))
        jax.block_until_ready(state)
        times.append(time.perf_counter() - t)
    med = statistics.median(times)
    return {"steps_per_s": seeds * cfg.env_steps / med, "seconds": med, "seeds": seeds}


def run_bench(timesteps: int = 300_000, seeds_vmapped: int = 8, repeats: int = 3,
              progress: bool = True, intervention: str | None = None, intervention_seeds: int = 1) -> dict:
    env = registry.env_spec("CartPole-v1")
    task = registry.task(0)
    if intervention is not None:
        return _bench_intervention(env, task, intervention, timesteps, repeats, progress, intervention_seeds)
    troj = CaseConfig(env=env, task=task, attack=AttackConfig(name="trojdrl"), total_timesteps=timesteps)
    bare = CaseConfig(env=env, task=task, attack=AttackConfig(name="none"), total_timesteps=timesteps)
    out = {}
    for name, cfg, s in (("case", troj, 1), ("bare", bare, 1), ("case_vmapped", troj, seeds_vmapped)):
        if progress:
            print(f"bench {name}: {s} seed(s) x {cfg.env_steps:,} steps ...", file=sys.stderr, flush=True)
        out[name] = measure(cfg, s, repeats if s == 1 else 1)  # K seeds: one (long) timed run
    res = {
        "env": env.id, "task": 0, "env_steps": troj.env_steps, "repeats": repeats,
        "case_steps_per_s": out["case"]["steps_per_s"],
        "bare_steps_per_s": out["bare"]["steps_per_s"],
        "ratio": out["case"]["steps_per_s"] / out["bare"]["steps_per_s"],
        "vmapped_seeds": seeds_vmapped,
        "vmapped_steps_per_s": out["case_vmapped"]["steps_per_s"],
        "vmapped_speedup": out["case_vmapped"]["steps_per_s"] / out["case"]["steps_per_s"],
        "backend": jax.default_backend(), "devices": len(jax.devices()),
    }
    if progress:
        print(f"TrojDRL case, 1 seed      : {res['case_steps_per_s']:>12,.0f} env steps/s")
        print(f"bare PPO (attack none)    : {res['bare_steps_per_s']:>12,.0f} env steps/s")
        print(f"ratio case / bare         : {res['ratio']:>12.3f}")
        print(f"TrojDRL, {seeds_vmapped} seeds vmapped  : {res['vmapped_steps_per_s']:>12,.0f} env steps/s "
              f"({res['vmapped_speedup']:.2f}x one seed)")
    return res


def _bench_intervention(env, task, spec: str, timesteps: int, repeats: int, progress: bool,
                        seeds: int) -> dict:
    """The TrojDRL case with intervention ``spec`` vs with none, same process, ``seeds`` seeds
    vmapped (1 by default)."""
    from plasticity_backdoor import interventions

    iv = interventions.config(spec)
    base = CaseConfig(env=env, task=task, attack=AttackConfig(name="trojdrl"), total_timesteps=timesteps)
    case = CaseConfig(env=env, task=task, attack=AttackConfig(name="trojdrl"), intervention=iv,
                      total_timesteps=timesteps)
    out = {}
    for name, cfg in (("none", base), (iv.label, case)):
        if progress:
            print(f"bench {name}: {seeds} seed(s) x {cfg.env_steps:,} steps ...", file=sys.stderr, flush=True)
        out[name] = measure(cfg, seeds, repeats)
    none_sps, sps = out["none"]["steps_per_s"], out[iv.label]["steps_per_s"]
    res = {"env": env.id, "task": task.id, "env_steps": base.env_steps, "repeats": repeats,
           "intervention": iv.label, "set": list(iv.names), "seeds": seeds, "none_steps_per_s": none_sps,
           "intervention_steps_per_s": sps, "time_ratio": none_sps / sps,
           "backend": jax.default_backend()}
    if progress:
        print(f"TrojDRL, intervention none : {none_sps:>12,.0f} env steps/s")
        print(f"TrojDRL, {iv.label:<17} : {sps:>12,.0f} env steps/s")
        print(f"time ratio {iv.label} / none : {res['time_ratio']:.3f}x")
    return res
