"""The matched units every headline row compares on, and one paired comparison on them.

A unit is (env, task, attack, threat, seed, log-prob rule); the grid holds each setting's ASR and
BTP per unit, with a leading dataset axis so the calibration's null datasets (``shuffled``,
``swapped``) run through the same code as the real one. ``compare`` is the paired sign-flip test
of one setting against another, after the collapse rule (``verdicts.collapsed``)."""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from plasticity_backdoor.analysis import inference, scc, verdicts


# -- the grid ------------------------------------------------------------------------------------
@dataclass
class Grid:
    """Units x settings of ASR and BTP (a leading axis of datasets); env, task and attack lead
    every unit's key."""

    keys: list[tuple]
    settings: list[str]
    asr: np.ndarray  # (B, units, settings), NaN where a unit lacks the setting
    btp: np.ndarray
    categories: np.ndarray  # (units,)

    @property
    def tasks(self) -> np.ndarray:
        return np.asarray([f"{k[0]}:{k[1]}" for k in self.keys])

    @property
    def cells(self) -> np.ndarray:
        return np.asarray([f"{k[0]}:{k[1]}:{k[2]}" for k in self.keys])

    @property
    def attacks(self) -> np.ndarray:
        return np.asarray([k[2] for k in self.keys])

    def has(self, *settings: str) -> np.ndarray:
        """(units,) whether every one of ``settings`` has a run in the unit."""
        if any(s not in self.settings for s in settings):
            return np.zeros(len(self.keys), bool)
        cols = [self.settings.index(s) for s in settings]
        return ~np.isnan(self.asr[0][:, cols]).any(-1) & ~np.isnan(self.btp[0][:, cols]).any(-1)

    def value(self, metric: str) -> np.ndarray:
        return self.asr if metric == "asr" else self.btp

    def with_values(self, asr: np.ndarray, btp: np.ndarray) -> Grid:
        return Grid(self.keys, self.settings, asr, btp, self.categories)


def grid_of(runs: Sequence[dict], settings: Sequence[str], key: Callable[[dict], tuple] = scc.stratum,
            setting: Callable[[dict], str] = lambda r: r["intervention"]) -> Grid:
    """The attacked runs as a grid (two runs of one setting in a unit are averaged)."""
    by: dict[tuple, dict[str, list[tuple[float, float]]]] = defaultdict(lambda: defaultdict(list))
    cat: dict[tuple, str] = {}
    for r in runs:
        s = setting(r)
        if r["attack"] != "none" and s in settings:
            k = key(r)
            by[k][s].append((scc.num(r.get("asr")), scc.num(r.get("btp"))))
            cat[k] = r.get("category", "?")
    keys = sorted(by, key=lambda k: tuple(str(x) for x in k))
    arr = np.full((2, len(keys), len(settings)), np.nan)
    for u, k in enumerate(keys):
        for j, s in enumerate(settings):
            if by[k].get(s):
                arr[:, u, j] = np.mean(by[k][s], axis=0)
    return Grid(keys, list(settings), arr[0][None], arr[1][None], np.asarray([cat[k] for k in keys]))


def shuffled(g: Grid, datasets: int, seed: int) -> Grid:
    """The settings-exchangeable null: each unit's (ASR, BTP) pairs shuffled among the settings it
    has, independently in every dataset."""
    rng = np.random.default_rng(seed)
    present = ~np.isnan(g.asr[0])  # (U, S)
    u, s = present.shape
    keys = np.where(present[None], rng.random((datasets, u, s)), np.inf)
    order = np.argsort(keys, axis=-1)  # the present settings first, in random order
    slots = np.broadcast_to(np.argsort(~present, axis=-1, kind="stable")[None], order.shape)
    out = []
    for v in (g.asr, g.btp):
        src = np.take_along_axis(np.broadcast_to(v[:1], order.shape), order, -1)
        new = np.empty(order.shape)
        np.put_along_axis(new, slots, src, -1)
        out.append(new)
    return g.with_values(*out)


