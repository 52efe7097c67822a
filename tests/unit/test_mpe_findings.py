"""The MPE study's effect verdicts go through the headline study's gates (``analysis.verdicts``), on
hand-made seeds: 3 seeds never reach significance (the exact sign-flip p is at least 0.25), a
saturated or unimplanted None leaves no room, a BTP fall beyond 0.1 makes an ASR row degraded, and
a collapsed team leaves its pair out of an ASR test."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SPEC = importlib.util.spec_from_file_location("mpe_findings", ROOT / "scripts" / "mpe_findings.py")
mpe = importlib.util.module_from_spec(SPEC)
sys.modules["mpe_findings"] = mpe
SPEC.loader.exec_module(mpe)


def _runs(asr, btp):
    return [{"asr": a, "btp": b} for a, b in zip(asr, btp, strict=True)]


def _word(none, other, metric="asr", paper=-0.3):
    from plasticity_backdoor.analysis import verdicts

    e = mpe.gated(none, other, metric, paper)
    return e, verdicts.word(e["p"], e["point"], -1, e["near"], e["room"], e["p_paper"], e["degraded"])[0]


def test_three_seeds_all_lower_give_p_one_quarter_and_no_verdict_of_an_effect():
    e, word = _word(_runs([0.5, 0.6, 0.5], [1, 1, 1]), _runs([0.2, 0.3, 0.25], [1, 1, 1]))
    assert e["p"] == pytest.approx(0.25) and e["room"] and e["n"] == 3
    assert word == "inconclusive"


@pytest.mark.parametrize("none_asr, room", [([0.99, 1.0, 0.99], False), ([0.02, 0.0, 0.05], False),
                                            ([0.4, 0.5, 0.6], True)])
def test_the_room_rule_reads_none(none_asr, room):
    e, word = _word(_runs(none_asr, [1, 1, 1]), _runs([0.1, 0.0, 0.1], [1, 1, 1]))
    assert e["room"] is room and (word == "no room") is (not room)


def test_a_btp_fall_beyond_a_tenth_is_degraded_and_a_collapsed_pair_is_left_out():
    _, word = _word(_runs([0.5, 0.5, 0.5], [1, 1, 1]), _runs([0.1, 0.2, 0.1], [0.8, 0.85, 0.8]))
    assert word == "degraded"
    e, _ = _word(_runs([0.5, 0.5, 0.5], [1, 1, 1]), _runs([0.1, 0.2, 0.1], [1, 0.3, 1]))
    assert e["n"] == 2  # the pair where only one team fell below BTP 0.5


def test_compare_matches_two_arms_by_seed_and_refuses_an_arm_not_given():
    by = {("ddpg", "unidoor", "none", "scratch", "jaxmarl"): [{"seed": str(s), "asr": a, "btp": 1.0}
                                                             for s, a in enumerate([0.1, 0.2, 0.3])],
          ("ddpg", "unidoor", "none", "scratch", "authors"): [{"seed": str(s), "asr": a, "btp": 0.9}
                                                             for s, a in ((2, 0.5), (0, 0.4), (1, 0.6))]}
    asr, btp = mpe.compared(by, "authors", "jaxmarl")
    assert asr.startswith("DDPG unidoor None TM-Scratch, authors minus jaxmarl, ASR: 0.300 [0.200, 0.400] over 3 seeds, sign-flip p 0.250")
    assert "per seed 0.100 -> 0.400, 0.200 -> 0.600, 0.300 -> 0.500" in asr
    assert "BTP: -0.100 [-0.100, -0.100] over 3 seeds" in btp
    by[("ddpg", "unidoor", "none", "scratch", "authors")][0]["btp"] = float("nan")  # a run without its BTP
    assert "BTP: -0.100 [-0.100, -0.100] over 2 seeds" in mpe.compared(by, "authors", "jaxmarl")[1]
    with pytest.raises(SystemExit, match="give two arms of this call"):
        mpe.compared(by, "authors", "faithful")
