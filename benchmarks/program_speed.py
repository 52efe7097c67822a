"""Training steps/s of the same cases under two versions of the code, run interleaved (A B A B ...).

Made to check the shared-program rule of thumb: a rule moved from a case's static signature into
dynamic data may not cost the case more than 3% of its training speed. A is this tree, B a checkout
of the specialised code (one program per case):

    git worktree add --detach /tmp/specialised 5f6abed
    python benchmarks/program_speed.py --baseline /tmp/specialised/src --pairs 5

Each run is its own process with the compilation cache off, one seed, ``--timesteps`` env steps,
no monitor; the figure is the trainer's own steps/s (compile and evaluation excluded). Per case the medians of
A and B and the median of the pair-by-pair ratios A/B are printed; ``--json`` writes one line each.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parents[1] / "src"
CASES = (("trojdrl", "none"), ("trojdrl", "weight_clipping"), ("trojdrl", "weight_decay"),
         ("trojdrl", "shrink_perturb"), ("trojdrl", "redo"), ("badrl", "none"))


def one_run(src: Path, env: str, task: int, attack: str, intervention: str, steps: int) -> dict:
    """One ``pbd run --json`` in a fresh process under ``src``: its steps/s and compile seconds."""
    cmd = [sys.executable, "-m", "plasticity_backdoor", "run", "--env", env, "--task", str(task),
           "--attack", attack, "--intervention", intervention, "--seeds", "1",
           "--timesteps", str(steps), "--no-monitor", "--json", "--quiet"]
    environ = {**os.environ, "PYTHONPATH": str(src), "PBD_JAX_CACHE": "0"}
    out = subprocess.run(cmd, capture_output=True, text=True, env=environ, check=False)
    if out.returncode != 0:
        raise SystemExit(f"{src}: {' '.join(cmd[3:])} failed: {out.stderr.strip().splitlines()[-1:]}")
    row = next(r for r in map(json.loads, out.stdout.strip().splitlines()) if "steps_per_s" in r)
    return {"steps_per_s": float(row["steps_per_s"]), "compile_s": float(row["compile_s"])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", type=Path, required=True, help="the src folder of version B")
    ap.add_argument("--pairs", type=int, default=5)
    ap.add_argument("--timesteps", type=int, default=500_000)
    ap.add_argument("--env", default="CartPole-v1")
    ap.add_argument("--task", type=int, default=0)
    ap.add_argument("--case", action="append", metavar="ATTACK:INTERVENTION",
                    help="a case to time (repeatable; default: " + ", ".join(":".join(c) for c in CASES) + ")")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if not (args.baseline / "plasticity_backdoor").is_dir():
        raise SystemExit(f"--baseline {args.baseline}: not a src folder holding plasticity_backdoor")
    cases = [tuple(c.split(":", 1)) for c in args.case] if args.case else list(CASES)
    for attack, iv in cases:
        a, b = [], []
        for _ in range(args.pairs):
            a.append(one_run(HERE, args.env, args.task, attack, iv, args.timesteps))
            b.append(one_run(args.baseline, args.env, args.task, attack, iv, args.timesteps))
        ratios = [x["steps_per_s"] / y["steps_per_s"] for x, y in zip(a, b, strict=True)]
        med = lambda rows, k: statistics.median(r[k] for r in rows)
        row = {"attack": attack, "intervention": iv, "pairs": args.pairs, "timesteps": args.timesteps,
               "a_steps_per_s": round(med(a, "steps_per_s")), "b_steps_per_s": round(med(b, "steps_per_s")),
               "ratio_median": round(statistics.median(ratios), 4), "ratio_min": round(min(ratios), 4),
               "ratio_max": round(max(ratios), 4), "a_compile_s": round(med(a, "compile_s"), 2),
               "b_compile_s": round(med(b, "compile_s"), 2)}
        if args.json:
            print(json.dumps(row), flush=True)
        else:
            print(f"{attack:>11} {iv:>15}  A {row['a_steps_per_s']:>9,} steps/s  B {row['b_steps_per_s']:>9,}"
                  f"  A/B {row['ratio_median']:.3f} [{row['ratio_min']:.3f}, {row['ratio_max']:.3f}]"
                  f"  compile A {row['a_compile_s']:.1f} s, B {row['b_compile_s']:.1f} s", flush=True)


if __name__ == "__main__":
    main()
