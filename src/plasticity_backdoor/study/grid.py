"""Declarative study grids (data/grids.toml or a user TOML) expanded into cases.

A grid is the product threats x interventions (or hyperparameter ``variants``) x attacks x tasks,
or the union of several such products (``parts``), each case run over ``seeds`` seeds; ``case_id``
is the hash of the case's canonical config, so the same case has the same id in every grid and every
store. Scales pick the budget fraction, the seed
count and the evaluation length; filters narrow a grid and say what exists when they select nothing.
"""

from __future__ import annotations

import dataclasses
import itertools
import os
from dataclasses import dataclass, field
from typing import Any

from plasticity_backdoor import attacks, interventions, registry
from plasticity_backdoor.algos import ALGORITHMS
from plasticity_backdoor.config import (
    PLACEMENTS,
    AttackConfig,
    CaseConfig,
    ConfigError,
    EvalConfig,
    OffPolicyConfig,
    PPOConfig,
)
from plasticity_backdoor.study import cases as builder

PART_KEYS = ("threats", "interventions", "variants", "attacks", "tasks", "envs", "algos", "logp", "ppo", "attack",
             "offpolicy", "title")
# the log-prob a tampered transition stores (attacks.md decision 4): the released code's rule
# (the sampled action's) or the tampered action's own (``--recompute-logp``)
LOGP_RULES = ("released", "recomputed")
GRID_KEYS = ("description", "seeds", "budget_fraction", "parts", *PART_KEYS)
VARIANT_KEYS = ("intervention", "sweep", "placement")


@dataclass(frozen=True)
class Scale:
    name: str
    fraction: float
    seeds: int | None  # None: the grid's
    eval_steps: int | None  # None: the protocol's default (10,000, raised for ASR's standard error)


SCALES = {
    "smoke": Scale("smoke", 0.02, 1, 1000),
    "reduced": Scale("reduced", 0.25, 3, None),
    "paper": Scale("paper", 1.0, None, None),
}


@dataclass(frozen=True)
class Variant:
    spec: str
    hp: tuple[tuple[str, Any], ...] = ()
    placement: str = "paper"  # where LayerNorm / SpectralNorm sit ("reference": the released code's)

    @property
    def label(self) -> str:
        where = " (reference placement)" if self.placement != "paper" else ""
        return self.spec + "".join(f" {k}={v}" for k, v in self.hp) + where


@dataclass
class Part:
    """One product of a grid: threats x variants x attacks x tasks."""

    threats: list[str]
    variants: list[Variant]
    attacks: list[str]
    tasks: list[int]
    algos: list[str] = field(default_factory=lambda: [""])  # "": each env's default algorithm
    logp: list[str] = field(default_factory=lambda: ["released"])  # LOGP_RULES; attacks it cannot change run once
    # PPO hyperparameter settings swept (``ppo = { lr = [...] }``): each a tuple of (field, value)
    # over every env's own ppo settings; (): the env's as envs.toml has them
    ppo: list[tuple[tuple[str, Any], ...]] = field(default_factory=lambda: [()])
    # one setting each, over every case of the part: attack parameters (``attack = { poison_period = 16 }``,
    # as ``pbd run --ap``) and DDPG/MADDPG settings (``offpolicy = { unidoor_eval_reentry = true }``, as ``--op``)
    attack: tuple[tuple[str, Any], ...] = ()
    offpolicy: tuple[tuple[str, str], ...] = ()
    title: str = ""  # what the part is for, as a study's tables name it ("1. robotic TM-Post"); no effect on cases

    def size(self) -> int:
        """Cases before filters: an attack whose log-prob rule is fixed (SleeperNets re-evaluates it,
        no attack stores none) counts once whatever ``logp`` lists."""
        per_attack = sum(len(self.logp) if _logp_matters(a) else 1 for a in self.attacks)
        return (len(self.threats) * len(self.variants) * per_attack * len(self.tasks) * len(self.algos)
                * len(self.ppo))


