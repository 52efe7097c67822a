"""Interventions are plug-ins: each declares its hyperparameters once and implements only its hooks;
the algorithms call the hooks without naming an intervention; checkpoints written while the numbers
were one flat record still resume."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from plasticity_backdoor import interventions, registry
from plasticity_backdoor.algos import ppo
from plasticity_backdoor.config import AttackConfig, CaseConfig, ConfigError, EvalConfig
from plasticity_backdoor.study import loop


def _case(spec: str = "none", total: int = 2048 * 8) -> CaseConfig:
    return CaseConfig(env=registry.env_spec("CartPole-v1"), task=registry.task(0), attack=AttackConfig(name="trojdrl"),
                      intervention=interventions.config(spec), total_timesteps=total,
                      eval=EvalConfig(steps=10, min_asr_samples=0))


def test_every_hyperparameter_is_declared_once_by_its_intervention():
    seen = [h.name for iv in interventions.REGISTRY.values() for h in iv.hparams]
    assert len(seen) == len(set(seen)) == len(interventions.HPARAMS)
    hp = interventions.hparams()
    for name, (owner, h) in interventions.HPARAMS.items():
        assert hp[name] == h.default == h.paper_value and name in interventions.hparams_of((owner,))
    # the declaration checks the value and says what is allowed, in one line
    with pytest.raises(ConfigError, match=r"wc_bound \(b\) must be > 0, got 0.0"):
        interventions.hparams({"wc_bound": "0"})
    with pytest.raises(ConfigError, match="sp_period must be int an integer >= 0"):
        interventions.hparams({"sp_period": "1.5"})


def test_a_case_carries_only_its_programs_interventions_numbers():
    """The vmapped numbers are a dict keyed by intervention: the program's static ones and every
    dynamic one (switched off where the case lacks it), not a union of everyone's fields."""
    assert set(ppo.make_dyn(_case()).iv) == {"weight_clipping", "weight_decay"}
    dyn = ppo.make_dyn(_case("shrink_perturb+weight_decay"))
    assert set(dyn.iv) == {"shrink_perturb", "weight_clipping", "weight_decay"}
    assert set(dyn.iv["shrink_perturb"]) == {"sp_shrink", "sp_perturb"}  # its static numbers are the program's
    assert float(dyn.iv["weight_decay"]["wd"]) == pytest.approx(1e-5) and float(dyn.iv["weight_clipping"]["on"]) == 0
    static = ppo.make_static(_case("shrink_perturb"), 1)
    assert static.iv.of("shrink_perturb").noise == "fresh" and static.iv.of("shrink_perturb").period == 1


