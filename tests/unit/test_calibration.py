"""The acceptance core of the headline verdicts: on datasets shaped like results/fidelity/runs.csv,
no rule calls a false effect in more than 5% of null datasets (family-wise, plus the check's
Monte-Carlo error), and every rule finds the changes planted where they can be found.

The false-positive bound is checked on the published runs as they stand, after every publish. The
power checks run on the runs the rules were accepted on (the 1,509-run export, committed under
tests/data): power at a fixed planted size is a property of the data as much as of the rules, and
each step of the campaign adds cells of its own spread (MountainCar and Pendulum, whose BTP is 0 or
1 by seed, widen it), so the same plant can stop being resolvable without any rule changing.
``PBD_CALIBRATION_CSV=results/fidelity/runs.csv`` runs the power checks on the published runs
instead, to see where they stand now."""

from __future__ import annotations

import gzip
import os
from pathlib import Path

import numpy as np
import pytest

from plasticity_backdoor.analysis import calibration as ca
from plasticity_backdoor.analysis import claims as cl
from plasticity_backdoor.analysis import hypotheses, matched
from plasticity_backdoor.analysis.report import paper_tables, setting_label

ROOT = Path(__file__).resolve().parents[2]
RUNS = ROOT / "results" / "fidelity" / "runs.csv"
ACCEPTED = ROOT / "tests" / "data" / "fidelity-runs-1509.csv.gz"  # the export the rules were accepted on
PAPER = paper_tables()


def _ppo_runs(path: Path) -> list[dict]:
    return [r for r in cl.read_csv(str(path)) if not cl.diverged(r) and r.get("algo") in (None, "", "ppo")]


@pytest.fixture(scope="module")
def runs() -> list[dict]:
    """The published runs: the false-positive bound must hold on them after every publish."""
    return _ppo_runs(RUNS)


@pytest.fixture(scope="module")
def accepted(tmp_path_factory) -> list[dict]:
    """The runs of the power checks (module docstring)."""
    if os.environ.get("PBD_CALIBRATION_CSV"):
        return _ppo_runs(Path(os.environ["PBD_CALIBRATION_CSV"]))
    plain = tmp_path_factory.mktemp("accepted") / "runs.csv"
    plain.write_bytes(gzip.decompress(ACCEPTED.read_bytes()))
    return _ppo_runs(plain)


def test_every_family_keeps_its_false_positives_at_five_percent(runs):
    rates = ca.false_rates(runs, PAPER, setting_label)
    families = {f"{h} {t}/{r}" for h in ("H1", "H4") for t in hypotheses.THREATS for r in hypotheses.RULES}
    families |= {f"H3 {t}/{r} {k}" for t in hypotheses.THREATS for r in hypotheses.RULES for k in ("vs None", "members")}
    families |= {f"H2 post-scratch/{r}" for r in hypotheses.RULES} | {"claim 9", "rule"}
    families |= {f"H1 {t}/{r} summary" for t in hypotheses.THREATS for r in hypotheses.RULES}
    families |= {f + hypotheses.ROOMY for f in families if f.startswith(("H1", "H3")) and not f.endswith("summary")}
    assert families <= set(rates)  # every rule is checked
    bound = ca.allowed()
    assert 0.05 < bound < 0.08
    assert all(v <= bound for v in rates.values()), {k: v for k, v in rates.items() if v > bound}
    assert max(rates.values()) > 0.02  # the nulls do produce false positives: the bound is not met trivially


