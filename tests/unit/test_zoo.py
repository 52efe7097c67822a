"""The provider zoo's safety rules on hand-made checkpoints: what loads, and every way it refuses."""

from __future__ import annotations

import json
import os
import pickle

import jax
import numpy as np
import pytest

from plasticity_backdoor import interventions, registry
from plasticity_backdoor.algos.ppo import make_optimizer
from plasticity_backdoor.nets import NetConfig, arch_mismatch, init_variables
from plasticity_backdoor.study.cases import provider_case
from plasticity_backdoor.study.zoo import MARKER, Zoo, ZooError


@pytest.fixture()
def setup(tmp_path, cartpole):
    pcfg = provider_case(cartpole, interventions.config("none"), 2048)
    net = NetConfig(obs_dim=4, policy_out=2, continuous=False)
    zoo = Zoo(str(tmp_path / "zoo"))
    params, state = init_variables(net, jax.random.PRNGKey(3))
    ckpt = zoo.save(pcfg, 0, net, params, state, make_optimizer(0.5, 1e-5).init(params), {"btp": 0.5, "score": 1.0},
                    {"jax": jax.__version__})
    return zoo, pcfg, net, params, ckpt


def test_roundtrip_is_exact_and_sidecar_complete(setup):
    zoo, pcfg, net, params, ckpt = setup
    p2, _, meta = zoo.load(pcfg, 0, net)
    for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(p2), strict=True):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    assert meta["provider_id"] == pcfg.case_id and meta["bytes"] == os.path.getsize(ckpt)
    assert meta["shapes"]["params"]["actor/mlp/hidden_0/kernel"] == [4, 64]
    assert os.path.isfile(os.path.join(zoo.root, MARKER))
    assert [problem for _, _, problem in zoo.entries()] == [None]


