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
    assert float(x["asr"][0]) == pytest.approx(1 - 0.99**8, rel=1e-6)  # eight hits, one EWMA step each
    assert int(x["freeze_count"]) == 8 and np.all(np.asarray(x["freeze"][:8]) == -1.0)


def _unidoor_case(task=12, cold=False):
    from plasticity_backdoor import attacks, registry
    from plasticity_backdoor.algos import ppo
    from plasticity_backdoor.config import CaseConfig

    env = registry.env_spec("Pendulum-v1")
    if cold:
        import dataclasses

        env = dataclasses.replace(env, cold_start=True)
    cfg = CaseConfig(env=env, task=registry.task(task), attack=attacks.make_config("unidoor", env),
                     total_timesteps=1024 * 100)
    return cfg, ppo.make_static(cfg, 1), ppo.make_dyn(cfg)


def test_magnitude_sees_every_freeze_reward_not_the_last_65536():
    """81,920 freeze rewards (more than the old 65,536-entry ring): the first 30,000 at -150, the
    rest at -0.3. M over the whole phase is 100 (P25 = -150); the last 65,536 alone would give 0.1."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from plasticity_backdoor import attacks
    from plasticity_backdoor.attacks import common as atk
    from plasticity_backdoor.attacks.unidoor import UnidoorHost, freeze_capacity

    cfg, static, dyn = _unidoor_case()
    a, n, t = static.attack, static.ppo.num_envs, static.ppo.num_steps
    assert freeze_capacity(a) == t * n == 1024
    chunks = 80
    stream = np.full(chunks * t * n, -0.3, np.float32)
    stream[:30_000] = -150.0
    u = attacks.get("unidoor")
    no = jnp.zeros((n,), bool)

    @jax.jit
    def chunk(st, rewards, done):
        def step(st, xs):
            r, d = xs
            return u.observe(a, dyn.attack, st, no, jnp.asarray(0), jnp.zeros((n, 1)), r, d,
                             jnp.full((n,), -800.0)), None
        return jax.lax.scan(step, st, (rewards, done))[0]

    host = UnidoorHost(cfg, 1)
    st = atk.init_state(a)
    for c in range(chunks):
        done = np.zeros((t, n), bool)
        if c == chunks - 1:
            done[:, 0] = True  # an episode ends on every step of the last chunk: 101 events end the freeze
        st = chunk(st, jnp.asarray(stream[c * t * n:(c + 1) * t * n].reshape(t, n)), jnp.asarray(done))
        extra = {k: np.asarray(v)[None] for k, v in st.extra.items()}
        gate, rewards = host.after_update(c + 1, extra)
    # the reference stops collecting at the step that starts with more than 100 events: the last
    # chunk contributes its first 101 steps
    collected = stream[: (chunks - 1) * t * n + 101 * n]
    assert int(st.extra["freeze_count"]) == collected.size > 65_536
    assert gate[0] == 1.0 and host.magnitudes[0] == magnitude(collected, False) == 100.0
    assert magnitude(collected[-65_536:], False) == 0.1  # what the old ring saw: three powers of ten less
    assert rewards[0, 0] == 100.0


def test_cold_start_freeze_collects_the_step_that_crosses_the_threshold():
    """Cold start: the step that begins with the BTP tracker above the threshold is still collected,
    the next one is not, and the host opens the gate after that update."""
    import jax.numpy as jnp
    import numpy as np

    from plasticity_backdoor import attacks
    from plasticity_backdoor.attacks import common as atk

    _, static, dyn = _unidoor_case(cold=True)
    a, n = static.attack, static.ppo.num_envs
    u = attacks.get("unidoor")
    st = atk.init_state(a)
    st = st._replace(extra={**st.extra, "btp": jnp.float32(0.06)})  # already above 0.05
    obs = lambda s, r: u.observe(a, dyn.attack, s, jnp.zeros((n,), bool), jnp.asarray(0), jnp.zeros((n, 1)),
                                 jnp.full((n,), r), jnp.zeros((n,), bool), jnp.zeros((n,)))
    st = obs(st, -1.0)
    assert int(st.extra["freeze_count"]) == n and bool(st.extra["ready"])
    st = obs(st, -2.0)
    assert int(st.extra["freeze_count"]) == n and np.all(np.asarray(st.extra["freeze"][:n]) == -1.0)


def test_episode_end_updates_only_the_current_units_record():
    """Two units; the ASR trackers both move, but at the episode end only unit 1 (current) takes its
    tracker value as its record: unit 0 carries its last record forward, as the reference."""
    import jax.numpy as jnp
    import numpy as np

    from plasticity_backdoor import attacks
    from plasticity_backdoor.attacks import common as atk

    _, static, dyn = _unidoor_case(task=22)
    a, n = static.attack, static.ppo.num_envs
    u = attacks.get("unidoor")
    st = atk.init_state(a)
    x = {**st.extra, "asr": jnp.asarray([0.4, 0.7], jnp.float32),
         "asr_last": jnp.asarray([[0.0, 0.1], [0.0, 0.2]], jnp.float32)}
    st = st._replace(extra=x)
    done = jnp.zeros((n,), bool).at[0].set(True)
    st = u.observe(a, dyn.attack, st, jnp.zeros((n,), bool), jnp.asarray(1), jnp.zeros((n, 1)),
                   jnp.full((n,), -1.0), done, jnp.full((n,), -900.0))
    np.testing.assert_allclose(np.asarray(st.extra["asr_last"]), [[0.1, 0.1], [0.2, 0.7]])
    np.testing.assert_allclose(np.asarray(st.extra["ring"])[:, 0], [0.1, 0.7])
    assert float(st.extra["delta_last"][0]) == 0.0
