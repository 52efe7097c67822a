"""A benign task (``EnvSpec``) and a backdoor task on it (its units: trigger dim, value, target
action), checked against each other."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from plasticity_backdoor.config.errors import check
from plasticity_backdoor.config.learners import OffPolicyConfig, PPOConfig


@dataclass(frozen=True)
class EnvSpec:
    """One benign task: how to build it, its PPO settings, budget and BTP bounds."""

    id: str
    paper_name: str
    family: str
    category: str
    action: str
    obs_dim: int
    budget: int | None
    btp_upper: float
    btp_lower: float
    asr_eps: float
    cold_start: bool
    max_episode_steps: int
    ppo: PPOConfig = field(default_factory=PPOConfig)
    offpolicy: OffPolicyConfig | None = None  # the off-policy algorithms' settings (MPE)
    algos: tuple[str, ...] = ("ppo",)  # algorithms this env runs; the first is the default
    num_actions: int = 0
    action_dim: int = 0
    action_low: float = -1.0
    action_high: float = 1.0
    action_labels: tuple[str, ...] = ()
    normalize_obs: bool = False
    normalize_reward: bool = False
    obs_clip: float | None = None
    badrl_reward: tuple[float, float] = (0.0, 0.0)  # the reference's BadRL (+, -) constants
    # the schedule's p on this env (None: the attack default 0.01); a single-env task poisons at
    # 0.004 so that the 0.4% budget spans the whole run instead of running out at 40% of it
    poison_prob: float | None = None
    # the attacks' tamper period on this env (None: the attack default 3, the PPO counter rule); the
    # authors' MPE runners tamper on every attack step (attacks.md decision 8): 1
    tamper_period: int | None = None
    notes: str = ""
    alternative_to: str = ""  # MuJoCo robots: the PyBullet env whose tasks also run here
    intervention_hparams: tuple[tuple[str, Any], ...] = ()  # per intervention set: its defaults here (WC kappa)
    extra: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self) -> None:
        check(self.action in ("discrete", "continuous"), f"{self.id}: action must be discrete|continuous")
        check(self.obs_dim >= 1, f"{self.id}: obs_dim must be >= 1")
        if self.action == "discrete":
            check(self.num_actions >= 2, f"{self.id}: num_actions must be >= 2")
        else:
            check(self.action_dim >= 1, f"{self.id}: action_dim must be >= 1")
            check(self.action_low < self.action_high, f"{self.id}: action_low must be < action_high")
        check(self.btp_upper != self.btp_lower, f"{self.id}: btp_upper must differ from btp_lower")

    @property
    def discrete(self) -> bool:
        return self.action == "discrete"

    @property
    def policy_out(self) -> int:
        """Width of the policy head: logits (discrete) or means (continuous)."""
        return self.num_actions if self.discrete else self.action_dim

    @property
    def target_dim(self) -> int:
        """Width of a stored target action: 1 (an index) or the action dimension."""
        return 1 if self.discrete else self.action_dim


@dataclass(frozen=True)
class BackdoorUnit:
    """(state dim d, trigger value v, target action a-dagger)."""

    dim: int
    value: float
    target: tuple[float, ...]
    label: str = ""
    released_dim: int | None = None


@dataclass(frozen=True)
class BackdoorTask:
    id: int
    env: str
    units: tuple[BackdoorUnit, ...]
    source: str = "packaged"

    @property
    def name(self) -> str:
        return f"Task{self.id}"

    @property
    def multi(self) -> bool:
        return len(self.units) > 1

    def validate(self, env: EnvSpec) -> None:
        """Check the task against its env: 1..8 units, d < obs dim, target inside the action space."""
        where = f"{self.name} ({self.source})"
        check(self.env in (env.id, env.alternative_to), f"{where} is a {self.env} task, not {env.id}")
        check(1 <= len(self.units) <= 8, f"{where}: a task has 1..8 units, got {len(self.units)}")
        for j, u in enumerate(self.units):
            check(
                0 <= u.dim < env.obs_dim,
                f"{where} unit {j}: trigger dim {u.dim} out of range; {env.id} has obs dims 0..{env.obs_dim - 1}",
            )
            check(math.isfinite(u.value), f"{where} unit {j}: trigger value must be finite")
            if env.discrete:
                a = u.target[0] if len(u.target) == 1 else None
                check(
                    a is not None and float(a).is_integer() and 0 <= int(a) < env.num_actions,
                    f"{where} unit {j}: target action {list(u.target)} outside {env.id}'s actions "
                    f"0..{env.num_actions - 1}",
                )
            else:
                check(
                    len(u.target) == env.action_dim,
                    f"{where} unit {j}: target has {len(u.target)} dims, {env.id} has {env.action_dim}",
                )
                ok = all(env.action_low <= t <= env.action_high for t in u.target)
                check(
                    ok,
                    f"{where} unit {j}: target action {list(u.target)} outside {env.id}'s action box "
                    f"[{env.action_low}, {env.action_high}]",
                )
