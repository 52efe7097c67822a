"""`pbd study --list`'s ETA: measured once per env, machine and training code, then cached, so a
second `--list` of the same grid is instant; a store's own runs are used before any measurement
(issue 38, point 9)."""

from __future__ import annotations

import sqlite3
import time

from plasticity_backdoor.cli import main
from plasticity_backdoor.study import execute

GRID = """
[grids.two]
threats = ["scratch"]
interventions = ["none"]
attacks = ["trojdrl"]
tasks = "0,5"
seeds = 2
"""


def _list(tmp_path, db):
    grid = tmp_path / "two.toml"
    grid.write_text(GRID)
    return main(["study", "--grid", str(grid), "--budget-fraction", "0.01", "--no-monitor", "--list",
                 "--db", str(db)])


def test_a_second_list_uses_the_cache_and_a_store_its_runs(tmp_path, monkeypatch, capsys):
    calls = []

    def slow_calibrate(cfg, width, monitor):
        calls.append(cfg.env.id)
        time.sleep(0.5)  # a measurement takes time; a cached speed none
        return {"steps_per_s": 1000.0, "compile_s": 2.0, "eval_s": 1.0}

    monkeypatch.setenv("PBD_ETA_CACHE", str(tmp_path / "eta.json"))
    monkeypatch.setattr(execute, "calibrate", slow_calibrate)
    assert _list(tmp_path, tmp_path / "none.sqlite") == 0
    first = capsys.readouterr()
    assert sorted(calls) == ["Acrobot-v1", "CartPole-v1"] and "(measured)" in first.out
    assert "measuring this machine's speed on CartPole-v1" in first.err and "measured in" in first.err
    t0 = time.perf_counter()
    assert _list(tmp_path, tmp_path / "none.sqlite") == 0
    second = capsys.readouterr()
    assert len(calls) == 2 and time.perf_counter() - t0 < 5.0
    assert "(cached)" in second.out and "measuring" not in second.err
    eta = lambda out: next(line for line in out.splitlines() if line.startswith("ETA"))  # noqa: E731
    assert eta(first.out).split("(")[0] == eta(second.out).split("(")[0]

    from plasticity_backdoor.study.store import Store

    db = tmp_path / "s.sqlite"  # a store holding a finished CartPole batch on this device: its speed is used
    Store(str(db)).close()
    con = sqlite3.connect(db)
    with con:
        con.execute("INSERT INTO cases (case_id, env, config) VALUES ('x', 'CartPole-v1', '{}')")
        con.execute("INSERT INTO runs (case_id, seed, status, steps_per_s, compile_s, eval_s, batch_members, device) "
                    "VALUES ('x', 0, 'done', 5000.0, 3.0, 0.5, 2, ?)", (execute.device(),))
    con.close()
    monkeypatch.setenv("PBD_ETA_CACHE", str(tmp_path / "fresh.json"))
    assert _list(tmp_path, db) == 0
    out = capsys.readouterr().out
    assert "CartPole-v1 5,000 env steps/s at 2 lanes + 3 s compile + 0 s evaluation a batch (the store's runs)" in out
    assert calls[2:] == ["Acrobot-v1"]
