"""The Python API page's example, run as written in a scratch folder; ``pbd.run`` gives the records
``pbd run --json`` prints for the same case (one path)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

PAGE = Path(__file__).resolve().parents[2] / "docs" / "python-api.md"


def test_the_documented_example_runs_as_written(tmp_path, monkeypatch, capsys):
    pytest.importorskip("pandas")
    (block,) = re.findall(r"```python\n(.*?)```", PAGE.read_text(encoding="utf-8"), flags=re.S)
    monkeypatch.chdir(tmp_path)
    exec(compile(block, str(PAGE), "exec"), {})
    out = capsys.readouterr().out
    assert re.search(r"ASR \d\.\d{3} \+- \d\.\d{3}, BTP \d\.\d{3}", out)
    assert "weight_clipping" in out and "none" in out
    import plasticity_backdoor as pbd

    df = pbd.runs("notebook.sqlite")
    assert len(df) == 2 and set(df["intervention"]) == {"none", "weight_clipping"}
    assert df["asr"].between(0, 1).all()
    # every store closed, its WAL files gone; the study's emptied in-flight folder removed
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notebook.sqlite"]


def test_run_is_the_cli_path(capsys):
    import plasticity_backdoor as pbd
    from plasticity_backdoor.cli import main

    args = dict(env="CartPole-v1", task=0, attack="trojdrl", seeds=2, timesteps=2048, eval_steps=600, monitor=False)
    got = pbd.run(**args)
    assert main(["run", "--env", "CartPole-v1", "--task", "0", "--attack", "trojdrl", "--seeds", "2", "--timesteps",
                 "2048", "--eval-steps", "600", "--no-monitor", "--json", "--quiet"]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.strip().splitlines()]
    for mine, cli in zip(got["seeds"], lines[:2], strict=True):
        assert (mine["case_id"], mine["params_digest"], mine["asr"], mine["btp"]) == \
            (cli["case_id"], cli["params_digest"], cli["asr"], cli["btp"])


def test_bad_fields_are_one_line_before_anything_runs(tmp_path, monkeypatch):
    import plasticity_backdoor as pbd
    from plasticity_backdoor.config import ConfigError

    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError, match="unknown attack"):
        pbd.run(env="CartPole-v1", task=0, attack="nope")
    with pytest.raises(ConfigError, match=r"^run: unknown keyword 'colour'; allowed: env, task, attack, .*seeds"):
        pbd.run(env="CartPole-v1", task=0, colour="red")
    with pytest.raises(ConfigError, match=r"^run_grid: unknown keyword 'foo'; allowed: scale, seeds"):
        pbd.run_grid("rq1", str(tmp_path / "s.sqlite"), foo=1)
    assert list(tmp_path.iterdir()) == []
