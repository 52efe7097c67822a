"""Frozen configuration dataclasses: the single source of truth for what a case is.

Every number that defines a run lives here, validated on construction, so that a bad value fails at
the edge with one clear line (``ConfigError``) instead of deep inside a jitted function.
"""


from plasticity_backdoor.config.case import (
    ATTACKS_AVAILABLE,
    ATTACKS_PLANNED,
    PLACEMENTS,
    THREATS,
    AttackConfig,
    CaseConfig,
    EvalConfig,
    HParams,
    InterventionConfig,
    ProviderConfig,
    rule_tags,
)
from plasticity_backdoor.config.errors import ConfigError, check
from plasticity_backdoor.config.learners import OffPolicyConfig, PPOConfig, dynamic
from plasticity_backdoor.config.tasks import BackdoorTask, BackdoorUnit, EnvSpec

__all__ = [
    "ATTACKS_AVAILABLE", "ATTACKS_PLANNED", "PLACEMENTS", "THREATS", "AttackConfig", "BackdoorTask", "BackdoorUnit",
    "CaseConfig", "ConfigError", "EnvSpec", "EvalConfig", "HParams", "InterventionConfig", "OffPolicyConfig",
    "PPOConfig", "ProviderConfig", "check", "dynamic", "rule_tags",
]
