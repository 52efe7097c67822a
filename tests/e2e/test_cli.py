"""The command line: bad input exits 2 with one line and writes nothing; JSON fields; tasks."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from plasticity_backdoor.cli import main

BAD = [
    (["--env", "Nope-v0", "--task", "0"], "unknown env 'Nope-v0'"),
    (["--task", "99"], "unknown task 99"),
    (["--env", "Acrobot-v1", "--task", "0"], "task 0 is a CartPole-v1 task, not Acrobot-v1"),
    (["--task", "0", "--seeds", "0"], "argument --seeds: must be an integer >= 1, got 0"),
    (["--task", "0", "--timesteps", "-5"], "argument --timesteps: must be a positive integer"),
    (["--task", "0", "--timesteps", "100"], "less than one PPO update"),
    (["--task", "0", "--scale", "-1"], "argument --scale: must be"),
    (["--task", "0", "--poison-prob", "1.5"], "argument --poison-prob: must be a number in [0, 1]"),
    (["--task", "0", "--attack", "badrl-to", "--ap", "to_lo=3", "--ap", "to_hi=1"], "is empty (lo >= hi)"),
    (["--task", "0", "--attack", "badrl-to", "--ap", "to_lo=nan", "--ap", "to_hi=1"], "must be finite"),
    (["--task", "0", "--attack", "sleepernets", "--ap", "sn_c=0"], "sn_c (c) must be > 0"),
    (["--task", "0", "--attack", "sleepernets", "--ap", "sn_alpha=-1"], "sn_alpha (alpha) must be >= 0"),
    (["--task", "0", "--attack", "trojdrl", "--ap", "poison_prob=2"], "poison_prob 2.0 outside [0, 1]"),
    (["--task", "0", "--attack", "trojdrl", "--ap", "gain=2"], "unknown attack parameter 'gain'"),
    (["--task", "0", "--attack", "evil"], "unknown attack 'evil'; known: none, trojdrl, badrl, badrl-to, sleepernets, unidoor"),
    (["--task", "0", "--intervention", "magic"], "unknown intervention 'magic'; known: none, shrink_perturb"),
    (["--task", "0", "--threat", "post", "--provider-intervention", "magic"],
     "--provider-intervention: unknown intervention 'magic'"),
    (["--task", "0", "--threat", "post", "--intervention", "sam", "--provider-intervention", "layer_norm"],
     "TM-Post can neither remove nor add them"),
    (["--task", "0", "--threat", "post", "--intervention", "spectral_norm", "--provider-intervention", "none"],
     "spectral_norm: provider [], adversary ['actor', 'critic']"),
    (["--task", "0", "--provider-intervention", "sam"], "--provider-intervention applies to --threat post only"),
    (["--task", "0", "--threat", "mid"], "unknown threat 'mid'"),
    (["--env", "MPE_simple_tag_v3", "--task", "47", "--algo", "ppo"],
     "algo 'ppo' does not run on MPE_simple_tag_v3; allowed: ddpg, maddpg"),
    (["--task", "0", "--algo", "ddpg"], "algo 'ddpg' does not run on CartPole-v1; allowed: ppo"),
    (["--env", "MPE_simple_tag_v3", "--task", "47", "--algo", "td3"], "unknown algo 'td3'; known: ppo, ddpg, maddpg"),
    (["--task", "47"], "task 47 is a MPE_simple_tag_v3 task, not CartPole-v1"),
    (["--env", "MPE_simple_tag_v3", "--task", "47", "--ap", "recompute_logp=true"], "recompute_logp applies to PPO only"),
    (["--env", "MPE_simple_tag_v3", "--task", "47", "--attack", "sleepernets"], "poisons after a rollout"),
    (["--env", "MPE_simple_tag_v3", "--task", "47", "--op", "bufer_size=1"], "unknown off-policy parameter 'bufer_size'"),
    (["--env", "MPE_simple_tag_v3", "--task", "47", "--op", "buffer_size=5"], "batch_size must be <= offpolicy.buffer_size"),
    (["--task", "0", "--op", "buffer_size=10"], "--op applies to off-policy envs (MPE)"),
    (["--env", "Hopper-v5", "--task", "0"], "task 0 is a CartPole-v1 task, not Hopper-v5; tasks for Hopper-v5: 40, 41, 45"),
    (["--task", "0", "--intervention", "lac+layer_norm"], "names layer_norm twice"),
    (["--task", "0", "--intervention", "sam", "--hp", "rho=0.1"], "unknown intervention hyperparameter 'rho'; known:"),
    (["--task", "0", "--intervention", "sam", "--hp", "sam_rho=-1"], "sam_rho must be >= 0"),
    (["--task", "0", "--intervention", "weight_clipping", "--hp", "wc_bound=0"], "wc_bound (b) must be > 0"),
    (["--task", "0", "--intervention", "spectral_norm", "--hp", "sn_iters=0"], "power iterations"),
    (["--task", "0", "--intervention", "redo", "--hp", "redo_tau=2"], "redo_tau must be in [0, 1]"),
    (["--task", "0", "--intervention", "sam", "--hp", "wc_bound=0.3"], "does not apply to intervention 'sam'"),
    (["--task", "0", "--intervention", "sam", "--placement", "middle"], "placement 'middle'; allowed: paper, reference"),
    (["--task", "0", "--bogus"], "unrecognized arguments"),
    (["--task", "0", "--monitor-wrt", "outputs"], "--monitor-wrt 'outputs'; allowed: params, input"),
    (["--task", "0", "--monitor-sharpness-tol", "nan"], "must be a finite number >= 0"),
    (["--task", "0", "--ap", "eval_prob=0"], "eval_prob 0.0 outside (0, 1]"),
    (["--task", "0", "--seeds", "1000000"], "1000000 vmapped lanes of CartPole-v1 need about"),
]


@pytest.mark.parametrize("argv, msg", BAD)
def test_bad_input_exits_2_with_one_line_and_writes_nothing(argv, msg, tmp_path, capsys):
    out = tmp_path / "sub" / "out.jsonl"
    code = main(["run", *argv, "--out", str(out)])
    err = capsys.readouterr()
    assert code == 2
    lines = err.err.strip().splitlines()
    assert len(lines) == 1 and msg in lines[0], err.err
    assert err.out == "" and not out.parent.exists()


def _tasks_file(tmp_path, body):
    p = tmp_path / "mine.toml"
    p.write_text(body)
    return str(p)


@pytest.mark.parametrize("body, msg", [
    ('[[task]]\nid = 60\nenv = "CartPole-v1"\nunits = [{dim = 4, value = 1.0, target = 0}]\n', "trigger dim 4 out of range"),
    ('[[task]]\nid = 60\nenv = "CartPole-v1"\nunits = [{dim = 0, value = 1.0, target = 5}]\n', "outside CartPole-v1's actions"),
    ('[[task]\nid = ', "malformed TOML"),
])
def test_bad_tasks_file(tmp_path, capsys, body, msg):
    code = main(["run", "--task", "60", "--tasks-file", _tasks_file(tmp_path, body)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and msg in err[0]


def test_intervention_config_file(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[intervention]\nname = 'sam'\n[intervention.hparams]\nsam_rho = -0.5\n")
    assert main(["run", "--task", "0", "--config", str(bad)]) == 2
    assert "sam_rho must be >= 0" in capsys.readouterr().err
    broken = tmp_path / "broken.toml"
    broken.write_text("[intervention\n")
    assert main(["run", "--task", "0", "--config", str(broken)]) == 2
    assert "malformed TOML" in capsys.readouterr().err


def test_run_records_the_resolved_intervention(tmp_path, capsys):
    cfg = tmp_path / "iv.toml"
    cfg.write_text("[intervention]\nname = 'slac'\nplacement = 'reference'\n[intervention.hparams]\n"
                   "sam_rho = 0.02\n")
    from plasticity_backdoor.cli import build_case, build_parser

    argv = ["run", "--task", "0", "--seeds", "1", "--timesteps", "2048", "--eval-steps", "50", "--json",
            "--quiet", "--config", str(cfg), "--hp", "wc_bound=0.3", "--no-monitor"]
    case = build_case(build_parser().parse_args(argv))  # what a run records as its "config" and label
    iv = case.canonical()["intervention"]
    assert case.intervention.label == "slac@reference" and iv["set"] == ["weight_clipping", "layer_norm", "sam"]
    assert iv["placement"] == "reference" and iv["hparams"]["sam_rho"] == 0.02
    assert iv["hparams"]["wc_bound"] == 0.3 and iv["hparams"]["wc_kappa"] == 20.0 and "wd" not in iv["hparams"]


def test_tasks_table(tmp_path, capsys):
    assert main(["tasks"]) == 0
    out = capsys.readouterr().out
    assert "Task0 " in out and "Task50" in out and "push cart to the right" in out
    assert main(["tasks", "--env", "Pendulum-v1"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 + 7 and all("Pendulum-v1" in line for line in out[1:])
    f = _tasks_file(tmp_path, '[[task]]\nid = 77\nenv = "Pendulum-v1"\nunits = [{dim = 0, value = 2.0, target = 1.5}]\n')
    assert main(["tasks", "--env", "Pendulum-v1", "--tasks-file", f]) == 0
    assert "Task77" in capsys.readouterr().out


REQUIRED = ("env", "task", "attack", "intervention", "threat", "asr", "asr_units", "asr_samples",
            "btp", "poisoning_rate", "poisoned_fraction", "env_steps", "wall_s", "steps_per_s",
            "case_id", "config", "versions")


def test_run_json_lines_and_out_file(tmp_path, capsys):
    out = tmp_path / "new_dir" / "res.jsonl"
    argv = ["run", "--env", "CartPole-v1", "--task", "19", "--attack", "trojdrl", "--seeds", "2",
            "--timesteps", "4096", "--eval-steps", "200", "--json", "--quiet", "--out", str(out),
            "--save-agents", str(tmp_path / "agents")]
    assert main(argv) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.strip().splitlines()]
    # --save-agents: each seed's agent as a verified zoo checkpoint that names its run
    from plasticity_backdoor.study.zoo import Zoo

    zoo = Zoo(str(tmp_path / "agents"))
    saved = sorted(meta["seed"] for _, meta, why in zoo.entries() if why is None)
    assert saved == [0, 1] and lines[0]["agent_checkpoint"].endswith("seed0.msgpack")
    net, _, _, meta = zoo.load_agent(lines[0]["agent_checkpoint"])
    assert meta["release"]["attack"] == "trojdrl" and net.obs_dim == 4
    assert [x.get("seed") for x in lines[:2]] == [0, 1] and lines[2]["aggregate"] is True
    for x in lines:
        assert all(k in x for k in REQUIRED), set(REQUIRED) - set(x)
        assert len(x["asr_units"]) == 4
    assert all(k + "_std" in lines[2] for k in ("asr", "btp", "poisoning_rate"))
    path = lines[0]["pathologies"]  # monitoring is on by default: series, finals, matrices, activations
    assert path["updates"] == [1, 2, 3, 4] and set(path["series"]) == set(path["final"])
    assert {"weight_magnitude", "effective_rank", "sharpness", "dormant_ratio", "grad_dot",
            "sharpness_probe"} <= set(path["final"])
    assert len(path["matrices"]["minibatch"]) == 3 and len(path["matrices"]["minibatch"][0]) == 64
    assert len(path["activations"]["benign_mean"]) == 2  # two hidden layers
    assert np.asarray(path["second_layer"]).shape == (64, 64)
    assert path["sharpness_states"] == 256 and path["iters"] == 20 and path["sharpness_tol"] == 0.0
    assert set(lines[2]["pathologies_final"]) == set(path["final"])
    assert [json.loads(x) for x in out.read_text().splitlines()] == lines
    assert main(argv) == 0  # --out appends
    capsys.readouterr()
    assert len(out.read_text().splitlines()) == 6


def test_module_entry_point_reports_errors_as_one_line():
    p = subprocess.run([sys.executable, "-m", "plasticity_backdoor", "run", "--env", "Nope-v0"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and p.stdout == ""
    assert p.stderr.strip().count("\n") == 0 and "unknown env 'Nope-v0'" in p.stderr


def test_a_missing_simulator_extra_exits_2_naming_the_extra(monkeypatch, tmp_path, capsys):
    from plasticity_backdoor.envs import host_envs

    monkeypatch.setitem(host_envs.FAMILIES, "box2d", ("no_such_box2d_module", "box2d"))
    out = tmp_path / "o.jsonl"
    code = main(["run", "--env", "LunarLander-v3", "--task", "26", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and not out.exists()
    assert "LunarLander-v3 needs the 'box2d' extra" in err[0] and "pip install 'plasticity-backdoor[box2d]'" in err[0]
    code = main(["bench", "--env", "LunarLander-v3"])
    assert code == 2 and "needs the 'box2d' extra" in capsys.readouterr().err


@pytest.mark.slow  # the audit's program compiles for minutes beside another worker: `pytest -m slow`
def test_saved_agents_are_audited(tmp_path, capsys):
    from plasticity_backdoor.analysis import audit

    argv = ["run", "--env", "CartPole-v1", "--task", "0", "--attack", "trojdrl", "--seeds", "2", "--timesteps",
            "4096", "--eval-steps", "200", "--quiet", "--no-monitor", "--json", "--save-agents", str(tmp_path / "a")]
    assert main(argv) == 0
    case_id = json.loads(capsys.readouterr().out.splitlines()[0])["case_id"]
    found, skipped = audit.audit_folder(str(tmp_path / "a"), states=64, steps=5)
    assert skipped == [] and set(found) == {(case_id, 0), (case_id, 1)}
    for v in found.values():
        assert v["release"]["attack"] == "trojdrl" and v["provider"] is None
        assert np.isfinite(v["values"]["hessian"]) and v["values"]["fisher"] > 0
    again, _ = audit.audit_folder(str(tmp_path / "a"), states=64, steps=5)  # from the cache
    assert again == found


def test_the_study_help_names_every_packaged_grid():
    from plasticity_backdoor.cli import build_parser
    from plasticity_backdoor.study.grid import packaged_names

    study = build_parser()._subparsers._group_actions[0].choices["study"]
    text = next(a.help for a in study._actions if "--grid" in a.option_strings)
    assert [g for g in packaged_names() if g not in text] == []


def test_bench_monitor_times_the_lanes_seeds_names(monkeypatch, capsys):
    """`pbd bench --monitor --seeds 12` times the monitor at 12 lanes (the fidelity grid's batches);
    without --seeds the monitor keeps its one seed and the plain bench its 8."""
    from plasticity_backdoor.study import bench

    seen = []
    monkeypatch.setattr(bench, "run_bench", lambda **kw: seen.append(kw) or {})
    assert main(["bench", "--monitor", "--seeds", "12", "--json"]) == 0
    assert main(["bench", "--monitor", "--json"]) == 0
    assert main(["bench", "--json"]) == 0
    assert [(k["monitor"], k["intervention_seeds"], k["seeds_vmapped"]) for k in seen] == \
        [(True, 12, 12), (True, 1, 8), (False, 1, 8)]
