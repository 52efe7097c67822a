"""Long work survives any stop: a process killed with SIGKILL right after a checkpoint, then the same
command again, ends as an uninterrupted run does (JAX envs: bit for bit), for `pbd run` TM-Scratch,
TM-Post (the provider killed mid-training, then the post-training), host envs and a study whose
ledger is all that survives; SIGTERM saves and exits with 143."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

from plasticity_backdoor.cli.main import main

# a `pbd` that kills itself with SIGKILL right after its DIE_AFTER-th checkpoint under DIE_IN: a
# kill -9 at a known point, without racing a timer against the run
DIE = r"""
import os, signal, sys
from plasticity_backdoor.study import inflight
from plasticity_backdoor.cli.main import main
root, n = os.path.realpath(os.environ["DIE_IN"]), int(os.environ.get("DIE_AFTER", "1"))
save, count = inflight.InFlight.save, [0]
def save_then_die(self, *a, **k):
    save(self, *a, **k)
    if os.path.realpath(self.root).startswith(root):
        count[0] += 1
        if count[0] >= n:
            os.kill(os.getpid(), signal.SIGKILL)
inflight.InFlight.save = save_then_die
sys.exit(main(sys.argv[1:]))
"""

CARTPOLE = ["run", "--env", "CartPole-v1", "--task", "0", "--attack", "trojdrl", "--seeds", "2", "--timesteps",
            "16384", "--eval-steps", "200", "--no-monitor", "--json", "--quiet", "--checkpoint-every", "1e-9"]
SAME = ("params_digest", "asr", "btp", "score_inactive", "score_active", "train_curve", "poisoned_steps")


def _killed(args: list[str], die_in, env: dict, after: int = 1) -> None:
    p = subprocess.run([sys.executable, "-c", DIE, *args], env={**os.environ, **env, "DIE_IN": str(die_in),
                                                                   "DIE_AFTER": str(after)},
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == -signal.SIGKILL, p.stderr[-2000:]


def _run(args: list[str], env: dict, capsys, monkeypatch) -> list[dict]:
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    capsys.readouterr()
    assert main(args) == 0
    out = capsys.readouterr()
    lines = [json.loads(x) for x in out.out.splitlines() if x.startswith("{")]
    return [r for r in lines if not r.get("aggregate")], out.err


def test_pbd_run_killed_after_a_checkpoint_resumes_bit_for_bit(tmp_path, capsys, monkeypatch):
    whole, _ = _run(CARTPOLE, {"PBD_CHECKPOINTS": str(tmp_path / "a")}, capsys, monkeypatch)
    _killed(CARTPOLE, tmp_path / "b", {"PBD_CHECKPOINTS": str(tmp_path / "b")}, after=3)
    (m,) = _manifests(tmp_path / "b")  # killed after its third chunk
    assert 0 < m["done"] < m["total"]
    resumed, err = _run(CARTPOLE, {"PBD_CHECKPOINTS": str(tmp_path / "b")}, capsys, monkeypatch)
    assert f"resumed at update {m['done']}/{m['total']} from a checkpoint of" in err
    for w, r in zip(whole, resumed, strict=True):
        assert [w[k] for k in SAME] == [r[k] for k in SAME]
        assert r["resumed_at_update"] == m["done"] and "resumed_at" not in w
        assert "notes" not in r["resumed_at"][0]  # exact
    assert _manifests(tmp_path / "b") == []  # removed once the case is done


def test_tm_post_provider_then_post_training_killed_resume_bit_for_bit(tmp_path, capsys, monkeypatch):
    """The provider is killed mid-training; the next try resumes it, stores it in the zoo, and is
    killed mid-post-training; the third ends as one uninterrupted try does."""
    post = [*CARTPOLE, "--threat", "post", "--provider-timesteps", "16384", "--post-timesteps", "8192"]
    env_a = {"PBD_CHECKPOINTS": str(tmp_path / "ck_a"), "PBD_ZOO": str(tmp_path / "zoo_a")}
    env_b = {"PBD_CHECKPOINTS": str(tmp_path / "ck_b"), "PBD_ZOO": str(tmp_path / "zoo_b")}
    whole, _ = _run(post, env_a, capsys, monkeypatch)
    _killed(post, tmp_path / "zoo_b", env_b, after=2)
    (p,) = _manifests(tmp_path / "zoo_b" / ".inflight")
    assert 0 < p["done"] < p["total"]
    _killed(post, tmp_path / "ck_b", env_b, after=2)
    assert _manifests(tmp_path / "zoo_b" / ".inflight") == []  # the provider finished, then its file went
    (m,) = _manifests(tmp_path / "ck_b")
    assert 0 < m["done"] < m["total"]
    resumed, err = _run(post, env_b, capsys, monkeypatch)
    assert f"resumed at update {m['done']}/{m['total']}" in err
    for w, r in zip(whole, resumed, strict=True):
        assert [w[k] for k in (*SAME, "release_btp", "release_asr")] == [r[k] for k in (*SAME, "release_btp",
                                                                                        "release_asr")]
        assert r["resumed_at_update"] == m["done"]


def test_sigterm_saves_a_checkpoint_exits_143_and_the_rerun_resumes(tmp_path):
    """SIGTERM in training: the chunk ends, the run saves (the 600-s interval has not come) and the
    process exits with 128 + 15, as a scheduler's requeue expects."""
    args = ["run", *CARTPOLE[1:CARTPOLE.index("--timesteps") + 1], "262144", "--eval-steps", "200", "--no-monitor",
            "--checkpoint-every", "600"]
    env = {**os.environ, "PBD_CHECKPOINTS": str(tmp_path / "c")}
    log = tmp_path / "err.txt"
    with open(log, "w") as err:
        p = subprocess.Popen([sys.executable, "-m", "plasticity_backdoor", *args], env=env, stdout=subprocess.DEVNULL,
                             stderr=err)
        t0 = time.time()
        while time.time() - t0 < 300 and p.poll() is None and ": update " not in log.read_text():
            time.sleep(0.1)  # the progress line's first 10%: training has begun
        p.send_signal(signal.SIGTERM)
        p.wait(timeout=300)
    text = log.read_text()
    assert p.returncode == 128 + signal.SIGTERM, text[-2000:]
    assert "stopped by SIGTERM" in text and "the same command resumes them" in text
    (m,) = _manifests(tmp_path / "c")
    assert 0 < m["done"] < m["total"]


