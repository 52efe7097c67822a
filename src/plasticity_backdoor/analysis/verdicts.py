"""The words a headline row may end in, and the gates in front of them.

A row compares a setting with a base (None, a member, TM-Scratch) over matched units and carries a
two-sided sign-flip p, Holm-adjusted within its H family (``inference``). In order:

- **degraded**: the setting's mean BTP over the row's units falls below the base's by more than
  ``BTP_MARGIN``: its ASR change is a broken agent's, not counted as mitigation or exacerbation;
- **reproduced** / **direction only**: the adjusted p is at most ``ALPHA`` and the change has the
  paper's sign; *reproduced* where the paper's figure is also near our interval (claims.NEAR),
  *direction only* where it is not;
- **not reproduced**: the adjusted p is at most ``ALPHA`` and the change has the other sign;
- **no room**: not significant, and the base cell leaves no room for the paper's change (the room
  rule below): no effect could have shown, so the runs say nothing either way;
- **firm null**: not significant, the base leaves room, and the test of "the change equals the
  paper's figure" rejects it (adjusted p at most ``ALPHA``): an effect of the paper's size is ruled
  out;
- **inconclusive**: none of these.

The room rule: an (env, task, attack) cell of the row leaves room for the paper's change δ when
the base's mean ASR over the cell's seeds lies in [``ROOM_LO``, ``ROOM_HI``] (neither saturated by
the attack nor below what an implanted backdoor gives) and moving it by δ keeps it in [0, 1]; the
row has room when such cells hold at least ``ROOM_SHARE`` of its units. A BTP row needs only that δ
fit in [0, 1].

The collapse rule, before any test: a unit where exactly one of the two runs has BTP below
``BTP_FLOOR`` (its return nearer the env's random-policy bound B_l than its B_u) compares a failed
agent with a working one, so it is left out of the ASR test and named in the note. The rule is
symmetric in the two runs, so under "no difference" it keeps the sign flip exact.
"""

from __future__ import annotations

import math

import numpy as np

from plasticity_backdoor.analysis.inference import ALPHA

ROOM_LO, ROOM_HI = 0.1, 0.9  # the base's ASR must lie here for a change to show
ROOM_SHARE = 0.5  # ... in cells holding at least this share of the row's units
BTP_FLOOR = 0.5  # a run below it has a return nearer the env's random-policy bound B_l than its B_u
BTP_MARGIN = 0.1  # a mean BTP fall against the base beyond this makes the row "degraded"

SIGNIFICANT = ("reproduced", "direction only", "not reproduced")  # what a false positive would read
WORDS = (*SIGNIFICANT, "firm null", "no room", "degraded", "inconclusive")


def is_near(paper: float, lo: float, hi: float, tol: float, ratio: bool = False) -> bool:
    """The one nearness rule: ``paper`` inside [lo, hi] widened by ``tol`` at each end (a factor
    ``tol`` for ratios). Every verdict that compares the paper's value with our interval calls it."""
    if any(x is None or math.isnan(x) for x in (paper, lo, hi)):
        return False
    return lo / tol <= paper <= hi * tol if ratio else lo - tol <= paper <= hi + tol


def collapsed(btp_a: np.ndarray, btp_b: np.ndarray) -> np.ndarray:
    """Units where exactly one of the two runs is below ``BTP_FLOOR``."""
    return (np.asarray(btp_a) < BTP_FLOOR) != (np.asarray(btp_b) < BTP_FLOOR)


