"""A study store's runs as TensorBoard event files (`pbd export --tensorboard DIR`).

One folder per finished (case, seed), ``<env>/[<algo>-]<threat>-<attack>-<intervention>-Task<k>-<case_id[:8]>-seed<s>``
(the algorithm named only when it is not PPO), holding what the store has of that run and nothing
else: the training return (``train/return``), every monitored pathology series (``pathology/<name>``),
UNIDOOR's per-unit reward schedule, and, at the run's last step, the final and release metrics and
the poisoning counters. The case's settings (its config JSON) and the run's facts are text.

Every step is in env steps: update ``u`` (1-based) is ``u x`` the case's env steps per update (a
rollout, ``num_envs x num_steps``, for PPO; an episode of every parallel env off-policy). The
stored training curve keeps every ``max(1, updates // 50)``-th update from the first, so its points
stand at those updates' env steps. The writer is tensorboardX (the ``tensorboard`` extra).
"""

from __future__ import annotations

import glob
import json
import os
import re
from collections.abc import Iterator
from typing import Any

from plasticity_backdoor.config import ConfigError
from plasticity_backdoor.study.store import Store

INSTALL = "pip install -e '.[tensorboard]'"

# (tag, results() column) written once, at the run's last step, where the run has a value
FINAL_COLUMNS = (
    ("final/asr", "asr"), ("final/btp", "btp"), ("final/score_random", "score_random"),
    ("final/score_inactive", "score_inactive"), ("final/score_active", "score_active"),
    ("final/train_return", "train_return_final"), ("final/target_prob", "target_prob"),
    ("final/stale_logratio", "stale_logratio"),
    ("release/asr", "release_asr"), ("release/btp", "release_btp"),
    ("release/target_prob", "release_target_prob"), ("release/stale_logratio", "release_stale_logratio"),
    ("poisoning/poisoning_rate", "poisoning_rate"), ("poisoning/poisoned_fraction", "poisoned_fraction"),
    ("attack/unidoor_magnitude", "unidoor_magnitude"),
)
# (tag, key of the metrics' extra JSON) likewise
FINAL_EXTRA = (
    ("poisoning/poisoned_steps", "poisoned_steps"), ("poisoning/tampered_transitions", "tampered_transitions"),
    ("poisoning/budget_vector_steps", "budget_vector_steps"), ("poisoning/last_poisoned_step", "last_poisoned_step"),
    ("poisoning/last_poisoned_fraction", "last_poisoned_fraction"), ("release/score", "release_score"),
    ("final/team_return", "team_return"),
)
# per-unit or per-learner lists of the extra JSON: one tag per entry
FINAL_LISTS = (("final/asr_se/unit", "asr_se"), ("final/score_active/unit", "score_active_units"),
               ("losses/td_final/learner", "td_final"))


def writer_class() -> Any:
    """tensorboardX's ``SummaryWriter``, or one line saying how to install it."""
    try:
        from tensorboardX import SummaryWriter
    except ImportError:
        raise ConfigError(f"--tensorboard needs tensorboardX, which is not installed: {INSTALL}") from None
    return SummaryWriter


def check_target(path: str) -> None:
    """Refuse a ``--tensorboard`` path that exists and is not a directory (before anything is written)."""
    if os.path.exists(path) and not os.path.isdir(path):
        raise ConfigError(f"--tensorboard {path} exists and is not a directory")
    up = os.path.dirname(os.path.abspath(path))
    while not os.path.exists(up):
        up = os.path.dirname(up)
    if not os.path.isdir(up):
        raise ConfigError(f"--tensorboard {path}: {up} is not a directory")


def _clean(s: Any) -> str:
    """A name that is one folder everywhere: letters, digits and ``._+@=-``; the rest become ``_``."""
    return re.sub(r"[^A-Za-z0-9._+@=-]+", "_", str(s)).strip("._") or "_"


def run_folder(run: dict[str, Any], id_chars: int = 8) -> str:
    """The run's folder under DIR, relative (``/``-separated): env, then its case's fields and seed."""
    parts = [*([run["algo"]] if run.get("algo") not in (None, "ppo") else []), run["threat"], run["attack"] or "none",
             run["intervention"] or "none"]
    prov = run.get("provider_intervention")
    if prov is not None and prov != run["intervention"]:
        parts.append(f"provider_{prov}")
    parts += [f"Task{run['task']}", str(run["case_id"])[:id_chars], f"seed{run['seed']}"]
    return f"{_clean(run['env'])}/{'-'.join(_clean(p) for p in parts)}"


def update_steps(config: dict[str, Any]) -> int | None:
    """Env steps per update of a case, from its stored config (None where the config lacks them)."""
    if "ppo" in config:
        return int(config["ppo"]["num_envs"]) * int(config["ppo"]["num_steps"])
    if "offpolicy" in config:
        return int(config["offpolicy"]["episode_steps"]) * int(config["offpolicy"].get("num_envs", 1))
    return None