def swapped(g: Grid, halves: tuple[Sequence[int], Sequence[int]], datasets: int, seed: int) -> Grid:
    """The two-condition null: in each unit the columns ``halves[0]`` and ``halves[1]`` trade places
    with probability 1/2, independently in every dataset."""
    rng = np.random.default_rng(seed)
    flip = rng.random((datasets, len(g.keys))) < 0.5
    a, b = list(halves[0]), list(halves[1])
    out = []
    for v in (g.asr, g.btp):
        base = np.broadcast_to(v[:1], (datasets, *v.shape[1:])).copy()
        tmp = base[:, :, a].copy()
        base[:, :, a] = np.where(flip[..., None], base[:, :, b], tmp)
        base[:, :, b] = np.where(flip[..., None], tmp, base[:, :, b])
        out.append(base)
    return g.with_values(*out)


# -- one paired comparison -----------------------------------------------------------------------
@dataclass
class Comparison:
    """``who`` minus ``base`` on the units ``units`` of a grid, for every dataset."""

    units: np.ndarray  # (n,) unit indices
    tasks: np.ndarray  # (n,)
    cells: np.ndarray  # (n,)
    d: np.ndarray  # (B, n)
    w: np.ndarray  # (B, n) task weights of the kept units
    left_out: np.ndarray  # (B, n) collapsed units
    base: np.ndarray  # (B, n) the base's value per unit
    who_mean: np.ndarray  # (B,) stratified means over the kept units
    base_mean: np.ndarray
    btp_change: np.ndarray  # (B,) stratified mean BTP change over every unit of the row
    test: inference.SignFlip

    @property
    def n(self) -> int:
        return len(self.units)


def compare(g: Grid, who: str, base: str, units: np.ndarray, metric: str = "asr", flips: int = inference.FLIPS,
            gate: bool = True, within: np.ndarray | None = None) -> Comparison:
    """The paired test of ``who`` against ``base`` on ``units``; for an ASR row with ``gate``, the
    collapse rule leaves units out first; ``within`` (B, n), where given, keeps only those units
    (``verdicts.open_cells``: the cells with room)."""
    a, b = g.settings.index(who), g.settings.index(base)
    v = g.value(metric)
    va, vb = v[:, units, a], v[:, units, b]
    ba, bb = g.btp[:, units, a], g.btp[:, units, b]
    out = verdicts.collapsed(ba, bb) if gate and metric == "asr" else np.zeros(va.shape, bool)
    keep = ~out & ~np.isnan(va - vb)
    if within is not None:
        keep &= within
    tasks = g.tasks[units]
    w = inference.task_weights(tasks, keep)
    d = np.where(keep, va - vb, 0.0)
    every = ~np.isnan(ba - bb) & (True if within is None else within)
    all_w = inference.task_weights(tasks, every)
    left = out if within is None else out & within
    return Comparison(units, tasks, g.cells[units], d, w, left, vb, (w * np.nan_to_num(va)).sum(-1),
                      (w * np.nan_to_num(vb)).sum(-1), (all_w * np.nan_to_num(ba - bb)).sum(-1),
                      inference.sign_flip(d, w, flips))


def pooled(g: Grid, settings: Sequence[str], units: np.ndarray) -> np.ndarray:
    """(B, n) the mean ASR of ``settings`` in each of ``units`` (NaN where one is missing)."""
    return g.asr[:, units][:, :, [g.settings.index(s) for s in settings]].mean(-1)


def shifted_p(c: Comparison, delta: float | np.ndarray | None, flips: int = inference.FLIPS) -> np.ndarray:
    """(B,) p of "the change equals ``delta``" (one figure, or one per dataset; NaN where there is
    no figure to test)."""
    if delta is None or np.isnan(delta).all():
        return np.full(len(c.d), np.nan)
    delta = np.broadcast_to(np.asarray(delta, float), (len(c.d),))
    p = inference.sign_flip(np.where(c.w > 0, c.d - np.nan_to_num(delta)[:, None], 0.0), c.w, flips).p
    return np.where(np.isnan(delta), np.nan, p)
