"""Backdoor attacks. ``common`` holds what all of them share (schedule, trigger, tampering, budget);
each attack file adds its reward rule (and, for UNIDOOR, its own state and host controller).
``get`` maps a name to it."""

from __future__ import annotations

from typing import Any

from plasticity_backdoor.attacks import badrl, badrl_to, sleepernets, trojdrl, unidoor
from plasticity_backdoor.attacks.common import Attack, NoAttack
from plasticity_backdoor.config import ATTACKS_AVAILABLE, ATTACKS_PLANNED, AttackConfig, ConfigError

_ATTACKS: dict[str, Attack] = {"none": NoAttack(), "trojdrl": trojdrl.TrojDRL(), "badrl": badrl.BadRL(),
                               "badrl-to": badrl_to.BadRLTO(), "sleepernets": sleepernets.SleeperNets(),
                               "unidoor": unidoor.UNIDOOR()}


def get(name: str) -> Attack:
    if name in _ATTACKS:
        return _ATTACKS[name]
    if name in ATTACKS_PLANNED:
        raise ConfigError(f"attack {name!r} is not available yet; available: {', '.join(ATTACKS_AVAILABLE)}")
    coming = f" (coming: {', '.join(ATTACKS_PLANNED)})" if ATTACKS_PLANNED else ""
    raise ConfigError(f"unknown attack {name!r}; available: {', '.join(ATTACKS_AVAILABLE)}{coming}")


def names() -> tuple[str, ...]:
    return tuple(_ATTACKS)


def make_config(name: str, env: Any, **overrides: Any) -> AttackConfig:
    """AttackConfig for ``name`` on ``env``: the env's schedule p (envs.toml; the evaluation keeps the
    protocol's p) and tamper period, the attack's env defaults, then the user's values."""
    attack = get(name)
    env_p = getattr(env, "poison_prob", None)
    base = {"poison_prob": env_p, "eval_prob": AttackConfig.poison_prob} if env_p is not None else {}
    if getattr(env, "tamper_period", None) is not None:
        base["tamper_period"] = env.tamper_period
    return AttackConfig(name=name, **{**base, **attack.config_defaults(env), **overrides})
