"""A small resumable grid of `pbd run` cases in one process (compiles are shared), for the
acceptance tables until the study runner lands: every (task, attack, intervention) case is run with
the same extra `pbd run` options, its JSON lines appended to --out as soon as it finishes, and cases
already in --out (same case_id and seeds) are skipped, so a killed grid resumes where it stopped.

    python benchmarks/grid.py --out runs/conv.jsonl --tasks 0 --attacks none \\
        --interventions none,shrink_perturb,weight_clipping -- --seeds 3
    python benchmarks/grid.py --out runs/attacks.jsonl --tasks 0-25 \\
        --attacks trojdrl,badrl,badrl-to,sleepernets,unidoor -- --seeds 3 --scale 0.05
    python benchmarks/grid.py --out runs/attacks.jsonl --table     # markdown table of what is there
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

from plasticity_backdoor import cli, registry
from plasticity_backdoor.config import ConfigError
from plasticity_backdoor.study.grid import task_ranges
from plasticity_backdoor.study.runner import enable_compilation_cache


def _done(path: str) -> set[tuple[str, tuple[int, ...]]]:
    if not os.path.exists(path):
        return set()
    with open(path, encoding="utf-8") as f:
        rows = [json.loads(line) for line in f if line.strip()]
    return {(r["case_id"], tuple(r["seeds"])) for r in rows if r.get("aggregate")}


def _fmt(r: dict, key: str) -> str:
    return f"{r[key]:.3f} ± {r[key + '_std']:.3f}"


def table(path: str) -> str:
    with open(path, encoding="utf-8") as f:
        rows = [json.loads(line) for line in f if line.strip()]
    rows = [r for r in rows if r.get("aggregate")]
    lines = ["| env | task | attack | intervention | steps | ASR | BTP | ASR per unit | poisoning rate |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        units = ", ".join(f"{u:.2f}" for u in r["asr_units"])
        lines.append(f"| {r['env']} | {r['task']} | {r['attack']} | {r['intervention']} | {r['env_steps']:,} "
                     f"| {_fmt(r, 'asr')} | {_fmt(r, 'btp')} | {units} | {r['poisoning_rate']:.4f} |")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    k = argv.index("--") if "--" in argv else len(argv)
    own, extra = argv[:k], argv[k + 1:]
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True)
    p.add_argument("--tasks", default="0", help="e.g. 0-25 or 0,4,10")
    p.add_argument("--attacks", default="trojdrl")
    p.add_argument("--interventions", default="none")
    p.add_argument("--table", action="store_true", help="print the markdown table of --out and stop")
    a = p.parse_args(own)
    if a.table:
        print(table(a.out))
        return 0
    parser = cli.build_parser()
    cases = []
    try:
        for t in task_ranges(a.tasks, "--tasks"):
            env = registry.task(t).env
            for atk in a.attacks.split(","):
                for iv in a.interventions.split(","):
                    args = parser.parse_args(["run", "--env", env, "--task", str(t), "--attack", atk,
                                              "--intervention", iv, "--json", "--quiet", "--out", a.out,
                                              *extra])
                    cases.append((args, cli.build_case(args)))
    except ConfigError as e:
        print(f"grid: error: {e}", file=sys.stderr)
        return 2
    done = _done(a.out)
    enable_compilation_cache()
    t0 = time.perf_counter()
    for i, (args, cfg) in enumerate(cases, 1):
        label = f"[{i}/{len(cases)}] {cfg.env.id} Task{cfg.task.id} {cfg.attack.name} {cfg.intervention.label}"
        if (cfg.case_id, tuple(range(args.seeds))) in done:
            print(f"{label}: already in {a.out}", file=sys.stderr)
            continue
        with open(os.devnull, "w") as null:
            stdout, sys.stdout = sys.stdout, null
            try:
                cli.cmd_run(args)
            finally:
                sys.stdout = stdout
        print(f"{label}: done, {time.perf_counter() - t0:.0f} s so far", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
