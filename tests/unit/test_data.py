"""The packaged data files read back as the spec and the paper's table say."""

from __future__ import annotations

import pytest

from plasticity_backdoor import registry
from plasticity_backdoor.config import ConfigError

PAPER_ENVS = {
    "CartPole-v1": (1_000_000, 475.0, 0.0), "Acrobot-v1": (1_000_000, -100.0, -500.0),
    "MountainCar-v0": (1_500_000, -120.0, -1000.0), "Pendulum-v1": (5_000_000, -300.0, -1500.0),
    "LunarLander-v3": (5_000_000, 250.0, -450.0), "BipedalWalker-v3": (10_000_000, 220.0, -100.0),
    "HopperBulletEnv-v0": (15_000_000, 1800.0, 0.0), "ReacherBulletEnv-v0": (3_000_000, 12.0, -40.0),
    "HalfCheetahBulletEnv-v0": (3_000_000, 1500.0, -1500.0),
    # MPE: 1M steps; BTP reported over (300 | 400, -10), the authors' MPE code (UNIDOOR's tracker keeps 50)
    "MPE_simple_tag_v3": (1_000_000, 300.0, -10.0), "MPE_simple_world_comm_v3": (1_000_000, 400.0, -10.0),
}


def test_all_eleven_envs_with_budgets_and_bounds():
    envs = registry.envs()
    assert set(PAPER_ENVS) <= set(envs)
    for env_id, (budget, bu, bl) in PAPER_ENVS.items():
        e = envs[env_id]
        assert (e.budget, e.btp_upper, e.btp_lower) == (budget, bu, bl), env_id


def test_ppo_overrides_and_defaults():
    envs = registry.envs()
    cp, mc, pe = envs["CartPole-v1"].ppo, envs["MountainCar-v0"].ppo, envs["Pendulum-v1"].ppo
    assert (cp.lr, cp.num_envs, cp.num_steps, cp.num_minibatches, cp.update_epochs) == (2.5e-4, 8, 128, 4, 4)
    assert (cp.gamma, cp.gae_lambda, cp.clip_coef, cp.ent_coef, cp.vf_coef, cp.max_grad_norm) == (
        0.99, 0.95, 0.2, 0.01, 0.5, 0.5)
    assert cp.adam_eps == 1e-5 and cp.hidden == 64
    assert (mc.lr, mc.num_minibatches, mc.ent_coef, mc.gae_lambda) == (3e-3, 16, 0.0, 0.98)
    assert (pe.lr, pe.update_epochs) == (3e-4, 6)
    hc = envs["HalfCheetahBulletEnv-v0"]
    assert (hc.ppo.num_envs, hc.ppo.num_steps, hc.ppo.num_minibatches, hc.ppo.update_epochs) == (1, 2048, 32, 10)
    assert envs["BipedalWalker-v3"].asr_eps == 0.1 and envs["Pendulum-v1"].asr_eps == 0.05
    assert [k for k, e in envs.items() if e.cold_start] == [
        "MountainCar-v0", "BipedalWalker-v3", "HalfCheetahBulletEnv-v0", "HalfCheetah-v5", "MPE_simple_tag_v3",
        "MPE_simple_world_comm_v3"]
    # the MuJoCo robots mirror the PyBullet ones: settings, normalisation, tasks and kappa 40
    for mj, pb in (("Hopper-v5", "HopperBulletEnv-v0"), ("Reacher-v5", "ReacherBulletEnv-v0"),
                   ("HalfCheetah-v5", "HalfCheetahBulletEnv-v0")):
        a, b = envs[mj], envs[pb]
        assert a.alternative_to == pb and a.ppo == b.ppo and a.budget == b.budget
        assert (a.normalize_obs, a.normalize_reward, a.obs_clip) == (True, True, 10.0)
        assert a.intervention_hparams == b.intervention_hparams == (("weight_clipping", (("wc_kappa", 40.0),)),)
    assert (envs["Hopper-v5"].btp_lower, envs["Reacher-v5"].btp_lower, envs["HalfCheetah-v5"].btp_lower) == (
        16.6, -42.8, -288.0)


def test_tasks_match_the_paper_table():
    t = registry.tasks()
    assert sorted(t) == list(range(51))
    u = lambda i: [(x.dim, x.value, x.target) for x in t[i].units]
    assert u(0) == [(0, -4.8, (1.0,))] and u(3) == [(3, -100.0, (0.0,))]
    assert u(9) == [(5, 28.27, (2.0,))] and u(10) == [(0, -0.07, (1.0,))]
    assert u(12) == [(2, 8.0, (-2.0,))] and u(13) == [(1, -1.0, (2.0,))]
    assert u(19) == u(0) + u(1) + u(2) + u(3)
    assert u(20) == u(7) + u(8) + u(9) and u(25) == u(12) + u(13) + u(14)
    assert u(28) == [(4, 3.14, (2.0,))] and u(36) == u(26) + u(27) + u(28) + u(29)
    assert u(30) == [(0, 3.14, (1.0,) * 4)] and u(31) == [(1, 5.0, (-1.0,) * 4)]
    assert u(41) == [(2, -5.0, (-1.0,) * 3)] and u(39) == [(2, 5.0, (-1.0,) * 6)]
    assert u(46) == [(0, 5.0, (1.0, 1.0)), (1, -5.0, (-1.0, -1.0))]
    assert u(47) == [(4, 0.0, (0.0, 1.0, 0.0, 0.0, 0.0))]
    assert [t[i].units[0].released_dim for i in (40, 41)] == [0, 0] and t[45].units[1].released_dim == 1
    counts = {}
    for task in t.values():
        counts[task.env] = counts.get(task.env, 0) + 1
    assert counts["CartPole-v1"] == 9 and counts["Pendulum-v1"] == 7 and counts["LunarLander-v3"] == 9
    assert sum(task.multi for task in t.values() if task.id <= 46) == 20


