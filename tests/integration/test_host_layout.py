"""The host envs' layout (which processes step them) is measured on the machine, once, and the
choice changes no bits."""

from __future__ import annotations

import json

import pytest

from plasticity_backdoor import registry
from plasticity_backdoor.algos import host_layout
from plasticity_backdoor.config import CaseConfig, ConfigError, EvalConfig
from plasticity_backdoor.study.loop import run_case


def _case():
    spec = registry.env_spec("LunarLander-v3")
    from plasticity_backdoor import attacks

    return CaseConfig(env=spec, task=registry.task(28), attack=attacks.make_config("trojdrl", spec),
                      total_timesteps=spec.ppo.batch_size, eval=EvalConfig(steps=60, min_asr_samples=0))


def test_the_first_run_measures_each_layout_caches_the_fastest_and_the_next_reads_it(tmp_path, monkeypatch, capsys):
    cache = tmp_path / "layout.json"
    monkeypatch.setenv("PBD_LAYOUT_CACHE", str(cache))
    for name in ("PBD_ENV_LAYOUT", "PBD_ENV_PROCESS", "PBD_ENV_WORKERS"):
        monkeypatch.delenv(name, raising=False)
    cfg = _case()
    first = run_case(cfg, [0])["seeds"][0]
    said = capsys.readouterr().err
    assert "env layout measured on this machine" in said and "in-process" in said
    entry = next(iter(json.loads(cache.read_text()).values()))
    speeds = {int(k): v for k, v in entry["vector_steps_per_s"].items()}
    assert set(speeds) == set(host_layout.candidates(2 * cfg.env.ppo.num_envs))
    assert entry["workers"] == max(speeds, key=speeds.get) and all(v > 0 for v in speeds.values())
    # the next run reads the choice; a forced other layout gives the same bits
    again = run_case(cfg, [0])["seeds"][0]
    assert "env layout measured" not in capsys.readouterr().err
    other = 1 if entry["workers"] == 0 else 0
    monkeypatch.setenv("PBD_ENV_PROCESS", "0" if other == 0 else "1")
    monkeypatch.setenv("PBD_ENV_WORKERS", "1")
    forced = run_case(cfg, [0])["seeds"][0]
    for k in ("asr", "btp", "train_return_final", "poisoned_steps", "params_digest"):
        same = first[k] == again[k] == forced[k] or all(x[k] != x[k] for x in (first, again, forced))  # NaN: no ASR
        assert same, k


def test_a_forced_or_unknown_layout(monkeypatch):
    for name in ("PBD_ENV_PROCESS", "PBD_ENV_WORKERS"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("PBD_ENV_LAYOUT", "measure")
    assert host_layout.forced(16) is None
    monkeypatch.setenv("PBD_ENV_PROCESS", "0")
    assert host_layout.forced(16) == 0
    monkeypatch.setenv("PBD_ENV_PROCESS", "auto")
    monkeypatch.setenv("PBD_ENV_LAYOUT", "sometimes")
    with pytest.raises(ConfigError, match="PBD_ENV_LAYOUT"):
        host_layout.forced(16)
