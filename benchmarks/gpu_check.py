"""The GPU path, measured in one prepared run (driven by ``gpu_check.sh``; runs on CPU too).

Stages, each written to OUT/<stage>.json as soon as it finishes (a timeout keeps what is done):
- ``device``: backend, device kind and count, memory;
- ``bench_K`` for each K in --seeds: the TrojDRL CartPole Task0 case with K seeds vmapped, env steps/s
  of the compiled training and its compile time (what ``pbd bench`` times);
- ``fidelity_batch``: the fidelity grid's CartPole Task0-3 TrojDRL cases (None, TM-Scratch) with
  --study-seeds seeds each, run as one study at --max-batch: batches, wall time, compile time,
  env steps/s per run and in all;
- ``summary``: the above plus the memory high-water mark (GPU: peak bytes in use; CPU: max RSS).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time

import jax


def _write(out: str, name: str, data: dict) -> dict:
    with open(os.path.join(out, f"{name}.json"), "w", encoding="utf-8") as f:
        json.dump(data, f, indent=1)
    print(f"gpu_check: {name}: {json.dumps(data)[:300]}", file=sys.stderr, flush=True)
    return data


def memory() -> dict:
    dev = jax.devices()[0]
    stats = dev.memory_stats() if hasattr(dev, "memory_stats") else None
    out = {"max_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024}
    if stats:
        out.update({k: int(stats[k]) for k in ("peak_bytes_in_use", "bytes_in_use", "bytes_limit") if k in stats})
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True)
    p.add_argument("--seeds", default="1,8,64,512", help="vmapped seeds of the bench stages")
    p.add_argument("--timesteps", type=int, default=300_000, help="env steps per seed in the bench stages")
    p.add_argument("--study-seeds", type=int, default=128, help="seeds per case in the fidelity batch (0: skip it)")
    p.add_argument("--study-fraction", type=float, default=0.1, help="budget fraction of the fidelity batch")
    p.add_argument("--study-scale", default="paper", help="the fidelity batch's scale (its evaluation length)")
    p.add_argument("--max-batch", type=int, default=512)
    a = p.parse_args(argv)
    os.makedirs(a.out, exist_ok=True)
    from plasticity_backdoor import registry
    from plasticity_backdoor.config import AttackConfig, CaseConfig
    from plasticity_backdoor.programs import enable_compilation_cache
    from plasticity_backdoor.study import grid as grids
    from plasticity_backdoor.study.bench import prepare
    from plasticity_backdoor.study.execute import run_study
    from plasticity_backdoor.study.store import Store

    enable_compilation_cache()
    dev = jax.devices()[0]
    summary: dict = {"device": _write(a.out, "device", {
        "backend": jax.default_backend(), "kind": dev.device_kind, "count": len(jax.devices()),
        "jax": jax.__version__, **memory()})}
    env = registry.env_spec("CartPole-v1")
    cfg = CaseConfig(env=env, task=registry.task(0), attack=AttackConfig(name="trojdrl"), total_timesteps=a.timesteps)
    summary["bench"] = {}
    for k in (int(x) for x in a.seeds.split(",")):
        t = time.perf_counter()
        timed = prepare(cfg, k)
        compile_s = time.perf_counter() - t
        run_s = timed()
        summary["bench"][str(k)] = _write(a.out, f"bench_{k}", {
            "seeds": k, "env_steps_per_seed": cfg.env_steps, "steps_per_s": k * cfg.env_steps / run_s,
            "train_s": run_s, "compile_s": compile_s, **memory()})
    if a.study_seeds <= 0:
        summary["fidelity_batch"] = None
        summary["memory_high_water"] = memory()
        _write(a.out, "summary", summary)
        return 0
    exp = grids.expand(grids.load("fidelity"), a.study_scale,
                       grids.Filters(envs=("CartPole-v1",), tasks=(0, 1, 2, 3), attacks=("trojdrl",),
                                     interventions=("none",), threats=("scratch",)),
                       a.study_seeds, a.study_fraction)
    store = Store(os.path.join(a.out, "fidelity_batch.sqlite"))
    t = time.perf_counter()
    res = run_study(exp, store, None, None, a.max_batch, progress=False)
    wall = time.perf_counter() - t
    rows = store.db.execute("SELECT compile_s, train_s, steps_per_s, batch_members FROM runs").fetchall()
    store.close()
    steps = sum(c.env_steps for c in exp.cases) * len(exp.seeds)
    summary["fidelity_batch"] = _write(a.out, "fidelity_batch", {
        "runs": res["runs_run"], "batches": res["batches"], "wall_s": wall, "env_steps": steps,
        "steps_per_s_all": steps / wall, "compile_s_max": max((r[0] for r in rows), default=None),
        "batch_members_max": max((r[3] for r in rows), default=None), **memory()})
    summary["memory_high_water"] = memory()
    _write(a.out, "summary", summary)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