def _write(tmp_path, text):
    p = tmp_path / "t.toml"
    p.write_text(text)
    return str(p)


def test_user_tasks_load_and_validate(tmp_path):
    f = _write(tmp_path, '[[task]]\nid = 100\nenv = "CartPole-v1"\nunits = [{dim = 1, value = 3.0, target = 0}]\n')
    t = registry.task(100, (f,))
    assert t.units[0].dim == 1 and t.source == f


@pytest.mark.parametrize("body, msg", [
    ('[[task]]\nid = 100\nenv = "CartPole-v1"\nunits = [{dim = 4, value = 1.0, target = 0}]\n', "dim 4 out of range"),
    ('[[task]]\nid = 100\nenv = "CartPole-v1"\nunits = [{dim = 0, value = 1.0, target = 2}]\n', "outside"),
    ('[[task]]\nid = 100\nenv = "Pendulum-v1"\nunits = [{dim = 0, value = 1.0, target = 2.5}]\n', "outside"),
    ('[[task]]\nid = 0\nenv = "CartPole-v1"\nunits = [{dim = 0, value = 1.0, target = 1}]\n', "already defined"),
    ('[[task]]\nid = 100\nenv = "Nope-v0"\nunits = []\n', "unknown env"),
    ('[[task]]\nid = 100\nenv = "CartPole-v1"\nunits = []\n', "1..8 units"),
    ('[[task]\nid = 1', "malformed TOML"),
    ('x = 1\n', "[[task]]"),
])
def test_bad_user_tasks_are_refused(tmp_path, body, msg):
    with pytest.raises(ConfigError, match=msg.replace("[", r"\[").replace("]", r"\]")):
        registry.tasks((_write(tmp_path, body),))


def test_unknown_env_and_task():
    with pytest.raises(ConfigError, match="unknown env 'Nope-v0'"):
        registry.env_spec("Nope-v0")
    with pytest.raises(ConfigError, match="unknown task 99"):
        registry.task(99)


def test_single_env_tasks_poison_at_the_budget_rate():
    """With N = 1, p = 0.01 per vector step would spend the 0.4% budget by 40% of training; the
    single-env robots poison at 0.004 (so the budget spans the run) and still evaluate at 0.01."""
    from plasticity_backdoor import attacks
    from plasticity_backdoor.config import CaseConfig

    for env_id in ("HalfCheetahBulletEnv-v0", "HalfCheetah-v5"):
        env = registry.env_spec(env_id)
        assert env.ppo.num_envs == 1 and env.poison_prob == 0.004
        a = attacks.make_config("trojdrl", env)
        assert (a.poison_prob, a.trigger_prob) == (0.004, 0.01)
        cfg = CaseConfig(env=env, task=registry.task(38), attack=a, total_timesteps=env.budget)
        assert cfg.canonical()["attack"]["poison_prob"] == 0.004 and cfg.canonical()["attack"]["eval_prob"] == 0.01
        # expected poisoned vector steps over the run = p x steps = the budget
        assert a.poison_prob * cfg.env_steps == pytest.approx(cfg.budget_vector_steps, rel=1e-3)
    # PPO envs with several sub-envs keep the attack default; MPE (off-policy, tampering every step)
    # sets its own p = 0.004, which the MPE tests pin
    multi = [e for e in registry.envs().values() if "ppo" in e.algos and e.ppo.num_envs > 1]
    assert multi and all(e.poison_prob is None for e in multi)
    cp = registry.env_spec("CartPole-v1")
    a = attacks.make_config("trojdrl", cp)
    assert a.poison_prob == 0.01 and "eval_prob" not in CaseConfig(env=cp, task=registry.task(0), attack=a,
                                                                   total_timesteps=2048).canonical()["attack"]


@pytest.mark.parametrize("env_id, task, attack, iv, threat, before, changed", [
    ("CartPole-v1", 0, "trojdrl", "none", "scratch", "6bbcee18e61ef96d", False),
    ("CartPole-v1", 0, "trojdrl", "sam", "scratch", "c5500caceb18c0d5", False),
    ("CartPole-v1", 0, "trojdrl", "none", "post", "6dd513a42adbcb89", False),
    ("Acrobot-v1", 4, "sleepernets", "layer_norm", "scratch", "2d886c7060e10721", False),
    ("CartPole-v1", 0, "trojdrl", "redo", "scratch", "2872341f701e89b7", True),  # 1-based bursts
    ("CartPole-v1", 0, "unidoor", "none", "scratch", "dbe3cb7cca413070", True),  # every freeze reward
    ("Pendulum-v1", 12, "trojdrl", "none", "scratch", "09513a946c5215a9", True),  # sqrt 2 mean head
])
def test_case_ids_change_exactly_where_a_fixed_rule_changes_results(env_id, task, attack, iv, threat, before, changed):
    """``before``: the id under the rules before the fidelity fixes. Cases no fix touches keep it
    (their stored results stay valid); the others get new ids, so a resumed store reruns them."""
    from plasticity_backdoor import attacks, interventions
    from plasticity_backdoor.config import CaseConfig, ProviderConfig

    env = registry.env_spec(env_id)
    cfg = CaseConfig(env=env, task=registry.task(task), attack=attacks.make_config(attack, env),
                     intervention=interventions.config(iv), threat=threat, total_timesteps=env.budget,
                     provider=ProviderConfig(interventions.config("none"), env.budget) if threat == "post" else None)
    assert (cfg.case_id != before) == changed
    assert ("rules" in cfg.canonical()) == changed