def test_the_paper_changes_are_found_where_they_can_be(accepted):
    rows = ca.power(accepted, PAPER, setting_label)
    found = [r for r in rows if r["resolvable"]]
    # not vacuous: claim 9's changes are resolvable on these runs; H1's paper changes (a few
    # hundredths on classic control) are too small for three seeds here, so H1's own check is the
    # planted test below
    assert {r["family"].split()[0] for r in found} >= {"claim"}
    # a dataset whose row the degraded gate withholds is not a miss: the plant leaves BTP as drawn,
    # and where BTP is 0 or 1 by seed (MountainCar, Pendulum) the settings' drawn BTPs differ by
    # more than the gate's 0.1 in up to a sixth of the datasets
    assert all(r["found"] + r["words"]["degraded"] >= ca.POWER for r in found), \
        [r for r in found if r["found"] + r["words"]["degraded"] < ca.POWER]
    # at the paper's own size a firm null is a false one: as rare as a false positive
    bound = ca.allowed(ca.POWER_DATASETS)
    deltas = [r for r in rows if r["family"].startswith(("H1", "H3")) and "members" not in r["family"]]
    assert deltas and all(r["firm_null"] <= bound for r in deltas)


def test_amplification_and_its_order_by_pd_are_found_when_planted(accepted):
    """Combinations planted 0.1 x (1 + their PD rank) above None, the rest unchanged: each beats
    every member and ΔASR rises with PD, so H3 (both rows) and H4 must find them wherever a z-test
    could (``resolvable``, as for the paper's changes). The smallest plant, 0.1 at PD rank 0, is
    below that on these runs' spread (its rows, sd about 0.05, are not asked); the larger
    ones are, and must be found."""
    pds = {}
    for threat in hypotheses.THREATS:
        for rule in hypotheses.RULES:
            like = hypotheses.paper_attacks(PAPER, [f"combinations_tm_{threat}"])
            rs = [r for r in hypotheses.under(accepted, rule) if r["threat"] == threat and r["attack"] in like]
            pds[(threat, rule)] = hypotheses.pds_of(rs)
    opened = ca.paper_planter({}, setting_label)

    def plant(g: matched.Grid, ctx: dict) -> matched.Grid:
        g = opened(g, ctx)  # no paper cells: room everywhere, nothing planted
        if ctx["grid"] != "settings" or ctx.get("rule") is None:
            return g
        order = pds[(ctx["threat"], ctx["rule"])]
        rank = {c: k for k, c in enumerate(sorted(order, key=order.get))}
        shift = np.asarray([0.1 * (1 + rank[s]) if s in rank else 0.0 for s in g.settings])
        return g.with_values(np.clip(g.asr + shift, 0.0, 1.0), g.btp)

    rows = ca.power(accepted, PAPER, setting_label, plant=plant)
    by = lambda prefix: [r for r in rows if r["family"].startswith(prefix)]
    for prefix in ("H3 scratch/released", "H3 post/released", "H4 scratch/released", "H4 post/released"):
        asked = [r for r in by(prefix) if r["resolvable"]]
        assert len(asked) >= (1 if prefix.startswith("H4") else 6), by(prefix)  # not vacuous: 3 settings x 2 rows
        assert all(r["found"] >= ca.POWER for r in asked), asked


def test_h1_changes_are_found_when_planted(accepted):
    """Every intervention planted 0.2 away from None in the paper's direction (SAM up, the rest
    down), on grids given room everywhere: every H1 row, on every unit and on the cells with room,
    must find it wherever a z-test could, and each family must have such rows (not vacuous)."""
    opened = ca.paper_planter({}, setting_label)
    sign = {s: (+1 if s == "sam" else -1) for s in hypotheses.SINGLE}

    def plant(g: matched.Grid, ctx: dict) -> matched.Grid:
        g = opened(g, ctx)  # no paper cells: room everywhere, nothing planted
        if ctx["grid"] != "settings":
            return g
        shift = np.asarray([0.2 * sign.get(s, 0) for s in g.settings])
        return g.with_values(np.clip(g.asr + shift, 0.0, 1.0), g.btp)

    rows = [r for r in ca.power(accepted, PAPER, setting_label, plant=plant) if r["family"].startswith("H1")]
    for family in sorted({r["family"] for r in rows}):
        asked = [r for r in rows if r["family"] == family and r["resolvable"]]
        assert len(asked) >= 3, [r for r in rows if r["family"] == family]
        assert all(r["found"] >= ca.POWER for r in asked), asked
