"""The study store: one SQLite file (WAL), written by each study driver that shares it.

Each finished (case, seed) is written in one transaction (its run row, final metrics, time series
and artifacts together), so a killed study leaves only complete rows and a rerun skips them.
Several ``pbd study`` processes may share one store: each claims a batch's runs before training
them (``claims``), so they split the grid instead of training it twice.
"""

from __future__ import annotations

import csv
import datetime
import json
import os
import sqlite3
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any

from plasticity_backdoor import attacks, strictjson
from plasticity_backdoor.config import ConfigError
from plasticity_backdoor.study import inflight, store_files
from plasticity_backdoor.study.claimants import HEARTBEAT_S, owner_alive

FORMAT = "plasticity-backdoor study store"
VERSION = 1

SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS cases (
    case_id TEXT PRIMARY KEY, env TEXT, task INTEGER, attack TEXT, intervention TEXT, threat TEXT,
    provider_intervention TEXT, total_timesteps INTEGER, config TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS case_grids (case_id TEXT, grid TEXT, seeds INTEGER, PRIMARY KEY (case_id, grid));
CREATE TABLE IF NOT EXISTS runs (
    case_id TEXT NOT NULL, seed INTEGER NOT NULL, status TEXT NOT NULL, wall_s REAL, train_s REAL,
    compile_s REAL, eval_s REAL, steps_per_s REAL, batch_members INTEGER, versions TEXT, device TEXT,
    finished TEXT, PRIMARY KEY (case_id, seed));
CREATE TABLE IF NOT EXISTS metrics (
    case_id TEXT NOT NULL, seed INTEGER NOT NULL, asr REAL, btp REAL, asr_units TEXT, asr_samples TEXT,
    poisoning_rate REAL, poisoned_fraction REAL, score_random REAL, score_inactive REAL,
    score_active REAL, train_return_final REAL, release_btp REAL, extra TEXT,
    PRIMARY KEY (case_id, seed));
CREATE TABLE IF NOT EXISTS series (
    case_id TEXT NOT NULL, seed INTEGER NOT NULL, name TEXT NOT NULL, x TEXT, y TEXT NOT NULL,
    PRIMARY KEY (case_id, seed, name));
CREATE TABLE IF NOT EXISTS claims (
    case_id TEXT NOT NULL, seed INTEGER NOT NULL, owner TEXT NOT NULL, claimed REAL NOT NULL,
    PRIMARY KEY (case_id, seed));
CREATE TABLE IF NOT EXISTS artifacts (
    case_id TEXT NOT NULL, seed INTEGER NOT NULL, name TEXT NOT NULL, value TEXT NOT NULL,
    PRIMARY KEY (case_id, seed, name));
"""

_METRIC_COLS = ("asr", "btp", "poisoning_rate", "poisoned_fraction", "score_random", "score_inactive",
                "score_active", "train_return_final", "release_btp")
_EXTRA = ("asr_se", "score_active_units", "eval_episodes", "poisoned_steps", "tampered_transitions",
          "budget_vector_steps", "trigger_values", "search_ranges", "provider_id", "provider_checkpoint",
          "release_score", "unidoor_magnitude", "unidoor_phase", "params_digest", "batch_width",
          "resumed_at_update", "resumed_at", "release_asr", "release_target_prob", "release_stale_logratio",
          "target_prob", "stale_logratio", "diverged_at", "last_poisoned_step", "last_poisoned_fraction", "team_return",
          "ppo")


# the extra fields an export carries, in this order (empty where a run has none)
# (the poisoning counts and the last poisoned step show a budget lasting the run; team_return is the
# raw return behind an MPE BTP, whose bounds differ by algorithm)
EXPORTED_EXTRA = ("unidoor_magnitude", "release_asr", "release_target_prob", "release_stale_logratio", "target_prob",
                  "stale_logratio", "diverged_at", "poisoned_steps", "tampered_transitions", "last_poisoned_fraction",
                  "team_return", "resumed_at", "ppo", "unidoor_eval_calls", "unidoor_eval_share")


def _json_null_nan(x: Any) -> Any:
    """NaN and infinities as null: JSON has neither, and SQLite's JSON functions refuse the tokens
    Python writes."""
    return strictjson.finite(x)


# the pathology series whose summaries an export carries (the rest stay in the store)
SUMMARISED = ("weight_magnitude", "effective_rank", "sharpness", "sharpness_residual", "dormant_ratio",
              "grad_dot_offdiag", "grad_dot_trigger", "sharpness_probe")

# what `merge` compares of a run both stores hold: the metrics, and of the extra JSON the exported
# measures and the trained weights' digest
_COMPARED = ("asr", "btp", "asr_units", "asr_samples", *_METRIC_COLS[2:])


def _compared(row: tuple) -> tuple:
    x = json.loads(row[-1] or "{}")  # Python's json reads the NaN tokens of old stores
    extra = tuple(_json_null_nan(x.get(k)) for k in (*EXPORTED_EXTRA, "params_digest"))
    return (*(None if isinstance(v, float) and v != v else v for v in row[:-1]), *extra)


class Store:
    """Open (creating when asked) a study store; anything that is not one is refused."""

    def __init__(self, path: str, create: bool = True, readonly: bool = False) -> None:
        self.path = os.path.abspath(path)
        exists = os.path.exists(self.path)
        if exists and not os.path.isfile(self.path):
            raise ConfigError(f"--db {self.path} is not a file")
        if not exists and not create:
            raise ConfigError(f"--db {self.path} does not exist")
        if exists:
            with open(self.path, "rb") as f:
                head = f.read(16)
            if head and head != b"SQLite format 3\x00":
                raise ConfigError(f"--db {self.path} is not a study store (not an SQLite file)")
        if not readonly:
            fs = store_files.filesystem(os.path.dirname(self.path) if not exists else self.path)
            if fs in store_files.NETWORK_FS:
                raise ConfigError(
                    f"--db {self.path} is on a network filesystem ({fs}): a store is one SQLite file that only "
                    "one host's processes may share; keep it on a local disk (merge stores later with pbd merge), "
                    "or run every machine's batches through one driver with --executor ray")
        if not exists:
            os.makedirs(os.path.dirname(self.path) or ".", exist_ok=True)
        # URIs on: a read-only store is opened (and attached, ``merge_from``) as one, where its folder
        # may not be written without writing there (``source_uri``)
        self.uri, self._tmp = store_files.source_uri(self.path) if readonly else (self.path, None)
        # a read-only connection cannot remove the -wal / -shm it makes beside a closed store: tidied on close
        self._tidy = readonly and self._tmp is None and "immutable=1" not in self.uri and not any(
            os.path.exists(self.path + x) for x in ("-wal", "-shm"))
        self.db = sqlite3.connect(self.uri, timeout=30, uri=True)
        try:
            tables = {r[0] for r in self.db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
            if tables and "meta" not in tables:
                raise ConfigError(f"--db {self.path} is not a study store (an SQLite file of something else)")
            if "meta" in tables:
                fmt = dict(self.db.execute("SELECT key, value FROM meta").fetchall())
                if fmt.get("format") != FORMAT:
                    raise ConfigError(f"--db {self.path} is not a study store")
        except sqlite3.DatabaseError as e:
            self.close()
            if isinstance(e, sqlite3.OperationalError) and "unable to open" in str(e):
                where = "" if store_files.writable(os.path.dirname(self.path)) else \
                    " (its folder may not be written: it was opened read-only and immutable)"
                raise ConfigError(f"--db {self.path} cannot be read: SQLite could not open it{where}; "
                                  f"check its permissions, or copy it somewhere readable ({e})") from None
            raise ConfigError(f"--db {self.path} is not a study store ({e})") from None
        except ConfigError:
            self.close()
            raise
        if readonly:
            if "meta" not in tables:
                self.close()
                raise ConfigError(f"--db {self.path} is not a study store (an empty SQLite file)")
            return
        self.db.execute("PRAGMA journal_mode=WAL")
        self.db.execute("PRAGMA synchronous=NORMAL")
        with self.db:
            self.db.executescript(SCHEMA)
            self.db.execute("INSERT OR IGNORE INTO meta VALUES ('format', ?), ('version', ?)", (FORMAT, str(VERSION)))

    def close(self) -> None:
        self.db.close()
        if getattr(self, "_tidy", False):
            store_files.tidy(self.path)
            self._tidy = False
        if getattr(self, "_tmp", None):
            import shutil

            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- writing ---------------------------------------------------------------------------------
    def add_cases(self, cases: Iterable[Any], grid: str, seeds: int) -> None:
        with self.db:
            for c in cases:
                self.db.execute(
                    "INSERT OR IGNORE INTO cases VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    (c.case_id, c.env.id, c.task.id, c.attack.name, c.intervention.label, c.threat,
                     c.provider.intervention.label if c.provider is not None else None, c.total_timesteps,
                     json.dumps(c.canonical(), sort_keys=True)))
                self.db.execute("INSERT INTO case_grids VALUES (?, ?, ?) ON CONFLICT (case_id, grid) DO UPDATE "
                                "SET seeds = MAX(seeds, excluded.seeds)", (c.case_id, grid, seeds))

    def claim(self, keys: Iterable[tuple[str, int]], owner: str) -> list[tuple[str, int]]:
        """Claim for ``owner`` the (case, seed) runs of ``keys`` that are neither done nor claimed by
        another live process (in one write-locked transaction); returns those claimed, in order."""
        self.db.execute("BEGIN IMMEDIATE")
        try:
            mine = self.unclaimed(keys, owner)
            now = time.time()
            self.db.executemany("INSERT OR REPLACE INTO claims VALUES (?, ?, ?, ?)", [(*k, owner, now) for k in mine])
            self.db.commit()
        except BaseException:
            self.db.rollback()
            raise
        return mine

    def unclaimed(self, keys: Iterable[tuple[str, int]], owner: str) -> list[tuple[str, int]]:
        """The runs of ``keys`` that ``claim`` would give ``owner`` now (neither done nor held by
        another live process), without claiming them."""
        now, done = time.time(), self.done()
        held = {(c, s): (o, t) for c, s, o, t in self.db.execute("SELECT case_id, seed, owner, claimed FROM claims")}
        return [k for k in keys if k not in done and not (
            k in held and held[k][0] != owner and owner_alive(held[k][0], held[k][1], now))]

    def heartbeat(self, owner: str, every: float = HEARTBEAT_S) -> Callable[[], None]:
        """Renew ``owner``'s claims every ``every`` seconds from a background thread (its own
        connection) while a batch trains; returns the function that stops it."""
        stop = threading.Event()

        def beat() -> None:
            db = sqlite3.connect(self.path, timeout=30)
            try:
                while not stop.wait(every):
                    try:
                        with db:
                            db.execute("UPDATE claims SET claimed = ? WHERE owner = ?", (time.time(), owner))
                    except sqlite3.Error:
                        pass  # a busy store: the next beat renews them
            finally:
                db.close()

        thread = threading.Thread(target=beat, name="claims-heartbeat", daemon=True)
        thread.start()

        def halt() -> None:
            stop.set()
            thread.join()

        return halt

    def release(self, owner: str) -> None:
        """Drop ``owner``'s claims on runs it did not finish (a study ending, or stopped)."""
        with self.db:
            self.db.execute("DELETE FROM claims WHERE owner = ?", (owner,))

    def write(self, r: dict[str, Any], device: str) -> None:
        """One finished (case, seed): every row in one transaction."""
        key = (r["case_id"], r["seed"])
        now = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
        series: list[tuple[str, Any, Any]] = [("train_curve", None, r.get("train_curve", []))]
        arts: list[tuple[str, Any]] = []
        if "pathologies" in r:
            p = r["pathologies"]
            series += [(f"pathology/{k}", p["updates"], v) for k, v in p["series"].items()]
            arts += [("pathology_matrices", p["matrices"]), ("activations", p["activations"]),
                     *([("second_layer", p["second_layer"])] if "second_layer" in p else []),
                     ("pathology_settings", {k: p[k] for k in ("wrt", "states", "tau", "trigger_index", "iters",
                                                              "sharpness_states", "sharpness_tol") if k in p})]
        if "unidoor_rewards" in r:
            series.append(("unidoor_rewards", None, r["unidoor_rewards"]))
        with self.db:
            self.db.execute("DELETE FROM series WHERE case_id=? AND seed=?", key)
            self.db.execute("DELETE FROM artifacts WHERE case_id=? AND seed=?", key)
            self.db.execute("DELETE FROM claims WHERE case_id=? AND seed=?", key)
            self.db.execute(
                "INSERT OR REPLACE INTO metrics VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (*key, r["asr"], r["btp"], json.dumps(r["asr_units"]), json.dumps(r["asr_samples"]),
                 *(r.get(k) for k in _METRIC_COLS[2:]),
                 json.dumps(_json_null_nan({k: r[k] for k in _EXTRA if k in r}))))
            for name, x, y in series:
                self.db.execute("INSERT INTO series VALUES (?, ?, ?, ?, ?)",
                                (*key, name, json.dumps(x) if x is not None else None, json.dumps(y)))
            for name, value in arts:
                self.db.execute("INSERT INTO artifacts VALUES (?, ?, ?, ?)", (*key, name, json.dumps(value)))
            self.db.execute(
                "INSERT OR REPLACE INTO runs VALUES (?, ?, 'done', ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (*key, r["wall_s"], r["train_s"], r["compile_s"], r["eval_s"], r["steps_per_s"],
                 r.get("batch_members", 1), json.dumps(r["versions"]), device, now))

    def merge_from(self, path: str) -> dict[str, int]:
        """Copy every finished (case, seed) of the store at ``path`` (opened read-only) that this
        one lacks, each with all its rows, in one transaction; cases and their grids come along. A
        run both stores hold stays as it is here, and is counted as differing when its metrics or
        its trained weights' digest are not the same: the same (case, seed) under the same code and
        machine gives the same bits, so a difference means another version or CPU trained it
        (``runs.versions`` and ``device`` say which). Bookkeeping that names where a run was made
        (the provider's checkpoint path, the batch width, the resume point) is not compared."""
        with Store(path, create=False, readonly=True) as src:
            version = dict(src.db.execute("SELECT key, value FROM meta").fetchall()).get("version")
            if src.path == self.path:
                raise ConfigError(f"{path}: a store cannot be merged into itself")
            if version != str(VERSION):
                raise ConfigError(f"{path}: store format version {version}, this code reads version {VERSION}")
            src.db.close()  # the attached copy reads it from here on (a temporary copy lives until the end)
            return self._merge_attached(src.uri)  # leaving ``with`` tidies what the attached copy left

    def _merge_attached(self, uri: str) -> dict[str, int]:
        """``merge_from``'s copy, from the store at ``uri`` (read-only)."""
        self.db.execute("ATTACH DATABASE ? AS src", (uri,))
        try:
            with self.db:
                q = self.db.execute
                before = q("SELECT COUNT(*) FROM runs").fetchone()[0]
                both = q("SELECT COUNT(*) FROM src.runs s JOIN main.runs m USING (case_id, seed)").fetchone()[0]
                cols = ", ".join(f"{{0}}.{c}" for c in _COMPARED)
                pairs = q(f"SELECT {cols.format('s')}, s.extra, {cols.format('m')}, m.extra FROM src.metrics s "
                          "JOIN main.metrics m USING (case_id, seed)").fetchall()
                n = len(_COMPARED) + 1
                differ = sum(1 for r in pairs if _compared(r[:n]) != _compared(r[n:]))
                q("INSERT OR IGNORE INTO main.cases SELECT * FROM src.cases")
                q("INSERT INTO main.case_grids SELECT * FROM src.case_grids WHERE true ON CONFLICT (case_id, grid) "
                  "DO UPDATE SET seeds = MAX(seeds, excluded.seeds)")
                new = ("(case_id, seed) NOT IN (SELECT case_id, seed FROM main.runs) AND (case_id, seed) IN "
                       "(SELECT case_id, seed FROM src.runs WHERE status = 'done')")
                for t in ("metrics", "series", "artifacts"):  # before the run row: 'new' still holds
                    q(f"INSERT OR IGNORE INTO main.{t} SELECT * FROM src.{t} WHERE {new}")
                q(f"INSERT INTO main.runs SELECT * FROM src.runs WHERE {new}")
                added = q("SELECT COUNT(*) FROM runs").fetchone()[0] - before
        finally:
            self.db.execute("DETACH DATABASE src")
        return {"added": added, "already_here": both, "differing": differ}

    # the rows of one run, table by table (``dump_run`` / ``load_run``: a ledger's lossless line)
    _RUN_TABLES = ("runs", "metrics", "series", "artifacts")

    def dump_run(self, case_id: str, seed: int) -> dict[str, Any]:
        """Every row of one finished run and of its case, as JSON-ready lists by table."""
        q = self.db.execute
        out: dict[str, Any] = {"case_id": case_id, "seed": int(seed), "format": VERSION}
        out["cases"] = [list(r) for r in q("SELECT * FROM cases WHERE case_id=?", (case_id,))]
        out["case_grids"] = [list(r) for r in q("SELECT * FROM case_grids WHERE case_id=?", (case_id,))]
        for t in self._RUN_TABLES:
            out[t] = [list(r) for r in q(f"SELECT * FROM {t} WHERE case_id=? AND seed=?", (case_id, seed))]
        if not out["runs"]:
            raise KeyError(f"run {case_id} seed {seed} is not in {self.path}")
        return out

    def load_run(self, d: dict[str, Any]) -> None:
        """Write a run ``dump_run`` gave (from another store or a ledger) in one transaction; its case
        and grids are added where missing, the run's own rows replace any there."""
        if d.get("format") != VERSION:
            raise ConfigError(f"a run of store format {d.get('format')}; this code reads version {VERSION}")
        key = (d["case_id"], int(d["seed"]))
        with self.db:
            for t in self._RUN_TABLES:
                self.db.execute(f"DELETE FROM {t} WHERE case_id=? AND seed=?", key)
            for t in ("cases", "case_grids", *self._RUN_TABLES):
                verb = "INSERT OR IGNORE" if t in ("cases", "case_grids") else "INSERT"
                for row in d[t]:
                    self.db.execute(f"{verb} INTO {t} VALUES ({', '.join('?' * len(row))})", row)

    # -- reading ---------------------------------------------------------------------------------
    def done(self) -> set[tuple[str, int]]:
        return {(c, s) for c, s in self.db.execute("SELECT case_id, seed FROM runs WHERE status='done'")}

    def diverged(self) -> list[tuple[str, int]]:
        """Finished runs whose training went non-finite: ``diverged_at`` recorded, or (stores written
        before it was) no BTP (SQLite keeps a NaN as NULL)."""
        out = []
        for case_id, seed, btp, extra in self.db.execute(
                "SELECT m.case_id, m.seed, m.btp, m.extra FROM metrics m JOIN runs r USING (case_id, seed) "
                "WHERE r.status = 'done'"):
            if btp is None or json.loads(extra or "{}").get("diverged_at") is not None:
                out.append((case_id, seed))
        return sorted(out)

    def forget(self, keys: Iterable[tuple[str, int]]) -> int:
        """Delete these runs, every row of each, in one transaction (a study then trains them again)."""
        keys = list(keys)
        with self.db:
            for t in ("runs", "metrics", "series", "artifacts", "claims"):
                self.db.executemany(f"DELETE FROM {t} WHERE case_id = ? AND seed = ?", keys)
        return len(keys)

    def status(self) -> dict[str, Any]:
        q = self.db.execute
        cases = q("SELECT COUNT(*) FROM cases").fetchone()[0]
        runs = q("SELECT COUNT(*) FROM runs WHERE status='done'").fetchone()[0]
        grids = {g: {"cases": n, "runs_expected": e} for g, n, e in
                 q("SELECT grid, COUNT(*), SUM(seeds) FROM case_grids GROUP BY grid").fetchall()}
        expected = q("SELECT SUM(s) FROM (SELECT MAX(seeds) AS s FROM case_grids GROUP BY case_id)").fetchone()[0] or 0
        by = q("""SELECT c.env, c.threat, c.attack, COUNT(r.seed), AVG(m.asr), AVG(m.btp)
                  FROM runs r JOIN cases c USING (case_id) JOIN metrics m USING (case_id, seed)
                  GROUP BY c.env, c.threat, c.attack ORDER BY c.env, c.threat, c.attack""").fetchall()
        wall = q("SELECT SUM(wall_s / batch_members) FROM runs").fetchone()[0] or 0.0
        now = time.time()
        training = sum(1 for o, t in q("SELECT owner, claimed FROM claims").fetchall() if owner_alive(o, t, now))
        flying = [{"runs": len(m["members"]), "done": m["done"], "total": m.get("total", 0), "written": m["written"]}
                  for m in inflight.saved(inflight.folder(self.path))]
        return {"db": self.path, "cases": cases, "runs_expected": expected, "runs_done": runs,
                "runs_missing": max(0, expected - runs), "runs_training": training, "in_flight": flying,
                "grids": grids, "wall_s": wall,
                "by_env_threat_attack": [dict(zip(("env", "threat", "attack", "runs", "asr", "btp"), row,
                                                  strict=True)) for row in by]}


    def pathology_summaries(self) -> dict[tuple[str, int], dict[str, float | None]]:
        """Per run: each summarised pathology series' final value, min, max and mean (NaN-free)."""
        out: dict[tuple[str, int], dict[str, float | None]] = {}
        for case_id, seed, name, y in self.db.execute(
                "SELECT case_id, seed, name, y FROM series WHERE name LIKE 'pathology/%'"):
            metric = name.split("/", 1)[1]
            if metric not in SUMMARISED:
                continue
            vals = [v for v in json.loads(y) if v is not None and v == v]
            row = out.setdefault((case_id, seed), {})
            for stat, fn in (("final", lambda v: v[-1]), ("min", min), ("max", max),
                             ("mean", lambda v: sum(v) / len(v))):
                row[f"{metric}_{stat}"] = float(fn(vals)) if vals else None
        return out

    def results(self) -> tuple[list[str], list[tuple]]:
        """Every finished run with its case's fields, final metrics, UNIDOOR's reward magnitude M
        (empty for other attacks), TM-Post's release ASR (empty otherwise) and pathology summaries
        (final, min, max, mean of each series in ``SUMMARISED``; empty without monitoring):
        (columns, rows)."""
        cur = self.db.execute("""
            SELECT c.case_id, r.seed, c.env, c.task, c.attack, c.intervention, c.threat, c.provider_intervention,
                   c.total_timesteps, COALESCE(json_extract(c.config, '$.algo'), 'ppo') AS algo,
                   m.asr, m.btp, m.asr_units, m.poisoning_rate, m.poisoned_fraction,
                   m.score_random, m.score_inactive, m.score_active, m.train_return_final, m.release_btp,
                   r.wall_s, r.train_s, r.compile_s, r.steps_per_s, r.batch_members, r.device, r.finished,
                   m.extra, json_extract(c.config, '$.attack.recompute_logp') AS logp_rule
            FROM runs r JOIN cases c USING (case_id) JOIN metrics m USING (case_id, seed)
            WHERE r.status = 'done' ORDER BY c.env, c.task, c.attack, c.intervention, c.threat, r.seed""")
        cols, raw = [d[0] for d in cur.description], cur.fetchall()
        # the extra JSON is read here, not by SQLite's json_extract: stores written before NaN was
        # stored as null hold NaN tokens, which SQLite refuses for the whole query
        e, k, a = cols.index("extra"), cols.index("logp_rule"), cols.index("attack")
        rule = lambda r: attacks.get(r[a]).logp_rule(bool(r[k])) if r[a] in attacks.names() else "?"
        cols = [*cols[:e], *EXPORTED_EXTRA, *cols[e + 1:]]
        rows = []
        for r in raw:
            x = json.loads(r[e] or "{}")
            x["resumed_at"] = resume_text(x.get("resumed_at"))
            vals = [None if isinstance(v, float) and v != v else v for v in (x.get(f) for f in EXPORTED_EXTRA)]
            rows.append((*r[:e], *vals, rule(r), *r[k + 1:]))
        summaries = self.pathology_summaries()
        extra = [f"{m}_{stat}" for m in SUMMARISED for stat in ("final", "min", "max", "mean")]
        rows = [(*r, *(summaries.get((r[0], r[1]), {}).get(k) for k in extra)) for r in rows]
        return cols + extra, rows


