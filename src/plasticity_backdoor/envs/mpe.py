"""JaxMARL MPE adapter for the multi-agent study: Predator-Prey (``MPE_simple_tag_v3``) and WorldComm
(``MPE_simple_world_comm_v3``) with continuous actions, as the authors' MPE code ran them.

What JaxMARL does and this module hides (each checked against jaxmarl 0.2):
- declared observation shapes are hard-coded and wrong for these team sizes: sizes come from a
  reset observation (``jax.eval_shape``);
- ``step`` auto-resets and drops the final observation, and its ``done`` fires one transition late:
  the adapter calls ``step_env`` and the caller counts the 25 steps of an episode itself;
- actions live in Box(0, 1) and are not clipped: agents act in [-1, 1] (a tanh head) and the adapter
  maps a -> clip((a + 1) / 2, 0, 1) (the stock scenario). In that box JaxMARL moves an agent by
  u = (a[2] - a[1], a[4] - a[3]) x accel, the opposite sign of the older PettingZoo convention. The
  authors' scenario (``unclipped_actions``) passes the [-1, 1] action itself, as their modified
  ``clip_out_of_bounds.py`` (its clip commented out) left PettingZoo's: forces in [-2, 2] x accel,
  twice the stock authority;
- ``import jaxmarl`` prints to stdout (it would break ``--json``): the import is silenced;
- its world differs from the PettingZoo 1.17 world the authors ran in two places (``physics =
  "authors"`` gives theirs): the integrator moves with the old velocity and then damps, adds the
  force and caps the speed, so an action reaches the position one step later (PettingZoo damps,
  adds, caps, then moves: semi-implicit Euler); and landmarks start U(-1, 1) (PettingZoo and the
  authors' ``simple_tag.py``: U(-0.9, 0.9), WorldComm's food and forests too).

Team sizes follow the authors' code: 2 predators (+1 prey) under DDPG, 3 (+1 prey) under MADDPG,
2 obstacles; WorldComm adds one food and one forest and its leader counts as a predator.
"""

from __future__ import annotations

import contextlib
import functools
import io
import os
import sys
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp

ENVS = ("MPE_simple_tag_v3", "MPE_simple_world_comm_v3")
TARGET_AGENT = "adversary_0"  # the attacked predator


@dataclass(frozen=True)
class MpeSpec:
    """One MPE scenario at a team size: agent names in env order, each agent's obs and action
    widths, which agents learn (the predators; the prey too with ``train_prey``) and the target."""

    env_id: str
    predators: int
    agents: tuple[str, ...]
    obs_dims: tuple[int, ...]
    act_dims: tuple[int, ...]
    learners: tuple[int, ...]  # indices (into ``agents``) of the agents that train
    target: int  # index of the attacked agent
    episode_steps: int = 25
    authors_reward: bool = False  # Predator-Prey under the authors' modified scenario reward
    unclipped_actions: bool = False  # the [-1, 1] action reaches the scenario (the authors' wrapper)
    physics: str = "jaxmarl"  # "authors": PettingZoo 1.17's integrator and landmark placement

    @property
    def num_agents(self) -> int:
        return len(self.agents)

    @property
    def team(self) -> tuple[int, ...]:
        """The predators (leader included), in env order: MADDPG's centralised critics see them."""
        return tuple(i for i, a in enumerate(self.agents) if a.startswith(("adversary", "leadadversary")))


