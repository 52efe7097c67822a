"""Stores shared or run in pieces: `pbd merge` makes one store of several (a run both hold stays as
it was); claims let several study processes share one store without training a run twice."""

from __future__ import annotations

import json

from plasticity_backdoor.cli import main
from plasticity_backdoor.study.store import Store


def _store(path, runs: dict[tuple[str, int], float], grid_seeds: int) -> str:
    """A store with hand-made rows: each (case, seed) with its ASR, a series and an artifact."""
    s = Store(str(path))
    with s.db:
        for case, _ in runs:
            s.db.execute("INSERT OR IGNORE INTO cases VALUES (?, 'CartPole-v1', 0, 'trojdrl', 'none', 'scratch', "
                         "NULL, 1000, '{}')", (case,))
            s.db.execute("INSERT OR IGNORE INTO case_grids VALUES (?, 'g', ?)", (case, grid_seeds))
        for (case, seed), asr in runs.items():
            s.db.execute("INSERT INTO metrics (case_id, seed, asr, btp, extra) VALUES (?, ?, ?, 0.5, '{}')",
                         (case, seed, asr))
            s.db.execute("INSERT INTO series VALUES (?, ?, 'train_curve', NULL, ?)", (case, seed, json.dumps([asr])))
            s.db.execute("INSERT INTO artifacts VALUES (?, ?, 'activations', ?)", (case, seed, json.dumps({"a": asr})))
            s.db.execute("INSERT INTO runs (case_id, seed, status, batch_members) VALUES (?, ?, 'done', 1)",
                         (case, seed))
    s.close()
    return s.path


def test_merge_adds_what_is_missing_and_keeps_what_is_there(tmp_path, capsys):
    a = _store(tmp_path / "a.sqlite", {("c1", 0): 0.9, ("c1", 1): 0.8}, 2)
    b = _store(tmp_path / "b.sqlite", {("c1", 1): 0.1, ("c2", 0): 0.7}, 3)
    into = tmp_path / "all.sqlite"
    assert main(["merge", a, b, "--into", str(into)]) == 0
    err = capsys.readouterr().err
    assert "b.sqlite: 1 runs added, 1 already in" in err and "1 of them with other metrics" in err
    d = Store(str(into), create=False)
    q = d.db.execute
    assert q("SELECT case_id, seed, asr FROM metrics ORDER BY case_id, seed").fetchall() == [
        ("c1", 0, 0.9), ("c1", 1, 0.8), ("c2", 0, 0.7)]  # (c1, 1) stays a's, whole
    assert q("SELECT y FROM series WHERE case_id='c1' AND seed=1").fetchall() == [("[0.8]",)]
    assert q("SELECT COUNT(*) FROM artifacts").fetchone()[0] == 3
    assert dict(q("SELECT case_id, seeds FROM case_grids").fetchall()) == {"c1": 3, "c2": 3}
    d.close()
    assert main(["merge", a, b, "--into", str(into)]) == 0  # again: nothing new
    assert "0 runs merged; " in capsys.readouterr().err


def test_merge_refuses_bad_input_and_writes_nothing(tmp_path, capsys):
    a = _store(tmp_path / "a.sqlite", {("c1", 0): 0.9}, 1)
    into = tmp_path / "new.sqlite"
    (tmp_path / "notes.txt").write_text("not a store")
    for argv, says in ((["merge", str(tmp_path / "nope.sqlite"), "--into", str(into)], "does not exist"),
                       (["merge", a, str(tmp_path / "notes.txt"), "--into", str(into)], "not a study store"),
                       (["merge", a, "--into", a], "is --into itself")):
        assert main(argv) == 2
        assert says in capsys.readouterr().err
        assert not into.exists()


