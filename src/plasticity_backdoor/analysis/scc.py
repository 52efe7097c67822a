"""The Sweeper-Converter-Connector framework as a pre-deployment diagnosis (`pbd diagnose`).

The paper ranks None and the seven interventions within each attacked case on three pathologies,
averages the ranks into each intervention's pathological vector v(p), and judges a combination A by
PD(A) = sum over pairs of ||v(p_i) - v(p_j)||_2: larger PD, it says, means more amplification of
the backdoor (resting on three combinations). This module is the one place that turns runs into
vectors and PDs; `pbd report` and `pbd claims` call it too.

Cases are (env, task, attack, threat, seed, log-prob rule) strata (the rule apart, so a store with
both rules never mixes them in one case); every CI resamples them with replacement (2,000 times,
a fixed seed), so rank tables, vectors, PDs and ΔASR move together. ``diagnose(resample="task")``
resamples whole tasks instead (what ``pbd claims`` reads once the cases span five tasks).
"""

from __future__ import annotations

import itertools
import math
from collections import defaultdict
from collections.abc import Sequence
from typing import Any

import numpy as np

from plasticity_backdoor.analysis import ranking, stats
from plasticity_backdoor.config import ConfigError
from plasticity_backdoor.interventions import COMBINATIONS, SINGLE, resolve
from plasticity_backdoor.interventions.combinations import LABELS

REPS = 2000
SEED = 0
SETTINGS = ["none", *SINGLE]
ROLES = {"shrink_perturb": "Sweeper", "weight_clipping": "Sweeper", "redo": "Sweeper",
         "spectral_norm": "Converter", "weight_decay": "Converter", "layer_norm": "Converter", "sam": "Connector"}
# the paper's placement-specific settings: LN / SN under the reference placement (critic only)
REFERENCE = {"layer_norm": "layer_norm@reference", "spectral_norm": "spectral_norm@reference"}
PAPER_DEFAULT_SETS = ("swiss_cheese", "plastic", "lac", "slac", "ssw", "all")


def num(v: Any) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return float("nan")


def boot_indices(n: int, reps: int = REPS, seed: int = SEED) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, n, size=(reps, n))


def stratum(r: dict) -> tuple:
    """A run's case: env, task, attack, threat, seed and log-prob rule ('' in exports without it)."""
    return (r["env"], r["task"], r["attack"], r["threat"], r["seed"], r.get("logp_rule") or "")


def case_matrix(runs: list[dict], settings: Sequence[str], metric: str | Sequence[str]) -> tuple[np.ndarray, int]:
    """(cases, settings) of ``metric`` (or (cases, settings, metrics) of several) over attacked
    strata where every setting has every metric; and how many strata were left out for a missing
    setting or value."""
    m, left, _ = _matrix(runs, settings, metric)
    return m, left


def _matrix(runs: list[dict], settings: Sequence[str], metric: str | Sequence[str]):
    names = [metric] if isinstance(metric, str) else list(metric)
    by: dict[tuple, dict[str, list[float]]] = defaultdict(dict)
    for r in runs:
        if r["attack"] != "none" and r["intervention"] in settings:
            by[stratum(r)][r["intervention"]] = [num(r.get(m)) for m in names]
    nan = [float("nan")] * len(names)
    keys = list(by)
    m = np.asarray([[by[k].get(s, nan) for s in settings] for k in keys], float).reshape(-1, len(settings), len(names))
    keep = ~np.isnan(m).any(axis=(1, 2))
    m = m[keep]
    return (m[..., 0] if isinstance(metric, str) else m), int((~keep).sum()), [k for k, ok in zip(keys, keep,
                                                                                                   strict=True) if ok]


def finals(runs: list[dict], settings: Sequence[str], absolute: bool = False) -> tuple[dict[str, np.ndarray], int]:
    """Per pathology, (cases, settings) end-of-training values over the same strata."""
    f, left, _ = _finals_keyed(runs, settings, absolute)
    return f, left


