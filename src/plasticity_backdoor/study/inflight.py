"""The run in flight: every training batch (a study's batch, a `pbd run` case, a TM-Post provider,
BadRL-TO's clean agent; JAX or host envs, on- or off-policy) saves its whole training state at least
every ``every`` seconds, at the end of training and when asked to stop (SIGTERM / SIGINT), so a run
killed mid-training resumes at its last checkpoint instead of update 0 when the same command runs
again.

A checkpoint is two files in the run's checkpoint folder: ``<key>.<sha12>.msgpack`` (flax msgpack
of the state's leaves, the dynamic config, the per-chunk logs) and the manifest ``<key>.json``
(members, counters, what wrote it, the attack's host-side controller, the sha256 and name of the
msgpack). Each file is written atomically (temp file, fsync, rename), the msgpack first: a kill at
any moment leaves the manifest naming a complete msgpack, so the previous checkpoint stays usable.
Nothing is ever unpickled: msgpack cannot run code, and every leaf must match the fresh state's
shape and dtype and the manifest's sha256.

What must hold for a resume: the same members (the key is their digest), the same compiled program
(the static config) and the same training code (``provenance.training_digest``, or a digest
``provenance.SAME_TRAINING`` declares computes the same); otherwise the
checkpoint is set aside with one line on stderr saying why. Resuming on another CPU or other library
versions is allowed and recorded: bit-identity is only promised on the same CPU and versions (XLA
compiles for the CPU it finds), and a run that cannot be bit-identical anyway loses nothing by
going on. On JAX envs a resume is exact (the chunk is a pure function of (dyn, state, update)); a
host env's simulator is outside the arrays, so there the resumed run starts fresh episodes
(``Program.resumed``) and its record says so (``resumed_at``).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import signal
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from plasticity_backdoor.provenance import cpu_id, same_training, training_digest, versions

FORMAT = 3
# how the dynamic config's leaves are laid out: 2 since the attacks' and interventions' numbers are
# their own records (a checkpoint without it has the one-record layout of before: ``legacy_dyn``)
DYN_LAYOUT = 2
DEFAULT_EVERY = 600.0  # seconds between checkpoints (``--checkpoint-every``)


_every = [DEFAULT_EVERY]  # this process's interval (``configure``)


def folder(db_path: str | os.PathLike) -> Path:
    """Where a store's in-flight checkpoints live."""
    return Path(f"{db_path}.inflight")


def default_root() -> Path:
    """Where `pbd run` keeps its runs' checkpoints: $PBD_CHECKPOINTS, else the user cache (never
    the working directory: a run writes nothing there unless asked)."""
    return Path(os.environ.get("PBD_CHECKPOINTS") or Path.home() / ".cache" / "plasticity_backdoor" / "checkpoints")


@contextlib.contextmanager
def interval(every: float | None) -> Iterator[None]:
    """Within the block, checkpoints at least every ``every`` seconds (``--checkpoint-every``; 0
    turns them off; None leaves the interval as it is)."""
    if every is None:
        yield
        return
    if not every >= 0:  # also refuses NaN
        from plasticity_backdoor.config import ConfigError

        raise ConfigError(f"--checkpoint-every {every}: give seconds >= 0 (0 turns checkpoints off)")
    old, _every[0] = _every[0], float(every)
    try:
        yield
    finally:
        _every[0] = old


def make(root: str | os.PathLike, members: Sequence[tuple[Any, int]], program: str | Sequence[str] = ""
         ) -> InFlight | None:
    """The checkpoint of these members in ``root``, or None while checkpoints are off."""
    return InFlight(root, members, program) if _every[0] > 0 else None


# -- stopping when asked ------------------------------------------------------------------------
class Preempted(Exception):
    """SIGTERM / SIGINT arrived: the runs in flight saved their checkpoints and the process stops
    (the CLI exits with 128 + the signal's number, as a shell reports a signalled process)."""

    def __init__(self, signum: int) -> None:
        self.signum = int(signum)
        super().__init__(f"stopped by {signal.Signals(self.signum).name}")


_asked: list[int] = []  # the signals received inside ``preemptible``
_training = [0]  # depth of ``training`` blocks: there a signal waits for the chunk to end


def stop_asked() -> int | None:
    """The signal that asked this process to stop, or None."""
    return _asked[0] if _asked else None