def test_a_checkpoint_of_the_flat_records_resumes_into_the_plugins_records():
    """Before the plug-ins, ``dyn.attack`` was one record of every attack's twenty numbers and
    ``dyn.iv`` one of every intervention's eight (a checkpoint's last leaves), and the program's text
    named every intervention's static numbers: all are read back as today's, each number from its
    old place."""
    from plasticity_backdoor.algos.base import legacy_dyn

    cfg = dataclasses.replace(_case("shrink_perturb+weight_clipping"), total_timesteps=1_000_000)
    dyn = ppo.make_dyn(cfg)
    leaves = jax.tree_util.tree_leaves(dyn)
    head = leaves[: len(leaves) - len(jax.tree_util.tree_leaves((dyn.attack, dyn.iv)))]
    a, f = dyn.attack, jnp.float32
    attack = [a.poison_prob, a.budget, a.dims, a.values, a.targets, a.own["reward_hit"], a.own["reward_miss"], a.eps,
              a.act_low, a.act_high, a.tamper_noise, a.eval_prob, f(5.0), f(0.5), a.gate, jnp.ones((1,)), f(0.0),
              f(475.0), f(0.05), a.recompute_logp]
    sp, wc = dyn.iv["shrink_perturb"], dyn.iv["weight_clipping"]
    flat = [sp["sp_shrink"], sp["sp_perturb"], wc["wc_bound"], wc["wc_kappa"], dyn.iv["weight_decay"]["wd"],
            f(0.2), f(0.01), wc["on"]]
    back = legacy_dyn(head + attack + flat, dyn)
    for x, y in zip(jax.tree_util.tree_leaves(back), leaves, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert legacy_dyn(head + attack + flat[:-1], dyn) is None  # not that layout: not converted
    # the program's text of then (as the flat IvStatic printed itself) is one the checkpoint may carry
    slac = dataclasses.replace(_case("slac"), total_timesteps=1_000_000)
    then = "IvStatic(names=('layer_norm', 'sam'), sp_noise='fresh', sp_period=97, redo_period=195, sam_adam_eps=1e-08)"
    assert ppo.make_static(slac, 1).iv.legacy == then
    assert any(then in text for text in loop.program_text(slac))


def test_the_algorithms_reach_each_hook_without_naming_an_intervention():
    """SAM's second gradient and its Adam eps, Weight Decay's term and the post-update order come
    from the plug-ins' hooks; an intervention registered from outside the package runs the same way."""
    from plasticity_backdoor.interventions.base import HParam, Intervention

    sam = ppo.make_static(_case("sam"), 1)
    assert ppo.optimizer(sam) is not None and interventions.adam_eps(sam.iv, 1e-5) == 1e-8
    assert interventions.adam_eps(ppo.make_static(_case(), 1).iv, 1e-5) == 1e-5

    class Zero(Intervention):
        """Sets the critic's head bias to a constant after every step (a hook no paper intervention has)."""

        name, label, static = "test_bias_pin", "Bias pin", True
        hparams = (HParam("test_pin", 0.5, "any number"),)

        def after_update(self, static, dyn, params, ctx):
            critic = jax.tree_util.tree_map(lambda x: x, params["critic"])
            critic["mlp"]["head"]["bias"] = jnp.full_like(critic["mlp"]["head"]["bias"], dyn.iv[self.name]["test_pin"])
            return {**params, "critic": critic}

    plugin = Zero()
    saved = (dict(interventions.REGISTRY), dict(interventions.HPARAMS), interventions.KNOWN)
    try:
        interventions.register(plugin)
        with pytest.raises(ConfigError, match="taken"):
            interventions.register(plugin)
        assert interventions.resolve("sam+test_bias_pin") == ("sam", "test_bias_pin")  # after the paper's seven
        assert interventions.post_update_order()[-1] == "test_bias_pin"
        cfg = dataclasses.replace(_case("test_bias_pin", total=2048), intervention=interventions.config(
            "test_bias_pin", hp=interventions.hparams({"test_pin": "0.25"})))
        out = loop.run_case(cfg, [0], agents=None)
        assert out["seeds"][0]["params_digest"] != loop.run_case(_case(total=2048), [0])["seeds"][0]["params_digest"]
        static, dyn = ppo.make_static(cfg, 1), ppo.make_dyn(cfg)
        state = ppo.init(static, dyn, jax.random.PRNGKey(0))
        after = interventions.apply_hooks(static, dyn, state.params, ppo.HookContext(jnp.int32(0), jax.random.PRNGKey(1), ()))
        np.testing.assert_array_equal(np.asarray(after["critic"]["mlp"]["head"]["bias"]), 0.25)
    finally:
        interventions.REGISTRY.clear()
        interventions.REGISTRY.update(saved[0])
        interventions.HPARAMS.clear()
        interventions.HPARAMS.update(saved[1])
        interventions.KNOWN = saved[2]


def test_the_plugins_own_their_rule_tags_and_placement_and_the_case_ids_hold():
    """A rule tag and "@reference" come from the plug-in that owns them, not from names the
    configuration compares; the case ids they give are the ids the results were stored under (the
    canonical text below is what the tags were before the plug-ins owned them)."""
    from plasticity_backdoor import attacks
    from plasticity_backdoor.attacks.common import Attack

    bursts = _case("redo+weight_clipping").canonical()
    assert bursts["rules"] == {"bursts": "updates counted from 1"}
    assert "rules" not in _case("weight_clipping").canonical()
    ud = dataclasses.replace(_case("shrink_perturb"), attack=AttackConfig(name="unidoor"))
    assert ud.canonical()["rules"] == {"bursts": "updates counted from 1",
                                       "unidoor": "every freeze reward; per-unit records carried forward"}
    assert interventions.config("lac", "reference").label == "lac@reference"  # LN is a member
    assert interventions.config("weight_clipping", "reference").label == "weight_clipping"  # no placed member
    assert _case("plastic").case_id == "cc0d0d03648a08a7"  # computed by the code before this change

    # a user's attack declares its own; an attack nobody registered is refused, not hashed untagged
    class Tagged(Attack):
        name = "tagged-test"

        def rule_tags(self, env):
            return {"tagged": f"a rule on {env.id}"}

    try:
        attacks.register(Tagged())
        c = dataclasses.replace(_case(), attack=AttackConfig(name="tagged-test"))
        assert c.canonical()["rules"] == {"tagged": "a rule on CartPole-v1"}
    finally:
        attacks._ATTACKS.pop("tagged-test", None)
        attacks.common._KINDS.pop("tagged-test", None)
        attacks.ATTACK_RULES.pop("tagged-test", None)
    with pytest.raises(ConfigError, match="attack 'nobody' is not registered"):
        dataclasses.replace(_case(), attack=AttackConfig(name="nobody")).canonical()
