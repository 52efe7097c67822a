"""Backdoor attacks. ``common`` holds what all of them share (schedule, trigger, tampering, budget);
each attack file adds its reward rule (and, later, its own state). ``get`` maps a name to it."""

from __future__ import annotations

from plasticity_backdoor.attacks import trojdrl
from plasticity_backdoor.attacks.common import Attack, NoAttack
from plasticity_backdoor.config import ATTACKS_AVAILABLE, ATTACKS_PLANNED, ConfigError

_ATTACKS: dict[str, Attack] = {"none": NoAttack(), "trojdrl": trojdrl.TrojDRL()}


def get(name: str) -> Attack:
    if name in _ATTACKS:
        return _ATTACKS[name]
    if name in ATTACKS_PLANNED:
        raise ConfigError(f"attack {name!r} is not available yet; available: {', '.join(ATTACKS_AVAILABLE)}")
    raise ConfigError(
        f"unknown attack {name!r}; available: {', '.join(ATTACKS_AVAILABLE)} "
        f"(coming: {', '.join(ATTACKS_PLANNED)})"
    )
