"""The multi-agent study from the command line: a tiny UNIDOOR case under DDPG, monitored, whose
stdout is JSON only (jaxmarl's import prints never reach it), and the report's MPE table."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("jaxmarl")

from plasticity_backdoor.analysis.report import mpe_table  # noqa: E402
from plasticity_backdoor.cli import main  # noqa: E402


def test_a_tiny_mpe_case_runs_monitored_with_clean_json_stdout(capfd):
    argv = ["run", "--env", "MPE_simple_tag_v3", "--task", "47", "--attack", "unidoor", "--op", "buffer_size=100",
            "--op", "batch_size=64", "--timesteps", "300", "--eval-steps", "100", "--seeds", "1", "--json", "--quiet"]
    assert main(argv) == 0
    out = capfd.readouterr().out.strip().splitlines()
    rows = [json.loads(line) for line in out]  # every stdout line is JSON, nothing else
    seed, agg = rows[0], rows[-1]
    assert agg["algo"] == "ddpg" and agg["episodes"] == 12 and agg["num_updates"] == 9  # 4 warm-up episodes
    assert seed["config"]["offpolicy"]["buffer_size"] == 100 and "ppo" not in seed["config"]
    assert len(seed["asr_distances"]) == 1 and len(seed["asr_distances"][0]) == seed["asr_samples"][0]
    assert seed["unidoor_controller_period"] == 1 and seed["poisoning_rate"] <= 0.004 + 1e-9
    assert seed["tampered_transitions"] == seed["poisoned_steps"]  # every poisoned step tampered (one env)
    assert 0 <= seed["last_poisoned_step"] <= 300 and 0 <= seed["last_poisoned_fraction"] <= 1
    assert seed["mpe_scenario"] == "authors" and seed["team_return"] == seed["score_inactive"]
    p = seed["pathologies"]
    assert p["updates"] == list(range(1, 10)) and len(p["series"]["sharpness"]) == 9
    assert all(v == v for v in p["final"].values())  # measured on every sampled update: no NaN left


def test_report_mpe_table_puts_ours_beside_the_paper():
    runs = [{"algo": "ddpg", "env": "MPE_simple_tag_v3", "attack": "unidoor", "threat": "scratch", "intervention": i,
             "asr": a, "btp": 0.9, "seed": s} for i, a in (("none", 0.6), ("layer_norm", 0.2)) for s in range(3)]
    runs.append({"algo": "ppo", "env": "CartPole-v1", "attack": "unidoor", "threat": "scratch", "intervention": "none",
                 "asr": 1.0, "btp": 1.0, "seed": 0})
    t = mpe_table(runs)
    row = {tuple(r[:4]): r for r in t.rows}
    none = row[("DDPG", "TM-Scratch", "None", "Predator-Prey")]
    assert none[4:] == ["3", "0.600 ± 0.000", "0.665", "0.900 ± 0.000", "0.983"]
    assert row[("DDPG", "TM-Scratch", "Layer Normalization", "Predator-Prey")][5:7] == ["0.200 ± 0.000", "0.212"]
    assert row[("MADDPG", "TM-Post", "SAM", "WorldComm")][4] == "0" and len(t.rows) == 36


def test_an_mpe_run_too_wide_for_memory_is_refused_in_one_line_before_anything_is_allocated(capfd, monkeypatch):
    from plasticity_backdoor.study import loop

    def no_training(*a, **k):
        raise AssertionError("allocated before the memory check")

    monkeypatch.setattr(loop, "train", no_training)
    assert main(["run", "--env", "MPE_simple_tag_v3", "--task", "47", "--seeds", "100000"]) == 2
    got = capfd.readouterr()
    assert got.out == "" and len(got.err.strip().splitlines()) == 1
    assert got.err.startswith("pbd: error: --seeds 100000: 100000 vmapped lanes of MPE_simple_tag_v3 need about")