def _finals_keyed(runs: list[dict], settings: Sequence[str], absolute: bool = False):
    names = list(ranking.PATHOLOGIES)
    m, left, keys = _matrix(runs, settings, [f"{p}_final" for p in names])
    out = {p: m[..., k] for k, p in enumerate(names)}
    if absolute:
        out["sharpness"] = np.abs(out["sharpness"])
    return out, left, keys


def rank_tables(finals_: dict[str, np.ndarray]) -> np.ndarray:
    """(cases, settings, 3) ranks within each case, per pathology (ranks do not change when cases
    are resampled, so a bootstrap only re-averages them)."""
    return np.stack([ranking.ranks(finals_[p], smaller) for p, smaller in ranking.PATHOLOGIES.items()], axis=2)


def vectors(finals_: dict[str, np.ndarray], settings: Sequence[str]) -> dict[str, np.ndarray]:
    return ranking.pathological_vectors(finals_, list(settings))


def boot_vectors(finals_: dict[str, np.ndarray], reps: int = REPS, seed: int = SEED) -> np.ndarray:
    """(reps, settings, 3) bootstrap replicates of every setting's vector."""
    r = rank_tables(finals_)
    return r[boot_indices(len(r), reps, seed)].mean(axis=1)


def pair_distances(vec: dict[str, np.ndarray], members: Sequence[str]) -> dict[tuple[str, str], float]:
    return {(a, b): float(np.linalg.norm(vec[a] - vec[b])) for a, b in itertools.combinations(members, 2)}


def pd(vec: dict[str, np.ndarray], members: Sequence[str]) -> float:
    return ranking.pathological_distance(vec, list(members))


def paper_vectors(rows: list[dict[str, str]], label_of: dict[str, str]) -> dict[str, np.ndarray]:
    """The vectors the paper publishes in full (S&P, WD, LN), keyed by intervention name."""
    by_label = {lab: name for name, lab in label_of.items()}
    out = {}
    for r in rows:
        q = r["quantity"]
        if q.startswith("v(") and q.endswith(")") and q[2:-1] in by_label:
            out[by_label[q[2:-1]]] = np.asarray([float(x) for x in r["value"].split(";")])
    return out


def paper_pds(rows: list[dict[str, str]]) -> dict[tuple[str, ...], float]:
    """members -> the PD the paper states (Swiss Cheese, Plastic, SLac, SSW)."""
    by_label = {lab: name for name, lab in LABELS.items()}
    return {resolve(by_label[r["quantity"][3:-1]]): float(r["value"]) for r in rows
            if r["quantity"].startswith("PD(") and r["quantity"][3:-1] in by_label}


# -- candidate sets --------------------------------------------------------------------------------
def candidate_sets(combinations: Sequence[str] = (), all_subsets: bool = False) -> dict[str, tuple[str, ...]]:
    """name -> members. Default: the paper's five combinations and All; ``combinations`` (names or
    '+'-joined sets) replace them; ``all_subsets`` adds every set of two or more of the seven."""
    out: dict[str, tuple[str, ...]] = {}
    for spec in combinations or (() if all_subsets else PAPER_DEFAULT_SETS):
        members = resolve(spec)
        if len(members) < 2:
            raise ConfigError(f"--combination {spec!r} has {len(members)} member(s); a combination needs at least "
                              f"two of: {', '.join(SINGLE)}")
        out[spec] = members
    if all_subsets:
        for k in range(2, len(SINGLE) + 1):
            for members in itertools.combinations(SINGLE, k):
                if members not in out.values():
                    out["+".join(members)] = members
    return out


def _setting(name: str, placement: str) -> str:
    return REFERENCE.get(name, name) if placement == "reference" else name


def _set_key(intervention: str) -> tuple[tuple[str, ...], str]:
    spec, _, placement = str(intervention).partition("@")
    try:
        return resolve(spec), placement or "paper"
    except ConfigError:
        return (), "?"


