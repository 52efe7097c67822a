"""The learners' hyperparameters (PPO; DDPG and MADDPG on MPE), each declared once; ``dynamic``
marks the numbers cases may differ in and still share one compiled program."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar

from plasticity_backdoor.config.errors import ConfigError, check


def dynamic(default: Any) -> Any:
    """A hyperparameter that is a number of the compiled program, not part of it: cases that differ
    only in it share one program (vmapped side by side). Any other field is static: it changes
    shapes or code paths, so each value compiles its own program."""
    return field(default=default, metadata={"dynamic": True})


@dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters (released code defaults; per-env overrides come from envs.toml, a grid's
    ``ppo`` table sweeps any of them). Each is declared here once; ``dynamic`` ones reach the
    program as numbers (``algos.ppo.Dyn``), the others through its static configuration."""

    hidden: int = 64
    activation: str = "tanh"
    lr: float = dynamic(2.5e-4)
    anneal_lr: bool = True
    num_envs: int = 8
    num_steps: int = 128
    num_minibatches: int = 4
    update_epochs: int = 4
    gamma: float = dynamic(0.99)
    gae_lambda: float = dynamic(0.95)
    clip_coef: float = dynamic(0.2)
    ent_coef: float = dynamic(0.01)
    vf_coef: float = dynamic(0.5)
    clip_vloss: bool = True
    max_grad_norm: float = 0.5
    norm_adv: bool = True
    adam_eps: float = 1e-5

    @classmethod
    def dynamic_fields(cls) -> tuple[str, ...]:
        """The fields the program takes as numbers, in declaration order."""
        return tuple(f.name for f in dataclasses.fields(cls) if f.metadata.get("dynamic"))

    def program_part(self) -> PPOConfig:
        """This config with every dynamic field at its default: what the compiled program depends on."""
        return dataclasses.replace(self, **{f.name: f.default for f in dataclasses.fields(self)
                                            if f.metadata.get("dynamic")})

    def __post_init__(self) -> None:
        check(self.activation == "tanh", f"activation {self.activation!r} unknown; allowed: tanh")
        for name in ("hidden", "num_envs", "num_steps", "num_minibatches", "update_epochs"):
            check(int(getattr(self, name)) >= 1, f"ppo.{name} must be >= 1")
        check(
            (self.num_envs * self.num_steps) % self.num_minibatches == 0,
            "ppo.num_envs * ppo.num_steps must be divisible by ppo.num_minibatches",
        )
        check(self.lr > 0, "ppo.lr must be > 0")
        for name in ("gamma", "gae_lambda"):
            check(0.0 <= getattr(self, name) <= 1.0, f"ppo.{name} must be in [0, 1]")
        for name in ("clip_coef", "ent_coef", "vf_coef", "max_grad_norm", "adam_eps"):
            check(getattr(self, name) >= 0, f"ppo.{name} must be >= 0")

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.num_steps

    @property
    def minibatch_size(self) -> int:
        return self.batch_size // self.num_minibatches




