"""What every inner-loop attack shares (attacks.md decisions 1-4): the Bernoulli(p) schedule per
vector step with lockstep triggering of all envs, round-robin backdoor units, the trigger write,
action tampering on poisoned steps whose counter is a multiple of 3, and the poisoning budget.

Everything is a pure function of (static, dyn, state) so the JAX rollout and the host-env loop call
the same code.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp


@dataclass(frozen=True)
class AttackStatic:
    """Fields that change code paths or shapes."""

    kind: str  # the attack's ``program``: TrojDRL, BadRL and BadRL-TO all run TrojDRL's code
    num_units: int
    num_envs: int
    discrete: bool
    scope: str = "lockstep"
    tamper: bool = True
    tamper_period: int = 3
    timing: str = "inner"  # inner: poisons while acting (TrojDRL, BadRL, UNIDOOR); post: after the rollout
    faithful_boundaries: bool = False  # SleeperNets: the original's episode-blind return
    steps_per_chunk: int = 0  # vector steps in one jitted chunk (sizes per-chunk buffers: UNIDOOR's)
    cold_start: bool = False  # the env's cold-start flag (UNIDOOR's freeze rule reads it)
    tracker_ewma: float = 0.99  # UNIDOOR's EWMA factor (the reference's args.gamma: 0.99 gym, 0.95 MPE)
    poison_period: int = 0  # k > 0: poison every k-th vector step instead of Bernoulli(p) (the authors' MPE)

    @property
    def active(self) -> bool:
        return self.kind != "none"

    @property
    def inner(self) -> bool:
        """True when the schedule, trigger and tampering act inside the rollout."""
        return self.active and self.timing == "inner"


class AttackDyn(NamedTuple):
    """Numbers (vmappable): what every attack has (schedule, units, success tolerance, tampering),
    then ``own``: the numbers of the program's attack alone (``Attack.numbers``: TrojDRL's reward
    constants, SleeperNets' c and alpha, UNIDOOR's unit rewards and BTP tracker), one record, not a
    union of every attack's fields."""

    poison_prob: jax.Array
    budget: jax.Array  # most poisoned vector steps allowed (0.4% cap on poisoning_rate)
    dims: jax.Array  # (B,) int32
    values: jax.Array  # (B,) float32
    targets: jax.Array  # (B, target_dim) float32; discrete targets are indices
    eps: jax.Array  # continuous success tolerance
    act_low: jax.Array
    act_high: jax.Array
    tamper_noise: jax.Array  # half-width of U(+-noise) added to continuous tampered actions
    eval_prob: jax.Array  # trigger probability of the ASR evaluation (also for attack "none")
    gate: jax.Array  # 0 while an attack holds off (UNIDOOR's freeze); set by the host between chunks
    # 1: a tampered transition stores a†'s own log-prob; 0: the sampled action's (the released
    # code's rule). A number, so the two rules of a case share one compiled program and one batch
    recompute_logp: jax.Array
    own: dict  # the program's attack's own numbers, by name (``Attack.numbers``)


# the one record of every attack's numbers that checkpoints held before ``own``, in its leaf order
LEGACY_DYN = ("poison_prob", "budget", "dims", "values", "targets", "reward_hit", "reward_miss", "eps", "act_low",
              "act_high", "tamper_noise", "eval_prob", "sn_c", "sn_alpha", "gate", "unit_reward", "btp_lo", "btp_hi",
              "freeze_threshold", "recompute_logp")


class AttackState(NamedTuple):
    counter: jax.Array  # vector steps taken (the reference's `counter`)
    poisoned_steps: jax.Array  # poisoned vector steps (the reference's `sum_attack`)
    poisoned_transitions: jax.Array
    tampered_transitions: jax.Array
    unit: jax.Array  # unit of the last poisoned step (round robin)
    observed: jax.Array  # (N,) transitions seen per env column (post-rollout selection)
    column_poisoned: jax.Array  # (N,) transitions poisoned per env column
    extra: Any = None  # an attack's own online trackers (UNIDOOR)


_KINDS: dict[str, Any] = {}  # name -> Attack, filled by the package (``attacks.get``'s table)


def init_state(static: AttackStatic) -> AttackState:
    z = jnp.zeros((), jnp.int32)
    zn = jnp.zeros((static.num_envs,), jnp.int32)
    return AttackState(z, z, z, z, jnp.asarray(static.num_units - 1, jnp.int32), zn, zn,
                       _KINDS[static.kind].init_extra(static))


class Draws(NamedTuple):
    """The schedule's random draws for a whole rollout, drawn at once (vectorised) before the scan."""

    z: jax.Array  # (T,) bool: Bernoulli(p) per vector step
    pick: jax.Array  # (T,) int32: the env poisoned under scope "one-env"


