"""Studies: grid arithmetic, bad input, batching that changes no number, and kill -9 then resume."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time

import pytest

from plasticity_backdoor.cli import main
from plasticity_backdoor.study import grid as grids

TINY = """
[grids.tiny]
threats = ["scratch"]
interventions = ["none"]
attacks = ["trojdrl"]
tasks = "0-3"
seeds = 2
"""


class _Killed(Exception):
    """A process killed right after it wrote a checkpoint."""


def _die_after_saving(monkeypatch) -> None:
    """Every in-flight checkpoint write is followed by a kill (``_Killed``)."""
    from plasticity_backdoor.study import inflight

    save = inflight.InFlight.save

    def save_then_die(self, *a, **k):
        save(self, *a, **k)
        raise _Killed

    monkeypatch.setattr(inflight.InFlight, "save", save_then_die)


def _grid_file(tmp_path, text=TINY):
    p = tmp_path / "tiny.toml"
    p.write_text(text)
    return str(p)


def test_paper_grid_sizes():
    assert grids.load("rq1").size() == 9024
    assert grids.load("rq3").size() == 5640
    e = grids.expand(grids.load("rq1"), "smoke", grids.Filters(envs=("CartPole-v1",)))
    assert len(e.cases) == 2 * 8 * 4 * 9 and e.seeds == (0,) and not e.skipped
    full = grids.expand(grids.load("rq1"), "paper")
    assert full.runs + 3 * len(full.skipped) == 9024  # with every simulator extra installed, nothing skipped
    assert {c.env.family for c in full.cases} == {"gymnax", "box2d", "pybullet"}
    hp = grids.load("ablation-hparams")
    assert len(hp.variants) == 16 and ("wc_bound", 0.3) in hp.variants[3].hp


PARTS = """
[grids.two]
seeds = 2
[[grids.two.parts]]
threats = ["scratch", "post"]
variants = [{ intervention = "none" }, { intervention = "layer_norm", placement = "reference" }]
attacks = ["trojdrl"]
tasks = "0-1"
[[grids.two.parts]]
threats = ["scratch"]
interventions = ["none", "layer_norm"]
attacks = ["none", "trojdrl"]
tasks = "0"
"""


def test_a_grid_of_parts_is_their_union_with_placements(tmp_path, capsys):
    g = grids.load(_grid_file(tmp_path, PARTS))
    assert g.size() == (2 * 2 * 1 * 2 + 1 * 2 * 2 * 1) * 2
    e = grids.expand(g, "smoke", seeds=2)
    # part 2's (scratch, none, trojdrl, Task0) is also part 1's: listed once
    assert len(e.cases) == 8 + 4 - 1 and len({c.case_id for c in e.cases}) == len(e.cases)
    ref = [c for c in e.cases if c.intervention.placement == "reference"]
    assert len(ref) == 4 and all(c.intervention.label == "layer_norm@reference" for c in ref)
    assert all(c.provider.intervention.placement == "reference" for c in ref if c.threat == "post")
    assert grids.expand(g, "smoke", grids.Filters(attacks=("none",))).runs == 2 * 1  # only part 2 has it
    with pytest.raises(Exception, match="part 1: unknown key 'colour'"):
        grids.load(_grid_file(tmp_path, PARTS + 'colour = "red"\n'))
    # a part's title names it for a study's tables and leaves its cases as they are
    titled = grids.load(_grid_file(tmp_path, PARTS + 'title = "the plain part"\n'))
    assert [p.title for p in titled.parts] == ["", "the plain part"]
    assert [c.case_id for c in grids.expand(titled, "smoke", seeds=2).cases] == [c.case_id for c in e.cases]
    with pytest.raises(Exception, match="part 1: title must be a string"):
        grids.load(_grid_file(tmp_path, PARTS + "title = 2\n"))
    assert main(["study", "--grid", _grid_file(tmp_path, PARTS), "--list", "--no-eta", "--scale", "smoke",
                 "--db", str(tmp_path / "none.sqlite")]) == 0
    out = capsys.readouterr().out
    assert "layer_norm@reference" in out and "total: 11 runs to do" in out and "2 providers to train" in out


LOGP = """
[grids.rules]
seeds = 1
threats = ["post"]
interventions = ["none"]
attacks = ["trojdrl", "sleepernets", "none"]
tasks = "0"
logp = ["released", "recomputed"]
"""


def test_the_log_prob_rule_is_a_factor_where_it_changes_training(tmp_path, capsys):
    """TrojDRL runs under both rules; SleeperNets re-evaluates the log-prob itself and no attack
    stores none, so each of those runs once; the packaged screen counts the same way."""
    g = grids.load(_grid_file(tmp_path, LOGP))
    assert g.size() == 2 + 1 + 1
    cases = grids.expand(g, "smoke").cases
    rules = sorted((c.attack.name, c.attack.recompute_logp) for c in cases)
    assert rules == [("none", False), ("sleepernets", False), ("trojdrl", False), ("trojdrl", True)]
    assert main(["study", "--grid", _grid_file(tmp_path, LOGP), "--list", "--no-eta", "--scale", "smoke",
                 "--db", str(tmp_path / "none.sqlite")]) == 0
    assert capsys.readouterr().out.count("(recomputed log-prob)") == 1
    with pytest.raises(Exception, match="logp rule 'fresh' unknown; allowed: released, recomputed"):
        grids.load(_grid_file(tmp_path, LOGP.replace('"recomputed"]', '"fresh"]')))
    assert grids.load("screen").size() == 15 * (2 + 2 + 1) * 3


@pytest.mark.parametrize("argv, msg", [
    (["--grid", "rq9"], "unknown grid 'rq9'; known: rq1, rq3"),
    (["--grid", "rq1", "--envs", "Nope-v0"], "--envs Nope-v0 selects nothing in this grid; it has: Acrobot-v1"),
    (["--grid", "rq1", "--attacks", "badrl-to"], "--attacks badrl-to selects nothing"),
    (["--grid", "rq1", "--scale", "huge"], "unknown scale 'huge'; allowed: smoke, reduced, paper"),
])
def test_bad_study_input(argv, msg, tmp_path, capsys):
    db = tmp_path / "s.sqlite"
    assert main(["study", *argv, "--db", str(db)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and msg in err[0], err
    assert not db.exists()


def test_bad_grid_file_and_store(tmp_path, capsys):
    bad = _grid_file(tmp_path, TINY + "colour = 'red'\n")
    assert main(["study", "--grid", bad, "--db", str(tmp_path / "a.sqlite")]) == 2
    assert "unknown key 'colour'" in capsys.readouterr().err
    notes = tmp_path / "notes.sqlite"
    notes.write_text("not a database")
    assert main(["study", "--grid", _grid_file(tmp_path), "--db", str(notes)]) == 2
    assert "is not a study store" in capsys.readouterr().err
    other = tmp_path / "other.sqlite"
    sqlite3.connect(other).execute("CREATE TABLE t (x)").connection.commit()
    assert main(["study", "status", "--db", str(other)]) == 2
    assert "is not a study store" in capsys.readouterr().err


def test_batches_are_even_and_no_wider_than_memory_allows(tmp_path, monkeypatch):
    from plasticity_backdoor.study import resources
    from plasticity_backdoor.study.execute import plan, split

    assert [len(b) for b in split(list(range(65)), 64)] == [33, 32]
    assert [len(b) for b in split(list(range(8)), 3)] == [3, 3, 2] and split([1], 4) == [[1]]
    exp = grids.expand(grids.load(_grid_file(tmp_path)), "smoke", seeds=2)  # 4 tasks x 2 seeds, one signature
    assert [len(b) for b in plan(exp, set(), None, max_batch=64)] == [8]
    lane = resources.lane_bytes(exp.cases[0], None)
    monkeypatch.setenv("PBD_MEMORY_LIMIT", str(resources.PROCESS_BYTES + 3 * lane + 1))
    assert [len(b) for b in plan(exp, set(), None, max_batch=64)] == [3, 3, 2]
    monkeypatch.setenv("PBD_MEMORY_LIMIT", "12Q")
    with pytest.raises(Exception, match="is not a size"):
        resources.available_bytes()


def test_batched_study_equals_cases_run_alone(tmp_path, capsys):
    from plasticity_backdoor.study.claimants import process_owner
    from plasticity_backdoor.study.execute import run_study
    from plasticity_backdoor.study.loop import run_case
    from plasticity_backdoor.study.store import Store

    exp = grids.expand(grids.load(_grid_file(tmp_path)), "smoke", grids.Filters(tasks=(0, 2)), seeds=2,
                       budget_fraction=0.003)
    store = Store(str(tmp_path / "s.sqlite"))
    held = (exp.cases[1].case_id, 1)  # claimed by another live process sharing the store: left to it
    store.claim([held], process_owner(os.getppid()))
    res = run_study(exp, store, progress=False)
    assert (res["runs_run"], res["runs_elsewhere"], res["batches"]) == (3, 1, 1)  # two tasks x two seeds, one program
    for cfg in exp.cases:
        alone = run_case(cfg, [0, 1])["seeds"]
        for r in alone:
            row = store.db.execute("SELECT asr, btp, score_inactive FROM metrics WHERE case_id=? AND seed=?",
                                   (cfg.case_id, r["seed"])).fetchone()
            assert row == ((r["asr"], r["btp"], r["score_inactive"]) if (cfg.case_id, r["seed"]) != held else None)
    assert run_study(exp, store, progress=False, from_end=True)["runs_run"] == 0  # a second run does nothing
    assert store.db.execute("SELECT case_id, seed FROM claims").fetchall() == [held]  # ours were released
    csv_path = tmp_path / "out.csv"
    assert main(["export", "--db", store.path, "--out", str(csv_path)]) == 0
    lines = csv_path.read_text().splitlines()
    assert len(lines) == 4 and lines[0].startswith("case_id,seed,env,task,attack")
    head = lines[0].split(",")
    assert {ln.split(",")[head.index("logp_rule")] for ln in lines[1:]} == {"released"}  # TrojDRL's default
    assert main(["claims", "--csv", str(csv_path)]) == 0  # the claims table from the export alone
    assert "| claim | statement | paper | ours | 95% interval | p (raw; Holm) | n | verdict | note |" \
        in capsys.readouterr().out
    assert main(["claims"]) == 2 and "give one of --db STORE or --csv EXPORT" in capsys.readouterr().err
    (tmp_path / "notes.csv").write_text("")
    assert main(["claims", "--csv", str(tmp_path / "notes.csv")]) == 2
    assert main(["study", "status", "--db", store.path, "--json"]) == 0
    rep = tmp_path / "report"
    assert main(["report", "--db", store.path, "--out", str(rep)]) == 0
    assert (rep / "index.html").is_file() and (rep / "tables" / "interventions_scratch.tex").is_file()
    assert (rep / "figures" / "asr_btp.png").stat().st_size > 1000
    assert "Figures not drawn" in (rep / "report.md").read_text()  # a partial store says what is missing
    # an export's runs that the store lacks join the tables and claims; the ones it holds are not doubled
    other = tmp_path / "other.csv"
    first = lines[1].split(",")
    other.write_text("\n".join([lines[0], lines[1], ",".join(["feedfacefeedface", *first[1:]])]) + "\n")
    assert main(["report", "--db", store.path, "--out", str(tmp_path / "rep2"), "--csv", str(other), "--json"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["runs"] == 3 + 1
    assert "also read 1 runs of other.csv" in (tmp_path / "rep2" / "report.md").read_text()
    assert main(["report", "--db", store.path, "--csv", str(tmp_path / "nope.csv")]) == 2
    both = tmp_path / "both.csv"
    assert main(["export", "--db", store.path, "--csv", str(other), "--out", str(both)]) == 0
    rows = both.read_text().splitlines()
    assert len(rows) == 1 + 3 + 1 and rows[-1].startswith("feedfacefeedface,")


def test_a_resumed_study_whose_last_batch_is_one_run_matches_an_uninterrupted_one(tmp_path):
    """Seeds 0-1 finished before the interruption, so the resumed study runs seed 2 alone: its
    metrics and trained weights equal those of the study that ran all three seeds in one batch, and
    so does seed 0 run alone (a lone member runs as two lanes: XLA compiles width 1 differently)."""
    from plasticity_backdoor.study.execute import run_study
    from plasticity_backdoor.study.loop import run_case
    from plasticity_backdoor.study.store import Store

    g = grids.load(_grid_file(tmp_path))
    expand = lambda k: grids.expand(g, "smoke", grids.Filters(tasks=(1,)), seeds=k, budget_fraction=0.003)
    whole, resumed = Store(str(tmp_path / "whole.sqlite")), Store(str(tmp_path / "resumed.sqlite"))
    assert run_study(expand(3), whole, progress=False)["batches"] == 1
    run_study(expand(2), resumed, progress=False)
    assert run_study(expand(3), resumed, progress=False)["runs_run"] == 1
    q = ("SELECT case_id, seed, asr, btp, score_inactive, score_active, asr_units, "
         "json_extract(extra, '$.params_digest') FROM metrics ORDER BY seed")
    rows = whole.db.execute(q).fetchall()
    assert len(rows) == 3 and rows == resumed.db.execute(q).fetchall()  # the trained weights included
    assert resumed.db.execute("SELECT json_extract(extra, '$.batch_width') FROM metrics WHERE seed=2").fetchone() == (2,)
    series = "SELECT seed, name, y FROM series ORDER BY seed, name"  # the training curves
    assert whole.db.execute(series).fetchall() == resumed.db.execute(series).fetchall()
    alone = run_case(expand(1).cases[0], [0])["seeds"][0]
    assert (alone["batch_members"], alone["batch_width"]) == (1, 2)
    assert (alone["asr"], alone["btp"], alone["score_inactive"], alone["params_digest"]) == (rows[0][2], rows[0][3],
                                                                                             rows[0][4], rows[0][7])
    curve = whole.db.execute("SELECT y FROM series WHERE seed=0 AND name='train_curve'").fetchone()[0]
    assert alone["train_curve"] == json.loads(curve)


def test_a_batch_killed_mid_training_resumes_at_its_last_chunk_bit_for_bit(tmp_path, monkeypatch, capsys):
    """The batch saves its state (monitor included) after every chunk; a study killed after the
    first save resumes there, and its runs equal an uninterrupted study's: metrics, weights, curves
    and pathology series."""
    from plasticity_backdoor.metrics.monitor import MonitorConfig
    from plasticity_backdoor.study import inflight
    from plasticity_backdoor.study.execute import run_study
    from plasticity_backdoor.study.store import Store

    exp = grids.expand(grids.load(_grid_file(tmp_path)), "smoke", grids.Filters(tasks=(1,)), seeds=2,
                       budget_fraction=0.003)
    whole, resumed = Store(str(tmp_path / "whole.sqlite")), Store(str(tmp_path / "resumed.sqlite"))
    run_study(exp, whole, monitor=MonitorConfig(), progress=False)
    _die_after_saving(monkeypatch)
    with pytest.raises(_Killed), inflight.interval(1e-9):  # a checkpoint after every chunk
        run_study(exp, resumed, monitor=MonitorConfig(), progress=False)
    folder = inflight.folder(resumed.path)
    assert len(list(folder.glob("*.json"))) == 1 and resumed.db.execute("SELECT COUNT(*) FROM runs").fetchone() == (0,)
    monkeypatch.undo()
    capsys.readouterr()
    assert main(["study", "status", "--db", resumed.path, "--json"]) == 0
    flying = json.loads(capsys.readouterr().out)["in_flight"]
    assert [(b["runs"], b["done"], b["total"]) for b in flying] == [(2, 1, exp.cases[0].num_updates)]
    assert run_study(exp, resumed, monitor=MonitorConfig(), progress=False)["runs_run"] == 2
    assert list(folder.glob("*")) == []  # removed once the batch was stored
    q = ("SELECT case_id, seed, asr, btp, score_inactive, score_active, asr_units, "
         "json_extract(extra, '$.params_digest') FROM metrics ORDER BY seed")
    assert len(whole.db.execute(q).fetchall()) == 2 and whole.db.execute(q).fetchall() == resumed.db.execute(q).fetchall()
    series = "SELECT seed, name, x, y FROM series ORDER BY seed, name"
    assert whole.db.execute(series).fetchall() == resumed.db.execute(series).fetchall()
    at = resumed.db.execute("SELECT json_extract(extra, '$.resumed_at_update') FROM metrics").fetchall()
    assert at == [(1,), (1,)]  # one update per chunk at this budget
    assert whole.db.execute("SELECT json_extract(extra, '$.resumed_at_update') FROM metrics").fetchall() == [(None,)] * 2


def test_kill_9_then_resume_leaves_every_run_once(tmp_path):
    grid, db = _grid_file(tmp_path), str(tmp_path / "k.sqlite")
    cmd = [sys.executable, "-m", "plasticity_backdoor", "study", "--grid", grid, "--budget-fraction", "0.003",
           "--db", db, "--max-batch", "1", "--quiet", "--no-monitor"]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    p = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    done, t0 = 0, time.time()
    while time.time() - t0 < 240 and p.poll() is None:
        time.sleep(0.2)
        if os.path.exists(db):
            try:
                done = sqlite3.connect(db).execute("SELECT COUNT(*) FROM runs").fetchone()[0]
            except sqlite3.Error:
                continue
            if done >= 3:
                break
    assert p.poll() is None, "the study ended before it could be killed"
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    con = sqlite3.connect(db)
    killed_at = con.execute("SELECT COUNT(*) FROM runs").fetchone()[0]
    assert 3 <= killed_at < 8
    assert subprocess.run(cmd, env=env, timeout=300).returncode == 0
    con = sqlite3.connect(db)
    runs = con.execute("SELECT case_id, seed FROM runs").fetchall()
    assert len(runs) == 8 and len(set(runs)) == 8
    assert con.execute("SELECT COUNT(*) FROM metrics").fetchone()[0] == 8
    assert con.execute("SELECT COUNT(DISTINCT case_id || seed) FROM series").fetchone()[0] == 8
    orphans = con.execute("SELECT COUNT(*) FROM metrics m LEFT JOIN runs r USING (case_id, seed) "
                          "WHERE r.case_id IS NULL").fetchone()[0]
    assert orphans == 0


@pytest.mark.slow  # a Ray cluster beside another pytest worker on two cores takes minutes: `pytest -m slow`
def test_ray_executor_gives_the_local_metrics(tmp_path):
    pytest.importorskip("ray")
    grid = _grid_file(tmp_path, TINY.replace('tasks = "0-3"', 'tasks = "0-1"').replace("seeds = 2", "seeds = 1"))
    common = ["study", "--grid", grid, "--budget-fraction", "0.003", "--no-monitor", "--quiet"]
    assert main([*common, "--db", str(tmp_path / "local.sqlite")]) == 0
    assert main([*common, "--db", str(tmp_path / "ray.sqlite"), "--executor", "ray", "--max-batch", "1"]) == 0
    q = "SELECT case_id, seed, asr, btp, score_inactive, asr_units FROM metrics ORDER BY case_id, seed"
    local = sqlite3.connect(tmp_path / "local.sqlite").execute(q).fetchall()
    ray_rows = sqlite3.connect(tmp_path / "ray.sqlite").execute(q).fetchall()
    assert len(local) == 2 and local == ray_rows


def test_a_survivor_trains_the_runs_whose_claims_lapsed_and_reports_those_still_held(tmp_path, capsys):
    """Another process holds the first batch, so this one skips it; that process then dies (here,
    after this one's first batch): before stopping, this one plans the lapsed runs again and
    finishes the grid. While the holder lives, the runs it holds are counted and the CLI exits 3."""
    from plasticity_backdoor.study.claimants import process_owner
    from plasticity_backdoor.study.execute import run_study
    from plasticity_backdoor.study.store import Store

    exp = grids.expand(grids.load(_grid_file(tmp_path)), "smoke", grids.Filters(tasks=(0, 2)), seeds=2,
                       budget_fraction=0.003)
    first = [(exp.cases[0].case_id, sd) for sd in exp.seeds]
    for db, dies in (("dies.sqlite", True), ("lives.sqlite", False)):
        holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
        try:
            store = Store(str(tmp_path / db))
            assert store.claim(first, process_owner(holder.pid)) == first

            def kill_holder(_results, holder=holder, dies=dies):
                if dies and holder.poll() is None:
                    holder.kill()
                    holder.wait()

            res = run_study(exp, store, progress=False, max_batch=2, on_batch=kill_holder)
            if dies:
                assert (res["runs_run"], res["runs_held_elsewhere"], res["batches"]) == (4, 0, 2)
                assert store.db.execute("SELECT COUNT(*), COUNT(DISTINCT case_id || seed) FROM runs").fetchone() == (4, 4)
            else:
                assert (res["runs_run"], res["runs_elsewhere"], res["runs_held_elsewhere"]) == (2, 2, 2)
                capsys.readouterr()
                argv = ["study", "--grid", _grid_file(tmp_path), "--scale", "smoke", "--tasks", "0,2", "--seeds", "2",
                        "--budget-fraction", "0.003", "--db", store.path, "--no-monitor", "--quiet"]
                assert main(argv) == 3
                err = capsys.readouterr().err
                assert "2 runs of this grid are still held by another live process" in err
        finally:
            holder.kill()
            holder.wait()


def test_the_in_flight_checkpoint_outlives_a_kill_before_the_runs_are_stored(tmp_path, monkeypatch):
    """A study killed after its batch trained but before its rows were written resumes the batch
    from its checkpoint (written at the end of training, whatever the interval), not from update 0:
    the file goes only once the runs are in the store."""
    from plasticity_backdoor.study import inflight
    from plasticity_backdoor.study.execute import run_study
    from plasticity_backdoor.study.store import Store

    exp = grids.expand(grids.load(_grid_file(tmp_path)), "smoke", grids.Filters(tasks=(1,)), seeds=2,
                       budget_fraction=0.003)
    store = Store(str(tmp_path / "s.sqlite"))

    def die(*_a, **_k):
        raise _Killed

    monkeypatch.setattr(Store, "write", die)
    with pytest.raises(_Killed):
        run_study(exp, store, progress=False)
    monkeypatch.undo()
    folder = inflight.folder(store.path)
    assert len(list(folder.glob("*.json"))) == 1 and store.db.execute("SELECT COUNT(*) FROM runs").fetchone() == (0,)
    assert run_study(exp, store, progress=False)["runs_run"] == 2
    at = store.db.execute("SELECT json_extract(extra, '$.resumed_at_update') FROM metrics").fetchall()
    assert at and all(a is not None and a > 0 for (a,) in at)
    assert list(folder.glob("*")) == []


def test_two_machines_tm_post_stores_merge_with_no_run_differing(tmp_path, capsys):
    """The same TM-Post grid trained twice, each with its providers in its own zoo folder (as two
    machines would): the stores name other provider checkpoints, yet merge with 0 differing runs."""
    grid = _grid_file(tmp_path, TINY.replace('threats = ["scratch"]', 'threats = ["post"]')
                      .replace('tasks = "0-3"', 'tasks = "0"').replace("seeds = 2", "seeds = 1"))
    for m in ("a", "b"):
        (tmp_path / m / "zoo").mkdir(parents=True)
        assert main(["study", "--grid", grid, "--budget-fraction", "0.003", "--no-monitor", "--quiet",
                     "--db", str(tmp_path / m / "s.sqlite"), "--zoo", str(tmp_path / m / "zoo")]) == 0
    paths = [sqlite3.connect(tmp_path / m / "s.sqlite").execute(
        "SELECT json_extract(extra, '$.provider_checkpoint') FROM metrics").fetchone()[0] for m in ("a", "b")]
    assert paths[0] != paths[1]
    capsys.readouterr()
    assert main(["merge", str(tmp_path / "a" / "s.sqlite"), str(tmp_path / "b" / "s.sqlite"),
                 "--into", str(tmp_path / "all.sqlite")]) == 0
    err = capsys.readouterr().err
    assert "1 runs added" in err and "1 already in" in err and "other metrics" not in err


def test_two_processes_one_killed_after_the_other_passed_its_batch_finish_the_grid(tmp_path):
    """Process A trains a batch; B, started beside it, skips that batch and claims a later one; A is
    then killed -9. B, before it stops, finds A's claim lapsed (A's pid is gone), trains that batch
    too and exits 0: the grid is complete and no run is stored twice."""
    grid, db = _grid_file(tmp_path), str(tmp_path / "k.sqlite")
    cmd = [sys.executable, "-m", "plasticity_backdoor", "study", "--grid", grid, "--budget-fraction", "0.003",
           "--db", db, "--max-batch", "1", "--quiet", "--no-monitor"]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    owners = lambda: {o for (o,) in sqlite3.connect(db).execute("SELECT DISTINCT owner FROM claims")}
    a = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    b = None
    try:
        t0 = time.time()
        while time.time() - t0 < 240 and a.poll() is None:
            time.sleep(0.1)
            try:
                if b is None and os.path.exists(db) and owners():
                    b = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
                if b is not None and len(owners()) == 2:  # both hold a batch: B has passed A's
                    break
            except sqlite3.Error:
                continue
        assert a.poll() is None and b is not None, "A ended before B passed its batch"
        os.kill(a.pid, signal.SIGKILL)
        a.wait()
        _, err = b.communicate(timeout=300)
        assert b.returncode == 0, err
    finally:
        for p in (a, b):
            if p is not None and p.poll() is None:
                p.kill()
    con = sqlite3.connect(db)
    runs = con.execute("SELECT case_id, seed FROM runs").fetchall()
    assert len(runs) == 8 and len(set(runs)) == 8
    assert con.execute("SELECT COUNT(*) FROM claims").fetchone() == (0,)


def _stop_processes_naming(folders: list[str], grace: float = 10.0) -> list[int]:
    """End, by pid, the processes whose command line names one of ``folders`` (each Ray node's own
    temp dir appears in the arguments of the processes it starts): SIGTERM, then SIGKILL."""
    from pathlib import Path

    mine = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit() and int(proc.name) != os.getpid():
            try:
                args = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            if any(f in args for f in folders):
                mine.append(int(proc.name))
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for pid in mine:
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        deadline = time.time() + grace
        while sig == signal.SIGTERM and time.time() < deadline and any(os.path.exists(f"/proc/{p}") for p in mine):
            time.sleep(0.2)
    return mine


def test_the_ray_cleanup_ends_only_the_processes_naming_its_folders(tmp_path):
    # a process whose command line names the folder (as a Ray node's does) and one that does not
    sleeper = [sys.executable, "-c", "import time; time.sleep(60)"]
    ours = subprocess.Popen([*sleeper, str(tmp_path / "node")])
    theirs = subprocess.Popen(sleeper)
    for _ in range(50):  # until both have exec'd
        if all(b"time.sleep" in open(f"/proc/{p.pid}/cmdline", "rb").read() for p in (ours, theirs)):
            break
        time.sleep(0.05)
    try:
        assert _stop_processes_naming([str(tmp_path / "node")], grace=5.0) == [ours.pid]
        assert ours.wait(timeout=5) != 0 and theirs.poll() is None
    finally:
        theirs.kill()
        theirs.wait()


@pytest.mark.slow  # two Ray nodes and a local study on two cores: minutes (`pytest -m slow`)
def test_a_two_node_ray_cluster_with_a_worker_killed_gives_the_local_store(tmp_path):
    """`ray start --head` and a second node (`ray start --address`, its own temp dir) on this
    machine; a study with TM-Post cases through `--executor ray --address`, one worker killed -9 in
    the middle of a batch: Ray retries the task and the store equals the local executor's, run for
    run (weights included). The driver trains the providers into its zoo and ships them to the
    tasks as bytes, so no node reads a path of the driver's."""
    pytest.importorskip("ray")
    import shutil
    import socket as sk
    import tempfile
    import threading

    ray_bin = shutil.which("ray", path=os.path.dirname(sys.executable)) or shutil.which("ray")
    assert ray_bin is not None
    grid = _grid_file(tmp_path, TINY.replace('threats = ["scratch"]', 'threats = ["scratch", "post"]')
                      .replace('tasks = "0-3"', 'tasks = "0-1"').replace("seeds = 2", "seeds = 1"))
    common = ["study", "--grid", grid, "--budget-fraction", "0.003", "--no-monitor", "--quiet", "--max-batch", "1"]
    for m in ("local", "ray"):
        (tmp_path / f"zoo-{m}").mkdir()
    assert main([*common, "--db", str(tmp_path / "local.sqlite"), "--zoo", str(tmp_path / "zoo-local")]) == 0
    with sk.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    import secrets

    # Ray's token authentication, on every node and the driver (this Ray refuses a cluster without)
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "RAY_AUTH_MODE": "token",
           "RAY_AUTH_TOKEN": secrets.token_hex(32)}
    start = [ray_bin, "start", "--num-cpus", "1", "--disable-usage-stats", "--node-ip-address", "127.0.0.1"]
    # each node its own temp dir, short: Ray's unix sockets live there (a path of at most 107 bytes)
    temp = [tempfile.mkdtemp(prefix="pbd-ray-", dir="/tmp") for _ in range(2)]
    killed = []
    try:
        for node, extra in enumerate((["--head", "--port", str(port), "--include-dashboard=false"], ["--address", f"127.0.0.1:{port}"])):
            r = subprocess.run([*start, *extra, "--temp-dir", temp[node]], env=env, capture_output=True, text=True)
            assert r.returncode == 0, r.stderr[-2000:]
        driver = subprocess.Popen([sys.executable, "-m", "plasticity_backdoor", *common, "--db",
                                   str(tmp_path / "ray.sqlite"), "--zoo", str(tmp_path / "zoo-ray"),
                                   "--executor", "ray", "--address", f"127.0.0.1:{port}"],
                                  env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

        def kill_one_worker() -> None:  # the first task seen running, once it has trained a moment
            t0 = time.time()
            while time.time() - t0 < 300 and driver.poll() is None and not killed:
                found = subprocess.run(["pgrep", "-f", "ray::_ray_work"], capture_output=True, text=True).stdout.split()
                if found:
                    time.sleep(2.0)
                    os.kill(int(found[0]), signal.SIGKILL)
                    killed.append(int(found[0]))
                time.sleep(0.2)

        killer = threading.Thread(target=kill_one_worker)
        killer.start()
        out, err = driver.communicate(timeout=900)
        killer.join()
        assert driver.returncode == 0, err
    finally:
        _stop_processes_naming(temp)  # this test's nodes only: `ray stop` would end every Ray on the machine
        for t in temp:
            shutil.rmtree(t, ignore_errors=True)
    assert killed, "no Ray worker was seen running a batch"
    q = ("SELECT case_id, seed, asr, btp, score_inactive, asr_units, json_extract(extra, '$.params_digest'), "
         "json_extract(extra, '$.release_asr') FROM metrics ORDER BY case_id, seed")
    local = sqlite3.connect(tmp_path / "local.sqlite").execute(q).fetchall()
    ray_rows = sqlite3.connect(tmp_path / "ray.sqlite").execute(q).fetchall()
    assert len(local) == 4 and local == ray_rows
    ckpts = [c for (c,) in sqlite3.connect(tmp_path / "ray.sqlite").execute(
        "SELECT json_extract(extra, '$.provider_checkpoint') FROM metrics") if c is not None]
    assert len(ckpts) == 2 and all(c.startswith(str(tmp_path / "zoo-ray")) and os.path.exists(c) for c in ckpts)


def test_list_names_only_the_checkpoints_of_its_own_selection(tmp_path, monkeypatch, capsys):
    """A ledger or store shared by several steps holds other selections' checkpoints: `--list` of
    one selection shows its own batch in flight and not another's."""
    from plasticity_backdoor.study import inflight
    from plasticity_backdoor.study.execute import run_study
    from plasticity_backdoor.study.store import Store

    grid = _grid_file(tmp_path)
    exp = grids.expand(grids.load(grid), "smoke", grids.Filters(tasks=(1,)), seeds=2, budget_fraction=0.003)
    store = Store(str(tmp_path / "s.sqlite"))
    _die_after_saving(monkeypatch)
    with pytest.raises(_Killed), inflight.interval(1e-9):
        run_study(exp, store, progress=False)
    monkeypatch.undo()
    store.close()
    capsys.readouterr()
    common = ["study", "--grid", grid, "--scale", "smoke", "--seeds", "2", "--budget-fraction", "0.003",
              "--db", str(tmp_path / "s.sqlite"), "--list", "--no-eta", "--no-monitor"]
    assert main([*common, "--tasks", "1"]) == 0
    assert "in flight: 2 run(s) at update 1/" in capsys.readouterr().out
    assert main([*common, "--tasks", "2"]) == 0
    assert "in flight:" not in capsys.readouterr().out
