"""The speeds an ETA is made of, found the cheapest way first: the runs a store already holds of
the env on this device, then this machine's cache (per CPU and training-code version), and only
then a short measured training (``execute.calibrate``), shown as it goes and cached, so a second
``pbd study --list`` of the same grid is instant."""

from __future__ import annotations

import json
import os
import statistics
import sys
import time
from collections.abc import Callable
from typing import Any

from plasticity_backdoor import strictjson
from plasticity_backdoor.config import CaseConfig
from plasticity_backdoor.metrics.monitor import MonitorConfig

FIELDS = ("steps_per_s", "compile_s", "eval_s")


def cache_file() -> str:
    """``$PBD_ETA_CACHE``, else ``~/.cache/plasticity_backdoor/eta.json``."""
    return os.environ.get("PBD_ETA_CACHE") or os.path.join(os.path.expanduser("~"), ".cache",
                                                           "plasticity_backdoor", "eta.json")


def key(cfg: CaseConfig, width: int, monitor: MonitorConfig | None) -> str:
    """What a measured speed depends on: this CPU, the training code, the env, algorithm, width and
    whether the monitor runs."""
    from plasticity_backdoor.provenance import cpu_id, training_digest

    mon = "monitor" if monitor is not None and monitor.enabled else "plain"
    return f"{cpu_id()}|{training_digest()[:16]}|{cfg.env.id}|{cfg.algo}|{width}|{mon}"


def _read() -> dict[str, Any]:
    try:
        with open(cache_file(), encoding="utf-8") as f:
            got = json.load(f)
        return got if isinstance(got, dict) else {}
    except (OSError, ValueError):
        return {}


def _write(entries: dict[str, Any]) -> None:
    path = cache_file()
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(strictjson.dumps(entries, indent=1, sort_keys=True))
    os.replace(tmp, path)


def from_store(db: str | None, env_id: str, width: int, device: str) -> dict[str, float] | None:
    """The median speed of the store's finished runs of ``env_id`` on ``device``, from the batches
    whose width is nearest ``width`` (a batch's steps/s counts all its lanes), or None."""
    if db is None or not os.path.isfile(db):
        return None
    from plasticity_backdoor.study.store import Store

    with Store(db, create=False, readonly=True) as store:
        rows = store.db.execute(
            "SELECT r.batch_members, r.steps_per_s, r.compile_s, r.eval_s FROM runs r JOIN cases c USING (case_id) "
            "WHERE r.status = 'done' AND c.env = ? AND r.device = ? AND r.steps_per_s > 0", (env_id, device)).fetchall()
    if not rows:
        return None
    nearest = min({r[0] or 1 for r in rows}, key=lambda b: (abs(b - width), -b))
    picked = [r for r in rows if (r[0] or 1) == nearest]
    return {f: statistics.median(float(r[i + 1] or 0.0) for r in picked) for i, f in enumerate(FIELDS)}


def speeds(measure: Callable[[CaseConfig, int, MonitorConfig | None], dict[str, float]], db: str | None = None,
           out=sys.stderr) -> Callable[[CaseConfig, int, MonitorConfig | None], dict[str, Any]]:
    """A ``calibrate`` for ``execute.estimate``: the store's runs, else the cache, else ``measure``
    (one line before and after each measurement, then cached). Each result says its ``source``."""
    from plasticity_backdoor.study.execute import device

    cache = _read()

    def speed(cfg: CaseConfig, width: int, monitor: MonitorConfig | None) -> dict[str, Any]:
        stored = from_store(db, cfg.env.id, width, device())
        if stored is not None:
            return {**stored, "source": "the store's runs"}
        k = key(cfg, width, monitor)
        if isinstance(cache.get(k), dict) and all(isinstance(cache[k].get(f), int | float) for f in FIELDS):
            return {**{f: cache[k][f] for f in FIELDS}, "source": "cached"}
        print(f"measuring this machine's speed on {cfg.env.id} at {width} lanes (a short training; cached for the "
              "next --list) ...", file=out, flush=True)
        t0 = time.perf_counter()
        measured = measure(cfg, width, monitor)
        got = {f: float(measured[f]) for f in FIELDS}
        print(f"  {cfg.env.id}: measured in {time.perf_counter() - t0:,.0f} s", file=out, flush=True)
        cache[k] = got
        _write(cache)
        return {**got, "source": "measured"}

    return speed
