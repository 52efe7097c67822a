"""Run an expanded grid into a store: batch, train, write, resume.

Pending (case, seed) runs are grouped by static signature; each group is cut into batches of at
most ``max_batch`` members that train as one vmapped program (seeds and cases that differ only in
dynamic values: trigger, task, reward constants, rho, ...); BadRL-TO runs one case per batch.
TM-Post providers are built first. Batches run in this process or as Ray tasks; either way the
driver is the only writer and every finished run is committed at once. A local batch also saves
its state after every chunk (``inflight``), so a killed study resumes it where it stopped.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable
from typing import Any

import jax

from plasticity_backdoor import programs
from plasticity_backdoor.attacks import get as get_attack
from plasticity_backdoor.config import CaseConfig
from plasticity_backdoor.metrics.monitor import MonitorConfig
from plasticity_backdoor.study import inflight, loop, resources
from plasticity_backdoor.study.claimants import owner_alive, process_owner
from plasticity_backdoor.study.grid import Expanded
from plasticity_backdoor.study.store import Store


def split(members: list, width: int) -> list[list]:
    """Cut a group into the fewest batches of at most ``width``, as even as possible (65 members at
    width 64 are 33 + 32, not 64 + 1: a lone member runs as two lanes, see ``loop.lanes``)."""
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
    """Batches of pending (case, seed) members, largest groups first, the groups of one compiled
    program next to each other (the loop keeps it between them); each at most ``max_batch`` wide
    and no wider than fits in this machine's memory (``resources``)."""
    pending = [(cfg, sd) for cfg in exp.cases for sd in exp.seeds if (cfg.case_id, sd) not in done]
    return plan_members(pending, monitor, max_batch)


def plan_members(pending: list[tuple[CaseConfig, int]], monitor: MonitorConfig | None,
                 max_batch: int = 64) -> list[list[tuple[CaseConfig, int]]]:
    """``plan`` of these (case, seed) members (in case order, as ``plan`` lists them)."""
    groups: dict[Any, list[tuple[CaseConfig, int]]] = {}
    for cfg, sd in pending:
        sig = loop.signature(cfg, monitor)
        groups.setdefault(sig if sig is not None else ("own", cfg.case_id), []).append((cfg, sd))
    families: dict[Any, list[list[tuple[CaseConfig, int]]]] = {}  # groups of one compiled program
    for sig, members in groups.items():
        families.setdefault(sig if sig[0] == "own" else loop.program(sig), []).append(members)
    ordered = [g for fam in sorted(families.values(), key=lambda f: sum(map(len, f)), reverse=True)
               for g in sorted(fam, key=len, reverse=True)]
    batches = []
    for members in ordered:
        cfg = members[0][0]
        fits = resources.max_lanes(cfg, monitor)
        batches += split(members, min(max_batch, fits))
    return batches


def programs_needed(batches: list, providers: list, monitor: MonitorConfig | None) -> int:
    """How many training programs the planned work compiles: one per (static config, lanes), a lone
    run counting as two lanes (``loop.lanes``); a provider trains its missing seeds at once."""
    keys = set()
    for b in batches:
        sig = loop.signature(b[0][0], monitor)
        keys.add((loop.program(sig) if sig is not None else b[0][0].case_id, len(loop.lanes(b)[0])))
    by_provider: dict[str, list[CaseConfig]] = {}
    for pcfg, _ in providers:
        by_provider.setdefault(pcfg.case_id, []).append(pcfg)
    for cfgs in by_provider.values():
        keys.add((loop.program(loop.signature(cfgs[0], None)), len(loop.lanes(cfgs)[0])))
    return len(keys)


def batch_providers(members: list) -> list[tuple[CaseConfig, int]]:
    """(agent config, seed) of every zoo agent these members start from or learn on, once each: a
    TM-Post run's provider, BadRL-TO's clean agent (its trigger is optimised on it)."""
    out: dict[tuple[str, int], tuple[CaseConfig, int]] = {}
    for c, sd in members:
        if c.threat == "post":
            pcfg = loop.provider_config(c)
        elif get_attack(c.attack.name).needs_clean_agent:
            pcfg = loop.clean_agent_config(c)
        else:
            continue
        out.setdefault((pcfg.case_id, sd), (pcfg, sd))
    return list(out.values())


def providers_needed(batches: list, zoo: Any) -> list[tuple[CaseConfig, int]]:
    """(provider config, seed) of every zoo agent the batches need that ``zoo`` lacks."""
    from plasticity_backdoor.study.zoo import Zoo

    zoo = zoo if zoo is not None else Zoo()
    return [(pcfg, sd) for pcfg, sd in batch_providers([m for b in batches for m in b]) if not zoo.has(pcfg, sd)]


