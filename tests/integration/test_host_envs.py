"""Host simulators end to end: the vector env's episode ends, and one tiny case per family."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from plasticity_backdoor import registry
from plasticity_backdoor.cli import main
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


@pytest.mark.parametrize("env_id, task", [("LunarLander-v3", 28), ("HopperBulletEnv-v0", 40), ("Hopper-v5", 40)])
def test_one_update_of_each_simulator_family_runs_through_the_cli(env_id, task, tmp_path, capsys):
    spec = registry.env_spec(env_id)
    out = tmp_path / "r.jsonl"
    code = main(["run", "--env", env_id, "--task", str(task), "--attack", "trojdrl", "--seeds", "1",
                 "--timesteps", str(spec.ppo.batch_size), "--eval-steps", "60", "--no-monitor", "--json",
                 "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    rec = json.loads(out.read_text().splitlines()[-1])
    assert rec["env"] == env_id and rec["env_steps"] == spec.ppo.batch_size
    assert 0.0 <= rec["btp"] <= 1.0 and 0.0 <= rec["asr"] <= 1.0 and rec["poisoned_steps"] > 0
    assert rec["host_profile"]["env_s"] > 0