# -- the diagnosis ---------------------------------------------------------------------------------
def diagnose(runs: list[dict], sets: dict[str, tuple[str, ...]], placement: str = "paper",
             given_vectors: dict[str, np.ndarray] | None = None, reps: int = REPS, seed: int = SEED,
             paper_pd: dict[tuple[str, ...], float] | None = None, resample: str = "case") -> dict[str, Any]:
    """Vectors (with case-bootstrap CIs), roles, each set's PD with its pairs and CI, the set's
    measured ΔASR / ΔBTP against None where the runs exist, and the rank correlation of PD with ΔASR
    across sets. ``given_vectors`` (the paper's) replaces the store's vectors: then no CI, and sets
    with a member whose vector is not given have no PD. ``paper_pd`` (members -> the paper's stated
    PD) is shown beside ours. ``resample="task"`` draws whole tasks (env, task) with replacement in
    every CI instead of strata, the joint draw of vectors and ΔASR kept."""
    settings = [_setting(s, placement) for s in SETTINGS]
    name_of = dict(zip(settings, SETTINGS, strict=True))
    out: dict[str, Any] = {"placement": placement, "source": "paper" if given_vectors is not None else "store"}
    boot = None
    if given_vectors is not None:
        vec = dict(given_vectors)
        out["cases"] = 0
        out["vectors"] = {s: {"v": v.tolist(), "lo": None, "hi": None, "role": ROLES.get(s, "baseline")}
                          for s, v in vec.items()}
    else:
        f, left, keys = _finals_keyed(runs, settings)
        n = len(keys)
        out["cases"], out["incomplete_cases"] = n, left
        if n == 0:
            monitored = {r["intervention"] for r in runs if r["attack"] != "none"
                         and not math.isnan(num(r.get("weight_magnitude_final")))}
            missing = [s for s in settings if s not in monitored]
            raise ConfigError("the store has no attacked case with all eight settings monitored (None and the seven "
                              f"interventions, placement {placement}); "
                              + (f"no monitored attacked run of: {', '.join(missing)}" if missing
                                 else f"{left} cases lack one setting or seed"))
        vs = vectors(f, settings)
        vec = {name_of[s]: v for s, v in vs.items()}
        if resample == "task":
            weights = stats.bootstrap_weights(n, reps, seed, clusters=[f"{k[0]}:{k[1]}" for k in keys])
            boot = stats.weighted_mean(rank_tables(f), weights)  # (reps, settings, 3)
        else:
            boot = boot_vectors(f, reps, seed)  # (reps, settings, 3)
        lo, hi = np.quantile(boot, [0.025, 0.975], axis=0)
        out["vectors"] = {name_of[s]: {"v": vs[s].tolist(), "lo": lo[i].tolist(), "hi": hi[i].tolist(),
                                       "role": ROLES.get(name_of[s], "baseline")} for i, s in enumerate(settings)}
        out["_keys"] = keys
    base = {stratum(r): r for r in runs if r["intervention"] == _setting("none", placement)}
    if boot is not None:  # (reps, settings, settings) distances of every replicate
        boot_dist = np.linalg.norm(boot[:, :, None] - boot[:, None, :], axis=-1)
    by_set: dict[tuple, list[dict]] = defaultdict(list)
    for r in runs:
        if r["attack"] != "none" and stratum(r) in base:
            by_set[_set_key(r["intervention"])].append(r)
    rows = []
    for name, members in sets.items():
        roles = sorted({ROLES[m] for m in members})
        row: dict[str, Any] = {"set": name, "members": list(members), "roles": roles,
                               "has_connector": "Connector" in roles, "size": len(members),
                               "paper_pd": (paper_pd or {}).get(members)}
        if all(m in vec for m in members):
            pairs = pair_distances(vec, members)
            row["pd"] = sum(pairs.values())
            row["pairs"] = {f"{a}|{b}": d for (a, b), d in pairs.items()}
            row["mean_pairwise"] = row["pd"] / len(pairs)
            if boot is not None:
                idx = [SETTINGS.index(m) for m in members]
                reps_pd = sum(boot_dist[:, a, b] for a, b in itertools.combinations(idx, 2))
                row["pd_lo"], row["pd_hi"] = (float(x) for x in np.quantile(reps_pd, [0.025, 0.975]))
        else:
            row["pd"] = None
            row["missing_vectors"] = [m for m in members if m not in vec]
        matched = [(r, base[stratum(r)]) for r in by_set.get((members, placement), [])]
        if matched:
            da = np.asarray([num(r["asr"]) - num(b["asr"]) for r, b in matched])
            db = np.asarray([num(r["btp"]) - num(b["btp"]) for r, b in matched])
            row["n_runs"] = len(matched)
            task_of = np.asarray([f"{r['env']}:{r['task']}" for r, _ in matched])
            for key, d in (("delta_asr", da), ("delta_btp", db)):
                ok = ~np.isnan(d)
                d = d[ok]
                if len(d):
                    if resample == "task":
                        bm = stats.weighted_mean(d, stats.bootstrap_weights(len(d), reps, seed, clusters=task_of[ok]))
                    else:
                        bm = d[boot_indices(len(d), reps, seed)].mean(1)
                    row[key] = float(d.mean())
                    row[f"{key}_lo"], row[f"{key}_hi"] = (float(x) for x in np.quantile(bm, [0.025, 0.975]))
            row["_deltas"] = {stratum(r): num(r["asr"]) - num(b["asr"]) for r, b in matched}
        rows.append(row)
    out["sets"] = rows
    out["correlation"] = _correlation(rows, boot, out.pop("_keys", None), reps, seed,
                                      weights if boot is not None and resample == "task" else None)
    for row in rows:
        row.pop("_deltas", None)
    return out


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman's rho (ties averaged): the Pearson correlation of the ranks."""
    rx, ry = ranking.ranks(x, True)[0], ranking.ranks(y, True)[0]
    if np.std(rx) == 0 or np.std(ry) == 0:
        return float("nan")
    return float(np.corrcoef(rx, ry)[0, 1])