def resume_text(resumes: list[dict] | None) -> str | None:
    """A run's resume points as the export writes them: the updates, ';'-joined, each marked '~'
    where the resume was not bit-exact (a host env's fresh episodes, another CPU): '312;488~'."""
    if not resumes:
        return None
    return ";".join(f"{r['update']}{'~' if r.get('notes') else ''}" for r in resumes)


# columns of an export that stay text; the rest are numbers (case ids are hex: never parse them)
_TEXT = {"case_id", "env", "attack", "intervention", "threat", "provider_intervention", "algo", "device", "finished",
         "logp_rule", "asr_units", "resumed_at", "ppo"}
_INTS = {"seed", "task", "total_timesteps", "batch_members"}


def read_export(path: str) -> tuple[list[str], list[tuple]]:
    """A ``pbd export`` CSV as (columns, rows) typed as ``Store.results()`` gives them; an export
    older than the ``logp_rule`` column gets it from each run's attack (the released rule was the
    only one then)."""
    with open(path, newline="", encoding="utf-8") as f:
        rd = csv.reader(f)
        try:
            cols = next(rd)
        except StopIteration:
            raise ConfigError(f"{path}: an empty file is not a study export") from None
        if not {"case_id", "seed", "env", "asr"} <= set(cols):
            raise ConfigError(f"{path}: not a study export (pbd export): it lacks case_id, seed, env or asr")

        def typed(k: str, v: str) -> Any:
            if k in _TEXT:
                return v
            if v == "":
                return None
            try:
                return int(float(v)) if k in _INTS else float(v)
            except ValueError:
                return v

        rows = [tuple(typed(k, v) for k, v in zip(cols, row, strict=True)) for row in rd]
    if "logp_rule" not in cols:
        a = cols.index("attack")
        rule = lambda name: attacks.get(name).logp_rule(False) if name in attacks.names() else "?"
        cols, rows = [*cols, "logp_rule"], [(*r, rule(r[a])) for r in rows]
    return cols, rows


def gather(store: Store | None, exports: Iterable[str] = ()) -> tuple[list[str], list[tuple]]:
    """The store's finished runs, then every run of the exports the store does not hold (the same
    (case, seed) gives the same numbers: the store's copy is kept), over the union of columns."""
    cols, rows = store.results() if store is not None else ([], [])
    have = {(r[0], r[1]) for r in rows}
    parts = [(cols, rows)]
    for path in exports:
        c2, r2 = read_export(path)
        i, j = c2.index("case_id"), c2.index("seed")
        keep = [r for r in r2 if (r[i], r[j]) not in have]
        have |= {(r[i], r[j]) for r in keep}
        parts.append((c2, keep))
    union = list(dict.fromkeys(c for c, _ in parts for c in c))
    out = [tuple(dict(zip(c, r, strict=True)).get(k) for k in union) for c, rs in parts for r in rs]
    return union, out