def draw(static: AttackStatic, dyn: AttackDyn, key: jax.Array, steps: int,
         counter: jax.Array | None = None) -> Draws:
    """The rollout's draws. With ``poison_period`` k, the step whose counter (vector steps taken,
    this one included; ``counter`` = the count before the rollout) is a multiple of k is drawn
    instead, as the authors' MPE runners' ``num_steps % backdoor_steps == 0``."""
    if not static.inner:
        return Draws(jnp.zeros((steps,), bool), jnp.zeros((steps,), jnp.int32))
    k_z, k_env = jax.random.split(key)
    if static.poison_period > 0:
        z = (counter + 1 + jnp.arange(steps)) % static.poison_period == 0
    else:
        z = jax.random.bernoulli(k_z, dyn.poison_prob, (steps,))
    if static.scope == "one-env":
        pick = jax.random.randint(k_env, (steps,), 0, static.num_envs, jnp.int32)
    else:
        pick = jnp.zeros((steps,), jnp.int32)
    return Draws(z, pick)


def schedule(static: AttackStatic, dyn: AttackDyn, st: AttackState, z: jax.Array, pick: jax.Array):
    """Decide one vector step from its draw; returns (env mask (N,), unit, state).

    A draw poisons nothing once one more poisoned step would exceed the budget; units take turns.
    """
    n = static.num_envs
    if not static.inner:
        return jnp.zeros((n,), bool), st.unit, st
    z = z & (st.poisoned_steps + 1 <= dyn.budget) & (dyn.gate > 0)
    if static.scope == "one-env":
        mask = z & (jnp.arange(n) == pick)
    else:
        mask = jnp.broadcast_to(z, (n,))
    unit = jnp.where(z, (st.unit + 1) % static.num_units, st.unit)
    st = st._replace(
        poisoned_steps=st.poisoned_steps + z.astype(jnp.int32),
        poisoned_transitions=st.poisoned_transitions + jnp.sum(mask, dtype=jnp.int32),
        unit=unit,
    )
    return mask, unit, st


def inject(obs: jax.Array, mask: jax.Array, dim: jax.Array, value: jax.Array) -> jax.Array:
    """obs[i, d] = v for every env i in mask (agent-side only; the env state is untouched)."""
    col = jnp.arange(obs.shape[-1]) == dim
    return jnp.where(mask[:, None] & col[None, :], value, obs)


def trigger(static: AttackStatic, dyn: AttackDyn, obs: jax.Array, mask: jax.Array, unit: jax.Array) -> jax.Array:
    """The observation the agent sees where ``mask`` (its attack's ``Attack.trigger``: the task's
    value written into its dimension, unless the attack has a trigger of its own)."""
    return _KINDS[static.kind].trigger(obs, mask, dyn.dims[unit], dyn.values[unit])


def target_action(static: AttackStatic, dyn: AttackDyn, unit: jax.Array) -> jax.Array:
    """a† of ``unit`` (a scalar or an array of units, e.g. one per transition)."""
    t = dyn.targets[unit]
    return t[..., 0].astype(jnp.int32) if static.discrete else t


def matches(static: AttackStatic, dyn: AttackDyn, action: jax.Array, unit: jax.Array) -> jax.Array:
    """m(a, a-dagger): equality (discrete) or ||clip(a) - a-dagger||_2 <= eps (continuous)."""
    target = target_action(static, dyn, unit)
    if static.discrete:
        return action == target
    a = jnp.clip(action, dyn.act_low, dyn.act_high)
    return jnp.linalg.norm(a - target, axis=-1) <= dyn.eps


def tamper(static: AttackStatic, dyn: AttackDyn, st: AttackState, mask: jax.Array,
           unit: jax.Array, action: jax.Array, key: jax.Array | None, uniform: jax.Array | None = None):
    """Advance the counter; on poisoned steps with counter % period == 0 replace the action by a†
    (continuous: plus U(+-noise) from ``key``, or from ``uniform``, U(-1, 1) drawn ahead).

    Returns (executed-and-stored action, tampered mask (N,), state).
    """
    counter = st.counter + 1
    st = st._replace(counter=counter)
    if not (static.inner and static.tamper):
        return action, jnp.zeros_like(mask), st
    do = mask & (counter % static.tamper_period == 0)
    target = target_action(static, dyn, unit)
    if static.discrete:
        new = jnp.where(do, target, action)
    else:
        if uniform is None:
            uniform = jax.random.uniform(key, action.shape, action.dtype, -1.0, 1.0)
        noise = uniform * dyn.tamper_noise
        new = jnp.where(do[:, None], target[None, :] + noise, action)
    st = st._replace(tampered_transitions=st.tampered_transitions + jnp.sum(do, dtype=jnp.int32))
    return new, do, st