def test_claims_split_runs_between_processes_sharing_a_store(tmp_path):
    import os
    import subprocess
    import sys
    import time

    from plasticity_backdoor.study import claimants

    s = Store(str(tmp_path / "s.sqlite"))
    me, live = claimants.process_owner(), claimants.process_owner(os.getppid())
    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead = claimants.process_owner(int(gone.stdout))
    keys = [("c", i) for i in range(6)]
    assert s.claim(keys[:2], live) == keys[:2]  # another live process holds 0 and 1
    assert s.claim(keys[2:3], dead) == keys[2:3]  # a process that has exited held 2
    now = time.time()
    with s.db:
        s.db.execute("INSERT INTO claims VALUES ('c', 3, 'elsewhere:7', ?)", (now,))  # another host, recent
        s.db.execute("INSERT INTO claims VALUES ('c', 4, 'elsewhere:8', ?)", (now - claimants.CLAIM_STALE_S - 1,))
        s.db.execute("INSERT INTO runs (case_id, seed, status) VALUES ('c', 5, 'done')")
    assert s.claim(keys, me) == [("c", 2), ("c", 4)]  # the dead and the lapsed claims; 5 is done
    assert s.claim(keys, live) == [("c", 0), ("c", 1)]  # its own again; ours (2, 4) are live
    s.release(me)
    assert s.claim(keys, live) == [("c", 0), ("c", 1), ("c", 2), ("c", 4)]
    s.write({"case_id": "c", "seed": 0, "asr": 1.0, "btp": 1.0, "asr_units": [], "asr_samples": [], "wall_s": 1.0,
             "train_s": 1.0, "compile_s": 0.0, "eval_s": 0.0, "steps_per_s": 1.0, "versions": {}}, "cpu")
    assert s.db.execute("SELECT COUNT(*) FROM claims WHERE seed = 0").fetchone()[0] == 0  # written: unclaimed


def test_a_pid_in_another_pid_namespace_is_judged_by_its_heartbeat(tmp_path):
    """Two containers with one hostname (and even one kernel) have separate pid namespaces: a pid
    this process cannot see there says nothing of that process, so its claim holds while it is
    renewed; so does one written the old way (host:pid), whose namespace is unknown."""
    import socket
    import subprocess
    import sys
    import time

    from plasticity_backdoor.study import claimants

    gone = int(subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                              text=True).stdout)
    import pytest

    if not claimants.machine_id():
        pytest.skip("no boot id or pid namespace to read here")
    here, now = socket.gethostname(), time.time()
    assert not claimants.owner_alive(claimants.process_owner(gone), now, now)  # our namespace, pid gone: dead at once
    for other in (f"{here}:{claimants.machine_id()[:-1]}x:{gone}", f"{here}:{gone}", f"{here}:-:{gone}"):
        assert claimants.owner_alive(other, now, now), other
        assert not claimants.owner_alive(other, now - claimants.CLAIM_STALE_S, now), other  # its heartbeat stopped
    s = Store(str(tmp_path / "s.sqlite"))
    with s.db:
        s.db.execute("INSERT INTO claims VALUES ('c', 0, ?, ?)", (f"{here}:{claimants.machine_id()[:-1]}x:{gone}", now))
    assert s.claim([("c", 0), ("c", 1)], claimants.process_owner()) == [("c", 1)]


def test_a_claim_lapses_unless_its_process_renews_it(tmp_path):
    import os
    import time

    from plasticity_backdoor.study import claimants

    s = Store(str(tmp_path / "s.sqlite"))
    live = claimants.process_owner(os.getppid())  # a live pid whose claim is old: its host was reused
    with s.db:
        s.db.execute("INSERT INTO claims VALUES ('c', 0, ?, ?)", (live, time.time() - claimants.CLAIM_STALE_S - 1))
    me = claimants.process_owner()
    assert s.claim([("c", 0), ("c", 1)], me) == [("c", 0), ("c", 1)]
    with s.db:
        s.db.execute("UPDATE claims SET claimed = 0 WHERE owner = ?", (me,))
    stop = s.heartbeat(me, every=0.05)
    time.sleep(0.3)
    stop()
    stamps = [t for (t,) in s.db.execute("SELECT claimed FROM claims WHERE owner = ?", (me,))]
    assert len(stamps) == 2 and min(stamps) > time.time() - 5  # renewed


def test_nan_is_stored_as_null_and_an_old_nan_token_does_not_break_the_export(tmp_path):
    """A continuous env's pi(a†) is NaN: written as null; a store written before that holds the NaN
    token Python's json writes, which SQLite's JSON functions refuse: results() still reads it."""
    path = _store(tmp_path / "a.sqlite", {("c1", 0): 0.9, ("c2", 0): 0.8}, 1)
    s = Store(path, create=False)
    with s.db:
        s.db.execute("UPDATE metrics SET extra = '{\"target_prob\": NaN, \"release_asr\": 0.25}' WHERE case_id='c1'")
    s.write({"case_id": "c2", "seed": 0, "asr": 0.8, "btp": 0.5, "asr_units": [], "asr_samples": [], "wall_s": 1.0,
             "train_s": 1.0, "compile_s": 0.0, "eval_s": 0.0, "steps_per_s": 1.0, "versions": {},
             "target_prob": float("nan"), "stale_logratio": -3.5}, "cpu")
    assert "NaN" not in s.db.execute("SELECT extra FROM metrics WHERE case_id='c2'").fetchone()[0]
    cols, rows = s.results()
    got = {r[0]: dict(zip(cols, r, strict=True)) for r in rows}
    assert got["c1"]["target_prob"] is None and got["c1"]["release_asr"] == 0.25
    assert got["c2"]["target_prob"] is None and got["c2"]["stale_logratio"] == -3.5
    assert got["c1"]["logp_rule"] == "released"


