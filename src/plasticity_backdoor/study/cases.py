"""The one case builder: a case asked for by name (``CaseRequest``: from the CLI's flags, a grid's
part, a script) becomes a validated ``CaseConfig`` here, on one path, whichever way it arrives:
the env's defaults under the user's values, the task on its env, the provider of a TM-Post case
able to carry the adversary's network, attack parameters the algorithm can take, and the
algorithm able to run the case. Every refusal is one line (``ConfigError``) before anything runs.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from plasticity_backdoor import algos, attacks, interventions, plugins, registry
from plasticity_backdoor.algos import ALGORITHMS
from plasticity_backdoor.config import (
    ATTACKS_PLANNED,
    THREATS,
    AttackConfig,
    CaseConfig,
    ConfigError,
    EnvSpec,
    EvalConfig,
    InterventionConfig,
    OffPolicyConfig,
    ProviderConfig,
)
from plasticity_backdoor.nets import NetConfig, arch_mismatch

PPO_ONLY_PARAMS = ("recompute_logp", "sn_faithful_boundaries")  # they act on log-probs or rollouts


class Unsupported(ConfigError):
    """A well-formed case its algorithm cannot run yet (a grid skips it; a run refuses it)."""


@dataclass(frozen=True)
class CaseRequest:
    """A case by name, as a user gives it. ``hparams``: intervention hyperparameters over the env's
    defaults; ``attack_params``: attack parameters (``AttackConfig``'s fields, typed: see
    ``AttackConfig.coerce``) over the attack's; ``offpolicy``: DDPG/MADDPG settings over the env's
    (strings, as on the command line). The budget is ``timesteps`` as given, else ``fraction`` of
    the env's."""

    env: str
    task: int | None
    attack: str = "none"
    intervention: str = "none"
    placement: str = "paper"
    hparams: Mapping[str, Any] = field(default_factory=dict)
    threat: str = "scratch"
    algo: str = ""
    timesteps: int | None = None
    fraction: float = 1.0
    attack_params: Mapping[str, Any] = field(default_factory=dict)
    provider_intervention: str | None = None
    provider_timesteps: int | None = None
    post_timesteps: int | None = None
    eval_steps: int | None = None
    offpolicy: Mapping[str, str] = field(default_factory=dict)
    tasks_files: tuple[str, ...] = ()


FRACTION_ALLOWED = "a number in (0, 1]: the share of the env's paper budget; a bigger budget is --timesteps N"


def check_fraction(value: Any) -> float:
    """A budget fraction in (0, 1], or one line saying what is allowed: the one rule of ``pbd run
    --scale``, ``pbd zoo train --scale``, ``pbd study --budget-fraction``, the grids and the API (a
    budget above the paper's is named as timesteps, never as a scale above 1)."""
    ok = isinstance(value, int | float) and not isinstance(value, bool) and 0 < value <= 1
    if not ok:
        raise ConfigError(f"must be {FRACTION_ALLOWED}, got {value!r}")
    return float(value)


def check_choice(kind: str, value: str, available: tuple[str, ...] | list[str],
                 planned: tuple[str, ...] | list[str] = ()) -> None:
    """Refuse a name that is not one of ``available`` in one line (saying which are coming)."""
    if value in available:
        return
    if value in planned:
        raise ConfigError(f"{kind} {value!r} is not available yet; available: {', '.join(available)}")
    known = list(available) + list(planned)
    raise ConfigError(f"unknown {kind} {value!r}; known: {', '.join(known)} "
                      f"(available now: {', '.join(available)})")


def intervention(env: EnvSpec | None, spec: str, placement: str = "paper",
                 hparams: Mapping[str, Any] | None = None) -> InterventionConfig:
    """An intervention set with the env's defaults under the given hyperparameters; a
    hyperparameter that does not apply to the set is refused."""
    given = dict(hparams or {})
    defaults = interventions.env_hparams(env, spec) if env is not None else {}
    iv = interventions.config(spec, placement, interventions.hparams({**defaults, **given}))
    unused = sorted(set(given) - set(interventions.hparams_of(iv.names)))
    if unused:
        raise ConfigError(f"hyperparameter {unused[0]!r} does not apply to intervention {iv.label!r}; "
                          f"it applies: {', '.join(interventions.hparams_of(iv.names)) or 'none'}")
    return iv


def provider(env: EnvSpec, adversary: InterventionConfig, spec: str | None, total: int) -> ProviderConfig:
    """TM-Post's provider: its intervention (default the adversary's) on the same placement and
    hyperparameters; refused when its network can't carry the adversary's (LN/SN differ)."""
    spec = spec if spec is not None else adversary.spec
    try:
        # the env's defaults for the provider's own interventions, where the user left the default
        base = interventions.hparams()
        env_hp = {k: v for k, v in interventions.env_hparams(env, spec).items() if adversary.hp[k] == base[k]}
        hp = interventions.hparams({**adversary.hp.as_dict(), **env_hp})
        iv = interventions.config(spec, adversary.placement, hp)
    except ConfigError as e:
        raise ConfigError(f"--provider-intervention: {e}") from None
    shape = {"obs_dim": env.obs_dim, "policy_out": env.policy_out, "continuous": not env.discrete,
             "hidden": env.ppo.hidden}
    why = arch_mismatch(NetConfig(**shape, **interventions.net_flags(iv)),
                        NetConfig(**shape, **interventions.net_flags(adversary)))
    if why:
        raise ConfigError(f"provider {iv.label!r} vs adversary {adversary.label!r}: {why}")
    return ProviderConfig(intervention=iv, total_timesteps=total)


def case(env: EnvSpec, task: Any, attack: AttackConfig, iv: InterventionConfig, total: int, *,
         threat: str = "scratch", eval: EvalConfig | None = None, provider: ProviderConfig | None = None,
         algo: str = "") -> CaseConfig:
    """The case from parts already resolved, checked against its algorithm: attack parameters
    only PPO takes, and whatever the algorithm cannot run yet (``Unsupported``)."""
    name = algo or env.algos[0]
    if name != "ppo":
        ppo_only = [k for k in PPO_ONLY_PARAMS if getattr(attack, k)]
        if ppo_only:
            raise ConfigError(f"attack parameter {ppo_only[0]} applies to PPO only (it acts on log-probs or "
                              f"rollouts); {env.id} trains with {name}")
    cfg = CaseConfig(env=env, task=task, attack=attack, intervention=iv, threat=threat, total_timesteps=total,
                     eval=eval if eval is not None else EvalConfig(), provider=provider, algo=algo)
    why = algos.get(cfg.algo).unsupported(cfg)
    if why is not None:
        raise Unsupported(why)
    return cfg


def provider_case(env: EnvSpec, iv: InterventionConfig, total_timesteps: int, algo: str = "") -> CaseConfig:
    """The clean training run a provider performs; its case_id is the provider id. The task only
    fixes which trigger the release evaluation probes (the env's first task); it doesn't touch training."""
    first = min(t.id for t in registry.tasks().values() if t.env in (env.id, env.alternative_to))
    own = registry.envs().get(env.id)
    if env.offpolicy is not None and own is not None and own.offpolicy is not None:
        # what only the attack reads is not the provider's: --op unidoor_eval_reentry names no new one
        env = dataclasses.replace(env, offpolicy=dataclasses.replace(
            env.offpolicy, **{k: getattr(own.offpolicy, k) for k in OffPolicyConfig.ATTACK_ONLY}))
    return CaseConfig(env=env, task=registry.task(first), attack=attacks.make_config("none", env),
                      intervention=iv, total_timesteps=total_timesteps, algo=algo)


def budget(env: EnvSpec, algo: str, fraction: float) -> int:
    """``fraction`` of the env's budget, at least one update of ``algo``."""
    return max(algos.get(algo or env.algos[0]).budget_unit(env), round(env.budget * fraction))


def build(req: CaseRequest) -> CaseConfig:
    """Validate a request and build its case, before anything runs or is written."""
    env = registry.env_spec(req.env)
    if req.algo and req.algo not in ALGORITHMS:
        raise ConfigError(f"unknown algo {req.algo!r}; known: {', '.join(ALGORITHMS)} "
                          f"({env.id} runs {', '.join(env.algos)})")
    if req.offpolicy:
        if env.offpolicy is None:
            raise ConfigError(f"--op applies to off-policy envs (MPE); {env.id} trains with PPO")
        env = dataclasses.replace(env, offpolicy=OffPolicyConfig.override(env.offpolicy, dict(req.offpolicy)))
    check_choice("threat", req.threat, THREATS)
    if req.threat != "post":
        for opt in ("provider_intervention", "provider_timesteps", "post_timesteps"):
            if getattr(req, opt) is not None:
                raise ConfigError(f"--{opt.replace('_', '-')} applies to --threat post only")
    if req.attack not in attacks.names():
        plugins.load()  # a user's attack registers when its module is imported
    check_choice("attack", req.attack, attacks.names(), ATTACKS_PLANNED)
    iv = intervention(env, req.intervention, req.placement, req.hparams)
    registry.require_runnable(env)
    tasks = registry.tasks(tuple(req.tasks_files))
    own = (env.id, env.alternative_to)
    mine = lambda: ", ".join(map(str, sorted(t.id for t in tasks.values() if t.env in own)))  # noqa: E731
    if req.task is None:
        raise ConfigError(f"--task is required; tasks for {env.id}: {mine()}")
    task = registry.task(req.task, tuple(req.tasks_files))
    if task.env not in own:
        raise ConfigError(f"task {task.id} is a {task.env} task, not {env.id}; tasks for {env.id}: {mine()}")
    if req.timesteps is None:
        try:
            check_fraction(req.fraction)
        except ConfigError as e:
            raise ConfigError(f"fraction {e}") from None
    total = req.timesteps if req.timesteps is not None else max(1, round(env.budget * req.fraction))
    attack = attacks.make_config(req.attack, env, **dict(req.attack_params))
    # an explicit evaluation length is taken as given (the reported asr_se says what it bought)
    ev = EvalConfig(steps=req.eval_steps, min_asr_samples=0) if req.eval_steps else EvalConfig()
    if req.eval_steps and req.attack != "none" and attack.trigger_prob == 0:
        raise ConfigError(f"--eval-steps {req.eval_steps}: this attack's evaluation triggers with probability 0 "
                          "(poison_prob 0 and no eval_prob), so no evaluation length gives an ASR; "
                          "set eval_prob in (0, 1]")
    prov = None
    if req.threat == "post":
        prov = provider(env, iv, req.provider_intervention, req.provider_timesteps or total)
        total = req.post_timesteps or total
    return case(env, task, attack, iv, total, threat=req.threat, eval=ev, provider=prov, algo=req.algo)
