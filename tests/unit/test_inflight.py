"""The in-flight checkpoint's rules on a hand-made state: what it resumes, what it refuses, how it
is written (msgpack + manifest, atomically), when it is due and how a stop signal is handled."""

from __future__ import annotations

import json
import os
import signal
from types import SimpleNamespace

import jax.numpy as jnp
import numpy as np
import pytest
from flax import serialization

from plasticity_backdoor.config import ConfigError
from plasticity_backdoor.study import inflight


def _members(*ids):
    return [(SimpleNamespace(case_id=c), sd) for c, sd in ids]


def _state(x=0.0):
    return {"params": (jnp.full((2, 3), 1.5 + x), jnp.arange(4, dtype=jnp.int32)), "key": jnp.zeros((2, 2), jnp.uint32)}


def _dyn(lr=0.1):
    return {"lr": jnp.full((2,), lr, jnp.float32), "gate": jnp.zeros((2,), jnp.float32)}


def _data(ck):
    return ck.root / json.loads(ck.path.read_text())["data"]


def test_a_checkpoint_round_trips_its_state_dyn_logs_clock_and_host(tmp_path):
    ck = inflight.InFlight(tmp_path, _members(("a" * 16, 0), ("b" * 16, 1)))
    assert ck.restore(_state(), _dyn()) is None  # nothing saved yet
    logs = {"curve": [np.ones((2, 1)), np.full((2, 1), 2.0)]}
    host = {"gate": [1.0, 0.0], "rewards": [[0.1234567]]}
    ck.save(_state(1.0), _dyn(0.25), logs, done=2, train_s=3.5, total=5, host=host)
    assert [(m["members"], m["done"], m["total"]) for m in inflight.saved(tmp_path)] == [
        ([["a" * 16, 0], ["b" * 16, 1]], 2, 5)]
    got = ck.restore(_state(), _dyn())
    np.testing.assert_array_equal(got.state["params"][0], np.full((2, 3), 2.5))
    assert got.state["params"][1].dtype == jnp.int32 and (got.done, got.train_s) == (2, 3.5)
    np.testing.assert_array_equal(got.dyn["lr"], [0.25, 0.25])
    np.testing.assert_array_equal(got.logs["curve"][0], [[1.0, 2.0], [1.0, 2.0]])  # the chunks joined on axis 1
    assert got.host == host and [r["update"] for r in got.resumes] == [2]
    ck.discard()
    assert not ck.path.exists() and list(tmp_path.iterdir()) == []


def test_the_files_are_flax_msgpack_and_a_json_manifest_naming_their_sha256(tmp_path):
    """No pickle, no npz: the data is msgpack (which cannot run code), the manifest says its sha256."""
    ck = inflight.InFlight(tmp_path, _members(("a" * 16, 0), ("b" * 16, 1)))
    ck.save(_state(), _dyn(), {}, done=1, train_s=0.0)
    meta = json.loads(ck.path.read_text())
    blob = _data(ck).read_bytes()
    import hashlib

    assert meta["sha256"] == hashlib.sha256(blob).hexdigest() and meta["data"].endswith(".msgpack")
    raw = serialization.msgpack_restore(blob)
    assert sorted(raw) == ["dyn", "logs", "state"]
    assert sorted(x.shape for x in raw["state"].values()) == [(2, 2), (2, 3), (4,)]


def test_a_second_save_replaces_the_first_and_a_write_cut_off_leaves_the_previous_usable(tmp_path, monkeypatch):
    ck = inflight.InFlight(tmp_path, _members(("a" * 16, 0), ("b" * 16, 1)))
    ck.save(_state(1.0), _dyn(), {}, done=1, train_s=1.0)
    ck.save(_state(2.0), _dyn(), {}, done=2, train_s=2.0)
    assert len(list(tmp_path.glob("*.msgpack"))) == 1  # the older data file is gone
    replace = os.replace

    def die_on_the_manifest(src, dst):  # the kill lands after the new data file, before its manifest
        if str(dst).endswith(".json"):
            raise KeyboardInterrupt
        replace(src, dst)

    monkeypatch.setattr(os, "replace", die_on_the_manifest)
    with pytest.raises(KeyboardInterrupt):
        ck.save(_state(3.0), _dyn(), {}, done=3, train_s=3.0)
    monkeypatch.undo()
    got = inflight.InFlight(tmp_path, _members(("a" * 16, 0), ("b" * 16, 1))).restore(_state(), _dyn())
    assert got.done == 2 and float(got.state["params"][0][0, 0]) == 3.5


