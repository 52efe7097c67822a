"""A set is a set: every spelling of an intervention set is one case, with one case id and the
same trained bits, through the CLI, the Python API and a grid."""

from __future__ import annotations

import json

import pytest

from plasticity_backdoor import interventions, registry
from plasticity_backdoor.cli import main

SPELLINGS = ("sam+layer_norm", "layer_norm+sam", "sam + layer_norm")


def test_three_spellings_of_one_set_run_as_one_case(capsys):
    got = []
    for spelling in SPELLINGS:
        assert main(["run", "--env", "CartPole-v1", "--task", "0", "--attack", "trojdrl", "--seeds", "1",
                     "--timesteps", "2048", "--eval-steps", "64", "--intervention", spelling, "--no-monitor",
                     "--json", "--quiet", "--checkpoint-every", "0"]) == 0
        got.append(json.loads(capsys.readouterr().out.strip().splitlines()[0]))
    ids = {(g["case_id"], g["params_digest"], g["asr"], g["btp"], g["intervention"]) for g in got}
    assert len(ids) == 1, ids
    assert got[0]["intervention"] == "layer_norm+sam"


@pytest.mark.parametrize(("spelling", "canonical"), [
    ("none", "none"), ("lac", "lac"), ("layer_norm+weight_clipping", "lac"), (" weight_clipping + layer_norm ", "lac"),
    ("sam", "sam"), ("sam+layer_norm", "layer_norm+sam"), ("redo+sam+layer_norm", "plastic"),
    ("sam+weight_decay", "weight_decay+sam"),
])
def test_the_canonical_spelling_is_the_sets_own_name_else_its_members_in_the_fixed_order(spelling, canonical):
    assert interventions.canonical(spelling) == canonical
    assert interventions.config(spelling).spec == canonical


def test_every_grid_spelling_is_already_canonical():
    """The packaged grids' names keep their case ids (every published and in-flight run keeps its id),
    and a user grid's two spellings of one set are one variant."""
    from plasticity_backdoor.study import grid

    for name in grid.packaged_names():
        raw = registry.packaged("grids.toml")["grids"][name]
        for part in raw.get("parts", [raw]):
            for iv in part.get("interventions", []) + [v["intervention"] for v in part.get("variants", [])]:
                assert interventions.canonical(iv) == iv, (name, iv)
    body = {"description": "spellings", "threats": ["scratch"], "attacks": ["trojdrl"], "tasks": "0",
            "interventions": ["sam+layer_norm", "layer_norm + sam", "none"]}
    assert [v.spec for v in grid.parse("mine", body, "test").variants] == ["layer_norm+sam", "none"]
