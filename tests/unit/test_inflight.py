"""The in-flight checkpoint's rules on a hand-made state: what it resumes, what it refuses."""

from __future__ import annotations

from types import SimpleNamespace

import jax.numpy as jnp
import numpy as np
import pytest

from plasticity_backdoor.study import inflight


def _members(*ids):
    return [(SimpleNamespace(case_id=c), sd) for c, sd in ids]


def _state(x=0.0):
    return {"params": (jnp.full((2, 3), 1.5 + x), jnp.arange(4, dtype=jnp.int32)), "key": jnp.zeros((2, 2), jnp.uint32)}


def test_a_checkpoint_round_trips_its_state_logs_and_clock(tmp_path):
    ck = inflight.InFlight(tmp_path, _members(("a" * 16, 0), ("b" * 16, 1)))
    assert ck.restore(_state()) is None  # nothing saved yet
    logs = {"curve": [np.ones((2, 1)), np.full((2, 1), 2.0)]}
    ck.save(_state(1.0), logs, done=2, train_s=3.5, total=5)
    assert [(m["members"], m["done"], m["total"]) for m in inflight.saved(tmp_path)] == [
        ([["a" * 16, 0], ["b" * 16, 1]], 2, 5)]
    state, got, done, train_s = ck.restore(_state())
    np.testing.assert_array_equal(state["params"][0], np.full((2, 3), 2.5))
    assert state["params"][1].dtype == jnp.int32 and (done, train_s) == (2, 3.5)
    np.testing.assert_array_equal(got["curve"][0], [[1.0, 2.0], [1.0, 2.0]])  # the chunks joined on axis 1
    ck.discard()
    assert not ck.path.exists()


def test_another_batch_has_another_checkpoint(tmp_path):
    a = inflight.InFlight(tmp_path, _members(("a" * 16, 0), ("b" * 16, 1)))
    assert inflight.InFlight(tmp_path, _members(("a" * 16, 0), ("b" * 16, 2))).path != a.path
    assert inflight.InFlight(tmp_path, _members(("a" * 16, 0), ("b" * 16, 1))).path == a.path


@pytest.mark.parametrize("other", ["program", "cpu", "code"])
def test_a_checkpoint_of_another_program_cpu_or_code_restarts_the_batch_saying_why(tmp_path, monkeypatch, capsys,
                                                                                   other):
    """The same members on another compiled program (a monitor turned on: other static settings),
    another CPU (XLA compiled for its features) or edited code: the saved state would not go on the
    same way, so the batch starts over, with one line naming which."""
    members = _members(("a" * 16, 0), ("b" * 16, 1))
    inflight.InFlight(tmp_path, members, program="ppo-a").save(_state(), {}, done=1, train_s=1.0)
    assert inflight.InFlight(tmp_path, members, program="ppo-a").restore(_state()) is not None  # the same: resumed
    if other == "cpu":
        monkeypatch.setattr(inflight, "cpu_id", lambda: "cpu:cpu Another CPU 000000000000")
    if other == "code":
        monkeypatch.setattr(inflight, "code_digest", lambda: "edited")
    ck = inflight.InFlight(tmp_path, members, program="ppo-b" if other == "program" else "ppo-a")
    assert ck.restore(_state()) is None
    err = capsys.readouterr().err.strip().splitlines()
    said = {"program": "another compiled program", "cpu": "another CPU", "code": "other code"}[other]
    assert len(err) == 1 and said in err[0] and "starts from update 0" in err[0]
    assert not ck.path.exists()


@pytest.mark.parametrize("damage", ["bytes", "shape", "truncated"])
def test_a_damaged_or_misfitting_checkpoint_is_set_aside_with_one_line(tmp_path, capsys, damage):
    ck = inflight.InFlight(tmp_path, _members(("a" * 16, 0), ("b" * 16, 1)))
    ck.save(_state(), {"curve": [np.ones((2, 1))]}, done=1, train_s=1.0)
    template = _state()
    if damage == "bytes":  # one weight changed, the header's sha256 left as written
        with np.load(ck.path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        arrays["leaf_0"] = arrays["leaf_0"] + 1.0
        with open(ck.path, "wb") as f:
            np.savez(f, **arrays)
    elif damage == "shape":  # a state of another architecture
        template = {"params": (jnp.zeros((2, 4)), jnp.arange(4, dtype=jnp.int32)), "key": jnp.zeros((2, 2), jnp.uint32)}
    else:
        ck.path.write_bytes(ck.path.read_bytes()[:100])
    assert ck.restore(template) is None
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not resumed" in err[0] and "starts from update 0" in err[0]
    assert not ck.path.exists()


def test_prune_drops_only_checkpoints_whose_runs_are_all_stored(tmp_path):
    finished = inflight.InFlight(tmp_path, _members(("a" * 16, 0), ("a" * 16, 1)))
    running = inflight.InFlight(tmp_path, _members(("a" * 16, 2), ("b" * 16, 0)))
    for ck in (finished, running):
        ck.save(_state(), {}, done=1, train_s=0.0)
    assert inflight.prune(tmp_path, {("a" * 16, 0), ("a" * 16, 1), ("a" * 16, 2)}) == 1
    assert not finished.path.exists() and running.path.exists()
    assert inflight.prune(tmp_path / "absent", set()) == 0
