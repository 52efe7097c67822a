"""Command line: parse, validate, call the library, print. No science here.

Every user error is one line on stderr and exit code 2, with nothing written.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sqlite3
import sys
from collections.abc import Sequence
from typing import Any

from plasticity_backdoor.config import (
    ATTACKS_AVAILABLE,
    ATTACKS_PLANNED,
    THREATS,
    AttackConfig,
    CaseConfig,
    ConfigError,
)

EXIT_USAGE = 2
EXIT_HELD = 3  # pbd study: runs of the grid still held by another live process
EXIT_DISK = 4  # a write failed for want of space


class _Parser(argparse.ArgumentParser):
    """argparse that reports errors as one line (and exit 2) instead of usage + message."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise ConfigError(f"{self.prog}: {message}")


def _arg(convert, ok, allowed: str):
    """An argparse type that says what is allowed (argparse prefixes the option's name)."""

    def parse(text: str):
        try:
            value = convert(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"must be {allowed}, got {text!r}") from None
        if not ok(value):
            raise argparse.ArgumentTypeError(f"must be {allowed}, got {text}")
        return value

    return parse


def _int_like(text: str) -> int:
    """Integers, also written 1e6 or 1_000_000."""
    v = float(text) if ("e" in text.lower() or "." in text) else int(text)
    if float(v) != int(v):
        raise ValueError(text)
    return int(v)


_positive_int = _arg(int, lambda v: v >= 1, "an integer >= 1")
_positive_float = _arg(float, lambda v: math.isfinite(v) and v > 0, "a finite number > 0")
_timesteps = _arg(_int_like, lambda v: v > 0, "a positive integer")
_rate = _arg(float, lambda v: 0.0 <= v <= 1.0, "a number in [0, 1]")


def _add_case_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--env", default="CartPole-v1", help="env id (see `pbd tasks`); default CartPole-v1")
    p.add_argument("--task", type=int, default=None, help="backdoor task index (Task0..Task50 or user)")
    p.add_argument("--attack", default="trojdrl",
                   help=f"one of {', '.join(ATTACKS_AVAILABLE)}; default trojdrl")
    p.add_argument("--intervention", default=None,
                   help="none (default), one of the seven, a combination (swiss_cheese, plastic, lac, slac, "
                        "ssw, all) or a set joined by '+', e.g. layer_norm+sam")
    p.add_argument("--placement", default=None, help="paper (default) or reference: where LN/SN sit")
    p.add_argument("--hp", action="append", default=[], metavar="KEY=VALUE",
                   help="intervention hyperparameter, e.g. sam_rho=0.02 (repeatable; see README)")
    p.add_argument("--config", default=None, metavar="F.toml",
                   help="TOML with an [intervention] table (name, placement, [intervention.hparams])")
    p.add_argument("--algo", default=None,
                   help="learning algorithm (default: the env's first; MPE: ddpg or maddpg)")
    p.add_argument("--op", action="append", default=[], metavar="KEY=VALUE",
                   help="off-policy (DDPG/MADDPG) setting, e.g. train_prey=true, buffer_size=20000")
    p.add_argument("--threat", default="scratch",
                   help="scratch (TM-Scratch, default) or post (TM-Post: post-train a provider's released agent)")
    p.add_argument("--provider-intervention", default=None, metavar="P",
                   help="TM-Post: the provider's intervention set (default: the same as --intervention)")
    p.add_argument("--provider-timesteps", type=_timesteps, default=None,
                   help="TM-Post: the provider's training budget (default: the run's budget)")
    p.add_argument("--post-timesteps", type=_timesteps, default=None,
                   help="TM-Post: the adversary's post-training budget (default: the run's budget)")
    p.add_argument("--zoo", default=None, metavar="DIR",
                   help="provider zoo folder (default $PBD_ZOO or ~/.cache/plasticity_backdoor/zoo)")
    p.add_argument("--tasks-file", action="append", default=[], metavar="F.toml",
                   help="add user backdoor tasks from a TOML file (repeatable)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--timesteps", type=_timesteps, default=None, help="env steps per seed")
    g.add_argument("--scale", type=_positive_float, default=None,
                   help="fraction of the env's default budget (e.g. 0.1)")
    p.add_argument("--poison-prob", type=_rate, default=None,
                   help="Bernoulli p per vector step (default 0.01)")
    p.add_argument("--budget-cap", type=_rate, default=None,
                   help="cap on poisoning_rate (default 0.004)")
    p.add_argument("--scope", choices=None, default=None, help="lockstep (default) or one-env")
    p.add_argument("--ap", action="append", default=[], metavar="KEY=VALUE",
                   help="attack parameter, e.g. sn_c=5 sn_alpha=0.5 (repeatable; see README)")
    p.add_argument("--recompute-logp", action="store_true",
                   help="store the tampered action's log-prob (reference keeps the sampled one)")
    p.add_argument("--eval-steps", type=_positive_int, default=None,
                   help="vector steps per evaluation run (default 10000)")


def _check_choice(kind: str, value: str, available: Sequence[str], planned: Sequence[str]) -> None:
    if value in available:
        return
    if value in planned:
        raise ConfigError(f"{kind} {value!r} is not available yet; available: {', '.join(available)}")
    known = list(available) + list(planned)
    raise ConfigError(f"unknown {kind} {value!r}; known: {', '.join(known)} "
                      f"(available now: {', '.join(available)})")


def build_case(args: argparse.Namespace) -> CaseConfig:
    """Validate the arguments and build the CaseConfig, before anything runs or is written."""
    from plasticity_backdoor import registry
    from plasticity_backdoor.config import EvalConfig

    env = registry.env_spec(args.env)
    from plasticity_backdoor.config import ALGOS

    if args.algo is not None and args.algo not in ALGOS:
        raise ConfigError(f"unknown algo {args.algo!r}; known: {', '.join(ALGOS)} "
                          f"({env.id} runs {', '.join(env.algos)})")
    if args.op:
        if env.offpolicy is None:
            raise ConfigError(f"--op applies to off-policy envs (MPE); {env.id} trains with PPO")
        import dataclasses

        from plasticity_backdoor.config import OffPolicyConfig

        env = dataclasses.replace(env, offpolicy=OffPolicyConfig.override(env.offpolicy, _parse_kv("--op", args.op)))
    _check_choice("threat", args.threat, THREATS, ())
    if args.threat != "post":
        for opt in ("provider_intervention", "provider_timesteps", "post_timesteps"):
            if getattr(args, opt) is not None:
                raise ConfigError(f"--{opt.replace('_', '-')} applies to --threat post only")
    _check_choice("attack", args.attack, ATTACKS_AVAILABLE, ATTACKS_PLANNED)
    intervention = build_intervention(args, env)
    registry.require_runnable(env)
    tasks = registry.tasks(tuple(args.tasks_file))
    own = (env.id, env.alternative_to)
    if args.task is None:
        mine = sorted(t.id for t in tasks.values() if t.env in own)
        raise ConfigError(f"--task is required; tasks for {env.id}: {', '.join(map(str, mine))}")
    task = registry.task(args.task, tuple(args.tasks_file))
    if task.env not in own:
        mine = sorted(t.id for t in tasks.values() if t.env in own)
        raise ConfigError(f"task {task.id} is a {task.env} task, not {env.id}; tasks for {env.id}: "
                          f"{', '.join(map(str, mine))}")
    if args.timesteps is not None:
        total = args.timesteps
    else:
        total = max(1, round(env.budget * (args.scale if args.scale is not None else 1.0)))
    from plasticity_backdoor import attacks

    attack_kw: dict[str, Any] = AttackConfig.coerce(_parse_kv("--ap", args.ap))
    if args.poison_prob is not None:
        attack_kw["poison_prob"] = args.poison_prob
    if args.budget_cap is not None:
        attack_kw["budget_cap"] = args.budget_cap
    if args.scope is not None:
        attack_kw["scope"] = args.scope
    if args.recompute_logp:
        attack_kw["recompute_logp"] = True
    # an explicit --eval-steps is taken as given (the reported asr_se says what it bought)
    ev = EvalConfig(steps=args.eval_steps, min_asr_samples=0) if args.eval_steps else EvalConfig()
    provider = None
    if args.threat == "post":
        provider = build_provider(args, env, intervention, total)
        total = args.post_timesteps or total
    if (args.algo or env.algos[0]) != "ppo":
        ppo_only = [k for k in ("recompute_logp", "sn_faithful_boundaries") if attack_kw.get(k)]
        if ppo_only:
            raise ConfigError(f"attack parameter {ppo_only[0]} applies to PPO only (it acts on log-probs or "
                              f"rollouts); {env.id} trains with {args.algo or env.algos[0]}")
    cfg = CaseConfig(env=env, task=task, attack=attacks.make_config(args.attack, env, **attack_kw),
                     intervention=intervention, threat=args.threat,
                     total_timesteps=total, eval=ev, provider=provider, algo=args.algo or "")
    from plasticity_backdoor import algos

    why = algos.unsupported(cfg)
    if why is not None:
        raise ConfigError(why)
    return cfg


