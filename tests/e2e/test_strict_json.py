"""Every JSON the tool writes parses with a strict parser: null where a value is missing, never the
bare NaN / Infinity tokens jq and JavaScript refuse (issue 38, point 3)."""

from __future__ import annotations

import math

import pytest

from plasticity_backdoor import strictjson
from plasticity_backdoor.cli import main

TINY = """
[grids.tiny]
threats = ["scratch"]
interventions = ["none"]
attacks = ["trojdrl"]
tasks = "0"
seeds = 1
"""


def _lines(text: str) -> list:
    return [strictjson.strict_loads(x) for x in text.splitlines() if x.strip()]


def test_non_finite_numbers_are_written_as_null():
    got = strictjson.dumps({"a": math.nan, "b": [math.inf, -math.inf, 1.5], "c": (math.nan,), "d": "NaN"})
    assert got == '{"a": null, "b": [null, null, 1.5], "c": [null], "d": "NaN"}'
    assert strictjson.strict_loads(got)["b"] == [None, None, 1.5]
    for token in ("NaN", "[Infinity]", '{"x": -Infinity}'):
        with pytest.raises(ValueError, match="strict parser"):
            strictjson.strict_loads(token)


def test_every_json_of_run_zoo_study_and_tasks_is_strict(tmp_path, capsys):
    """A TM-Post run (its release and log-ratio fields are NaN where they do not apply), the zoo it
    trained, a study and its status, the task table: each JSON line, and the --out file."""
    zoo, out = tmp_path / "zoo", tmp_path / "run.jsonl"
    zoo.mkdir()
    run = ["run", "--threat", "post", "--task", "0", "--timesteps", "2048", "--seeds", "1", "--eval-steps", "64",
           "--no-monitor", "--quiet", "--json", "--zoo", str(zoo), "--out", str(out)]
    assert main(run) == 0
    lines = _lines(capsys.readouterr().out)
    assert len(lines) == 2 and "stale_logratio" in lines[0] and "release_btp" in lines[1]
    assert lines[1]["stale_logratio"] is None  # not measured on this case: NaN in the record, null here
    assert _lines(out.read_text()) == lines
    for argv in (["zoo", "list", "--json", "--zoo", str(zoo)],
                 ["zoo", "train", "--json", "--quiet", "--timesteps", "2048", "--seeds", "1", "--zoo", str(zoo)],
                 ["tasks", "--json"]):
        assert main(argv) == 0
        assert _lines(capsys.readouterr().out), argv
    grid, db = tmp_path / "tiny.toml", str(tmp_path / "s.sqlite")
    grid.write_text(TINY)
    assert main(["study", "--grid", str(grid), "--budget-fraction", "0.003", "--no-monitor", "--quiet", "--json",
                 "--db", db]) == 0
    assert _lines(capsys.readouterr().out)[0]["runs_run"] == 1
    for argv in (["study", "status", "--json", "--db", db], ["claims", "--json", "--db", db]):
        assert main(argv) == 0
        assert _lines(capsys.readouterr().out), argv
    for sidecar in zoo.rglob("seed*.json"):
        strictjson.strict_loads(sidecar.read_text())


def test_bench_json_is_strict(monkeypatch, capsys):
    """A measurement that came out non-finite (a timing of zero steps) is printed as null."""
    import plasticity_backdoor.study.bench as bench

    monkeypatch.setattr(bench, "run_bench", lambda **_: {"steps_per_s": math.inf, "ratio": math.nan})
    assert main(["bench", "--json", "--timesteps", "2048"]) == 0
    assert _lines(capsys.readouterr().out) == [{"steps_per_s": None, "ratio": None}]
