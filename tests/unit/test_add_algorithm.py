"""The docs' "Add an algorithm" page, executed as written: its module saved as a file, its one
registry line, an env naming it; the loop then trains it with every record field a PPO run has."""

from __future__ import annotations

import dataclasses
import re
import sys
from pathlib import Path

from plasticity_backdoor import algos, interventions, registry
from plasticity_backdoor.attacks import make_config
from plasticity_backdoor.config import CaseConfig, EvalConfig

PAGE = Path(__file__).resolve().parents[2] / "docs" / "add-an-algorithm.md"


def _blocks(lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", PAGE.read_text(encoding="utf-8"), flags=re.S)


def test_the_worked_example_registers_in_one_line_and_trains_like_ppo(tmp_path, monkeypatch):
    module, line = _blocks("python")[:2]
    pkg = tmp_path / "docs_example"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a2c.py").write_text(module)
    monkeypatch.syspath_prepend(str(tmp_path))
    name, target = re.fullmatch(r'\s*"(\w+)": "([\w.]+:\w+)",\s*', line).groups()
    target = target.replace("plasticity_backdoor.algos.a2c", "docs_example.a2c")  # where the test saved it
    monkeypatch.setitem(algos.ALGORITHMS, name, target)
    monkeypatch.delitem(sys.modules, "docs_example.a2c", raising=False)
    monkeypatch.setattr(algos, "_LOADED", {k: v for k, v in algos._LOADED.items() if k != name})

    from plasticity_backdoor.study.loop import run_case

    env = registry.env_spec("CartPole-v1")
    env = dataclasses.replace(env, algos=(*env.algos, "a2c"))
    case = lambda algo: CaseConfig(env=env, task=registry.task(0), attack=make_config("trojdrl", env),
                                   intervention=interventions.config("none"), total_timesteps=2048, algo=algo,
                                   eval=EvalConfig(steps=600, min_asr_samples=0))  # triggered samples: an ASR
    a2c = algos.get("a2c")
    static = a2c.make_static(case("a2c"), 1)
    assert (static.ppo.update_epochs, static.ppo.num_minibatches) == (1, 1)
    got, ppo = run_case(case("a2c"), [0, 1])["seeds"], run_case(case("ppo"), [0, 1])["seeds"]
    assert set(got[0]) == set(ppo[0])  # every field a PPO record has, nothing else
    assert got[0]["params_digest"] != ppo[0]["params_digest"]  # a different learning rule ran
    assert all(0.0 <= r["asr"] <= 1.0 and 0.0 <= r["btp"] <= 1.0 for r in got)