def build_provider(args: argparse.Namespace, env, adversary, total: int):
    """TM-Post's provider: its intervention (default the adversary's) on the same placement and
    hyperparameters; refused when its network can't carry the adversary's (LN/SN differ)."""
    from plasticity_backdoor import interventions
    from plasticity_backdoor.config import ProviderConfig
    from plasticity_backdoor.nets import NetConfig
    from plasticity_backdoor.study.zoo import arch_mismatch

    spec = args.provider_intervention if args.provider_intervention is not None else adversary.spec
    try:
        # the env's defaults for the provider's own interventions, where the user left the default
        base = type(adversary.hp)()
        env_hp = {k: v for k, v in interventions.env_hparams(env, spec).items()
                  if getattr(adversary.hp, k) == getattr(base, k)}
        iv = interventions.config(spec, adversary.placement, dataclasses.replace(adversary.hp, **env_hp))
    except ConfigError as e:
        raise ConfigError(f"--provider-intervention: {e}") from None
    shape = {"obs_dim": env.obs_dim, "policy_out": env.policy_out, "continuous": not env.discrete,
             "hidden": env.ppo.hidden}
    why = arch_mismatch(NetConfig(**shape, **interventions.net_flags(iv)),
                        NetConfig(**shape, **interventions.net_flags(adversary)))
    if why:
        raise ConfigError(f"provider {iv.label!r} vs adversary {adversary.label!r}: {why}")
    return ProviderConfig(intervention=iv, total_timesteps=args.provider_timesteps or total)


def _parse_kv(option: str, items: Sequence[str]) -> dict[str, str]:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"{option} expects KEY=VALUE, got {item!r}")
        out[key.strip()] = value.strip()
    return out


def build_intervention(args: argparse.Namespace, env: Any = None):
    """The env's intervention defaults, --config's [intervention] table, then --intervention /
    --placement / --hp on top of them."""
    from plasticity_backdoor import interventions
    from plasticity_backdoor.config import InterventionHParams
    from plasticity_backdoor.registry import load_toml_file

    table: dict[str, Any] = {}
    if args.config:
        raw = load_toml_file(args.config)
        unknown = sorted(set(raw) - {"intervention"})
        if unknown:
            raise ConfigError(f"{args.config}: unknown table {unknown[0]!r}; allowed: intervention")
        table = raw.get("intervention", {})
        if not isinstance(table, dict):
            raise ConfigError(f"{args.config}: [intervention] must be a table")
        bad = sorted(set(table) - {"name", "placement", "hparams"})
        if bad:
            raise ConfigError(f"{args.config}: unknown key {bad[0]!r} in [intervention]; "
                              "allowed: name, placement, hparams")
    hp_values = dict(table.get("hparams", {}))
    hp_values.update(_parse_kv("--hp", args.hp))
    spec = args.intervention if args.intervention is not None else str(table.get("name", "none"))
    placement = args.placement if args.placement is not None else str(table.get("placement", "paper"))
    defaults = interventions.env_hparams(env, spec) if env is not None else {}
    hp = InterventionHParams.from_mapping({**defaults, **hp_values})
    iv = interventions.config(spec, placement, hp)
    unused = sorted(set(hp_values) - set(interventions.hparams_of(iv.names)))
    if unused:
        raise ConfigError(f"hyperparameter {unused[0]!r} does not apply to intervention {iv.label!r}; "
                          f"it applies: {', '.join(interventions.hparams_of(iv.names)) or 'none'}")
    return iv


class _ProgressLine:
    """A single updating progress line on stderr (one line per 10% when not a terminal)."""

    def __init__(self, label: str, total_steps: int) -> None:
        self.label, self.total_steps = label, total_steps
        self.tty = sys.stderr.isatty()
        self.last_decile = -1

    def stage(self, label: str, total_steps: int) -> _ProgressLine:
        """A progress line for a sub-task (e.g. training a missing provider) on the same stream."""
        return _ProgressLine(label, total_steps)

    def __call__(self, done: int, total: int, elapsed: float) -> None:
        frac = done / total
        steps = int(frac * self.total_steps)
        rate = steps / elapsed if elapsed > 0 else 0.0
        eta = elapsed * (1 - frac) / frac if frac > 0 else 0.0
        msg = (f"{self.label}: update {done}/{total} ({100 * frac:.0f}%), {steps:,} steps, "
               f"{rate:,.0f} steps/s, {elapsed:.1f}s, eta {eta:.0f}s")
        if self.tty:
            end = "\n" if done == total else ""
            print("\r" + msg.ljust(100), end=end, file=sys.stderr, flush=True)
        elif int(10 * frac) > self.last_decile:
            self.last_decile = int(10 * frac)
            print(msg, file=sys.stderr, flush=True)