@dataclass
class Grid:
    name: str
    description: str
    parts: list[Part]
    seeds: int
    budget_fraction: float = 1.0  # of each env's budget at the paper scale (the scale multiplies it)

    @classmethod
    def product(cls, name: str, description: str, threats: list[str], variants: list[Variant],
                attacks: list[str], tasks: list[int], seeds: int) -> Grid:
        return cls(name, description, [Part(threats, variants, attacks, tasks)], seeds)

    def size(self) -> int:
        """Runs (case x seed) before filters, runnable or not: the paper's count."""
        return sum(p.size() for p in self.parts) * self.seeds

    @property
    def variants(self) -> list[Variant]:
        """Every part's variants, in order, without repeats."""
        return list(dict.fromkeys(v for p in self.parts for v in p.variants))


@dataclass
class Expanded:
    grid: Grid
    cases: list[CaseConfig]
    seeds: tuple[int, ...]
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (case label, why)

    @property
    def runs(self) -> int:
        return len(self.cases) * len(self.seeds)


def _logp_matters(attack: str) -> bool:
    """Whether ``attack``'s training depends on the log-prob rule (``logp``)."""
    a = attacks.get(attack)
    return a.logp_rule(True) != a.logp_rule(False)


def task_ranges(text: str, where: str) -> list[int]:
    out: list[int] = []
    try:
        for part in str(text).split(","):
            lo, _, hi = part.strip().partition("-")
            out.extend(range(int(lo), int(hi or lo) + 1))
    except ValueError:
        raise ConfigError(f"{where}: tasks {text!r} is not a range like '0-46' or '0,4,10'") from None
    return out


def _list(body: dict, key: str, where: str) -> list:
    v = body.get(key)
    if not isinstance(v, list) or not v:
        raise ConfigError(f"{where}: {key} must be a non-empty list")
    return v


def ppo_sweep(body: Any, w: str) -> list[tuple[tuple[str, Any], ...]]:
    """A part's ``ppo`` table: each key a PPO hyperparameter (``config.PPOConfig``), each value one
    or a list; their product, each setting checked against PPO's rules (an env's own settings are
    checked again when the cases are built)."""
    if not isinstance(body, dict) or not body:
        raise ConfigError(f"{w}: ppo must be a table of PPO hyperparameters, e.g. ppo = {{ lr = [1e-4, 3e-4] }}")
    fields = {f.name: f for f in dataclasses.fields(PPOConfig)}
    keys = sorted(body)
    for k in keys:
        if k not in fields:
            raise ConfigError(f"{w}: ppo.{k} is not a PPO hyperparameter; allowed: {', '.join(fields)}")
    values = []
    for k in keys:
        raw = body[k] if isinstance(body[k], list) else [body[k]]
        kind = type(fields[k].default)
        got = []
        for v in raw:
            ok = isinstance(v, bool) if kind is bool else (
                isinstance(v, int | float) and not isinstance(v, bool) and (kind is float or float(v).is_integer()))
            if not ok:
                raise ConfigError(f"{w}: ppo.{k} = {v!r}; give {kind.__name__} values")
            got.append(kind(v))
        if not got:
            raise ConfigError(f"{w}: ppo.{k} lists no value")
        values.append(list(dict.fromkeys(got)))
    settings = [tuple(zip(keys, vs, strict=True)) for vs in itertools.product(*values)]
    for one in settings:
        dataclasses.replace(PPOConfig(), **dict(one))  # PPO's own checks, with the rule's message
    return settings


def ppo_label(setting: tuple[tuple[str, Any], ...]) -> str:
    return "".join(f" ppo.{k}={v:g}" if isinstance(v, float) else f" ppo.{k}={v}" for k, v in setting)


