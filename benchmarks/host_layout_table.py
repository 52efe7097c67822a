"""The robotic envs' layouts before and after, idle and under load, in one sitting.

For each env it runs `pbd bench --env E --lanes L --json` twice: once with the layouts of today
(in-process, one env process, one per core, and `auto`, the layout a run takes here, measured per
machine: ``algos.host_layout``), and once as the tool stepped them before (`PBD_ENV_HANDOFF=spin`,
the old default of one env process per core). Each `pbd bench` interleaves its layouts and the raw
Gymnasium vector env over its repeats, so compare within a row. "Under load" adds one busy process
per ``--load`` at normal priority for the whole measurement (another job on the machine).

Run it on a machine with nothing else running; it prints a markdown table (and --json: the rows).

    python benchmarks/host_layout_table.py [--envs ReacherBulletEnv-v0,HalfCheetahBulletEnv-v0]
        [--lanes 3] [--rollouts 1] [--repeats 2] [--load 1] [--json | --table ROWS.json]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import subprocess
import sys
import tempfile


def _busy() -> None:
    while True:
        pass


def bench(env_id: str, lanes: int, rollouts: int, repeats: int, workers: str, extra_env: dict) -> dict:
    cmd = ["pbd", "bench", "--env", env_id, "--lanes", str(lanes), "--rollouts", str(rollouts), "--repeats",
           str(repeats), "--env-workers", workers, "--json"]
    out = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, **extra_env}, check=False)
    if out.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({out.returncode}): {out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--envs", default="ReacherBulletEnv-v0,HalfCheetahBulletEnv-v0")
    ap.add_argument("--lanes", type=int, default=3, help="seeds stepped together (a 3-seed setting; default 3)")
    ap.add_argument("--rollouts", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--load", type=int, default=1, help="busy processes of the 'under load' rows (default 1)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--table", default=None, metavar="ROWS.json", help="print the table of a saved --json run")
    a = ap.parse_args()
    cores = os.cpu_count() or 1
    rows = []
    if a.table:
        with open(a.table, encoding="utf-8") as f:
            rows = json.load(f)
    for condition in ("idle", "under load") if not a.table else ():
        busy = [mp.Process(target=_busy, daemon=True) for _ in range(a.load if condition != "idle" else 0)]
        for p in busy:
            p.start()
        try:
            for env_id in a.envs.split(","):
                # a fresh layout cache: `auto` measures here, in this condition
                cache = os.path.join(tempfile.mkdtemp(prefix="pbd-layout-"), "layout.json")
                quiet = {"PBD_LAYOUT_CACHE": cache, "PBD_ENV_LAYOUT": "measure"}
                now = bench(env_id, a.lanes, a.rollouts, a.repeats, f"0,1,{cores},auto", quiet)
                before = bench(env_id, a.lanes, a.rollouts, a.repeats, str(cores),
                               {**quiet, "PBD_ENV_HANDOFF": "spin"})
                by = now["by_env_workers"]
                old = before["by_env_workers"][str(cores)]
                rows.append({"env": env_id, "condition": condition, "lanes": a.lanes, "raw": now["raw_env_steps_per_s"],
                             "raw_before_run": before["raw_env_steps_per_s"], "auto": now["env_workers"],
                             "before": {"rollout": old["rollout_steps_per_s"], "case": old["case_steps_per_s"]},
                             "layouts": {w: {"rollout": v["rollout_steps_per_s"], "case": v["case_steps_per_s"]}
                                         for w, v in by.items()}})
                print(f"{env_id} {condition}: done", file=sys.stderr, flush=True)
        finally:
            for p in busy:
                p.kill()
    if a.json:
        print(json.dumps(rows))
        return 0
    name = lambda w: "in-process" if w == "0" else f"{w} env proc"
    print(f"| env | condition | raw env | before: {cores} env procs, spin (case) | "
          + " | ".join(f"{name(str(w))} (rollout / case)" for w in (0, 1, cores))
          + " | default now | its rollout / raw | speed-up (case) |")
    print("| --- " * 10 + "|")
    for r in rows:
        cells = [f"{r['layouts'][str(w)]['rollout']:,.0f} / {r['layouts'][str(w)]['case']:,.0f}"
                 if str(w) in r["layouts"] else "" for w in (0, 1, cores)]
        best = r["layouts"][str(r["auto"])]["case"]
        print(f"| {r['env']} | {r['condition']} | {r['raw']:,.0f} | {r['before']['case']:,.0f} | " + " | ".join(cells)
              + f" | {name(str(r['auto']))} | {r['layouts'][str(r['auto'])]['rollout'] / r['raw']:.2f} | "
              f"{best / r['before']['case']:.1f}x |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
