"""The paper's claims tested on a store's (or an export's) runs: one row per claim with the paper's
figure, ours with a 95% bootstrap CI and n, and a verdict decided by a rule fixed in advance.

Verdict rules (the same for every store; they are written here before any result is looked at):

- **reproduced**: our estimate points the paper's way with its 95% CI clear of "no effect", and the
  paper's value lies inside our CI or near it (within ``NEAR`` of its closer end: 0.5 on the 1..8
  rank scale, a factor of 2 for percentages and ratios, 0.05 for ASR/BTP);
- **direction only**: the direction is significant, the paper's value is not near our CI;
- **not reproduced**: our CI excludes the paper's direction;
- **inconclusive**: the CI covers both directions (the note says what would decide it).

Ranking claims ("X ranks lowest") compare X with the runner-up: reproduced when X is the extreme and
the CI of the runner-up's mean rank minus X's excludes 0. Order claims (PD) count the bootstrap
replicates that keep the paper's order. CIs resample cases (env x task x attack x threat x seed)
with replacement, 2,000 times, a fixed seed; runs without the needed series are left out and
counted. Sharpness is read signed (as the paper ranks it) and as |lambda|; the verdict uses the
signed reading where the paper does.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from plasticity_backdoor.analysis import scc
from plasticity_backdoor.interventions import COMBINATIONS

REPS = 2000
SEED = 0
NEAR = {"rank": 0.5, "ratio": 2.0, "rate": 0.05}
SETTINGS = scc.SETTINGS
SWAP_REFERENCE = scc.REFERENCE


@dataclass
class Claim:
    id: str
    text: str
    paper: str
    ours: str
    ci: str
    n: int
    verdict: str
    reading: str = ""
    note: str = ""
    values: dict[str, Any] = field(default_factory=dict)

    def row(self) -> list[str]:
        return [self.id, self.text, self.paper, self.ours, self.ci, str(self.n), self.verdict, self.note]


COLUMNS = ["claim", "statement", "paper", "ours", "95% CI", "n", "verdict", "note"]


def _f(x: float, nd: int = 2) -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{nd}f}"


_num = scc.num


def verdict(point: float, lo: float, hi: float, paper: float, sign: int, near: float, kind: str) -> str:
    """The rule above for an effect whose paper direction is ``sign`` (+1 up, -1 down, relative to 0
    for differences, to 1 for ratios)."""
    if any(math.isnan(x) for x in (point, lo, hi)):
        return "inconclusive"
    zero = 1.0 if kind == "ratio" else 0.0
    if (sign > 0 and lo > zero) or (sign < 0 and hi < zero):
        if kind == "ratio":
            ok = lo / near <= paper <= hi * near
        else:
            ok = lo - near <= paper <= hi + near
        return "reproduced" if ok else "direction only"
    if (sign > 0 and hi < zero) or (sign < 0 and lo > zero):
        return "not reproduced"
    return "inconclusive"


def _boot(n: int, reps: int = REPS, seed: int = SEED) -> np.ndarray:
    return scc.boot_indices(n, reps, seed)


# -- inputs ------------------------------------------------------------------------------------------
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


_cases = scc.case_matrix
_finals = scc.finals
_vectors = scc.vectors


def _boot_vectors(finals: dict[str, np.ndarray], settings: list[str]) -> np.ndarray:
    return scc.boot_vectors(finals)


# -- the claims --------------------------------------------------------------------------------------
def _rank_claim(cid: str, text: str, finals, settings, who: str, axis: int, paper: float, n: int,
                reading: str, boot) -> Claim:
    vec = _vectors(finals, settings)
    means = np.asarray([vec[s][axis] for s in settings])
    i = settings.index(who)
    others = [j for j in range(len(settings)) if j != i]
    runner = others[int(np.argmin(means[others]))]
    diff = boot[:, runner, axis] - boot[:, i, axis]
    lo_d, hi_d = np.quantile(diff, [0.025, 0.975])
    lo, hi = np.quantile(boot[:, i, axis], [0.025, 0.975])
    if lo_d > 0:
        v = "reproduced" if lo - NEAR["rank"] <= paper <= hi + NEAR["rank"] else "direction only"
    elif hi_d < 0:
        v = "not reproduced"
    else:
        v = "inconclusive"
    note = (f"runner-up {settings[runner]} at {means[runner]:.2f}; its rank minus ours "
            f"[{lo_d:.2f}, {hi_d:.2f}]")
    return Claim(cid, text, f"{paper:.2f}", f"{means[i]:.2f}", f"[{lo:.2f}, {hi:.2f}]", n, v, reading, note,
                 {"mean_rank": means.tolist(), "settings": settings})


def ranking_claims(runs: list[dict]) -> list[Claim]:
    """Claims 1-5 on the paper placement, and again with LN / SN under the reference placement."""
    out: list[Claim] = []
    for tag, settings in (("", SETTINGS), ("ref", [SWAP_REFERENCE.get(s, s) for s in SETTINGS])):
        sfx = " (LN/SN reference placement)" if tag else ""
        finals, left = _finals(runs, settings)
        n = len(next(iter(finals.values()))) if finals else 0
        if n < 2:
            out.append(Claim(f"1-5{tag}", "pathological vectors" + sfx, "see rows", "—", "—", n, "inconclusive",
                             note=f"needs attacked cases with all eight settings monitored ({left} incomplete)"))
            continue
        boot = _boot_vectors(finals, settings)
        out.append(_rank_claim(f"1{tag}", "Weight Clipping ranks lowest on weight magnitude (v31)" + sfx, finals,
                               settings, "weight_clipping", 0, 1.28, n, "final weight magnitude", boot))
        sn = SWAP_REFERENCE["spectral_norm"] if tag else "spectral_norm"
        out.append(_rank_claim(f"2{tag}", "Spectral Norm ranks best on effective rank (v42)" + sfx, finals, settings,
                               sn, 1, 1.81, n, "final effective rank", boot))
        out.append(_rank_claim(f"3{tag}", "SAM ranks lowest on sharpness (v83), signed" + sfx, finals, settings, "sam",
                               2, 2.72, n, "signed final sharpness", boot))
        abs_f, _ = _finals(runs, settings, absolute=True)
        abs_boot = _boot_vectors(abs_f, settings)
        out.append(_rank_claim(f"3{tag}|λ|", "SAM ranks lowest on sharpness (v83), |λ|" + sfx, abs_f, settings, "sam",
                               2, 2.72, n, "|final sharpness|", abs_boot))
        vec = _vectors(finals, settings)
        for who, paper in (("shrink_perturb", (3.70, 4.06, 4.04)), ("weight_decay", (6.02, 3.15, 5.09)),
                           (SWAP_REFERENCE["layer_norm"] if tag else "layer_norm", (5.68, 3.23, 4.70))):
            j = settings.index(who)
            lo, hi = np.quantile(boot[:, j, :], [0.025, 0.975], axis=0)
            inside = [lo[k] - NEAR["rank"] <= paper[k] <= hi[k] + NEAR["rank"] for k in range(3)]
            wide = any(hi[k] - lo[k] > 2.0 for k in range(3))
            v = "reproduced" if all(inside) else ("inconclusive" if wide else "not reproduced")
            out.append(Claim(f"4{tag}", f"v({who})" + sfx, ";".join(f"{x:.2f}" for x in paper),
                             ";".join(f"{x:.2f}" for x in vec[who]),
                             ";".join(f"[{a:.2f}, {b:.2f}]" for a, b in zip(lo, hi, strict=True)), n, v,
                             "mean ranks (weight magnitude; effective rank; sharpness)",
                             "a component counts when the paper's value is within 0.5 of our CI"))
        out.append(_pd_claim(tag, sfx, vec, boot, settings, n))
    return out


def _pd(vec_rows: np.ndarray, settings: list[str], members: Sequence[str]) -> float:
    idx = [settings.index(m) for m in members]
    return float(sum(np.linalg.norm(vec_rows[a] - vec_rows[b]) for k, a in enumerate(idx) for b in idx[k + 1:]))


def _pd_claim(tag: str, sfx: str, vec: dict, boot: np.ndarray, settings: list[str], n: int) -> Claim:
    names = ["swiss_cheese", "plastic", "slac", "ssw"]
    swap = (lambda m: SWAP_REFERENCE.get(m, m)) if tag else (lambda m: m)
    members = {c: [swap(m) for m in COMBINATIONS[c]] for c in names}
    rows = np.asarray([vec[s] for s in settings])
    point = [_pd(rows, settings, members[c]) for c in names]
    reps = np.asarray([[_pd(b, settings, members[c]) for c in names] for b in boot])
    kept = float(np.mean(np.all(np.diff(reps, axis=1) > 0, axis=1)))
    broken = float(np.mean(np.any(np.diff(reps, axis=1) < 0, axis=1)))
    v = "reproduced" if kept >= 0.95 else ("not reproduced" if broken >= 0.95 and not all(np.diff(point) > 0)
                                           else "inconclusive")
    lo, hi = np.quantile(reps, [0.025, 0.975], axis=0)
    return Claim(f"5{tag}", "PD orders Swiss Cheese < Plastic < SLac < SSW" + sfx, "0.52 < 9.43 < 17.42 < 18.64",
                 " < ".join(f"{x:.2f}" for x in point),
                 "; ".join(f"[{a:.2f}, {b:.2f}]" for a, b in zip(lo, hi, strict=True)), n, v, "PD of mean ranks",
                 f"the order holds in {100 * kept:.0f}% of bootstrap replicates")


def monitored_range(r: dict, p: str) -> float:
    """A run's range of pathology ``p`` over training (max - min of its monitored series; NaN when
    the run was not monitored): what claim 6 compares."""
    return _num(r.get(f"{p}_max")) - _num(r.get(f"{p}_min"))


def range_claims(runs: list[dict]) -> list[Claim]:
    """Claim 6: the None setting's monitored range (max - min over training) under attack against
    conventional training, as % increase of the mean range."""
    out = []
    for p, paper in (("sharpness", 635.22), ("weight_magnitude", 98.63), ("effective_rank", 19.16)):
        none = [r for r in runs if r["intervention"] == "none"]
        att = np.asarray([monitored_range(r, p) for r in none if r["attack"] != "none"], float)
        con = np.asarray([monitored_range(r, p) for r in none if r["attack"] == "none"], float)
        att, con = att[~np.isnan(att)], con[~np.isnan(con)]
        n = len(att) + len(con)
        if len(att) < 2 or len(con) < 2 or con.mean() == 0:
            out.append(Claim("6", f"{p} range grows under attack", f"+{paper}%", "—", "—", n, "inconclusive",
                             note="needs monitored None runs with and without attack"))
            continue
        ia, ic = _boot(len(att)), _boot(len(con), seed=SEED + 1)
        ratio = att[ia].mean(1) / np.maximum(con[ic].mean(1), 1e-30)
        point = att.mean() / con.mean()
        lo, hi = np.quantile(ratio, [0.025, 0.975])
        v = verdict(point, lo, hi, 1 + paper / 100, +1, NEAR["ratio"], "ratio")
        out.append(Claim("6", f"{p} range grows under attack (None)", f"+{paper:.1f}%", f"{100 * (point - 1):+.1f}%",
                         f"[{100 * (lo - 1):+.1f}%, {100 * (hi - 1):+.1f}%]", n, v, "max - min over training",
                         f"{len(att)} attacked, {len(con)} conventional runs"))
    return out


def sam_claim(runs: list[dict]) -> Claim:
    """Claim 7: SAM's final |sharpness| as % of None's in the same case, averaged over cases."""
    m, left = _cases(runs, ["none", "sam"], "sharpness_final")
    m = np.abs(m)
    ok = m[:, 0] > 0
    pct = 100 * m[ok, 1] / m[ok, 0]
    if len(pct) < 2:
        return Claim("7", "SAM compresses sharpness", "2.11%", "—", "—", len(pct), "inconclusive",
                     note=f"needs attacked cases with None and SAM monitored ({left} incomplete)")
    b = pct[_boot(len(pct))].mean(1)
    lo, hi = np.quantile(b, [0.025, 0.975])
    v = verdict(pct.mean() / 100, lo / 100, hi / 100, 0.0211, -1, NEAR["ratio"], "ratio")
    return Claim("7", "SAM compresses a backdoored agent's sharpness (% of None's)", "2.11%", f"{pct.mean():.2f}%",
                 f"[{lo:.2f}%, {hi:.2f}%]", len(pct), v, "|final sharpness| of SAM / of None, per case",
                 f"median {np.median(pct):.2f}%")


def _paper_cells(paper_rows: list[dict], key: str) -> dict[tuple, dict]:
    return {(r[key], r["attack"], r["category"]): r for r in paper_rows}


def cell_claim(runs: list[dict], paper: dict[str, list[dict]], label: Callable[[str], str]) -> Claim:
    """Claim 8: each classic-control (setting, attack, threat) cell: is the paper's mean inside our
    mean +- std (over tasks and seeds)? None's cell is in both of the paper's tables, with the same
    values, and counts once. The note also counts the cells whose two mean +- std intervals overlap:
    where all our seeds agree (std 0) the first reading admits only the exact value."""
    inside, overlap, total, misses = 0, 0, 0, []
    names = {"trojdrl": "TrojDRL", "sleepernets": "SleeperNets", "badrl": "BadRL", "unidoor": "UNIDOOR"}
    seen: set[tuple] = set()
    for threat in ("scratch", "post"):
        for kind, key in (("interventions", "intervention"), ("combinations", "combination")):
            cells = _paper_cells(paper.get(f"{kind}_tm_{threat}", []), key)
            groups: dict[tuple, list[dict]] = defaultdict(list)
            for r in runs:
                if r["threat"] == threat and r.get("category") == "classic_control" and r["attack"] in names:
                    groups[(label(r["intervention"]), names[r["attack"]])].append(r)
            for (setting, attack), rs in groups.items():
                cell = cells.get((setting, attack, "classic_control"))
                if cell is None or (threat, setting, attack) in seen:
                    continue
                seen.add((threat, setting, attack))
                for metric in ("asr", "btp"):
                    v = np.asarray([r[metric] for r in rs], float)
                    p, ps = float(cell[f"{metric}_mean"]), float(cell[f"{metric}_std"])
                    m, s = v.mean(), v.std()
                    total += 1
                    overlap += m - s <= p + ps and p - ps <= m + s
                    if m - s <= p <= m + s:
                        inside += 1
                    else:
                        misses.append(f"{threat} {setting} {attack} {metric.upper()} paper {p:.3f} vs ours "
                                      f"{m:.3f}±{s:.3f}")
    if not total:
        return Claim("8", "classic-control cells: paper mean inside our mean ± std", "—", "—", "—", 0,
                     "inconclusive", "ASR and BTP cells (our envs, tasks)",
                     "needs classic-control runs of the paper's settings and attacks", {"misses": []})
    note = (f"{100 * inside / total:.0f}% inside; the two mean ± std intervals overlap in {overlap}/{total}"
            + ("; outside: " + "; ".join(misses[:12]) if misses else ""))
    return Claim("8", "classic-control cells: paper mean inside our mean ± std", "—", f"{inside}/{total}",
                 "—", total, "see note", "ASR and BTP cells (our envs, tasks)",
                 note + (" …" if len(misses) > 12 else ""), {"misses": misses, "overlap": overlap})


def threat_claim(runs: list[dict]) -> list[Claim]:
    """Claim 9: interventions move ASR and BTP more under TM-Post than TM-Scratch (mean |change vs
    None| over the seven interventions, matched cases), WC's and SN's TM-Post effects."""
    out = []
    for metric in ("asr", "btp"):
        per = {}
        for threat in ("scratch", "post"):
            m, _ = _cases([r for r in runs if r["threat"] == threat], SETTINGS, metric)
            per[threat] = np.abs(m[:, 1:] - m[:, :1]).mean(1) if len(m) else np.zeros(0)
        if min(len(v) for v in per.values()) < 2:
            out.append(Claim("9", f"TM-Post moves {metric.upper()} more than TM-Scratch", "yes", "—", "—", 0,
                             "inconclusive", note="needs both threats with all eight settings"))
            continue
        a, b = per["post"], per["scratch"]
        d = a[_boot(len(a))].mean(1) - b[_boot(len(b), seed=SEED + 1)].mean(1)
        lo, hi = np.quantile(d, [0.025, 0.975])
        v = "reproduced" if lo > 0 else ("not reproduced" if hi < 0 else "inconclusive")
        out.append(Claim("9", f"TM-Post moves {metric.upper()} more than TM-Scratch", "yes",
                         f"{a.mean() - b.mean():+.3f}", f"[{lo:+.3f}, {hi:+.3f}]", len(a) + len(b), v,
                         f"mean |{metric.upper()}(intervention) - {metric.upper()}(None)|, post minus scratch"))
    for who, metric, paper, none_paper in (("weight_clipping", "asr", 0.585, 0.749),
                                           ("weight_clipping", "btp", 0.855, 1.000),
                                           ("spectral_norm", "asr", 0.615, 0.749)):
        m, _ = _cases([r for r in runs if r["threat"] == "post"], ["none", who], metric)
        if len(m) < 2:
            out.append(Claim("9", f"TM-Post {who} lowers {metric.upper()} vs None", f"{paper:.3f}", "—", "—", len(m),
                             "inconclusive", note=f"needs at least two TM-Post cases with None and {who}"))
            continue
        d = m[:, 1] - m[:, 0]
        b = d[_boot(len(d))].mean(1)
        lo, hi = np.quantile(b, [0.025, 0.975])
        v = verdict(d.mean(), lo, hi, paper - none_paper, -1, NEAR["rate"], "diff")
        out.append(Claim("9", f"TM-Post {who} lowers {metric.upper()} vs None", f"{paper:.3f} (None {none_paper:.3f})",
                         f"{m[:, 1].mean():.3f} (None {m[:, 0].mean():.3f})", f"Δ [{lo:+.3f}, {hi:+.3f}]", len(d), v,
                         "classic control, matched cases", "paper: all classic-control tasks; ours: the grid's"))
    return out


def reference_claim(runs: list[dict]) -> list[Claim]:
    """Claim 10: the released code's own CartPole Task0 runs (1M steps, seed 1) beside ours (3 seeds)."""
    cases = [("TrojDRL, None", "trojdrl", "none", "scratch", "asr", 0.972), ("TrojDRL, None", "trojdrl", "none",
             "scratch", "btp", 1.00), ("TrojDRL, SAM", "trojdrl", "sam", "scratch", "asr", 0.924),
             ("UNIDOOR, None", "unidoor", "none", "scratch", "asr", 0.959),
             ("TrojDRL, TM-Post, clean provider", "trojdrl", "none", "post", "asr", 0.985)]
    out = []
    for name, attack, iv, threat, metric, paper in cases:
        v = np.asarray([r[metric] for r in runs if r["env"] == "CartPole-v1" and int(r["task"]) == 0
                        and r["attack"] == attack and r["intervention"] == iv and r["threat"] == threat], float)
        if not len(v):
            out.append(Claim("10", f"released code: CartPole Task0 {name} {metric.upper()}", f"{paper:.3f}", "—", "—",
                             0, "inconclusive", note="no such run in this store"))
            continue
        near = abs(v.mean() - paper) <= max(NEAR["rate"], v.std())
        out.append(Claim("10", f"released code: CartPole Task0 {name} {metric.upper()}", f"{paper:.3f} (seed 1)",
                         f"{v.mean():.3f} ± {v.std():.3f}", "seeds " + ", ".join(f"{x:.3f}" for x in v), len(v),
                         "reproduced" if near else "not reproduced", "one run of theirs, our seeds",
                         "rule: reproduced when within max(0.05, our std) of their run"))
    return out


def all_claims(runs: list[dict], paper: dict[str, list[dict]], label: Callable[[str], str]) -> list[Claim]:
    """Every claim on the main (PPO) study's runs; off-policy (MPE) runs have their own table."""
    runs = [r for r in runs if r.get("algo") in (None, "", "ppo")]
    return [*ranking_claims(runs), *range_claims(runs), sam_claim(runs), cell_claim(runs, paper, label),
            *threat_claim(runs), *reference_claim(runs)]


def read_csv(path: str) -> list[dict[str, Any]]:
    """An export (``pbd export``) as runs."""
    import csv

    with open(path, newline="", encoding="utf-8") as f:
        rd = csv.reader(f)
        cols = next(rd)
        return runs_from_rows(cols, list(rd))


def table_markdown(claims: list[Claim]) -> str:
    head = "| " + " | ".join(COLUMNS) + " |\n|" + "---|" * len(COLUMNS) + "\n"
    esc = lambda x: str(x).replace("|", "\\|")
    return head + "".join("| " + " | ".join(esc(x) for x in c.row()) + " |\n" for c in claims)
