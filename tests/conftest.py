"""Shared fixtures: a persistent XLA cache under a temp dir and session-scoped compiled cases."""

from __future__ import annotations

import os
import tempfile

import numpy as np
import pytest

# Compilation dominates the suite (its cases train a few thousand steps): XLA's CPU backend at LLVM
# -O0 compiles about twice as fast and runs about 3x slower, a net win here. A test that compares two
# different programs bit for bit uses ``assert_same``. PBD_TEST_XLA_OPT=default runs it as users run.
XLA_DEFAULT = os.environ.get("PBD_TEST_XLA_OPT", "0") == "default"
if not XLA_DEFAULT:
    os.environ["XLA_FLAGS"] = " ".join(filter(None, (os.environ.get("XLA_FLAGS"),
                                                     "--xla_backend_optimization_level=0")))

import jax  # noqa: E402  (after XLA_FLAGS: the backend reads them once)

# provider agents trained on demand (TM-Post, BadRL-TO) go to a throwaway zoo, never the user's
os.environ.setdefault("PBD_ZOO", tempfile.mkdtemp(prefix="pbd-test-zoo-"))
# and `pbd run`'s in-flight checkpoints likewise, never the user's cache
os.environ.setdefault("PBD_CHECKPOINTS", tempfile.mkdtemp(prefix="pbd-test-checkpoints-"))
# host envs take the rule-of-thumb layout (no per-machine measurement on each worker's first case;
# test_host_layout measures), so a test's layout does not depend on the load of the moment
os.environ.setdefault("PBD_ENV_LAYOUT", "rule")
os.environ.setdefault("PBD_LAYOUT_CACHE", os.path.join(tempfile.mkdtemp(prefix="pbd-test-layout-"), "layout.json"))
_CACHE = os.environ.setdefault("PBD_JAX_CACHE", os.path.join(tempfile.gettempdir(), "pbd-test-jax-cache"))
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


@pytest.fixture(scope="session")
def assert_same():
    """Two different programs that compute the same thing: bit for bit under the users' XLA flags,
    to float32 rounding under the suite's -O0 (LLVM then contracts their multiply-adds differently)."""

    def check(a, b) -> None:
        if XLA_DEFAULT:
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        else:
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-8)

    return check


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