def calibrate(cfg: CaseConfig, width: int, monitor: MonitorConfig | None) -> dict[str, float]:
    """{steps_per_s (all lanes), compile_s, eval_s (one evaluation of the batch)} of ``cfg``'s
    program at ``width`` lanes on this machine, as its algorithm's host loop measures it."""
    r = loop.calibrate(cfg, width, monitor)
    return {"steps_per_s": r["steps_per_s"], "compile_s": r["compile_s"], "eval_s": r.get("eval_s", 0.0)}


def estimate(batches: list, providers: list, monitor: MonitorConfig | None,
             speed: Callable[..., dict[str, Any]] | None = None) -> dict[str, Any]:
    """Env steps and an ETA for the planned work, each env's speed from ``speed`` (default: measured
    now, ``calibrate``; ``eta.speeds``: the store's runs or the cache first) at its median batch
    width; a batch costs its steps at that speed plus one compile."""
    calibrate_ = speed or calibrate
    by_env: dict[str, list] = {}
    for b in batches:
        by_env.setdefault(b[0][0].env.id, []).append(b)
    rates, seconds = {}, 0.0
    for env_id, bs in by_env.items():
        widths = sorted(len(b) for b in bs)
        width = widths[len(widths) // 2]
        r = rates[env_id] = {"lanes": width, **calibrate_(bs[0][0][0], width, monitor)}
        # a batch: its steps at that speed, one compile, its evaluation (which scales with its lanes;
        # TM-Post evaluates the released agents too)
        seconds += sum(sum(c.env_steps for c, _ in b) / r["steps_per_s"] + r["compile_s"]
                       + r["eval_s"] * len(b) / width * (2 if b[0][0].threat == "post" else 1) for b in bs)
    for pcfg, _ in providers:
        r = rates.get(pcfg.env.id)
        if r is None:
            r = rates[pcfg.env.id] = {"lanes": 3, **calibrate_(pcfg, 3, None)}
        # a provider group trains its seeds at once, and evaluates each for its release BTP
        seconds += pcfg.env_steps / r["steps_per_s"] + r["compile_s"] / 3 + r["eval_s"] / r["lanes"]
    steps = sum(c.env_steps for b in batches for c, _ in b)
    p_steps = sum(pcfg.env_steps for pcfg, _ in providers)
    return {"runs": sum(len(b) for b in batches), "batches": len(batches), "env_steps": steps,
            "providers": len(providers), "provider_env_steps": p_steps, "eta_s": seconds, "rates": rates}


def device() -> str:
    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', '')}"


class StudyProgress:
    """One line: runs done / total, env steps/s, ETA (a bar on a terminal, every 5% of the steps
    otherwise), moving within a batch as well as between batches."""

    def __init__(self, total: int, steps_total: int, out=sys.stderr) -> None:
        self.total, self.steps_total, self.out = total, steps_total, out
        self.done = self.steps = 0
        self.t0 = time.perf_counter()
        self.tty = out.isatty()
        self.last = -1
        self.training: tuple[float, int] | None = None  # (time, steps) when the first batch began to train

    def advance(self, runs: int, steps: int) -> None:
        self.done += runs
        self.steps += steps
        self._show(self.steps)

    def skip(self, runs: int, steps: int) -> None:
        """Runs another process sharing the store took: out of this line's total, not its rate."""
        self.total -= runs
        self.steps_total -= steps

    def within(self, steps: int):
        """A ``loop.Progress`` for the batch now training (``steps`` env steps in all): the line
        moves while a long batch trains, not only when it ends."""

        before: list[int] = []  # updates a checkpoint had done: work of an earlier process

        def report(done_updates: int, total_updates: int, _elapsed: float) -> None:
            if not before:
                before.append(done_updates)
                self.steps_total -= steps * done_updates // max(1, total_updates)
                if self.training is None:  # its program is compiled: from here the rate is training's
                    self.training = (time.perf_counter(), self.steps)
            part = steps * done_updates // max(1, total_updates) - steps * before[0] // max(1, total_updates)
            if done_updates < total_updates:
                self._show(self.steps + part)

        return report

    def _show(self, steps: int) -> None:
        el = time.perf_counter() - self.t0
        rate = steps / el if el > 0 else 0.0
        eta = (self.steps_total - steps) / rate if rate > 0 else 0.0
        frac = steps / max(1, self.steps_total)
        bar = "#" * int(30 * frac)
        # until a batch has finished the rate is mostly its compile: the first batch's ETA comes from
        # the rate since it began to train (a long batch, or one resumed, is not "warming up" for hours)
        left = f"eta {eta:,.0f}s" if self.done else "eta: warming up (the first batch compiles)"
        if not self.done and self.training is not None and steps > self.training[1]:
            t, s0 = self.training
            rate_now = (steps - s0) / max(time.perf_counter() - t, 1e-9)
            left = f"eta {(self.steps_total - steps) / rate_now:,.0f}s (the first batch's training rate)"
        msg = (f"study: [{bar:<30}] {self.done}/{self.total} runs, {rate:,.0f} env steps/s (all runs), "
               f"{el:,.0f}s elapsed, {left}")
        if self.tty:
            print("\r" + msg, end="\n" if self.done >= self.total else "", file=self.out, flush=True)
        elif int(20 * frac) > self.last:
            self.last = int(20 * frac)
            print(msg, file=self.out, flush=True)


class ProviderProgress:
    """The providers a study trains before its runs: which one, how many are left, env steps/s and
    the ETA of all of them (a study used to be silent here for minutes)."""

    def __init__(self, total: int, steps_total: int, out=sys.stderr) -> None:
        self.total, self.steps_total, self.out = total, steps_total, out
        self.done = self.steps = 0
        self.t0 = time.perf_counter()

    def stage(self, pcfg: CaseConfig, seeds: int):
        """A progress callback for one provider group: ``fn(done_updates, total_updates, elapsed)``."""
        label = f"{pcfg.env.id} {pcfg.intervention.label}"
        base, start = self.steps, self.done
        print(f"providers: training {label} ({seeds} seed(s)), {start}/{self.total} done", file=self.out, flush=True)
        before: list[float] = []  # the share a checkpoint had done: an earlier process's work, not this one's rate

        def report(done_updates: int, total_updates: int, _elapsed: float) -> None:
            frac = done_updates / max(1, total_updates)
            if not before:
                before.append(frac)
                self.steps_total -= int(frac * seeds * pcfg.env_steps)
            self.steps = base + int((frac - before[0]) * seeds * pcfg.env_steps)
            if done_updates >= total_updates:
                self.done = start + seeds
            el = time.perf_counter() - self.t0
            rate = self.steps / el if el > 0 else 0.0
            eta = (self.steps_total - self.steps) / rate if rate > 0 else 0.0
            if done_updates >= total_updates or int(10 * frac) != int(10 * (done_updates - 1) / max(1, total_updates)):
                print(f"providers: {label} {100 * frac:.0f}%, {self.done}/{self.total} providers, "
                      f"{rate:,.0f} env steps/s, eta {eta:,.0f}s", file=self.out, flush=True)

        return report


def pack(root: str) -> dict[str, bytes]:
    """Every file of a zoo folder by path relative to it, its marker and unfinished writes aside:
    how agents travel between Ray nodes that share no filesystem."""
    from plasticity_backdoor.study.zoo import MARKER

    out = {}
    for d, _, files in os.walk(root):
        for f in files:
            p = os.path.join(d, f)
            if os.path.relpath(p, root) != MARKER and ".tmp" not in f:
                with open(p, "rb") as fh:
                    out[os.path.relpath(p, root)] = fh.read()
    return out


def unpack(root: str, files: dict[str, bytes]) -> None:
    """Write ``pack``'s files into the zoo at ``root`` (each atomically), refusing any path that
    would leave it."""
    from plasticity_backdoor.study.zoo import Zoo, atomic_write

    Zoo(root, create=True)
    base = os.path.realpath(root)
    for rel, blob in files.items():
        p = os.path.realpath(os.path.join(base, rel))
        if not p.startswith(base + os.sep):
            raise ValueError(f"a shipped file {rel!r} would leave the zoo")
        os.makedirs(os.path.dirname(p), exist_ok=True)
        atomic_write(p, blob)


def provider_files(zoo: Any, members: list) -> dict[str, bytes]:
    """The checkpoints and sidecars of the zoo agents ``members`` need (``batch_providers``)."""
    out = {}
    for pcfg, sd in batch_providers(members):
        for p in zoo.paths(pcfg, sd):
            with open(p, "rb") as fh:
                out[os.path.relpath(p, zoo.root)] = fh.read()
    return out


def _ray_work(members: list, files: dict[str, bytes], monitor: MonitorConfig | None, save_agents: bool,
              cache: str | None) -> tuple[list[dict], list[tuple[int, str, str, str]], dict[str, bytes]]:
    """One batch on a Ray worker: its providers arrive as bytes (``provider_files``) into a zoo of
    the worker's own, its saved agents go back as bytes; no path of the driver's is needed here."""
    import tempfile

    from plasticity_backdoor.study.zoo import Zoo

    if cache is not None:
        os.environ["PBD_JAX_CACHE"] = cache
    programs.enable_compilation_cache()
    loop.release_compiled()  # workers are reused: keep one batch's programs at a time
    with tempfile.TemporaryDirectory(prefix="pbd-ray-") as tmp:
        zoo_root, agents_root = os.path.join(tmp, "zoo"), os.path.join(tmp, "agents")
        unpack(zoo_root, files)
        agents = Zoo(agents_root, create=True) if save_agents else None
        results = loop.run_members(members, None, zoo=Zoo(zoo_root), monitor=monitor, agents=agents)
        moved = []  # (run, field, "zoo" or "agents", path inside it): the driver names its own folders
        for i, r in enumerate(results):
            for k, v in r.items():
                if isinstance(v, str) and v.startswith(tmp + os.sep):
                    where, _, rel = os.path.relpath(v, tmp).partition(os.sep)
                    moved.append((i, k, where, rel))
        return results, moved, pack(agents_root) if save_agents else {}


def _ray_batches(batches: list, zoo: Any, monitor: MonitorConfig | None, address: str | None, done,
                 agents: Any = None, retries: int = 3):
    """Run the batches as Ray tasks (a local cluster when ``address`` is None); ``done(members,
    results)`` is called on the driver as each finishes, so the driver stays the only writer. The
    nodes need share no filesystem: each task carries its providers' files and returns its saved
    agents' files, which the driver writes into ``agents``. A task whose worker dies (a node lost,
    a kill) is retried up to ``retries`` times; the batch is a pure function of its members, so a
    retried batch gives the same bits."""
    import ray

    started = not ray.is_initialized()
    if started:
        # Ray starts its workers at nice 15, where they starve beside any other job; a cluster this
        # driver starts runs them at the driver's priority (a cluster of --address is its own)
        os.environ.setdefault("RAY_worker_niceness", "0")
        ray.init(address=address, include_dashboard=False, log_to_driver=False)
    work = ray.remote(max_retries=retries)(_ray_work)
    roots = {"zoo": zoo.root, "agents": agents.root if agents is not None else ""}
    shipped_once: dict[tuple, Any] = {}  # one object-store copy of each set of provider files

    def files_of(members: list) -> Any:
        key = tuple(sorted((p.case_id, sd) for p, sd in batch_providers(members)))
        if key not in shipped_once:
            shipped_once[key] = ray.put(provider_files(zoo, members))
        return shipped_once[key]

    try:
        pending = {work.remote(b, files_of(b), monitor, agents is not None,
                               os.environ.get("PBD_JAX_CACHE")): b for b in batches}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                results, moved, shipped = ray.get(ref)
                if agents is not None:
                    unpack(agents.root, shipped)
                for i, k, where, rel in moved:
                    results[i][k] = os.path.join(roots[where], rel)
                done(pending.pop(ref), results)
    finally:
        if started:
            ray.shutdown()


def run_study(exp: Expanded, store: Store, zoo: Any = None, monitor: MonitorConfig | None = None,
              max_batch: int = 64, progress: bool = True,
              on_batch: Callable[[list[dict]], None] | None = None, executor: str = "local",
              address: str | None = None, agents: Any = None, from_end: bool = False,
              checkpoints: Any = None) -> dict[str, Any]:
    """Run every pending run of ``exp`` into ``store`` (locally or as Ray tasks); returns counts
    and timing. ``agents`` (a zoo): every trained agent is saved there as well. ``from_end``: take
    the batches last first, so a second process sharing the store meets the first one only at the
    end and compiles other programs (in the same order the two would alternate batches, each
    compiling every program). ``checkpoints``: the folder of the batches' in-flight checkpoints
    (default beside the store; a ledger's own)."""
    compiled0 = programs.compiles()
    store.add_cases(exp.cases, exp.grid.name, len(exp.seeds))
    done = store.done()
    batches = plan(exp, done, monitor, max_batch)
    if from_end:
        batches.reverse()
    pending = sum(len(b) for b in batches)
    steps_total = sum(c.env_steps for b in batches for c, _ in b)
    t0 = time.perf_counter()
    dev = device()
    providers: dict[str, tuple[CaseConfig, set[int]]] = {}
    for pcfg, sd in batch_providers([m for b in batches for m in b]):
        providers.setdefault(pcfg.case_id, (pcfg, set()))[1].add(sd)
    todo = providers_needed(batches, zoo)
    p_prog = ProviderProgress(len(todo), sum(c.env_steps for c, _ in todo)) if progress and todo else None
    due = {(c.case_id, sd) for c, sd in todo}
    for pcfg, seeds in providers.values():  # providers first: later batches only load them
        missing = sum(1 for sd in seeds if (pcfg.case_id, sd) in due)
        loop.provider_agents(
            zoo, pcfg, sorted(seeds), p_prog.stage(pcfg, missing) if p_prog is not None and missing else None)
    prog = StudyProgress(pending, steps_total) if progress and pending else None  # its clock starts after providers
    written = ran = held = 0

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

        _ray_batches(batches, zoo or Zoo(), monitor, address, finished, agents)
        ran = pending  # Ray retries a lost task itself: every batch is trained here
    else:
        owner, last = process_owner(), None
        ckpts = checkpoints if checkpoints is not None else inflight.folder(store.path)
        inflight.prune(ckpts, done)
        stop_beat = store.heartbeat(owner)
        key = lambda m: (m[0].case_id, m[1])
        try:
            skipped: list = []
            while batches:
                for members in batches:
                    mine = set(store.claim([key(m) for m in members], owner))
                    if len(mine) < len(members):  # done or claimed by another process sharing the store
                        gone = [m for m in members if key(m) not in mine]
                        skipped += gone
                        if prog is not None:
                            prog.skip(len(gone), sum(c.env_steps for c, _ in gone))
                        members = [m for m in members if key(m) in mine]
                        if not members:
                            continue
                    last = _run_batch(members, last, monitor, prog, zoo, agents, finished,
                                      inflight.make(ckpts, members, loop.program_text(members[0][0], monitor)))
                    ran += len(members)
                # before stopping: the runs another process took and has since dropped (it died, its
                # claims lapsed) are planned again, so a survivor finishes the grid
                stored = store.done()
                skipped = [m for m in skipped if key(m) not in stored]
                free = set(store.unclaimed([key(m) for m in skipped], owner))
                again = [m for m in skipped if key(m) in free]
                skipped = [m for m in skipped if key(m) not in free]
                batches = plan_members(again, monitor, max_batch)
                if prog is not None and again:
                    prog.skip(-len(again), -sum(c.env_steps for c, _ in again))
            held = len(skipped)
        finally:
            stop_beat()
            store.release(owner)
            if checkpoints is None:
                _drop_empty(ckpts, store)
    compiled = programs.compiles()
    return {"grid": exp.grid.name, "runs_total": exp.runs, "runs_run": ran,
            "runs_skipped_done": exp.runs - pending, "runs_elsewhere": pending - ran, "runs_held_elsewhere": held,
            "batches": written, "cases_not_runnable": len(exp.skipped), "wall_s": time.perf_counter() - t0,
            "programs_compiled": compiled["programs"] - compiled0["programs"],
            "compile_s": round(compiled["compile_s"] - compiled0["compile_s"], 3)}


def _drop_empty(folder: Any, store: Store) -> None:
    """Remove the store's in-flight folder when the study leaves it empty and no other live process
    holds runs of the store (one that starts later makes it again before its first save)."""
    now = time.time()
    others = [o for o, t in store.db.execute("SELECT owner, claimed FROM claims") if owner_alive(o, t, now)]
    if not others:
        try:
            os.rmdir(folder)
        except OSError:  # not empty (a checkpoint to resume), or already gone
            pass


def _run_batch(members: list, last: Any, monitor: MonitorConfig | None, prog: StudyProgress | None, zoo: Any,
               agents: Any, finished: Callable, ckpt: inflight.InFlight | None = None) -> Any:
    """Train one batch, letting the previous programs go when its program is new; returns its program.
    ``ckpt``: the batch's in-flight checkpoint, saved after every chunk and resumed from."""
    program = loop.program(loop.signature(members[0][0], monitor))
    if program is None or program != last:
        loop.release_compiled()
    within = prog.within(sum(c.env_steps for c, _ in members)) if prog is not None else None
    finished(members, loop.run_members(members, within, zoo=zoo, monitor=monitor, agents=agents, inflight=ckpt))
    if ckpt is not None:  # only now that every run of the batch is in the store
        ckpt.discard()
    return program
