"""The Python API: what `pbd run`, `pbd study` and `pbd export` do, as three functions a notebook
calls (``run``, ``run_grid``, ``runs``; the CLI calls the first two, so there is one path).
Re-exported by the package: ``import plasticity_backdoor as pbd; pbd.run(...)``.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Iterable, Sequence
from typing import Any

from plasticity_backdoor.config import CaseConfig, ConfigError
from plasticity_backdoor.metrics.monitor import MonitorConfig
from plasticity_backdoor.study.cases import CaseRequest


def _monitor(monitor: bool | MonitorConfig | None) -> MonitorConfig | None:
    if isinstance(monitor, MonitorConfig) or monitor is None:
        return monitor
    return MonitorConfig() if monitor else None


def _refuse_unknown(fn: Callable[..., Any], given: Iterable[str], fields: Iterable[str] = ()) -> None:
    """One line naming an unknown keyword and the allowed ones (the docs' ``ConfigError``, not
    Python's ``TypeError``), before anything runs or is written."""
    import inspect

    own = [p.name for p in inspect.signature(fn).parameters.values() if p.kind is p.KEYWORD_ONLY]
    allowed = [*fields, *own]
    unknown = sorted(set(given) - set(allowed))
    if unknown:
        raise ConfigError(f"{fn.__name__}: unknown keyword {unknown[0]!r}; allowed: {', '.join(allowed)}")


def run(case: CaseConfig | CaseRequest | None = None, *, seeds: int | Sequence[int] = 3, zoo: Any = None,
        monitor: bool | MonitorConfig | None = True, progress: Callable[[int, int, float], None] | None = None,
        save_agents: Any = None, checkpoints: str | None = None, checkpoint_every: float | None = None,
        **request: Any) -> dict[str, Any]:
    """Build and run one case over its seeds (vmapped): ``run(env="CartPole-v1", task=0,
    attack="trojdrl")``, or a ``CaseRequest`` / ``CaseConfig``. Keywords are ``CaseRequest``'s
    (intervention, threat, timesteps, attack_params, ...). Returns ``{"seeds": [per-seed records],
    "aggregate": means and stds}``, the records `pbd run --json` prints. TM-Post cases read (and
    train on demand) their providers from ``zoo`` (a folder or ``study.zoo.Zoo``; default the user
    zoo); ``save_agents`` (a folder or zoo) keeps every trained agent."""
    from plasticity_backdoor import programs
    from plasticity_backdoor.study import cases, inflight, loop, resources
    from plasticity_backdoor.study.zoo import Zoo

    _refuse_unknown(run, request, [f.name for f in dataclasses.fields(CaseRequest)])
    if case is None:
        case = CaseRequest(**request)
    elif request:
        raise ConfigError(f"run: give a case or its fields, not both ({', '.join(sorted(request))})")
    cfg = cases.build(case) if isinstance(case, CaseRequest) else case
    seed_list = list(range(seeds)) if isinstance(seeds, int) else list(seeds)
    if not seed_list:
        raise ConfigError("run: at least one seed")
    mon = _monitor(monitor)
    resources.check(cfg, len(loop.lanes(seed_list)[0]), mon, f"{len(seed_list)} seeds")
    programs.enable_compilation_cache()
    if isinstance(zoo, str):
        zoo = Zoo(zoo, create=True)
    if isinstance(save_agents, str):
        save_agents = Zoo(save_agents, create=True)
    with inflight.interval(checkpoint_every):
        return loop.run_case(cfg, seed_list, progress=progress, zoo=zoo, monitor=mon, agents=save_agents,
                             checkpoints=checkpoints or inflight.default_root())


def run_grid(grid: Any, db: str, *, scale: str = "paper", seeds: int | None = None,
             budget_fraction: float | None = None, envs: Iterable[str] = (), tasks: Iterable[int] = (),
             attacks: Iterable[str] = (), interventions: Iterable[str] = (), threats: Iterable[str] = (),
             zoo: Any = None, monitor: bool | MonitorConfig | None = True, max_batch: int = 64,
             progress: bool = True, executor: str = "local", address: str | None = None, save_agents: Any = None,
             from_end: bool = False, redo_diverged: bool = False,
             on_start: Callable[[Any, Any], None] | None = None, checkpoint_every: float | None = None,
             ledger: str | None = None, **unknown: Any) -> dict[str, Any]:
    """Run a grid (a packaged name, a TOML file, or a grid ``study.grid.expand`` has expanded: the
    filters and scale then are its own) into the resumable store ``db``: every run not
    yet in it, batched by compiled program; finished runs survive a kill, and calling it again
    resumes. The filters keep what they name; ``redo_diverged`` trains again the grid's stored runs
    whose training went non-finite. ``on_start(expanded grid, store)`` is called once the store is
    open. Batches in training save an in-flight checkpoint every ``checkpoint_every`` seconds
    (default 600; 0: none). ``ledger`` (a folder, ``study.ledger``): its runs are imported into the
    store first, its providers used (the ones ``zoo`` holds are copied in), its checkpoints resumed,
    and every finished run is appended to it. Returns counts and timing (`pbd study --json`), with
    ``redone`` and ``imported``."""
    from plasticity_backdoor import programs
    from plasticity_backdoor.study import grid as grids
    from plasticity_backdoor.study import inflight
    from plasticity_backdoor.study.execute import batch_providers, run_study
    from plasticity_backdoor.study.ledger import Ledger
    from plasticity_backdoor.study.store import Store
    from plasticity_backdoor.study.zoo import Zoo

    _refuse_unknown(run_grid, unknown)
    if isinstance(grid, grids.Expanded):
        exp = grid
    else:
        filters = grids.Filters(envs=tuple(envs), tasks=tuple(int(t) for t in tasks), attacks=tuple(attacks),
                                interventions=tuple(interventions), threats=tuple(threats))
        exp = grids.expand(grids.load(grid), scale, filters, seeds, budget_fraction)
    if not exp.cases:
        raise ConfigError(f"grid {exp.grid.name}: nothing runnable after filters ({len(exp.skipped)} cases skipped)")
    if isinstance(zoo, str):
        zoo = Zoo(zoo, create=True)
    if isinstance(save_agents, str):
        save_agents = Zoo(save_agents, create=True)
    programs.enable_compilation_cache()
    book = Ledger(ledger) if ledger is not None else None
    with Store(db) as store:
        imported, on_batch, ckpts = 0, None, None
        if book is not None:
            imported = book.import_into(store)
            if imported:
                book.write_csv(store)
            mine = Zoo(book.providers, create=True)
            if zoo is not None and os.path.abspath(zoo.root) != mine.root:
                for pcfg, sd in batch_providers([(c, sd) for c in exp.cases for sd in exp.seeds]):
                    book.adopt(zoo, pcfg, [sd])
            zoo, ckpts = mine, book.checkpoints
            on_batch = lambda results: book.append(store, [(r["case_id"], r["seed"]) for r in results])  # noqa: E731
        redo = []
        if redo_diverged:
            mine = {c.case_id for c in exp.cases}
            redo = [k for k in store.diverged() if k[0] in mine]
            store.forget(redo)
        if on_start is not None:
            on_start(exp, store)
        with inflight.interval(checkpoint_every):
            res = run_study(exp, store, zoo, _monitor(monitor), max_batch, progress=progress, on_batch=on_batch,
                            executor=executor, address=address, agents=save_agents, from_end=from_end,
                            checkpoints=ckpts)
        return {**res, "redone": len(redo), "imported": imported}


def runs(*paths: str) -> Any:
    """Every finished run of stores (``.sqlite``) and `pbd export` CSVs as one pandas DataFrame, one
    row per (case, seed), the export's columns (a run in several sources is kept once: the first's)."""
    try:
        import pandas as pd
    except ImportError:
        raise ConfigError("runs() returns a pandas DataFrame: pip install pandas") from None
    from plasticity_backdoor.study.store import Store, gather, read_export

    if not paths:
        raise ConfigError("runs: give a store or an export")
    frames = []
    for path in paths:
        if path.endswith(".csv"):
            cols, rows = read_export(path)
        else:
            with Store(path, create=False, readonly=True) as store:
                cols, rows = gather(store)
        frames.append(pd.DataFrame(rows, columns=cols))
    out = pd.concat(frames, ignore_index=True) if len(frames) > 1 else frames[0]
    return out.drop_duplicates(subset=["case_id", "seed"], keep="first").reset_index(drop=True)