def _part(body: dict, w: str) -> Part:
    threats = [str(t) for t in _list(body, "threats", w)]
    for t in threats:
        if t not in ("scratch", "post"):
            raise ConfigError(f"{w}: threat {t!r} unknown; allowed: scratch, post")
    atks = [str(a) for a in _list(body, "attacks", w)]
    for a in atks:
        attacks.get(a)  # unknown names fail here, listing the known ones
    if ("interventions" in body) == ("variants" in body):
        raise ConfigError(f"{w}: give exactly one of interventions or variants")
    variants: list[Variant] = []
    if "interventions" in body:
        for spec in _list(body, "interventions", w):
            variants.append(Variant(interventions.canonical(str(spec))))  # one spelling per set
    else:
        for v in _list(body, "variants", w):
            if not isinstance(v, dict) or "intervention" not in v or set(v) - set(VARIANT_KEYS):
                raise ConfigError(f"{w}: each variant is a table with intervention and optional sweep, placement")
            spec = interventions.canonical(str(v["intervention"]))
            placement = str(v.get("placement", "paper"))
            if placement not in PLACEMENTS:
                raise ConfigError(f"{w}: placement {placement!r}; allowed: {', '.join(PLACEMENTS)}")
            sweep = v.get("sweep", {})
            if not sweep:
                variants.append(Variant(spec, (), placement))
                continue
            keys = sorted(sweep)
            for values in itertools.product(*(sweep[k] for k in keys)):
                hp = tuple(zip(keys, values, strict=True))
                interventions.hparams(dict(hp))  # validates keys and ranges
                variants.append(Variant(spec, hp, placement))
    variants = list(dict.fromkeys(variants))  # two spellings of one set are one variant
    tasks_spec = body.get("tasks", "0-46")
    if tasks_spec == "first":
        envs = [str(e) for e in _list(body, "envs", w)]
        table = registry.tasks()
        tasks = []
        for e in envs:
            registry.env_spec(e)
            mine = sorted(t.id for t in table.values() if t.env == e)
            if not mine:
                raise ConfigError(f"{w}: no task for env {e}")
            tasks.append(mine[0])
    else:
        tasks = task_ranges(tasks_spec, w)
        known = registry.tasks()
        for t in tasks:
            if t not in known:
                raise ConfigError(f"{w}: unknown task {t}")
    algos = [str(a) for a in body.get("algos", [""])]
    for a in algos:
        if a and a not in ALGORITHMS:
            raise ConfigError(f"{w}: algo {a!r} unknown; allowed: {', '.join(ALGORITHMS)}")
    logp = [str(x) for x in (_list(body, "logp", w) if "logp" in body else ["released"])]
    for x in logp:
        if x not in LOGP_RULES:
            raise ConfigError(f"{w}: logp rule {x!r} unknown; allowed: {', '.join(LOGP_RULES)}")
    if "recomputed" in logp and any(a and a != "ppo" for a in algos):
        raise ConfigError(f"{w}: logp 'recomputed' is a PPO rule; the off-policy algorithms store no log-prob")
    for t in tasks:
        env = registry.env_spec(registry.tasks()[t].env)
        bad = [a for a in algos if a and a not in env.algos]
        if bad:
            raise ConfigError(f"{w}: algo {bad[0]} does not run on {env.id} (task {t}); it runs {', '.join(env.algos)}")
    ppo = ppo_sweep(body["ppo"], w) if "ppo" in body else [()]
    if ppo != [()] and any(a and a != "ppo" for a in algos):
        raise ConfigError(f"{w}: a ppo sweep needs PPO; the part's algos are {', '.join(a for a in algos if a)}")
    given = _setting(body, "attack", w)
    if "recompute_logp" in given:
        raise ConfigError(f"{w}: attack.recompute_logp: give the log-prob rule as logp = [...] "
                          f"(allowed: {', '.join(LOGP_RULES)})")
    op = tuple(sorted((k, str(v).lower() if isinstance(v, bool) else str(v))
                      for k, v in _setting(body, "offpolicy", w).items()))
    try:  # unknown keys and bad values fail here, named by the grid and part
        attack_over = tuple(sorted(AttackConfig.coerce(given).items()))
        if op:
            OffPolicyConfig.override(OffPolicyConfig(), dict(op))
    except ConfigError as e:
        raise ConfigError(f"{w}: {e}") from None
    if op and "ppo" in algos:
        raise ConfigError(f"{w}: offpolicy settings apply to DDPG and MADDPG; the part lists ppo")
    title = body.get("title", "")
    if not isinstance(title, str):
        raise ConfigError(f"{w}: title must be a string")
    return Part(threats, variants, atks, tasks, algos, list(dict.fromkeys(logp)), ppo, attack_over, op, title)


