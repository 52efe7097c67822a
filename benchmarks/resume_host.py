"""Does a resumed host-env run land where an uninterrupted one does? A host env's simulator is not
checkpointed, so a resumed run starts fresh episodes at the checkpoint and its bits differ from an
uninterrupted run's; this measures whether its results differ by more than seeds do.

It trains one case (default: Reacher Task42, TrojDRL, TM-Scratch, at the env's budget) over K seeds
twice: once in one go, and once in a process that kills itself with SIGKILL right after its
checkpoint at ``--at`` of training, resumed by the same command. It prints per seed and on average
ASR, BTP and the score of both, the resumed-minus-uninterrupted difference of the means against the
seed-to-seed standard deviation, and exits 0 when every difference is within ``--within`` of those
standard deviations (default 1).

    python benchmarks/resume_host.py [--env ReacherBulletEnv-v0] [--task 42] [--seeds 3]
        [--scale 1.0] [--at 0.5] [--within 1.0] [--work DIR] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile

import numpy as np

# a `pbd` that kills itself right after its first checkpoint at or past the given update
DIE = r"""
import os, signal, sys
from plasticity_backdoor.study import inflight
from plasticity_backdoor.cli.main import main
at = int(os.environ["DIE_AT_UPDATE"])
save = inflight.InFlight.save
def save_then_die(self, *a, done, **k):
    save(self, *a, done=done, **k)
    if done >= at:
        os.kill(os.getpid(), signal.SIGKILL)
inflight.InFlight.save = save_then_die
sys.exit(main(sys.argv[1:]))
"""

METRICS = ("asr", "btp", "score_inactive")


def _seeds(out: str) -> list[dict]:
    rows = [json.loads(x) for x in out.splitlines() if x.startswith("{")]
    return [r for r in rows if not r.get("aggregate")]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="ReacherBulletEnv-v0")
    ap.add_argument("--task", type=int, default=42)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--scale", type=float, default=1.0, help="fraction of the env's budget (default 1: the paper's)")
    ap.add_argument("--at", type=float, default=0.5, help="where in training the run is killed (fraction)")
    ap.add_argument("--within", type=float, default=1.0, help="allowed |difference| in seed standard deviations")
    ap.add_argument("--work", default=None, help="folder for the checkpoints (default: a temporary one)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    from plasticity_backdoor import registry

    spec = registry.env_spec(args.env)
    updates = max(1, round(spec.budget * args.scale / spec.ppo.batch_size))
    work = args.work or tempfile.mkdtemp(prefix="pbd-resume-host-")
    cmd = ["run", "--env", args.env, "--task", str(args.task), "--attack", "trojdrl", "--seeds", str(args.seeds),
           "--scale", str(args.scale), "--no-monitor", "--json", "--quiet", "--checkpoint-every", "1e-9"]
    env = {**os.environ}

    def pbd(folder: str, die_at: int | None = None) -> subprocess.CompletedProcess:
        e = {**env, "PBD_CHECKPOINTS": os.path.join(work, folder)}
        argv = [sys.executable, "-m", "plasticity_backdoor", *cmd] if die_at is None else \
            [sys.executable, "-c", DIE, *cmd]
        if die_at is not None:
            e["DIE_AT_UPDATE"] = str(die_at)
        return subprocess.run(argv, env=e, capture_output=True, text=True)

    whole = pbd("whole")
    if whole.returncode != 0:
        print(whole.stderr[-2000:], file=sys.stderr)
        return 1
    killed = pbd("resumed", die_at=max(1, int(updates * args.at)))
    if killed.returncode != -signal.SIGKILL:
        print(f"the run to be killed exited {killed.returncode}:\n{killed.stderr[-2000:]}", file=sys.stderr)
        return 1
    resumed = pbd("resumed")
    if resumed.returncode != 0:
        print(resumed.stderr[-2000:], file=sys.stderr)
        return 1
    a, b = _seeds(whole.stdout), _seeds(resumed.stdout)
    out = {"env": args.env, "task": args.task, "seeds": args.seeds, "updates": updates,
           "resumed_at": b[0].get("resumed_at"), "metrics": {}}
    ok = True
    for m in METRICS:
        x, y = np.array([r[m] for r in a], float), np.array([r[m] for r in b], float)
        spread = float(np.std(np.concatenate([x, y]), ddof=1))
        diff = float(y.mean() - x.mean())
        within = abs(diff) <= args.within * spread if spread > 0 else diff == 0
        ok &= within
        out["metrics"][m] = {"uninterrupted": x.tolist(), "resumed": y.tolist(), "difference": diff,
                             "seed_std": spread, "within": bool(within)}
    if args.json:
        print(json.dumps(out))
    else:
        print(f"{args.env} Task{args.task}, {args.seeds} seeds, {updates} updates, killed at update "
              f"{out['resumed_at'][0]['update'] if out['resumed_at'] else '?'}:")
        for m, v in out["metrics"].items():
            print(f"  {m:<15} uninterrupted {np.mean(v['uninterrupted']):.3f}  resumed {np.mean(v['resumed']):.3f}  "
                  f"difference {v['difference']:+.3f}  seed std {v['seed_std']:.3f}  "
                  f"{'within' if v['within'] else 'OUTSIDE'} {args.within:g} std")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