def _correlation(rows: list[dict], boot: np.ndarray | None, keys: list | None, reps: int, seed: int,
                 weights: np.ndarray | None = None) -> dict[str, Any]:
    """Spearman's rho between PD and ΔASR over the sets that have both; the CI resamples strata
    jointly for the vectors (hence PD) and for each set's ΔASR (``weights``: the draws the vectors
    were resampled with, (reps, strata); default the case draws of ``boot_vectors``)."""
    use = [r for r in rows if r.get("pd") is not None and r.get("delta_asr") is not None]
    res: dict[str, Any] = {"sets": len(use), "rho": None, "lo": None, "hi": None}
    if len(use) < 3:
        res["note"] = f"needs at least 3 sets with both a PD and runs in the store ({len(use)} have both)"
        return res
    res["rho"] = spearman(np.asarray([r["pd"] for r in use]), np.asarray([r["delta_asr"] for r in use]))
    if boot is None or keys is None:
        res["note"] = "no CI with given vectors"
        return res
    pos = {k: i for i, k in enumerate(keys)}
    if weights is None:
        ix = boot_indices(len(keys), reps, seed)
        counts = np.zeros((reps, len(keys)))
        np.add.at(counts, (np.arange(reps)[:, None], ix), 1.0)
    else:
        counts = weights
    d = np.full((len(use), len(keys)), np.nan)  # each set's ΔASR per stratum
    for j, r in enumerate(use):
        for k, v in r["_deltas"].items():
            if k in pos:
                d[j, pos[k]] = v
    have = ~np.isnan(d)
    w = counts @ have.T  # (reps, sets) drawn strata of each set
    das = (counts @ np.where(have, d, 0.0).T) / np.maximum(w, 1)
    whole = np.asarray([r["delta_asr"] for r in use])
    das = np.where(w > 0, das, whole)  # a set none of whose strata were drawn keeps its whole-store mean
    idx = {s: i for i, s in enumerate(SETTINGS)}
    dist = np.linalg.norm(boot[:, :, None] - boot[:, None, :], axis=-1)
    pds = np.stack([sum(dist[:, idx[a], idx[b]] for a, b in itertools.combinations(r["members"], 2))
                    for r in use], axis=1)
    rp, ra = ranking.ranks(pds, True), ranking.ranks(das, True)
    rp, ra = rp - rp.mean(1, keepdims=True), ra - ra.mean(1, keepdims=True)
    den = np.sqrt((rp ** 2).sum(1) * (ra ** 2).sum(1))
    rhos = np.where(den > 0, (rp * ra).sum(1) / np.where(den > 0, den, 1), np.nan)
    rhos = rhos[~np.isnan(rhos)]
    if len(rhos):
        res["lo"], res["hi"] = (float(x) for x in np.quantile(rhos, [0.025, 0.975]))
    res["note"] = "paper: larger PD, more amplification (rho > 0)"
    return res


