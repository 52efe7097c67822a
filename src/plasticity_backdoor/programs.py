"""The training programs this process has compiled, one per (static signature, lanes).

A study's batches of one architecture reuse the compiled program instead of tracing, lowering and
compiling it again (even a persistent-cache hit costs the trace and the lowering), and ``pbd study``
reports how many programs it compiled and how long that took: with rules as dynamic data, that is
one per network architecture, attack timing and batch width, not one per case.
"""

from __future__ import annotations

import os
import time
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

import jax

KEEP = 8  # programs held at once: each keeps its executable's memory mappings alive

_HELD: OrderedDict[Any, Any] = OrderedDict()
_LOG: list[float] = []


def get(key: Any, build: Callable[[], Any]) -> tuple[Any, float]:
    """(program, compile seconds) for ``key``: ``build()`` on a miss (timed and counted), else the
    held one (0 s). The least recently used program goes once more than ``KEEP`` are held."""
    if key in _HELD:
        _HELD.move_to_end(key)
        return _HELD[key], 0.0
    t0 = time.perf_counter()
    program = build()
    seconds = time.perf_counter() - t0
    record(seconds)
    _HELD[key] = program
    while len(_HELD) > KEEP:
        _HELD.popitem(last=False)
    return program, seconds


def record(seconds: float) -> None:
    """Count a compile made outside ``get`` (the host-env loop keeps its own table)."""
    _LOG.append(seconds)


def compiles() -> dict[str, float]:
    """{"programs": compiles so far in this process, "compile_s": their seconds}."""
    return {"programs": len(_LOG), "compile_s": round(sum(_LOG), 3)}


def release() -> None:
    """Drop the held programs (``study.loop.release_compiled``); the count stays."""
    _HELD.clear()


def enable_compilation_cache() -> None:
    """Persistent XLA cache so repeated runs skip compiles; PBD_JAX_CACHE=0 turns it off."""
    where = os.environ.get("PBD_JAX_CACHE", os.path.join(os.path.expanduser("~"), ".cache",
                                                         "plasticity_backdoor", "jax"))
    if where in ("", "0", "off"):
        return
    jax.config.update("jax_compilation_cache_dir", where)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
