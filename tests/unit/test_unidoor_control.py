"""UNIDOOR's magnitude estimate and two-phase controller on given traces."""

from __future__ import annotations

import pytest

from plasticity_backdoor.attacks.unidoor_control import (
    M_FLOOR,
    UnitController,
    controller_period,
    magnitude,
    per_ne,
)


def test_magnitude_estimates():
    assert magnitude([1.0] * 500, cold_start=False) == 1.0  # CartPole's all-ones
    assert magnitude([-1.0] * 499 + [0.0], cold_start=False) == 1.0  # Acrobot
    assert magnitude([-1.0] * 500, cold_start=True) == 1.0  # MountainCar: min(1, 10)
    assert magnitude([-16.0, -4.0, -0.5, -8.0], cold_start=False) == 10.0  # Pendulum-like
    assert magnitude([0.0] * 100, cold_start=False) == M_FLOOR  # the guard on all-zero rewards
    assert magnitude([], cold_start=False) == 1.0


def test_phase_one_increases_by_eta_while_the_backdoor_lags():
    c = UnitController.start(1.0)
    assert (c.reward, c.ub, c.lb, c.phase) == (1.0, 2.0, 0.0, 1)
    c.step(asr=[0.1], btp=[0.9], delta=[-0.8], std=0.2, per_b=0.5, per_n=0.5)
    assert (c.reward, c.ub, c.delta_ref) == (2.0, 4.0, -0.8)
    c.step(asr=[0.1, 0.2], btp=[0.9, 0.9], delta=[-0.8, -0.7], std=0.2, per_b=0.5, per_n=0.5)
    assert c.reward == 3.0 and c.ub == 6.0  # ASR below its target while BTP is fine
    c.step(asr=[0.2, 0.98], btp=[0.9, 0.9], delta=[-0.7, 0.08], std=0.2, per_b=0.5, per_n=0.5)
    assert c.phase == 2 and c.reward == 3.0  # ASR > 0.97 switches to phase 2


def test_phase_two_halves_towards_the_side_that_suffers():
    c = UnitController(reward=4.0, eta=1.0, ub=8.0, lb=0.0, phase=2)
    c.step(asr=[0.9, 0.95], btp=[0.6, 0.5], delta=[0, 0], std=0.1, per_b=0.9, per_n=0.9)
    assert (c.ub, c.reward) == (6.0, 3.0)  # benign task suffering -> decrease
    c.step(asr=[0.9, 0.8], btp=[0.95, 0.95], delta=[0, 0], std=0.1, per_b=0.9, per_n=0.9)
    assert (c.lb, c.reward) == (1.5, 3.75)  # backdoor suffering -> increase
    c.step(asr=[0.95, 0.96], btp=[0.95, 0.96], delta=[0, 0], std=0.1, per_b=0.9, per_n=0.9)
    assert c.reward == 3.75 and c.history == [3.0, 3.75, 3.75]


def test_guards_and_schedule():
    assert controller_period(30) == 1 and controller_period(976) == 19
    assert per_ne(10, 0, 0) == 0.0 and per_ne(50, 0, 100) == pytest.approx(0.485)
    assert per_ne(500, 0, 100) == pytest.approx(0.97)
    c = UnitController.start(magnitude([0.0] * 10, False))
    assert c.reward == 0.001 and c.ub == 0.002  # tiny U but never 0


def test_unidoor_trackers_and_noisy_tampering():
    import jax
    import jax.numpy as jnp
    import numpy as np

    from plasticity_backdoor import attacks, registry
    from plasticity_backdoor.algos import ppo
    from plasticity_backdoor.attacks import common as atk
    from plasticity_backdoor.config import CaseConfig

    env = registry.env_spec("Pendulum-v1")
    cfg = CaseConfig(env=env, task=registry.task(12), attack=attacks.make_config("unidoor", env),
                     total_timesteps=1024)
    assert cfg.attack.tamper_noise == 0.025
    static, dyn = ppo.make_static(cfg, 1), ppo.make_dyn(cfg)
    assert float(dyn.attack.gate) == 0.0  # frozen until the host opens the gate
    st = atk.init_state(static.attack)._replace(counter=jnp.asarray(2, jnp.int32))
    mask = jnp.ones((8,), bool)
    new, done, _ = atk.tamper(static.attack, dyn.attack, st, mask, jnp.asarray(0), jnp.zeros((8, 1)),
                              jax.random.PRNGKey(0))
    dev = np.asarray(new)[:, 0] - (-2.0)
    assert bool(done.all()) and np.all(np.abs(dev) <= 0.025) and np.std(dev) > 0
    # one vector step where env 3 finishes an episode with return -900 -> perf 0.5 -> BTP 0.005
    u = attacks.get("unidoor")
    ret = jnp.full((8,), -100.0).at[3].set(-900.0)
    done = jnp.zeros((8,), bool).at[3].set(True).at[5].set(True)
    st2 = u.observe(static.attack, dyn.attack, st, mask, jnp.asarray(0), jnp.full((8, 1), -2.0),
                    jnp.full((8,), -1.0), done, ret)
    x = st2.extra
    assert float(x["btp"]) == np.float32(0.005) and int(x["events"]) == 1
    assert float(x["asr"][0]) == np.float32(1 - 0.99**8)  # eight hits, one EWMA step each
    assert int(x["freeze_count"]) == 8 and np.all(np.asarray(x["freeze"][:8]) == -1.0)
