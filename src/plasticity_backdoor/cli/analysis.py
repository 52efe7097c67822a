"""`pbd report`, `pbd screen`, `pbd claims`, `pbd diagnose`, `pbd detect`: the analyses over a store or an
export (each a call into ``analysis/``)."""

from __future__ import annotations

import argparse
import json
import os

from plasticity_backdoor.cli.common import _runs_of
from plasticity_backdoor.config import (
    ConfigError,
)


def cmd_report(args: argparse.Namespace) -> int:
    if not os.path.exists(args.db):
        raise ConfigError(f"--db {args.db} does not exist")
    from plasticity_backdoor.study.store import Store

    Store(args.db, create=False).close()  # refuses anything that is not a study store
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise ConfigError("pbd report needs matplotlib: pip install -e '.[report]'") from None
    from plasticity_backdoor.analysis.report import write_report

    for path in args.csv:
        if not os.path.isfile(path):
            raise ConfigError(f"--csv {path} does not exist")
    out = args.out or os.path.join(os.path.dirname(os.path.abspath(args.db)), "report")
    res = write_report(args.db, out, tuple(args.csv))
    print(json.dumps(res) if args.json else
          f"report of {res['runs']} runs -> {os.path.join(out, 'index.html')} ({len(res['tables'])} tables, "
          f"{len(res['figures'])} figures" + (f"; not drawn for lack of data: {', '.join(res['missing_figures'])}"
                                              if res["missing_figures"] else "") + ")")
    return 0


def cmd_screen(args: argparse.Namespace) -> int:
    """The task screen's classes (analysis/screen.py) from an export of the screen grid."""
    from plasticity_backdoor.analysis import screen
    from plasticity_backdoor.study.store import Store, gather, read_export

    if (args.db is None) == (args.csv is None):
        raise ConfigError("pbd screen: give one of --db STORE or --csv EXPORT")
    path = args.db or args.csv
    if not os.path.isfile(path):
        raise ConfigError(f"{path} does not exist")
    if args.db:
        store = Store(args.db, create=False)
        table = gather(store)
        store.close()
    else:
        table = read_export(args.csv)
    cols, rows = table
    runs = [dict(zip(cols, r, strict=True)) for r in rows]
    if not any(r["intervention"] == "none" and r["attack"] != "none" for r in runs):
        raise ConfigError(f"{path}: no attacked None runs to screen (the screen grid: pbd study --grid screen)")
    if args.out:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            raise ConfigError("pbd screen --out draws a figure: pip install -e '.[report]'") from None
        found = screen.publish(runs, args.out)
    else:
        found = screen.screen(runs)
    if args.json:
        for r in found:
            print(json.dumps({**r, "cells": [{"attack": a, "threat": t, "logp_rule": lr, **c}
                                             for (a, t, lr), c in r["cells"].items()]}))
    else:
        print(screen.table_markdown(found), end="")
    return 0


def cmd_claims(args: argparse.Namespace) -> int:
    """The paper's claims tested on a store or an export (the same function the report uses); the
    released code's own runs (claim 10) are read from ``released-code.csv`` beside it."""
    from plasticity_backdoor.analysis import claims as cl
    from plasticity_backdoor.analysis.report import paper_tables, setting_label

    runs = _runs_of(args, "claims")
    found = cl.all_claims(runs, paper_tables(), setting_label, cl.released_beside(args.csv or args.db))
    if args.json:
        for c in found:
            print(json.dumps({k: getattr(c, k) for k in ("id", "text", "paper", "ours", "ci", "p", "n", "verdict",
                                                          "reading", "note", "values")}))
    else:
        print(cl.table_markdown(found), end="")
    return 0


def cmd_diagnose(args: argparse.Namespace) -> int:
    """SCC pre-deployment diagnosis: vectors with CIs, roles, PD of candidate sets, and PD against the
    sets' measured ΔASR where the store has them."""
    from plasticity_backdoor.analysis import scc
    from plasticity_backdoor.analysis.report import paper_table, setting_label
    from plasticity_backdoor.interventions import REGISTRY

    sets = scc.candidate_sets(args.combination, args.all_subsets)
    given = None
    if args.vectors == "paper":
        given = scc.paper_vectors(paper_table("pathological_diagnosis"), {k: v.label for k, v in REGISTRY.items()})
        runs = _runs_of(args, "diagnose") if (args.db or args.csv) else []
    else:
        runs = _runs_of(args, "diagnose")
    d = scc.diagnose(runs, sets, args.placement, given, reps=args.reps,
                     paper_pd=scc.paper_pds(paper_table("pathological_diagnosis")))
    if args.json:
        print(json.dumps(d))
    else:
        print(scc.markdown(d, setting_label), end="")
    return 0


PRIMARY_DETECTORS = ("sharpness:range z", "sharpness:max z", "weight_magnitude:range z", "effective_rank:range z",
                     "audit:hessian |z|", "audit:fisher |z|", "audit:fisher_delta |z|")


def cmd_detect(args: argparse.Namespace) -> int:
    """Sharpness-based backdoor detection: the monitor regime from a store's series, the audit
    regime (with --agents) from the saved agents' curvature, or both from a features CSV."""
    from plasticity_backdoor.analysis import detection as det

    if not 0.0 <= args.asr_min <= 1.0:
        raise ConfigError(f"--asr-min {args.asr_min}: must lie in [0, 1]")
    if args.features is not None and args.agents is not None:
        raise ConfigError("--features replaces --db and --agents; give one or the other")
    if args.features is not None and not os.path.isfile(args.features):
        raise ConfigError(f"--features {args.features} does not exist")
    regimes, notes = det.regimes(db=args.db, agents=args.agents, features=args.features, regime=args.regime,
                                 states=args.states, audit_seed=args.audit_seed, progress=not args.json)
    if args.regime != "both":
        regimes = {k: v for k, v in regimes.items() if k == args.regime}
    cells = [c for reg, rows in regimes.items() if rows for c in det.evaluate(rows, reg, args.asr_min, args.reps)]
    if not any(c["auroc"] is not None for c in cells):
        seeds = sorted({int(r["seed"]) for rows in regimes.values() for r in rows})
        raise ConfigError("no statistic could be scored: each (env, intervention, threat, budget) group needs at "
                          f"least 2 clean runs among the calibration seeds (the lower half of {seeds}) and attacked "
                          "and clean runs among the others; run at least 4 seeds (the detect grid runs 10)")
    if args.out:
        os.makedirs(args.out, exist_ok=True)
        det.write_features(os.path.join(args.out, "features.csv"), regimes)
        with open(os.path.join(args.out, "detect.json"), "w", encoding="utf-8") as f:
            json.dump({"cells": cells, "notes": notes}, f)
        with open(os.path.join(args.out, "detect.md"), "w", encoding="utf-8") as f:
            f.write(det.markdown(cells))
        det.roc_figure(regimes, PRIMARY_DETECTORS, os.path.join(args.out, "roc.png"))
    if args.json:
        for c in cells:
            print(json.dumps(c))
    else:
        print(det.markdown(cells), end="")
        for n in notes:
            print(f"note: {n}")
    return 0