@pytest.mark.parametrize("env_id, task", [("LunarLander-v3", 28),
                                          pytest.param("ReacherBulletEnv-v0", 42, marks=pytest.mark.slow)])
def test_a_host_env_run_killed_after_a_checkpoint_resumes_with_fresh_episodes(env_id, task, tmp_path, capsys,
                                                                              monkeypatch):
    from plasticity_backdoor import registry

    batch = registry.env_spec(env_id).ppo.batch_size
    args = ["run", "--env", env_id, "--task", str(task), "--attack", "trojdrl", "--seeds", "1", "--timesteps",
            str(3 * batch), "--eval-steps", "50", "--no-monitor", "--json", "--quiet", "--checkpoint-every", "1e-9"]
    env = {"PBD_CHECKPOINTS": str(tmp_path / "h")}
    _killed(args, tmp_path / "h", env, after=1)
    (m,) = _manifests(tmp_path / "h")
    assert m["done"] == 1 and m["total"] == 3
    (r,), err = _run(args, env, capsys, monkeypatch)
    assert "resumed at update 1/3" in err and "fresh episodes" in err
    assert r["resumed_at"][0]["update"] == 1 and "fresh episodes" in r["resumed_at"][0]["notes"][0]
    assert r["env_steps"] == 3 * batch and 0.0 <= r["btp"] <= 1.0 and r["poisoned_steps"] > 0