def test_another_batch_has_another_checkpoint(tmp_path):
    a = inflight.InFlight(tmp_path, _members(("a" * 16, 0), ("b" * 16, 1)))
    assert inflight.InFlight(tmp_path, _members(("a" * 16, 0), ("b" * 16, 2))).path != a.path
    assert inflight.InFlight(tmp_path, _members(("a" * 16, 0), ("b" * 16, 1))).path == a.path


@pytest.mark.parametrize("other", ["program", "code"])
def test_a_checkpoint_of_another_program_or_training_code_restarts_the_batch_saying_why(tmp_path, monkeypatch, capsys,
                                                                                        other):
    """The same members on another compiled program (a monitor turned on: other static settings) or
    edited training code: the saved state would not go on the same way, so the batch starts over,
    with one line naming which."""
    members = _members(("a" * 16, 0), ("b" * 16, 1))
    inflight.InFlight(tmp_path, members, program="ppo-a").save(_state(), _dyn(), {}, done=1, train_s=1.0)
    assert inflight.InFlight(tmp_path, members, program="ppo-a").restore(_state(), _dyn()) is not None
    if other == "code":
        monkeypatch.setattr(inflight, "training_digest", lambda: "edited")
    ck = inflight.InFlight(tmp_path, members, program="ppo-b" if other == "program" else "ppo-a")
    assert ck.restore(_state(), _dyn()) is None
    err = capsys.readouterr().err.strip().splitlines()
    said = {"program": "another compiled program", "code": "other training code"}[other]
    assert len(err) == 1 and said in err[0] and "starts from update 0" in err[0]
    assert not ck.path.exists()


def test_a_checkpoint_of_training_code_declared_the_same_resumes_and_says_so(tmp_path, monkeypatch):
    """Training code edited without changing what it computes (a refactor the golden digests pass
    unchanged) is declared in provenance.SAME_TRAINING: its checkpoints go on, and the resume
    record says whose they were; an undeclared digest still starts over."""
    from plasticity_backdoor import provenance

    members = _members(("a" * 16, 0), ("b" * 16, 1))
    monkeypatch.setattr(inflight, "training_digest", lambda: "old" * 16)
    inflight.InFlight(tmp_path, members).save(_state(2.0), _dyn(), {}, done=1, train_s=1.0)
    monkeypatch.setattr(inflight, "training_digest", lambda: "new" * 16)
    monkeypatch.setattr(provenance, "SAME_TRAINING", {"old" * 16: "a refactor"})
    got = inflight.InFlight(tmp_path, members).restore(_state(), _dyn())
    assert got is not None and got.done == 1 and float(got.state["params"][0][0, 0]) == 3.5
    assert any("declared the same" in n for n in got.resumes[-1]["notes"])
    monkeypatch.setattr(provenance, "SAME_TRAINING", {})
    assert inflight.InFlight(tmp_path, members).restore(_state(), _dyn()) is None


def test_a_checkpoint_of_an_earlier_spelling_of_the_same_program_resumes(tmp_path):
    """A program's text may change without the program changing (PPO's dynamic hyperparameters left
    its static configuration): the text of then, listed after today's, still resumes; the saved
    checkpoint then carries today's."""
    members = _members(("a" * 16, 0), ("b" * 16, 1))
    inflight.InFlight(tmp_path, members, program="then").save(_state(), _dyn(), {}, done=1, train_s=1.0)
    ck = inflight.InFlight(tmp_path, members, program=("now", "then"))
    assert ck.restore(_state(), _dyn()) is not None
    ck.save(_state(), _dyn(), {}, done=2, train_s=2.0)
    assert inflight.InFlight(tmp_path, members, program="now").restore(_state(), _dyn()).done == 2
    assert inflight.InFlight(tmp_path, members, program="other").restore(_state(), _dyn()) is None


def test_the_declared_digests_are_not_todays():
    """A digest declared the same as today's is an earlier one: today's needs no declaration, and a
    table naming it was not emptied when training changed what it computes."""
    from plasticity_backdoor import provenance

    assert provenance.training_digest() not in provenance.SAME_TRAINING
    assert all(len(d) == 64 and why for d, why in provenance.SAME_TRAINING.items())


