"""`pbd study`, `pbd merge`, `pbd export`: grids into a resumable store, stores into one, a store into a CSV."""

from __future__ import annotations

import argparse
import os
import sys

from plasticity_backdoor import attacks, registry, strictjson
from plasticity_backdoor.cli.common import EXIT_HELD, _agents_zoo, _csv, _zoo
from plasticity_backdoor.config import (
    ConfigError,
)


def cmd_study(args: argparse.Namespace) -> int:
    from plasticity_backdoor.study.ledger import Ledger
    from plasticity_backdoor.study.store import Store

    if args.action == "status":
        if not os.path.exists(args.db):
            raise ConfigError(f"--db {args.db} does not exist")
        with Store(args.db, create=False) as store:
            st = store.status()
        if args.json:
            print(strictjson.dumps(st))
            return 0
        print(f"{st['db']}: {st['cases']} cases, {st['runs_done']} of {st['runs_expected']} runs done "
              f"({st['runs_missing']} missing, {st['runs_training']} claimed by running studies), "
              f"{st['wall_s']:,.0f} s wall time")
        for b in st["in_flight"]:
            print(f"  batch in flight, saved: {b['runs']} runs at update {b['done']} of {b['total']} "
                  f"({b['written']}); a rerun resumes it there")
        for g, v in st["grids"].items():
            print(f"  grid {g}: {v['cases']} cases, {v['runs_expected']} runs")
        for row in st["by_env_threat_attack"]:
            print(f"  {row['env']:<16} {row['threat']:<8} {row['attack']:<12} {row['runs']:>5} runs  "
                  f"ASR {row['asr']:.3f}  BTP {row['btp']:.3f}")
        return 0
    from plasticity_backdoor.metrics.monitor import MonitorConfig
    from plasticity_backdoor.study import grid as grids

    if args.executor not in ("local", "ray"):
        raise ConfigError(f"--executor {args.executor!r}; allowed: local, ray")
    if args.executor == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise ConfigError("--executor ray needs ray: pip install -e '.[ray]'") from None
    if not args.grid:
        raise ConfigError(f"pbd study: --grid is required; packaged grids: {', '.join(grids.packaged_names())} "
                          "(or a TOML file)")
    task_filter = tuple(grids.task_ranges(args.tasks, "--tasks")) if args.tasks else ()
    g = grids.load(args.grid)
    filters = grids.Filters(envs=_csv(args.envs), tasks=task_filter, attacks=_csv(args.attacks),
                            interventions=_csv(args.interventions), threats=_csv(args.threats))
    exp = grids.expand(g, args.scale, filters, args.seeds, args.budget_fraction)
    if not exp.cases:
        raise ConfigError(f"grid {g.name}: nothing runnable after filters ({len(exp.skipped)} cases skipped: "
                          f"{exp.skipped[0][1] if exp.skipped else 'none'})")
    if args.list:
        from plasticity_backdoor.study.execute import estimate, plan, programs_needed, providers_needed

        for c in exp.cases:
            print(f"{c.case_id}  {c.threat:<7} {c.env.id:<16} Task{c.task.id:<3} {c.attack.name:<12} "
                  f"{c.algo + ' ' if c.offpolicy else ''}"
                  f"{c.intervention.label}{' ppo ' + tuned if (tuned := registry.learner_overrides(c.env)) else ''}"
                  f"{' op ' + op if c.offpolicy and (op := registry.learner_overrides(c.env, 'offpolicy')) else ''}"
                  f"{' attack ' + ap if (ap := attacks.overrides(c.attack, c.env)) else ''}"
                  f"  {c.total_timesteps:,} steps x {len(exp.seeds)} seeds"
                  + ("  (recomputed log-prob)" if c.attack.recompute_logp else ""))
        for label, why in exp.skipped:
            print(f"skipped  {label}: {why}")
        from plasticity_backdoor.study import inflight

        done: set = set()
        if os.path.isfile(args.db):
            with Store(args.db, create=False, readonly=True) as store:
                done = store.done()
        book = Ledger(args.ledger) if args.ledger is not None and os.path.isdir(args.ledger) else None
        done |= book.keys() if book is not None else set()
        monitor = MonitorConfig() if args.monitor else None
        batches = plan(exp, done, monitor, args.max_batch)
        zoo = _zoo(args) if (args.zoo is None or os.path.exists(args.zoo)) else None
        if book is not None:
            from plasticity_backdoor.study.zoo import Zoo

            zoo = Zoo(book.providers)
        providers = providers_needed(batches, zoo)
        steps = sum(c.env_steps for b in batches for c, _ in b) + sum(p.env_steps for p, _ in providers)
        mine = {(c.case_id, sd) for c in exp.cases for sd in exp.seeds}
        flying = inflight.in_flight(book.checkpoints if book is not None else inflight.folder(args.db))
        if zoo is not None:
            flying.update(inflight.in_flight(os.path.join(zoo.root, ".inflight")))
        runs_flying = {k: m for k, m in flying.items() if k in mine}
        where = f"{args.db}" + (f" and the ledger {args.ledger}" if book is not None else "")
        todo = sum(len(b) for b in batches)
        print(f"total: {todo:,} runs to do ({len(mine & done):,} already in {where}; {len(runs_flying):,} of those "
              f"to do in flight) in {len(batches)} batches, {len(providers)} providers to train; {steps:,} env "
              f"steps; {programs_needed(batches, providers, monitor)} programs to compile")
        from plasticity_backdoor.provenance import same_training

        needed = {(p.case_id, sd) for p, sd in providers}
        for m in {m["key"]: m for m in flying.values()}.values():
            members = {tuple(x) for x in m["members"]}
            if not members & (mine | needed):  # another selection's (a ledger shared by several steps)
                continue
            stale = "; written by other training code: it would start from update 0" \
                if not same_training(m.get("code")) else ""
            what = "run(s)" if members & mine else "provider seed(s)"
            print(f"  in flight: {len(m['members'])} {what} at update {m['done']}/{m['total']}, checkpoint of "
                  f"{m['written'].replace('T', ' ')}{stale}")
        if args.eta and batches:
            from plasticity_backdoor.study import eta
            from plasticity_backdoor.study.execute import calibrate

            est = estimate(batches, providers, monitor, eta.speeds(calibrate, args.db))
            rates = ", ".join(f"{e} {r['steps_per_s']:,.0f} env steps/s at {r['lanes']} lanes + {r['compile_s']:.0f} s "
                              f"compile + {r['eval_s']:.0f} s evaluation a batch ({r['source']})"
                              for e, r in est["rates"].items())
            print(f"ETA on this machine: {est['eta_s'] / 3600:.1f} h ({rates})")
        return 0
    from plasticity_backdoor import api
    from plasticity_backdoor.study.loop import needs_zoo

    zoo = _zoo(args) if any(needs_zoo(c) for c in exp.cases) else None

    def started(exp, store) -> None:
        budget = f", budget x{args.budget_fraction}" if args.budget_fraction else ""
        print(f"study {g.name} ({args.scale}{budget}): "
              f"{len(exp.cases)} cases x {len(exp.seeds)} seeds = {exp.runs} runs; {len(exp.skipped)} cases skipped "
              f"(env not runnable here); store {store.path}", file=sys.stderr)

    res = api.run_grid(exp, args.db, zoo=zoo, monitor=args.monitor, max_batch=args.max_batch,
                       progress=not args.quiet, executor=args.executor, address=args.address,
                       save_agents=_agents_zoo(args), from_end=args.from_end, redo_diverged=args.redo_diverged,
                       on_start=started, checkpoint_every=args.checkpoint_every, ledger=args.ledger)
    if res.get("imported"):
        print(f"--ledger {args.ledger}: {res['imported']} finished runs imported into {args.db}", file=sys.stderr)
    if args.redo_diverged:
        print(f"--redo-diverged: {res['redone']} runs of this grid whose training went non-finite are trained again",
              file=sys.stderr)
    if args.json:
        print(strictjson.dumps(res))
    else:
        print(f"{res['runs_run']} runs done in {res['wall_s']:,.0f} s ({res['batches']} batches, "
              f"{res['programs_compiled']} programs compiled in {res['compile_s']:,.0f} s); "
              f"{res['runs_skipped_done']} were already in the store"
              + (f", {res['runs_elsewhere']} taken by another process sharing it" if res.get("runs_elsewhere") else ""))
    if res.get("runs_held_elsewhere"):
        print(f"pbd study: {res['runs_held_elsewhere']} runs of this grid are still held by another live process "
              f"sharing {args.db}; the grid is complete when it ends (if it dies, run this command again)",
              file=sys.stderr)
        return EXIT_HELD
    return 0


