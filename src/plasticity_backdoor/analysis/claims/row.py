"""A claim as one row of the claims table: ``Claim``, the table's ``COLUMNS``, the number format of
its cells and the row a claim gets while the runs cannot decide it. Separate from the rules so that
every family renders its rows the same way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any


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
    basis: str = ""  # which interval the verdict read: "case", "hull", "bootstrap", "permutation", "exact"
    p: str = "—"  # a headline row's raw and Holm-adjusted p

    def row(self) -> list[str]:
        return [self.id, self.text, self.paper, self.ours, self.ci, self.p, str(self.n), self.verdict, self.note]


COLUMNS = ["claim", "statement", "paper", "ours", "95% interval", "p (raw; Holm)", "n", "verdict", "note"]


def _f(x: float, nd: int = 2) -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{nd}f}"


def _missing(cid: str, text: str, needs: str, n: int = 0, paper: str = "—") -> Claim:
    """A row the runs cannot decide yet, saying what would."""
    return Claim(cid, text, paper, "—", "—", n, f"inconclusive (needs {needs})", note=f"needs {needs}")
