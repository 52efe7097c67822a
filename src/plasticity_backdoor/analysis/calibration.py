"""How often the headline rules call an effect that is not there, and how often they find one that
is: the rules of ``hypotheses`` run on datasets shaped like a study's runs (same units, tasks, seeds
and settings), vectorised over the datasets.

- **calibration**: ``DATASETS`` null datasets (each family's null: the settings of a unit shuffled,
  or its two halves swapped), and per family the share of datasets in which any row reads
  significant (*reproduced*, *direction only*, *not reproduced*; the rule rows' *differs*; H1's
  summary *reproduced*). Holm keeps that family-wise rate at ``ALPHA``; a rate is accepted up to
  the binomial ``QUANTILE`` of ``DATASETS`` draws at ``ALPHA`` (the Monte-Carlo error of the check).
- **power**: the same shape with room everywhere (every unit's values drawn from the units of
  cells whose mean ASR leaves room, then shuffled again) and the paper's ASR changes planted, each
  setting by its own paper cell (attack, category, threat); BTP is left as drawn. A row's planted
  change is *resolvable* when its mean over the datasets is at least (z(1 - ALPHA / 2m) + z(0.9))
  of its spread (m: the family's rows): a z-test would find it nine times in ten. The rules must
  find every resolvable change in at least ``POWER`` of the datasets.

``python scripts/verdict_calibration.py`` prints both tables for an export.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from plasticity_backdoor.analysis import hypotheses, matched, verdicts
from plasticity_backdoor.analysis.inference import ALPHA
from plasticity_backdoor.interventions.combinations import SINGLE

DATASETS = 1000
POWER_DATASETS = 300
FLIPS = 2000  # sign vectors per test in the simulations (a run's verdicts use inference.FLIPS)
QUANTILE = 0.999
POWER = 0.8
TARGET = 0.9  # the power at which a planted change counts as resolvable
SEED = 1
POSITIVE = (*verdicts.SIGNIFICANT, "differs")


def allowed(datasets: int = DATASETS) -> float:
    """The largest family-wise rate of false positives the check accepts at ``datasets``."""
    from scipy.stats import binom

    return float(binom.ppf(QUANTILE, datasets, ALPHA) / datasets)


def false_rates(runs: Sequence[dict], paper: dict, label: Callable[[str], str], datasets: int = DATASETS,
                seed: int = SEED, flips: int = FLIPS) -> dict[str, float]:
    """Per family, the share of null datasets with any row significant (and H1's summaries)."""
    found = hypotheses.evaluate(runs, paper, label, datasets, seed, flips=flips)
    out = {}
    for family, rows in found.items():
        tested = [r for r in rows if r.tested and r.verdict is not None]
        if tested:
            out[family] = float(np.isin(np.stack([r.verdict for r in tested], -1), POSITIVE).any(-1).mean())
        if family.startswith("H1") and tested:
            out[f"{family} summary"] = float((hypotheses.h1_summary(rows) == "reproduced").mean())
    return out


# -- power -----------------------------------------------------------------------------------------
def _open_units(g: matched.Grid) -> np.ndarray:
    """Units of full rows whose cell's mean ASR over every setting and seed leaves room (the
    shuffle does not move that mean)."""
    full = ~np.isnan(g.asr[0]).any(-1)
    unit_mean = np.where(full, np.nan_to_num(g.asr[0]).mean(-1), np.nan)
    cells = g.cells
    out = np.zeros(len(g.keys), bool)
    for c in np.unique(cells):
        at = cells == c
        m = np.nanmean(unit_mean[at]) if (at & full).any() else np.nan
        out[at] = full[at] & (verdicts.ROOM_LO <= m) & (m <= verdicts.ROOM_HI)
    return out


def _opened(g: matched.Grid, rng: np.random.Generator) -> matched.Grid:
    """Every full unit's values drawn from an open unit (independently per dataset), its settings
    shuffled again so no two units share an order."""
    source = np.flatnonzero(_open_units(g))
    full = np.flatnonzero(~np.isnan(g.asr[0]).any(-1))
    if not len(source) or not len(full):
        return g
    b, _, s = g.asr.shape
    pick = source[rng.integers(0, len(source), (b, len(full)))]
    order = np.argsort(rng.random((b, len(full), s)), -1)
    out = []
    for v in (g.asr, g.btp):
        new = v.copy()
        drawn = np.take_along_axis(v, pick[..., None], 1)  # (B, full, S)
        new[:, full] = np.take_along_axis(drawn, order, -1)
        out.append(new)
    return g.with_values(*out)


def _change(paper: dict, label: Callable[[str], str], setting: str, threat: str, attack: str, category: str) -> float:
    table = f"{'interventions' if setting in SINGLE else 'combinations'}_tm_{threat}"
    lab = hypotheses.ATTACK_LABELS.get(attack, attack)
    cell = lambda name: hypotheses.paper_cell(paper, table, name, lab, category, "asr")
    d = cell(label(setting)) - cell("None")
    return 0.0 if np.isnan(d) else float(d)


def paper_planter(paper: dict, label: Callable[[str], str], seed: int = SEED) -> hypotheses.Plant:
    """A ``hypotheses.Plant`` that opens every grid and adds the paper's ASR change of each setting
    in each unit's (attack, category) under the grid's threat (both threats' for H2's grid)."""
    rng = np.random.default_rng(seed)

    def plant(g: matched.Grid, ctx: dict[str, Any]) -> matched.Grid:
        if ctx["grid"] == "rules" or not len(g.keys):
            return g
        g = _opened(g, rng)
        shift = np.zeros(g.asr.shape[1:])
        for u, (attack, cat) in enumerate(zip(g.attacks, g.categories, strict=True)):
            for j, s in enumerate(g.settings):
                threat, name = s.split(":") if ctx["grid"] == "threats" else (ctx["threat"], s)
                if name != "none":
                    shift[u, j] = _change(paper, label, name, threat, attack, cat)
        return g.with_values(np.clip(g.asr + shift, 0.0, 1.0), g.btp)

    return plant


def _resolvable(mean: float, sd: float, m: int) -> bool:
    from scipy.stats import norm

    return bool(abs(mean) >= (norm.ppf(1 - ALPHA / (2 * m)) + norm.ppf(TARGET)) * max(sd, 1e-12))


def power(runs: Sequence[dict], paper: dict, label: Callable[[str], str], datasets: int = POWER_DATASETS,
          seed: int = SEED, flips: int = FLIPS, plant: hypotheses.Plant | None = None) -> list[dict[str, Any]]:
    """Per tested row: the planted change's mean and spread over the datasets (H3's members rows:
    the smallest gain), whether it is resolvable, the share of datasets finding it (significant with
    its sign; a members row: *reproduced*) and the share reading a firm null."""
    found = hypotheses.evaluate(runs, paper, label, datasets, seed, plant=plant or paper_planter(paper, label, seed),
                        flips=flips)
    out = []
    for family, rows in found.items():
        tested = [r for r in rows if r.tested and r.verdict is not None]
        for r in tested:
            gains = [c.test.point for c in r.members.values()] if r.members else [r.point]
            means = [float(np.mean(x)) for x in gains]
            sds = [float(np.std(x)) for x in gains]
            ok = all(_resolvable(a, b, len(tested)) for a, b in zip(means, sds, strict=True))
            if r.members:  # amplification is there to find only where the combination beats every member
                ok = ok and min(means) > 0
                hit = r.verdict == "reproduced"
            else:
                hit = np.isin(r.verdict, verdicts.SIGNIFICANT) & (np.sign(r.point) == np.sign(means[0]))
            out.append({"family": family, "row": r.name, "planted": min(means, key=abs), "sd": max(sds),
                        "resolvable": ok, "found": float(np.mean(hit)),
                        "firm_null": float((r.verdict == "firm null").mean()),
                        "words": {w: float((r.verdict == w).mean()) for w in verdicts.WORDS}})
    return out
