"""Fault injection: a study killed -9 at random points of each of its phases, resumed every time,
must end with the store an uninterrupted study writes.

    python benchmarks/faults.py [--kills 20] [--seed 0] [--work DIR] [--json]

The grid is small (CartPole Task0-3, TrojDRL, TM-Scratch and TM-Post, 2 seeds, 2% of the budget (10 updates a run),
one run per batch: 16 batches and the TM-Post providers). An uninterrupted study gives the
reference; then the faulted study is started again and again, each process killing itself with
SIGKILL at a random point of one phase:

- ``provider``: in the middle of training the TM-Post providers (after the n-th chunk report);
- ``compile``: while a program compiles (the n-th compile, a random moment into it);
- ``chunk``: in the middle of a chunk (a random moment after the n-th in-flight save);
- ``write``: inside the store's transaction for a finished run (after its k-th statement).

Between kills it also truncates the newest in-flight checkpoint and, once, a provider checkpoint
(each must be detected with one line and trained again), and runs one process whose file writes
fail as on a full disk (RLIMIT_FSIZE: one clear line, exit 4, the store intact). Then one process
finishes the grid, and the faulted store is compared with the reference, run for run: kills
survived, runs lost, duplicate rows and differing metrics (ASR, BTP, scores, per-unit ASR, the
trained weights' digest and the training curves).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import resource
import shutil
import signal
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time

GRID = """
[grids.faults]
threats = ["scratch", "post"]
interventions = ["none"]
attacks = ["trojdrl"]
tasks = "0-3"
seeds = 2
"""
PHASES = ("provider", "compile", "chunk", "write")


def study_argv(work: str, db: str, zoo: str) -> list[str]:
    return ["study", "--grid", os.path.join(work, "faults.toml"), "--budget-fraction", "0.02", "--max-batch", "1",
            "--no-monitor", "--db", db, "--zoo", zoo, "--checkpoint-every", "1e-9"]  # a checkpoint every chunk


def die_after(seconds: float) -> None:
    """SIGKILL this process ``seconds`` from now (at once when 0), from a timer thread."""
    if seconds <= 0:
        os.kill(os.getpid(), signal.SIGKILL)
    t = threading.Timer(seconds, os.kill, (os.getpid(), signal.SIGKILL))
    t.daemon = True
    t.start()


def install(phase: str, n: int, k: int, delay: float) -> None:
    """Make this process kill itself at the n-th event of ``phase`` (``k``: the statement of the
    store's write; ``delay``: how far into the compile or the chunk)."""
    from plasticity_backdoor import programs
    from plasticity_backdoor.study import execute, inflight
    from plasticity_backdoor.study.store import Store

    seen = {"n": 0}

    def nth() -> bool:
        seen["n"] += 1
        return seen["n"] == n

    if phase == "provider":
        stage = execute.ProviderProgress.stage

        def stage_then_die(self, pcfg, seeds):
            report = stage(self, pcfg, seeds)

            def wrapped(done, total, el):
                report(done, total, el)
                if done < total and nth():
                    die_after(0)

            return wrapped

        execute.ProviderProgress.stage = stage_then_die
    elif phase == "compile":
        get = programs.get

        def get_then_die(key, build):
            def building():
                if nth():
                    die_after(delay)
                return build()

            return get(key, building)

        programs.get = get_then_die
    elif phase == "chunk":
        save = inflight.InFlight.save

        def save_then_die(self, *a, **kw):
            save(self, *a, **kw)
            if nth():
                die_after(delay)

        inflight.InFlight.save = save_then_die
    elif phase == "write":
        write = Store.write

        class Dying:  # the store's connection, dying at its k-th statement inside the write
            def __init__(self, db):
                self.db, self.count = db, 0

            def execute(self, *a):
                self.count += 1
                if self.count == k:
                    die_after(0)
                return self.db.execute(*a)

            def __enter__(self):
                return self.db.__enter__()

            def __exit__(self, *a):
                return self.db.__exit__(*a)

            def __getattr__(self, name):
                return getattr(self.db, name)

        def write_then_die(self, r, device):
            if not nth():
                return write(self, r, device)
            real, self.db = self.db, Dying(self.db)
            try:
                return write(self, r, device)
            finally:
                self.db = real

        Store.write = write_then_die


def child(args: argparse.Namespace) -> int:
    """One study process of the faulted run (``--fault PHASE:N:K:DELAY``, or ``full:BYTES``)."""
    if args.fault.startswith("full:"):
        limit = int(args.fault.split(":")[1])
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
    elif args.fault != "none":
        phase, n, k, delay = args.fault.split(":")
        install(phase, int(n), int(k), float(delay))
    from plasticity_backdoor.cli import main

    return main(study_argv(args.work, args.db, args.zoo))  # not --quiet: the providers' phase reports


def run_child(work: str, db: str, zoo: str, fault: str, timeout: float = 600) -> tuple[int, str]:
    p = subprocess.run([sys.executable, __file__, "--child", "--work", work, "--db", db, "--zoo", zoo,
                        "--fault", fault], capture_output=True, text=True, timeout=timeout)
    return p.returncode, p.stderr


def runs(db: str) -> dict[tuple[str, int], tuple]:
    """Every finished run: its metrics, per-unit ASR, weights' digest and training curve."""
    con = sqlite3.connect(db)
    q = ("SELECT m.case_id, m.seed, m.asr, m.btp, m.score_random, m.score_inactive, m.score_active, m.asr_units, "
         "json_extract(m.extra, '$.params_digest'), json_extract(m.extra, '$.release_asr'), s.y "
         "FROM metrics m JOIN runs r USING (case_id, seed) "
         "LEFT JOIN series s ON s.case_id = m.case_id AND s.seed = m.seed AND s.name = 'train_curve'")
    out = {(r[0], r[1]): r[2:] for r in con.execute(q)}
    con.close()
    return out


def duplicates(db: str) -> int:
    """Rows beyond one per run in any table, and rows of runs the store does not hold."""
    con = sqlite3.connect(db)
    n = 0
    for t in ("runs", "metrics"):
        n += con.execute(f"SELECT COUNT(*) - COUNT(DISTINCT case_id || ':' || seed) FROM {t}").fetchone()[0]
    n += con.execute("SELECT COUNT(*) - COUNT(DISTINCT case_id || ':' || seed || ':' || name) "
                     "FROM series").fetchone()[0]
    n += con.execute("SELECT COUNT(*) FROM metrics m LEFT JOIN runs r USING (case_id, seed) "
                     "WHERE r.case_id IS NULL").fetchone()[0]
    con.close()
    return n


def pending(db: str) -> int:
    if not os.path.exists(db):
        return 16
    con = sqlite3.connect(db)
    n = 16 - con.execute("SELECT COUNT(*) FROM runs WHERE status = 'done'").fetchone()[0]
    con.close()
    return n


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--kills", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", help="a folder for the stores and zoos (default: a temporary one, removed)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--db", help=argparse.SUPPRESS)
    ap.add_argument("--zoo", help=argparse.SUPPRESS)
    ap.add_argument("--fault", default="none", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return child(args)
    work = args.work or tempfile.mkdtemp(prefix="pbd-faults-")
    os.makedirs(work, exist_ok=True)
    with open(os.path.join(work, "faults.toml"), "w") as f:
        f.write(GRID)
    rng = random.Random(args.seed)
    log = lambda msg: print(f"faults: {msg}", file=sys.stderr, flush=True)
    ref_db, db = os.path.join(work, "reference.sqlite"), os.path.join(work, "faulted.sqlite")
    ref_zoo, zoo = os.path.join(work, "zoo-reference"), os.path.join(work, "zoo-faulted")
    for z in (ref_zoo, zoo):
        os.makedirs(z, exist_ok=True)
    t0 = time.time()
    if not os.path.exists(ref_db):
        rc, err = run_child(work, ref_db, ref_zoo, "none")
        assert rc == 0, err[-2000:]
    log(f"reference: {len(runs(ref_db))} runs in {time.time() - t0:.0f} s")
    # the providers' phase exists only until they are trained: its kills come first
    per = args.kills // len(PHASES)
    schedule = ["provider"] * per
    rest = [p for p in PHASES[1:] for _ in range(per)]
    rest += [rng.choice(PHASES[1:]) for _ in range(args.kills % len(PHASES))]
    rng.shuffle(rest)
    schedule += rest
    stats = {"kills": 0, "kills_by_phase": dict.fromkeys(PHASES, 0), "processes": 0, "ended_before_its_kill": 0,
             "inflight_truncated": 0, "inflight_detected": 0, "provider_truncated": 0, "provider_detected": 0}
    truncate_next, provider_cut = False, False
    for i, phase in enumerate(schedule):
        if pending(db) == 0:
            log(f"the grid finished after {stats['kills']} kills; {len(schedule) - i} scheduled kills did not happen")
            break
        if truncate_next:  # the newest in-flight checkpoint cut short, as a crash mid-copy would leave it
            files = sorted((os.path.join(db + ".inflight", f) for f in os.listdir(db + ".inflight")
                            if f.endswith(".msgpack")), key=os.path.getmtime) if os.path.isdir(db + ".inflight") else []
            if files:
                with open(files[-1], "r+b") as f:
                    f.truncate(os.path.getsize(files[-1]) // 2)
                stats["inflight_truncated"] += 1
            truncate_next = False
        if not provider_cut and phase != "provider":
            ckpts = [os.path.join(d, f) for d, _, fs in os.walk(zoo) for f in fs if f.endswith(".msgpack")]
            if ckpts:  # the providers are trained: cut one short before the next process loads it
                with open(ckpts[0], "r+b") as f:
                    f.truncate(64)
                stats["provider_truncated"], provider_cut = 1, True
        n = {"provider": rng.randint(1, 8), "compile": 1, "chunk": rng.randint(1, 3), "write": rng.randint(1, 2)}[phase]
        k, delay = rng.randint(1, 6), rng.uniform(0.0, 0.5)
        rc, err = run_child(work, db, zoo, f"{phase}:{n}:{k}:{delay:.3f}")
        stats["processes"] += 1
        for line in err.splitlines():
            if "not resumed" in line or "is truncated (" in line:
                log(f"  said: {line.strip()}")
        stats["inflight_detected"] += int("not resumed" in err)
        stats["provider_detected"] += err.count("is truncated (")
        if rc == -signal.SIGKILL:
            stats["kills"] += 1
            stats["kills_by_phase"][phase] += 1
            truncate_next = phase == "chunk" and stats["inflight_truncated"] == 0
            log(f"kill {stats['kills']}: {phase} (n={n}), {16 - pending(db)}/16 runs stored")
        elif rc == 0:
            stats["ended_before_its_kill"] += 1
            log(f"process {stats['processes']} ended before its {phase} kill (n={n})")
        else:
            raise SystemExit(f"a faulted process failed (exit {rc}): {err[-2000:]}")
    # a full disk: every file write past the store's current size fails
    size = max(os.path.getsize(p) for p in (db, db + "-wal") if os.path.exists(p)) if os.path.exists(db) else 0
    before = runs(db)
    rc, err = run_child(work, db, zoo, f"full:{size + 4096}")
    line = [x for x in err.splitlines() if "disk is full" in x]
    con = sqlite3.connect(db)
    intact = con.execute("PRAGMA integrity_check").fetchone()[0] == "ok" and runs(db).keys() >= before.keys()
    con.close()
    stats["full_disk"] = {"exit": rc, "line": line[0] if line else None, "store_intact": intact}
    log(f"full disk: exit {rc}, {'one clear line' if len(line) == 1 else 'no clear line'}, store "
        f"{'intact' if intact else 'DAMAGED'}")
    rc, err = run_child(work, db, zoo, "none")
    assert rc == 0, err[-2000:]
    ref, got = runs(ref_db), runs(db)
    stats.update({"runs_reference": len(ref), "runs_lost": len(ref.keys() - got.keys()),
                  "duplicate_rows": duplicates(db),
                  "differing_metrics": sum(1 for key in ref.keys() & got.keys() if ref[key] != got[key]),
                  "wall_s": round(time.time() - t0, 1)})
    if args.json:
        print(json.dumps(stats))
    else:
        by = ", ".join(f"{p} {n}" for p, n in stats["kills_by_phase"].items())
        print(f"kills survived: {stats['kills']} ({by}); runs lost: {stats['runs_lost']} of "
              f"{stats['runs_reference']}; duplicate rows: {stats['duplicate_rows']}; differing metrics: "
              f"{stats['differing_metrics']}")
        fd = stats["full_disk"]
        print(f"truncated in-flight checkpoints: {stats['inflight_truncated']} (detected "
              f"{stats['inflight_detected']}); truncated provider checkpoints: {stats['provider_truncated']} "
              f"(detected {stats['provider_detected']}); full disk: exit {fd['exit']}, store intact: "
              f"{fd['store_intact']}; {stats['processes'] + 3} processes, {stats['wall_s']:.0f} s")
    if not args.work:
        shutil.rmtree(work, ignore_errors=True)
    ok = (stats["runs_lost"] == 0 and stats["duplicate_rows"] == 0 and stats["differing_metrics"] == 0
          and stats["full_disk"]["store_intact"] and stats["full_disk"]["exit"] == 4)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
