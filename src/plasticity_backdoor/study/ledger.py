"""A campaign ledger: what a fresh clone needs to continue a study, small enough to commit.

The store (SQLite under ``runs/``) stays the working copy; the ledger is what travels with the
repository:

    <ledger>/LEDGER.json        the marker (format, version)
    <ledger>/runs.jsonl         every finished run, one line each, with its store rows (all but two
                                figure-only artifacts, ``FIGURE_ONLY``: about 10 KB a run)
    <ledger>/runs.csv           the same runs as the compact export (`pbd export`'s columns)
    <ledger>/providers/         a zoo: the finished providers (msgpack + sidecar, sha256-verified on use)
    <ledger>/inflight/          the newest checkpoint of each batch in training (msgpack + manifest)
    <ledger>/providers/.inflight/  the same for providers in training

``pbd study ... --ledger DIR`` imports the runs into the store on start (so they are skipped), trains
providers into and reads them from the ledger's zoo, keeps its checkpoints in the ledger, and
appends each finished batch's runs. Committing the folder every half hour means a machine that
disappears costs at most the time since the last commit.
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import json
import os
import shutil
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from plasticity_backdoor.config import ConfigError
from plasticity_backdoor.study.inflight import atomic_write
from plasticity_backdoor.study.store import Store

# artifacts a ledger leaves out: the monitor's full gradient matrices (0/10/100% of training) and the
# second layer's weights feed two report figures only, and are 95% of a run's rows (240 of 250 KB)
FIGURE_ONLY = ("pathology_matrices", "second_layer")

FORMAT = "plasticity-backdoor ledger"
VERSION = 1
MARKER = "LEDGER.json"


class Ledger:
    """A ledger folder (created on first use; a non-empty folder without the marker is refused)."""

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root).resolve()
        marker = self.root / MARKER
        if self.root.exists() and not self.root.is_dir():
            raise ConfigError(f"--ledger {self.root} is a file, not a ledger folder")
        if marker.is_file():
            try:
                meta = json.loads(marker.read_text())
            except ValueError as e:
                raise ConfigError(f"--ledger {self.root}: unreadable {MARKER} ({e})") from None
            if not isinstance(meta, dict) or meta.get("format") != FORMAT:
                raise ConfigError(f"--ledger {self.root}: {MARKER} is not a {FORMAT!r} marker")
            if meta.get("version") != VERSION:
                raise ConfigError(f"--ledger {self.root}: ledger version {meta.get('version')}, this code reads "
                                  f"version {VERSION}")
        elif self.root.is_dir() and any(p.name != "README.md" for p in self.root.iterdir()):
            raise ConfigError(f"--ledger {self.root} is not a ledger (no {MARKER}); give an empty or new folder, "
                              "or an existing ledger")
        else:
            self.root.mkdir(parents=True, exist_ok=True)
            atomic_write(marker, json.dumps({"format": FORMAT, "version": VERSION}).encode())
        self.runs_path = self.root / "runs.jsonl"
        self.csv_path = self.root / "runs.csv"

    @property
    def providers(self) -> str:
        """The ledger's zoo folder."""
        return str(self.root / "providers")

    @property
    def checkpoints(self) -> Path:
        """Where the study's in-flight checkpoints live while it runs from this ledger."""
        return self.root / "inflight"

    def entries(self) -> list[dict[str, Any]]:
        """Every run line of ``runs.jsonl`` (a line cut off by a kill mid-write is skipped)."""
        return _parse(self.runs_path.read_text(encoding="utf-8")) if self.runs_path.is_file() else []

    def keys(self) -> set[tuple[str, int]]:
        return {(e["case_id"], int(e["seed"])) for e in self.entries()}

    @contextlib.contextmanager
    def locked(self) -> Iterator[None]:
        """The ledger's files to this process alone (several studies may share a ledger, as they
        share a store: each appends its own runs)."""
        with open(self.root / ".lock", "a") as f:
            fcntl.flock(f, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(f, fcntl.LOCK_UN)

    def import_into(self, store: Store) -> int:
        """Every ledger run the store lacks, written into it; returns how many."""
        with self.locked():
            entries = self.entries()
        return _load_missing(store, entries)

    @property
    def _here(self) -> str:
        """This ledger's folder with a separator, as JSON spells it: the prefix the runs' paths
        inside it lose (a provider's checkpoint is written ``providers/...``), so no line names the
        machine it was made on."""
        return json.dumps(str(self.root) + os.sep)[1:-1]

    def append(self, store: Store, keys: Iterable[tuple[str, int]]) -> None:
        """These finished runs, read back from the store, appended (in one write, then synced), and
        the compact export rewritten. Paths inside the ledger are written relative to it; lines an
        older version wrote with this folder's absolute path are rewritten so first."""
        with self.locked():
            here = self._here
            text = self.runs_path.read_text(encoding="utf-8") if self.runs_path.is_file() else ""
            if here in text:
                atomic_write(self.runs_path, text.replace(here, "").encode())
            have = {(e["case_id"], int(e["seed"])) for e in _parse(text)}
            lines = [json.dumps(_compact(store.dump_run(c, sd)), sort_keys=True).replace(here, "") for c, sd in keys
                     if (c, sd) not in have]
            if lines:
                fd = os.open(self.runs_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
                try:
                    os.write(fd, ("\n".join(lines) + "\n").encode())
                    os.fsync(fd)
                finally:
                    os.close(fd)
            self._write_csv(store)

    def write_csv(self, store: Store) -> None:
        """``runs.csv``: the ledger's runs in the export's columns (atomically)."""
        with self.locked():
            self._write_csv(store)

    def _write_csv(self, store: Store) -> None:
        # first the runs other processes appended since this store imported the ledger (a campaign's
        # steps share one ledger, each with its own store): the export holds every line of runs.jsonl
        entries = self.entries()  # read once: runs.jsonl grows with the campaign
        _load_missing(store, entries)
        mine = {(e["case_id"], int(e["seed"])) for e in entries}
        cols, rows = store.results()
        rows = [r for r in rows if (r[0], r[1]) in mine]
        tmp = self.csv_path.with_name(f"{self.csv_path.name}.tmp{os.getpid()}")
        with open(tmp, "w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            w.writerow(cols)
            w.writerows(rows)
        os.replace(tmp, self.csv_path)

    def adopt(self, zoo: Any, pcfg: Any, seeds: Iterable[int]) -> int:
        """Copy these seeds of provider ``pcfg`` from another zoo into the ledger's, where the ledger
        lacks them (the sidecar last, as the zoo writes); they are verified when loaded. Returns how
        many were copied."""
        from plasticity_backdoor.study.zoo import Zoo

        mine = Zoo(self.providers, create=True)
        n = 0
        for sd in seeds:
            if mine.has(pcfg, sd) or not zoo.has(pcfg, sd):
                continue
            (src_ckpt, src_side), (dst_ckpt, dst_side) = zoo.paths(pcfg, sd), mine.paths(pcfg, sd)
            os.makedirs(os.path.dirname(dst_ckpt), exist_ok=True)
            shutil.copyfile(src_ckpt, dst_ckpt)
            shutil.copyfile(src_side, dst_side)
            n += 1
        return n

    def sizes(self) -> dict[str, int]:
        """Bytes of each part: what a commit of the ledger adds."""
        part = lambda p: sum(f.stat().st_size for f in Path(p).rglob("*") if f.is_file()) if Path(p).exists() else 0
        return {"runs": part(self.runs_path) + part(self.csv_path), "providers": part(self.providers),
                "inflight": part(self.checkpoints)}


def _parse(text: str) -> list[dict[str, Any]]:
    """The run lines of a ``runs.jsonl`` text (a line cut off by a kill mid-write is skipped)."""
    out = []
    for line in text.splitlines():
        try:
            out.append(json.loads(line))
        except ValueError:
            continue
    return out


def _load_missing(store: Store, entries: list[dict[str, Any]]) -> int:
    """The entries ``store`` lacks, written into it; returns how many."""
    have = store.done()
    fresh = [e for e in entries if (e["case_id"], int(e["seed"])) not in have]
    for e in fresh:
        store.load_run(e)
    return len(fresh)


def _compact(run: dict[str, Any]) -> dict[str, Any]:
    """A run's rows without the figure-only artifacts (``FIGURE_ONLY``; artifact rows are
    (case_id, seed, name, value))."""
    return {**run, "artifacts": [r for r in run["artifacts"] if r[2] not in FIGURE_ONLY]}
