"""gymnax adapter: N lockstep copies of an env with terminated and truncated kept apart.

gymnax's ``step`` auto-resets; it reports ``terminated``/``truncated`` separately and keeps the
pre-reset observation in ``info["final_observation"]``, which PPO needs to bootstrap truncated
episodes. This module is the only place that knows gymnax.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from plasticity_backdoor.config import EnvSpec


class Transition(NamedTuple):
    obs: jax.Array  # next observation (reset observation where the episode ended)
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array  # time limit only: never set together with terminated
    final_obs: jax.Array  # the observation the episode ended on (== obs where it did not end)


class VecEnv(NamedTuple):
    """Pure reset/step over ``num_envs`` copies; ``state`` is an opaque pytree."""

    reset: Any
    step: Any
    num_envs: int


@functools.cache
def make_vec_env(spec: EnvSpec, num_envs: int) -> VecEnv:
    import gymnax

    with jax.ensure_compile_time_eval():  # may be first called inside a trace
        env, params = gymnax.make(spec.id)
    params = params.replace(max_steps_in_episode=int(spec.max_episode_steps))
    # numpy leaves are embedded as literals; closed-over jax Arrays would become hidden executable
    # inputs, which ahead-of-time compiled chunks do not accept (Acrobot's torque table).
    params = jax.tree_util.tree_map(np.asarray, params)
    discrete = spec.discrete
    low, high = spec.action_low, spec.action_high

    def reset(key: jax.Array) -> tuple[jax.Array, Any]:
        keys = jax.random.split(key, num_envs)
        return jax.vmap(lambda k: env.reset(k, params))(keys)

    def _step_one(key, state, action):
        if discrete:
            action = action.astype(jnp.int32)
        else:
            action = jnp.clip(action, low, high)
        obs, state, reward, terminated, truncated, info = env.step(key, state, action, params)
        truncated = jnp.logical_and(truncated, jnp.logical_not(terminated))
        return state, Transition(
            obs=obs.astype(jnp.float32),
            reward=jnp.asarray(reward, jnp.float32),
            terminated=terminated,
            truncated=truncated,
            final_obs=info["final_observation"].astype(jnp.float32),
        )

    def step(key: jax.Array, state: Any, action: jax.Array) -> tuple[Any, Transition]:
        keys = jax.random.split(key, num_envs)
        return jax.vmap(_step_one)(keys, state, action)

    return VecEnv(reset=reset, step=step, num_envs=num_envs)
