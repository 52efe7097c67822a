"""The one error a bad configuration raises: the CLI prints it as one line and exits 2."""

from __future__ import annotations


class ConfigError(ValueError):
    """A user-facing configuration problem: the CLI prints it as one line and exits 2."""


def check(cond: bool, msg: str) -> None:
    """Raise ``ConfigError(msg)`` unless ``cond``: every field check reads as one line."""
    if not cond:
        raise ConfigError(msg)
