"""The batch in flight: a study's batch saves its training state after every chunk, so a study
killed mid-batch resumes that batch at its last chunk instead of update 0 (a fidelity batch is
36 runs of 1M steps, about 15 minutes of one core).

A checkpoint is one ``.npz`` beside the store (``<db>.inflight/``), written atomically, holding
the batch's state leaves, its per-chunk logs (training curve, TD losses) and a JSON header. It
resumes only the same batch on the same program: its name is a digest of the members (case id,
seed); its header names the compiled program (the static config), the CPU it was compiled for,
this package's source and the library versions, and all four must be this process's; every leaf
must match the fresh state's shape and dtype and the header's sha256. Anything else, it is set
aside with one line on stderr saying why and the batch starts from update 0; nothing is ever
unpickled. Resuming is exact:
the chunk is a pure function of (dyn, state, update), so a resumed run's weights are the same bits
as an uninterrupted one's (``tests/unit/test_inflight.py``). Batches whose attack acts from the
host between chunks (UNIDOOR's controller) or whose env is a host env keep Python state outside
the arrays and are not checkpointed.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from plasticity_backdoor.provenance import code_digest, cpu_id, versions

FORMAT = 2


def folder(db_path: str | os.PathLike) -> Path:
    """Where a store's in-flight checkpoints live."""
    return Path(f"{db_path}.inflight")


def _digest(arrays: Sequence[np.ndarray]) -> str:
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


class InFlight:
    """The checkpoint of one batch (``members``: its real (case, seed) pairs, before padding)."""

    def __init__(self, root: str | os.PathLike, members: Sequence[tuple[Any, int]], program: str = "") -> None:
        self.root = Path(root)
        self.members = [[c.case_id, int(sd)] for c, sd in members]
        self.key = hashlib.sha256(json.dumps({"format": FORMAT, "members": self.members}).encode()).hexdigest()[:24]
        self.path = self.root / f"{self.key}.npz"
        # what must be this process's for the saved state to go on the same way
        self.made_by = {"program": hashlib.sha256(program.encode()).hexdigest()[:16], "cpu": cpu_id(),
                        "code": code_digest(), "versions": versions()}

    def save(self, state: Any, logs: dict[str, list[np.ndarray]], done: int, train_s: float, total: int = 0) -> None:
        """Write the state after ``done`` of ``total`` updates, with each log's chunks joined on axis 1."""
        import jax

        leaves = [np.asarray(x) for x in jax.tree_util.tree_leaves(state)]
        joined = {k: np.concatenate(v, axis=1) for k, v in logs.items() if v}
        meta = {"format": FORMAT, "key": self.key, "members": self.members, **self.made_by, "done": int(done),
                "total": int(total), "train_s": float(train_s), "leaves": len(leaves), "logs": sorted(joined),
                "sha256": _digest(leaves + [joined[k] for k in sorted(joined)]),
                "written": time.strftime("%Y-%m-%dT%H:%M:%S")}
        self.root.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(self.path.name + ".tmp")
        with open(tmp, "wb") as f:
            np.savez(f, meta=np.asarray(json.dumps(meta)), **{f"leaf_{i}": x for i, x in enumerate(leaves)},
                     **{f"log_{k}": v for k, v in joined.items()})
        os.replace(tmp, self.path)

    def restore(self, template: Any) -> tuple[Any, dict[str, list[np.ndarray]], int, float] | None:
        """(state, logs, updates done, training seconds so far) from this batch's checkpoint, or
        None when there is none or it does not fit ``template`` (the fresh state)."""
        import jax
        import jax.numpy as jnp

        if not self.path.exists():
            return None
        try:
            with np.load(self.path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                if meta.get("format") != FORMAT or meta.get("key") != self.key or meta.get("members") != self.members:
                    raise ValueError("written for another batch")
                for what, label in (("program", "another compiled program (other static settings)"),
                                    ("cpu", "another CPU"), ("code", "other code"),
                                    ("versions", "other library versions")):
                    if meta.get(what) != self.made_by[what]:
                        raise ValueError(f"written by {label}: {meta.get(what)!r}, here {self.made_by[what]!r}"
                                         if what == "cpu" else f"written by {label}")
                fresh, treedef = jax.tree_util.tree_flatten(template)
                if meta["leaves"] != len(fresh):
                    raise ValueError(f"{meta['leaves']} arrays, the state has {len(fresh)}")
                leaves = [z[f"leaf_{i}"] for i in range(len(fresh))]
                for i, (a, b) in enumerate(zip(leaves, fresh, strict=True)):
                    if a.shape != tuple(np.shape(b)) or a.dtype != np.asarray(b).dtype:
                        raise ValueError(f"array {i} is {a.dtype}{list(a.shape)}, the state's is "
                                         f"{np.asarray(b).dtype}{list(np.shape(b))}")
                logs = {k: z[f"log_{k}"] for k in meta["logs"]}
                if _digest(leaves + [logs[k] for k in sorted(logs)]) != meta["sha256"]:
                    raise ValueError("its contents do not match its sha256")
        except Exception as e:  # noqa: BLE001 - any unreadable file: start the batch afresh
            print(f"in-flight checkpoint {self.path} not resumed ({type(e).__name__}: {e}); "
                  "the batch starts from update 0", file=sys.stderr)
            self.discard()
            return None
        state = jax.tree_util.tree_unflatten(treedef, [jnp.asarray(x) for x in leaves])
        return state, {k: [v] for k, v in logs.items()}, int(meta["done"]), float(meta["train_s"])

    def discard(self) -> None:
        self.path.unlink(missing_ok=True)


def resume(ckpt: InFlight | None, state: Any, names: Sequence[str], total: int,
           progress: Any = None) -> tuple[Any, dict[str, list[np.ndarray]], int, float]:
    """Where a batch starts: (state, its per-chunk logs by name, updates done, training seconds so
    far) from ``ckpt`` when it holds this batch, else the fresh ``state`` at update 0. A resumed
    start is reported to ``progress`` at once, so the bar does not sit at 0 for a chunk."""
    got = ckpt.restore(state) if ckpt is not None else None
    if got is None:
        return state, {n: [] for n in names}, 0, 0.0
    state, logs, done, prior_s = got
    if progress is not None:
        progress(done, total, prior_s)
    return state, {n: logs.get(n, []) for n in names}, done, prior_s


def saved(root: str | os.PathLike) -> list[dict[str, Any]]:
    """The header of every readable checkpoint in ``root`` (members, updates done of total, when
    written), plus its ``path``: what `pbd study status` shows of the batches in flight."""
    out = []
    for p in sorted(Path(root).glob("*.npz")) if Path(root).is_dir() else ():
        try:
            with np.load(p, allow_pickle=False) as z:
                out.append({**json.loads(str(z["meta"])), "path": str(p)})
        except Exception:  # noqa: BLE001 - unreadable: restore() reports it if its batch comes
            continue
    return out


def prune(root: str | os.PathLike, done: set[tuple[str, int]]) -> int:
    """Delete the checkpoints of batches whose every member is in the store (killed after the
    results were written, before the file was removed); returns how many."""
    n = 0
    for meta in saved(root):
        if all((c, sd) in done for c, sd in meta["members"]):
            Path(meta["path"]).unlink(missing_ok=True)
            n += 1
    return n
