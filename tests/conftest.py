"""Shared fixtures: a persistent XLA cache under a temp dir and session-scoped compiled cases."""

from __future__ import annotations

import os
import tempfile

import jax
import pytest

# provider agents trained on demand (TM-Post, BadRL-TO) go to a throwaway zoo, never the user's
os.environ.setdefault("PBD_ZOO", tempfile.mkdtemp(prefix="pbd-test-zoo-"))
_CACHE = os.environ.setdefault("PBD_JAX_CACHE", os.path.join(tempfile.gettempdir(), "pbd-test-jax-cache"))
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


@pytest.fixture(scope="session")
def cartpole():
    from plasticity_backdoor import registry

    return registry.env_spec("CartPole-v1")


@pytest.fixture(scope="session")
def small_case_factory(cartpole):
    """Build small CartPole cases that share compiled functions across tests."""
    from plasticity_backdoor import registry
    from plasticity_backdoor.config import AttackConfig, CaseConfig, EvalConfig

    def make(attack: str = "trojdrl", task: int = 0, timesteps: int = 40_960, eval_steps: int = 400,
             **attack_kw):
        return CaseConfig(env=cartpole, task=registry.task(task),
                          attack=AttackConfig(name=attack, **attack_kw), total_timesteps=timesteps,
                          eval=EvalConfig(steps=eval_steps, min_asr_samples=0))

    return make
