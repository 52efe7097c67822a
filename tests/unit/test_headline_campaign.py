"""The headline campaign's driver: its lanes, its stop, and how step 3 picks its two tasks."""

from __future__ import annotations

import importlib.util
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from plasticity_backdoor.config import ConfigError

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "headline_campaign.sh"


def _room():
    spec = importlib.util.spec_from_file_location("headline_room", ROOT / "scripts" / "headline_room.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# a stand-in `pbd`: `--list` prints a line; a study logs its filters, waits, and on SIGTERM logs
# that it saved before exiting as `pbd study` does (128 + 15)
FAKE_PBD = textwrap.dedent("""\
    #!/usr/bin/env python3
    import os, signal, sys, time
    log = os.environ["FAKE_LOG"]
    args = sys.argv[1:]
    if "--list" in args:
        print("total: 1 runs to do"); sys.exit(0)
    def stop(signum, frame):
        time.sleep(0.3)  # the checkpoint
        with open(log, "a") as f: f.write(f"saved {args[args.index('--db') + 1]}\\n")
        sys.exit(143)
    signal.signal(signal.SIGTERM, stop)
    with open(log, "a") as f: f.write("start " + " ".join(args) + "\\n")
    if args[args.index("--db") + 1] == os.environ.get("FAKE_FAIL"):
        print("pbd: error: a refused checkpoint", file=sys.stderr); sys.exit(2)
    quick = os.environ.get("FAKE_QUICK")
    if quick and (quick == "1" or args[args.index("--db") + 1] in quick.split(",")): sys.exit(0)
    time.sleep(60)
    sys.exit(1)
    """)


@pytest.fixture()
def fake(tmp_path):
    bin_ = tmp_path / "bin"
    bin_.mkdir()
    (bin_ / "pbd").write_text(FAKE_PBD)
    (bin_ / "pbd").chmod(0o755)
    log = tmp_path / "log"
    env = {**os.environ, "PATH": f"{bin_}{os.pathsep}{os.environ['PATH']}", "FAKE_LOG": str(log),
           "PBD_LEDGER": str(tmp_path / "ledger"), "PBD_DB": "host.sqlite", "PBD_DB_JAX": "jax.sqlite",
           "PBD_DB_MPE": "mpe.sqlite", "PBD_MPE_LEDGER": str(tmp_path / "mpe-ledger")}
    return env, log


def _lines(log: Path, n: int, timeout: float = 20.0) -> list[str]:
    end = time.time() + timeout
    while time.time() < end:
        lines = log.read_text().splitlines() if log.exists() else []
        if len(lines) >= n:
            return lines
        time.sleep(0.05)
    raise AssertionError(f"expected {n} log lines, got {log.read_text() if log.exists() else ''!r}")


def test_both_lanes_start_and_a_sigterm_stops_both_after_they_saved(fake):
    env, log = fake
    p = subprocess.Popen(["bash", str(SCRIPT)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                         text=True)
    try:
        starts = _lines(log, 2)
        assert all(s.startswith("start study --grid headline") for s in starts)
        # the host lane begins with Half Cheetah None, the JAX lane with step 2
        assert any("HalfCheetahBulletEnv-v0 --tasks 38 --interventions none --db host.sqlite" in s for s in starts)
        assert any("--tasks 5,10,14 --db jax.sqlite" in s for s in starts)
        p.send_signal(signal.SIGTERM)
        rc = p.wait(timeout=20)
        # the driver exits only after both studies saved, and the lanes started nothing after them
        saved = sorted(line for line in log.read_text().splitlines() if line.startswith("saved"))
        assert saved == ["saved host.sqlite", "saved jax.sqlite"]
        assert len(log.read_text().splitlines()) == 4
        assert rc == 143
    finally:
        if p.poll() is None:
            p.kill()


def test_a_stop_after_one_lane_has_finished_still_stops_the_other(fake):
    env, log = fake
    p = subprocess.Popen(["bash", str(SCRIPT)], env={**env, "FAKE_QUICK": "jax.sqlite,mpe.sqlite"}, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
    try:
        _lines(log, 4)  # the JAX lane's three quick steps and the host lane's first
        time.sleep(0.5)
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=20) == 143
        assert log.read_text().splitlines()[-1] == "saved host.sqlite"
    finally:
        if p.poll() is None:
            p.kill()


def test_one_lane_stops_at_once_from_any_folder(fake):
    env, log = fake
    p = subprocess.Popen(["bash", "headline_campaign.sh", "host"], cwd=SCRIPT.parent, env=env,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _lines(log, 1)
        t = time.time()
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=20) == 143 and time.time() - t < 10  # not after the step's 60 s
        assert log.read_text().splitlines() == [log.read_text().splitlines()[0], "saved host.sqlite"]
    finally:
        if p.poll() is None:
            p.kill()


def test_a_lane_runs_its_steps_in_order(fake):
    env, log = fake
    out = subprocess.run(["bash", str(SCRIPT), "jax"], env={**env, "FAKE_QUICK": "1"}, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    studies = log.read_text().splitlines()
    assert [("--tasks 5,10,14" in s, "--tasks 0-4" in s) for s in studies[:2]] == [(True, False), (False, True)]
    assert all("--grid headline" in s and "--db jax.sqlite" in s for s in studies[:2])
    # then the multi-agent study's remaining cells, with their own store and ledger
    mpe = env["PBD_MPE_LEDGER"]
    assert studies[2:] == [f"start study --grid results/mpe/authors-protocol.toml --db mpe.sqlite --ledger {mpe}"]
    assert "ETA" not in out.stderr and "total: 1 runs to do" in out.stderr  # each step's --list first


def test_a_failed_step_stops_its_lane_and_says_so_while_the_other_goes_on(fake):
    env, log = fake
    out = subprocess.run(["bash", str(SCRIPT)], env={**env, "FAKE_QUICK": "1", "FAKE_FAIL": "host.sqlite"},
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "step 1 (none) failed (exit 2), so this lane stops here" in out.stderr
    studies = log.read_text().splitlines()
    host = [s for s in studies if "host.sqlite" in s]
    assert len(host) == 1 and "--interventions none" in host[0]  # not the next setting
    assert sum("jax.sqlite" in s or "mpe.sqlite" in s for s in studies) == 3  # the JAX lane ran to its end


def test_an_unknown_lane_is_refused(fake):
    env, log = fake
    out = subprocess.run(["bash", str(SCRIPT), "gpu"], env=env, capture_output=True, text=True, timeout=30)
    assert out.returncode == 2 and "unknown argument 'gpu'" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1 and not log.exists()


def test_room_picks_the_tasks_nearest_the_middle_of_the_room_interval():
    room = _room()
    asrs = {26: [0.95] * 6, 27: [0.40, 0.60] * 3, 28: [0.15] * 6, 29: [0.80] * 6}
    chosen, lines = room.pick(asrs, [26, 27, 28, 29], 2, 6)
    assert chosen == [27, 29]  # margins: -0.05, +0.40, +0.05, +0.10
    assert "Task27: None ASR 0.500 over 6 runs, margin +0.400 (picked)" in lines
    assert not any("picked tasks leave room" in s for s in lines)


def test_room_says_so_when_a_picked_task_has_no_room():
    room = _room()
    chosen, lines = room.pick({26: [1.0] * 6, 27: [0.97] * 6, 28: [0.5] * 6}, [26, 27, 28], 2, 6)
    assert chosen == [27, 28] and lines[-1] == ("1 of the 2 picked tasks leave room: Task27 outside [0.1, 0.9], "
                                                 "the nearest to it")


def test_room_refuses_until_every_task_has_its_none_runs():
    room = _room()
    with pytest.raises(ConfigError, match=r"Task27: 3 of 6"):
        room.pick({26: [0.5] * 6, 27: [0.5] * 3}, [26, 27], 1, 6)


def test_room_cli_refuses_a_missing_ledger_in_one_line(tmp_path):
    out = subprocess.run([sys.executable, str(ROOT / "scripts" / "headline_room.py"), str(tmp_path / "nope"),
                          "--env", "LunarLander-v3", "--tasks", "26-29"], capture_output=True, text=True)
    assert out.returncode == 2 and out.stderr.count("\n") == 1 and "no such ledger folder" in out.stderr


def _check():
    spec = importlib.util.spec_from_file_location("ledger_check", ROOT / "scripts" / "ledger_check.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_ledger_check_finds_a_manifest_whose_msgpack_a_commit_missed(tmp_path):
    import hashlib
    import json

    led = tmp_path / "ledger"
    (led / "inflight").mkdir(parents=True)
    (led / "LEDGER.json").write_text("{}")
    blob = b"state"
    (led / "inflight" / "k.abc.msgpack").write_bytes(blob)
    meta = {"data": "k.abc.msgpack", "sha256": hashlib.sha256(blob).hexdigest(), "done": 3, "total": 9, "written": "t"}
    (led / "inflight" / "k.json").write_text(json.dumps(meta))
    git = lambda *a: subprocess.run(["git", "-C", str(tmp_path), *a], check=True, capture_output=True)
    git("init", "-q")
    git("add", "-A")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "ledger")
    check = _check()
    assert check.check(str(led)) == [("inflight/k.json", True, "update 3/9, written t")]
    assert check.check(str(led), "HEAD")[0][1]
    # the campaign writes its next checkpoint; a commit catches the new manifest without its msgpack
    (led / "inflight" / "k.abc.msgpack").unlink()
    (led / "inflight" / "k.def.msgpack").write_bytes(b"next")
    (led / "inflight" / "k.json").write_text(json.dumps({**meta, "data": "k.def.msgpack",
                                                         "sha256": hashlib.sha256(b"next").hexdigest()}))
    git("add", str(led / "inflight" / "k.json"))
    assert check.check(str(led), ":") == [("inflight/k.json", False, "names k.def.msgpack, which is not there")]
    assert check.check(str(led))[0][1]  # the working tree itself is whole
    (led / "inflight" / "k.def.msgpack").write_bytes(b"torn")
    assert "does not match" in check.check(str(led))[0][2]
    assert check.main([str(led)]) == 1 and check.main([str(tmp_path)]) == 2
    assert check.main([str(led), "--git", "no-such-commit"]) == 2