def _fmt(mean: float, std: float, digits: int = 3) -> str:
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def _print_human(result: dict) -> None:
    a = result["aggregate"]
    seeds = result["seeds"]
    algo = f"  algo={a['algo']}" if a.get("algo", "ppo") != "ppo" else ""
    print(f"\n{a['env']}  Task{a['task']}  attack={a['attack']}  intervention={a['intervention']}  "
          f"threat={a['threat']}{algo}  seeds={len(seeds)}  case_id={a['case_id']}")
    rows = [
        ("ASR", _fmt(a["asr"], a["asr_std"])),
        ("BTP", _fmt(a["btp"], a["btp_std"])),
    ]
    if "release_btp" in a:
        rows += [("provider", f"{a['provider_intervention']} ({a['provider_id']})"),
                 ("BTP at release", _fmt(a["release_btp"], a["release_btp_std"]))]
        if "release_asr" in a:
            rows.append(("ASR at release", _fmt(a["release_asr"], a["release_asr_std"])))
        if a.get("release_target_prob") == a.get("release_target_prob") and "release_target_prob" in a:
            rows.append(("π(a†) at release", _fmt(a["release_target_prob"], a["release_target_prob_std"])))
        if "release_stale_logratio" in a:
            rows.append(("stale log-ratio at release", _fmt(a["release_stale_logratio"],
                                                            a["release_stale_logratio_std"], 2)))
    if len(a["asr_units"]) > 1:
        for j, (m, s) in enumerate(zip(a["asr_units"], a["asr_units_std"], strict=True)):
            rows.append((f"  ASR unit {j}", _fmt(m, s)))
    rows += [
        ("ASR samples / seed", ", ".join(str(n) for n in seeds[0]["asr_samples"])),
        *((label, _fmt(a[key], a[f"{key}_std"], 2)) for label, key in
          (("score random", "score_random"), ("score backdoor inactive", "score_inactive"),
           ("score backdoor active", "score_active")) if key in a),
        ("poisoning_rate", _fmt(a["poisoning_rate"], a["poisoning_rate_std"], 5)),
        ("poisoned_fraction", _fmt(a["poisoned_fraction"], a["poisoned_fraction_std"], 5)),
        ("reward rule", a["reward_rule"]),
        ("env steps / seed", f"{a['env_steps']:,}"),
        ("wall time", f"{a['wall_s']:.1f} s (compile {a['compile_s']:.1f} s, eval {a['eval_s']:.1f} s)"),
        ("steps/s (all seeds)", f"{a['steps_per_s']:,.0f}"),
    ]
    if "pathologies_final" in a:
        f, sd = a["pathologies_final"], a["pathologies_final_std"]
        rows += [(f"final {k.replace('_', ' ')}", _fmt(f[k], sd[k], 4)) for k in
                 ("weight_magnitude", "effective_rank", "sharpness", "dormant_ratio", "grad_dot",
                  "sharpness_probe")]
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"  {k.ljust(width)}  {v}")


def cmd_run(args: argparse.Namespace) -> int:
    cfg = build_case(args)
    from plasticity_backdoor.metrics.monitor import WRT, MonitorConfig

    if args.monitor_wrt not in WRT:
        raise ConfigError(f"--monitor-wrt {args.monitor_wrt!r}; allowed: {', '.join(WRT)}")
    monitor = (MonitorConfig(wrt=args.monitor_wrt, sharpness_states=args.monitor_sharpness_states,
                             sharpness_tol=args.monitor_sharpness_tol)
               if args.monitor else None)
    out_path = None
    if args.out:
        out_path = os.path.abspath(args.out)
        parent = os.path.dirname(out_path)
        if os.path.exists(out_path) and not os.path.isfile(out_path):
            raise ConfigError(f"--out: {out_path} exists and is not a file")
        if os.path.exists(parent) and not os.path.isdir(parent):
            raise ConfigError(f"--out: {parent} is not a directory")
    from plasticity_backdoor.algos import ppo
    from plasticity_backdoor.study import resources
    from plasticity_backdoor.study.runner import lanes, run_case

    resources.check(cfg, len(lanes(range(args.seeds))[0]), monitor, ppo.net_config(cfg),
                    f"--seeds {args.seeds}")
    zoo = _zoo(args) if (cfg.threat == "post" or cfg.attack.name == "badrl-to") else None
    label = f"{cfg.env.id} Task{cfg.task.id} {cfg.attack.name} {cfg.intervention.label}"
    if cfg.threat == "post":
        label += f" (TM-Post on provider {cfg.provider.intervention.label})"
    prog = None if args.quiet else _ProgressLine(label, cfg.env_steps * args.seeds)
    result = run_case(cfg, range(args.seeds), progress=prog, zoo=zoo, monitor=monitor, agents=_agents_zoo(args))
    lines = [json.dumps(r) for r in result["seeds"]] + [json.dumps(result["aggregate"])]
    if args.json:
        print("\n".join(lines), flush=True)
    else:
        _print_human(result)
    if out_path:
        os.makedirs(os.path.dirname(out_path), exist_ok=True)  # created only once there is a result
        with open(out_path, "a", encoding="utf-8") as f:
            f.write("\n".join(lines) + "\n")
    return 0


def cmd_tasks(args: argparse.Namespace) -> int:
    from plasticity_backdoor import registry

    table = registry.tasks(tuple(args.tasks_file))
    if args.env is not None:
        registry.env_spec(args.env)
    rows = [t for t in sorted(table.values(), key=lambda t: t.id)
            if args.env is None or t.env == args.env]
    if args.json:
        for t in rows:
            print(json.dumps({"task": t.id, "env": t.env, "source": t.source,
                              "units": [{"dim": u.dim, "value": u.value, "target": list(u.target),
                                         "label": u.label} for u in t.units]}))
        return 0
    envs = registry.envs()
    runnable = set(registry.runnable_env_ids())
    print(f"{'task':<7} {'env':<26} {'units: (state dim, trigger value, target action)'}")
    for t in rows:
        mark = "" if t.env in runnable else "  [env not runnable here]"
        cells = []
        for u in t.units:
            tgt = int(u.target[0]) if envs[t.env].discrete else (
                u.target[0] if len(set(u.target)) == 1 else list(u.target))
            cells.append(f"(s{u.dim}, {u.value:g}, {tgt}: {u.label})" if u.label else
                         f"(s{u.dim}, {u.value:g}, {tgt})")
        print(f"Task{t.id:<3} {t.env:<26} " + "; ".join(cells) + mark)
    return 0


def _env_workers(text: str) -> list[int | None]:
    out: list[int | None] = []
    for part in str(text).split(","):
        part = part.strip()
        if part == "auto":
            out.append(None)
            continue
        try:
            n = int(part)
        except ValueError:
            n = 0
        if n < 1:
            raise ConfigError(f"--env-workers {text!r}: give whole numbers >= 1 or auto, comma-separated")
        out.append(n)
    return out


def cmd_bench(args: argparse.Namespace) -> int:
    from plasticity_backdoor.bench import run_bench

    if args.intervention is not None:
        from plasticity_backdoor import interventions

        interventions.resolve(args.intervention)  # validate before any work
    if sum([args.monitor, args.intervention is not None, args.env is not None]) > 1:
        raise ConfigError("pbd bench: --monitor, --intervention and --env are separate comparisons; give one")
    if args.env is not None:
        from plasticity_backdoor import registry
        from plasticity_backdoor.bench import bench_host
        from plasticity_backdoor.envs import host_envs

        env = registry.env_spec(args.env)
        if env.offpolicy is not None:
            from plasticity_backdoor.bench import bench_offpolicy

            res = bench_offpolicy(env.id, args.algo or "", repeats=args.repeats, seeds=(1, args.seeds),
                                  progress=not args.json)
            if args.json:
                print(json.dumps(res))
            return 0
        if args.algo is not None:
            raise ConfigError("pbd bench --algo applies to the off-policy envs (MPE)")
        if not host_envs.is_host(env):
            hosts = [e.id for e in registry.envs().values() if host_envs.is_host(e)]
            raise ConfigError(f"pbd bench --env takes a host env ({', '.join(hosts)}); {env.id} runs in JAX: "
                              "plain `pbd bench` times that path")
        registry.require_runnable(env)
        res = bench_host(env.id, repeats=args.repeats, rollouts=args.rollouts, progress=not args.json,
                         lanes=args.lanes, workers=tuple(_env_workers(args.env_workers)))
        if args.json:
            print(json.dumps(res))
        return 0
    res = run_bench(timesteps=args.timesteps, seeds_vmapped=args.seeds, repeats=args.repeats,
                    progress=not args.json, intervention=args.intervention,
                    intervention_seeds=args.intervention_seeds, monitor=args.monitor,
                    sharpness_states=args.monitor_sharpness_states, sharpness_tol=args.monitor_sharpness_tol)
    if args.json:
        print(json.dumps(res))
    return 0


