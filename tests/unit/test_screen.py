"""The task screen's rule on hand-made runs (analysis/screen.py)."""

from __future__ import annotations

import pytest

from plasticity_backdoor.analysis import screen


def _runs(task, clean, cells):
    out = []
    for (attack, threat, rule), values in cells.items():
        for seed, asr in enumerate(values):
            out.append({"env": "CartPole-v1", "task": task, "intervention": "none", "attack": attack, "threat": threat,
                        "logp_rule": rule, "seed": seed, "asr": asr, "btp": 1.0,
                        "release_asr": clean[seed] if threat == "post" else ""})
    return out


@pytest.mark.parametrize("clean, asr, want", [
    (0.0, 0.5, "measurable"), (0.2, 0.31, "measurable"), (0.25, 0.5, "saturated"), (0.0, 0.95, "saturated"),
    (0.1, 0.19, "not implanting"), (0.0, 0.0, "not implanting")])
def test_cell_rule(clean, asr, want):
    assert screen.cell_class(clean, asr) == want


def test_a_task_is_measurable_when_any_cell_is_and_saturated_before_not_implanting():
    tro = ("trojdrl", "scratch", "released")
    post = ("trojdrl", "post", "released")
    fresh = ("trojdrl", "post", "recomputed")
    rows = screen.screen(
        _runs(0, [0.0, 0.0, 0.0], {tro: [1.0, 1.0, 0.99], post: [0.0, 0.0, 0.0], fresh: [0.0, 1.0, 1.0]})
        + _runs(1, [1.0, 1.0, 1.0], {tro: [1.0] * 3, post: [1.0] * 3})
        + _runs(2, [0.0, 0.1, 0.05], {tro: [0.1, 0.0, 0.05], post: [0.97] * 3})
        + _runs(3, [0.0, 0.1, 0.05], {tro: [0.1, 0.0, 0.05], post: [0.05] * 3}))
    assert [r["task"] for r in rows] == [0, 1, 2, 3]
    assert [r["class"] for r in rows] == ["measurable", "saturated", "saturated", "not implanting"]
    assert rows[0]["cells"][fresh]["class"] == "measurable" and rows[0]["cells"][tro]["class"] == "saturated"
    assert rows[0]["clean_asr"] == 0.0 and rows[1]["clean_asr"] == 1.0
    assert "| Task0 | CartPole-v1 | 0.000 |" in screen.table_markdown(rows)


def test_an_old_export_without_the_rule_column_reads_as_released_and_sleepernets_as_recomputed():
    runs = _runs(0, [0.0], {("trojdrl", "post", ""): [0.5], ("sleepernets", "post", ""): [0.5]})
    cells = screen.screen(runs)[0]["cells"]
    assert set(cells) == {("trojdrl", "post", "released"), ("sleepernets", "post", "recomputed")}


def test_pbd_screen_reads_an_export_and_refuses_what_is_not_one(tmp_path, capsys):
    import csv

    from plasticity_backdoor.cli import main

    runs = _runs(10, [0.0, 0.0, 0.0], {("trojdrl", "post", "released"): [0.5, 0.4, 0.6]})
    path = tmp_path / "screen.csv"
    cols = ["case_id", "seed", "env", "task", "attack", "intervention", "threat", "asr", "btp", "release_asr",
            "logp_rule"]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for i, r in enumerate(runs):
            w.writerow([f"c{i}", *(r[k] for k in cols[1:])])
    assert main(["screen", "--csv", str(path), "--out", str(tmp_path / "out")]) == 0
    assert "| Task10 | CartPole-v1 | 0.000 | 0.500 (measurable) | **measurable** |" in capsys.readouterr().out
    assert (tmp_path / "out" / "screen.png").stat().st_size > 1000 and (tmp_path / "out" / "screen.csv").is_file()
    assert main(["screen", "--csv", str(tmp_path / "nope.csv")]) == 2
    assert main(["screen"]) == 2 and "give one of --db STORE or --csv EXPORT" in capsys.readouterr().err


def test_diverged_runs_are_left_out_of_their_cell():
    cell = ("sleepernets", "post", "recomputed")
    runs = _runs(12, [0.7, 0.7, 0.7], {cell: [0.0, 0.0, 0.9], ("trojdrl", "post", "released"): [0.9] * 3})
    runs[0]["diverged_at"] = 7
    runs[1]["btp"] = ""  # an export from before the field: no BTP
    row = screen.screen(runs)[0]
    assert row["cells"][cell]["seeds"] == [0.9] and row["cells"][cell]["diverged"] == 2
    everyone = _runs(13, [0.0] * 3, {cell: [0.0] * 3})
    for r in everyone:
        r["diverged_at"] = 3
    got = screen.screen(everyone)[0]
    assert got["cells"][cell]["class"] == "diverged" and got["class"] == "diverged"
    assert "diverged, 3 of 3 seeds diverged" in screen.table_markdown([got])