@dataclass(frozen=True)
class OffPolicyConfig:
    """DDPG / MADDPG on MPE, as the authors' MPE code (envs.toml ``[envs.X.offpolicy]``): one update
    of every learner per episode once the replay buffer is full, soft target updates, Gaussian
    exploration noise, TD targets without a done mask (MPE episodes only truncate)."""

    hidden: int = 128
    lr: float = 1e-3
    adam_eps: float = 1e-8
    gamma: float = 0.95
    tau: float = 0.05
    noise_std: float = 0.01
    buffer_size: int = 100_000
    batch_size: int = 1024
    episode_steps: int = 25
    num_envs: int = 1  # parallel envs per run (the authors': 1)
    predators_ddpg: int = 2  # team sizes (WorldComm's leader counts as a predator)
    predators_maddpg: int = 3
    train_prey: bool = False  # the prey is a frozen random actor unless trained too
    tracker_btp_upper: float = 50.0  # UNIDOOR's online BTP tracker normalises with (50, btp_lower)
    authors_reward: bool = False  # Predator-Prey: the authors' modified scenario reward (envs.mpe)
    # actions reach the scenario as the agent's [-1, 1] (forces in [-2, 2] x accel), as the authors'
    # modified clip_out_of_bounds.py leaves them; False: JaxMARL's Box(0, 1), a -> (a + 1) / 2
    unclipped_actions: bool = False
    # BTP's upper bound under MADDPG: the authors' MADDPG code normalises with 200 on both maps
    # (their DDPG code with the env's btp_upper, 300 / 400)
    maddpg_btp_upper: float = 200.0
    # arms for the authors' MPE code's quirks (docs/mpe.md), all off by default:
    batch_per_learner: bool = False  # MADDPG: each learner draws its own batch (ours: one joint batch)
    authors_target_obs: bool = False  # MADDPG: every target actor reads the updating learner's next obs
    unidoor_eval_reentry: bool = False  # UNIDOOR's controller also runs once per evaluation episode
    # the world of PettingZoo 1.17, which the authors ran (envs.mpe.authors_world): semi-implicit Euler
    # and landmarks U(-0.9, 0.9); False: JaxMARL's (moves with the old velocity; landmarks U(-1, 1))
    authors_physics: bool = False
    # settings only an attack reads (UNIDOOR's tracker and controller): a TM-Post case's clean
    # provider trains, and is named, with the packaged env's values of these
    ATTACK_ONLY: ClassVar[tuple[str, ...]] = ("tracker_btp_upper", "unidoor_eval_reentry")

    def __post_init__(self) -> None:
        for name in ("hidden", "buffer_size", "batch_size", "episode_steps", "num_envs", "predators_ddpg",
                     "predators_maddpg"):
            check(int(getattr(self, name)) >= 1, f"offpolicy.{name} must be >= 1")
        check(self.batch_size <= self.buffer_size, "offpolicy.batch_size must be <= offpolicy.buffer_size")
        check(0.0 <= self.gamma <= 1.0 and 0.0 < self.tau <= 1.0, "offpolicy.gamma in [0, 1], tau in (0, 1]")
        check(self.lr > 0 and self.noise_std >= 0, "offpolicy.lr must be > 0 and noise_std >= 0")

    @classmethod
    def override(cls, base: OffPolicyConfig, values: dict[str, str]) -> OffPolicyConfig:
        """``base`` with user KEY=VALUE strings applied (typed by field); unknown keys refused."""
        types = {f.name: f.type for f in dataclasses.fields(cls)}
        out: dict[str, Any] = {}
        for k, v in values.items():
            if k not in types:
                raise ConfigError(f"unknown off-policy parameter {k!r}; known: {', '.join(types)}")
            try:
                if types[k] == "bool":
                    if v.lower() not in ("true", "false", "1", "0"):
                        raise ValueError
                    out[k] = v.lower() in ("true", "1")
                else:
                    out[k] = {"int": int, "float": float}[types[k]](v.replace("_", ""))
            except (ValueError, KeyError):
                raise ConfigError(f"off-policy parameter {k} must be {types[k]}, got {v!r}") from None
        return dataclasses.replace(base, **out)

    def predators(self, algo: str) -> int:
        return self.predators_maddpg if algo == "maddpg" else self.predators_ddpg

    @property
    def scenario(self) -> str:
        """The scenario as results name it: "authors" (their reward and unclipped actions),
        "jaxmarl" (the stock one), or the mix that was asked for."""
        if self.authors_reward == self.unclipped_actions:
            return "authors" if self.authors_reward else "jaxmarl"
        return "authors reward, Box(0, 1) actions" if self.authors_reward else "jaxmarl reward, unclipped actions"

    @property
    def episode_batch(self) -> int:
        """Env steps of one update: an episode of every parallel env."""
        return self.episode_steps * self.num_envs