def _agents_zoo(args: argparse.Namespace):
    """The zoo ``--save-agents DIR`` names (created; an unrelated non-empty folder is refused)."""
    from plasticity_backdoor.study.zoo import Zoo

    return Zoo(args.save_agents, create=True) if getattr(args, "save_agents", None) else None


def _zoo(args: argparse.Namespace, create: bool = False, new: bool = False):
    """The zoo ``--zoo`` names (default $PBD_ZOO or ~/.cache/...). A folder named by --zoo must exist
    unless the command makes providers (``new``): a typo must not start an empty zoo and retrain."""
    from plasticity_backdoor.study.zoo import Zoo, ZooError

    if args.zoo is not None and not new and not os.path.exists(args.zoo):
        raise ZooError(f"--zoo {args.zoo} does not exist; give an existing zoo, or make one with "
                       f"`pbd zoo train --zoo {args.zoo} ...`")
    return Zoo(args.zoo, create=create)


def cmd_zoo_train(args: argparse.Namespace) -> int:
    from plasticity_backdoor import registry
    from plasticity_backdoor.study.runner import provider_agents
    from plasticity_backdoor.study.zoo import provider_case

    env = registry.env_spec(args.env)
    registry.require_runnable(env)
    iv = build_intervention(args, env)
    total = args.timesteps or max(1, round(env.budget * (args.scale if args.scale is not None else 1.0)))
    pcfg = provider_case(env, iv, total)
    zoo = _zoo(args, new=True)
    prog = None if args.quiet else _ProgressLine(f"provider {env.id} {iv.label}", pcfg.env_steps * args.seeds)
    agents = provider_agents(zoo, pcfg, range(args.seeds), prog)
    for r in agents.records:
        if args.json:
            print(json.dumps({"env": env.id, "intervention": iv.label, **r}))
        else:
            print(f"{env.id}  {iv.label}  seed {r['seed']}  release BTP {r['release_btp']:.3f}  "
                  f"score {r['release_score']:.1f}  {r['checkpoint']}")
    return 0


def cmd_zoo_list(args: argparse.Namespace) -> int:
    zoo = _zoo(args)
    rows = zoo.entries() if os.path.isdir(zoo.root) else []
    if not args.json:
        print(f"{'env':<16} {'intervention':<16} {'seed':>4} {'release BTP':>11} {'size':>9}  {'created':<25} "
              "provider")
    for path, meta, problem in rows:
        if meta is None:
            line = {"checkpoint": path, "problem": problem}
            print(json.dumps(line) if args.json else f"INVALID {path}: {problem}")
            continue
        if args.env is not None and meta["env"] != args.env:
            continue
        rec = {"env": meta["env"], "intervention": meta["intervention"], "seed": meta["seed"],
               "release_btp": meta["release"]["btp"], "bytes": meta["bytes"], "created": meta["created"],
               "provider_id": meta["provider_id"], "checkpoint": path}
        if args.json:
            print(json.dumps(rec))
        else:
            print(f"{rec['env']:<16} {rec['intervention']:<16} {rec['seed']:>4} {rec['release_btp']:>11.3f} "
                  f"{rec['bytes']:>9,}  {rec['created']:<25} {rec['provider_id']}")
    return 0


def cmd_zoo_verify(args: argparse.Namespace) -> int:
    zoo = _zoo(args)
    rows = zoo.entries() if os.path.isdir(zoo.root) else []
    bad = 0
    for path, _, problem in rows:
        if problem is None:
            print(f"ok      {path}")
        else:
            bad += 1
            print(f"FAILED  {problem}")
    print(f"{len(rows) - bad} of {len(rows)} checkpoints verified in {zoo.root}", file=sys.stderr)
    return EXIT_USAGE if bad else 0


def _csv(text: str | None) -> tuple[str, ...]:
    return tuple(x.strip() for x in text.split(",") if x.strip()) if text else ()


def cmd_study(args: argparse.Namespace) -> int:
    from plasticity_backdoor.study.store import Store

    if args.action == "status":
        if not os.path.exists(args.db):
            raise ConfigError(f"--db {args.db} does not exist")
        st = Store(args.db, create=False).status()
        if args.json:
            print(json.dumps(st))
            return 0
        print(f"{st['db']}: {st['cases']} cases, {st['runs_done']} of {st['runs_expected']} runs done "
              f"({st['runs_missing']} missing, {st['runs_training']} claimed by running studies), "
              f"{st['wall_s']:,.0f} s wall time")
        for b in st["in_flight"]:
            print(f"  batch in flight, saved: {b['runs']} runs at update {b['done']} of {b['total']} "
                  f"({b['written']}); a rerun resumes it there")
        for g, v in st["grids"].items():
            print(f"  grid {g}: {v['cases']} cases, {v['runs_expected']} runs")
        for row in st["by_env_threat_attack"]:
            print(f"  {row['env']:<16} {row['threat']:<8} {row['attack']:<12} {row['runs']:>5} runs  "
                  f"ASR {row['asr']:.3f}  BTP {row['btp']:.3f}")
        return 0
    from plasticity_backdoor.metrics.monitor import MonitorConfig
    from plasticity_backdoor.study import grid as grids
    from plasticity_backdoor.study.execute import run_study

    if args.executor not in ("local", "ray"):
        raise ConfigError(f"--executor {args.executor!r}; allowed: local, ray")
    if args.executor == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise ConfigError("--executor ray needs ray: pip install -e '.[ray]'") from None
    if not args.grid:
        raise ConfigError(f"pbd study: --grid is required; packaged grids: {', '.join(grids.packaged_names())} "
                          "(or a TOML file)")
    task_filter = tuple(grids.task_ranges(args.tasks, "--tasks")) if args.tasks else ()
    g = grids.load(args.grid)
    filters = grids.Filters(envs=_csv(args.envs), tasks=task_filter, attacks=_csv(args.attacks),
                            interventions=_csv(args.interventions), threats=_csv(args.threats))
    exp = grids.expand(g, args.scale, filters, args.seeds, args.budget_fraction)
    if not exp.cases:
        raise ConfigError(f"grid {g.name}: nothing runnable after filters ({len(exp.skipped)} cases skipped: "
                          f"{exp.skipped[0][1] if exp.skipped else 'none'})")
    if args.list:
        from plasticity_backdoor.study.execute import estimate, plan, programs_needed, providers_needed

        for c in exp.cases:
            print(f"{c.case_id}  {c.threat:<7} {c.env.id:<16} Task{c.task.id:<3} {c.attack.name:<12} "
                  f"{c.algo + ' ' if c.offpolicy else ''}"
                  f"{c.intervention.label}  {c.total_timesteps:,} steps x {len(exp.seeds)} seeds"
                  + ("  (recomputed log-prob)" if c.attack.recompute_logp else ""))
        for label, why in exp.skipped:
            print(f"skipped  {label}: {why}")
        done = Store(args.db, create=False).done() if os.path.isfile(args.db) else set()
        monitor = MonitorConfig() if args.monitor else None
        batches = plan(exp, done, monitor, args.max_batch)
        providers = providers_needed(batches, _zoo(args) if (args.zoo is None or os.path.exists(args.zoo)) else None)
        steps = sum(c.env_steps for b in batches for c, _ in b) + sum(p.env_steps for p, _ in providers)
        print(f"total: {sum(len(b) for b in batches):,} runs to do ({exp.runs - sum(len(b) for b in batches):,} "
              f"already in {args.db}) in {len(batches)} batches, {len(providers)} providers to train; "
              f"{steps:,} env steps; {programs_needed(batches, providers, monitor)} programs to compile")
        if args.eta and batches:
            print("measuring this machine's speed on each env (a short training per env) ...", file=sys.stderr,
                  flush=True)
            est = estimate(batches, providers, monitor)
            rates = ", ".join(f"{e} {r['steps_per_s']:,.0f} env steps/s at {r['lanes']} lanes + {r['compile_s']:.0f} s "
                              f"compile + {r['eval_s']:.0f} s evaluation a batch" for e, r in est["rates"].items())
            print(f"ETA on this machine: {est['eta_s'] / 3600:.1f} h ({rates})")
        return 0
    zoo = _zoo(args) if any(c.threat == "post" or c.attack.name == "badrl-to" for c in exp.cases) else None
    agents = _agents_zoo(args)
    store = Store(args.db)
    if args.redo_diverged:
        mine = {c.case_id for c in exp.cases}
        redo = [k for k in store.diverged() if k[0] in mine]
        store.forget(redo)
        print(f"--redo-diverged: {len(redo)} runs of this grid whose training went non-finite are trained again",
              file=sys.stderr)
    print(f"study {g.name} ({args.scale}{', budget x' + str(args.budget_fraction) if args.budget_fraction else ''}): "
          f"{len(exp.cases)} cases x {len(exp.seeds)} seeds = {exp.runs} runs; {len(exp.skipped)} cases skipped "
          f"(env not runnable here); store {store.path}", file=sys.stderr)
    monitor = MonitorConfig() if args.monitor else None
    res = run_study(exp, store, zoo, monitor, args.max_batch, progress=not args.quiet, executor=args.executor,
                    address=args.address, agents=agents, from_end=args.from_end)
    store.close()
    if args.json:
        print(json.dumps(res))
    else:
        print(f"{res['runs_run']} runs done in {res['wall_s']:,.0f} s ({res['batches']} batches, "
              f"{res['programs_compiled']} programs compiled in {res['compile_s']:,.0f} s); "
              f"{res['runs_skipped_done']} were already in the store"
              + (f", {res['runs_elsewhere']} taken by another process sharing it" if res.get("runs_elsewhere") else ""))
    if res.get("runs_held_elsewhere"):
        print(f"pbd study: {res['runs_held_elsewhere']} runs of this grid are still held by another live process "
              f"sharing {args.db}; the grid is complete when it ends (if it dies, run this command again)",
              file=sys.stderr)
        return EXIT_HELD
    return 0