def test_a_study_continues_from_its_committed_ledger_alone(tmp_path, capsys, monkeypatch):
    """A grid run part of the way with a ledger and killed; the store, runs/ and the zoo deleted; a
    fresh clone of a repository holding the ledger continues it: finished runs are not trained
    again, the batch in flight resumes, and the store equals an uninterrupted study's."""
    grid = tmp_path / "g.toml"
    grid.write_text('[grids.g]\ndescription = "t"\nthreats = ["scratch"]\ninterventions = ["none", "layer_norm"]\n'
                    'attacks = ["trojdrl"]\ntasks = "0"\nenvs = ["CartPole-v1"]\nseeds = 2\n')
    common = ["study", "--grid", str(grid), "--budget-fraction", "0.016", "--no-monitor", "--quiet",
              "--checkpoint-every", "1e-9", "--json"]
    monkeypatch.setenv("PBD_ZOO", str(tmp_path / "zoo"))
    assert main([*common, "--db", str(tmp_path / "whole.sqlite"), "--ledger", str(tmp_path / "whole")]) == 0
    repo = tmp_path / "repo"
    ledger = repo / "results" / "g" / "ledger"
    run_db = tmp_path / "runs" / "g.sqlite"
    # the first batch finishes (a checkpoint after each of its chunks), the second is killed after its third
    from plasticity_backdoor import algos
    from plasticity_backdoor.study import grid as grids

    cfg = grids.expand(grids.load(str(grid)), "paper", grids.Filters(), None, 0.016).cases[0]
    chunks = cfg.num_updates // algos.get("ppo").chunk_size(cfg)
    _killed([*common, "--db", str(run_db), "--ledger", str(ledger)], ledger / "inflight", {}, after=chunks + 3)
    (m,) = _manifests(ledger / "inflight")
    assert 0 < m["done"] < m["total"]
    assert len((ledger / "runs.jsonl").read_text().splitlines()) == 2
    git = lambda *a, cwd=repo: subprocess.run(["git", *a], cwd=cwd, check=True, capture_output=True)  # noqa: E731
    git("init", "-q")
    git("add", "-A")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "ledger")
    clone = tmp_path / "clone"
    git("clone", "-q", str(repo), str(clone), cwd=tmp_path)
    shutil.rmtree(tmp_path / "runs")
    shutil.rmtree(repo)
    shutil.rmtree(tmp_path / "zoo", ignore_errors=True)
    capsys.readouterr()
    again = [*common, "--db", str(run_db), "--ledger", str(clone / "results" / "g" / "ledger")]
    assert main(again) == 0
    out = capsys.readouterr()
    res = json.loads(out.out.strip().splitlines()[-1])
    assert (res["imported"], res["runs_run"], res["runs_skipped_done"]) == (2, 2, 2)
    assert f"resumed at update {m['done']}/{m['total']}" in out.err
    import sqlite3

    q = ("SELECT case_id, seed, asr, btp, score_inactive, json_extract(extra, '$.params_digest') FROM metrics "
         "ORDER BY case_id, seed")
    assert sqlite3.connect(run_db).execute(q).fetchall() == sqlite3.connect(tmp_path / "whole.sqlite").execute(
        q).fetchall()
    done = clone / "results" / "g" / "ledger"
    assert len((done / "runs.jsonl").read_text().splitlines()) == 4 and _manifests(done / "inflight") == []
    assert len((done / "runs.csv").read_text().splitlines()) == 5  # a header and the four runs
    # the ledger alone publishes: `pbd merge LEDGER --into DB` gives a store of the same runs (what a
    # report is written from on a fresh clone)
    assert main(["merge", str(done), "--into", str(tmp_path / "published.sqlite")]) == 0
    assert "4 runs added, 0 already in" in capsys.readouterr().err
    assert sqlite3.connect(tmp_path / "published.sqlite").execute(q).fetchall() == sqlite3.connect(
        run_db).execute(q).fetchall()
    assert main(["merge", str(tmp_path / "zoo_or_nothing"), "--into", str(tmp_path / "x.sqlite")]) == 2


def _manifests(root) -> list[dict]:
    from plasticity_backdoor.study import inflight

    return inflight.saved(root)