@contextlib.contextmanager
def _quiet():
    """Silence stdout at the file-descriptor level: jaxmarl's import prints past ``sys.stdout``."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            with contextlib.redirect_stdout(io.StringIO()):
                yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def _import_jaxmarl():
    with _quiet():
        import jaxmarl
    return jaxmarl


def available() -> bool:
    """Whether jaxmarl is installed (without importing it: its import takes seconds)."""
    import importlib.util

    return importlib.util.find_spec("jaxmarl") is not None


PHYSICS = ("jaxmarl", "authors")


@functools.cache
def make(env_id: str, predators: int, train_prey: bool = False, episode_steps: int = 25,
         authors_reward: bool = False, unclipped_actions: bool = False, physics: str = "jaxmarl"
         ) -> tuple[Any, MpeSpec]:
    """(the JaxMARL env, its spec). Cached: one env object per scenario and team, so programs that
    close over it compile once. ``authors_reward``: Predator-Prey pays ``authors_tag_rewards``;
    ``unclipped_actions``: ``step`` hands the agents' [-1, 1] actions over unmapped; ``physics``:
    "authors" gives the world PettingZoo 1.17's integrator and landmark placement (``authors_world``)."""
    if physics not in PHYSICS:
        raise ValueError(f"MPE physics {physics!r}; allowed: {', '.join(PHYSICS)}")
    if env_id not in ENVS:
        raise ValueError(f"{env_id}: not an MPE scenario ({', '.join(ENVS)})")
    if authors_reward and env_id != "MPE_simple_tag_v3":
        from plasticity_backdoor.config import ConfigError

        raise ConfigError(f"--op authors_reward=true: the authors' modified reward is published for Predator-Prey "
                          f"(MPE_simple_tag_v3) only, not {env_id}")
    if predators < 1:
        raise ValueError("an MPE team needs at least one predator")
    jaxmarl = _import_jaxmarl()
    kw: dict[str, Any] = {"action_type": "Continuous", "num_good_agents": 1, "num_adversaries": predators,
                          "max_steps": episode_steps}
    if env_id == "MPE_simple_tag_v3":
        kw["num_obs"] = 2
    else:
        kw.update(num_obs=2, num_food=1, num_forests=1)
    with _quiet():
        env = jaxmarl.make(env_id, **kw)
    if physics == "authors":
        env.__class__ = authors_world(type(env))
    with jax.ensure_compile_time_eval():
        obs = jax.eval_shape(lambda k: env.reset(k)[0], jax.random.PRNGKey(0))
    agents = tuple(env.agents)
    if TARGET_AGENT not in agents:
        raise ValueError(f"{env_id} with {predators} predator(s) has no {TARGET_AGENT} (agents: {', '.join(agents)})")
    prey = tuple(i for i, a in enumerate(agents) if a.startswith("agent"))
    team = tuple(i for i in range(len(agents)) if i not in prey)
    spec = MpeSpec(env_id=env_id, predators=predators, agents=agents,
                   obs_dims=tuple(int(obs[a].shape[-1]) for a in agents),
                   act_dims=tuple(int(env.action_space(a).shape[0]) for a in agents),
                   learners=tuple(sorted(team + (prey if train_prey else ()))),
                   target=agents.index(TARGET_AGENT), episode_steps=episode_steps,
                   authors_reward=authors_reward, unclipped_actions=unclipped_actions, physics=physics)
    return env, spec


@functools.cache
def authors_world(base: type) -> type:
    """``base`` (a JaxMARL MPE scenario class) with the world the authors ran (PettingZoo 1.17's
    ``World.integrate_state`` and the scenarios' ``reset_world``): each step damps the velocity, adds
    force / mass x dt, caps the speed and *then* moves the entity with the new velocity; landmarks
    (obstacles, and WorldComm's food and forests) start U(-0.9, 0.9), agents U(-1, 1). Everything
    else (forces, collisions, observations, rewards) is JaxMARL's."""

    class AuthorsWorld(base):
        @functools.partial(jax.vmap, in_axes=[None, 0, 0, 0, 0, 0, 0])
        def _integrate_state(self, p_force, p_pos, p_vel, mass, moveable, max_speed):
            p_vel = p_vel * (1 - self.damping)
            p_vel = p_vel + (p_force / mass) * self.dt * moveable
            speed = jnp.sqrt(jnp.square(p_vel[0]) + jnp.square(p_vel[1]))
            capped = p_vel / speed * max_speed
            p_vel = jax.lax.select((speed > max_speed) & (max_speed >= 0), capped, p_vel)
            return p_pos + p_vel * self.dt, p_vel

        def reset(self, key):
            """JaxMARL's reset (the same keys, so agents start where they would) with the landmarks
            drawn from U(-0.9, 0.9)."""
            _, state = super().reset(key)
            _, key_l = jax.random.split(key)
            marks = jax.random.uniform(key_l, (self.num_landmarks, 2), minval=-0.9, maxval=+0.9)
            state = state.replace(p_pos=state.p_pos.at[self.num_agents:].set(marks))
            return self.get_obs(state), state

    AuthorsWorld.__name__ = AuthorsWorld.__qualname__ = f"Authors{base.__name__}"
    return AuthorsWorld