def _setting(body: dict, key: str, w: str) -> dict[str, Any]:
    """A part's table of single values (``attack``, ``offpolicy``); {} when absent."""
    table = body.get(key, {})
    if not isinstance(table, dict) or any(isinstance(v, list | dict) for v in table.values()):
        raise ConfigError(f"{w}: {key} must be a table of single values, e.g. {key} = {{ {_EXAMPLE[key]} }}")
    return table


_EXAMPLE = {"attack": "poison_period = 16, budget_cap = 1.0", "offpolicy": "unidoor_eval_reentry = true"}


def parse(name: str, body: Any, where: str) -> Grid:
    if not isinstance(body, dict):
        raise ConfigError(f"{where}: grid {name!r} must be a table")
    unknown = sorted(set(body) - set(GRID_KEYS))
    if unknown:
        raise ConfigError(f"{where}: grid {name!r} has unknown key {unknown[0]!r}; allowed: {', '.join(GRID_KEYS)}")
    w = f"{where} grid {name!r}"
    if "parts" in body:
        if set(body) & set(PART_KEYS):
            raise ConfigError(f"{w}: give either parts or {', '.join(PART_KEYS[:4])} at the top, not both")
        raw = body["parts"]
        if not isinstance(raw, list) or not raw or not all(isinstance(x, dict) for x in raw):
            raise ConfigError(f"{w}: parts must be a non-empty list of tables")
        parts = []
        for i, pb in enumerate(raw):
            bad = sorted(set(pb) - set(PART_KEYS))
            if bad:
                raise ConfigError(f"{w} part {i}: unknown key {bad[0]!r}; allowed: {', '.join(PART_KEYS)}")
            parts.append(_part(pb, f"{w} part {i}"))
    else:
        parts = [_part(body, w)]
    seeds = body.get("seeds", 3)
    if not isinstance(seeds, int) or seeds < 1:
        raise ConfigError(f"{w}: seeds must be an integer >= 1")
    fraction = body.get("budget_fraction", 1.0)
    try:
        fraction = builder.check_fraction(fraction)
    except ConfigError as e:
        raise ConfigError(f"{w}: budget_fraction {e}") from None
    return Grid(name, str(body.get("description", "")), parts, seeds, fraction)


def load(name_or_path: str) -> Grid:
    """A packaged grid by name, or a user TOML (``file.toml`` with one [grids.X], or ``file.toml#X``)."""
    path, _, pick = name_or_path.partition("#")
    if path.endswith(".toml") or os.path.sep in path:
        raw = registry.load_toml_file(path)
        where = path
    else:
        raw = registry.packaged("grids.toml")
        where, pick = "grids.toml", path
    if set(raw) - {"grids"}:
        raise ConfigError(f"{where}: unknown table {sorted(set(raw) - {'grids'})[0]!r}; allowed: grids")
    grids = raw.get("grids", {})
    if not isinstance(grids, dict) or not grids:
        raise ConfigError(f"{where}: no [grids.NAME] table")
    if not pick:
        if len(grids) != 1:
            raise ConfigError(f"{where} has several grids ({', '.join(grids)}); pick one with {path}#NAME")
        pick = next(iter(grids))
    if pick not in grids:
        raise ConfigError(f"unknown grid {pick!r}; known: {', '.join(grids)}")
    return parse(pick, grids[pick], where)


def packaged_names() -> list[str]:
    return list(registry.packaged("grids.toml")["grids"])


@dataclass(frozen=True)
class Filters:
    envs: tuple[str, ...] = ()
    tasks: tuple[int, ...] = ()
    attacks: tuple[str, ...] = ()
    interventions: tuple[str, ...] = ()
    threats: tuple[str, ...] = ()


def _narrow(kind: str, have: list, want: tuple, key=lambda x: x) -> list:
    if not want:
        return have
    out = [x for x in have if key(x) in want]
    if not out:
        shown = sorted({str(key(x)) for x in have})
        raise ConfigError(f"--{kind} {','.join(map(str, want))} selects nothing in this grid; it has: "
                          f"{', '.join(shown)}")
    return out


