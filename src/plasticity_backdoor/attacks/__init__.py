"""Backdoor attacks. ``common`` holds what all of them share (schedule, trigger, tampering, budget);
each attack file adds its reward rule (and, for UNIDOOR, its own state and host controller).
``get`` maps a name to it."""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp

from plasticity_backdoor import plugins
from plasticity_backdoor.attacks import badrl, badrl_to, common, sleepernets, trojdrl, unidoor
from plasticity_backdoor.attacks.common import Attack, AttackDyn, NoAttack
from plasticity_backdoor.config import ATTACKS_AVAILABLE, ATTACKS_PLANNED, AttackConfig, ConfigError
from plasticity_backdoor.config.case import ATTACK_RULES

_ATTACKS: dict[str, Attack] = {"none": NoAttack(), "trojdrl": trojdrl.TrojDRL(), "badrl": badrl.BadRL(),
                               "badrl-to": badrl_to.BadRLTO(), "sleepernets": sleepernets.SleeperNets(),
                               "unidoor": unidoor.UNIDOOR()}
common._KINDS.update(_ATTACKS)  # the attack state's init reads each attack's own extra state
ATTACK_RULES.update({name: attack.rule_tags for name, attack in _ATTACKS.items()})  # the case ids' rule tags
assert tuple(_ATTACKS) == ATTACKS_AVAILABLE  # the built-in ones; users' come by ``register``


def get(name: str) -> Attack:
    if name not in _ATTACKS:
        plugins.load()  # a user's attack registers when its module is imported
    if name in _ATTACKS:
        return _ATTACKS[name]
    if name in ATTACKS_PLANNED:
        raise ConfigError(f"attack {name!r} is not available yet; available: {', '.join(names())}")
    coming = f" (coming: {', '.join(ATTACKS_PLANNED)})" if ATTACKS_PLANNED else ""
    raise ConfigError(f"unknown attack {name!r}; available: {', '.join(names())}{coming}")


def names() -> tuple[str, ...]:
    return tuple(_ATTACKS)


def register(attack: Attack) -> Attack:
    """Add a user's attack (the one registry line of its own file). Its jitted code is its hooks
    (``reward``, ``observe``, ``post_rollout``, ...) over the numbers every attack has (``AttackDyn``:
    the trigger, the targets, the reward constants)."""
    if attack.name in _ATTACKS or not attack.name or any(c.isspace() or c in "+," for c in attack.name):
        raise ConfigError(f"attack name {attack.name!r} is taken or not a name; taken: {', '.join(names())}")
    _ATTACKS[attack.name] = attack
    common._KINDS[attack.name] = attack
    ATTACK_RULES[attack.name] = attack.rule_tags
    return attack


def make_config(name: str, env: Any, **overrides: Any) -> AttackConfig:
    """AttackConfig for ``name`` on ``env``: the env's schedule p (envs.toml; the evaluation keeps the
    protocol's p) and tamper period, the attack's env defaults, then the user's values."""
    attack = get(name)
    env_p = getattr(env, "poison_prob", None)
    base = {"poison_prob": env_p, "eval_prob": AttackConfig.poison_prob} if env_p is not None else {}
    if getattr(env, "tamper_period", None) is not None:
        base["tamper_period"] = env.tamper_period
    return AttackConfig(name=name, **{**base, **attack.config_defaults(env), **overrides})


def overrides(config: AttackConfig, env: Any) -> str:
    """Where ``config`` differs from ``make_config``'s on ``env`` (``--ap``, a grid's ``attack``
    table), as ``poison_period=16 budget_cap=1``; "" where it does not. The log-prob rule is left to
    its own label."""
    base = make_config(config.name, env)
    fmt = lambda v: f"{v:g}" if isinstance(v, float) else str(v)  # noqa: E731
    return " ".join(f"{k}={fmt(getattr(config, k))}" for k in AttackConfig.PARAMS
                    if k != "recompute_logp" and getattr(config, k) != getattr(base, k))


def dyn(cfg: Any) -> AttackDyn:
    """The attack's numbers for a case (every algorithm's: off-policy agents rescale the targets)."""
    env, a = cfg.env, cfg.attack
    f = lambda x: jnp.asarray(x, jnp.float32)
    units = cfg.task.units
    return AttackDyn(
        poison_prob=f(a.poison_prob if a.active else 0.0),
        budget=jnp.asarray(cfg.budget_vector_steps if a.active else 0, jnp.int32),
        dims=jnp.asarray([u.released_dim if a.released_dims and u.released_dim is not None else u.dim
                          for u in units], jnp.int32),
        values=jnp.asarray([u.value for u in units], jnp.float32),
        targets=jnp.asarray([list(u.target) for u in units], jnp.float32),
        eps=f(env.asr_eps),
        act_low=f(env.action_low),
        act_high=f(env.action_high),
        tamper_noise=f(a.tamper_noise),
        eval_prob=f(a.trigger_prob),
        gate=f(0.0 if get(a.name).hosted else 1.0),
        recompute_logp=f(1.0 if a.recompute_logp else 0.0),
        own=get(a.name).numbers(cfg),
    )


def from_legacy(leaves: list, template: Any) -> list:
    """The attack's part of a checkpoint's dynamic config as it was before ``AttackDyn.own`` (one
    record of every attack's numbers, ``common.LEGACY_DYN``), as ``template``'s leaves."""
    old = dict(zip(common.LEGACY_DYN, leaves, strict=True))
    fresh = template._replace(own={k: old[k] for k in template.own}, **{k: old[k] for k in template._fields
                                                                        if k != "own"})
    import jax

    return jax.tree_util.tree_leaves(fresh)