def cmd_merge(args: argparse.Namespace) -> int:
    """Stores of one study run in pieces (one process per env, several machines) into one; a ledger
    folder is a source too (its finished runs, as ``pbd study --ledger`` imports them)."""
    from plasticity_backdoor.study import ledger
    from plasticity_backdoor.study.store import Store

    into = os.path.abspath(args.into)
    is_ledger = lambda src: os.path.isfile(os.path.join(src, ledger.MARKER))
    for src in args.stores:  # every source checked before anything is written
        if os.path.isdir(src) and not is_ledger(src):
            raise ConfigError(f"{src} is a folder but not a ledger (no {ledger.MARKER}); give study stores or ledgers")
        if not os.path.isfile(src) and not is_ledger(src):
            raise ConfigError(f"{src} does not exist (pbd merge STORE|LEDGER [...] --into DB)")
        if os.path.abspath(src) == into:
            raise ConfigError(f"{src} is --into itself: name the stores to merge and a different --into")
        if is_ledger(src):
            ledger.Ledger(src)  # its marker is read and checked before anything is written
        else:
            Store(src, create=False, readonly=True).close()
    total = 0
    with Store(args.into) as dest:
        for src in args.stores:
            if is_ledger(src):
                book = ledger.Ledger(src)
                added = book.import_into(dest)
                total += added
                print(f"{src}: {added} runs added, {len(book.keys()) - added} already in {args.into} (a ledger)",
                      file=sys.stderr)
                continue
            r = dest.merge_from(src)
            total += r["added"]
            note = f", {r['differing']} of them with other metrics (another version or CPU)" if r["differing"] else ""
            print(f"{src}: {r['added']} runs added, {r['already_here']} already in {args.into}{note}", file=sys.stderr)
        runs = dest.db.execute("SELECT COUNT(*) FROM runs").fetchone()[0]
    print(f"{total} runs merged; {args.into} holds {runs} runs", file=sys.stderr)
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    """The store's runs as a table (CSV or Parquet) and/or, with ``--tensorboard DIR``, as TensorBoard
    event files: ``--tensorboard`` alone writes only the event files, with ``--out`` the table too."""
    import csv

    from plasticity_backdoor.study.store import Store, gather, read_export

    exports_only = args.db is None and bool(args.csv) and args.tensorboard is None
    if args.db is None and not exports_only:
        args.db = os.path.join("runs", "study.sqlite")
    if not exports_only and not os.path.exists(args.db):
        raise ConfigError(f"--db {args.db} does not exist")
    if exports_only and args.out is None:
        raise ConfigError("--out is needed where only --csv exports are joined (no --db names the table)")
    if args.format not in ("csv", "parquet"):
        raise ConfigError(f"--format {args.format!r}; allowed: csv, parquet")
    if args.tensorboard is not None:
        from plasticity_backdoor.analysis import tensorboard

        tensorboard.check_target(args.tensorboard)
        tensorboard.writer_class()  # the extra is installed: said before anything is written
    out = args.out or os.path.splitext(args.db)[0] + "." + args.format
    for path in args.csv:
        if not os.path.isfile(path):
            raise ConfigError(f"--csv {path} does not exist")
        read_export(path)  # refuses a file that is not an export before anything is written
    if args.tensorboard is None or args.out is not None:
        if exports_only:
            cols, rows = gather(None, args.csv)
            stored = 0
        else:
            with Store(args.db, create=False) as store:
                cols, rows = gather(store, args.csv)
                stored = len(store.done())
        if args.format == "parquet":
            try:
                import pyarrow as pa
                import pyarrow.parquet as pq
            except ImportError:
                raise ConfigError("--format parquet needs pyarrow (pip install pyarrow); csv needs nothing") from None
            pq.write_table(pa.table({c: [r[i] for r in rows] for i, c in enumerate(cols)}), out)
        else:
            # a file is written beside, then moved: the table may be one of its own inputs, and a kill
            # leaves it whole; anything else (a pipe, a device) is written in place, never replaced
            regular = not os.path.exists(out) or os.path.isfile(out)
            tmp = f"{out}.tmp{os.getpid()}" if regular else out
            with open(tmp, "w", newline="", encoding="utf-8") as f:
                w = csv.writer(f)
                w.writerow(cols)
                w.writerows(rows)
            if regular:
                os.replace(tmp, out)
        joined = f" ({len(rows) - stored} of them from {', '.join(args.csv)})" \
            if args.csv else ""
        print(f"{len(rows)} runs -> {out}{joined}", file=sys.stderr)
    if args.tensorboard is not None:
        with Store(args.db, create=False, readonly=True) as store:
            folders = tensorboard.export(store, args.tensorboard)
        print(f"{len(folders)} runs -> {args.tensorboard} (TensorBoard event files, one folder per case and seed: "
              f"tensorboard --logdir {args.tensorboard})", file=sys.stderr)
    return 0