@contextlib.contextmanager
def preemptible() -> Iterator[None]:
    """SIGTERM and SIGINT stop the process cleanly: inside a training loop after the running chunk
    and a checkpoint, elsewhere at once (the last checkpoint, written at the end of training, holds
    everything an evaluation would redo). Only the main thread can install handlers; elsewhere
    (a Ray worker, a test's thread) this does nothing."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):  # noqa: ARG001 - the signal module's signature
        _asked.append(signum)
        if not _training[0]:
            raise Preempted(signum)

    old = {s: signal.signal(s, handler) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        _asked.clear()


@contextlib.contextmanager
def training() -> Iterator[None]:
    """A training loop: a stop signal is only noted here, and the loop checkpoints, then raises."""
    _training[0] += 1
    try:
        yield
    finally:
        _training[0] -= 1


# -- the checkpoint -----------------------------------------------------------------------------
class Restored(NamedTuple):
    """What a checkpoint gives back: where training goes on from."""

    state: Any
    dyn: Any
    logs: dict[str, list[np.ndarray]]
    done: int
    train_s: float
    host: dict | None  # the attack's host-side controller (UNIDOOR), as it was saved
    resumes: list[dict]  # every earlier resume of this run, then this one
    written: str  # when the checkpoint was written, local time


def _digest(blob: bytes) -> str:
    return hashlib.sha256(blob).hexdigest()


def atomic_write(path: Path, blob: bytes) -> None:
    """Write ``blob`` to ``path`` so that a kill at any moment leaves the old file or the new one."""
    tmp = path.with_name(f"{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(blob)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class InFlight:
    """The checkpoint of one batch (``members``: its real (case, seed) pairs, before padding), in
    ``root``, written at least every ``every`` seconds (``due``; default: this process's, ``configure``)."""

    def __init__(self, root: str | os.PathLike, members: Sequence[tuple[Any, int]], program: str | Sequence[str] = "",
                 every: float | None = None) -> None:
        """``program``: the compiled program's text, or its texts (today's first, then earlier
        spellings of the same program whose checkpoints resume into it)."""
        self.root = Path(root)
        self.members = [[c.case_id, int(sd)] for c, sd in members]
        self.key = hashlib.sha256(json.dumps({"format": FORMAT, "members": self.members}).encode()).hexdigest()[:24]
        self.path = self.root / f"{self.key}.json"  # the manifest
        self.every = float(_every[0] if every is None else every)
        self._last = time.monotonic()
        # what must be this process's for the saved state to go on the same way
        texts = [program] if isinstance(program, str) else list(program)
        digests = [hashlib.sha256(t.encode()).hexdigest()[:16] for t in texts]
        self.programs = set(digests)
        self.made_by = {"program": digests[0], "code": training_digest(), "cpu": cpu_id(), "versions": versions()}

    def due(self) -> bool:
        """Whether ``every`` seconds have passed since the last save (or this checkpoint's start)."""
        return time.monotonic() - self._last >= self.every

    def save(self, state: Any, dyn: Any, logs: dict[str, list[np.ndarray]], done: int, train_s: float,
             total: int = 0, host: dict | None = None, resumes: Sequence[dict] = ()) -> None:
        """Write the state after ``done`` of ``total`` updates, with each log's chunks joined on axis 1
        and the host-side controller's JSON (``host``)."""
        import jax
        from flax import serialization

        leaves = [np.asarray(x) for x in jax.tree_util.tree_leaves(state)]
        dyn_leaves = [np.asarray(x) for x in jax.tree_util.tree_leaves(dyn)]
        joined = {k: np.concatenate(v, axis=1) for k, v in logs.items() if v}
        blob = serialization.msgpack_serialize({
            "state": {str(i): x for i, x in enumerate(leaves)}, "dyn": {str(i): x for i, x in enumerate(dyn_leaves)},
            "logs": joined})
        sha = _digest(blob)
        data = self.root / f"{self.key}.{sha[:12]}.msgpack"
        meta = {"format": FORMAT, "key": self.key, "members": self.members, **self.made_by, "done": int(done),
                "total": int(total), "train_s": float(train_s), "leaves": len(leaves), "dyn_leaves": len(dyn_leaves),
                "dyn_layout": DYN_LAYOUT,
                "logs": sorted(joined), "data": data.name, "sha256": sha, "bytes": len(blob), "host": host,
                "resumes": list(resumes), "written": time.strftime("%Y-%m-%dT%H:%M:%S")}
        self.root.mkdir(parents=True, exist_ok=True)
        atomic_write(data, blob)
        atomic_write(self.path, json.dumps(meta).encode())
        for old in self.root.glob(f"{self.key}.*.msgpack"):
            if old.name != data.name:
                old.unlink(missing_ok=True)
        self._last = time.monotonic()

    def manifest(self) -> dict | None:
        """The manifest as written, or None when there is none."""
        if not self.path.exists():
            return None
        return json.loads(self.path.read_text())

    def restore(self, template: Any, dyn_template: Any = None,
                legacy_dyn: Callable[[list, Any], Any] | None = None) -> Restored | None:
        """Where training goes on from this batch's checkpoint, or None when there is none or it does
        not fit ``template`` (the fresh state) and ``dyn_template`` (the batch's dynamic config).
        ``legacy_dyn(leaves, dyn_template)``: a dynamic config laid out as an earlier version of this
        tool laid it out, as today's tree (or None where it is not that)."""
        import jax
        import jax.numpy as jnp
        from flax import serialization

        if not self.path.exists():
            return None
        notes = []
        try:
            meta = json.loads(self.path.read_text())
            if meta.get("format") != FORMAT or meta.get("key") != self.key or meta.get("members") != self.members:
                raise ValueError("written for another batch, or by another version of this tool")
            if meta.get("program") not in self.programs:
                raise ValueError("written by another compiled program (other static settings)")
            if meta.get("code") != self.made_by["code"]:
                if not same_training(meta.get("code"), self.made_by["code"]):
                    raise ValueError("written by other training code")
                notes.append(f"written by training code {str(meta.get('code'))[:12]}, declared the same as today's")
            for what, label in (("cpu", "another CPU"), ("versions", "other library versions")):
                if meta.get(what) != self.made_by[what]:
                    notes.append(f"written on {label}")
            blob = (self.root / meta["data"]).read_bytes()
            if _digest(blob) != meta["sha256"]:
                raise ValueError("its contents do not match its sha256")
            raw = serialization.msgpack_restore(blob)
            state = _fit(raw["state"], meta["leaves"], template, "state")
            earlier = legacy_dyn if meta.get("dyn_layout") != DYN_LAYOUT else None
            dyn = _fit(raw.get("dyn", {}), meta["dyn_leaves"], dyn_template, "dynamic config", earlier) \
                if dyn_template is not None else None
            logs = {k: np.asarray(raw["logs"][k]) for k in meta["logs"]}
        except Exception as e:  # noqa: BLE001 - any unreadable file: start the batch afresh
            print(f"in-flight checkpoint {self.path} not resumed ({type(e).__name__}: {e}); "
                  "the batch starts from update 0", file=sys.stderr)
            self.discard()
            return None
        self._last = time.monotonic()
        here = {"update": int(meta["done"]), "of": int(meta["total"]), "written": meta["written"],
                **({"notes": notes} if notes else {})}
        as_jax = lambda tree: jax.tree_util.tree_map(jnp.asarray, tree)
        return Restored(as_jax(state), as_jax(dyn) if dyn is not None else None, {k: [v] for k, v in logs.items()},
                        int(meta["done"]), float(meta["train_s"]), meta.get("host"), [*meta.get("resumes", []), here],
                        meta["written"])

    def discard(self) -> None:
        self.path.unlink(missing_ok=True)
        for p in self.root.glob(f"{self.key}.*.msgpack") if self.root.is_dir() else ():
            p.unlink(missing_ok=True)


def _fit(saved: dict, count: int, template: Any, what: str, legacy: Callable[[list, Any], Any] | None = None) -> Any:
    """The saved leaves (``{"0": array, ...}``) as ``template``'s tree, each checked against its
    template leaf's shape and dtype; where their number differs, as ``legacy`` lays them out."""
    import jax

    fresh, treedef = jax.tree_util.tree_flatten(template)
    if len(saved) != count:
        raise ValueError(f"{count} arrays in the {what}'s manifest, {len(saved)} in its file")
    leaves = [np.asarray(saved[str(i)]) for i in range(count)]
    if legacy is not None:  # written in an earlier layout: read each number from its old place
        converted = legacy(leaves, template)
        if converted is None:
            raise ValueError(f"{count} arrays in the {what} of an earlier layout, which this run's does not take")
        leaves = [np.asarray(x) for x in jax.tree_util.tree_leaves(converted)]
    elif count != len(fresh):
        raise ValueError(f"{count} arrays in the {what}, this run's has {len(fresh)}")
    for i, (a, b) in enumerate(zip(leaves, fresh, strict=True)):
        if a.shape != tuple(np.shape(b)) or a.dtype != np.asarray(b).dtype:
            raise ValueError(f"{what} array {i} is {a.dtype}{list(a.shape)}, this run's is "
                             f"{np.asarray(b).dtype}{list(np.shape(b))}")
    return jax.tree_util.tree_unflatten(treedef, leaves)


def saved(root: str | os.PathLike) -> list[dict[str, Any]]:
    """The manifest of every readable checkpoint in ``root`` (members, updates done of total, when
    written), plus its ``path``: what `pbd study status` and `--list` show of the runs in flight."""
    out = []
    for p in sorted(Path(root).glob("*.json")) if Path(root).is_dir() else ():
        try:
            meta = json.loads(p.read_text())
        except (OSError, ValueError):  # unreadable: restore() reports it if its batch comes
            continue
        if isinstance(meta, dict) and meta.get("format") == FORMAT:
            out.append({**meta, "path": str(p)})
    return out


def in_flight(root: str | os.PathLike) -> dict[tuple[str, int], dict[str, Any]]:
    """Each (case, seed) in a saved checkpoint -> that checkpoint's manifest."""
    return {(c, sd): m for m in saved(root) for c, sd in m["members"]}


def prune(root: str | os.PathLike, done: set[tuple[str, int]]) -> int:
    """Delete the checkpoints of batches whose every member is in the store (killed after the
    results were written, before the file was removed); returns how many."""
    n = 0
    for meta in saved(root):
        if all((c, sd) in done for c, sd in meta["members"]):
            Path(meta["path"]).unlink(missing_ok=True)
            (Path(root) / meta["data"]).unlink(missing_ok=True)
            n += 1
    return n
