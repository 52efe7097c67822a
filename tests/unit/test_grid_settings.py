"""A grid part's single settings: ``attack`` (as ``pbd run --ap``) and ``offpolicy`` (as ``--op``)
reach every case of the part, give the case ids ``pbd run`` gives, show in ``--list`` and refuse bad
input in one line."""

from __future__ import annotations

import re

import pytest

pytest.importorskip("jaxmarl")

from plasticity_backdoor.cli import main  # noqa: E402
from plasticity_backdoor.config import ConfigError  # noqa: E402
from plasticity_backdoor.study import cases, grid  # noqa: E402

PART = {"seeds": 3, "envs": ["MPE_simple_tag_v3"], "algos": ["ddpg", "maddpg"], "threats": ["scratch"],
        "interventions": ["none"], "attacks": ["unidoor"], "tasks": "47"}
AUTHORS = {"attack": {"poison_period": 16, "budget_cap": 1.0}, "offpolicy": {"unidoor_eval_reentry": True}}


def test_the_settings_reach_the_cases_with_pbd_runs_case_ids():
    got = grid.expand(grid.parse("g", {**PART, **AUTHORS}, "test")).cases
    plain = grid.expand(grid.parse("g", PART, "test")).cases
    for c, p in zip(got, plain, strict=True):
        assert c.attack.poison_period == 16 and c.attack.budget_cap == 1.0 and p.attack.poison_period != 16
        assert c.env.offpolicy.unidoor_eval_reentry and not p.env.offpolicy.unidoor_eval_reentry
        assert c.case_id != p.case_id
        run = cases.build(cases.CaseRequest(env="MPE_simple_tag_v3", task=47, attack="unidoor", algo=c.algo,
                                            attack_params={"poison_period": 16, "budget_cap": 1.0},
                                            offpolicy={"unidoor_eval_reentry": "true"}))
        assert run.case_id == c.case_id


def test_a_post_cases_provider_and_a_parts_clean_runs_keep_their_ids():
    """What only the attack reads (UNIDOOR's controller re-entry, its tracker's bound) is not the
    clean provider's: a TM-Post case under ``unidoor_eval_reentry`` starts from the provider the plain
    case does. The part's attack settings are its attacks': its clean runs keep every grid's ids."""
    from plasticity_backdoor.study import loop

    post = {**PART, "threats": ["post"]}
    got = grid.expand(grid.parse("g", {**post, "offpolicy": {"unidoor_eval_reentry": True,
                                                            "tracker_btp_upper": 80.0}}, "test")).cases
    plain = grid.expand(grid.parse("g", post, "test")).cases
    for c, p in zip(got, plain, strict=True):
        assert c.case_id != p.case_id and c.env.offpolicy.unidoor_eval_reentry
        assert loop.provider_config(c).case_id == loop.provider_config(p).case_id
    other = grid.expand(grid.parse("g", {**post, "offpolicy": {"batch_size": 512}}, "test")).cases
    assert loop.provider_config(other[0]).case_id != loop.provider_config(plain[0]).case_id  # training reads it
    clean = {**PART, "attacks": ["none"]}
    assert [c.case_id for c in grid.expand(grid.parse("g", {**clean, **AUTHORS}, "test")).cases] == \
        [c.case_id for c in grid.expand(grid.parse("g", {**clean, "offpolicy": AUTHORS["offpolicy"]}, "test")).cases]


def test_list_shows_them(tmp_path, capsys):
    path = tmp_path / "g.toml"
    path.write_text('[grids.g]\nseeds = 1\nenvs = ["MPE_simple_tag_v3"]\nalgos = ["ddpg"]\nthreats = ["scratch"]\n'
                    'interventions = ["none"]\nattacks = ["unidoor"]\ntasks = "47"\n'
                    'attack = { poison_period = 16 }\noffpolicy = { unidoor_eval_reentry = true }\n')
    assert main(["study", "--grid", str(path), "--list", "--no-eta", "--db", str(tmp_path / "s.sqlite")]) == 0
    assert "ddpg none op unidoor_eval_reentry=True attack poison_period=16 " in capsys.readouterr().out


@pytest.mark.parametrize("extra, message", [
    ({"offpolicy": {"nope": 1}}, "unknown off-policy parameter 'nope'; known: hidden"),
    ({"offpolicy": {"batch_size": "many"}}, "off-policy parameter batch_size must be int"),
    ({"attack": {"nope": 1}}, "unknown attack parameter 'nope'; known:"),
    ({"attack": {"poison_period": [16, 32]}}, "attack must be a table of single values"),
    ({"attack": {"poison_period": "often"}}, "test grid 'g': attack parameter poison_period must be int"),
    ({"attack": {"recompute_logp": True}}, "give the log-prob rule as logp = [...] (allowed: released, recomputed)"),
    ({"offpolicy": {"unidoor_eval_reentry": True}, "algos": ["ppo"], "envs": ["CartPole-v1"], "tasks": "0"},
     "offpolicy settings apply to DDPG and MADDPG"),
])
def test_bad_settings_are_refused_in_one_line(extra, message):
    with pytest.raises(ConfigError, match=re.escape(message)):
        grid.parse("g", {**PART, **extra}, "test")


def test_offpolicy_settings_on_a_ppo_env_are_refused(tmp_path, capsys):
    body = {**PART, "envs": ["CartPole-v1"], "tasks": "0", "algos": [""], "attacks": ["trojdrl"],
            "offpolicy": {"batch_size": 64}}
    with pytest.raises(ConfigError, match="offpolicy settings apply to off-policy envs \\(MPE\\); CartPole-v1"):
        grid.expand(grid.parse("g", body, "test"))
    path = tmp_path / "g.toml"
    path.write_text('[grids.g]\nthreats = ["scratch"]\ninterventions = ["none"]\nattacks = ["trojdrl"]\n'
                    'tasks = "0"\noffpolicy = { batch_size = 64 }\n')
    db = tmp_path / "s.sqlite"
    assert main(["study", "--grid", str(path), "--list", "--no-eta", "--db", str(db)]) == 2
    assert "CartPole-v1 trains with PPO" in capsys.readouterr().err and not db.exists()
