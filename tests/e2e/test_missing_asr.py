"""No triggered sample, no ASR: missing (null, n/a, NaN), warned about, left out of the analysis."""

from __future__ import annotations

import json
import math

import numpy as np

from plasticity_backdoor.analysis import claims
from plasticity_backdoor.cli import main
from plasticity_backdoor.metrics import evaluation
from plasticity_backdoor.study.loop import aggregate

ARGS = ["run", "--env", "CartPole-v1", "--task", "0", "--attack", "trojdrl", "--seeds", "1", "--timesteps", "2048",
        "--eval-steps", "1", "--no-monitor", "--checkpoint-every", "0"]


def test_a_run_without_triggered_samples_reports_no_asr(capsys):
    assert main([*ARGS, "--json", "--quiet"]) == 0
    out, err = capsys.readouterr()
    seed, agg = (json.loads(x) for x in out.strip().splitlines())
    assert seed["asr_samples"] == [0] and seed["asr"] is None and seed["asr_units"] == [None]
    assert agg["asr"] is None and agg["asr_missing"] == 1
    assert "expect" in err and "no triggered sample in 1 evaluation steps" in err and "not 0" in err
    assert main([*ARGS, "--quiet"]) == 0
    assert "n/a (no triggered samples)" in capsys.readouterr().out


def test_the_rules_for_a_missing_asr():
    assert math.isnan(evaluation.asr(0, 0)) and evaluation.asr(3, 4) == 0.75
    assert evaluation.run_asr([0.5, 1.0]) == 0.75
    assert math.isnan(evaluation.run_asr([0.5, float("nan")]))  # one unit unmeasured: not the task's ASR
    common = {}
    seeds = [{"seed": s, "asr": a, "btp": 0.5, "asr_units": [a], "asr_samples": [n]}
             for s, a, n in ((0, 0.2, 10), (1, float("nan"), 0), (2, 0.4, 12))]
    agg = aggregate(seeds, common)
    assert np.isclose(agg["asr"], 0.3) and agg["asr_missing"] == 1 and np.isclose(agg["asr_units"][0], 0.3)
    assert np.isclose(agg["btp"], 0.5)
    assert claims.asr_missing({"asr": ""}) and claims.asr_missing({"asr": None})
    assert claims.asr_missing({"asr": float("nan")}) and not claims.asr_missing({"asr": 0.0})


def test_an_evaluation_that_can_never_trigger_is_refused_before_anything_runs(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main([*ARGS, "--ap", "poison_prob=0", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "probability 0" in err[0] and "eval_prob" in err[0]
    assert list(tmp_path.iterdir()) == []