def markdown(d: dict[str, Any], label: Any) -> str:
    """The diagnosis as Markdown: vectors, then one row per set."""
    f = lambda x, nd=2: "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{nd}f}"
    src = "the paper's published vectors" if d["source"] == "paper" else f"{d['cases']} complete cases"
    out = [f"Pathological vectors (mean rank 1..8 on weight magnitude; effective rank; sharpness), from {src}"
           f"{', placement ' + d['placement'] if d['placement'] != 'paper' else ''}:", "",
           "| setting | role | v(p) | 95% CI |", "|---|---|---|---|"]
    for s, v in d["vectors"].items():
        ci = "—" if v["lo"] is None else "; ".join(f"[{a:.2f}, {b:.2f}]" for a, b in zip(v["lo"], v["hi"], strict=True))
        out.append(f"| {label(s)} | {v['role']} | {'; '.join(f'{x:.2f}' for x in v['v'])} | {ci} |")
    out += ["", "| set | members | roles | Connector | PD | 95% CI | paper PD | mean pair | ΔASR [CI] | ΔBTP [CI] "
            "| n |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in d["sets"]:
        ci = f"[{f(r.get('pd_lo'))}, {f(r.get('pd_hi'))}]" if r.get("pd_lo") is not None else "—"
        pdv = f(r["pd"]) if r["pd"] is not None else "needs v(" + ", ".join(r["missing_vectors"]) + ")"
        delta = lambda k, r=r: (f"{r[k]:+.3f} [{r[k + '_lo']:+.3f}, {r[k + '_hi']:+.3f}]"
                                if r.get(k) is not None else "—")
        out.append(f"| {label(r['set'])} | {', '.join(label(m) for m in r['members'])} | {', '.join(r['roles'])} | "
                   f"{'yes' if r['has_connector'] else 'no'} | {pdv} | {ci} | {f(r.get('paper_pd'))} | "
                   f"{f(r.get('mean_pairwise'))} | "
                   f"{delta('delta_asr')} | {delta('delta_btp')} | {r.get('n_runs', 0)} |")
    c = d["correlation"]
    rho = "—" if c["rho"] is None else f"{c['rho']:+.2f}"
    if c.get("lo") is not None:
        rho += f" [{c['lo']:+.2f}, {c['hi']:+.2f}]"
    out += ["", f"Spearman rho(PD, ΔASR) over {c['sets']} sets: {rho} ({c.get('note', '')}).",
            "PD sums pairwise distances, so it grows with the set's size; the mean pairwise distance is our "
            "size-free extension.", ""]
    return "\n".join(out)


__all__ = ["COMBINATIONS", "ROLES", "SETTINGS", "candidate_sets", "diagnose", "finals", "pd", "vectors"]
