"""Learning algorithms as pure init / rollout / update functions, and the one table the runner,
the study executor and the CLI consult: which host loop trains a case's algorithm and what makes
two cases share a compiled program. Adding an algorithm is one entry here plus its modules."""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from typing import Any, Protocol

# name -> the module of its host loop, which has ``run_members(members, progress, chunk_target, zoo,
# monitor, agents, inflight)`` (train and evaluate one vmapped batch; ``agents``: a zoo the trained
# agents are saved into; ``inflight``: the batch's checkpoint, ``study/inflight.py``),
# ``signature(cfg, monitor, chunk_target)`` and ``unsupported(cfg)`` (why a case can't run yet, or None)
HOST_LOOPS = {"ppo": "plasticity_backdoor.study.runner", "ddpg": "plasticity_backdoor.study.offpolicy",
              "maddpg": "plasticity_backdoor.study.offpolicy"}


class HostLoop(Protocol):
    """What the runner, the study executor, the zoo and the CLI need of an algorithm; each host-loop
    module implements it over its algorithm's pure ``make_static`` / ``make_dyn`` / ``init`` /
    ``chunk`` / ``evaluate`` functions (``algos/ppo.py``, ``algos/ddpg.py``)."""

    def run_members(self, members: Sequence[tuple[Any, int]], progress: Any, chunk_target: int, zoo: Any,
                    monitor: Any, agents: Any, inflight: Any = None) -> list[dict]: ...  # one result each

    def signature(self, cfg: Any, monitor: Any, chunk_target: int) -> Any: ...  # equal: one compiled program

    def unsupported(self, cfg: Any) -> str | None: ...  # why the case can't run, one line

    def provider_agents(self, zoo: Any, pcfg: Any, seeds: Sequence[int], progress: Any) -> Any: ...  # TM-Post

    def budget_unit(self, env: Any) -> int: ...  # env steps one update consumes (budgets round to it)

    def calibrate(self, cfg: Any, width: int, monitor: Any) -> dict[str, float]: ...  # steps_per_s, compile_s


def host_loop(algo: str) -> HostLoop:
    return importlib.import_module(HOST_LOOPS[algo])  # type: ignore[return-value]


def run_members(members: Sequence[tuple[Any, int]], progress: Any = None, chunk_target: int = 10,
                zoo: Any = None, monitor: Any = None, agents: Any = None, inflight: Any = None) -> list[dict]:
    """Train and evaluate (case, seed) members of one signature with their algorithm's host loop;
    with ``agents`` (a zoo), each member's trained agent is saved there; ``inflight``: the batch's
    checkpoint (``study/inflight.py``), which a killed batch resumes from."""
    return host_loop(members[0][0].algo).run_members(members, progress, chunk_target, zoo, monitor, agents,
                                                     inflight)


def signature(cfg: Any, monitor: Any = None, chunk_target: int = 10) -> Any:
    """Cases with equal signatures share one compiled program (None: the case batches alone)."""
    sig = host_loop(cfg.algo).signature(cfg, monitor, chunk_target)
    return None if sig is None else (cfg.algo, sig)


def program(sig: Any) -> Any:
    """The compiled program behind a ``signature``: (algorithm, static config), the first part of
    every host loop's signature. Batches that differ only in what else a signature holds (the
    TM-Post provider, UNIDOOR's settings) run the same program."""
    return None if sig is None else (sig[0], sig[1][0])


def unsupported(cfg: Any) -> str | None:
    """Why ``cfg`` cannot run with its algorithm yet (one line), or None."""
    return host_loop(cfg.algo).unsupported(cfg)
