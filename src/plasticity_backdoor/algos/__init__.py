"""Learning algorithms as pure init / chunk / evaluate functions, each behind one object the study
loop drives (``base.Algorithm``). Adding an algorithm is its module plus one line in ``ALGORITHMS``
(the docs' "Add an algorithm" page walks through one)."""

from __future__ import annotations

import importlib

from plasticity_backdoor.algos.base import Algorithm

# name -> "module:object" implementing ``base.Algorithm``
ALGORITHMS = {
    "ppo": "plasticity_backdoor.algos.onpolicy:PPO",
    "ddpg": "plasticity_backdoor.algos.offpolicy:DDPG",
    "maddpg": "plasticity_backdoor.algos.offpolicy:MADDPG",
}
_LOADED: dict[str, Algorithm] = {}


def get(name: str) -> Algorithm:
    """The algorithm object for ``name`` (the case config has validated the name already)."""
    if name not in _LOADED:
        module, _, obj = ALGORITHMS[name].partition(":")
        got = getattr(importlib.import_module(module), obj)
        _LOADED[name] = got() if isinstance(got, type) else got
    return _LOADED[name]


def loaded() -> list[Algorithm]:
    """The algorithms this process has used (what ``release`` must clear)."""
    return list(_LOADED.values())
