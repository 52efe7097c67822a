"""Sharpness-based backdoor detection (`pbd detect`), which the paper proposes and never builds.

Two regimes share one evaluation:
- **monitor**: features of the pathology series a study already stored per run. On log10|lambda| of
  sharpness: its range over training, maximum, final value and largest jump between samples; the
  same four of weight magnitude and effective rank as baselines; for TM-Post also final - first
  (the first sample is taken before post-training's first optimizer step, so it measures the
  provider's own checkpoint, on the first post-training minibatch).
- **audit**: a released agent's curvature on the defender's own clean rollouts (``analysis.audit``):
  log10|lambda| of the actor loss's Hessian and log10 of the policy Fisher's top eigenvalue; for
  TM-Post also the change from the provider's own checkpoint.

Scales differ across tasks (the paper's first challenge), so every feature is z-scored against the
clean agents of the same env, algorithm, intervention and threat from a calibration split (the lower
half of the seeds); the other half is the test split. Negatives are runs without attack matched on
env, intervention, threat and budget (for TM-Post: clean post-training from the same provider, the
paper's second challenge). Scores: z (attacked means larger) and |z| (either way).

Statistics: AUROC (ties count 1/2) with a 95% bootstrap CI that resamples positives and negatives
within each env (fixed seed), TPR at 5% FPR, n+/n-; overall, per env, per intervention, per
threat, per (intervention, threat), and leave-one-env-out (the 5%-FPR threshold set on the other
envs' negatives).
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.stats import rankdata

from plasticity_backdoor.config import ConfigError

REPS = 2000
SEED = 0
FPR = 0.05
MONITORED = ("sharpness", "weight_magnitude", "effective_rank")
SHAPES = ("range", "max", "final", "jump")


# -- statistics ------------------------------------------------------------------------------------
def auroc(scores: Sequence[float], labels: Sequence[int]) -> float:
    """P(score of a positive > score of a negative), ties counted 1/2 (Mann-Whitney U / n+ n-)."""
    s, y = np.asarray(scores, float), np.asarray(labels, bool)
    n1, n0 = int(y.sum()), int((~y).sum())
    if n1 == 0 or n0 == 0:
        return float("nan")
    r = rankdata(s)
    return float((r[y].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def _auroc_rows(s: np.ndarray, y: np.ndarray) -> np.ndarray:
    """AUROC of every row of (reps, n) scores with (reps, n) labels."""
    r = rankdata(s, axis=1)
    n1 = y.sum(1)
    n0 = y.shape[1] - n1
    return ((r * y).sum(1) - n1 * (n1 + 1) / 2) / np.maximum(n1 * n0, 1)


def threshold_at(negatives: Sequence[float], fpr: float = FPR) -> float:
    """The smallest threshold t with mean(negatives > t) <= fpr (scores above t are flagged)."""
    neg = np.sort(np.asarray(negatives, float))
    if len(neg) == 0:
        return float("nan")
    k = int(math.ceil((1.0 - fpr) * len(neg))) - 1  # at most floor(fpr * n) negatives lie above neg[k]
    return float(neg[min(max(k, 0), len(neg) - 1)])


def tpr_at_fpr(scores: Sequence[float], labels: Sequence[int], fpr: float = FPR) -> float:
    s, y = np.asarray(scores, float), np.asarray(labels, bool)
    if not y.any() or y.all():
        return float("nan")
    return float(np.mean(s[y] > threshold_at(s[~y], fpr)))


def bootstrap_auroc(scores: Sequence[float], labels: Sequence[int], strata: Sequence[Any], reps: int = REPS,
                    seed: int = SEED) -> tuple[float, float]:
    """95% percentile CI of the AUROC, resampling positives and negatives with replacement within
    each stratum (env), so every replicate keeps each env's n+ and n-."""
    s, y = np.asarray(scores, float), np.asarray(labels, bool)
    st = np.asarray([str(x) for x in strata])
    rng = np.random.default_rng(seed)
    cols = []
    for g in sorted(set(st)):
        for cls in (True, False):
            idx = np.flatnonzero((st == g) & (y == cls))
            if len(idx):
                cols.append(idx[rng.integers(0, len(idx), size=(reps, len(idx)))])
    if not cols:
        return float("nan"), float("nan")
    pick = np.concatenate(cols, axis=1)
    a = _auroc_rows(s[pick], y[pick])
    lo, hi = np.quantile(a, [0.025, 0.975])
    return float(lo), float(hi)


