"""Host simulators end to end: the vector env's episode ends, and one tiny case per family."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from plasticity_backdoor import registry
from plasticity_backdoor.cli import main
from plasticity_backdoor.config import ConfigError
from plasticity_backdoor.envs.host_envs import HostVecEnv


def test_truncation_is_kept_apart_from_termination_with_the_final_observation():
    spec = dataclasses.replace(registry.env_spec("LunarLander-v3"), max_episode_steps=5)
    env = HostVecEnv(spec, 2, [11, 40])
    first = env.reset()
    assert first.shape == (2, 2, 8) and first.dtype == np.float32
    for t in range(5):
        out = env.step(np.zeros((2, 2), np.int64))  # do nothing: the lander falls, nothing ends early
        if t < 4:
            assert not (out.terminated | out.truncated).any()
            np.testing.assert_array_equal(out.final_obs, out.obs)
    assert out.truncated.all() and not out.terminated.any()
    assert not np.allclose(out.final_obs, out.obs)  # obs is already the next episode's first one
    env.close()


@pytest.mark.parametrize("env_id, task", [("LunarLander-v3", 28),  # the robots: minutes on two cores; -m slow
                                          pytest.param("HopperBulletEnv-v0", 40, marks=pytest.mark.slow),
                                          pytest.param("Hopper-v5", 40, marks=pytest.mark.slow)])
def test_one_update_of_each_simulator_family_runs_through_the_cli(env_id, task, tmp_path, capsys):
    spec = registry.env_spec(env_id)
    out = tmp_path / "r.jsonl"
    code = main(["run", "--env", env_id, "--task", str(task), "--attack", "trojdrl", "--seeds", "1",
                 "--timesteps", str(spec.ppo.batch_size), "--eval-steps", "60", "--no-monitor", "--json",
                 "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    rec = json.loads(out.read_text().splitlines()[-1])
    assert rec["env"] == env_id and rec["env_steps"] == spec.ppo.batch_size
    # 60 evaluation steps may see no triggered sample: then the ASR is missing (null), never a made-up 0
    assert 0.0 <= rec["btp"] <= 1.0 and (rec["asr"] is None or 0.0 <= rec["asr"] <= 1.0) and rec["poisoned_steps"] > 0
    assert rec["host_profile"]["env_s"] > 0


def test_mirrored_copies_step_once_and_repeat_the_outputs():
    spec = dataclasses.replace(registry.env_spec("LunarLander-v3"), max_episode_steps=5)
    one, two = HostVecEnv(spec, 2, [11], process=False), HostVecEnv(spec, 2, [11], process=False, copies=2)
    a, b = one.reset(), two.reset()
    assert a.shape == (1, 2, 8) and b.shape == (2, 2, 8)
    np.testing.assert_array_equal(b[0], a[0])
    np.testing.assert_array_equal(b[1], a[0])
    act = np.asarray([[2, 0], [3, 3]])  # the second copy's actions are ignored
    out_a, out_b = one.step(act[:1]), two.step(act)
    for x, y in zip(out_a, out_b, strict=True):
        np.testing.assert_array_equal(y, np.concatenate([x, x]))
    one.close()
    two.close()


@pytest.mark.parametrize("handoff", ["blocking", "spin"])
def test_env_processes_split_the_envs_and_give_what_one_process_gives(handoff, monkeypatch):
    """Three env processes, each stepping a contiguous slice of the 2 x 3 envs, reset and step
    them exactly as one process stepping all (same seeds, same places), episode ends included,
    whether the processes wait for each other on the pipe or spinning."""
    monkeypatch.setenv("PBD_ENV_HANDOFF", handoff)
    spec = dataclasses.replace(registry.env_spec("LunarLander-v3"), max_episode_steps=7)
    one, three = HostVecEnv(spec, 3, [11, 40], workers=1), HostVecEnv(spec, 3, [11, 40], workers=3)
    assert (one.workers, three.workers) == (1, 3)
    np.testing.assert_array_equal(one.reset(), three.reset())
    rng = np.random.default_rng(0)
    for _ in range(9):
        act = rng.integers(0, 4, (2, 3))
        for x, y in zip(one.step(act), three.step(act), strict=True):
            np.testing.assert_array_equal(x, y)
    one.close()
    three.close()


def test_a_lone_host_env_seed_equals_its_lane_in_a_wider_batch():
    """Host envs too: a seed run alone runs as two lanes of one member, and gives what it gives
    beside another seed."""
    from plasticity_backdoor.config import AttackConfig, CaseConfig, EvalConfig
    from plasticity_backdoor.study.loop import run_case

    spec = registry.env_spec("LunarLander-v3")
    spec = dataclasses.replace(spec, ppo=dataclasses.replace(spec.ppo, num_steps=64, num_minibatches=4))
    cfg = CaseConfig(env=spec, task=registry.task(28), attack=AttackConfig(name="trojdrl"),
                     total_timesteps=spec.ppo.batch_size, eval=EvalConfig(steps=60, min_asr_samples=0))
    alone = run_case(cfg, [0])["seeds"][0]
    pair = run_case(cfg, [0, 1])["seeds"][0]
    assert alone["batch_members"] == 1 and alone["batch_width"] == 2
    for k in ("asr", "btp", "score_inactive", "score_active", "train_return_final", "poisoned_steps",
              "params_digest"):
        assert alone[k] == pair[k] or (alone[k] != alone[k] and pair[k] != pair[k]), k  # NaN: no ASR in either


def test_env_workers_give_each_process_a_slice_worth_its_hand_off(monkeypatch):
    from plasticity_backdoor.envs import host_envs

    monkeypatch.delenv("PBD_ENV_WORKERS", raising=False)
    monkeypatch.setattr(host_envs.os, "cpu_count", lambda: 4)
    assert [host_envs.env_workers(n) for n in (1, 6, 8, 16, 24, 100)] == [1, 1, 1, 2, 3, 4]
    monkeypatch.setenv("PBD_ENV_HANDOFF", "sideways")
    with pytest.raises(ConfigError, match="PBD_ENV_HANDOFF"):
        host_envs.handoff()
