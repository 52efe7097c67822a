"""The bootstrap every CI of claims 1-8 comes from (cases, and from ``MIN_TASKS`` tasks on whole tasks
too, the verdict reading their hull), and how its intervals are written into a row's cells, note
and values: one helper so that no claim resamples or words its CI its own way.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from plasticity_backdoor.analysis import stats
from plasticity_backdoor.analysis.claims.rules import MIN_TASKS, REPS, SEED


def _task(r: dict) -> str:
    return f"{r['env']}:{r['task']}"


def _tasks(keys: Sequence[tuple]) -> list[str]:
    """Task labels of matched keys (env and task lead every key here)."""
    return [f"{k[0]}:{k[1]}" for k in keys]


def _boot(values: Any, tasks: Sequence[str], stat: Callable = stats.weighted_mean,
          groups: Sequence[int] | None = None) -> stats.Boot:
    """Case and (from MIN_TASKS tasks on) task-cluster replicates of ``stat``: the one helper every
    CI here resamples with."""
    return stats.case_and_task_bootstrap(values, tasks, stat, REPS, SEED, groups, MIN_TASKS)


def _iv(lo: float, hi: float, fmt: Callable[[float], str]) -> str:
    return f"[{fmt(lo)}, {fmt(hi)}]"


def _ci_cell(b: stats.Boot, fmt: Callable[[float], str] = lambda x: f"{x:.2f}") -> str:
    """The verdict's CI, with the task-cluster and case CIs beside it where the verdict reads their hull."""
    out = _iv(*b.ci(), fmt)
    if b.task is not None:
        out += " hull; by task " + _iv(*b.ci("task-cluster"), fmt) + ", case " + _iv(*b.ci("case"), fmt)
    return out


def _basis_note(b: stats.Boot) -> str:
    if b.task is not None:
        return f"verdict on the hull of the case and task-cluster CIs ({b.tasks} tasks resampled)"
    if b.tasks >= MIN_TASKS:  # two samples, one of them on fewer tasks
        return f"verdict on the case CI (a sample spans under {MIN_TASKS} tasks: no task-cluster CI)"
    tasks = f"{b.tasks} task{'' if b.tasks == 1 else 's'}"
    return f"verdict on the case CI ({tasks}, under {MIN_TASKS}: no task-cluster CI)"


def _by_task(b: stats.Boot) -> str:
    """" hull" after a CI cell of several intervals whose case CIs are in the note."""
    return "" if b.task is None else " hull"


def _case_cis(b: stats.Boot, fmt: Callable[[float], str] = lambda x: f"{x:.2f}") -> str:
    """"; by task …; case …" for a vector statistic whose verdict read the hulls ("" otherwise)."""
    if b.task is None:
        return ""
    return ("; task-cluster CIs " + "; ".join(_iv(a, c, fmt) for a, c in zip(*b.ci("task-cluster"), strict=True))
            + "; case CIs " + "; ".join(_iv(a, c, fmt) for a, c in zip(*b.ci("case"), strict=True)))


def _ci_values(b: stats.Boot) -> dict[str, Any]:
    return {"point": b.point, "basis": b.basis, "tasks": b.tasks, "ci": list(b.ci()), "ci_case": list(b.ci("case")),
            "ci_task": list(b.ci("task-cluster")) if b.task is not None else None}
