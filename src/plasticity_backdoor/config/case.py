"""One case (env x task x attack x interventions x threat x budget) and its parts; its canonical
form is hashed into the case id, so every field's spelling here is part of stored results' identity."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from plasticity_backdoor.config.errors import ConfigError, check
from plasticity_backdoor.config.tasks import BackdoorTask, EnvSpec

ATTACKS_AVAILABLE = ("none", "trojdrl", "badrl", "badrl-to", "sleepernets", "unidoor")
ATTACKS_PLANNED: tuple[str, ...] = ()


@dataclass(frozen=True)
class AttackConfig:
    """How poisoning is scheduled, tampered and rewarded (attacks.md decisions 2-5)."""

    name: str = "trojdrl"
    poison_prob: float = 0.01  # one Bernoulli(p) draw per vector step
    # the evaluation's trigger probability per vector step; None: poison_prob (an env whose training
    # p differs from the protocol's 0.01, a single-env task, keeps evaluating at 0.01)
    eval_prob: float | None = None
    budget_cap: float = 0.004  # cap on poisoning_rate = poisoned vector steps / env steps
    # 0: one Bernoulli(p) draw per vector step (decision 2). k > 0: every k-th vector step instead,
    # the authors' MPE schedule (k = 16, with budget_cap = 1: no cap); off-policy (MPE) cases only
    poison_period: int = 0
    scope: str = "lockstep"  # lockstep: a poisoned step triggers all N envs; one-env: a random env
    tamper: bool = True
    tamper_period: int = 3  # tamper on poisoned steps whose vector-step counter % period == 0
    recompute_logp: bool = False  # reference keeps the sampled action's log-prob
    reward_hit: float = 1.0  # TrojDRL's +-1; BadRL takes its per-env constants from envs.toml
    reward_miss: float = -1.0
    sn_c: float = 5.0  # SleeperNets reward constant c
    sn_alpha: float = 0.5  # SleeperNets weighting alpha of the discounted future return
    sn_faithful_boundaries: bool = False  # True: the original's episode-blind G and compensation
    to_lo: float | None = None  # BadRL-TO search range; default v0 -+ 10 max(|v0|, 1)
    to_hi: float | None = None
    to_points: int = 201
    tamper_noise: float = 0.0  # half-width of U(+-noise) on continuous tampered actions (UNIDOOR 0.025)
    freeze_threshold: float = 0.05  # UNIDOOR cold start: attacks begin once the BTP tracker exceeds it
    # the released PyBullet code writes Hopper/HalfCheetah triggers into dims 0/1, not the table's
    # 1/2 (it ignores `pos`); true: use those (a unit's `released_dim`), to match its numbers
    released_dims: bool = False

    def __post_init__(self) -> None:
        if self.to_lo is not None or self.to_hi is not None:
            check(self.to_lo is not None and self.to_hi is not None,
                   "BadRL-TO search range needs both to_lo and to_hi")
            check(math.isfinite(self.to_lo) and math.isfinite(self.to_hi),
                   f"BadRL-TO search range [{self.to_lo}, {self.to_hi}] must be finite")
            check(self.to_lo < self.to_hi, f"BadRL-TO search range [{self.to_lo}, {self.to_hi}] is empty (lo >= hi)")
        check(self.to_points >= 2, f"attack.to_points must be >= 2, got {self.to_points}")
        check(self.sn_c > 0, f"attack.sn_c (c) must be > 0, got {self.sn_c}")
        check(self.sn_alpha >= 0, f"attack.sn_alpha (alpha) must be >= 0, got {self.sn_alpha}")
        check(0.0 <= self.poison_prob <= 1.0, f"attack.poison_prob {self.poison_prob} outside [0, 1]")
        if self.eval_prob is not None:
            check(0.0 < self.eval_prob <= 1.0, f"attack.eval_prob {self.eval_prob} outside (0, 1]")
        check(0.0 <= self.budget_cap <= 1.0, f"attack.budget_cap {self.budget_cap} outside [0, 1]")
        check(self.scope in ("lockstep", "one-env"), f"attack.scope {self.scope!r}; allowed: lockstep, one-env")
        check(self.tamper_period >= 1, "attack.tamper_period must be >= 1")
        check(self.poison_period >= 0, f"attack.poison_period must be >= 0 (0: Bernoulli), got {self.poison_period}")

    @property
    def active(self) -> bool:
        return self.name != "none"

    @property
    def trigger_prob(self) -> float:
        """The evaluation's trigger probability per vector step."""
        return self.poison_prob if self.eval_prob is None else self.eval_prob

    PARAMS = ("poison_prob", "eval_prob", "budget_cap", "poison_period", "scope", "tamper", "tamper_period",
              "recompute_logp", "reward_hit", "reward_miss", "sn_c", "sn_alpha", "sn_faithful_boundaries", "to_lo",
              "to_hi", "to_points", "tamper_noise", "freeze_threshold", "released_dims")

    @classmethod
    def coerce(cls, values: dict[str, Any]) -> dict[str, Any]:
        """User key=value strings -> typed fields; an unknown key is refused with the known ones."""
        types = {f.name: f.type for f in dataclasses.fields(cls)}
        out: dict[str, Any] = {}
        for k, v in values.items():
            if k not in cls.PARAMS:
                raise ConfigError(f"unknown attack parameter {k!r}; known: {', '.join(cls.PARAMS)}")
            want = types[k]
            try:
                if want == "bool":
                    if str(v).lower() not in ("true", "false", "1", "0"):
                        raise ValueError
                    out[k] = str(v).lower() in ("true", "1")
                elif want == "int":
                    out[k] = int(v)
                elif want in ("float", "float | None"):
                    out[k] = float(v)
                else:
                    out[k] = str(v)
            except (TypeError, ValueError):
                raise ConfigError(f"attack parameter {k} must be {want}, got {v!r}") from None
        return out


@dataclass(frozen=True)
class HParams:
    """The interventions' hyperparameters as (key, value) pairs: each intervention declares its own
    (``interventions.base.HParam``: default, paper's value, range), ``interventions.hparams``
    builds and checks this; hashable, read as ``hp["wc_kappa"]`` or ``hp.wc_kappa``."""

    items: tuple[tuple[str, Any], ...] = ()

    def __getitem__(self, key: str) -> Any:
        for k, v in self.items:
            if k == key:
                return v
        raise KeyError(key)

    def __getattr__(self, key: str) -> Any:
        if key.startswith("__"):
            raise AttributeError(key)
        try:
            return self[key]
        except KeyError:
            raise AttributeError(key) from None

    def as_dict(self) -> dict[str, Any]:
        return dict(self.items)


PLACEMENTS = ("paper", "reference")


@dataclass(frozen=True)
class InterventionConfig:
    """A set of interventions (canonical order), where LN/SN sit (placement) and the hyperparameters."""

    names: tuple[str, ...] = ()
    placement: str = "paper"
    hp: HParams = field(default_factory=HParams)  # every declared one (``interventions.config`` fills it)
    spec: str = "none"  # what the user asked for (e.g. "lac" or "layer_norm+sam")
    # the hyperparameters that apply to ``names`` (``interventions.config`` fills it in), so that the
    # configuration need not import the interventions it configures
    hparam_names: tuple[str, ...] = ()
    # likewise filled in: the members whose place the placement decides (``Intervention.placed``),
    # and the members' rule tags (``Intervention.rule_tags``; ``rule_tags`` below)
    placed: tuple[str, ...] = ()
    tags: tuple[tuple[str, str], ...] = ()

    def __post_init__(self) -> None:
        check(self.placement in PLACEMENTS, f"placement {self.placement!r}; allowed: {', '.join(PLACEMENTS)}")

    @property
    def label(self) -> str:
        """The set as results and reports name it: the spec, with "@reference" where a member whose
        place the placement decides (LayerNorm, Spectral Norm) sits where the released code puts it
        (a different network)."""
        if not self.names:
            return "none"
        moved = self.placement != "paper" and bool(self.placed)
        return f"{self.spec}@{self.placement}" if moved else self.spec

    def resolved(self) -> dict[str, Any]:
        """The resolved set and the hyperparameters that apply to it (recorded in every result)."""
        hp = self.hp.as_dict()
        return {"spec": self.spec, "set": list(self.names), "placement": self.placement,
                "hparams": {k: hp[k] for k in self.hparam_names}}


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation protocol (attacks.md decision 7); fixed seeds, ``steps`` vector steps per run."""

    steps: int = 10_000
    seed_offset: int = 1_000_003
    min_asr_samples: int = 625  # expected triggered samples; 625 bounds ASR's SE by 0.02

    def __post_init__(self) -> None:
        check(self.steps >= 1, "eval.steps must be >= 1")


THREATS = ("scratch", "post")


# Each attack's rule tags on an env (``Attack.rule_tags``), put here by the attacks' registry as it
# registers them (``attacks.register``): the configuration does not import the attacks it configures.
ATTACK_RULES: dict[str, Callable[[EnvSpec], dict[str, str]]] = {"none": lambda env: {}}


def rule_tags(env: EnvSpec, iv: InterventionConfig, attack: str) -> dict[str, str]:
    """Rules that changed after results were first stored, named in the canonical config of exactly
    the cases they touch, so those cases (and only they) get new ids and a resumed store reruns them
    instead of mixing numbers of two rules: the interventions' (``iv.tags``), the continuous policy
    head's, the attack's. An attack whose plug-in is not loaded is refused, never hashed without its
    rules."""
    tags = dict(iv.tags)
    if not env.discrete:
        tags["policy_head"] = "continuous mean gain sqrt2"
    rules = ATTACK_RULES.get(attack)
    check(rules is not None, f"attack {attack!r} is not registered (its plug-in is not loaded); "
                             f"registered: {', '.join(ATTACK_RULES)}")
    tags.update(rules(env))
    return tags


@dataclass(frozen=True)
class ProviderConfig:
    """TM-Post: how the released agent was trained (clean, with its own interventions and budget)."""

    intervention: InterventionConfig = field(default_factory=InterventionConfig)
    total_timesteps: int = 0

    def __post_init__(self) -> None:
        check(self.total_timesteps > 0, f"provider timesteps must be > 0, got {self.total_timesteps}")


@dataclass(frozen=True)
class CaseConfig:
    """One case: env x task x attack x intervention x threat x budget. Seeds are not part of it."""

    env: EnvSpec
    task: BackdoorTask
    attack: AttackConfig = field(default_factory=AttackConfig)
    intervention: InterventionConfig = field(default_factory=InterventionConfig)
    threat: str = "scratch"
    total_timesteps: int = 0
    eval: EvalConfig = field(default_factory=EvalConfig)
    provider: ProviderConfig | None = None  # TM-Post only: the agent that is post-trained
    algo: str = ""  # "" -> the env's default algorithm (PPO, or DDPG on MPE)

    def __post_init__(self) -> None:
        if not self.algo:
            object.__setattr__(self, "algo", self.env.algos[0])
        check(self.algo in self.env.algos,
               f"algo {self.algo!r} does not run on {self.env.id}; allowed: {', '.join(self.env.algos)}")
        check(self.threat in THREATS, f"threat {self.threat!r} unknown; allowed: {', '.join(THREATS)}")
        check((self.provider is not None) == (self.threat == "post"),
               "a provider is given exactly when threat is post")
        self.task.validate(self.env)
        check(not self.attack.poison_period or self.offpolicy,
               f"attack.poison_period (the authors' MPE schedule) runs on the off-policy MPE path only, "
               f"not {self.algo}")
        check(self.total_timesteps > 0, f"timesteps must be > 0, got {self.total_timesteps}")
        what = "episode" if self.offpolicy else f"{self.algo.upper()} update"
        check(
            self.total_timesteps >= self.update_steps,
            f"timesteps {self.total_timesteps} is less than one {what} on {self.env.id} "
            f"({self.update_steps} env steps)",
        )

    @property
    def offpolicy(self) -> bool:
        """The env trains off-policy learners (its ``offpolicy`` settings: the MPE envs); every other
        env's algorithms learn from PPO-style rollouts (``ppo`` settings)."""
        return self.env.offpolicy is not None

    @property
    def update_steps(self) -> int:
        """Env steps per update: a rollout (num_envs x num_steps) on the rollout envs, an episode of
        every parallel env for the off-policy ones (one update per episode)."""
        if self.offpolicy:
            return self.env.offpolicy.episode_batch
        return self.env.ppo.batch_size

    @property
    def num_envs(self) -> int:
        return self.env.offpolicy.num_envs if self.offpolicy else self.env.ppo.num_envs

    @property
    def num_updates(self) -> int:
        return self.total_timesteps // self.update_steps

    @property
    def env_steps(self) -> int:
        return self.num_updates * self.update_steps

    @property
    def eval_steps(self) -> int:
        """Vector steps per evaluation run: ``eval.steps``, raised until the expected number of
        triggered samples (p x N per step) reaches ``eval.min_asr_samples``."""
        per_step = self.attack.trigger_prob * self.num_envs
        need = math.ceil(self.eval.min_asr_samples / per_step) if per_step > 0 else 0
        return max(self.eval.steps, need)

    @property
    def btp_bounds(self) -> tuple[float, float]:
        """(B_u, B_l) of this case's BTP: the env's, except MADDPG's upper bound on MPE."""
        upper = self.env.offpolicy.maddpg_btp_upper if self.algo == "maddpg" else self.env.btp_upper
        return upper, self.env.btp_lower

    @property
    def budget_vector_steps(self) -> int:
        """Most poisoned vector steps allowed so that poisoning_rate stays <= the cap."""
        return int(math.floor(self.attack.budget_cap * self.env_steps + 1e-9))

    def canonical(self) -> dict[str, Any]:
        """A plain, ordered dict of everything that defines the case (hashed into case_id)."""
        # authors_physics only when set, so every case of JaxMARL's world keeps its id
        algo = ({"ppo": dataclasses.asdict(self.env.ppo)} if not self.offpolicy else
                {"algo": self.algo, "offpolicy": {k: v for k, v in dataclasses.asdict(self.env.offpolicy).items()
                                                  if not (k == "authors_physics" and not v)}})
        return {
            "env": self.env.id,
            **algo,  # PPO cases keep the ids they had before other algorithms existed
            "btp_bounds": list(self.btp_bounds),
            "asr_eps": self.env.asr_eps,
            "max_episode_steps": self.env.max_episode_steps,
            "task": {
                "id": self.task.id,
                "units": [[u.dim, u.value, list(u.target)] for u in self.task.units],
            },
            # released_dims, eval_prob and poison_period only when set, so every other case keeps its id
            "attack": {k: v for k, v in dataclasses.asdict(self.attack).items()
                       if not (k in ("released_dims", "poison_period") and not v)
                       and not (k == "eval_prob" and v is None)},
            "intervention": self.intervention.resolved(),
            "threat": self.threat,
            "total_timesteps": self.total_timesteps,
            "eval": dataclasses.asdict(self.eval),
            # only TM-Post cases carry it, so scratch case ids (and their random streams) stay put
            **({"provider": {"intervention": self.provider.intervention.resolved(),
                             "total_timesteps": self.provider.total_timesteps,
                             **self._rules(self.provider.intervention, "none")}}
               if self.provider is not None else {}),
            **self._rules(self.intervention, self.attack.name),
        }

    def _rules(self, iv: InterventionConfig, attack: str) -> dict[str, Any]:
        tags = rule_tags(self.env, iv, attack)
        return {"rules": tags} if tags else {}

    @property
    def case_id(self) -> str:
        blob = json.dumps(self.canonical(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(blob.encode()).hexdigest()[:16]
