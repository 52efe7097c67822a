"""One compiled program per architecture: which cases share a static signature, and that a rule
switched off by dynamic data is exactly the identity (so a case's numbers do not depend on the
program it shares)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from plasticity_backdoor import interventions, programs, registry
from plasticity_backdoor.algos import ppo
from plasticity_backdoor.attacks import make_config
from plasticity_backdoor.config import CaseConfig, EvalConfig
from plasticity_backdoor.interventions.base import HookContext
from plasticity_backdoor.nets import init_variables
from plasticity_backdoor.study import loop


def _case(spec="none", attack="trojdrl", task=0, env="CartPole-v1", steps=2048):
    e = registry.env_spec(env)
    return CaseConfig(env=e, task=registry.task(task), attack=make_config(attack, e),
                      intervention=interventions.config(spec), total_timesteps=steps,
                      eval=EvalConfig(steps=16, min_asr_samples=0))


def _static(cfg):
    return ppo.make_static(cfg, 1)


def test_reward_rules_and_dynamic_interventions_share_one_program():
    base = _static(_case())
    for spec in ("weight_clipping", "weight_decay", "weight_clipping+weight_decay"):
        assert _static(_case(spec)) == base, spec
    assert _static(_case(attack="badrl")) == base
    assert _static(_case(task=1)) == base  # another trigger and target: numbers
    assert _static(_case("swiss_cheese")) == _static(_case("layer_norm"))  # WD + LN runs LN's program
    assert _static(_case("lac")) == _static(_case("layer_norm"))
    # network layers, a second gradient, a second initialisation or ReDo's scoring (compile time)
    for spec in ("layer_norm", "spectral_norm", "sam", "shrink_perturb", "redo"):
        assert _static(_case(spec)) != base, spec
    assert _static(_case("shrink_perturb+weight_decay")) == _static(_case("shrink_perturb"))
    # under S&P, Weight Clipping's initialisation scheme is static (theta_fresh is drawn from it)
    assert _static(_case("shrink_perturb+weight_clipping")) != _static(_case("shrink_perturb"))
    for attack in ("none", "sleepernets", "unidoor"):  # no schedule, post-rollout, host-controlled
        assert _static(_case(attack=attack)) != base, attack
    # the study batches by the same signature
    assert loop.signature(_case("weight_clipping", attack="badrl")) == loop.signature(_case())


def test_switched_off_hooks_are_the_identity_on_a_burst_update():
    cfg = _case()
    static, dyn = _static(cfg), ppo.make_dyn(cfg)
    assert float(dyn.iv["weight_decay"]["wd"]) == 0.0 and float(dyn.iv["weight_clipping"]["on"]) == 0.0
    params, _ = ppo.initial_variables(static, dyn, jax.random.PRNGKey(0))
    params = jax.tree_util.tree_map(lambda x: x * 50.0 + 0.3, params)  # far outside any clamp
    hid = (jnp.zeros((8, 64)), jnp.ones((8, 64)))  # every unit of layer 0 dormant
    periods = dict(static.iv.schedule)
    ctx = HookContext(update=jnp.int32(periods["sp_period"] - 1), key=jax.random.PRNGKey(1), actor_hiddens=hid)
    for update in (periods["sp_period"] - 1, periods["redo_period"] - 1):  # the burst updates of other cases
        out = jax.jit(lambda p, u: interventions.apply_hooks(static, dyn, p, ctx._replace(update=u)))(
            params, jnp.int32(update))
        for a, b in zip(jax.tree_util.tree_leaves(out), jax.tree_util.tree_leaves(params), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # switched on, the same call does change them
    on = ppo.make_dyn(_case("weight_clipping"))
    out = interventions.apply_hooks(static, on, params, ctx)
    assert float(jnp.max(jnp.abs(out["actor"]["mlp"]["hidden_0"]["kernel"]))) == pytest.approx(20 * 0.2)


def test_the_hook_key_is_folded_as_with_only_the_cases_own_hooks():
    """S&P alone draws theta_fresh from fold_in(key, len('shrink_perturb')), as its specialised
    program did; with ReDo before it, from that key folded again."""
    cfg = _case("shrink_perturb")
    static, dyn = _static(cfg), ppo.make_dyn(cfg)
    params, _ = ppo.initial_variables(static, dyn, jax.random.PRNGKey(0))
    key = jax.random.PRNGKey(7)
    ctx = HookContext(update=jnp.int32(static.iv.of("shrink_perturb").period - 1), key=key,
                      actor_hiddens=(jnp.ones((4, 64)),) * 2)
    out = interventions.apply_hooks(static, dyn, params, ctx)
    fresh = init_variables(static.net, jax.random.fold_in(key, len("shrink_perturb")))[0]
    lam, p = float(dyn.iv["shrink_perturb"]["sp_shrink"]), float(dyn.iv["shrink_perturb"]["sp_perturb"])
    want = lam * params["critic"]["mlp"]["hidden_1"]["kernel"] + p * fresh["critic"]["mlp"]["hidden_1"]["kernel"]
    np.testing.assert_allclose(out["critic"]["mlp"]["hidden_1"]["kernel"], want, rtol=1e-6)


def test_weight_clippings_initialisation_is_the_draw_of_its_own_network():
    wc = _case("weight_clipping")
    static, dyn = _static(wc), ppo.make_dyn(wc)
    key = jax.random.PRNGKey(3)
    got, _ = ppo.initial_variables(static, dyn, key)
    own, _ = init_variables(ppo.net_config(wc), key)  # the network Weight Clipping builds
    base, _ = init_variables(ppo.net_config(_case()), key)
    for g, o in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(own), strict=True):
        np.testing.assert_array_equal(np.asarray(g), np.asarray(o))
    none_params, _ = ppo.initial_variables(static, ppo.make_dyn(_case()), key)
    for g, o in zip(jax.tree_util.tree_leaves(none_params), jax.tree_util.tree_leaves(base), strict=True):
        np.testing.assert_array_equal(np.asarray(g), np.asarray(o))
    assert ppo.net_config(wc).init == "uniform" and dataclasses.replace(static.net, init="uniform") == ppo.net_config(wc)


def test_a_batch_of_different_cases_in_one_program_trains_each_as_alone():
    """None, Weight Clipping and Weight Decay under TrojDRL and BadRL in one vmapped batch: each
    member's trained weights and metrics equal those of the case run by itself, and the three
    cases run alone compile one program between them (the runner keeps it)."""
    cases = [_case("none"), _case("weight_clipping", attack="badrl"), _case("weight_decay", task=1)]
    together = loop.run_members([(c, 0) for c in cases])
    assert {r["batch_members"] for r in together} == {3}
    counts = []
    for c, r in zip(cases, together, strict=True):
        alone = loop.run_case(c, [0])["seeds"][0]
        counts.append(programs.compiles()["programs"])
        same = lambda a, b: a == b or (a != a and b != b)  # an ASR without triggered samples is NaN on both
        assert alone["params_digest"] == r["params_digest"] and same(alone["asr"], r["asr"]) and alone["btp"] == r["btp"]
        assert alone["compile_s"] == 0.0 or len(counts) == 1
    assert counts[0] == counts[1] == counts[2]