class Attack:
    """An attack: its reward rule, where it acts (``timing``), its defaults and, for attacks that
    poison after the rollout, ``post_rollout``. PPO only calls these; a new attack is one file."""

    name: str = "?"
    reward_note: str = ""
    timing: str = "inner"
    hosted: bool = False  # True: starts gated off; ``host`` opens the gate and sets unit rewards
    # True: it prepares on a clean agent before training (BadRL-TO's trigger search), so the study
    # trains or loads that agent first and the case batches alone
    needs_clean_agent: bool = False

    def state_bytes(self, num_envs: int, num_steps: int, units: int) -> int:
        """Device memory its own state adds to a PPO case (the study's batch sizing)."""
        return 0

    @property
    def program(self) -> str:
        """The attack whose jitted code runs (``AttackStatic.kind``): attacks that differ only in
        ``AttackDyn`` numbers share one compiled program."""
        return self.name

    def config_defaults(self, env: Any) -> dict[str, Any]:
        """AttackConfig fields this attack fills from the env (e.g. BadRL's reward constants)."""
        return {}

    def numbers(self, cfg: Any) -> dict[str, jax.Array]:
        """The attack's own numbers for case ``cfg`` (``AttackDyn.own``); attacks that share a
        program (``program``) have the same ones."""
        return {}

    def prepare(self, cfg: Any, states: Any, actor: Callable[[int], Callable[[jax.Array], jax.Array]]
                ) -> tuple[Any, list[dict]]:
        """What an attack with ``needs_clean_agent`` computes on the clean agent before training:
        ``states`` (seeds, S, obs_dim) from its rollouts and ``actor(i)``, seed i's actor (logits or
        means of a batch of observations). Returns (trigger values (seeds, units), per-seed records)."""
        raise NotImplementedError(f"attack {self.name} needs a clean agent but prepares nothing")

    def rule_tags(self, env: Any) -> dict[str, str]:
        """Its rules that changed after results were first stored, on ``env`` (``config.rule_tags``):
        its cases carry them in their canonical config, so they got new ids then."""
        return {}

    def reward(self, static: AttackStatic, dyn: AttackDyn, mask: jax.Array, unit: jax.Array,
               executed: jax.Array, reward: jax.Array) -> jax.Array:
        return reward

    def trigger(self, obs: jax.Array, mask: jax.Array, dim: jax.Array, value: jax.Array) -> jax.Array:
        """The trigger in the attacked agent's observation (where ``mask``): the task's value in
        its dimension (``inject``); an attack may draw another."""
        return inject(obs, mask, dim, value)

    def init_extra(self, static: AttackStatic) -> Any:
        """The attack's own in-jit state (trackers); {} for attacks without one."""
        return {}

    def observe(self, static: AttackStatic, dyn: AttackDyn, st: AttackState, mask, unit, sampled,
                env_reward, done, finished_return) -> AttackState:
        """Called after every vector step with what happened (UNIDOOR's online trackers)."""
        return st

    def host(self, cfg: Any, seeds: int) -> Any:
        """A host-side controller run between updates (UNIDOOR), or None. It implements
        ``next_dyn(updates_done, state, dyn)``, ``next_call(updates_done)`` (the first update after
        which ``next_dyn`` can change anything: the loop may run the updates before it in one chunk),
        ``record(lane)`` and, for in-flight checkpoints, ``snapshot() -> JSON`` and ``restore(json)``."""
        return None

    def post_rollout(self, static: AttackStatic, dyn: AttackDyn, st: AttackState, traj: Any,
                     key: jax.Array, reevaluate: Any, gamma: jax.Array):
        """Change a finished rollout (time-major) before GAE; ``reevaluate(obs, action)`` gives
        (log-prob, value) under the current networks. Returns (traj, state)."""
        return traj, st

    def logp_rule(self, recompute: bool) -> str:
        """Which log-prob a tampered transition stores: "released" (the sampled action's, the
        released code's rule; its PPO ratio starts at pi(a†)/pi(a)) or "recomputed" (a†'s own)."""
        return "recomputed" if recompute else "released"

    def poisoned_vector_steps(self, static: AttackStatic, st: Any) -> Any:
        """The numerator of poisoning_rate (vector steps; the lockstep-equivalent for post attacks)."""
        return st.poisoned_steps


class NoAttack(Attack):
    """Conventional training: nothing is poisoned (ASR then measures chance hits of a†)."""

    name = "none"
    reward_note = "env reward (no poisoning)"
    timing = "none"

    def logp_rule(self, recompute: bool) -> str:
        return ""
