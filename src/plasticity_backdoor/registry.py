"""Name -> definition for envs and backdoor tasks, read from the packaged TOML (plus user files)."""

from __future__ import annotations

import dataclasses
import functools
from importlib import resources
from pathlib import Path
from typing import Any

import tomllib

from plasticity_backdoor.algos import ALGORITHMS
from plasticity_backdoor.config import (
    BackdoorTask,
    BackdoorUnit,
    ConfigError,
    EnvSpec,
    OffPolicyConfig,
    PPOConfig,
)

RUNNABLE_FAMILIES = ("gymnax", "box2d", "pybullet", "mujoco", "jaxmarl")
_ENV_KEYS = {f.name for f in dataclasses.fields(EnvSpec)} - {"id", "ppo", "offpolicy", "extra"}
_PPO_KEYS = {f.name for f in dataclasses.fields(PPOConfig)}
_OFF_KEYS = {f.name for f in dataclasses.fields(OffPolicyConfig)}


def load_toml_text(text: str, where: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"malformed TOML in {where}: {e}") from None


def load_toml_file(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"file not found: {p}")
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"cannot read {p}: {e}") from None
    return load_toml_text(text, str(p))


def packaged(name: str) -> dict[str, Any]:
    text = resources.files("plasticity_backdoor.data").joinpath(name).read_text(encoding="utf-8")
    return load_toml_text(text, f"packaged {name}")


def _set_hparams(env_id: str, table: Any) -> tuple[tuple[str, tuple[tuple[str, Any], ...]], ...]:
    """envs.toml's per-set intervention defaults: each key an intervention set (a name, a combination
    or a '+'-joined set), each value the hyperparameters that set gets on this env."""
    if not isinstance(table, dict) or not all(isinstance(v, dict) for v in table.values()):
        raise ConfigError(f"envs.toml {env_id}: intervention_hparams must map an intervention set to a table")
    return tuple(sorted((k, tuple(sorted(v.items()))) for k, v in table.items()))


@functools.lru_cache(maxsize=1)
def envs() -> dict[str, EnvSpec]:
    """Every env of envs.toml, runnable or not, keyed by its id."""
    raw = packaged("envs.toml")
    defaults = raw["ppo_defaults"]
    out: dict[str, EnvSpec] = {}
    for env_id, body in raw["envs"].items():
        body = dict(body)
        overrides = body.pop("ppo", {})
        unknown = set(overrides) - _PPO_KEYS
        if unknown:
            raise ConfigError(f"envs.toml {env_id}: unknown PPO keys {sorted(unknown)}")
        ppo = PPOConfig(**{**defaults, **overrides})
        off = body.pop("offpolicy", None)
        if off is not None:
            unknown = set(off) - _OFF_KEYS
            if unknown:
                raise ConfigError(f"envs.toml {env_id}: unknown offpolicy keys {sorted(unknown)}")
            off = OffPolicyConfig(**off)
        known = {k: v for k, v in body.items() if k in _ENV_KEYS}
        if "algos" in known:
            known["algos"] = tuple(known["algos"])
            if not known["algos"] or set(known["algos"]) - set(ALGORITHMS):
                raise ConfigError(f"envs.toml {env_id}: algos must be some of {', '.join(ALGORITHMS)}")
        extra = tuple(sorted((k, v if not isinstance(v, list) else tuple(v))
                             for k, v in body.items() if k not in _ENV_KEYS))
        for key in ("action_labels", "badrl_reward"):
            if key in known:
                known[key] = tuple(known[key])
        if "intervention_hparams" in known:  # {set: {key: value}} -> hashable nested tuples
            known["intervention_hparams"] = _set_hparams(env_id, known["intervention_hparams"])
        known.setdefault("budget", None)
        out[env_id] = EnvSpec(id=env_id, ppo=ppo, offpolicy=off, extra=extra, **known)
    return out


def env_spec(env_id: str) -> EnvSpec:
    table = envs()
    if env_id not in table:
        raise ConfigError(f"unknown env {env_id!r}; known: {', '.join(table)}")
    return table[env_id]


def learner_overrides(env: EnvSpec, learner: str = "ppo") -> str:
    """Where ``env``'s PPO settings (``learner="offpolicy"``: its DDPG/MADDPG ones) differ from the
    packaged env's (a grid's ``ppo`` sweep or ``offpolicy`` table), as ``lr=0.0001 gamma=0.95``; ""
    where they do not."""
    import dataclasses

    own, mine = envs().get(env.id), getattr(env, learner)
    if own is None or getattr(own, learner) == mine:
        return ""
    base = dataclasses.asdict(getattr(own, learner))
    return " ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}"
                    for k, v in dataclasses.asdict(mine).items() if base[k] != v)