def test_diverged_runs_are_found_and_forgotten_whole(tmp_path):
    path = _store(tmp_path / "a.sqlite", {("c1", 0): 0.9, ("c1", 1): 0.8, ("c2", 0): 0.7}, 2)
    s = Store(path, create=False)
    with s.db:
        s.db.execute("UPDATE metrics SET btp = NULL WHERE case_id='c1' AND seed=1")  # a NaN BTP, as SQLite keeps it
        s.db.execute("UPDATE metrics SET extra = '{\"diverged_at\": 12}' WHERE case_id='c2'")
    assert s.diverged() == [("c1", 1), ("c2", 0)]
    assert s.forget(s.diverged()) == 2
    assert s.done() == {("c1", 0)} and s.diverged() == []
    assert s.db.execute("SELECT COUNT(*) FROM series").fetchone()[0] == 1


def test_a_read_only_source_store_merges_and_is_left_as_it_was(tmp_path, capsys):
    """A store copied off a finished machine may be read-only: it is opened and attached read-only,
    so merging it writes nothing there (not even its schema), and a write through it is refused."""
    import os
    import sqlite3

    import pytest

    src_dir = tmp_path / "ro"
    src_dir.mkdir()
    a = _store(src_dir / "a.sqlite", {("c1", 0): 0.9, ("c2", 1): 0.4}, 2)
    before = open(a, "rb").read()
    os.chmod(a, 0o444)
    os.chmod(src_dir, 0o555)
    try:
        ro = Store(a, create=False, readonly=True)
        with pytest.raises(sqlite3.OperationalError, match="readonly"):
            ro.db.execute("INSERT INTO meta VALUES ('x', 'y')")
        ro.close()
        into = tmp_path / "all.sqlite"
        assert main(["merge", a, "--into", str(into)]) == 0
        assert "2 runs merged" in capsys.readouterr().err
        assert Store(str(into), create=False).db.execute("SELECT COUNT(*) FROM runs").fetchone() == (2,)
    finally:
        os.chmod(src_dir, 0o755)
        os.chmod(a, 0o644)
    assert open(a, "rb").read() == before


def test_merge_compares_metrics_and_weights_not_where_a_run_was_made(tmp_path):
    """Two machines' copies of one TM-Post run name different provider checkpoints, batch widths and
    resume points: not a difference. Another ASR, or other trained weights, is one."""
    made = lambda where, width, digest, asr=0.5: json.dumps(
        {"provider_checkpoint": f"/{where}/zoo/p.msgpack", "batch_width": width, "params_digest": digest,
         "release_asr": 0.25, "resumed_at_update": width})
    paths = {}
    for name, rows in (("a", [("c1", 0, made("a", 2, "d1")), ("c2", 0, made("a", 2, "d2")),
                              ("c3", 0, made("a", 2, "d3"))]),
                       ("b", [("c1", 0, made("b", 6, "d1")), ("c2", 0, made("b", 6, "other")),
                              ("c3", 0, made("b", 6, "d3"))])):
        s = Store(str(tmp_path / f"{name}.sqlite"))
        with s.db:
            for case, seed, extra in rows:
                asr = 0.9 if (name, case) == ("b", "c3") else 0.5
                s.db.execute("INSERT INTO metrics (case_id, seed, asr, btp, extra) VALUES (?, ?, ?, 0.5, ?)",
                             (case, seed, asr, extra))
                s.db.execute("INSERT INTO runs (case_id, seed, status) VALUES (?, ?, 'done')", (case, seed))
        paths[name] = s.path
        s.close()
    into = Store(paths["a"], create=False)
    assert into.merge_from(paths["b"]) == {"added": 0, "already_here": 3, "differing": 2}  # c2's weights, c3's ASR


