"""The verdict rules of claims 1-8 and 10, fixed in advance (the package's docstring states them), and
the constants every claim reads: how near the paper's value must lie to our interval (``NEAR``), the
resampling's size and seed, the settings, the headline's vocabulary shared with ``hypotheses`` and
the paper's PDs. It imports no other module of the package, so any of them may import it.
"""

from __future__ import annotations

import math

from plasticity_backdoor.analysis import hypotheses, scc, stats, verdicts

REPS = 2000
SEED = 0
NEAR = {"rank": 0.5, "ratio": 2.0, "rate": 0.05}
MIN_TASKS = stats.MIN_TASKS
SETTINGS = scc.SETTINGS
SWAP_REFERENCE = scc.REFERENCE
RULES = hypotheses.RULES
THREATS = hypotheses.THREATS
CATEGORIES = hypotheses.CATEGORIES
ATTACK_LABELS = hypotheses.ATTACK_LABELS
H3_COMBINATIONS = hypotheses.H3_COMBINATIONS
PAPER_PD = {"swiss_cheese": 0.52, "plastic": 9.43, "slac": 17.42, "ssw": 18.64}


# -- the rules ---------------------------------------------------------------------------------------
is_near = verdicts.is_near


def decide(direction: int | None, close: bool, firm: bool = False) -> str:
    """The verdict from the direction (+1 our CI clear of no effect on the paper's side, -1 on the
    other side, 0 covering it, None: the claim has no direction), whether the paper's value is near
    our CI, and (direction 0) whether the CI rules out the paper's effect size."""
    if direction is None:
        return "reproduced" if close else "not reproduced"
    if direction > 0:
        return "reproduced" if close else "direction only"
    if direction < 0:
        return "not reproduced"
    return "firm null" if firm else "inconclusive"


def _direction(lo: float, hi: float, sign: int, zero: float = 0.0) -> int:
    if sign > 0:
        return 1 if lo > zero else -1 if hi < zero else 0
    return 1 if hi < zero else -1 if lo > zero else 0


def verdict(point: float, lo: float, hi: float, paper: float | None, sign: int, near: float, kind: str) -> str:
    """The rule above for an effect whose paper direction is ``sign`` (+1 up, -1 down, relative to 0
    for differences, to 1 for ratios); ``paper`` None (no figure in the paper) decides on the sign."""
    if any(x is None or math.isnan(x) for x in (point, lo, hi)):
        return "inconclusive"
    ratio = kind == "ratio"
    d = _direction(lo, hi, sign, 1.0 if ratio else 0.0)
    if paper is None or math.isnan(paper):
        return decide(d, True)
    close = is_near(paper, lo, hi, near, ratio)
    return decide(d, close, firm=not close)
