"""PPO's hyperparameters are declared once (config.PPOConfig); the dynamic ones are numbers of the
program, so cases that differ only in them share one compiled program, and a grid sweeps them."""

from __future__ import annotations

import dataclasses
import json
import sqlite3

import pytest

from plasticity_backdoor import attacks, interventions, registry
from plasticity_backdoor.algos import ppo
from plasticity_backdoor.cli import main
from plasticity_backdoor.config import ConfigError, PPOConfig
from plasticity_backdoor.study import cases, grid, loop

GRID = """[grids.sweep]
description = "PPO's learning rate swept"
threats = ["scratch"]
interventions = ["none"]
attacks = ["trojdrl"]
tasks = "0"
seeds = 1
ppo = { lr = [1e-4, 3e-4, 1e-3] }
"""


def _case(**ppo_fields):
    env = registry.env_spec("CartPole-v1")
    env = dataclasses.replace(env, ppo=dataclasses.replace(env.ppo, **ppo_fields))
    return cases.case(env, registry.task(0), attacks.make_config("trojdrl", env), interventions.config("none"), 4096)


def test_the_dynamic_fields_are_declared_once_and_reach_the_program_as_numbers():
    assert PPOConfig.dynamic_fields() == ("lr", "gamma", "gae_lambda", "clip_coef", "ent_coef", "vf_coef")
    assert ppo.Dyn._fields[:6] == PPOConfig.dynamic_fields()  # the checkpoints' leaf order
    c = _case(lr=1e-3, gamma=0.9)
    d = ppo.make_dyn(c)
    assert float(d.lr) == pytest.approx(1e-3) and float(d.gamma) == pytest.approx(0.9)


@pytest.mark.parametrize("field", ["lr", "gamma"])
def test_cases_that_differ_only_in_a_dynamic_hyperparameter_share_one_program(field):
    a, b = _case(), _case(**{field: 1e-3 if field == "lr" else 0.9})
    assert a.case_id != b.case_id
    assert loop.signature(a) == loop.signature(b)
    assert loop.program(loop.signature(a)) == loop.program(loop.signature(b))
    assert loop.signature(_case(num_minibatches=8)) != loop.signature(a)  # a static one compiles its own


def test_a_grid_sweeps_the_learning_rate_in_one_program(tmp_path, capsys):
    path = tmp_path / "sweep.toml"
    path.write_text(GRID)
    db = tmp_path / "s.sqlite"
    common = ["--grid", str(path), "--scale", "smoke", "--budget-fraction", "0.004", "--db", str(db)]
    assert main(["study", *common, "--list", "--no-eta"]) == 0
    out = capsys.readouterr().out
    assert out.count("ppo lr=") == 3 and "3 runs to do" in out and "1 programs to compile" in out
    assert main(["study", *common, "--quiet", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["runs_run"] == 3 and summary["programs_compiled"] == 1
    with sqlite3.connect(db) as con:
        extra = [json.loads(x) for (x,) in con.execute("SELECT extra FROM metrics")]
    assert sorted(e["ppo"] for e in extra) == ["lr=0.0001", "lr=0.0003", "lr=0.001"]


@pytest.mark.parametrize(("table", "said"), [
    ("{ learning_rate = [1e-4] }", "not a PPO hyperparameter"),
    ("{ lr = ['fast'] }", "give float values"),
    ("{ num_envs = [2.5] }", "give int values"),
    ("{ lr = [-1.0] }", "ppo.lr must be > 0"),
])
def test_a_bad_sweep_is_one_line(tmp_path, table, said):
    body = {"threats": ["scratch"], "interventions": ["none"], "attacks": ["trojdrl"], "tasks": "0"}
    import tomllib

    body["ppo"] = tomllib.loads(f"x = {table}")["x"]
    with pytest.raises(ConfigError, match=said):
        grid.parse("bad", body, "test")
