"""The `pbd` parser and entry point: every command group's flags, and the one place user errors
become one line and exit code 2 (3: runs still held elsewhere; 4: the disk is full)."""

from __future__ import annotations

import argparse
import os
import sqlite3
import sys
from collections.abc import Sequence

from plasticity_backdoor.cli.analysis import cmd_claims, cmd_detect, cmd_diagnose, cmd_report, cmd_screen
from plasticity_backdoor.cli.common import (
    EXIT_DISK,
    EXIT_USAGE,
    _add_case_args,
    _arg,
    _csv,
    _fraction,
    _Parser,
    _positive_int,
    _sharpness_options,
    _timesteps,
)
from plasticity_backdoor.cli.run import cmd_bench, cmd_run, cmd_tasks
from plasticity_backdoor.cli.study import cmd_export, cmd_merge, cmd_study
from plasticity_backdoor.cli.zoo import cmd_zoo_list, cmd_zoo_train, cmd_zoo_verify
from plasticity_backdoor.config import (
    ConfigError,
)
from plasticity_backdoor.study import inflight


def _checkpoint_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint-every", type=_arg(float, lambda v: v >= 0, "seconds >= 0"), default=None,
                   metavar="SECONDS",
                   help="save each run in training at least this often (default 600; 0: never), and on SIGTERM / "
                        "SIGINT before exiting; the same command resumes from the newest checkpoint")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="pbd", description="plasticity-backdoor: plasticity interventions vs DRL backdoors")
    sub = p.add_subparsers(dest="cmd", parser_class=_Parser)
    r = sub.add_parser("run", help="train and evaluate one case over K seeds (vmapped)")
    _add_case_args(r)
    r.add_argument("--seeds", type=_positive_int, default=3, help="number of seeds (default 3)")
    r.add_argument("--json", action="store_true", help="JSON lines: one per seed, then the aggregate")
    r.add_argument("--out", default=None, metavar="FILE", help="append the JSON lines to FILE (default: none written)")
    r.add_argument("--quiet", action="store_true", help="no progress line")
    r.add_argument("--monitor", action=argparse.BooleanOptionalAction, default=True,
                   help="pathology time series (weight magnitude, effective rank, sharpness, dormant ratio, "
                        "gradient alignment); on by default")
    r.add_argument("--save-agents", default=None, metavar="DIR",
                   help="save every seed's trained agent into this zoo folder (msgpack + sidecar), for "
                        "`pbd detect --agents DIR` (default: not saved)")
    r.add_argument("--monitor-wrt", default="params",
                   help="gradient alignment w.r.t. actor parameters (default) or the input (reference code)")
    _sharpness_options(r)
    _checkpoint_options(r)
    r.add_argument("--checkpoint-dir", default=None, metavar="DIR",
                   help="where the run's in-flight checkpoint lives (default $PBD_CHECKPOINTS, else "
                        "~/.cache/plasticity_backdoor/checkpoints); the same command resumes from it")
    r.set_defaults(fn=cmd_run)
    t = sub.add_parser("tasks", help="print the backdoor task table")
    t.add_argument("--env", default=None, help="only this env's tasks (default: every env's)")
    t.add_argument("--tasks-file", action="append", default=[], metavar="F.toml",
                   help="add user backdoor tasks from a TOML file (repeatable; default: the packaged tasks only)")
    t.add_argument("--json", action="store_true", help="one JSON line per task")
    t.set_defaults(fn=cmd_tasks)
    b = sub.add_parser("bench", help="throughput: TrojDRL case (1 and K seeds) vs bare PPO, CartPole")
    b.add_argument("--timesteps", type=_timesteps, default=None,
                   help="env steps (default 300,000; with --monitor, CartPole's budget)")
    b.add_argument("--seeds", type=_positive_int, default=None,
                   help="vmapped seeds figure (default 8); with --monitor, the lanes the monitor is timed at "
                        "(default 1; the fidelity grid's batches are 12)")
    b.add_argument("--repeats", type=_positive_int, default=3, help="timed repeats, the median reported (default 3)")
    b.add_argument("--intervention", default=None,
                   help="instead: the TrojDRL case with this intervention vs none (time ratio; default: not run)")
    b.add_argument("--intervention-seeds", type=_positive_int, default=1,
                   help="seeds vmapped in the --intervention comparison (default 1)")
    b.add_argument("--monitor", action="store_true",
                   help="instead: the TrojDRL case with pathology monitoring vs without (cost in %% of steps/s)")
    _sharpness_options(b)
    b.add_argument("--env", default=None,
                   help="instead: a host env (e.g. LunarLander-v3): raw Gymnasium vector env vs PPO rollout "
                        "collection vs the whole case, steps/s (default: not run)")
    b.add_argument("--rollouts", type=_positive_int, default=2,
                   help="rollouts per timed repeat (with --env; default 2)")
    b.add_argument("--lanes", type=_positive_int, default=1,
                   help="with a host --env: seeds vmapped, their envs stepped together (a study batch's width; "
                        "default 1)")
    b.add_argument("--env-workers", default="0,1,auto",
                   help="with a host --env: layouts to compare, comma-separated: 0 steps the envs in the trainer's "
                        "process, N in N env processes, auto the layout a run takes here (measured once per "
                        "machine; default 0,1,auto)")
    b.add_argument("--algo", default=None, help="with an MPE --env: ddpg (default) or maddpg")
    b.add_argument("--json", action="store_true", help="one JSON line of the measurements")
    b.set_defaults(fn=cmd_bench)
    st = sub.add_parser("study", help="run a grid of cases into a SQLite store (resumable); `status` summarises")
    st.add_argument("action", nargs="?", default="run", choices=("run", "status"),
                    help="run (default): train the grid's missing runs into --db; status: what --db holds")
    st.add_argument("--grid", default=None, help="required (no default): a packaged grid (rq1, rq3, conventional, "
                                                 "ablation-hparams, ablation-to, fidelity, mpe, detect, screen, "
                                                 "headline) or F.toml")
    st.add_argument("--scale", default="paper", help="smoke (2%% budget, 1 seed), reduced (25%%), paper (default)")
    st.add_argument("--budget-fraction", type=_fraction, default=None,
                    help="fraction of each env's paper budget, in (0, 1] (default: the scale's times the grid's)")
    st.add_argument("--seeds", type=_positive_int, default=None, help="seeds per case (default: the scale's)")
    for name in ("envs", "tasks", "attacks", "interventions", "threats"):
        st.add_argument(f"--{name}", default=None, help=f"comma-separated {name} to keep (default: all of the grid's)")
    st.add_argument("--db", default=os.path.join("runs", "study.sqlite"),
                    help="the study store (SQLite; default runs/study.sqlite), created if missing")
    st.add_argument("--zoo", default=None, metavar="DIR",
                    help="provider zoo folder for TM-Post and BadRL-TO (default $PBD_ZOO or "
                         "~/.cache/plasticity_backdoor/zoo)")
    st.add_argument("--monitor", action=argparse.BooleanOptionalAction, default=True,
                    help="record the pathology time series of every run (default on)")
    st.add_argument("--save-agents", default=None, metavar="DIR",
                    help="save every run's trained agent into this zoo folder, for `pbd detect --agents DIR` "
                         "(default: not saved)")
    st.add_argument("--max-batch", type=_positive_int, default=64,
                    help="most (case, seed) runs per vmapped batch (default 64)")
    st.add_argument("--redo-diverged", action="store_true",
                    help="train again this grid's stored runs whose training went non-finite (diverged_at, or no "
                         "BTP), e.g. after a numerical fix")
    st.add_argument("--from-end", action="store_true",
                    help="take the batches last first: for a second process sharing the store (--db)")
    st.add_argument("--executor", default="local", help="local (default) or ray")
    st.add_argument("--address", default=None, help="Ray cluster address (default: start a local one)")
    st.add_argument("--list", action="store_true",
                    help="print the cases, the runs and env steps still to do (against --db), and stop")
    st.add_argument("--no-eta", dest="eta", action="store_false",
                    help="with --list: skip the ETA (default: shown, from the store's runs or a short cached "
                         "measurement per env)")
    st.add_argument("--json", action="store_true", help="the summary (or the status) as one JSON line")
    st.add_argument("--quiet", action="store_true", help="no progress lines")
    _checkpoint_options(st)
    st.add_argument("--ledger", default=None, metavar="DIR",
                    help="a campaign ledger (a folder to commit): its finished runs are imported into --db and "
                         "skipped, its providers reused, its checkpoints resumed; each finished run, provider and "
                         "checkpoint is written back (default: no ledger)")
    st.set_defaults(fn=cmd_study)
    rp = sub.add_parser("report", help="tables (with the paper's values), statistics and figures of a study store")
    rp.add_argument("--db", default=os.path.join("runs", "study.sqlite"),
                    help="the study store (default runs/study.sqlite)")
    rp.add_argument("--out", default=None, metavar="DIR", help="default: report/ beside the store")
    rp.add_argument("--csv", action="append", default=[], metavar="EXPORT",
                    help="a `pbd export` CSV whose runs the store lacks joins the tables and claims (repeatable; "
                         "default: none)")
    rp.add_argument("--json", action="store_true", help="the report's tables and tests as one JSON document")
    rp.set_defaults(fn=cmd_report)
    cp = sub.add_parser("claims", help="the paper's claims tested on a store or an export: paper, ours, CI, verdict")
    cp.add_argument("--db", default=None, help="a study store (no default: give --db or --csv)")
    cp.add_argument("--csv", default=None, help="or a `pbd export` CSV (what results/<study>/ publishes; no default)")
    cp.add_argument("--json", action="store_true", help="one JSON line per claim")
    cp.set_defaults(fn=cmd_claims)
    sc = sub.add_parser("screen", help="which backdoor tasks can show an intervention moving ASR (the screen grid)")
    sc.add_argument("--db", default=None, help="a store of the screen grid (no default: give --db or --csv)")
    sc.add_argument("--csv", default=None, help="or its export (no default)")
    sc.add_argument("--out", default=None, metavar="DIR",
                    help="write screen.md, screen.csv and screen.png here (default: print only)")
    sc.add_argument("--json", action="store_true", help="one JSON line per task")
    sc.set_defaults(fn=cmd_screen)
    dg = sub.add_parser("diagnose", help="SCC diagnosis: pathological vectors, roles, PD of intervention sets, "
                                         "PD vs measured ΔASR")
    dg.add_argument("--db", default=None, help="a study store with None and the seven interventions monitored "
                                                "(no default: give --db or --csv)")
    dg.add_argument("--csv", default=None, help="or a `pbd export` CSV (no default)")
    dg.add_argument("--combination", action="append", default=[], metavar="A",
                    help="a set to diagnose (a combination's name or a '+'-joined set; repeatable; default: "
                         "the paper's five and All)")
    dg.add_argument("--all-subsets", action="store_true", help="every set of two or more of the seven")
    dg.add_argument("--vectors", default="store", choices=("store", "paper"),
                    help="the store's vectors (default) or the paper's published ones (S&P, WD, LN only)")
    dg.add_argument("--placement", default="paper", choices=("paper", "reference"),
                    help="LN / SN runs of this placement: paper (default) or reference (critic only, as the "
                         "released code)")
    dg.add_argument("--reps", type=_positive_int, default=2000, help="bootstrap replicates (default 2,000)")
    dg.add_argument("--json", action="store_true", help="the diagnosis as JSON")
    dg.set_defaults(fn=cmd_diagnose)
    dt = sub.add_parser("detect", help="sharpness-based backdoor detection: AUROC [CI], TPR at 5%% FPR, per "
                                       "intervention / threat / held-out env")
    dt.add_argument("--db", default=os.path.join("runs", "study.sqlite"),
                    help="a study store with attacked and clean runs (default runs/study.sqlite)")
    dt.add_argument("--agents", default=None, metavar="DIR",
                    help="audit the agents saved there (`pbd study --save-agents DIR`): Hessian and Fisher on clean "
                         "rollouts (default: no audit)")
    dt.add_argument("--features", default=None, metavar="CSV",
                    help="instead of --db / --agents: the features.csv a `pbd detect --out DIR` wrote (what "
                         "results/<study>/ publishes; default: none)")
    dt.add_argument("--regime", default="both", choices=("monitor", "audit", "both"),
                    help="monitor (the training's own sharpness series), audit (Hessian and Fisher of saved agents) "
                         "or both (default)")
    dt.add_argument("--states", type=_positive_int, default=1024, help="clean states per audited agent (default 1,024)")
    dt.add_argument("--audit-seed", type=int, default=0, help="the defender's rollout seed (default 0)")
    dt.add_argument("--asr-min", type=float, default=0.5,
                    help="the 'effective backdoor' positives' ASR floor (default 0.5)")
    dt.add_argument("--reps", type=_positive_int, default=2000, help="bootstrap replicates (default 2,000)")
    dt.add_argument("--out", default=None, metavar="DIR",
                    help="also write features.csv, detect.md, detect.json and roc.png there (default: print only)")
    dt.add_argument("--json", action="store_true", help="one JSON line per (statistic, subset, positives) cell")
    dt.set_defaults(fn=cmd_detect)
    ex = sub.add_parser("export", help="a study store's finished runs as CSV (or Parquet with pyarrow), "
                                        "or as TensorBoard event files")
    ex.add_argument("--db", default=None,
                    help="the study store (default runs/study.sqlite; none where only --csv exports are joined)")
    ex.add_argument("--format", default="csv", choices=("csv", "parquet"),
                    help="csv (default) or parquet (needs pyarrow)")
    ex.add_argument("--out", default=None, metavar="FILE",
                    help="the table's file (default: the store's name with .csv or .parquet)")
    ex.add_argument("--csv", action="append", default=[], metavar="EXPORT",
                    help="append the runs of an earlier export that the store lacks (repeatable): one CSV for a "
                         "study whose first store survives only as its export, or, without --db, one CSV of "
                         "several exports (a ledger's runs.csv among them; the first copy of a run is kept); "
                         "default: none)")
    ex.add_argument("--tensorboard", default=None, metavar="DIR",
                    help="write every stored run's curves and final metrics as TensorBoard event files under DIR, "
                         "one folder per (case, seed) (the tensorboard extra); alone it writes no table, with "
                         "--out both (default: none)")
    ex.set_defaults(fn=cmd_export)
    mg = sub.add_parser("merge", help="copy the finished runs of study stores into one (runs it lacks only)")
    mg.add_argument("stores", nargs="+", metavar="STORE",
                    help="the study stores to copy from, or ledger folders (`pbd study --ledger`; their finished "
                         "runs); one or more, only read, never written")
    mg.add_argument("--into", required=True, metavar="DB",
                    help="required: the store to merge into (created if missing)")
    mg.set_defaults(fn=cmd_merge)
    z = sub.add_parser("zoo", help="provider agents for TM-Post: train, list, verify")
    zsub = z.add_subparsers(dest="zoo_cmd", parser_class=_Parser)
    zt = zsub.add_parser("train", help="train clean provider agents (missing seeds only) and store them")
    zt.add_argument("--env", default="CartPole-v1", help="env id (default CartPole-v1)")
    zt.add_argument("--intervention", default=None,
                    help="the provider's intervention set, as `pbd run --intervention` (default none)")
    zt.add_argument("--placement", default=None, help="paper (default) or reference: where LN/SN sit")
    zt.add_argument("--hp", action="append", default=[], metavar="KEY=VALUE",
                    help="intervention hyperparameter (repeatable; default: the env's)")
    zt.add_argument("--config", default=None, metavar="F.toml",
                    help="TOML with an [intervention] table, as `pbd run --config` (default: none)")
    zt.add_argument("--seeds", type=_positive_int, default=3, help="provider seeds 0..N-1 (default 3)")
    g = zt.add_mutually_exclusive_group()
    g.add_argument("--timesteps", type=_timesteps, default=None, help="env steps per seed (default: the env's budget)")
    g.add_argument("--scale", type=_fraction, default=None,
                   help="fraction of the env's budget, in (0, 1] (default 1; more is --timesteps)")
    zt.add_argument("--json", action="store_true", help="one JSON line per provider seed")
    zt.add_argument("--quiet", action="store_true", help="no progress line")
    _checkpoint_options(zt)
    zt.set_defaults(fn=cmd_zoo_train)
    zl = zsub.add_parser("list", help="what the zoo holds (env, intervention, seed, release BTP, size, date)")
    zl.add_argument("--env", default=None, help="only this env's providers (default: all)")
    zl.add_argument("--json", action="store_true", help="one JSON line per checkpoint")
    zl.set_defaults(fn=cmd_zoo_list)
    zv = zsub.add_parser("verify", help="check every checkpoint's sidecar, sha256 and format")
    zv.set_defaults(fn=cmd_zoo_verify)
    for q in (zt, zl, zv):
        q.add_argument("--zoo", default=None, metavar="DIR",
                       help="zoo folder (default $PBD_ZOO or ~/.cache/plasticity_backdoor/zoo)")
    return p