# -- features --------------------------------------------------------------------------------------
def _clean(xs: Sequence[Any]) -> np.ndarray:
    v = np.asarray([x for x in xs if x is not None], float)
    return v[np.isfinite(v)]


def series_features(series: dict[str, Sequence[Any]], post: bool) -> dict[str, float]:
    """The monitor regime's features of one run's series (NaN where a series is missing)."""
    out: dict[str, float] = {}
    for name in MONITORED:
        v = _clean(series.get(name, ()))
        if name == "sharpness":
            v = np.log10(np.maximum(np.abs(v), 1e-12))
        ok = len(v) > 0
        out[f"{name}:range"] = float(v.max() - v.min()) if ok else float("nan")
        out[f"{name}:max"] = float(v.max()) if ok else float("nan")
        out[f"{name}:final"] = float(v[-1]) if ok else float("nan")
        out[f"{name}:jump"] = float(np.max(np.abs(np.diff(v)))) if len(v) > 1 else float("nan")
        if post:
            out[f"{name}:delta"] = float(v[-1] - v[0]) if ok else float("nan")
    return out


def audit_features(values: dict[str, float], provider: dict[str, float] | None) -> dict[str, float]:
    """The audit regime's features of one agent (and its provider's audit, for TM-Post)."""
    lg = lambda x: math.log10(max(abs(x), 1e-12))
    out = {"audit:hessian": lg(values["hessian"]), "audit:fisher": lg(values["fisher"])}
    if provider is not None:
        out["audit:hessian_delta"] = out["audit:hessian"] - lg(provider["hessian"])
        out["audit:fisher_delta"] = out["audit:fisher"] - lg(provider["fisher"])
    return out


# -- population and evaluation ---------------------------------------------------------------------
def group(r: dict) -> tuple:
    """What a negative must match: env, algorithm, intervention, threat, budget."""
    return (r["env"], r.get("algo", "ppo"), r["intervention"], r["threat"], r.get("total_timesteps"))


