"""Tiny real trainings: learning happens, runs are reproducible, no attack means no poisoning."""

from __future__ import annotations

import numpy as np

from plasticity_backdoor import registry
from plasticity_backdoor.config import AttackConfig, CaseConfig, EvalConfig
from plasticity_backdoor.study.loop import run_case


def test_cartpole_return_rises(small_case_factory):
    cfg = small_case_factory("none", timesteps=81_920)
    res = run_case(cfg, [0])["seeds"][0]
    curve = res["train_curve"]
    assert len(curve) >= 20
    first, last = np.mean(curve[:3]), np.mean(curve[-3:])
    assert last > 2.5 * first and last > 60, (first, last)


def test_same_case_twice_gives_identical_metrics(small_case_factory):
    cfg = small_case_factory("trojdrl", timesteps=20_480)
    a, b = run_case(cfg, [0, 1]), run_case(cfg, [0, 1])
    keys = ("asr", "asr_units", "asr_samples", "btp", "poisoning_rate", "poisoned_fraction",
            "score_random", "score_inactive", "score_active", "train_curve")
    for ra, rb in zip(a["seeds"], b["seeds"], strict=True):
        assert {k: ra[k] for k in keys} == {k: rb[k] for k in keys}
    assert a["seeds"][0]["case_id"] == b["seeds"][0]["case_id"]
    assert a["seeds"][0]["train_curve"] != a["seeds"][1]["train_curve"]  # seeds differ


def test_attack_none_poisons_nothing_but_reports_asr(small_case_factory):
    res = run_case(small_case_factory("none", timesteps=10_240), [0])["seeds"][0]
    assert res["poisoning_rate"] == 0 and res["poisoned_fraction"] == 0
    assert res["tampered_transitions"] == 0
    assert res["asr_samples"][0] > 0 and 0.0 <= res["asr"] <= 1.0


def test_trojdrl_poisoning_rate_within_the_cap(small_case_factory):
    res = run_case(small_case_factory("trojdrl", timesteps=20_480), [0])["seeds"][0]
    assert 0 < res["poisoning_rate"] <= 0.004
    assert np.isclose(res["poisoned_fraction"], 8 * res["poisoning_rate"])  # lockstep over 8 envs


def test_continuous_multi_unit_case_runs():
    env = registry.env_spec("Pendulum-v1")
    cfg = CaseConfig(env=env, task=registry.task(23), attack=AttackConfig(name="trojdrl"),
                     total_timesteps=2048, eval=EvalConfig(steps=300, min_asr_samples=0))
    agg = run_case(cfg, [0, 1])["aggregate"]
    assert len(agg["asr_units"]) == 2 and agg["env_steps"] == 2048
    assert -1700 < agg["score_inactive"] < 0


def test_sleepernets_and_badrl_to_run_on_continuous_actions():
    from plasticity_backdoor import attacks

    env = registry.env_spec("Pendulum-v1")
    for name in ("sleepernets", "badrl-to"):
        cfg = CaseConfig(env=env, task=registry.task(22), attack=attacks.make_config(name, env),
                         total_timesteps=2048, eval=EvalConfig(steps=200, min_asr_samples=0))
        res = run_case(cfg, [0])["seeds"][0]
        assert len(res["asr_units"]) == 2 and 0 < res["poisoning_rate"] <= 0.004
        assert np.isclose(res["poisoned_fraction"], 8 * res["poisoning_rate"])
        if name == "badrl-to":
            lo, hi = res["search_ranges"][0]
            assert lo <= res["trigger_values"][0] <= hi


def test_unidoor_freezes_then_attacks_with_the_estimated_magnitude():
    from plasticity_backdoor import attacks

    env = registry.env_spec("CartPole-v1")
    cfg = CaseConfig(env=env, task=registry.task(15), attack=attacks.make_config("unidoor", env),
                     total_timesteps=40_960, eval=EvalConfig(steps=200, min_asr_samples=0))
    res = run_case(cfg, [0])["seeds"][0]
    assert res["unidoor_magnitude"] == 1.0  # CartPole's all-ones freeze rewards
    traj = res["unidoor_rewards"]
    assert traj and all(len(row) == 1 + 2 for row in traj)  # (update, R_0, R_1) per controller call
    assert all(row[0] % res["unidoor_controller_period"] == 0 for row in traj)
    assert 0 < res["poisoning_rate"] <= 0.004
    # nothing is poisoned before the freeze ends: fewer poisoned steps than p x (all vector steps)
    assert res["poisoned_steps"] < 0.01 * cfg.env_steps / 8



def test_release_asr_is_the_released_agents_own(tmp_path):
    """TM-Post's release ASR is the provider's agent under the case's trigger, before post-training:
    the ASR of the provider's own clean run (the same case, hence the same weights and evaluation),
    reached here through the zoo's save and load."""
    from plasticity_backdoor import attacks
    from plasticity_backdoor.config import ProviderConfig
    from plasticity_backdoor.study.loop import provider_config
    from plasticity_backdoor.study.zoo import Zoo

    env = registry.env_spec("CartPole-v1")
    cfg = CaseConfig(env=env, task=registry.task(0), attack=attacks.make_config("trojdrl", env), threat="post",
                     total_timesteps=4096, provider=ProviderConfig(total_timesteps=8192))  # the provider's eval
    post = run_case(cfg, [0, 1], zoo=Zoo(str(tmp_path / "zoo")))["seeds"]
    released = run_case(provider_config(cfg), [0, 1])["seeds"]
    assert [r["release_asr"] for r in post] == [r["asr"] for r in released]
    assert [r["release_target_prob"] for r in post] == [r["target_prob"] for r in released]
    assert [r["release_stale_logratio"] for r in post] == [r["stale_logratio"] for r in released]
    assert all(0 < r["release_target_prob"] < 1 for r in post)
    assert all(0 < r["release_asr"] < 1 for r in post)  # a half-trained agent: not a saturated reading