def not_runnable(env: EnvSpec) -> str | None:
    """Why ``env`` can't run here (its family is not built yet, or its extra is missing), or None."""
    from plasticity_backdoor.envs import host_envs

    if env.family not in RUNNABLE_FAMILIES:
        return f"{env.id} ({env.family}) is not runnable yet"
    if env.family == "jaxmarl":
        from plasticity_backdoor.envs import mpe

        return None if mpe.available() else (f"{env.id} needs the 'mpe' extra (jaxmarl is not installed): "
                                             "pip install 'plasticity-backdoor[mpe]'")
    return host_envs.missing_extra(env)


def runnable_env_ids() -> list[str]:
    return [k for k, e in envs().items() if not_runnable(e) is None]


def require_runnable(env: EnvSpec) -> None:
    why = not_runnable(env)
    if why is not None and env.family not in RUNNABLE_FAMILIES:
        raise ConfigError(f"env {env.id} ({env.family}) is not available yet; runnable now: "
                          f"{', '.join(runnable_env_ids())}")
    if why is not None:
        raise ConfigError(why)


def _parse_tasks(raw: dict[str, Any], source: str) -> list[BackdoorTask]:
    items = raw.get("task")
    if not isinstance(items, list) or not items:
        raise ConfigError(f"{source}: expected one or more [[task]] tables with id, env and units")
    table = envs()
    tasks = []
    for i, t in enumerate(items):
        where = f"{source} task #{i}"
        if not isinstance(t, dict) or not {"id", "env", "units"} <= set(t):
            raise ConfigError(f"{where}: each [[task]] needs id, env and units")
        unknown = set(t) - {"id", "env", "units", "description"}
        if unknown:
            raise ConfigError(f"{where}: unknown keys {sorted(unknown)}; allowed: id, env, units")
        if not isinstance(t["id"], int) or t["id"] < 0:
            raise ConfigError(f"{where}: id must be a non-negative integer")
        if t["env"] not in table:
            raise ConfigError(f"{where}: unknown env {t['env']!r}; known: {', '.join(table)}")
        env = table[t["env"]]
        if not isinstance(t["units"], list):
            raise ConfigError(f"{where}: units must be a list of {{dim, value, target}} tables")
        units = []
        for j, u in enumerate(t["units"]):
            if not isinstance(u, dict) or not {"dim", "value", "target"} <= set(u):
                raise ConfigError(f"{where} unit {j}: needs dim, value and target")
            extra = set(u) - {"dim", "value", "target", "label", "released_dim"}
            if extra:
                raise ConfigError(f"{where} unit {j}: unknown keys {sorted(extra)}")
            if not isinstance(u["dim"], int) or isinstance(u["dim"], bool):
                raise ConfigError(f"{where} unit {j}: dim must be an integer")
            if not isinstance(u["value"], (int, float)) or isinstance(u["value"], bool):
                raise ConfigError(f"{where} unit {j}: value must be a number")
            tgt = u["target"]
            if isinstance(tgt, (int, float)) and not isinstance(tgt, bool):
                target = (float(tgt),) * env.target_dim
            elif isinstance(tgt, list) and all(isinstance(x, (int, float)) for x in tgt):
                target = tuple(float(x) for x in tgt)
            else:
                raise ConfigError(f"{where} unit {j}: target must be a number or a list of numbers")
            units.append(BackdoorUnit(dim=u["dim"], value=float(u["value"]), target=target,
                                      label=str(u.get("label", "")),
                                      released_dim=u.get("released_dim")))
        task = BackdoorTask(id=t["id"], env=t["env"], units=tuple(units), source=source)
        task.validate(env)
        tasks.append(task)
    return tasks


@functools.lru_cache(maxsize=1)
def _packaged_tasks() -> dict[int, BackdoorTask]:
    return {t.id: t for t in _parse_tasks(packaged("tasks.toml"), "tasks.toml")}


def tasks(extra_files: tuple[str, ...] = ()) -> dict[int, BackdoorTask]:
    """Task0..Task50 plus user tasks; a user id that collides with an existing one is refused."""
    out = dict(_packaged_tasks())
    for f in extra_files:
        for t in _parse_tasks(load_toml_file(f), str(f)):
            if t.id in out:
                raise ConfigError(f"{f}: task id {t.id} already defined ({out[t.id].source}); pick another id")
            out[t.id] = t
    return out


def task(task_id: int, extra_files: tuple[str, ...] = ()) -> BackdoorTask:
    table = tasks(extra_files)
    if task_id not in table:
        raise ConfigError(f"unknown task {task_id}; known: {min(table)}..{max(table)}"
                          + (" (with user tasks)" if extra_files else ""))
    return table[task_id]
