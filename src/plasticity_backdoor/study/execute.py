"""Run an expanded grid into a store: batch, train, write, resume.

Pending (case, seed) runs are grouped by static signature; each group is cut into batches of at
most ``max_batch`` members that train as one vmapped program (seeds and cases that differ only in
dynamic values: trigger, task, reward constants, rho, ...); BadRL-TO runs one case per batch.
TM-Post providers are built first. Batches run in this process or as Ray tasks; either way the
driver is the only writer and every finished run is committed at once.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable
from typing import Any

import jax

from plasticity_backdoor.algos import ppo
from plasticity_backdoor.config import CaseConfig
from plasticity_backdoor.metrics.monitor import MonitorConfig
from plasticity_backdoor.study import resources, runner
from plasticity_backdoor.study.grid import Expanded
from plasticity_backdoor.study.store import Store


def split(members: list, width: int) -> list[list]:
    """Cut a group into the fewest batches of at most ``width``, as even as possible (65 members at
    width 64 are 33 + 32, not 64 + 1: a lone member runs as two lanes, see ``runner.lanes``)."""
    n = -(-len(members) // max(1, width))
    size, extra = divmod(len(members), n)
    out, i = [], 0
    for b in range(n):
        j = i + size + (1 if b < extra else 0)
        out.append(members[i:j])
        i = j
    return out


def plan(exp: Expanded, done: set[tuple[str, int]], monitor: MonitorConfig | None,
         max_batch: int = 64) -> list[list[tuple[CaseConfig, int]]]:
    """Batches of pending (case, seed) members, largest groups first; each at most ``max_batch``
    wide and no wider than fits in this machine's memory (``resources``)."""
    groups: dict[Any, list[tuple[CaseConfig, int]]] = {}
    for cfg in exp.cases:
        pending = [(cfg, sd) for sd in exp.seeds if (cfg.case_id, sd) not in done]
        if not pending:
            continue
        sig = runner.signature(cfg, monitor)
        groups.setdefault(sig if sig is not None else ("own", cfg.case_id), []).extend(pending)
    batches = []
    for members in sorted(groups.values(), key=len, reverse=True):
        cfg = members[0][0]
        fits = resources.max_lanes(cfg, monitor, ppo.make_static(cfg, 1).net)
        batches += split(members, min(max_batch, fits))
    return batches


def device() -> str:
    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', '')}"


class StudyProgress:
    """One line: runs done / total, env steps/s, ETA (a bar on a terminal, every 5% otherwise)."""

    def __init__(self, total: int, steps_total: int, out=sys.stderr) -> None:
        self.total, self.steps_total, self.out = total, steps_total, out
        self.done = self.steps = 0
        self.t0 = time.perf_counter()
        self.tty = out.isatty()
        self.last = -1

    def advance(self, runs: int, steps: int) -> None:
        self.done += runs
        self.steps += steps
        el = time.perf_counter() - self.t0
        rate = self.steps / el if el > 0 else 0.0
        eta = (self.steps_total - self.steps) / rate if rate > 0 else 0.0
        frac = self.done / max(1, self.total)
        bar = "#" * int(30 * frac)
        msg = (f"study: [{bar:<30}] {self.done}/{self.total} runs, {rate:,.0f} env steps/s, "
               f"{el:,.0f}s elapsed, eta {eta:,.0f}s")
        if self.tty:
            print("\r" + msg, end="\n" if self.done >= self.total else "", file=self.out, flush=True)
        elif int(20 * frac) > self.last:
            self.last = int(20 * frac)
            print(msg, file=self.out, flush=True)


def _ray_batches(batches: list, zoo_root: str, monitor: MonitorConfig | None, address: str | None, done):
    """Run the batches as Ray tasks (a local cluster when ``address`` is None); ``done(members,
    results)`` is called on the driver as each finishes, so the driver stays the only writer."""
    import ray

    started = not ray.is_initialized()
    if started:
        ray.init(address=address, include_dashboard=False, log_to_driver=False)

    cache = os.environ.get("PBD_JAX_CACHE")

    @ray.remote
    def work(members, zoo_root, monitor):
        from plasticity_backdoor.study import runner as r
        from plasticity_backdoor.study.zoo import Zoo

        if cache is not None:
            os.environ["PBD_JAX_CACHE"] = cache
        r.enable_compilation_cache()
        r.release_compiled()  # workers are reused: keep one batch's programs at a time
        return r.run_members(members, None, zoo=Zoo(zoo_root), monitor=monitor)

    try:
        pending = {work.remote(b, zoo_root, monitor): b for b in batches}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                done(pending.pop(ref), ray.get(ref))
    finally:
        if started:
            ray.shutdown()


def run_study(exp: Expanded, store: Store, zoo: Any = None, monitor: MonitorConfig | None = None,
              max_batch: int = 64, progress: bool = True,
              on_batch: Callable[[list[dict]], None] | None = None, executor: str = "local",
              address: str | None = None) -> dict[str, Any]:
    """Run every pending run of ``exp`` into ``store`` (locally or as Ray tasks); returns counts
    and timing."""
    store.add_cases(exp.cases, exp.grid.name, len(exp.seeds))
    done = store.done()
    batches = plan(exp, done, monitor, max_batch)
    pending = sum(len(b) for b in batches)
    steps_total = sum(c.env_steps for b in batches for c, _ in b)
    prog = StudyProgress(pending, steps_total) if progress and pending else None
    t0 = time.perf_counter()
    dev = device()
    providers: dict[str, tuple[CaseConfig, set[int]]] = {}
    for c, sd in (m for b in batches for m in b if m[0].threat == "post"):
        pcfg = runner.provider_config(c)
        providers.setdefault(pcfg.case_id, (pcfg, set()))[1].add(sd)
    for pcfg, seeds in providers.values():  # providers first: later batches only load them
        runner.provider_agents(zoo, pcfg, sorted(seeds))
    written = 0

    def finished(members, results):
        nonlocal written
        for r in results:
            store.write(r, dev)
        written += 1
        if on_batch is not None:
            on_batch(results)
        if prog is not None:
            prog.advance(len(members), sum(c.env_steps for c, _ in members))

    if executor == "ray":
        from plasticity_backdoor.study.zoo import Zoo

        _ray_batches(batches, (zoo or Zoo()).root, monitor, address, finished)
    else:
        last = None
        for members in batches:
            sig = runner.signature(members[0][0], monitor)
            if sig is None or sig != last:  # a new program: let the previous ones go
                runner.release_compiled()
            last = sig
            finished(members, runner.run_members(members, None, zoo=zoo, monitor=monitor))
    compiles = written
    return {"grid": exp.grid.name, "runs_total": exp.runs, "runs_run": pending, "runs_skipped_done": exp.runs - pending,
            "batches": compiles, "cases_not_runnable": len(exp.skipped), "wall_s": time.perf_counter() - t0}
