"""The headline findings H1-H4 as rules over a grid of matched units, for one dataset (the runs)
or many at once (the calibration's null datasets, tests/unit/test_calibration.py).

A grid holds, for every unit (env, task, attack, threat, seed, log-prob rule), the ASR and BTP of
each setting, with a leading dataset axis. Every row of H1-H4 is a paired comparison on it
(``inference.sign_flip``), gated and worded by ``verdicts``; the p of each row is Holm-adjusted
within its family:

- **H1** ``H1 {threat}/{rule}``: each intervention against None per env category (the paper's
  sign: SAM up, the rest down); the family is every (intervention, category) row of the threat and
  rule. The summary row is *reproduced* only when every row is significant the paper's way.
- **H2** ``H2 post-scratch/{rule}``: per unit, the mean over the seven interventions of
  |metric - None's| under TM-Post minus the same under TM-Scratch; the family is ASR and BTP.
- **H3** ``H3 {threat}/{rule}``: each combination against None (family: the five combinations),
  and "amplifies over its members" as an intersection-union test: the combination minus each
  member, every one of those tests significant with the combination above (its p: the largest of
  the members' p); a combination significantly below some member (the smallest member p times the
  number of members) reads *not reproduced*. Family: the five combinations. Choosing the member
  with the lowest mean and testing against it alone would be biased upward by that choice.
- **H4** ``H4 {threat}/{rule}``: Spearman's rho between the combinations' PD (``scc.diagnose`` on
  the same runs) and their ΔASR against None, its two-sided p exact over every pairing; one test
  per threat and rule. ``inference.rho_min`` says which |rho| the number of sets can show at all.
- **on the cells with room** ``H1 {threat}/{rule} (room)``, ``H3 ... vs None (room)``, ``H3 ...
  members (room)``: the same rows on the units of the cells that leave room alone
  (``verdicts.open_cells``: the compared settings' pooled mean ASR, not the base's, so the
  selection is blind to which run of a unit is which and the tests stay exact), Holm within each;
  a row keeping no unit reads *no room*. The rows above test every unit and gate on the share of
  them with room, so a family whose saturated tasks outnumber the rest can never say more than *no
  room*; these say what the cells that can show the change show.
- **claim 9**: claim 9's rows (H2 pooled over the rules; Weight Clipping's and Spectral Norm's
  TM-Post changes on TrojDRL classic control), one family.
- **the log-prob rule** ``rule``: for each TM-Post cell run under both rules, recomputed minus
  released per seed; the family is every such cell.

Null datasets keep the grid's shape: within each unit the settings' (ASR, BTP) pairs are shuffled
(H1, H3, H4, claim 9's changes), or the two halves of a unit are swapped at random (TM-Post against
TM-Scratch for H2; the two rules for the rule rows), so every difference has zero mean, its unit's
spread, and its exact zeros where a task saturates.
"""

from __future__ import annotations

import functools
import math
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from plasticity_backdoor.analysis import inference, scc, verdicts
from plasticity_backdoor.analysis.inference import ALPHA
from plasticity_backdoor.analysis.matched import (
    Comparison,
    Grid,
    compare,
    grid_of,
    pooled,
    shifted_p,
    shuffled,
    swapped,
)
from plasticity_backdoor.interventions import COMBINATIONS
from plasticity_backdoor.interventions.combinations import SINGLE

RULES = ("released", "recomputed")
THREATS = ("scratch", "post")
CATEGORIES = ("classic_control", "physics_control", "robotic")
ATTACK_LABELS = {"trojdrl": "TrojDRL", "sleepernets": "SleeperNets", "badrl": "BadRL", "unidoor": "UNIDOOR"}
H3_COMBINATIONS = ("swiss_cheese", "plastic", "lac", "slac", "ssw")
GRID_SETTINGS = ("none", *SINGLE, *H3_COMBINATIONS)
MIN_UNITS = 2  # a row needs this many matched units to be tested
ROOMY = " (room)"  # the families of H1 and H3 on the cells with room alone (``verdicts.open_cells``)


# -- the paper's cells, like for like ------------------------------------------------------------
def paper_cell(paper: dict[str, list[dict]], table: str, setting: str, attack: str, category: str,
               metric: str) -> float:
    key = "combination" if table.startswith("combinations") else "intervention"
    for r in paper.get(table, []):
        if r[key] == setting and r["attack"] == attack and r["category"] == category:
            return float(r[f"{metric}_mean"])
    return float("nan")