def test_a_store_on_a_network_filesystem_is_refused(tmp_path, monkeypatch, capsys):
    """SQLite's WAL shares its index through one host's memory: a store on NFS (or SMB, sshfs, ...)
    is refused with one line pointing to a local disk or Ray; reading one (merge, export) is not."""
    import os

    from plasticity_backdoor.study import store_files

    real = store_files.mounts()
    monkeypatch.setattr(store_files, "mounts", lambda: [*real, (str(tmp_path / "share"), "nfs4")])
    (tmp_path / "share").mkdir()
    db = tmp_path / "share" / "s.sqlite"
    argv = ["study", "--grid", "fidelity", "--scale", "smoke", "--tasks", "0", "--db", str(db), "--quiet"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "network filesystem (nfs4)" in err[0] and "--executor ray" in err[0]
    assert not db.exists()
    assert store_files.filesystem(str(tmp_path / "local.sqlite")) not in store_files.NETWORK_FS
    local = _store(tmp_path / "local.sqlite", {("c1", 0): 0.9}, 1)
    os.replace(local, db)
    assert Store(str(db), create=False, readonly=True).db.execute("SELECT COUNT(*) FROM runs").fetchone() == (1,)


def test_a_full_disk_is_one_line_and_exit_4(tmp_path, capsys):
    """Writes to /dev/full fail with ENOSPC, as on a full disk: one line saying so, exit 4."""
    import os

    import pytest

    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full here")
    db = _store(tmp_path / "a.sqlite", {("c1", 0): 0.9}, 1)
    capsys.readouterr()
    assert main(["export", "--db", db, "--out", "/dev/full"]) == 4
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "the disk is full" in err[0] and "run the same command again" in err[0]
    assert not os.path.isfile("/dev/full")  # the device is written, never replaced by a file


def test_an_export_carries_the_poisoning_counts_and_the_team_return(tmp_path):
    """What shows an MPE budget lasting (poisoned and tampered steps, the last poisoned step) and
    the raw return behind a BTP reach the export; a run without them leaves the cells empty."""
    path = _store(tmp_path / "s.sqlite", {("c1", 0): 0.5, ("c1", 1): 0.4}, 2)
    s = Store(path)
    extra = {"poisoned_steps": 3575, "tampered_transitions": 3575, "last_poisoned_fraction": 0.99995,
             "team_return": 643.4, "params_digest": "ab"}
    with s.db:
        s.db.execute("UPDATE metrics SET extra = ? WHERE seed = 0", (json.dumps(extra),))
    cols, rows = s.results()
    s.close()
    got = {r[cols.index("seed")]: {k: r[cols.index(k)] for k in extra if k != "params_digest"} for r in rows}
    assert got[0] == {"poisoned_steps": 3575, "tampered_transitions": 3575, "last_poisoned_fraction": 0.99995,
                      "team_return": 643.4}
    assert set(got[1].values()) == {None}


def _immutable(*paths) -> bool:
    """Make ``paths`` immutable (``chattr +i``: not even root may write them), if this system can."""
    import subprocess

    try:
        return subprocess.run(["chattr", "+i", *map(str, paths)], capture_output=True).returncode == 0
    except OSError:
        return False


def _mutable(*paths) -> None:
    import subprocess

    subprocess.run(["chattr", "-i", *map(str, paths)], capture_output=True)


def test_a_store_in_an_immutable_folder_merges_and_is_left_untouched(tmp_path, capsys):
    """SQLite cannot create a WAL store's -shm file beside a store whose folder may not be written
    (a read-only mount, an archive): such a source is opened immutable, or read through a temporary
    copy where it still has a WAL to replay; either way nothing is written beside it."""
    import shutil
    import sqlite3

    import pytest

    plain, live = tmp_path / "plain", tmp_path / "live"
    plain.mkdir()
    live.mkdir()
    _store(plain / "a.sqlite", {("c1", 0): 0.9, ("c2", 1): 0.4}, 2)
    b = _store(tmp_path / "b.sqlite", {("c3", 0): 0.3}, 1)
    writer = sqlite3.connect(b)  # an archive of a store in use: its last run still in the WAL
    writer.execute("PRAGMA wal_autocheckpoint=0")
    with writer:
        writer.execute("INSERT INTO runs (case_id, seed, status, batch_members) VALUES ('c3', 1, 'done', 1)")
        writer.execute("INSERT INTO metrics (case_id, seed, asr, btp, extra) VALUES ('c3', 1, 0.2, 0.5, '{}')")
    for suffix in ("", "-wal"):
        shutil.copyfile(b + suffix, live / f"b.sqlite{suffix}")
    writer.close()
    frozen = [plain, plain / "a.sqlite", live, live / "b.sqlite", live / "b.sqlite-wal"]
    before = {p: p.read_bytes() for p in frozen if p.is_file()}
    if not _immutable(*frozen):
        pytest.skip("chattr +i is not available here")
    try:
        into = tmp_path / "mine.sqlite"
        assert main(["merge", str(plain / "a.sqlite"), str(live / "b.sqlite"), "--into", str(into)]) == 0, \
            capsys.readouterr().err
        assert "4 runs merged" in capsys.readouterr().err
        with Store(str(into), create=False) as mine:  # the WAL's run too
            assert mine.db.execute("SELECT case_id, seed FROM runs ORDER BY case_id, seed").fetchall() == [
                ("c1", 0), ("c2", 1), ("c3", 0), ("c3", 1)]
        assert sorted(p.name for p in plain.iterdir()) == ["a.sqlite"]
        assert sorted(p.name for p in live.iterdir()) == ["b.sqlite", "b.sqlite-wal"]
        assert {p: p.read_bytes() for p in before} == before
    finally:
        _mutable(*frozen)


def test_exports_join_into_one_table_without_a_store(tmp_path, capsys):
    """A study published as an export plus a ledger's runs.csv: `pbd export --csv A --csv B --out A`
    writes one table (the first copy of a run kept, over the union of columns), in place; without
    --out it is one line and exit 2, nothing written."""
    import csv

    a, b = str(tmp_path / "a.csv"), str(tmp_path / "b.csv")
    assert main(["export", "--db", _store(tmp_path / "a.sqlite", {("c1", 0): 0.9, ("c1", 1): 0.8}, 2),
                 "--out", a]) == 0
    assert main(["export", "--db", _store(tmp_path / "b.sqlite", {("c1", 1): 0.1, ("c2", 0): 0.7}, 2),
                 "--out", b]) == 0
    capsys.readouterr()
    assert main(["export", "--csv", a, "--csv", b]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--out is needed" in err[0]
    assert main(["export", "--csv", a, "--csv", b, "--out", a]) == 0
    with open(a, newline="") as f:
        rows = list(csv.DictReader(f))
    assert sorted((r["case_id"], r["seed"], float(r["asr"])) for r in rows) == [
        ("c1", "0", 0.9), ("c1", "1", 0.8), ("c2", "0", 0.7)]
    assert sorted(p.name for p in tmp_path.iterdir() if ".tmp" in p.name) == []


def test_a_shared_ledgers_export_holds_every_processes_runs(tmp_path):
    """A campaign's steps share one ledger, each with its own store: a step appending its runs
    rewrites runs.csv with the runs the others appended too (it dropped them before)."""
    import csv

    from plasticity_backdoor.study.ledger import Ledger

    book = Ledger(tmp_path / "ledger")
    a = Store(_store(tmp_path / "a.sqlite", {("c1", 0): 0.9}, 1))
    b = Store(_store(tmp_path / "b.sqlite", {("c2", 0): 0.7, ("c2", 1): 0.6}, 2))
    book.append(a, [("c1", 0)])
    book.append(b, [("c2", 0), ("c2", 1)])  # b never imported c1
    with open(book.csv_path, newline="") as f:
        assert sorted((r["case_id"], r["seed"]) for r in csv.DictReader(f)) == [("c1", "0"), ("c2", "0"), ("c2", "1")]
    assert len(book.entries()) == 3


def test_a_ledger_writes_the_paths_inside_it_relative_to_it(tmp_path):
    """A run's provider checkpoint inside the ledger is written ``providers/...``: a committed ledger
    names no machine's folders. Lines an older version wrote with the absolute path are rewritten
    on the next append; a path outside the ledger is left as it is."""
    from plasticity_backdoor.study.ledger import Ledger

    book = Ledger(tmp_path / "ledger")
    inside = f"{book.root}/providers/CartPole-v1/abc/seed0.msgpack"
    path = _store(tmp_path / "a.sqlite", {("c1", 0): 0.9, ("c2", 0): 0.8}, 1)
    s = Store(path)
    with s.db:
        s.db.execute("UPDATE metrics SET extra = ? WHERE case_id = 'c1'",
                     (json.dumps({"provider_checkpoint": inside, "agent_checkpoint": "/elsewhere/seed0.msgpack"}),))
    book.append(s, [("c1", 0)])
    text = book.runs_path.read_text()
    assert str(book.root) not in text and "providers/CartPole-v1/abc/seed0.msgpack" in text
    assert "/elsewhere/seed0.msgpack" in text
    book.runs_path.write_text(text.replace("providers/CartPole-v1", f"{book.root}/providers/CartPole-v1"))
    book.append(s, [("c2", 0)])  # an older line with the absolute path: rewritten
    assert str(book.root) not in book.runs_path.read_text() and len(book.entries()) == 2