@pytest.mark.parametrize("other", ["cpu", "versions"])
def test_a_checkpoint_from_another_cpu_or_library_versions_resumes_and_says_so(tmp_path, monkeypatch, other):
    """Bits are only promised on one CPU and one set of versions; a run that cannot be bit-identical
    anyway goes on from its checkpoint (a ledger's runs move between machines), and its resume
    record names why it is not exact."""
    members = _members(("a" * 16, 0), ("b" * 16, 1))
    inflight.InFlight(tmp_path, members).save(_state(1.0), _dyn(), {}, done=1, train_s=1.0)
    if other == "cpu":
        monkeypatch.setattr(inflight, "cpu_id", lambda: "cpu:cpu Another CPU 000000000000")
    else:
        monkeypatch.setattr(inflight, "versions", lambda: {"jax": "0.0.0"})
    got = inflight.InFlight(tmp_path, members).restore(_state(), _dyn())
    assert got is not None and got.done == 1
    assert got.resumes[-1]["notes"] == [{"cpu": "written on another CPU", "versions": "written on other library "
                                                                                       "versions"}[other]]


@pytest.mark.parametrize("damage", ["bytes", "shape", "dyn", "truncated", "manifest"])
def test_a_damaged_or_misfitting_checkpoint_is_set_aside_with_one_line(tmp_path, capsys, damage):
    ck = inflight.InFlight(tmp_path, _members(("a" * 16, 0), ("b" * 16, 1)))
    ck.save(_state(), _dyn(), {"curve": [np.ones((2, 1))]}, done=1, train_s=1.0)
    template, dyn = _state(), _dyn()
    data = _data(ck)
    if damage == "bytes":  # one weight changed, the manifest's sha256 left as written
        raw = serialization.msgpack_restore(data.read_bytes())
        raw["state"]["0"] = raw["state"]["0"] + 1.0
        data.write_bytes(serialization.msgpack_serialize(raw))
    elif damage == "shape":  # a state of another architecture
        template = {"params": (jnp.zeros((2, 4)), jnp.arange(4, dtype=jnp.int32)), "key": jnp.zeros((2, 2), jnp.uint32)}
    elif damage == "dyn":  # the dynamic config of another attack (one number more)
        dyn = {**_dyn(), "extra": jnp.zeros((2,))}
    elif damage == "truncated":
        data.write_bytes(data.read_bytes()[:100])
    else:
        ck.path.write_text("{not json")
    assert ck.restore(template, dyn) is None
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not resumed" in err[0] and "starts from update 0" in err[0]
    assert not ck.path.exists()


def test_prune_drops_only_checkpoints_whose_runs_are_all_stored(tmp_path):
    finished = inflight.InFlight(tmp_path, _members(("a" * 16, 0), ("a" * 16, 1)))
    running = inflight.InFlight(tmp_path, _members(("a" * 16, 2), ("b" * 16, 0)))
    for ck in (finished, running):
        ck.save(_state(), _dyn(), {}, done=1, train_s=0.0)
    assert inflight.prune(tmp_path, {("a" * 16, 0), ("a" * 16, 1), ("a" * 16, 2)}) == 1
    assert not finished.path.exists() and running.path.exists() and len(list(tmp_path.glob("*.msgpack"))) == 1
    assert inflight.prune(tmp_path / "absent", set()) == 0


def test_a_checkpoint_is_due_every_interval_and_never_while_they_are_off(tmp_path, monkeypatch):
    clock = [100.0]
    monkeypatch.setattr(inflight.time, "monotonic", lambda: clock[0])
    members = _members(("a" * 16, 0), ("b" * 16, 1))
    with inflight.interval(60):
        ck = inflight.make(tmp_path, members)
    assert ck is not None and not ck.due()
    clock[0] += 59.0
    assert not ck.due()
    clock[0] += 1.0
    assert ck.due()
    ck.save(_state(), _dyn(), {}, done=1, train_s=0.0)
    assert not ck.due()  # the interval counts from the last save
    with inflight.interval(0):
        assert inflight.make(tmp_path, members) is None
    assert inflight.make(tmp_path, members).every == inflight.DEFAULT_EVERY  # the block's setting is undone
    for bad in (-1.0, float("nan")):
        with pytest.raises(ConfigError, match="seconds"):
            with inflight.interval(bad):
                pass


def test_a_stop_signal_inside_training_waits_for_the_loop_and_outside_stops_at_once():
    with inflight.preemptible():
        with inflight.training():
            os.kill(os.getpid(), signal.SIGTERM)
            assert inflight.stop_asked() == signal.SIGTERM  # noted: the loop saves, then raises
        with pytest.raises(inflight.Preempted) as e:
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(1000):  # the handler runs between bytecodes
                pass
    assert e.value.signum == signal.SIGINT and inflight.stop_asked() is None  # cleared on leaving
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL
