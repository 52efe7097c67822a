"""What every command shares: the one-line argument errors, the case flags and their translation
into a ``cases.CaseRequest``, the progress line, the zoo and store arguments."""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Sequence
from typing import Any

from plasticity_backdoor.config import (
    ATTACKS_AVAILABLE,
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


_timesteps = _arg(_int_like, lambda v: v > 0, "a positive integer")


_rate = _arg(float, lambda v: 0.0 <= v <= 1.0, "a number in [0, 1]")


def _fraction(text: str) -> float:
    """A budget fraction (``pbd run --scale``, ``pbd zoo train --scale``, ``pbd study
    --budget-fraction``): one rule, ``cases.check_fraction``'s, for every command."""
    from plasticity_backdoor.study.cases import check_fraction

    try:
        value = float(text)
    except ValueError:
        value = None
    try:
        return check_fraction(value if value is not None else text)
    except ConfigError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _add_case_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--env", default="CartPole-v1", help="env id (see `pbd tasks`); default CartPole-v1")
    p.add_argument("--task", type=int, default=None,
                   help="backdoor task index (Task0..Task50 or user; default: the env's first task)")
    p.add_argument("--attack", default="trojdrl",
                   help=f"one of {', '.join(ATTACKS_AVAILABLE)}; default trojdrl")
    p.add_argument("--intervention", default=None,
                   help="none (default), one of the seven, a combination (swiss_cheese, plastic, lac, slac, "
                        "ssw, all) or a set joined by '+', e.g. layer_norm+sam")
    p.add_argument("--placement", default=None, help="paper (default) or reference: where LN/SN sit")
    p.add_argument("--hp", action="append", default=[], metavar="KEY=VALUE",
                   help="intervention hyperparameter, e.g. sam_rho=0.02 (repeatable; default: the env's; see "
                        "docs/interventions.md)")
    p.add_argument("--config", default=None, metavar="F.toml",
                   help="TOML with an [intervention] table (name, placement, [intervention.hparams]; default: none)")
    p.add_argument("--algo", default=None,
                   help="learning algorithm (default: the env's first; MPE: ddpg or maddpg)")
    p.add_argument("--op", action="append", default=[], metavar="KEY=VALUE",
                   help="off-policy (DDPG/MADDPG) setting, e.g. train_prey=true, buffer_size=20000 (repeatable; "
                        "default: the env's)")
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
                   help="add user backdoor tasks from a TOML file (repeatable; default: the packaged tasks only)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--timesteps", type=_timesteps, default=None,
                   help="env steps per seed (default: the env's budget; more than it is allowed here)")
    g.add_argument("--scale", type=_fraction, default=None,
                   help="fraction of the env's budget, in (0, 1] (default 1; a bigger budget is --timesteps)")
    p.add_argument("--poison-prob", type=_rate, default=None,
                   help="Bernoulli p per vector step (default 0.01)")
    p.add_argument("--budget-cap", type=_rate, default=None,
                   help="cap on poisoning_rate (default 0.004)")
    p.add_argument("--scope", choices=None, default=None, help="lockstep (default) or one-env")
    p.add_argument("--ap", action="append", default=[], metavar="KEY=VALUE",
                   help="attack parameter, e.g. sn_c=5 sn_alpha=0.5 (repeatable; default: the attack's; see "
                        "docs/cli.md)")
    p.add_argument("--recompute-logp", action="store_true",
                   help="store the tampered action's log-prob (reference keeps the sampled one)")
    p.add_argument("--eval-steps", type=_positive_int, default=None,
                   help="vector steps per evaluation run (default 10000)")


def case_request(args: argparse.Namespace) -> Any:
    """The run's flags as a ``cases.CaseRequest`` (``--config``'s [intervention] table read here)."""
    from plasticity_backdoor.study.cases import CaseRequest

    spec, placement, hparams = _intervention_args(args)
    attack_params: dict[str, Any] = AttackConfig.coerce(_parse_kv("--ap", args.ap))
    for key in ("poison_prob", "budget_cap", "scope"):
        if getattr(args, key) is not None:
            attack_params[key] = getattr(args, key)
    if args.recompute_logp:
        attack_params["recompute_logp"] = True
    return CaseRequest(env=args.env, task=args.task, attack=args.attack, intervention=spec, placement=placement,
                       hparams=hparams, threat=args.threat, algo=args.algo or "", timesteps=args.timesteps,
                       fraction=args.scale if args.scale is not None else 1.0, attack_params=attack_params,
                       provider_intervention=args.provider_intervention, provider_timesteps=args.provider_timesteps,
                       post_timesteps=args.post_timesteps, eval_steps=args.eval_steps,
                       offpolicy=_parse_kv("--op", args.op), tasks_files=tuple(args.tasks_file))


def build_case(args: argparse.Namespace) -> CaseConfig:
    """Validate the arguments and build the CaseConfig (``cases.build``), before anything runs."""
    from plasticity_backdoor.study import cases

    return cases.build(case_request(args))


def _parse_kv(option: str, items: Sequence[str]) -> dict[str, str]:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"{option} expects KEY=VALUE, got {item!r}")
        out[key.strip()] = value.strip()
    return out


def _intervention_args(args: argparse.Namespace) -> tuple[str, str, dict[str, Any]]:
    """(spec, placement, hyperparameters): --config's [intervention] table, then --intervention /
    --placement / --hp on top of it."""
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
    return spec, placement, hp_values


def build_intervention(args: argparse.Namespace, env: Any = None):
    """The intervention the flags name, the env's defaults under them (``cases.intervention``)."""
    from plasticity_backdoor.study import cases

    return cases.intervention(env, *_intervention_args(args))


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
        if done == 0:  # the start of a fresh run: nothing to show yet
            return
        frac = done / total
        steps = int(frac * self.total_steps)
        rate = steps / elapsed if elapsed > 0 else 0.0
        eta = elapsed * (1 - frac) / frac if frac > 0 else 0.0
        msg = (f"{self.label}: update {done}/{total} ({100 * frac:.0f}%), {steps:,} env steps (all seeds), "
               f"{rate:,.0f} steps/s, {elapsed:.1f}s, eta {eta:.0f}s")
        if self.tty:
            end = "\n" if done == total else ""
            print("\r" + msg.ljust(100), end=end, file=sys.stderr, flush=True)
        elif int(10 * frac) > self.last_decile:
            self.last_decile = int(10 * frac)
            print(msg, file=sys.stderr, flush=True)


def _fmt(mean: float, std: float, digits: int = 3) -> str:
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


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
            n = -1
        if n < 0:
            raise ConfigError(f"--env-workers {text!r}: give whole numbers >= 0 (0: in the trainer's process) "
                              "or auto, comma-separated")
        out.append(n)
    return out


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


def _csv(text: str | None) -> tuple[str, ...]:
    return tuple(x.strip() for x in text.split(",") if x.strip()) if text else ()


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

    with Store(args.db, create=False) as store:
        return cl.runs_from_rows(*store.results())


def _sharpness_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--monitor-sharpness-states", type=_arg(int, lambda v: v >= 0, "an integer >= 0"), default=0,
                   help="states the sharpness is measured on (default 0: the whole minibatch, as the paper and the "
                        "reference; K: its first K states)")
    p.add_argument("--monitor-sharpness-tol", default=0.0,
                   type=_arg(float, lambda v: math.isfinite(v) and v >= 0, "a finite number >= 0"),
                   help="stop the sharpness power iteration once its relative residual is at most this (default 0: "
                        "always all 20 iterations, as the reference; e.g. 0.01 for speed)")