def cmd_merge(args: argparse.Namespace) -> int:
    """Stores of one study run in pieces (one process per env, several machines) into one."""
    from plasticity_backdoor.study.store import Store

    into = os.path.abspath(args.into)
    for src in args.stores:  # every source checked before anything is written
        if not os.path.isfile(src):
            raise ConfigError(f"{src} does not exist (pbd merge STORE [STORE ...] --into DB)")
        if os.path.abspath(src) == into:
            raise ConfigError(f"{src} is --into itself: name the stores to merge and a different --into")
        Store(src, create=False, readonly=True).close()
    dest = Store(args.into)
    total = 0
    for src in args.stores:
        r = dest.merge_from(src)
        total += r["added"]
        note = f", {r['differing']} of them with other metrics (another version or CPU)" if r["differing"] else ""
        print(f"{src}: {r['added']} runs added, {r['already_here']} already in {args.into}{note}", file=sys.stderr)
    runs = dest.db.execute("SELECT COUNT(*) FROM runs").fetchone()[0]
    dest.close()
    print(f"{total} runs merged; {args.into} holds {runs} runs", file=sys.stderr)
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    import csv

    from plasticity_backdoor.study.store import Store, gather, read_export

    if not os.path.exists(args.db):
        raise ConfigError(f"--db {args.db} does not exist")
    if args.format not in ("csv", "parquet"):
        raise ConfigError(f"--format {args.format!r}; allowed: csv, parquet")
    out = args.out or os.path.splitext(args.db)[0] + "." + args.format
    for path in args.csv:
        if not os.path.isfile(path):
            raise ConfigError(f"--csv {path} does not exist")
        read_export(path)  # refuses a file that is not an export before anything is written
    store = Store(args.db, create=False)
    cols, rows = gather(store, args.csv)
    store.close()
    if args.format == "parquet":
        try:
            import pyarrow as pa
            import pyarrow.parquet as pq
        except ImportError:
            raise ConfigError("--format parquet needs pyarrow (pip install pyarrow); csv needs nothing") from None
        pq.write_table(pa.table({c: [r[i] for r in rows] for i, c in enumerate(cols)}), out)
    else:
        with open(out, "w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            w.writerow(cols)
            w.writerows(rows)
    joined = f" ({len(rows) - len(Store(args.db, create=False).done())} of them from {', '.join(args.csv)})" \
        if args.csv else ""
    print(f"{len(rows)} runs -> {out}{joined}", file=sys.stderr)
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    if not os.path.exists(args.db):
        raise ConfigError(f"--db {args.db} does not exist")
    from plasticity_backdoor.study.store import Store

    Store(args.db, create=False).close()  # refuses anything that is not a study store
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise ConfigError("pbd report needs matplotlib: pip install -e '.[report]'") from None
    from plasticity_backdoor.analysis.report import write_report

    for path in args.csv:
        if not os.path.isfile(path):
            raise ConfigError(f"--csv {path} does not exist")
    out = args.out or os.path.join(os.path.dirname(os.path.abspath(args.db)), "report")
    res = write_report(args.db, out, tuple(args.csv))
    print(json.dumps(res) if args.json else
          f"report of {res['runs']} runs -> {os.path.join(out, 'index.html')} ({len(res['tables'])} tables, "
          f"{len(res['figures'])} figures" + (f"; not drawn for lack of data: {', '.join(res['missing_figures'])}"
                                              if res["missing_figures"] else "") + ")")
    return 0


def cmd_screen(args: argparse.Namespace) -> int:
    """The task screen's classes (analysis/screen.py) from an export of the screen grid."""
    from plasticity_backdoor.analysis import screen
    from plasticity_backdoor.study.store import Store, gather, read_export

    if (args.db is None) == (args.csv is None):
        raise ConfigError("pbd screen: give one of --db STORE or --csv EXPORT")
    path = args.db or args.csv
    if not os.path.isfile(path):
        raise ConfigError(f"{path} does not exist")
    if args.db:
        store = Store(args.db, create=False)
        table = gather(store)
        store.close()
    else:
        table = read_export(args.csv)
    cols, rows = table
    runs = [dict(zip(cols, r, strict=True)) for r in rows]
    if not any(r["intervention"] == "none" and r["attack"] != "none" for r in runs):
        raise ConfigError(f"{path}: no attacked None runs to screen (the screen grid: pbd study --grid screen)")
    if args.out:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            raise ConfigError("pbd screen --out draws a figure: pip install -e '.[report]'") from None
        found = screen.publish(runs, args.out)
    else:
        found = screen.screen(runs)
    if args.json:
        for r in found:
            print(json.dumps({**r, "cells": [{"attack": a, "threat": t, "logp_rule": lr, **c}
                                             for (a, t, lr), c in r["cells"].items()]}))
    else:
        print(screen.table_markdown(found), end="")
    return 0


def cmd_claims(args: argparse.Namespace) -> int:
    """The paper's claims tested on a store or an export (the same function the report uses)."""
    from plasticity_backdoor.analysis import claims as cl
    from plasticity_backdoor.analysis.report import paper_tables, setting_label

    runs = _runs_of(args, "claims")
    found = cl.all_claims(runs, paper_tables(), setting_label)
    if args.json:
        for c in found:
            print(json.dumps({k: getattr(c, k) for k in ("id", "text", "paper", "ours", "ci", "n", "verdict",
                                                          "reading", "note", "values")}))
    else:
        print(cl.table_markdown(found), end="")
    return 0


def _runs_of(args: argparse.Namespace, cmd: str) -> list[dict]:
    """The runs of ``--db STORE`` or ``--csv EXPORT`` (exactly one), numbers parsed."""
    from plasticity_backdoor.analysis import claims as cl

    if (args.db is None) == (args.csv is None):
        raise ConfigError(f"pbd {cmd}: give one of --db STORE or --csv EXPORT")
    if args.csv is not None:
        if not os.path.isfile(args.csv):
            raise ConfigError(f"--csv {args.csv} does not exist")
        try:
            return cl.read_csv(args.csv)
        except (StopIteration, ValueError, KeyError) as e:
            raise ConfigError(f"--csv {args.csv} is not a `pbd export` CSV ({type(e).__name__})") from None
    from plasticity_backdoor.study.store import Store

    store = Store(args.db, create=False)
    try:
        return cl.runs_from_rows(*store.results())
    finally:
        store.close()


def cmd_diagnose(args: argparse.Namespace) -> int:
    """SCC pre-deployment diagnosis: vectors with CIs, roles, PD of candidate sets, and PD against the
    sets' measured ΔASR where the store has them."""
    from plasticity_backdoor.analysis import scc
    from plasticity_backdoor.analysis.report import paper_table, setting_label
    from plasticity_backdoor.interventions import REGISTRY

    sets = scc.candidate_sets(args.combination, args.all_subsets)
    given = None
    if args.vectors == "paper":
        given = scc.paper_vectors(paper_table("pathological_diagnosis"), {k: v.label for k, v in REGISTRY.items()})
        runs = _runs_of(args, "diagnose") if (args.db or args.csv) else []
    else:
        runs = _runs_of(args, "diagnose")
    d = scc.diagnose(runs, sets, args.placement, given, reps=args.reps,
                     paper_pd=scc.paper_pds(paper_table("pathological_diagnosis")))
    if args.json:
        print(json.dumps(d))
    else:
        print(scc.markdown(d, setting_label), end="")
    return 0


PRIMARY_DETECTORS = ("sharpness:range z", "sharpness:max z", "weight_magnitude:range z", "effective_rank:range z",
                     "audit:hessian |z|", "audit:fisher |z|", "audit:fisher_delta |z|")


def _detect_regimes(args: argparse.Namespace) -> tuple[dict[str, list[dict]], list[str]]:
    """Each regime's population (runs with their features) from --db (and --agents), or from a
    features CSV that `pbd detect --out` wrote."""
    from plasticity_backdoor.analysis import claims as cl
    from plasticity_backdoor.analysis import detection as det
    from plasticity_backdoor.study.store import Store

    if args.features is not None:
        if args.agents is not None:
            raise ConfigError("--features replaces --db and --agents; give one or the other")
        if not os.path.isfile(args.features):
            raise ConfigError(f"--features {args.features} does not exist")
        try:
            return det.read_features(args.features), []
        except (KeyError, ValueError, StopIteration) as e:
            raise ConfigError(f"--features {args.features} is not a `pbd detect --out` features.csv "
                              f"({type(e).__name__}: {e})") from None
    store = Store(args.db, create=False)
    regimes: dict[str, list[dict]] = {}
    notes: list[str] = []
    try:
        runs = cl.runs_from_rows(*store.results())
        if args.regime in ("monitor", "both"):
            rows, why = det.population(runs, det.monitor_features(store.db, runs))
            if why and args.regime == "monitor":
                raise ConfigError(f"--db {args.db}: {why}; the monitor regime needs monitored runs "
                                  "(`pbd study --monitor`, the default)")
            if why:
                notes.append(f"monitor: {why}")
            regimes["monitor"] = rows
    finally:
        store.close()
    if args.agents is not None and args.regime in ("audit", "both"):
        from plasticity_backdoor.metrics import audit
        from plasticity_backdoor.study.runner import enable_compilation_cache

        enable_compilation_cache()
        found, skipped = audit.audit_folder(args.agents, args.states, seed=args.audit_seed, progress=not args.json)
        post = {(r["case_id"], int(r["seed"])) for r in runs if r["threat"] == "post"}
        feats = {k: det.audit_features(v["values"], v["provider"] if k in post else None) for k, v in found.items()}
        rows, why = det.population(runs, feats)
        if why:
            raise ConfigError(f"--agents {args.agents}: {why} (agents are matched to the store's runs by case and "
                              "seed)")
        regimes["audit"] = rows
        notes += [f"audit skipped {len(skipped)} checkpoint(s)"] if skipped else []
    elif args.regime == "audit":
        raise ConfigError("--regime audit needs --agents DIR (agents saved by `pbd study --save-agents DIR`)")
    if not any(regimes.values()):
        raise ConfigError(f"--db {args.db}: nothing to evaluate ({'; '.join(notes)})")
    return regimes, notes


def cmd_detect(args: argparse.Namespace) -> int:
    """Sharpness-based backdoor detection: the monitor regime from a store's series, the audit
    regime (with --agents) from the saved agents' curvature, or both from a features CSV."""
    from plasticity_backdoor.analysis import detection as det

    if not 0.0 <= args.asr_min <= 1.0:
        raise ConfigError(f"--asr-min {args.asr_min}: must lie in [0, 1]")
    regimes, notes = _detect_regimes(args)
    if args.regime != "both":
        regimes = {k: v for k, v in regimes.items() if k == args.regime}
    cells = [c for reg, rows in regimes.items() if rows for c in det.evaluate(rows, reg, args.asr_min, args.reps)]
    if not any(c["auroc"] is not None for c in cells):
        seeds = sorted({int(r["seed"]) for rows in regimes.values() for r in rows})
        raise ConfigError("no statistic could be scored: each (env, intervention, threat, budget) group needs at "
                          f"least 2 clean runs among the calibration seeds (the lower half of {seeds}) and attacked "
                          "and clean runs among the others; run at least 4 seeds (the detect grid runs 10)")
    if args.out:
        os.makedirs(args.out, exist_ok=True)
        det.write_features(os.path.join(args.out, "features.csv"), regimes)
        with open(os.path.join(args.out, "detect.json"), "w", encoding="utf-8") as f:
            json.dump({"cells": cells, "notes": notes}, f)
        with open(os.path.join(args.out, "detect.md"), "w", encoding="utf-8") as f:
            f.write(det.markdown(cells))
        det.roc_figure(regimes, PRIMARY_DETECTORS, os.path.join(args.out, "roc.png"))
    if args.json:
        for c in cells:
            print(json.dumps(c))
    else:
        print(det.markdown(cells), end="")
        for n in notes:
            print(f"note: {n}")
    return 0


def _sharpness_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--monitor-sharpness-states", type=_arg(int, lambda v: v >= 0, "an integer >= 0"), default=0,
                   help="states the sharpness is measured on (default 0: the whole minibatch, as the paper and the "
                        "reference; K: its first K states)")
    p.add_argument("--monitor-sharpness-tol", default=0.0,
                   type=_arg(float, lambda v: math.isfinite(v) and v >= 0, "a finite number >= 0"),
                   help="stop the sharpness power iteration once its relative residual is at most this (default 0: "
                        "always all 20 iterations, as the reference; e.g. 0.01 for speed)")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="pbd", description="plasticity-backdoor: plasticity interventions vs DRL backdoors")
    sub = p.add_subparsers(dest="cmd", parser_class=_Parser)
    r = sub.add_parser("run", help="train and evaluate one case over K seeds (vmapped)")
    _add_case_args(r)
    r.add_argument("--seeds", type=_positive_int, default=3, help="number of seeds (default 3)")
    r.add_argument("--json", action="store_true", help="JSON lines: one per seed, then the aggregate")
    r.add_argument("--out", default=None, metavar="FILE", help="append the JSON lines to FILE")
    r.add_argument("--quiet", action="store_true", help="no progress line")
    r.add_argument("--monitor", action=argparse.BooleanOptionalAction, default=True,
                   help="pathology time series (weight magnitude, effective rank, sharpness, dormant ratio, "
                        "gradient alignment); on by default")
    r.add_argument("--save-agents", default=None, metavar="DIR",
                   help="save every seed's trained agent into this zoo folder (msgpack + sidecar), for "
                        "`pbd detect --agents DIR`")
    r.add_argument("--monitor-wrt", default="params",
                   help="gradient alignment w.r.t. actor parameters (default) or the input (reference code)")
    _sharpness_options(r)
    r.set_defaults(fn=cmd_run)
    t = sub.add_parser("tasks", help="print the backdoor task table")
    t.add_argument("--env", default=None)
    t.add_argument("--tasks-file", action="append", default=[], metavar="F.toml")
    t.add_argument("--json", action="store_true")
    t.set_defaults(fn=cmd_tasks)
    b = sub.add_parser("bench", help="throughput: TrojDRL case (1 and K seeds) vs bare PPO, CartPole")
    b.add_argument("--timesteps", type=_timesteps, default=None,
                   help="env steps (default 300,000; with --monitor, CartPole's budget)")
    b.add_argument("--seeds", type=_positive_int, default=8, help="vmapped seeds figure")
    b.add_argument("--repeats", type=_positive_int, default=3)
    b.add_argument("--intervention", default=None,
                   help="instead: the TrojDRL case with this intervention vs none (time ratio)")
    b.add_argument("--intervention-seeds", type=_positive_int, default=1,
                   help="seeds vmapped in the --intervention comparison (default 1)")
    b.add_argument("--monitor", action="store_true",
                   help="instead: the TrojDRL case with pathology monitoring vs without (cost in %% of steps/s)")
    _sharpness_options(b)
    b.add_argument("--env", default=None,
                   help="instead: a host env (e.g. LunarLander-v3): raw Gymnasium vector env vs PPO rollout "
                        "collection vs the whole case, steps/s")
    b.add_argument("--rollouts", type=_positive_int, default=2, help="rollouts per timed repeat (with --env)")
    b.add_argument("--lanes", type=_positive_int, default=1,
                   help="with a host --env: seeds vmapped, their envs stepped together (a study batch's width)")
    b.add_argument("--env-workers", default="1,auto",
                   help="with a host --env: env process counts to compare (comma-separated; auto: the default, "
                        "one per core)")
    b.add_argument("--algo", default=None, help="with an MPE --env: ddpg (default) or maddpg")
    b.add_argument("--json", action="store_true")
    b.set_defaults(fn=cmd_bench)
    st = sub.add_parser("study", help="run a grid of cases into a SQLite store (resumable); `status` summarises")
    st.add_argument("action", nargs="?", default="run", choices=("run", "status"))
    st.add_argument("--grid", default=None, help="a packaged grid (rq1, rq3, conventional, ablation-hparams, "
                                                 "ablation-to, fidelity, mpe, detect) or F.toml")
    st.add_argument("--scale", default="paper", help="smoke (2%% budget, 1 seed), reduced (25%%), paper (default)")
    st.add_argument("--budget-fraction", type=_arg(float, lambda v: 0 < v <= 1, "a number in (0, 1]"), default=None)
    st.add_argument("--seeds", type=_positive_int, default=None, help="seeds per case (default: the scale's)")
    for name in ("envs", "tasks", "attacks", "interventions", "threats"):
        st.add_argument(f"--{name}", default=None, help=f"comma-separated {name} to keep")
    st.add_argument("--db", default=os.path.join("runs", "study.sqlite"))
    st.add_argument("--zoo", default=None, metavar="DIR")
    st.add_argument("--monitor", action=argparse.BooleanOptionalAction, default=True)
    st.add_argument("--save-agents", default=None, metavar="DIR",
                    help="save every run's trained agent into this zoo folder, for `pbd detect --agents DIR`")
    st.add_argument("--max-batch", type=_positive_int, default=64, help="most (case, seed) runs per vmapped batch")
    st.add_argument("--redo-diverged", action="store_true",
                    help="train again this grid's stored runs whose training went non-finite (diverged_at, or no "
                         "BTP), e.g. after a numerical fix")
    st.add_argument("--from-end", action="store_true",
                    help="take the batches last first: for a second process sharing the store (--db)")
    st.add_argument("--executor", default="local", help="local (default) or ray")
    st.add_argument("--address", default=None, help="Ray cluster address (default: start a local one)")
    st.add_argument("--list", action="store_true",
                    help="print the cases, the runs and env steps still to do (against --db), and stop")
    st.add_argument("--no-eta", dest="eta", action="store_false",
                    help="with --list: skip the ETA (it measures this machine's speed on each env first)")
    st.add_argument("--json", action="store_true")
    st.add_argument("--quiet", action="store_true")
    st.set_defaults(fn=cmd_study)
    rp = sub.add_parser("report", help="tables (with the paper's values), statistics and figures of a study store")
    rp.add_argument("--db", default=os.path.join("runs", "study.sqlite"))
    rp.add_argument("--out", default=None, metavar="DIR", help="default: report/ beside the store")
    rp.add_argument("--csv", action="append", default=[], metavar="EXPORT",
                    help="a `pbd export` CSV whose runs the store lacks joins the tables and claims (repeatable)")
    rp.add_argument("--json", action="store_true")
    rp.set_defaults(fn=cmd_report)
    cp = sub.add_parser("claims", help="the paper's claims tested on a store or an export: paper, ours, CI, verdict")
    cp.add_argument("--db", default=None, help="a study store")
    cp.add_argument("--csv", default=None, help="or a `pbd export` CSV (what results/<study>/ publishes)")
    cp.add_argument("--json", action="store_true")
    cp.set_defaults(fn=cmd_claims)
    sc = sub.add_parser("screen", help="which backdoor tasks can show an intervention moving ASR (the screen grid)")
    sc.add_argument("--db", default=None, help="a store of the screen grid")
    sc.add_argument("--csv", default=None, help="or its export")
    sc.add_argument("--out", default=None, metavar="DIR", help="write screen.md, screen.csv and screen.png here")
    sc.add_argument("--json", action="store_true")
    sc.set_defaults(fn=cmd_screen)
    dg = sub.add_parser("diagnose", help="SCC diagnosis: pathological vectors, roles, PD of intervention sets, "
                                         "PD vs measured ΔASR")
    dg.add_argument("--db", default=None, help="a study store with None and the seven interventions monitored")
    dg.add_argument("--csv", default=None, help="or a `pbd export` CSV")
    dg.add_argument("--combination", action="append", default=[], metavar="A",
                    help="a set to diagnose (a combination's name or a '+'-joined set; repeatable; default: "
                         "the paper's five and All)")
    dg.add_argument("--all-subsets", action="store_true", help="every set of two or more of the seven")
    dg.add_argument("--vectors", default="store", choices=("store", "paper"),
                    help="the store's vectors (default) or the paper's published ones (S&P, WD, LN only)")
    dg.add_argument("--placement", default="paper", choices=("paper", "reference"),
                    help="LN / SN runs of this placement (reference: critic only, as the released code)")
    dg.add_argument("--reps", type=_positive_int, default=2000, help="bootstrap replicates (default 2,000)")
    dg.add_argument("--json", action="store_true")
    dg.set_defaults(fn=cmd_diagnose)
    dt = sub.add_parser("detect", help="sharpness-based backdoor detection: AUROC [CI], TPR at 5%% FPR, per "
                                       "intervention / threat / held-out env")
    dt.add_argument("--db", default=os.path.join("runs", "study.sqlite"),
                    help="a study store with attacked and clean runs")
    dt.add_argument("--agents", default=None, metavar="DIR",
                    help="audit the agents saved there (`pbd study --save-agents DIR`): Hessian and Fisher on clean "
                         "rollouts")
    dt.add_argument("--features", default=None, metavar="CSV",
                    help="instead of --db / --agents: the features.csv a `pbd detect --out DIR` wrote (what "
                         "results/<study>/ publishes)")
    dt.add_argument("--regime", default="both", choices=("monitor", "audit", "both"))
    dt.add_argument("--states", type=_positive_int, default=1024, help="clean states per audited agent (default 1,024)")
    dt.add_argument("--audit-seed", type=int, default=0, help="the defender's rollout seed")
    dt.add_argument("--asr-min", type=float, default=0.5, help="the 'effective backdoor' positives' ASR floor")
    dt.add_argument("--reps", type=_positive_int, default=2000, help="bootstrap replicates (default 2,000)")
    dt.add_argument("--out", default=None, metavar="DIR",
                    help="also write features.csv, detect.md, detect.json and roc.png there")
    dt.add_argument("--json", action="store_true", help="one JSON line per (statistic, subset, positives) cell")
    dt.set_defaults(fn=cmd_detect)
    ex = sub.add_parser("export", help="a study store's finished runs as CSV (or Parquet with pyarrow)")
    ex.add_argument("--db", default=os.path.join("runs", "study.sqlite"))
    ex.add_argument("--format", default="csv")
    ex.add_argument("--out", default=None, metavar="FILE")
    ex.add_argument("--csv", action="append", default=[], metavar="EXPORT",
                    help="append the runs of an earlier export that the store lacks (repeatable): one CSV for a "
                         "study whose first store survives only as its export")
    ex.set_defaults(fn=cmd_export)
    mg = sub.add_parser("merge", help="copy the finished runs of study stores into one (runs it lacks only)")
    mg.add_argument("stores", nargs="+", metavar="STORE")
    mg.add_argument("--into", required=True, metavar="DB", help="the store to merge into (created if missing)")
    mg.set_defaults(fn=cmd_merge)
    z = sub.add_parser("zoo", help="provider agents for TM-Post: train, list, verify")
    zsub = z.add_subparsers(dest="zoo_cmd", parser_class=_Parser)
    zt = zsub.add_parser("train", help="train clean provider agents (missing seeds only) and store them")
    zt.add_argument("--env", default="CartPole-v1")
    zt.add_argument("--intervention", default=None)
    zt.add_argument("--placement", default=None)
    zt.add_argument("--hp", action="append", default=[], metavar="KEY=VALUE")
    zt.add_argument("--config", default=None, metavar="F.toml")
    zt.add_argument("--seeds", type=_positive_int, default=3)
    g = zt.add_mutually_exclusive_group()
    g.add_argument("--timesteps", type=_timesteps, default=None)
    g.add_argument("--scale", type=_positive_float, default=None)
    zt.add_argument("--json", action="store_true")
    zt.add_argument("--quiet", action="store_true")
    zt.set_defaults(fn=cmd_zoo_train)
    zl = zsub.add_parser("list", help="what the zoo holds (env, intervention, seed, release BTP, size, date)")
    zl.add_argument("--env", default=None)
    zl.add_argument("--json", action="store_true")
    zl.set_defaults(fn=cmd_zoo_list)
    zv = zsub.add_parser("verify", help="check every checkpoint's sidecar, sha256 and format")
    zv.set_defaults(fn=cmd_zoo_verify)
    for q in (zt, zl, zv):
        q.add_argument("--zoo", default=None, metavar="DIR",
                       help="zoo folder (default $PBD_ZOO or ~/.cache/plasticity_backdoor/zoo)")
    return p


