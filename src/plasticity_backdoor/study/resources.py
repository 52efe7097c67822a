"""Memory a vmapped batch will need, estimated from shapes before anything compiles, against what
this machine has: a batch that cannot fit is refused (a run) or split (a study) in one line, instead
of growing until the machine swaps.

The estimate per lane is the algorithm's (``Algorithm.lane_bytes``: PPO counts its state, rollout,
monitor and simulators; the off-policy ones their jitted state, replay rings first). It is
deliberately generous (``algos.base.HEADROOM``); ``PBD_MEMORY_LIMIT`` (bytes, or with K/M/G)
overrides what the machine reports.
"""

from __future__ import annotations

import math
import os

from plasticity_backdoor.config import CaseConfig, ConfigError
from plasticity_backdoor.metrics.monitor import MonitorConfig

PROCESS_BYTES = 1_500 * 2**20  # the interpreter, jax, compiled programs: what one lane-free process holds
USABLE = 0.8  # of the memory the machine reports as available


def parse_bytes(text: str) -> int:
    """'12G', '512M', '1e9' -> bytes."""
    t = text.strip().upper()
    scale = {"K": 2**10, "M": 2**20, "G": 2**30, "T": 2**40}.get(t[-1:], 1)
    try:
        value = float(t[:-1] if scale > 1 else t) * scale
    except ValueError:
        raise ConfigError(f"PBD_MEMORY_LIMIT {text!r} is not a size (bytes, or a number with K, M, G)") from None
    if not math.isfinite(value) or value <= 0:
        raise ConfigError(f"PBD_MEMORY_LIMIT {text!r} must be a positive size")
    return int(value)


def available_bytes() -> int:
    """What a batch may use: PBD_MEMORY_LIMIT, else 80% of the memory the kernel reports available."""
    forced = os.environ.get("PBD_MEMORY_LIMIT")
    if forced:
        return parse_bytes(forced)
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            info = dict(line.split(":", 1) for line in f if ":" in line)
        avail = int(info["MemAvailable"].split()[0]) * 1024
    except (OSError, KeyError, ValueError):
        avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    return int(USABLE * avail)


def lane_bytes(cfg: CaseConfig, monitor: MonitorConfig | None) -> int:
    """Estimated bytes one lane of ``cfg``'s vmapped program needs (its algorithm's estimate)."""
    from plasticity_backdoor import algos

    return algos.get(cfg.algo).lane_bytes(cfg, monitor)


def batch_bytes(cfg: CaseConfig, lanes: int, monitor: MonitorConfig | None) -> int:
    return PROCESS_BYTES + lanes * lane_bytes(cfg, monitor)


def max_lanes(cfg: CaseConfig, monitor: MonitorConfig | None) -> int:
    """The widest batch of ``cfg`` that fits (at least 1: a lone run is refused, not split, by
    ``check``)."""
    room = available_bytes() - PROCESS_BYTES
    return max(1, room // max(1, lane_bytes(cfg, monitor)))


def _mib(b: int) -> str:
    return f"{b / 2**30:.1f} GiB" if b >= 2**30 else f"{b / 2**20:.0f} MiB"


def check(cfg: CaseConfig, lanes: int, monitor: MonitorConfig | None, what: str,
          remedy: str = "use fewer seeds") -> None:
    """Refuse, in one line, a batch of ``lanes`` that would not fit in memory; ``remedy`` says what
    the caller's user can change (`pbd run` has seeds, a study --max-batch too)."""
    need, limit = batch_bytes(cfg, lanes, monitor), available_bytes()
    if need > limit:
        fits = max(0, (limit - PROCESS_BYTES) // max(1, lane_bytes(cfg, monitor)))
        raise ConfigError(f"{what}: {lanes} vmapped lanes of {cfg.env.id} need about {_mib(need)}, more than the "
                          f"{_mib(limit)} this machine can give (80% of available memory; PBD_MEMORY_LIMIT "
                          f"overrides); at most {fits} lanes fit: {remedy}")
