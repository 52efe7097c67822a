"""`pbd export --tensorboard DIR`: a real store's runs read back from their event files equal the store."""

from __future__ import annotations

import json
import sqlite3
import sys

import numpy as np
import pytest

from plasticity_backdoor.cli import main

pytest.importorskip("tensorboardX")
event_accumulator = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")

# the program test_study's resume test compiles (one case, two seeds, monitored): a warm cache shares it
GRID = """
[grids.tiny]
threats = ["scratch"]
interventions = ["none"]
attacks = ["trojdrl"]
tasks = "0-3"
seeds = 2
"""


def _read(folder):
    acc = event_accumulator.EventAccumulator(str(folder), size_guidance={event_accumulator.SCALARS: 0})
    acc.Reload()
    return acc


def _f32(xs):
    return np.asarray(xs, dtype=np.float32)


def test_export_tensorboard_equals_the_store(tmp_path, monkeypatch, capsys):
    grid = tmp_path / "tiny.toml"
    grid.write_text(GRID)
    db = tmp_path / "s.sqlite"
    assert main(["study", "--grid", str(grid), "--scale", "smoke", "--tasks", "1", "--seeds", "2",
                 "--budget-fraction", "0.003", "--quiet", "--db", str(db)]) == 0
    tb = tmp_path / "tb"

    # bad input: one line, exit 2, nothing written
    capsys.readouterr()
    assert main(["export", "--db", str(tmp_path / "none.sqlite"), "--tensorboard", str(tb)]) == 2
    assert "does not exist" in capsys.readouterr().err
    notes = tmp_path / "notes.txt"
    notes.write_text("mine")
    assert main(["export", "--db", str(db), "--tensorboard", str(notes)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "is not a directory" in err and notes.read_text() == "mine"
    with monkeypatch.context() as m:
        m.setitem(sys.modules, "tensorboardX", None)  # the extra not installed
        assert main(["export", "--db", str(db), "--tensorboard", str(tb)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pip install -e '.[tensorboard]'" in err
    assert not tb.exists() and not (tmp_path / "s.csv").exists()

    # --tensorboard alone: the event files, no table
    assert main(["export", "--db", str(db), "--tensorboard", str(tb)]) == 0
    assert "2 runs -> " in capsys.readouterr().err and not (tmp_path / "s.csv").exists()
    con = sqlite3.connect(db)
    (case_id, config), = con.execute("SELECT case_id, config FROM cases").fetchall()
    config = json.loads(config)
    per = config["ppo"]["num_envs"] * config["ppo"]["num_steps"]
    updates = config["total_timesteps"] // per
    folders = sorted(p.relative_to(tb).as_posix() for p in tb.glob("*/*"))
    assert folders == [f"CartPole-v1/scratch-trojdrl-none-Task1-{case_id[:8]}-seed{s}" for s in (0, 1)]

    for seed in (0, 1):
        acc = _read(tb / folders[seed])
        assert len(list((tb / folders[seed]).glob("events.out.tfevents.*"))) == 1
        tags = set(acc.Tags()["scalars"])
        # the training return: the store's subsampled curve at its updates' env steps
        curve = json.loads(con.execute("SELECT y FROM series WHERE case_id=? AND seed=? AND name='train_curve'",
                                       (case_id, seed)).fetchone()[0])
        got = acc.Scalars("train/return")
        stride = max(1, updates // 50)
        assert len(curve) >= 2 and [e.step for e in got] == [(k * stride + 1) * per for k in range(len(curve))]
        np.testing.assert_array_equal(_f32([e.value for e in got]), _f32(curve))
        # every monitored pathology, at its sampled updates
        series = con.execute("SELECT name, x, y FROM series WHERE case_id=? AND seed=? AND name LIKE 'pathology/%'",
                             (case_id, seed)).fetchall()
        assert series and {n for n, _, _ in series} == {t for t in tags if t.startswith("pathology/")}
        for name, x, y in series:
            got = acc.Scalars(name)
            assert [e.step for e in got] == [u * per for u in json.loads(x)]
            np.testing.assert_array_equal(_f32([e.value for e in got]), _f32(json.loads(y)))
        # the final metrics and the poisoning counters, once, at the last step
        asr, btp, rate, extra = con.execute("SELECT asr, btp, poisoning_rate, extra FROM metrics "
                                            "WHERE case_id=? AND seed=?", (case_id, seed)).fetchone()
        extra = json.loads(extra)
        for tag, want in (("final/asr", asr), ("final/btp", btp), ("poisoning/poisoning_rate", rate),
                          ("poisoning/poisoned_steps", extra["poisoned_steps"]),
                          ("poisoning/tampered_transitions", extra["tampered_transitions"])):
            (e,) = acc.Scalars(tag)
            assert e.step == updates * per and np.float32(e.value) == np.float32(want), tag
        assert not {t for t in tags if t.startswith("release/")}  # a scratch run has no release: none invented
        text = acc.Tensors("config/text_summary")[0].tensor_proto.string_val[0].decode()
        assert json.loads(text.removeprefix("```json\n").removesuffix("\n```")) == config

    # with --out the table too; exporting again replaces each run's event files
    csv_path = tmp_path / "runs.csv"
    assert main(["export", "--db", str(db), "--tensorboard", str(tb), "--out", str(csv_path)]) == 0
    assert len(csv_path.read_text().splitlines()) == 1 + 2
    assert all(len(list((tb / f).glob("events.out.tfevents.*"))) == 1 for f in folders)
    assert len(_read(tb / folders[0]).Scalars("train/return")) == len(curve)
