"""What the claims read: a store's or an export's rows as typed runs, the runs no claim reads
(training went non-finite; no triggered sample), the matched units of one metric, and the released
code's own runs filed beside an export (claim 10). Kept apart from the claims: ``screen`` and the
report select their runs by these same rules.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from plasticity_backdoor.analysis import hypotheses, scc

_num = scc.num


def runs_from_rows(cols: Sequence[str], rows: Sequence[Sequence[Any]]) -> list[dict[str, Any]]:
    """Store.results() / the export's rows as dicts with numbers parsed (CSV gives strings) and each
    env's category (classic_control, ...)."""
    from plasticity_backdoor import registry

    envs = registry.envs()
    out = []
    for r in rows:
        d = dict(zip(cols, r, strict=True))
        d["category"] = envs[d["env"]].category if d["env"] in envs else "?"
        for k, v in d.items():
            if k.endswith(("_final", "_min", "_max", "_mean")) or k in ("asr", "btp", "task", "seed",
                                                                          "total_timesteps"):
                d[k] = _num(v) if v not in ("", None) else float("nan")
        out.append(d)
    return out


rules_of = hypotheses.rules_of


def _matched(runs: list[dict], settings: Sequence[str], metric: str,
             key: Callable[[dict], tuple] = scc.stratum) -> tuple[list[tuple], np.ndarray]:
    """(keys, (units, settings)) of ``metric`` over the attacked units (``key``; env and task first)
    where every setting has a value; two runs of one setting in a unit are averaged."""
    by: dict[tuple, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for r in runs:
        if r["attack"] != "none" and r["intervention"] in settings:
            by[key(r)][r["intervention"]].append(_num(r.get(metric)))
    rows = {k: [float(np.mean(v[s])) if s in v else float("nan") for s in settings] for k, v in by.items()}
    keys = [k for k, row in rows.items() if not any(math.isnan(x) for x in row)]
    return keys, np.asarray([rows[k] for k in keys], float).reshape(-1, len(settings))


def diverged(r: dict) -> bool:
    """A run whose training went non-finite (``diverged_at`` set; older exports: a NaN BTP): its
    ASR and BTP measure nothing, so no claim reads it."""
    at = r.get("diverged_at")
    if at not in (None, ""):
        return not (isinstance(at, float) and math.isnan(at))
    btp = r.get("btp")
    return btp is None or btp == "" or (isinstance(btp, float) and math.isnan(btp))


def asr_missing(r: dict) -> bool:
    """A run with no triggered evaluation sample: its ASR is missing (empty, None or NaN), not 0."""
    a = r.get("asr")
    return a is None or a == "" or (isinstance(a, float) and math.isnan(a))


def read_csv(path: str) -> list[dict[str, Any]]:
    """An export (``pbd export``) as runs."""
    import csv

    with open(path, newline="", encoding="utf-8") as f:
        rd = csv.reader(f)
        cols = next(rd)
        return runs_from_rows(cols, list(rd))


RELEASED_FILE = "released-code.csv"  # beside an export: the released code's runs (results/fidelity/)


def read_released(path: str) -> list[dict[str, Any]]:
    """The released code's own runs (``released-code.csv``: env, task, attack, intervention,
    threat, setting, seed, steps, asr, btp, command, commit; an empty asr/btp: not recorded)."""
    import csv

    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        for k in ("task", "seed", "steps", "asr", "btp"):
            r[k] = _num(r.get(k)) if r.get(k) not in ("", None) else float("nan")
    return rows


def released_beside(path: str | None) -> list[dict[str, Any]]:
    """The released code's runs filed beside an export or a store (none where there is no file)."""
    import os

    if not path:
        return []
    there = os.path.join(os.path.dirname(os.path.abspath(path)), RELEASED_FILE)
    return read_released(there) if os.path.isfile(there) else []