def paper_attacks(paper: dict[str, list[dict]], tables: Sequence[str], category: str | None = None) -> set[str]:
    """Our attack names whose cells every one of ``tables`` has (in ``category``, or any)."""
    out = set(ATTACK_LABELS)
    for t in tables:
        have = {r["attack"] for r in paper.get(t, []) if category is None or r["category"] == category}
        out &= {a for a, lab in ATTACK_LABELS.items() if lab in have}
    return out


def cover(keys: Sequence[tuple], cat_of: dict[str, str]) -> dict[tuple[str, str], int]:
    """(attack, category) -> how many of our units it has (the weights of a like-for-like paper figure)."""
    out: dict[tuple[str, str], int] = defaultdict(int)
    for k in keys:
        out[(k[2], cat_of.get(k[0], "?"))] += 1
    return dict(out)


def weighted(cells: dict[tuple[str, str], float], cov: dict[tuple[str, str], int]) -> float:
    use = [(cells[c], w) for c, w in cov.items() if c in cells and not math.isnan(cells[c])]
    if not use or len(use) < len(cov):
        return float("nan")
    return float(sum(x * w for x, w in use) / sum(w for _, w in use))


def paper_delta(paper: dict[str, list[dict]], table: str, label: Callable[[str], str], who: str, base: str,
                metric: str, keys: Sequence[tuple], cat_of: dict[str, str]) -> float:
    """The paper's own change of ``who`` against ``base`` over the (attack, category) cells our
    units cover, weighted by our units."""
    cov = cover(keys, cat_of)
    cells = {(a, c): paper_cell(paper, table, label(who), ATTACK_LABELS.get(a, a), c, metric)
             - paper_cell(paper, table, label(base), ATTACK_LABELS.get(a, a), c, metric) for a, c in cov}
    return weighted(cells, cov)


def unit_deltas(paper: dict[str, list[dict]], table: str, label: Callable[[str], str], who: str, base: str,
                metric: str, keys: Sequence[tuple], cat_of: dict[str, str]) -> np.ndarray:
    """(n,) the paper's change of ``who`` against ``base`` in each unit's own (attack, category)
    cell (NaN where the paper has no such cell): a row on the cells with room averages it over the
    units it keeps, like for like."""
    cells = {(k[2], cat_of.get(k[0], "?")) for k in keys}
    lab = lambda a: ATTACK_LABELS.get(a, a)  # noqa: E731
    by = {(a, c): paper_cell(paper, table, label(who), lab(a), c, metric)
          - paper_cell(paper, table, label(base), lab(a), c, metric) for a, c in cells}
    return np.asarray([by[(k[2], cat_of.get(k[0], "?"))] for k in keys], float)