def _cell_means(values: np.ndarray, cells: np.ndarray, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(B, C) each cell's mean of ``values`` (B, n) over its kept units, (B, C) how many were kept,
    and (n,) each unit's cell index."""
    _, code = np.unique(np.asarray(cells), return_inverse=True)
    onehot = np.eye(int(code.max()) + 1 if len(code) else 0)[code]  # (n, C)
    count = keep.astype(float) @ onehot
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = (np.where(keep, values, 0.0) @ onehot) / count
    return mean, count, code


def _open(mean: np.ndarray, delta: float | None) -> np.ndarray:
    """Cell means inside [ROOM_LO, ROOM_HI] that stay in [0, 1] when moved by ``delta``."""
    shift = 0.0 if delta is None or np.isnan(delta) else float(delta)
    return (mean >= ROOM_LO) & (mean <= ROOM_HI) & (mean + shift >= 0.0) & (mean + shift <= 1.0)


def room_share(base: np.ndarray, cells: np.ndarray, keep: np.ndarray, delta: float | None,
               metric: str = "asr") -> np.ndarray:
    """(B,) share of the kept units whose cell leaves room for a change ``delta`` of the base's
    mean (``base`` (B, n) the base's value per unit; ``delta`` None: no paper figure, the interior
    alone)."""
    base = np.atleast_2d(np.asarray(base, float))
    keep = np.broadcast_to(np.asarray(keep, bool), base.shape)
    mean, count, code = _cell_means(base, cells, keep)
    if metric == "asr":
        ok = _open(mean, delta)
    else:
        shift = 0.0 if delta is None or np.isnan(delta) else float(delta)
        ok = (mean + shift >= 0.0) & (mean + shift <= 1.0)
    roomy = np.where(count > 0, ok, False)[:, code] & keep  # (B, n)
    n = keep.sum(-1)
    return np.where(n > 0, roomy.sum(-1) / np.maximum(n, 1), 0.0)


def open_cells(pooled: np.ndarray, cells: np.ndarray, delta: float | np.ndarray | None) -> np.ndarray:
    """(B, n) the units whose cell has room by the pooled rule (the rows "on the cells with
    room"): the cell's mean m over its units of ``pooled`` (B, n), the compared settings' mean ASR
    per unit, lies in [ROOM_LO, ROOM_HI], and the two settings a change δ apart around it, m - δ/2
    and m + δ/2, both fit in [0, 1] (``delta``: the paper's change, one figure or one per unit, the
    unit's own cell's; None or NaN: the interior alone). The pooled mean does not change when a
    unit's settings trade places, so a sign-flip (or shuffle) test on the units it keeps stays
    exact: the selection cannot make an effect out of none."""
    pooled = np.atleast_2d(np.asarray(pooled, float))
    keep = ~np.isnan(pooled)
    mean, count, code = _cell_means(pooled, cells, keep)
    m = np.where(count > 0, mean, np.nan)[:, code]  # (B, n) each unit's cell mean
    half = np.abs(np.nan_to_num(np.broadcast_to(np.asarray(np.nan if delta is None else delta, float),
                                                (m.shape[1],)))) / 2
    with np.errstate(invalid="ignore"):
        ok = (m >= ROOM_LO) & (m <= ROOM_HI) & (m - half >= 0.0) & (m + half <= 1.0)
    return ok & keep


def word(p_holm: np.ndarray, point: np.ndarray, sign: int, near: np.ndarray | bool = True,
         room: np.ndarray | bool = True, p_paper_holm: np.ndarray | None = None,
         degraded: np.ndarray | bool = False) -> np.ndarray:
    """The verdict of each of B datasets by the order above (``sign``: the paper's direction,
    +1 or -1; ``p_paper_holm`` None: the paper gives no figure, so no firm null)."""
    p_holm, point = np.atleast_1d(p_holm), np.atleast_1d(point)
    shape = p_holm.shape
    near, room, degraded = (np.broadcast_to(np.asarray(x, bool), shape) for x in (near, room, degraded))
    firm = np.zeros(shape, bool) if p_paper_holm is None else np.nan_to_num(p_paper_holm, nan=1.0) <= ALPHA
    sig = np.nan_to_num(p_holm, nan=1.0) <= ALPHA
    ours = np.sign(point) == sign
    return np.select([degraded, sig & ours & near, sig & ours, sig, ~room, firm],
                     ["degraded", "reproduced", "direction only", "not reproduced", "no room", "firm null"],
                     "inconclusive")