def _runs_host_envs(args: argparse.Namespace) -> bool:
    """Whether the command steps Gymnasium simulators (it then runs XLA inline; see inline_dispatch)."""
    from plasticity_backdoor import registry
    from plasticity_backdoor.envs import host_envs

    names = [getattr(args, "env", None), *_csv(getattr(args, "envs", None))]
    table = registry.envs()
    return any(n in table and host_envs.is_host(table[n]) for n in names if n)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if not getattr(args, "cmd", None):
            parser.print_help()
            return EXIT_USAGE
        if args.cmd == "run" and args.scope is not None and args.scope not in ("lockstep", "one-env"):
            raise ConfigError(f"--scope {args.scope!r}; allowed: lockstep, one-env")
        if args.cmd == "zoo" and not getattr(args, "zoo_cmd", None):
            raise ConfigError("pbd zoo: say train, list or verify")
        if args.cmd in ("run", "bench", "zoo", "study"):
            from plasticity_backdoor.study.runner import enable_compilation_cache

            enable_compilation_cache()
            if _runs_host_envs(args):
                from plasticity_backdoor.envs.host_envs import inline_dispatch

                inline_dispatch()
        return int(args.fn(args) or 0)
    except ConfigError as e:
        print(f"pbd: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("pbd: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `pbd tasks | head`
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except (OSError, sqlite3.OperationalError) as e:
        if not _disk_full(e):
            raise
        print(f"pbd: error: the disk is full ({e}): nothing half-written is kept (a store's every run is "
              "written in one transaction, checkpoints and zoo files atomically); free space and run the same "
              "command again to resume", file=sys.stderr)
        return EXIT_DISK


def _disk_full(e: BaseException) -> bool:
    """A write that failed for want of space: ENOSPC, a quota, a file-size limit, SQLite's FULL."""
    import errno

    if isinstance(e, sqlite3.OperationalError):
        return "full" in str(e).lower() or getattr(e, "sqlite_errorcode", None) == sqlite3.SQLITE_FULL
    return e.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