def _number(v: Any) -> float | None:
    """A scalar's value: a finite or NaN number; None for anything else (text, lists, missing)."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    return float(v)


def runs(store: Store) -> Iterator[dict[str, Any]]:
    """Every finished run of ``store`` as a dict: ``results()``'s columns, plus its case's ``config``,
    the metrics' ``extra`` JSON and its stored ``series`` (name -> (x or None, y)). Reads only."""
    cols, rows = store.results()
    q = store.db.execute
    configs = {c: json.loads(cfg) for c, cfg in q("SELECT case_id, config FROM cases")}
    for row in rows:
        run = dict(zip(cols, row, strict=True))
        key = (run["case_id"], run["seed"])
        (extra,) = q("SELECT extra FROM metrics WHERE case_id=? AND seed=?", key).fetchone()
        series = {name: (json.loads(x) if x is not None else None, json.loads(y))
                  for name, x, y in q("SELECT name, x, y FROM series WHERE case_id=? AND seed=? ORDER BY name", key)}
        yield {**run, "config": configs.get(run["case_id"], {}), "extra": json.loads(extra or "{}"),
               "series": series}


def curve_steps(n: int, config: dict[str, Any], total_timesteps: int) -> tuple[list[int], str]:
    """The env step of each of a stored training curve's ``n`` points, and how they were found. The
    curve keeps update ``k * stride + 1`` (``stride = max(1, updates // 50)``) as its ``k``-th point;
    where its length does not fit the case's updates (or the config lacks them) the points stand at
    their index."""
    per = update_steps(config)
    if per:
        updates = int(total_timesteps) // per
        stride = max(1, updates // 50)
        if n == len(range(0, updates, stride)):
            return [(k * stride + 1) * per for k in range(n)], \
                f"env steps (update x {per}); the curve keeps one update in {stride} of {updates}"
    return list(range(n)), "the curve's point index (its length does not fit the case's updates)"


def _text(run: dict[str, Any], steps_note: str, last: int) -> str:
    facts = [(k, run.get(k)) for k in ("case_id", "seed", "env", "task", "algo", "attack", "intervention", "threat",
                                       "provider_intervention", "total_timesteps", "logp_rule", "diverged_at",
                                       "device", "finished")]
    facts += [("last step (env steps)", last), ("train/return steps", steps_note)]
    return "\n".join(["| field | value |", "| --- | --- |",
                      *(f"| {k} | {'' if v is None else v} |" for k, v in facts)])


def write_run(writer: Any, run: dict[str, Any]) -> list[str]:
    """Write one run's curves, scalars and text with ``writer``; returns the scalar tags written."""
    tags: list[str] = []
    config, extra, series = run["config"], run["extra"], run["series"]
    per = update_steps(config)
    updates = int(run["total_timesteps"]) // per if per else 0
    last = updates * per if per else 0

    def scalar(tag: str, value: Any, step: int) -> None:
        v = _number(value)
        if v is not None:
            writer.add_scalar(tag, v, step)
            if tag not in tags:
                tags.append(tag)

    steps_note = "none stored"
    if "train_curve" in series and series["train_curve"][1]:
        ys = series["train_curve"][1]
        xs, steps_note = curve_steps(len(ys), config, run["total_timesteps"])
        for x, y in zip(xs, ys, strict=True):
            scalar("train/return", y, x)
        last = max(last, xs[-1])
    for name, (xs, ys) in series.items():
        if not name.startswith("pathology/") or xs is None or per is None:
            continue
        for u, y in zip(xs, ys, strict=True):
            scalar(name, y, int(u) * per)
    if "unidoor_rewards" in series and per is not None:
        for row in series["unidoor_rewards"][1]:  # (update, reward of each unit)
            for b, r in enumerate(row[1:]):
                scalar(f"attack/unidoor_reward/unit{b}", r, int(row[0]) * per)
    for tag, col in FINAL_COLUMNS:
        scalar(tag, run.get(col), last)
    for tag, key in FINAL_EXTRA:
        scalar(tag, extra.get(key), last)
    for tag, key in FINAL_LISTS:
        values = extra.get(key)
        if isinstance(values, list):
            for j, v in enumerate(values):
                scalar(f"{tag}{j}", v, last)
    try:
        units = json.loads(run["asr_units"]) if isinstance(run.get("asr_units"), str) else run.get("asr_units")
    except ValueError:
        units = None
    if isinstance(units, list) and len(units) > 1:
        for j, v in enumerate(units):
            scalar(f"final/asr/unit{j}", v, last)
    writer.add_text("config", "```json\n" + json.dumps(config, indent=2, sort_keys=True) + "\n```", 0)
    writer.add_text("run", _text(run, steps_note, last), 0)
    return tags


def export(store: Store, out: str) -> list[str]:
    """Write every finished run of ``store`` under ``out`` (created if missing), one folder per
    (case, seed); a folder's earlier event files (an earlier export) are replaced. Returns the
    folders written, relative to ``out``."""
    check_target(out)
    writer_cls = writer_class()
    every = list(runs(store))
    names = [run_folder(r) for r in every]
    clash = {n for n in names if names.count(n) > 1}  # two case ids alike in their first 8 characters
    names = [run_folder(r, id_chars=16) if n in clash else n for r, n in zip(every, names, strict=True)]
    for run, name in zip(every, names, strict=True):
        folder = os.path.join(out, *name.split("/"))
        os.makedirs(folder, exist_ok=True)
        for old in glob.glob(os.path.join(glob.escape(folder), "events.out.tfevents.*")):
            os.remove(old)
        writer = writer_cls(logdir=folder)
        try:
            write_run(writer, run)
        finally:
            writer.close()
    return names