def test_flipped_byte_is_refused(setup):
    zoo, pcfg, net, _, ckpt = setup
    blob = bytearray(open(ckpt, "rb").read())
    blob[len(blob) // 2] ^= 0x01
    open(ckpt, "wb").write(bytes(blob))
    with pytest.raises(ZooError, match="fails its sha256 check"):
        zoo.load(pcfg, 0, net)


def test_a_truncated_checkpoint_is_set_aside_and_counts_as_absent(setup, capsys):
    """Shorter than its sidecar records (a copy cut off, a full disk): not tampering but an
    incomplete file, so the study trains its provider again (one line); same length but other
    bytes is still refused by the sha256 check."""
    zoo, pcfg, net, _, ckpt = setup
    assert zoo.has(pcfg, 0)
    whole = open(ckpt, "rb").read()
    open(ckpt, "wb").write(whole[:100])
    assert not zoo.has(pcfg, 0)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"truncated (100 of {len(whole):,} bytes)" in err[0] and "trained again" in err[0]
    assert not os.path.exists(ckpt) and os.path.exists(ckpt + ".truncated")
    assert not zoo.has(pcfg, 0)  # absent now, silently


def test_missing_sidecar_is_refused(setup):
    zoo, pcfg, net, _, ckpt = setup
    os.remove(ckpt[: -len(".msgpack")] + ".json")
    open(ckpt[: -len(".msgpack")] + ".json", "w").close()  # an empty one is no better
    with pytest.raises(ZooError, match="not valid JSON"):
        zoo.load(pcfg, 0, net)
    os.remove(ckpt[: -len(".msgpack")] + ".json")
    with pytest.raises(ZooError, match="has no sidecar"):
        zoo.verify(ckpt)


def test_other_architecture_is_refused(setup, tmp_path):
    zoo, pcfg, net, _, _ = setup
    ln = NetConfig(obs_dim=4, policy_out=2, continuous=False, layer_norm=("actor", "critic"))
    p, s = init_variables(ln, jax.random.PRNGKey(0))
    zoo.save(pcfg, 1, ln, p, s, make_optimizer(0.5, 1e-5).init(p), {"btp": 0.0, "score": 0.0}, {})
    with pytest.raises(ZooError, match="built for another network"):
        zoo.load(pcfg, 1, net)


def test_pickle_is_never_executed(setup, tmp_path):
    zoo, pcfg, net, _, ckpt = setup
    witness = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (open, (str(witness), "w"))

    blob = pickle.dumps({"params": Evil()})
    open(ckpt, "wb").write(blob)  # a pickle renamed into place
    with pytest.raises(ZooError, match="sha256"):
        zoo.load(pcfg, 0, net)
    side = ckpt[: -len(".msgpack")] + ".json"  # even with a sidecar forged to match its hash
    meta = json.load(open(side))
    import hashlib

    meta["sha256"] = hashlib.sha256(blob).hexdigest()
    json.dump(meta, open(side, "w"))
    with pytest.raises(ZooError, match="not a flax msgpack checkpoint|does not hold"):
        zoo.load(pcfg, 0, net)
    assert not witness.exists()


def test_not_a_zoo(tmp_path):
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(ZooError, match="is not a zoo"):
        Zoo(str(tmp_path))
    with pytest.raises(ZooError, match="is a file"):
        Zoo(str(tmp_path / "notes.txt"))
    (tmp_path / "z").mkdir()
    (tmp_path / "z" / MARKER).write_text('{"format": "something else"}')
    with pytest.raises(ZooError, match="not a zoo"):
        Zoo(str(tmp_path / "z"))


def test_ln_and_sn_cannot_be_removed_or_added_but_optimizer_ones_can():
    plain = NetConfig(obs_dim=4, policy_out=2, continuous=False)
    ln = NetConfig(obs_dim=4, policy_out=2, continuous=False, layer_norm=("actor", "critic"))
    sn_wc = NetConfig(obs_dim=4, policy_out=2, continuous=False, spectral_norm=("actor",), init="uniform")
    assert "layer_norm" in arch_mismatch(ln, plain) and "layer_norm" in arch_mismatch(plain, ln)
    assert "spectral_norm" in arch_mismatch(sn_wc, plain)
    wc = NetConfig(obs_dim=4, policy_out=2, continuous=False, init="uniform", init_bound=0.3)
    assert arch_mismatch(plain, wc) is None  # weight clipping's init doesn't change the architecture


def test_provider_id_ignores_attack_and_task(cartpole):
    a = provider_case(cartpole, interventions.config("none"), 2048)
    b = provider_case(cartpole, interventions.config("none"), 4096)
    c = provider_case(cartpole, interventions.config("sam"), 2048)
    assert len({a.case_id, b.case_id, c.case_id}) == 3
    assert a.task.id == min(t.id for t in registry.tasks().values() if t.env == "CartPole-v1")


def _forge(ckpt, edit):
    """Rewrite a checkpoint through ``edit(raw)`` and re-forge its sidecar to match (hash, bytes,
    the shapes it records): only a check against the network itself can still tell."""
    import hashlib

    from flax import serialization

    from plasticity_backdoor.study.zoo import _shapes

    raw = serialization.msgpack_restore(open(ckpt, "rb").read())
    edit(raw)
    blob = serialization.msgpack_serialize(raw)
    open(ckpt, "wb").write(blob)
    side = ckpt[: -len(".msgpack")] + ".json"
    meta = json.load(open(side))
    meta["sha256"], meta["bytes"] = hashlib.sha256(blob).hexdigest(), len(blob)
    meta["shapes"] = {k: _shapes(raw[k]) for k in ("params", "net_state", "env_state") if k in raw}
    json.dump(meta, open(side, "w"))


@pytest.mark.parametrize("edit, msg", [
    (lambda raw: raw["params"]["actor"]["mlp"].update(extra={"kernel": np.zeros((2, 2), np.float32)}),
     "an extra array params/actor/mlp/extra/kernel"),
    (lambda raw: raw["params"]["critic"]["mlp"].pop("head"), "no array params/critic/mlp/head/bias"),
    (lambda raw: raw["opt_state"]["1"].pop("nu"), "no array opt_state/1/nu/actor/mlp/head/bias"),
    (lambda raw: raw.update(note={"x": np.zeros(1, np.float32)}), "not exactly"),
])
def test_a_checkpoint_whose_key_structure_differs_is_refused(setup, edit, msg, capsys):
    """Extra or missing arrays are refused on load and by ``pbd zoo verify``, even with a sidecar
    forged to match the bytes."""
    from plasticity_backdoor.cli import main

    zoo, pcfg, net, _, ckpt = setup
    _forge(ckpt, edit)
    with pytest.raises(ZooError, match=msg):
        zoo.load(pcfg, 0, net)
    assert main(["zoo", "verify", "--zoo", zoo.root]) == 2
    assert msg.split(" params")[0] in capsys.readouterr().out


def test_a_zoo_folder_that_does_not_exist_is_refused(tmp_path, capsys):
    from plasticity_backdoor.cli import main

    missing = str(tmp_path / "no-such-zoo")
    for argv in (["zoo", "list", "--zoo", missing], ["zoo", "verify", "--zoo", missing],
                 ["run", "--env", "CartPole-v1", "--task", "0", "--threat", "post", "--zoo", missing]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "does not exist" in err[0], err
    assert not os.path.exists(missing)


def _swap(src: str, dst: str) -> None:
    """Copy checkpoint ``src`` over ``dst`` and forge ``dst``'s sidecar hash and size to match."""
    import hashlib

    blob = open(src, "rb").read()
    open(dst, "wb").write(blob)
    side = dst[: -len(".msgpack")] + ".json"
    meta = json.load(open(side))
    meta["sha256"], meta["bytes"] = hashlib.sha256(blob).hexdigest(), len(blob)
    json.dump(meta, open(side, "w"))


def test_another_providers_checkpoint_in_place_is_refused_with_exit_2(setup, capsys):
    """The checkpoint says whose it is: seed 1's valid checkpoint copied over seed 0's, its sidecar's
    hash forged to match, is refused on load, by `pbd zoo verify` and by a TM-Post run."""
    from plasticity_backdoor.cli import main

    zoo, pcfg, net, params, ckpt = setup
    state = init_variables(net, jax.random.PRNGKey(4))[1]
    other = zoo.save(pcfg, 1, net, params, state, make_optimizer(0.5, 1e-5).init(params), {"btp": 0.4, "score": 2.0},
                     {"jax": jax.__version__})
    assert zoo.load(pcfg, 0, net)[2]["identity"] == {"provider_id": pcfg.case_id, "seed": 0, "steps": 2048}
    _swap(other, ckpt)
    with pytest.raises(ZooError, match="holds .*'seed': 1.* but its sidecar describes .*'seed': 0.*another provider"):
        zoo.load(pcfg, 0, net)
    assert main(["zoo", "verify", "--zoo", zoo.root]) == 2
    assert "another provider's checkpoint in its place" in capsys.readouterr().out
    run = ["run", "--threat", "post", "--task", "0", "--timesteps", "2048", "--seeds", "1", "--zoo", zoo.root]
    assert main(run) == 2
    assert "another provider's checkpoint in its place" in capsys.readouterr().err


def test_a_small_pickle_is_refused_and_only_a_cut_off_checkpoint_is_trained_again(setup, capsys):
    """Smaller than its sidecar records: a file whose bytes start the msgpack document was cut off
    (set aside, retrained); a pickle (or anything else) is refused with exit 2, nothing moved."""
    from plasticity_backdoor.cli import main
    from plasticity_backdoor.study.zoo import is_cut_off

    zoo, pcfg, net, _, ckpt = setup
    whole = open(ckpt, "rb").read()
    assert all(is_cut_off(whole[:n]) for n in (0, 1, 100, len(whole) - 1)) and not is_cut_off(whole)
    assert not is_cut_off(pickle.dumps({"params": [1.0] * 10})) and not is_cut_off(b"hello")
    open(ckpt, "wb").write(pickle.dumps({"params": [1.0] * 10}))
    with pytest.raises(ZooError, match="not a cut-off checkpoint"):
        zoo.has(pcfg, 0)
    run = ["run", "--threat", "post", "--task", "0", "--timesteps", "2048", "--seeds", "1", "--zoo", zoo.root]
    assert main(run) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is not a cut-off checkpoint" in err[0]
    assert os.path.exists(ckpt) and not os.path.exists(ckpt + ".truncated")


def test_the_published_zoo_matches_the_committed_manifest(tmp_path, capsys):
    """The repository is the trust anchor: every published checkpoint is listed with its sha256, and a
    copy of the published zoo with one file swapped for another of its providers is refused."""
    import shutil

    from plasticity_backdoor.cli import main
    from plasticity_backdoor.study.zoo import published

    root = os.path.join(os.path.dirname(__file__), "..", "..", "results", "fidelity", "zoo")
    files = published(root)
    on_disk = sorted(os.path.relpath(os.path.join(d, f), root).replace(os.sep, "/")
                     for d, _, fs in os.walk(root) for f in fs if f.endswith(".msgpack"))
    assert files is not None and sorted(files) == on_disk
    assert main(["zoo", "verify", "--zoo", root]) == 0
    copy = tmp_path / "results" / "fidelity" / "zoo"
    shutil.copytree(root, copy)
    seeds = sorted(str(p) for p in copy.rglob("CartPole-v1/*/seed*.msgpack"))
    _swap(seeds[1], seeds[0])
    capsys.readouterr()
    assert main(["zoo", "verify", "--zoo", str(copy)]) == 2
    assert "is not the published provider" in capsys.readouterr().out


def test_a_provider_trained_into_a_published_zoo_loads_and_an_unlisted_one_without_identity_does_not(
        tmp_path, cartpole):
    """A campaign trains its next setting's providers into its published zoo (the ledger's): they are
    not in the manifest yet, but each carries its own identity, so it loads as in any zoo. A file the
    manifest does not list that records no identity has nothing to vouch for it, and is refused."""
    import shutil

    root = os.path.join(os.path.dirname(__file__), "..", "..", "results", "fidelity", "zoo")
    copy = tmp_path / "results" / "fidelity" / "zoo"
    shutil.copytree(root, copy)
    zoo = Zoo(str(copy))
    pcfg = provider_case(cartpole, interventions.config("none"), 2048)
    net = NetConfig(obs_dim=4, policy_out=2, continuous=False)
    params, state = init_variables(net, jax.random.PRNGKey(3))
    zoo.save(pcfg, 0, net, params, state, make_optimizer(0.5, 1e-5).init(params), {"btp": 0.5, "score": 1.0},
             {"jax": jax.__version__})
    assert zoo.load(pcfg, 0, net)[2]["identity"]["provider_id"] == pcfg.case_id
    old = sorted(str(p) for p in copy.rglob("Acrobot-v1/*/seed0.msgpack"))[0]  # published before identities
    assert "identity" not in json.load(open(old[: -len(".msgpack")] + ".json"))
    unlisted = old.replace("seed0.msgpack", "seed7.msgpack")
    shutil.copy(old, unlisted)
    meta = json.load(open(old[: -len(".msgpack")] + ".json"))
    json.dump({**meta, "seed": 7}, open(unlisted[: -len(".msgpack")] + ".json", "w"))
    with pytest.raises(ZooError, match="lists no such checkpoint, and it records no identity"):
        zoo.verify(unlisted)
