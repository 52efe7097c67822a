"""What the study loop needs of a learning algorithm (``Algorithm``), and the lane conventions every
algorithm shares: how seeds become PRNG keys, how a lone member is padded to two lanes, how one
case's numbers are broadcast over lanes.

An algorithm is pure functions over a static config (what shapes the compiled program) and a
dynamic one (numbers: learning rates, the attack's targets), plus one object implementing this
interface; ``study/loop.py`` does the rest (resume, progress, host-side controllers, providers,
records, the in-flight checkpoint) for every algorithm alike.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from plasticity_backdoor.config import CaseConfig
from plasticity_backdoor.metrics.monitor import MonitorConfig

# (updates done, of total, training seconds so far); the first call, before any update of this process,
# says where it starts: 0, or the updates a resumed checkpoint had done (an earlier process's work)
Progress = Callable[[int, int, float], None]

HEADROOM = 1.5  # memory estimates: XLA temporaries, copies between chunks, allocator slack


def lanes(members: Sequence[Any]) -> tuple[list[Any], bool]:
    """The members a vmapped program runs: a lone member runs as two identical lanes and the copy
    is dropped. XLA compiles a batch of width 1 differently from every wider one: the degenerate
    batch axis turns batched dots into plain ones (another kernel, another summation order) and
    changes how LLVM contracts multiply-adds into FMAs in the fused env and policy loops, so a
    (case, seed) trained alone drifted from the same (case, seed) trained beside others. Widths
    >= 2 agree bit for bit. Returns (lanes, padded)."""
    members = list(members)
    return (members * 2, True) if len(members) == 1 else (members, False)


def seed_key(case_id: str, seed: int) -> jax.Array:
    """fold_in(root, hash(case_id), seed): the same case and seed give the same numbers."""
    root = jax.random.PRNGKey(0)
    return jax.random.fold_in(jax.random.fold_in(root, int(case_id[:8], 16) & 0x7FFFFFFF), seed)


def eval_key(cfg: CaseConfig, seed: int) -> jax.Array:
    """Fixed evaluation seeds: depend on the seed only, so cases are evaluated on the same draws."""
    return jax.random.PRNGKey(cfg.eval.seed_offset + seed)


def batched(dyn: Any, n: int) -> Any:
    """One case's dynamic config broadcast over ``n`` lanes."""
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), dyn)


