"""Which processes step a host env's copies, chosen by measuring them on this machine.

No layout is fastest everywhere: stepping in the trainer's process saves the hand-off; an env
process keeps the simulator's caches apart from XLA's and steps while the trainer books the
previous step; several env processes step slices at once when cores are free, and starve each
other when they are not. So the first rollout of an env at a width on a machine times a short
stretch of the real loop (the agent's calls included) in each layout, interleaved, and keeps the
fastest; the choice is cached per CPU, core count, env and width, and every later run reads it.
A layout changes no bits: env (s, i) has its seed and its place in every one.

PBD_ENV_PROCESS=0 (in-process), PBD_ENV_PROCESS=1 or PBD_ENV_WORKERS=N (env processes) force a
layout; PBD_ENV_LAYOUT=rule takes ``host_envs``' rule of thumb without measuring.
"""

from __future__ import annotations

import datetime
import json
import os
import sys
import time
from typing import Any

from plasticity_backdoor import strictjson
from plasticity_backdoor.config import ConfigError, EnvSpec
from plasticity_backdoor.envs import host_envs
from plasticity_backdoor.provenance import cpu_id

STEPS = 64  # vector steps timed per layout and round (after WARMUP untimed ones)
WARMUP = 8
ROUNDS = 2  # each layout timed this often, in turn; its best round counts


def cache_file() -> str:
    """``$PBD_LAYOUT_CACHE``, else ``~/.cache/plasticity_backdoor/host_layout.json``."""
    return os.environ.get("PBD_LAYOUT_CACHE") or os.path.join(os.path.expanduser("~"), ".cache",
                                                              "plasticity_backdoor", "host_layout.json")


def cores() -> int:
    return os.cpu_count() or 1


def forced(total: int) -> int | None:
    """The layout the environment forces (0: in-process; N: N env processes), or None."""
    process = os.environ.get("PBD_ENV_PROCESS", "auto")
    if process in ("0", "off"):
        return 0
    if process in ("1", "on") or os.environ.get("PBD_ENV_WORKERS"):
        return host_envs.env_workers(total)
    mode = os.environ.get("PBD_ENV_LAYOUT", "measure")
    if mode not in ("measure", "rule"):
        raise ConfigError(f"PBD_ENV_LAYOUT={mode!r}: give measure (default) or rule")
    if mode == "rule":
        return host_envs.env_workers(total) if host_envs.default_process() else 0
    return None


def candidates(total: int) -> list[int]:
    """In-process, one env process, and one per core where there are several cores and envs."""
    many = min(cores(), total)
    return [0, 1] + ([many] if many > 1 else [])


def key(spec: EnvSpec, total: int, copies: int) -> str:
    return f"{cpu_id()}|{cores()} cores|{spec.id}|{total} envs|x{copies}"


def _read() -> dict[str, Any]:
    try:
        with open(cache_file(), encoding="utf-8") as f:
            got = json.load(f)
        return got if isinstance(got, dict) else {}
    except (OSError, ValueError):
        return {}


def _write(k: str, entry: dict[str, Any]) -> None:
    path = cache_file()
    try:
        os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
        entries = _read()
        entries[k] = entry
        tmp = f"{path}.tmp{os.getpid()}"
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(strictjson.dumps(entries, indent=1, sort_keys=True))
        os.replace(tmp, path)
    except OSError as e:  # a read-only home: measure again next time
        print(f"host env layout not cached ({e})", file=sys.stderr)


def cached(spec: EnvSpec, total: int, copies: int = 1) -> int | None:
    """The layout measured before for these envs on this machine, or None."""
    got = _read().get(key(spec, total, copies))
    w = got.get("workers") if isinstance(got, dict) else None
    return w if isinstance(w, int) and w in candidates(total) else None


def label(workers: int) -> str:
    return "in-process" if workers == 0 else f"{workers} env process{'es' if workers > 1 else ''}"


def choose(spec: EnvSpec, total: int, copies: int, timer) -> int:
    """The layout to step ``total`` envs in: forced, cached, else measured with ``timer`` (layouts ->
    vector steps per second of each, timed in turn) and cached."""
    w = forced(total)
    if w is not None:
        return w
    w = cached(spec, total, copies)
    if w is not None:
        return w
    t0 = time.perf_counter()
    speeds = timer(candidates(total))
    best = max(speeds, key=speeds.get)
    said = ", ".join(f"{label(c)} {v:,.0f}" for c, v in speeds.items())
    print(f"{spec.id} ({total} envs): env layout measured on this machine in {time.perf_counter() - t0:.1f} s "
          f"(vector steps/s: {said}); using {label(best)}, cached in {cache_file()}", file=sys.stderr, flush=True)
    _write(key(spec, total, copies), {"workers": best, "vector_steps_per_s": {str(c): v for c, v in speeds.items()},
                                      "measured": datetime.datetime.now().isoformat(timespec="seconds")})
    return best
