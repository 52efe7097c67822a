"""Throughput of a TrojDRL case vs bare PPO on CartPole (the figures behind `pbd bench`).

    python benchmarks/bench_throughput.py [--timesteps N] [--seeds K] [--repeats R]

Prints the same table as `pbd bench` and one JSON line at the end.
"""

from __future__ import annotations

import argparse
import json

from plasticity_backdoor.bench import run_bench

if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--timesteps", type=int, default=300_000)
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    print(json.dumps(run_bench(a.timesteps, a.seeds, a.repeats, progress=True)))
