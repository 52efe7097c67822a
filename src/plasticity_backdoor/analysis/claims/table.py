"""The whole claims table: ``all_claims`` puts every family in its order on the main (PPO) study's
runs, leaves out and lists the runs whose training went non-finite, and makes the values JSON-ready;
``table_markdown`` writes the table. The one place that knows every family.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from plasticity_backdoor.analysis.claims.cells import cell_claim, reference_claim
from plasticity_backdoor.analysis.claims.findings import (
    h1_claims,
    h2_claims,
    h3_claims,
    h4_claims,
    headline,
    rule_claims,
    threat_claim,
)
from plasticity_backdoor.analysis.claims.inputs import diverged
from plasticity_backdoor.analysis.claims.monitored import range_claims, sam_claim
from plasticity_backdoor.analysis.claims.rankings import ranking_claims
from plasticity_backdoor.analysis.claims.row import COLUMNS, Claim


def all_claims(runs: list[dict], paper: dict[str, list[dict]], label: Callable[[str], str],
               released: Sequence[dict] = ()) -> list[Claim]:
    """Every claim on the main (PPO) study's runs; off-policy (MPE) runs have their own table.
    ``released``: the released code's own runs (``read_released``) for claim 10."""
    runs = [r for r in runs if r.get("algo") in (None, "", "ppo")]
    broke = [r for r in runs if diverged(r)]
    runs = [r for r in runs if not diverged(r)]
    found = headline(runs, paper, label)
    claims = [*ranking_claims(runs), *range_claims(runs), sam_claim(runs), cell_claim(runs, paper, label),
              *threat_claim(runs, paper, label, found), *reference_claim(runs, released),
              *h1_claims(runs, paper, label, found), *h2_claims(runs, paper, label, found),
              *h3_claims(runs, paper, label, found), *h4_claims(runs, paper, label, found),
              *rule_claims(runs, paper, label, found)]
    if broke:
        cells = defaultdict(int)
        for r in broke:
            cells[f"{r['env']} Task{r['task']} {r['attack']} {r['intervention']} {r['threat']}"
                  f"{'/' + r['logp_rule'] if r.get('logp_rule') else ''}"] += 1
        claims.append(Claim("—", "runs left out: training went non-finite (diverged_at)", "—", str(len(broke)), "—",
                            len(broke), "see note", note="; ".join(f"{k} ({n})" for k, n in sorted(cells.items()))))
    for c in claims:
        c.values = _plain(c.values)
    return claims


def _plain(x: Any) -> Any:
    """JSON-ready: numpy scalars and arrays as Python numbers and lists, NaN as None."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return _plain(x.tolist())
    if isinstance(x, np.bool_ | bool):
        return bool(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, float | np.floating):
        return None if math.isnan(x) else float(x)
    return x


def table_markdown(claims: list[Claim]) -> str:
    head = "| " + " | ".join(COLUMNS) + " |\n|" + "---|" * len(COLUMNS) + "\n"
    esc = lambda x: str(x).replace("|", "\\|")
    return head + "".join("| " + " | ".join(esc(x) for x in c.row()) + " |\n" for c in claims)
