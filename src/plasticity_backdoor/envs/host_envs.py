"""Gymnasium vector envs that step on the host (Box2D, PyBullet, MuJoCo), S seeds x N envs at once.

One ``SyncVectorEnv`` holds every seed's N copies, so one jitted agent call serves all seeds per
vector step. Autoreset is same-step: a finished episode's last observation comes back as
``final_obs`` and ``obs`` is already the next episode's first one, exactly as the gymnax adapter
reports it. ``terminated`` and ``truncated`` stay apart (truncated is never set with terminated).
"""

from __future__ import annotations

import importlib
from typing import NamedTuple

import numpy as np

from plasticity_backdoor.config import ConfigError, EnvSpec

# family -> (module that must import, extra that installs it, what the family needs registered)
FAMILIES = {
    "box2d": ("Box2D", "box2d"),
    "pybullet": ("pybullet_envs_gymnasium", "pybullet"),
    "mujoco": ("mujoco", "mujoco"),
}


def is_host(spec: EnvSpec) -> bool:
    return spec.family in FAMILIES


def missing_extra(spec: EnvSpec) -> str | None:
    """The one-line reason a host env can't run here (its extra is not installed), or None."""
    if not is_host(spec):
        return None
    module, extra = FAMILIES[spec.family]
    for mod in ("gymnasium", module):
        try:
            importlib.import_module(mod)
        except ImportError:
            return (f"{spec.id} needs the '{extra}' extra ({mod} is not installed): "
                    f"pip install 'plasticity-backdoor[{extra}]'")
    return None


def require(spec: EnvSpec) -> None:
    why = missing_extra(spec)
    if why:
        raise ConfigError(why)


class HostStep(NamedTuple):
    """One vector step, (S, N, ...) numpy: float32 observations, float32 rewards, bool flags."""

    obs: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    final_obs: np.ndarray


def _make_one(spec: EnvSpec):
    import gymnasium as gym

    if spec.family == "pybullet":
        importlib.import_module("pybullet_envs_gymnasium")  # registers the *BulletEnv-v0 ids
    return lambda: gym.make(spec.id, max_episode_steps=int(spec.max_episode_steps))


class HostVecEnv:
    """S x N copies of a Gymnasium env stepped together; env (s, i) is seeded with seeds[s] + i."""

    def __init__(self, spec: EnvSpec, num_envs: int, seeds: list[int]) -> None:
        import gymnasium as gym

        require(spec)
        self.spec, self.num_envs, self.seeds = spec, num_envs, list(seeds)
        self.shape = (len(self.seeds), num_envs)
        total = len(self.seeds) * num_envs
        self._env = gym.vector.SyncVectorEnv([_make_one(spec) for _ in range(total)],
                                             autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
        space = self._env.single_observation_space
        if space.shape != (spec.obs_dim,):
            raise ConfigError(f"{spec.id}: observations have shape {space.shape}, envs.toml says "
                              f"obs_dim {spec.obs_dim}")
        self._discrete = spec.discrete

    def reset(self) -> np.ndarray:
        env_seeds = [int(s) + i for s in self.seeds for i in range(self.num_envs)]
        obs, _ = self._env.reset(seed=env_seeds)
        return self._shaped(obs)

    def step(self, action: np.ndarray) -> HostStep:
        flat = np.asarray(action).reshape((-1,) + np.shape(action)[2:])
        if self._discrete:
            flat = flat.astype(np.int64)
        else:
            flat = np.clip(flat, self.spec.action_low, self.spec.action_high)
        obs, reward, terminated, truncated, info = self._env.step(flat)
        terminated = np.asarray(terminated, bool)
        truncated = np.asarray(truncated, bool) & ~terminated
        final = obs
        ended = info.get("_final_obs")
        if ended is not None and np.any(ended):
            final = np.array(obs, copy=True)
            for i in np.flatnonzero(ended):
                final[i] = info["final_obs"][i]
        return HostStep(self._shaped(obs), np.asarray(reward, np.float32).reshape(self.shape),
                        terminated.reshape(self.shape), truncated.reshape(self.shape), self._shaped(final))

    def _shaped(self, obs: np.ndarray) -> np.ndarray:
        return np.asarray(obs, np.float32).reshape(self.shape + (self.spec.obs_dim,))

    def close(self) -> None:
        self._env.close()


def seed_ints(keys) -> list[int]:
    """Host env seeds from the run's JAX keys (one per seed), so host envs follow the same derivation."""
    import jax

    return [int(x) for x in np.asarray(jax.vmap(lambda k: jax.random.randint(
        jax.random.fold_in(k, 0x5EED), (), 0, 2**30))(keys))]