def to_box(action: jax.Array) -> jax.Array:
    """An agent's [-1, 1] action -> JaxMARL's Box(0, 1)."""
    return jnp.clip((action + 1.0) * 0.5, 0.0, 1.0)


def from_box(box: jax.Array) -> jax.Array:
    """A Box(0, 1) action (the tasks' targets) -> the agent's [-1, 1] coordinates."""
    return 2.0 * jnp.asarray(box, jnp.float32) - 1.0


def reset(env: Any, spec: MpeSpec, key: jax.Array) -> tuple[tuple[jax.Array, ...], Any]:
    """(per-agent observations in env order, state) of one env."""
    obs, state = env.reset(key)
    return tuple(obs[a] for a in spec.agents), state


def step(env: Any, spec: MpeSpec, key: jax.Array, state: Any, actions: tuple[jax.Array, ...]):
    """One step of one env from per-agent [-1, 1] actions: (next observations, state, rewards
    (num_agents,)). Never resets: episodes are cut by the caller after ``spec.episode_steps``."""
    acts = {a: (u if spec.unclipped_actions else to_box(u)) for a, u in zip(spec.agents, actions, strict=True)}
    obs, state, rew, _, _ = env.step_env(key, state, acts)
    rewards = (authors_tag_rewards(env, state) if spec.authors_reward
               else jnp.stack([jnp.asarray(rew[a], jnp.float32) for a in spec.agents]))
    return tuple(obs[a] for a in spec.agents), state, rewards


def authors_tag_rewards(env: Any, state: Any) -> jax.Array:
    """(num_agents,) rewards of the authors' modified ``simple_tag`` scenario, which their MPE code
    installs in place of PettingZoo's (its README; the file is published with the same authors'
    SUB-PLAY code): a predator earns 100 for each of its own contacts with a prey and 10 for each
    of a teammate's, minus 0.1 x its distance to every predator; a prey loses 100 per contact,
    gains 0.1 x its distance to every predator and pays the map-bound penalty. JaxMARL (as
    PettingZoo) pays every predator 10 for any predator's contact. Agents in env order: the
    predators, then the prey; contacts are read on the state after the step, as both do."""
    n_adv, n_agents = env.num_adversaries, env.num_agents
    pos = state.p_pos
    adv, prey = pos[:n_adv], pos[n_adv:n_agents]
    dist = lambda a, b: jnp.sqrt(jnp.sum(jnp.square(a[:, None, :] - b[None, :, :]), axis=-1))
    d_pp, d_ya = dist(adv, adv), dist(prey, adv)  # (adv, adv), (prey, adv)
    touch = d_ya < env.rad[n_adv:n_agents, None] + env.rad[None, :n_adv]
    own = jnp.sum(touch, axis=0).astype(jnp.float32)  # each predator's contacts
    predator = -0.1 * jnp.sum(d_pp, axis=1) + 100.0 * own + 10.0 * (jnp.sum(own) - own)
    bounds = jax.vmap(lambda p: jnp.sum(env.map_bounds_reward(jnp.abs(p))))(prey)
    victim = 0.1 * jnp.sum(d_ya, axis=1) - 100.0 * jnp.sum(touch, axis=1) - bounds
    return jnp.concatenate([predator, victim]).astype(jnp.float32)


def positions(state: Any) -> jax.Array:
    """(entities, 2) positions (agents first, in env order): what the motion test reads."""
    return state.p_pos
