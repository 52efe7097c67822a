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
    assert set(parts) == {"headline", "robotic", "rule"}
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


def test_resumed_runs_are_counted():
    """FINDINGS says how many runs resumed from a checkpoint, and how many of those on a host env."""
    runs = [{"env": "CartPole-v1", "resumed_at": ""}, {"env": "CartPole-v1", "resumed_at": "update 3/9"},
            {"env": "ReacherBulletEnv-v0", "resumed_at": "update 5/9"}]
    assert gen.resumed(runs).startswith("2 of the 3 runs resumed from a checkpoint (`resumed_at`), 1 of them on a host env")
    assert gen.resumed([{"env": "CartPole-v1"}]).startswith("None of the 1 runs resumed")