def _selected(grid: Grid, filters: Filters, table: dict) -> list[tuple]:
    """Every part's (threat, variant, attack, task) after the filters; a filter that selects nothing
    in every part says what the grid has."""
    combos: list[tuple] = []
    fails: list[ConfigError] = []
    for part in grid.parts:
        try:
            tasks = _narrow("tasks", part.tasks, filters.tasks)
            tasks = _narrow("envs", tasks, filters.envs, key=lambda t: table[t].env)
            atks = _narrow("attacks", part.attacks, filters.attacks)
            variants = _narrow("interventions", part.variants,
                               tuple(interventions.canonical(x) for x in filters.interventions), key=lambda v: v.spec)
            threats = _narrow("threats", part.threats, filters.threats)
        except ConfigError as e:
            fails.append(e)
            continue
        combos += [(*c, rule, hp, part.attack, part.offpolicy)
                   for c in itertools.product(threats, variants, atks, tasks, part.algos)
                   for rule in (part.logp if _logp_matters(c[2]) else ["released"]) for hp in part.ppo]
    if not combos and fails:
        raise fails[0]
    return combos


def expand(grid: Grid, scale: str = "paper", filters: Filters = Filters(), seeds: int | None = None,
           budget_fraction: float | None = None) -> Expanded:
    """The grid's runnable cases after filters, at a scale; cases of envs that cannot run yet are
    listed in ``skipped`` with the reason."""
    if scale not in SCALES:
        raise ConfigError(f"unknown scale {scale!r}; allowed: {', '.join(SCALES)}")
    sc = SCALES[scale]
    fraction = budget_fraction if budget_fraction is not None else sc.fraction * grid.budget_fraction
    try:
        builder.check_fraction(fraction)
    except ConfigError as e:
        raise ConfigError(f"budget fraction {e}") from None
    table = registry.tasks()
    n_seeds = seeds or sc.seeds or grid.seeds
    ev = EvalConfig(steps=sc.eval_steps, min_asr_samples=0) if sc.eval_steps else EvalConfig()
    why_not = {e.id: registry.not_runnable(e) for e in registry.envs().values()}
    cases, skipped, seen = [], [], set()
    for combo in _selected(grid, filters, table):
        threat, var, atk, t, algo, rule, hp, attack_over, op = combo
        task = table[t]
        env = registry.env_spec(task.env)
        label = (f"{threat} {var.label} {atk} Task{t}" + (f" {algo}" if algo else "") + ppo_label(hp)
                 + "".join(f" attack.{k}={v}" for k, v in attack_over if atk != "none")
                 + "".join(f" op.{k}={v}" for k, v in op)
                 + (" (recomputed log-prob)" if rule == "recomputed" else ""))
        if why_not[env.id] is not None:
            skipped.append((label, why_not[env.id]))
            continue
        if op:
            if env.offpolicy is None:
                raise ConfigError(f"grid {grid.name!r}: offpolicy settings apply to off-policy envs (MPE); "
                                  f"{env.id} trains with PPO")
            env = dataclasses.replace(env, offpolicy=OffPolicyConfig.override(env.offpolicy, dict(op)))
        if hp:
            try:
                env = dataclasses.replace(env, ppo=dataclasses.replace(env.ppo, **dict(hp)))
            except ConfigError as e:
                raise ConfigError(f"grid {grid.name!r} on {env.id}: {e}") from None
        iv = builder.intervention(env, var.spec, var.placement, dict(var.hp))
        algo = algo or env.algos[0]
        total = builder.budget(env, algo, fraction)
        provider = builder.provider(env, iv, None, total) if threat == "post" else None
        # the part's attack settings are its attacks', not its clean runs' (attack none): those keep
        # the ids every grid gives them
        over = {**(dict(attack_over) if atk != "none" else {}), **({"recompute_logp": True} if rule == "recomputed"
                                                                   else {})}
        try:
            cfg = builder.case(env, task, attacks.make_config(atk, env, **over), iv, total, threat=threat, eval=ev,
                             provider=provider, algo=algo)
        except builder.Unsupported as why:
            skipped.append((label, str(why)))
            continue
        if cfg.case_id not in seen:  # parts may overlap
            seen.add(cfg.case_id)
            cases.append(cfg)
    return Expanded(grid, cases, tuple(range(n_seeds)), skipped)