def _runs_host_envs(args: argparse.Namespace) -> bool:
    """Whether the command steps Gymnasium simulators (it then runs XLA inline; see inline_dispatch)."""
    from plasticity_backdoor import registry
    from plasticity_backdoor.envs import host_envs

    names = [getattr(args, "env", None), *_csv(getattr(args, "envs", None))]
    table = registry.envs()
    return any(n in table and host_envs.is_host(table[n]) for n in names if n)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if not getattr(args, "cmd", None):
            parser.print_help()
            return EXIT_USAGE
        if args.cmd == "run" and args.scope is not None and args.scope not in ("lockstep", "one-env"):
            raise ConfigError(f"--scope {args.scope!r}; allowed: lockstep, one-env")
        if args.cmd == "zoo" and not getattr(args, "zoo_cmd", None):
            raise ConfigError("pbd zoo: say train, list or verify")
        if args.cmd in ("run", "bench", "zoo", "study"):
            from plasticity_backdoor.programs import enable_compilation_cache

            enable_compilation_cache()
            if _runs_host_envs(args):
                from plasticity_backdoor.envs.host_envs import inline_dispatch

                inline_dispatch()
        with inflight.preemptible():
            return int(args.fn(args) or 0)
    except inflight.Preempted as e:
        print(f"pbd: {e}: the runs in training saved their checkpoints (unless --checkpoint-every 0); the same "
              "command resumes them", file=sys.stderr)
        return 128 + e.signum
    except ConfigError as e:
        print(f"pbd: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("pbd: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `pbd tasks | head`
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except (OSError, sqlite3.OperationalError) as e:
        if not _disk_full(e):
            raise
        print(f"pbd: error: the disk is full ({e}): nothing half-written is kept (a store's every run is "
              "written in one transaction, checkpoints and zoo files atomically); free space and run the same "
              "command again to resume", file=sys.stderr)
        return EXIT_DISK


def _disk_full(e: BaseException) -> bool:
    """A write that failed for want of space: ENOSPC, a quota, a file-size limit, SQLite's FULL."""
    import errno

    if isinstance(e, sqlite3.OperationalError):
        return "full" in str(e).lower() or getattr(e, "sqlite_errorcode", None) == sqlite3.SQLITE_FULL
    return e.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
