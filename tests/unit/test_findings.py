"""results/fidelity/FINDINGS.md's generated parts and claims.md are what the committed export gives:
regenerated here, any difference fails (rewrite them with scripts/findings_headline.py --write and
`pbd claims --csv results/fidelity/runs.csv > results/fidelity/claims.md`)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from plasticity_backdoor.analysis import claims as cl

ROOT = Path(__file__).resolve().parents[2]
SPEC = importlib.util.spec_from_file_location("findings_headline", ROOT / "scripts" / "findings_headline.py")
gen = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(gen)
CSV = str(ROOT / gen.CSV)


@pytest.fixture(scope="module")
def claims() -> list[cl.Claim]:
    return gen.table(CSV)


def test_claims_md_is_the_table_of_the_export(claims):
    assert (ROOT / "results" / "fidelity" / "claims.md").read_text(encoding="utf-8") == cl.table_markdown(claims)


def test_findings_generated_parts_regenerate(claims):
    text = (ROOT / gen.FINDINGS).read_text(encoding="utf-8")
    parts = gen.parts(CSV, claims)
    assert set(parts) == {"headline", "room", "robotic", "post_cells", "rule", "status"}
    assert gen.fill(text, parts) == text
    # a figure edited by hand inside a part is caught, and a part without its markers is refused
    edited = text.replace("| mean | ", "| mean (edited) | ", 1)
    assert edited != text and gen.fill(edited, parts) != edited
    with pytest.raises(SystemExit):
        gen.fill(text.replace("<!-- generated: rule -->", ""), parts)


def test_every_headline_figure_is_generated():
    """Outside the generated parts, the H section carries no ASR figure of these runs."""
    text = (ROOT / gen.FINDINGS).read_text(encoding="utf-8")
    start, end = text.index("## The headline findings"), text.index("## What is in, what is missing")
    hand = gen.MARK.sub("", text[start:end])
    for figure in ("0.890", "0.913", "0.889", "−94.2", "-94.2", "±0.07", "±0.04"):
        assert figure not in hand, figure


def test_the_status_counts_the_grids_runs_in_the_export():
    """The status table counts a setting's runs against the grid's own cases: a case's runs past its
    seeds and runs of cases outside the grid do not count; a setting is in, partly or not yet."""
    from plasticity_backdoor.study import grid as study_grid

    grid = study_grid.load("headline")
    cheetah = study_grid.expand(grid, filters=study_grid.Filters(envs=("HalfCheetahBulletEnv-v0",)))
    by = {}
    for c in cheetah.cases:
        by.setdefault(c.intervention.spec, []).append(c.case_id)
    assert len(by["none"]) == 2  # both log-prob rules
    runs = [{"case_id": cid} for cid in by["none"] for _ in range(5)]  # 5 runs of a 3-seed case: 3 count
    runs += [{"case_id": by["sam"][0]}, {"case_id": "not-in-the-grid"}]
    text = gen.status_part(runs)
    row = next(line for line in text.splitlines() if line.startswith("| 1. robotic TM-Post | Half Cheetah Task38 |"))
    assert "| 7 / 36 | None | SAM (1/6) | Weight Clipping, Plastic, SLac, SSW |" in row
    assert f"In all, 7 of the grid's {study_grid.expand(grid).runs:,} runs are in." in text  # overlaps once
    assert gen._spans([0, 1, 2, 5, 7, 8]) == "0–2, 5, 7–8"


def test_resumed_runs_are_counted():
    """FINDINGS says how many runs resumed from a checkpoint, and how many of those on a host env."""
    runs = [{"env": "CartPole-v1", "resumed_at": ""}, {"env": "CartPole-v1", "resumed_at": "update 3/9"},
            {"env": "ReacherBulletEnv-v0", "resumed_at": "update 5/9"}]
    assert gen.resumed(runs).startswith("2 of the 3 runs resumed from a checkpoint (`resumed_at`), 1 of them on a host env")
    assert gen.resumed([{"env": "CartPole-v1"}]).startswith("None of the 1 runs resumed")


def test_a_post_cell_reads_the_papers_value_and_the_room_rule():
    """A TM-Post cell takes the env's own paper value where the robotic table has one and its
    category's mean (†) where not; its mean's interval is the t-interval over seeds, clipped to
    [0, 1]; a None near 0 leaves no room for the paper's rise and one at 0.3 does."""
    from plasticity_backdoor.analysis.report import paper_tables
    from plasticity_backdoor.analysis.report.paper import paper_post_asr
    from plasticity_backdoor.analysis.report.run_figures import mean_interval

    paper = paper_tables()
    assert paper_post_asr(paper, "Half Cheetah", "robotic", "trojdrl", "plastic") == (0.791, "env")
    assert paper_post_asr(paper, "Half Cheetah", "robotic", "trojdrl", "sam") == (0.778, "category")
    m, lo, hi = mean_interval([0.4, 0.5, 0.6])
    assert m == pytest.approx(0.5) and (lo, hi) == pytest.approx((0.5 - 0.24841, 0.5 + 0.24841), abs=1e-4)
    assert mean_interval([0.0, 1.0])[1:] == (0.0, 1.0)

    def run(iv, asr, seed, rule):
        return {"env": "HalfCheetahBulletEnv-v0", "task": 38, "attack": "trojdrl", "threat": "post",
                "category": "robotic", "intervention": iv, "asr": asr, "btp": 1.0, "seed": seed, "logp_rule": rule,
                "release_btp": 0.9, "release_asr": 0.0}

    for none, word in ((0.01, "Plastic (+0.791, not run yet): no room"), (0.3, "Plastic (+0.791): no room"),
                       (0.15, "Plastic (+0.791): room")):
        runs = [run("none", none, s, r) for s in range(3) for r in cl.RULES] + [run("plastic", 0.9, 0, "released")]
        if none == 0.01:
            runs = runs[:-1]
        text = gen.post_cells_part(runs, [], paper)
        assert word in text, (none, text)