def kept_delta(per_unit: np.ndarray, within: np.ndarray) -> np.ndarray:
    """(B,) the mean of the units' paper changes over the kept units (NaN where one of them has no
    paper cell, or none is kept): ``paper_delta`` over the units a row on the cells with room tests."""
    n = within.sum(-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(within, np.nan_to_num(per_unit), 0.0).sum(-1) / n
    lost = (within & np.isnan(per_unit)).any(-1)
    return np.where((n > 0) & ~lost, mean, np.nan)


# -- rows and families ---------------------------------------------------------------------------
@dataclass
class Row:
    """One tested row of a family, for every dataset."""

    family: str
    name: tuple  # what the row compares, e.g. ("sam", "classic_control")
    sign: int  # the paper's direction
    metric: str = "asr"
    paper: float = float("nan")  # the paper's figure of the row, like for like
    cmp: Comparison | None = None
    members: dict[str, Comparison] = field(default_factory=dict)  # H3's intersection-union rows
    p: np.ndarray | None = None  # (B,) raw
    p_holm: np.ndarray | None = None
    p_paper: np.ndarray | None = None
    p_paper_holm: np.ndarray | None = None
    point: np.ndarray | None = None  # (B,) the row's statistic
    room: np.ndarray | None = None  # (B,) share of units in cells with room
    degraded: np.ndarray | None = None
    verdict: np.ndarray | None = None  # (B,) words
    interval: tuple[float, float, str] | None = None  # the runs' interval (one dataset only)
    needs: str = ""  # why the row has no test
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def tested(self) -> bool:
        return self.p is not None


def _room(c: Comparison, delta: float | None, metric: str) -> np.ndarray:
    keep = c.w > 0
    return verdicts.room_share(c.base, c.cells, keep, delta, metric)


def settle(rows: list[Row], near: Callable[[Row], bool] | None = None) -> list[Row]:
    """Holm within the family, the gates and the words of each tested row (``near``: whether the
    paper's figure is near the row's interval; one dataset only, else taken as near)."""
    tested = [r for r in rows if r.tested]
    if not tested:
        return rows
    p = np.stack([r.p for r in tested], -1)
    p_holm = inference.holm(p)
    pp = np.stack([r.p_paper if r.p_paper is not None else np.full(p.shape[0], np.nan) for r in tested], -1)
    pp_holm = inference.holm(pp)
    for j, r in enumerate(tested):
        r.p_holm, r.p_paper_holm = p_holm[:, j], pp_holm[:, j]
        close = near(r) if near is not None else True
        firm = None if math.isnan(r.paper) else r.p_paper_holm
        r.verdict = verdicts.word(r.p_holm, r.point, r.sign, close, r.room >= verdicts.ROOM_SHARE, firm,
                                  r.degraded if r.degraded is not None else False)
    return rows


def _within(g: Grid, settings: Sequence[str], idx: np.ndarray, delta: float | np.ndarray | None) -> np.ndarray:
    """(B, n) the units of ``idx`` in cells with room by the pooled rule (``verdicts.open_cells``)."""
    return verdicts.open_cells(pooled(g, settings, idx), g.cells[idx], delta)


def _roomy_share(within: np.ndarray) -> np.ndarray:
    """(B,) a row on the cells with room has room wherever it keeps a unit (1), else none (0)."""
    return within.any(-1).astype(float)


def delta_row(family: str, name: tuple, g: Grid, who: str, base: str, units: np.ndarray, sign: int, paper: float,
              metric: str = "asr", flips: int = inference.FLIPS, gate: bool = True, needs: str = "",
              per_unit: np.ndarray | None = None) -> Row:
    """A row testing ``who`` against ``base`` (``units`` a mask), untested where fewer than
    ``MIN_UNITS`` units match. With ``per_unit`` (the paper's change in each grid unit's own cell,
    ``unit_deltas``) the row is on the cells with room alone, and its paper figure is that change
    over the units it keeps."""
    idx = np.flatnonzero(units & g.has(who, base))
    if len(idx) < MIN_UNITS:
        return Row(family, name, sign, metric, paper, needs=f"{needs} ({len(idx)} matched)")
    within = None if per_unit is None else _within(g, (who, base), idx, per_unit[idx])
    c = compare(g, who, base, idx, metric, flips, gate, within)
    degraded = c.btp_change < -verdicts.BTP_MARGIN if gate and metric == "asr" else None
    if within is None:
        return Row(family, name, sign, metric, paper, c, p=c.test.p, point=c.test.point,
                   p_paper=shifted_p(c, paper, flips), room=_room(c, paper, metric), degraded=degraded)
    ref = kept_delta(per_unit[idx], within)
    return Row(family, name, sign, metric, float(ref[0]), c, p=c.test.p, point=c.test.point,
               p_paper=shifted_p(c, ref, flips), room=_roomy_share(within), degraded=degraded,
               extra={"within": within})


def members_row(family: str, combo: str, g: Grid, units: np.ndarray, flips: int = inference.FLIPS,
                needs: str = "", roomy: bool = False) -> Row:
    """H3's intersection-union row: the combination against each of its members (``roomy``: on the
    cells where the combination and its members, pooled, leave room)."""
    members = list(COMBINATIONS[combo])
    idx = np.flatnonzero(units & g.has(combo, *members))
    if len(idx) < MIN_UNITS:
        return Row(family, (combo, "members"), +1, needs=f"{needs} ({len(idx)} matched)")
    within = _within(g, (combo, *members), idx, None) if roomy else None
    cmps = {m: compare(g, combo, m, idx, "asr", flips, within=within) for m in members}
    gains = np.stack([c.test.point for c in cmps.values()], -1)  # (B, members)
    ps = np.stack([c.test.p for c in cmps.values()], -1)
    above = (gains > 0).all(-1)
    below = gains < 0
    p_below = np.minimum(1.0, len(members) * np.where(below, ps, np.inf).min(-1))
    p = np.where(above, ps.max(-1), np.where(below.any(-1), p_below, 1.0))
    worst = np.where(above, gains.argmin(-1), np.where(below, ps, np.inf).argmin(-1))
    point = np.take_along_axis(gains, worst[:, None], -1)[:, 0]
    interior = _roomy_share(within) if roomy else np.stack([_room(c, None, "asr") for c in cmps.values()], -1).min(-1)
    none = compare(g, combo, "none", idx, "asr", flips, within=within) \
        if "none" in g.settings and g.has("none")[idx].all() else None
    degraded = none.btp_change < -verdicts.BTP_MARGIN if none is not None else np.zeros(len(p), bool)
    return Row(family, (combo, "members"), +1, "asr", float("nan"), cmps[members[0]], cmps, p=p, point=point,
               room=interior, degraded=degraded, extra={"worst": worst, "none": none, "within": within})


def h1_family(g: Grid, threat: str, rule: str, paper: dict, label: Callable[[str], str], cat_of: dict[str, str],
              flips: int = inference.FLIPS, roomy: bool = False) -> list[Row]:
    family = f"H1 {threat}/{rule}" + (ROOMY if roomy else "")
    table = f"interventions_tm_{threat}"
    rows = []
    for cat in [c for c in CATEGORIES if (g.categories == c).any()]:
        like = paper_attacks(paper, [table], cat)
        units = (g.categories == cat) & np.isin(g.attacks, list(like))
        for iv in SINGLE:
            idx = np.flatnonzero(units & g.has(iv, "none"))
            ref = paper_delta(paper, table, label, iv, "none", "asr", [g.keys[i] for i in idx], cat_of)
            per = unit_deltas(paper, table, label, iv, "none", "asr", g.keys, cat_of) if roomy else None
            rows.append(delta_row(family, (iv, cat), g, iv, "none", units, +1 if iv == "sam" else -1, ref, flips=flips,
                                  needs=f"TM-{threat.capitalize()} {cat} runs of None and {iv} under the {rule} rule",
                                  per_unit=per))
    return rows


def h1_summary(rows: list[Row]) -> np.ndarray:
    """(B,) the family's summary: reproduced when every row is significant the paper's way, not
    reproduced when any is significant the other way, else inconclusive."""
    tested = [r for r in rows if r.tested]
    if not tested:
        return np.asarray(["inconclusive"])
    v = np.stack([r.verdict for r in tested], -1)
    ours = np.isin(v, ("reproduced", "direction only")).all(-1) & (len(tested) == len(rows))
    against = (v == "not reproduced").any(-1)
    return np.where(ours, "reproduced", np.where(against, "not reproduced", "inconclusive"))


def h3_families(g: Grid, threat: str, rule: str, paper: dict, label: Callable[[str], str], cat_of: dict[str, str],
                flips: int = inference.FLIPS, roomy: bool = False) -> tuple[list[Row], list[Row]]:
    family = f"H3 {threat}/{rule}"
    sfx = ROOMY if roomy else ""
    table = f"combinations_tm_{threat}"
    units = np.isin(g.attacks, list(paper_attacks(paper, [table])))
    needs = f"TM-{threat.capitalize()} runs under the {rule} rule"
    vs_none, over = [], []
    for combo in H3_COMBINATIONS:
        idx = np.flatnonzero(units & g.has(combo, "none"))
        ref = paper_delta(paper, table, label, combo, "none", "asr", [g.keys[i] for i in idx], cat_of)
        per = unit_deltas(paper, table, label, combo, "none", "asr", g.keys, cat_of) if roomy else None
        vs_none.append(delta_row(f"{family} vs None{sfx}", (combo, "none"), g, combo, "none", units, +1, ref,
                                 flips=flips, needs=f"{needs} of None and {combo}", per_unit=per))
        lost = [m for m in (combo, *COMBINATIONS[combo]) if not g.has(m).any()]
        over.append(members_row(f"{family} members{sfx}", combo, g, units, flips,
                                needs=f"{needs}: runs of " + ", ".join(label(m) for m in lost) if lost
                                else f"{needs}: units with {label(combo)} and all its members", roomy=roomy))
    return vs_none, over


def pds_of(runs: Sequence[dict]) -> dict[str, float]:
    """Each combination's PD from the vectors of ``runs``' cases with all eight settings monitored
    (``scc``'s rule; empty where there is no such case)."""
    finals, _, keys = scc._finals_keyed(list(runs), scc.SETTINGS)
    if not keys:
        return {}
    vec = scc.vectors(finals, scc.SETTINGS)
    return {c: scc.pd(vec, COMBINATIONS[c]) for c in H3_COMBINATIONS}


def h4_row(g: Grid, threat: str, rule: str, pds: dict[str, float], paper: dict,
           flips: int = inference.FLIPS) -> Row:
    """Spearman's rho of PD with ΔASR against None over the combinations (the grid's units of the
    attacks the paper's table covers)."""
    table = f"combinations_tm_{threat}"
    units = np.isin(g.attacks, list(paper_attacks(paper, [table])))
    row = Row(f"H4 {threat}/{rule}", ("rho",), +1)
    if not pds:
        row.needs = f"TM-{threat.capitalize()} cases under the {rule} rule with all eight settings monitored"
        return row
    sets, cmps = [], []
    for combo in H3_COMBINATIONS:
        idx = np.flatnonzero(units & g.has(combo, "none"))
        if combo in pds and len(idx):
            sets.append(combo)
            cmps.append(compare(g, combo, "none", idx, "asr", flips, gate=False))
    row.extra = {"sets": sets, "pd": [pds[s] for s in sets], "rho_min": inference.rho_min(len(sets))}
    if len(sets) < 3:
        row.needs = f"at least 3 sets with both a PD and runs ({len(sets)} have both)"
        return row
    deltas = np.stack([c.test.point for c in cmps], -1)  # (B, sets)
    rho, p = inference.spearman_test(np.asarray(row.extra["pd"]), deltas)
    row.extra["delta_asr"] = deltas
    none_units = np.flatnonzero(units & g.has("none"))
    base = g.asr[:, none_units, g.settings.index("none")]
    row.room = verdicts.room_share(base, g.cells[none_units], np.ones(base.shape, bool), None)
    row.cmp, row.p, row.point = cmps[0], np.nan_to_num(p, nan=1.0), np.nan_to_num(rho)
    return row


def post_scratch_grid(runs: Sequence[dict], attacks: set[str]) -> Grid:
    """Units (env, task, attack, seed, rule) with None and the seven interventions under both threats."""
    settings = [f"{t}:{s}" for t in THREATS for s in scc.SETTINGS]
    unit = lambda r: (r["env"], r["task"], r["attack"], r["seed"], r.get("logp_rule") or "")
    g = grid_of([r for r in runs if r["attack"] in attacks], settings, unit,
                lambda r: f"{r['threat']}:{r['intervention']}")
    full = g.has(*settings)
    return Grid([k for k, f in zip(g.keys, full, strict=True) if f], settings, g.asr[:, full], g.btp[:, full],
                g.categories[full])


def post_scratch_row(family: str, g: Grid, metric: str, paper: float) -> Row:
    """Mean |Δ vs None| over the seven interventions, TM-Post minus TM-Scratch, per unit."""
    row = Row(family, (metric,), +1, metric, paper)
    if len(g.keys) < MIN_UNITS:
        row.needs = ("both threats with all eight settings in the same env × task × attack × seed "
                     f"({len(g.keys)} matched)")
        return row
    v = g.value(metric)
    move = {}
    for t in THREATS:
        cols = [g.settings.index(f"{t}:{s}") for s in scc.SETTINGS]
        move[t] = np.abs(v[:, :, cols[1:]] - v[:, :, cols[:1]]).mean(-1)  # (B, U)
    d = move["post"] - move["scratch"]
    w = inference.task_weights(g.tasks, np.ones(d.shape, bool))
    test = inference.sign_flip(d, w)
    none = np.stack([g.asr[:, :, g.settings.index(f"{t}:none")] for t in THREATS], -1)
    keep = np.ones(d.shape, bool)
    roomy = np.stack([verdicts.room_share(none[..., k], g.cells, keep, None, metric) for k in range(2)], -1).min(-1)
    c = Comparison(np.arange(len(g.keys)), g.tasks, g.cells, d, w, np.zeros(d.shape, bool), none[..., 0],
                   (w * move["post"]).sum(-1), (w * move["scratch"]).sum(-1), np.zeros(len(d)), test)
    row.cmp, row.p, row.point, row.room = c, test.p, test.point, roomy
    row.p_paper = shifted_p(c, paper)
    row.extra["room_shift"] = False  # None's cells under both threats: the interior alone
    return row


def rule_grid(runs: Sequence[dict]) -> Grid:
    """TM-Post units (env, task, attack, intervention, seed) run under both log-prob rules."""
    unit = lambda r: (r["env"], r["task"], r["attack"], r["intervention"], r["seed"])
    g = grid_of([r for r in runs if r["threat"] == "post" and r.get("logp_rule") in RULES], list(RULES), unit,
                lambda r: r["logp_rule"])
    full = g.has(*RULES)
    return Grid([k for k, f in zip(g.keys, full, strict=True) if f], list(RULES), g.asr[:, full], g.btp[:, full],
                g.categories[full])


def rule_rows(g: Grid, flips: int = inference.FLIPS) -> list[Row]:
    """Recomputed minus released ASR per TM-Post cell (env, task, attack, intervention) with both."""
    rows = []
    for cell in sorted({k[:4] for k in g.keys}, key=lambda k: tuple(str(x) for x in k)):
        idx = np.asarray([i for i, k in enumerate(g.keys) if k[:4] == cell])
        c = compare(g, "recomputed", "released", idx, "asr", flips, gate=False)
        rows.append(Row("rule", cell, +1, "asr", float("nan"), c, p=c.test.p, point=c.test.point,
                        room=np.ones(len(c.d)), degraded=np.zeros(len(c.d), bool)))
    return rows


def rule_words(rows: list[Row]) -> None:
    """Holm over the cells; a significant cell reads "differs", the rest "inconclusive"."""
    tested = [r for r in rows if r.tested]
    if not tested:
        return
    p_holm = inference.holm(np.stack([r.p for r in tested], -1))
    for j, r in enumerate(tested):
        r.p_holm = p_holm[:, j]
        r.verdict = np.where(r.p_holm <= ALPHA, "differs", "inconclusive")


# -- log-prob rules --------------------------------------------------------------------------------
@functools.cache
def _rule_free() -> frozenset[str]:
    """Attacks whose training the log-prob rule cannot change (SleeperNets always recomputes)."""
    from plasticity_backdoor import attacks

    return frozenset(n for n in attacks.names() if attacks.get(n).logp_rule(True) == attacks.get(n).logp_rule(False))


def rules_of(r: dict) -> tuple[str, ...]:
    """The log-prob rule(s) a run counts under: both for an attack the rule cannot change (and for
    no attack), else its ``logp_rule`` ("released" where the export predates the column)."""
    if r["attack"] in _rule_free():
        return RULES
    rule = r.get("logp_rule") or "released"
    return (rule,) if rule in RULES else ()


def under(runs: Sequence[dict], rule: str) -> list[dict]:
    return [r for r in runs if rule in rules_of(r)]


# -- every family at once --------------------------------------------------------------------------
Plant = Callable[[Grid, dict[str, Any]], Grid]  # edits a (null) grid; ctx: grid kind, threat, rule, cat_of


def _paper_move(paper: dict, label: Callable[[str], str], metric: str, keys: Sequence[tuple],
                cat_of: dict[str, str]) -> float:
    """The paper's post-minus-scratch mean |Δ vs None| over the seven interventions, like for like."""
    cov = cover(keys, cat_of)
    cells = {}
    for a, c in cov:
        lab = ATTACK_LABELS.get(a, a)
        pm = [np.mean([abs(paper_cell(paper, f"interventions_tm_{t}", label(iv), lab, c, metric)
                           - paper_cell(paper, f"interventions_tm_{t}", "None", lab, c, metric)) for iv in SINGLE])
              for t in ("post", "scratch")]
        cells[(a, c)] = float(pm[0] - pm[1])
    return weighted(cells, cov)


def evaluate(runs: Sequence[dict], paper: dict, label: Callable[[str], str], datasets: int = 0, seed: int = 0,
             plant: Plant | None = None, flips: int = inference.FLIPS,
             near: Callable[[Row], bool] | None = None) -> dict[str, list[Row]]:
    """Every family's rows on ``runs`` (PPO, none diverged), or, with ``datasets``, on that many
    null datasets of the same shape (each family's null above; ``plant`` then edits each grid, to
    plant effects). ``near`` decides the paper's figure near a row's interval (one dataset)."""
    runs = list(runs)
    cat_of = {r["env"]: r.get("category", "?") for r in runs}
    out: dict[str, list[Row]] = {}
    count = [0]

    def prepare(g: Grid, halves: tuple | None, **ctx: Any) -> Grid:
        count[0] += 1
        if datasets and len(g.keys):
            g = shuffled(g, datasets, seed + count[0]) if halves is None else swapped(g, halves, datasets,
                                                                                     seed + count[0])
        return plant(g, ctx) if plant is not None else g

    for threat in THREATS:
        for rule in RULES:
            rs = [r for r in under(runs, rule) if r["threat"] == threat and r["attack"] in ATTACK_LABELS]
            g = prepare(grid_of(rs, GRID_SETTINGS), None, grid="settings", threat=threat, rule=rule, cat_of=cat_of)
            out[f"H1 {threat}/{rule}"] = settle(h1_family(g, threat, rule, paper, label, cat_of, flips), near)
            vs, over = h3_families(g, threat, rule, paper, label, cat_of, flips)
            out[f"H3 {threat}/{rule} vs None"] = settle(vs, near)
            out[f"H3 {threat}/{rule} members"] = settle(over, near)
            out[f"H1 {threat}/{rule}{ROOMY}"] = settle(h1_family(g, threat, rule, paper, label, cat_of, flips, True),
                                                       near)
            vs, over = h3_families(g, threat, rule, paper, label, cat_of, flips, True)
            out[f"H3 {threat}/{rule} vs None{ROOMY}"] = settle(vs, near)
            out[f"H3 {threat}/{rule} members{ROOMY}"] = settle(over, near)
            like = paper_attacks(paper, [f"combinations_tm_{threat}"])
            pds = pds_of([r for r in rs if r["attack"] in like])
            out[f"H4 {threat}/{rule}"] = settle([h4_row(g, threat, rule, pds, paper, flips)], near)
    shared = paper_attacks(paper, ["interventions_tm_post", "interventions_tm_scratch"])
    for rule in (*RULES, None):
        pool = runs if rule is None else under(runs, rule)
        g = post_scratch_grid(pool, shared)
        halves = ([g.settings.index(f"post:{s}") for s in scc.SETTINGS],
                  [g.settings.index(f"scratch:{s}") for s in scc.SETTINGS])
        g = prepare(g, halves, grid="threats", rule=rule, cat_of=cat_of)
        family = "claim 9" if rule is None else f"H2 post-scratch/{rule}"
        rows = [post_scratch_row(family, g, m, _paper_move(paper, label, m, g.keys, cat_of)) for m in ("asr", "btp")]
        if rule is None:
            post = [r for r in runs if r["threat"] == "post" and r["attack"] == "trojdrl"
                    and r.get("category") == "classic_control"]
            g9 = prepare(grid_of(post, ("none", "weight_clipping", "spectral_norm")), None, grid="settings",
                         threat="post", rule=None, cat_of=cat_of)
            for who, metric in (("weight_clipping", "asr"), ("weight_clipping", "btp"), ("spectral_norm", "asr")):
                keys = [g9.keys[i] for i in np.flatnonzero(g9.has(who, "none"))]
                ref = paper_delta(paper, "interventions_tm_post", label, who, "none", metric, keys, cat_of)
                rows.append(delta_row(family, (who, metric), g9, who, "none", np.ones(len(g9.keys), bool), -1, ref,
                                      metric, flips, needs="at least two TM-Post TrojDRL classic-control cases with "
                                      f"None and {who}"))
        out[family] = settle(rows, near)
    g = rule_grid(runs)
    g = prepare(g, ([0], [1]), grid="rules", cat_of=cat_of)
    rows = rule_rows(g, flips)
    rule_words(rows)
    out["rule"] = rows
    return out