def stacked(trees: Sequence[Any]) -> Any:
    """Trees of one structure stacked leaf by leaf on a new leading (lane) axis."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *trees)


def tree_bytes(tree: Any) -> int:
    """Bytes of a tree's arrays (or of ``jax.eval_shape``'s shapes)."""
    return sum(int(np.prod(x.shape)) * np.dtype(x.dtype).itemsize for x in jax.tree_util.tree_leaves(tree))


def lane(tree: Any, i: int) -> Any:
    """Lane ``i`` of a batched tree, as numpy (what a checkpoint saves)."""
    return jax.tree_util.tree_map(lambda x: np.asarray(x[i]), tree)


def updates_per_chunk(num_updates: int, target_chunks: int = 10) -> int:
    """The largest divisor of num_updates not above num_updates / target_chunks (so every chunk
    has the same static shape and there are at least ``target_chunks`` progress points)."""
    limit = max(1, math.ceil(num_updates / target_chunks))
    return max(d for d in range(1, limit + 1) if num_updates % d == 0)


class Trained(NamedTuple):
    """A trained batch, lanes first: what evaluation, records and checkpoints read."""

    static: Any
    dyn: Any
    state: Any
    curve: np.ndarray  # (lanes, updates) mean return of the episodes each update finished
    logs: dict[str, np.ndarray]  # the algorithm's other per-update logs (off-policy: TD losses)
    compile_s: float
    train_s: float
    host: Any = None  # the host-side controller, if the attack has one
    profile: dict | None = None  # host envs: where the training time went
    resumes: list = []  # each resume from an in-flight checkpoint: {update, of, written, notes?} (none: one go)


class Released(NamedTuple):
    """Released agents of one config read back from a zoo, batched over seeds."""

    start: Any  # what ``Algorithm.program`` takes to start post-training from them
    records: list[dict]  # per seed: provider id, seed, release metrics, checkpoint path
    agents: Any = None  # the algorithm's own view of them (PPO: static, dyn, state), if it needs one


class Program(Protocol):
    """One batch's compiled training, ready to step: ``state`` is the lanes' initial state."""

    state: Any
    compile_s: float
    exact_resume: bool  # all of its state is in ``state``: a resumed run is the same bits as one in one go
    exact_resume_note: str  # else: what a resume changes, in a few words (the run's record keeps it)
    # optional: ``free`` updates of ``free_chunk``, a longer chunk for where a host controller has
    # nothing to do (the loop reads 0, none, when a program lacks it)
    free: int

    def chunk(self, dyn: Any, state: Any, done: jax.Array) -> tuple[Any, dict]: ...

    def free_chunk(self, dyn: Any, state: Any, done: jax.Array) -> tuple[Any, dict]: ...

    def resumed(self, state: Any, done: int) -> Any: ...  # a state read from a checkpoint, made ready to go on

    def close(self) -> None: ...

    def profile(self, train_s: float) -> dict | None: ...


class JitProgram:
    """A ``Program`` whose chunk is one compiled XLA program: all its state is in the arrays, and
    there is nothing to close or profile."""

    exact_resume = True
    exact_resume_note = ""
    free = 0

    def resumed(self, state: Any, done: int) -> Any:
        return state

    def close(self) -> None:
        pass

    def profile(self, train_s: float) -> dict | None:
        return None


class Algorithm(Protocol):
    """What the study loop, the grid, the zoo and the CLI need of one learning algorithm."""

    name: str
    log_names: tuple[str, ...]  # per-chunk logs besides the curve, concatenated over chunks

    def unsupported(self, cfg: CaseConfig) -> str | None: ...  # why the case can't run, one line

    def budget_unit(self, env: Any) -> int: ...  # env steps one update consumes (budgets round to it)

    def chunk_size(self, cfg: CaseConfig, chunk_target: int) -> int: ...  # updates per jitted chunk

    def make_static(self, cfg: CaseConfig, k: int, monitor: MonitorConfig | None) -> Any: ...

    def make_dyn(self, cfg: CaseConfig) -> Any: ...

    def prepares(self, cfg: CaseConfig) -> bool: ...  # a per-case preparation (BadRL-TO's search): batches alone

    def program(self, cfg: CaseConfig, static: Any, dyn: Any, keys: jax.Array, start: Any, mirror: bool) -> Program: ...

    def logs(self, info: dict) -> tuple[np.ndarray, dict[str, np.ndarray]]: ...  # one chunk: curve, others

    def empty_logs(self, static: Any, lanes: int) -> dict[str, np.ndarray]: ...

    def evaluate(self, cfg: CaseConfig, tr: Trained, seeds: Sequence[int],
                 mirror: bool) -> tuple[list[dict], float]: ...

    def release_eval(self, cfg: CaseConfig, tr: Trained, released: Released, seeds: Sequence[int],
                     mirror: bool) -> tuple[list[dict], float]: ...  # the released agents under the trigger

    def prepare(self, cfg: CaseConfig, clean: Released, mirror: bool) -> tuple[Any, list[dict]]: ...  # dyn, per lane

    def params(self, state: Any) -> Any: ...  # what the weights' digest covers

    def learning_updates(self, cfg: CaseConfig) -> int: ...

    def record(self, cfg: CaseConfig, i: int, tr: Trained) -> dict[str, Any]: ...  # the algorithm's own fields

    def pathology_records(self, tr: Trained) -> list[dict[str, Any]]: ...

    def save_agent(self, zoo: Any, cfg: CaseConfig, seed: int, tr: Trained, i: int, meta: dict,
                   lib: dict) -> str: ...  # lane ``i``'s agent into ``zoo``; returns its checkpoint path

    def load_agents(self, zoo: Any, cfg: CaseConfig, seeds: Sequence[int]) -> tuple[Any, list[dict], Any]: ...

    def lane_bytes(self, cfg: CaseConfig, monitor: MonitorConfig | None) -> int: ...  # memory of one lane

    def calibrate(self, cfg: CaseConfig, width: int, monitor: MonitorConfig | None) -> dict[str, float] | None: ...

    def release(self) -> None: ...  # drop this algorithm's compiled programs


def legacy_dyn(leaves: list, template: Any) -> Any:
    """A checkpoint's dynamic config laid out as before the plug-ins owned their numbers (the
    algorithm's own numbers, then one record of every attack's, ``attacks.common.LEGACY_DYN``, then
    one of every intervention's, ``interventions.LEGACY_DYN``) as ``template``'s tree: each number
    from its old place. None where ``template`` has no such parts or the count differs."""
    from plasticity_backdoor import attacks, interventions
    from plasticity_backdoor.attacks import common

    fields = getattr(template, "_fields", ())
    if fields[-2:] != ("attack", "iv"):
        return None
    head = len(jax.tree_util.tree_leaves(tuple(getattr(template, f) for f in fields[:-2])))
    n_attack, n_iv = len(common.LEGACY_DYN), len(interventions.LEGACY_DYN)
    if len(leaves) != head + n_attack + n_iv:
        return None
    attack = attacks.from_legacy(list(leaves[head:head + n_attack]), template.attack)
    iv = interventions.from_legacy(list(leaves[head + n_attack:]), template.iv)
    new, treedef = jax.tree_util.tree_flatten(template._replace(iv=iv))
    n_new_attack = len(jax.tree_util.tree_leaves(template.attack))
    return jax.tree_util.tree_unflatten(treedef, list(leaves[:head]) + attack + new[head + n_new_attack:])