def split_seeds(runs: list[dict]) -> set[int]:
    """The calibration seeds: the lower half of the seeds the runs have."""
    seeds = sorted({int(r["seed"]) for r in runs})
    return set(seeds[: len(seeds) // 2])


def population(runs: list[dict], features: dict[tuple, dict[str, float]]) -> tuple[list[dict], str | None]:
    """Runs that can be evaluated: in a group with both attacked and clean runs, and features.
    Returns (rows, why none) where each row is the run with its ``features``."""
    by: dict[tuple, list[dict]] = defaultdict(list)
    for r in runs:
        if (r["case_id"], int(r["seed"])) in features:
            by[group(r)].append({**r, "features": features[(r["case_id"], int(r["seed"]))]})
    rows = [x for g in by.values() if any(x["attack"] == "none" for x in g) and any(x["attack"] != "none" for x in g)
            for x in g]
    if rows:
        return rows, None
    n_att = sum(1 for r in runs if r["attack"] != "none")
    n_clean = len(runs) - n_att
    return [], (f"no (env, intervention, threat, budget) group has both attacked and clean runs with features "
                f"({n_att} attacked and {n_clean} clean runs, {len(features)} with features)")


def zscores(rows: list[dict], calib: set[int]) -> tuple[dict[str, list[float]], list[dict]]:
    """Per feature, each test row's z against its group's clean calibration rows; and the test rows."""
    by: dict[tuple, list[dict]] = defaultdict(list)
    for r in rows:
        by[group(r)].append(r)
    test = [r for r in rows if int(r["seed"]) not in calib]
    names = sorted({k for r in rows for k in r["features"]})
    z: dict[str, list[float]] = {n: [] for n in names}
    stats: dict[tuple, dict[str, tuple[float, float]]] = {}
    for g, members in by.items():
        cal = [r for r in members if r["attack"] == "none" and int(r["seed"]) in calib]
        stats[g] = {}
        for n in names:
            v = _clean([r["features"].get(n) for r in cal])
            sd = float(np.std(v, ddof=1)) if len(v) > 1 else float("nan")
            stats[g][n] = (float(np.mean(v)) if len(v) else float("nan"), sd)
    for r in test:
        for n in names:
            mu, sd = stats[group(r)][n]
            x = r["features"].get(n, float("nan"))
            z[n].append((x - mu) / sd if sd and sd > 0 and np.isfinite(sd) else float("nan"))
    return z, test


def _cell(scores: np.ndarray, labels: np.ndarray, envs: np.ndarray, reps: int, seed: int) -> dict[str, Any]:
    ok = np.isfinite(scores)
    s, y, e = scores[ok], labels[ok], envs[ok]
    out = {"n_pos": int(y.sum()), "n_neg": int((~y).sum())}
    if out["n_pos"] == 0 or out["n_neg"] == 0:
        return {**out, "auroc": None, "lo": None, "hi": None, "tpr5": None}
    lo, hi = bootstrap_auroc(s, y, e, reps, seed)
    return {**out, "auroc": auroc(s, y), "lo": lo, "hi": hi, "tpr5": tpr_at_fpr(s, y)}


def evaluate(rows: list[dict], regime: str, asr_min: float = 0.5, reps: int = REPS, seed: int = SEED
             ) -> list[dict[str, Any]]:
    """Every (statistic, subset, positives) cell of one regime's evaluation."""
    calib = split_seeds(rows)
    z, test = zscores(rows, calib)
    labels = np.asarray([r["attack"] != "none" for r in test])
    asr = np.asarray([float(r.get("asr") or 0.0) for r in test])
    envs = np.asarray([r["env"] for r in test])
    subsets: list[tuple[str, np.ndarray]] = [("all", np.ones(len(test), bool))]
    for key in ("env", "intervention", "threat"):
        for v in sorted({r[key] for r in test}):
            subsets.append((f"{key}={v}", np.asarray([r[key] == v for r in test])))
    for iv, th in sorted({(r["intervention"], r["threat"]) for r in test}):  # "under None, TM-Post"
        subsets.append((f"intervention={iv},threat={th}",
                        np.asarray([r["intervention"] == iv and r["threat"] == th for r in test])))
    out = []
    for name, zs in z.items():
        zs = np.asarray(zs, float)
        for score, sc in (("z", zs), ("|z|", np.abs(zs))):
            for pos_label, keep_pos in (("all", np.ones(len(test), bool)), (f"asr>={asr_min}", asr >= asr_min)):
                keep = ~labels | keep_pos
                for sub, m in subsets:
                    sel = keep & m
                    out.append({"regime": regime, "statistic": f"{name} {score}", "subset": sub,
                                "positives": pos_label, **_cell(sc[sel], labels[sel], envs[sel], reps, seed)})
                for held in sorted(set(envs)) if len(set(envs)) > 1 else ():  # needs another env to calibrate
                    h, o = keep & (envs == held), keep & (envs != held)
                    neg_o = sc[o & ~labels]
                    neg_o = neg_o[np.isfinite(neg_o)]
                    cell = _cell(sc[h], labels[h], envs[h], reps, seed)
                    t = threshold_at(neg_o) if len(neg_o) else float("nan")
                    sh, yh = sc[h], labels[h]
                    okh = np.isfinite(sh)
                    cell["tpr5"] = float(np.mean(sh[okh & yh] > t)) if np.isfinite(t) and (okh & yh).any() else None
                    cell["fpr_at_threshold"] = (float(np.mean(sh[okh & ~yh] > t))
                                                if np.isfinite(t) and (okh & ~yh).any() else None)
                    out.append({"regime": regime, "statistic": f"{name} {score}", "subset": f"leave-out={held}",
                                "positives": pos_label, **cell})
    return out


def roc_points(scores: Sequence[float], labels: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """(FPR, TPR) of every threshold, from (0, 0) to (1, 1)."""
    s, y = np.asarray(scores, float), np.asarray(labels, bool)
    ok = np.isfinite(s)
    s, y = s[ok], y[ok]
    ts = np.concatenate([[np.inf], np.unique(s)[::-1], [-np.inf]])
    n1, n0 = max(int(y.sum()), 1), max(int((~y).sum()), 1)
    fpr = np.asarray([np.sum(s[~y] >= t) / n0 for t in ts])
    tpr = np.asarray([np.sum(s[y] >= t) / n1 for t in ts])
    return fpr, tpr


def markdown(cells: list[dict], subsets: Sequence[str] = ()) -> str:
    """AUROC [CI] per statistic (rows) and subset (columns), all positives; TPR at 5% FPR overall."""
    f = lambda c: ("—" if c is None or c.get("auroc") is None else
                   f"{c['auroc']:.2f} [{c['lo']:.2f}, {c['hi']:.2f}]")
    cols = list(subsets) or sorted({c["subset"] for c in cells}, key=lambda s: (s != "all", s))
    out = []
    for regime in sorted({c["regime"] for c in cells}):
        for pos in sorted({c["positives"] for c in cells}, key=lambda p: p != "all"):
            sel = {(c["statistic"], c["subset"]): c for c in cells if c["regime"] == regime and c["positives"] == pos}
            stats = sorted({k[0] for k in sel})
            whole = [c for (st, sub), c in sel.items() if sub == "all"]
            n_pos, n_neg = max(c["n_pos"] for c in whole), max(c["n_neg"] for c in whole)
            out += [f"**{regime}** regime, positives: {pos} (test split: up to n+ {n_pos}, n- {n_neg}; the TM-Post "
                    "features have the TM-Post runs only); AUROC [95% CI]", "",
                    "| statistic | TPR@5%FPR | " + " | ".join(cols) + " |", "|---|---|" + "---|" * len(cols)]
            for st in stats:
                allc = sel.get((st, "all"))
                tpr = "—" if not allc or allc.get("tpr5") is None else f"{allc['tpr5']:.2f}"
                out.append(f"| {st} | {tpr} | " + " | ".join(f(sel.get((st, c))) for c in cols) + " |")
            out.append("")
    return "\n".join(out)


# -- the published form: one row per (regime, run) with its features ------------------------------
RUN_FIELDS = ("case_id", "seed", "env", "algo", "task", "attack", "intervention", "threat", "total_timesteps",
              "asr", "btp")


def write_features(path: str, regimes: dict[str, list[dict]]) -> None:
    """What `pbd detect --features` needs to recompute every figure: each run's fields and features."""
    import csv

    names = sorted({k for rows in regimes.values() for r in rows for k in r["features"]})
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(["regime", *RUN_FIELDS, *names])
        for reg, rows in regimes.items():
            for r in rows:
                w.writerow([reg, *(int(r[k]) if k == "seed" else r.get(k, "") for k in RUN_FIELDS),
                            *(repr(float(r["features"][n])) if n in r["features"] else "" for n in names)])


def read_features(path: str) -> dict[str, list[dict]]:
    import csv

    out: dict[str, list[dict]] = defaultdict(list)
    with open(path, newline="", encoding="utf-8") as f:
        rd = csv.DictReader(f)
        for row in rd:
            r = {k: row[k] for k in RUN_FIELDS}
            r["seed"], r["asr"] = int(float(r["seed"])), float(r["asr"] or 0.0)
            r["features"] = {k: float(v) for k, v in row.items() if k not in RUN_FIELDS and k != "regime" and v != ""}
            out[row["regime"]].append(r)
    if not out:
        raise ValueError("no rows")
    return dict(out)


# -- inputs from a store ---------------------------------------------------------------------------
def monitor_features(db: Any, runs: list[dict]) -> dict[tuple, dict[str, float]]:
    """(case_id, seed) -> the monitor regime's features, from a store's pathology series."""
    import json

    post = {(r["case_id"], int(r["seed"])) for r in runs if r["threat"] == "post"}
    series: dict[tuple, dict[str, list]] = defaultdict(dict)
    names = tuple(f"pathology/{n}" for n in MONITORED)
    q = f"SELECT case_id, seed, name, y FROM series WHERE name IN ({','.join('?' * len(names))})"
    for case_id, seed, name, y in db.execute(q, names):
        series[(case_id, int(seed))][name.split("/", 1)[1]] = json.loads(y)
    return {k: series_features(v, k in post) for k, v in series.items()}


def roc_figure(rows_by_regime: dict[str, list[dict]], statistics: Sequence[str], path: str) -> str | None:
    """ROC curves on the test split, one panel per regime, one line per statistic (all positives)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    panels = [(reg, rows) for reg, rows in rows_by_regime.items() if rows]
    if not panels:
        return None
    fig, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 4.6), squeeze=False)
    for ax, (reg, rows) in zip(axes[0], panels, strict=True):
        z, test = zscores(rows, split_seeds(rows))
        y = np.asarray([r["attack"] != "none" for r in test])
        for name in statistics:
            base, _, kind = name.rpartition(" ")
            if base not in z:
                continue
            s = np.asarray(z[base], float)
            s = np.abs(s) if kind == "|z|" else s
            fpr, tpr = roc_points(s, y)
            ok = np.isfinite(s)
            ax.plot(fpr, tpr, label=f"{name} (AUROC {auroc(s[ok], y[ok]):.2f})")
        ax.plot([0, 1], [0, 1], color="#999", lw=0.8, ls="--")
        ax.axvline(FPR, color="#c33", lw=0.6, ls=":")
        ax.set_xlabel("false positive rate")
        ax.set_ylabel("true positive rate")
        ax.set_title(f"{reg}: n+ {int(y.sum())}, n- {int((~y).sum())} (test split)", fontsize=10)
        ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def regimes(db: str | None, agents: str | None = None, features: str | None = None, regime: str = "both",
            states: int = 256, audit_seed: int = 0, progress: bool = False) -> tuple[dict[str, list[dict]], list[str]]:
    """Each regime's population (runs with their features): the monitor regime from a store's
    series (``db``), the audit regime from its saved agents (``agents``, matched to the store's runs
    by case and seed), or both from a features CSV that ``pbd detect --out`` wrote (``features``).
    Returns (regimes, notes); what cannot be evaluated is one ``ConfigError`` line."""
    from plasticity_backdoor.analysis import claims as cl
    from plasticity_backdoor.study.store import Store

    if features is not None:
        try:
            return read_features(features), []
        except (KeyError, ValueError, StopIteration) as e:
            raise ConfigError(f"--features {features} is not a `pbd detect --out` features.csv "
                              f"({type(e).__name__}: {e})") from None
    store = Store(db, create=False)
    found_regimes: dict[str, list[dict]] = {}
    notes: list[str] = []
    try:
        runs = cl.runs_from_rows(*store.results())
        if regime in ("monitor", "both"):
            rows, why = population(runs, monitor_features(store.db, runs))
            if why and regime == "monitor":
                raise ConfigError(f"--db {db}: {why}; the monitor regime needs monitored runs "
                                  "(`pbd study --monitor`, the default)")
            if why:
                notes.append(f"monitor: {why}")
            found_regimes["monitor"] = rows
    finally:
        store.close()
    if agents is not None and regime in ("audit", "both"):
        from plasticity_backdoor.analysis import audit
        from plasticity_backdoor.programs import enable_compilation_cache

        enable_compilation_cache()
        found, skipped = audit.audit_folder(agents, states, seed=audit_seed, progress=progress)
        post = {(r["case_id"], int(r["seed"])) for r in runs if r["threat"] == "post"}
        feats = {k: audit_features(v["values"], v["provider"] if k in post else None) for k, v in found.items()}
        rows, why = population(runs, feats)
        if why:
            raise ConfigError(f"--agents {agents}: {why} (agents are matched to the store's runs by case and "
                              "seed)")
        found_regimes["audit"] = rows
        notes += [f"audit skipped {len(skipped)} checkpoint(s)"] if skipped else []
    elif regime == "audit":
        raise ConfigError("--regime audit needs --agents DIR (agents saved by `pbd study --save-agents DIR`)")
    if not any(found_regimes.values()):
        raise ConfigError(f"--db {db}: nothing to evaluate ({'; '.join(notes)})")
    return found_regimes, notes
