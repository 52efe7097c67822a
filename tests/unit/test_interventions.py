"""Each intervention rule on hand-made cases (interventions.md sanity list)."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from plasticity_backdoor import interventions, registry
from plasticity_backdoor.algos import ppo, ppo_maths
from plasticity_backdoor.config import AttackConfig, CaseConfig, ConfigError, EvalConfig
from plasticity_backdoor.interventions import redo, sam
from plasticity_backdoor.interventions.base import HookContext, burst_gate
from plasticity_backdoor.nets import NetConfig, actor_forward, init_variables


def _case(spec="none", placement="paper", task=0, **hp):
    iv = interventions.config(spec, placement, interventions.hparams(hp))
    return CaseConfig(env=registry.env_spec("CartPole-v1"), task=registry.task(task),
                      attack=AttackConfig(name="trojdrl"), intervention=iv, total_timesteps=2048,
                      eval=EvalConfig(steps=10, min_asr_samples=0))


def _setup(spec="none", **hp):
    cfg = _case(spec, **hp)
    static, dyn = ppo.make_static(cfg, 1), ppo.make_dyn(cfg)
    state = ppo.init(static, dyn, jax.random.PRNGKey(0))
    return static, dyn, state


def _minibatch(static, state, n=64, seed=1):
    k = jax.random.PRNGKey(seed)
    obs = jax.random.normal(k, (n, static.env.obs_dim))
    return ppo.Batch(obs=obs, action=jax.random.randint(k, (n,), 0, 2), logp=jnp.full((n,), -0.69),
                     value=jnp.zeros(n), advantage=jax.random.normal(jax.random.fold_in(k, 1), (n,)),
                     ret=jax.random.normal(jax.random.fold_in(k, 2), (n,)))


def _step(static, dyn, state, mb, update=0):
    fn = jax.jit(lambda p, ns, o, u: ppo.minibatch_step(static, dyn, p, ns, o, mb, u, jax.random.PRNGKey(5)))
    return fn(state.params, state.net_state, state.opt_state, jnp.int32(update))


def _kernels(tree):
    out = []
    jax.tree_util.tree_map_with_path(
        lambda p, x: out.append(np.asarray(x)) if getattr(p[-1], "key", None) == "kernel" else None, tree)
    return out


def test_combinations_are_the_papers_sets():
    r = interventions.resolve
    assert r("swiss_cheese") == ("weight_decay", "layer_norm")
    assert r("plastic") == ("layer_norm", "redo", "sam")
    assert r("lac") == ("weight_clipping", "layer_norm")
    assert r("slac") == ("weight_clipping", "layer_norm", "sam")
    assert r("ssw") == ("weight_clipping", "spectral_norm", "sam")
    assert r("all") == ("shrink_perturb", "weight_clipping", "spectral_norm", "weight_decay", "layer_norm",
                        "redo", "sam")
    assert r("sam+layer_norm") == r("layer_norm+sam") == ("layer_norm", "sam")
    assert r("none") == () and r("lac+sam") == r("slac")


@pytest.mark.parametrize("spec, msg", [
    ("magic", "unknown intervention 'magic'; known: none, shrink_perturb"),
    ("sam+sam", "names sam twice"),
    ("lac+layer_norm", "names layer_norm twice"),
    ("none+sam", "unknown intervention 'none'"),
])
def test_bad_sets(spec, msg):
    with pytest.raises(ConfigError, match=msg):
        interventions.resolve(spec)


@pytest.mark.parametrize("kw, msg", [
    ({"sam_rho": -0.1}, "sam_rho must be >= 0"), ({"wc_bound": 0.0}, "wc_bound"),
    ({"sn_iters": 0}, "power iterations"), ({"redo_tau": 1.5}, r"redo_tau must be in \[0, 1\]"),
    ({"redo_tau": -0.1}, "redo_tau"),
])
def test_bad_hyperparameters(kw, msg):
    with pytest.raises(ConfigError, match=msg):
        interventions.hparams(kw)
    with pytest.raises(ConfigError, match="unknown intervention hyperparameter 'rho'"):
        interventions.hparams({"rho": "0.1"})


def test_weight_clipping_init_and_bound_after_every_step():
    static, dyn, state = _setup("weight_clipping", wc_bound=0.2, wc_kappa=1.0)
    kernels = _kernels(state.params)
    allk = np.concatenate([k.ravel() for k in kernels])
    assert np.abs(allk).max() <= 0.2 and abs(np.sqrt(np.mean(allk**2)) - 0.2 / math.sqrt(3)) < 0.01
    params, ns, opt = state.params, state.net_state, state.opt_state
    mb = _minibatch(static, state)
    dyn = dyn._replace(lr=jnp.float32(0.5))  # big steps so the clamp binds
    for i in range(3):
        params, ns, opt, _ = _step(static, dyn, state._replace(params=params, net_state=ns, opt_state=opt), mb, i)
        assert max(np.abs(k).max() for k in _kernels(params)) <= 0.2 + 1e-7
    assert max(np.abs(k).max() for k in _kernels(params)) == pytest.approx(0.2)


def test_sam_with_rho_zero_is_adam_bit_for_bit():
    s_sam, d_sam, st = _setup("sam", sam_rho=0.0, sam_adam_eps=1e-5)
    s_none, d_none, _ = _setup("none")
    mb = _minibatch(s_none, st)
    a = _step(s_sam, d_sam, st, mb)
    b = _step(s_none, d_none, st, mb)
    for x, y in zip(jax.tree_util.tree_leaves(a[0]), jax.tree_util.tree_leaves(b[0]), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    zero = jax.tree_util.tree_map(jnp.zeros_like, st.params)
    moved = sam.ascent(st.params, zero, jnp.float32(0.05))
    for x, y in zip(jax.tree_util.tree_leaves(moved), jax.tree_util.tree_leaves(st.params), strict=True):
        assert np.all(np.isfinite(np.asarray(x))) and np.array_equal(np.asarray(x), np.asarray(y))


def test_sam_steps_with_the_clipped_second_gradient():
    static, dyn, st = _setup("sam", sam_rho=0.05)
    mb = _minibatch(static, st)
    params, _, _, _ = _step(static, dyn, st, mb)
    loss = lambda p: ppo_maths.ppo_loss(static.net, static.ppo, dyn, p, st.net_state, mb, False)[0]
    g1 = jax.grad(loss)(st.params)
    g2 = jax.grad(loss)(sam.ascent(st.params, g1, dyn.iv["sam"]["sam_rho"]))
    expect, _ = ppo.apply_step(static, dyn, st.params, st.opt_state, g2, jnp.int32(0))
    wrong, _ = ppo.apply_step(static, dyn, st.params, st.opt_state, g1, jnp.int32(0))
    for x, y in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(expect), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-7)
    assert any(not np.allclose(np.asarray(x), np.asarray(w)) for x, w in
               zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(wrong), strict=True))


def test_spectral_norm_sigma_max_and_state_only_moves_in_the_loss():
    static, dyn, st = _setup("spectral_norm", sn_iters=1)
    assert static.net.spectral_norm == ("actor", "critic")
    mb = _minibatch(static, st)
    _, traj, _ = jax.jit(lambda s: ppo.rollout(static, dyn, s))(st)
    # rollouts never advance the power iteration: the state after a rollout is the initial one
    state_after, _, _ = jax.jit(lambda s: ppo.rollout(static, dyn, s))(st)
    for x, y in zip(jax.tree_util.tree_leaves(state_after.net_state), jax.tree_util.tree_leaves(st.net_state),
                    strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    params, ns = st.params, st.net_state
    fwd = jax.jit(lambda p, s: actor_forward(static.net, p, mb.obs, s, update_stats=True)[3])
    for _ in range(30):
        ns = {**ns, "actor": fwd(params["actor"], ns["actor"])}
    sn = ns["actor"]["mlp"]["sn_0"]
    kernel = np.asarray(params["actor"]["mlp"]["hidden_0"]["kernel"])
    sigma = float(sn["hidden_0/kernel/sigma"])
    assert sigma == pytest.approx(np.linalg.svd(kernel, compute_uv=False)[0], rel=1e-4)
    assert np.linalg.svd(kernel / sigma, compute_uv=False)[0] == pytest.approx(1.0, rel=1e-4)
    _, ns2, _, _ = _step(static, dyn, st, mb)
    assert not np.array_equal(np.asarray(ns2["actor"]["mlp"]["sn_0"]["hidden_0/kernel/u"]),
                              np.asarray(st.net_state["actor"]["mlp"]["sn_0"]["hidden_0/kernel/u"]))


def test_layer_norm_preactivations_are_standardised():
    static, _, st = _setup("layer_norm")
    assert static.net.layer_norm == ("actor", "critic") and static.net.ln_position == "pre"
    obs = 3.0 * jax.random.normal(jax.random.PRNGKey(2), (32, 4)) + 1.0
    _, _, hiddens, _ = actor_forward(static.net, st.params["actor"], obs, {})
    for h in hiddens:  # hidden = tanh(LN(Wx + b)) with gain 1, bias 0 at init
        pre = np.arctanh(np.clip(np.asarray(h, np.float64), -0.999999, 0.999999))
        np.testing.assert_allclose(pre.mean(axis=1), 0.0, atol=1e-4)
        np.testing.assert_allclose(pre.var(axis=1), 1.0, atol=2e-3)
    ref = ppo.make_static(_case("layer_norm", placement="reference"), 1)
    assert ref.net.layer_norm == ("critic",) and ref.net.ln_position == "post"
    assert ppo.make_static(_case("spectral_norm", placement="reference"), 1).net.spectral_norm == ("critic",)


def test_redo_resets_only_dormant_units_and_keeps_the_logits():
    cfg = NetConfig(obs_dim=4, policy_out=2, continuous=False)
    params, _ = init_variables(cfg, jax.random.PRNGKey(0))
    mlp = jax.tree_util.tree_map(lambda x: x, params["actor"]["mlp"])
    mlp["hidden_0"]["kernel"] = mlp["hidden_0"]["kernel"].at[:, 5].set(0.0)  # unit 5 is dead
    mlp["hidden_0"]["bias"] = mlp["hidden_0"]["bias"].at[5].set(0.0)
    mlp["hidden_1"]["kernel"] = mlp["hidden_1"]["kernel"].at[:, 7].multiply(1e-3)  # unit 7 nearly dead
    actor = {"mlp": mlp}
    obs = jax.random.normal(jax.random.PRNGKey(1), (128, 4))
    logits0, _, hid, _ = actor_forward(cfg, actor, obs, {})
    masks = [np.asarray(redo.dormant_mask(h, jnp.float32(0.2))) for h in hid]
    assert masks[0][5] and masks[1][7] and masks[0].sum() == 1 and masks[1].sum() == 1
    new = redo.recycle(mlp, hid, jnp.float32(0.2), jax.random.PRNGKey(3))
    k0, k0_new = np.asarray(mlp["hidden_0"]["kernel"]), np.asarray(new["hidden_0"]["kernel"])
    assert np.linalg.norm(k0_new[:, 5]) == pytest.approx(math.sqrt(2.0), rel=1e-5)
    np.testing.assert_array_equal(np.delete(k0_new, 5, axis=1), np.delete(k0, 5, axis=1))
    assert float(new["hidden_0"]["bias"][5]) == 0.0 and float(new["hidden_1"]["bias"][7]) == 0.0
    # outgoing of hidden_0 unit 5 is zero, except where hidden_1's own recycled unit 7 got a fresh
    # incoming column (layers are recycled in order, as the reference)
    assert np.all(np.delete(np.asarray(new["hidden_1"]["kernel"])[5], 7) == 0.0)
    assert np.all(np.asarray(new["head"]["kernel"])[7] == 0.0)  # outgoing of hidden_1 unit 7
    logits1, _, _, _ = actor_forward(cfg, {"mlp": new}, obs, {})
    # unit 5 contributed exactly 0 and unit 7 about 1e-6 before the reset; both contribute 0 after
    np.testing.assert_allclose(np.asarray(logits1), np.asarray(logits0), rtol=0, atol=1e-5)


def test_shrink_perturb_identity_and_burst_schedule():
    static, dyn, st = _setup("shrink_perturb", sp_shrink=1.0, sp_perturb=0.0)
    ctx = HookContext(update=jnp.int32(0), key=jax.random.PRNGKey(0), actor_hiddens=())
    out = interventions.REGISTRY["shrink_perturb"].after_update(static, dyn, st.params, ctx)
    for x, y in zip(jax.tree_util.tree_leaves(out), jax.tree_util.tree_leaves(st.params), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    static, dyn, st = _setup("shrink_perturb", sp_shrink=0.5, sp_perturb=0.0)
    assert static.iv.of("shrink_perturb").period == 1  # 2 updates: max(1, 2 // 10)
    three = interventions.REGISTRY["shrink_perturb"].fixed(interventions.hparams({"sp_period": 3}), 2)
    static = dataclasses.replace(static, iv=dataclasses.replace(static.iv, fixed=(("shrink_perturb", three),)))
    hook = interventions.REGISTRY["shrink_perturb"].after_update
    on = hook(static, dyn, st.params, ctx._replace(update=jnp.int32(2)))  # the 3rd update (1-based)
    off = hook(static, dyn, st.params, ctx._replace(update=jnp.int32(3)))
    k = st.params["actor"]["mlp"]["hidden_1"]["kernel"]
    np.testing.assert_allclose(np.asarray(on["actor"]["mlp"]["hidden_1"]["kernel"]), 0.5 * np.asarray(k))
    np.testing.assert_array_equal(np.asarray(off["actor"]["mlp"]["hidden_1"]["kernel"]), np.asarray(k))
    np.testing.assert_array_equal(np.asarray(on["actor"]["mlp"]["hidden_1"]["bias"]),
                                  np.asarray(st.params["actor"]["mlp"]["hidden_1"]["bias"]))


def test_shrink_perturb_noise_differs_across_a_burst():
    static, dyn, st = _setup("shrink_perturb", sp_shrink=1.0, sp_perturb=1.0)
    hook = interventions.REGISTRY["shrink_perturb"].after_update
    a = hook(static, dyn, st.params, HookContext(jnp.int32(0), jax.random.PRNGKey(1), ()))
    b = hook(static, dyn, st.params, HookContext(jnp.int32(0), jax.random.PRNGKey(2), ()))
    ka, kb = (np.asarray(t["actor"]["mlp"]["hidden_1"]["kernel"]) for t in (a, b))
    assert not np.allclose(ka, kb)


def test_decoupled_weight_decay_at_zero_gradient():
    static, dyn, st = _setup("weight_decay", wd=0.1)
    dyn = dyn._replace(lr=jnp.float32(0.01))
    zero = jax.tree_util.tree_map(jnp.zeros_like, st.params)
    new, _ = ppo.apply_step(static, dyn, st.params, st.opt_state, zero, jnp.int32(0))
    for x, y in zip(jax.tree_util.tree_leaves(new), jax.tree_util.tree_leaves(st.params), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y) * (1 - 0.01 * 0.1), rtol=1e-6)


def test_post_update_order_redo_then_clip_then_shrink():
    static, dyn, st = _setup("shrink_perturb+weight_clipping+redo", wc_bound=0.01, wc_kappa=1.0,
                             sp_shrink=0.5, sp_perturb=0.0, redo_tau=1.0)
    assert interventions.post_update_order() == ("redo", "weight_clipping", "shrink_perturb")
    obs = jax.random.normal(jax.random.PRNGKey(1), (64, 4))
    _, _, hid, _ = actor_forward(static.net, st.params["actor"], obs, {})
    ctx = HookContext(update=jnp.int32(0), key=jax.random.PRNGKey(0), actor_hiddens=hid)
    out = ppo.post_update(static, dyn, st.params, ctx)
    # tau = 1 recycles units (norm sqrt 2 columns); the clip then bounds them at 0.01 and S&P halves
    k = np.asarray(out["actor"]["mlp"]["hidden_0"]["kernel"])
    assert np.abs(k).max() == pytest.approx(0.005, rel=1e-5)


def _burst_updates(period: int, num_updates: int) -> list[int]:
    """1-based updates on which the gate fires, over a whole run."""
    fires = jax.vmap(lambda u: burst_gate(u, period))(jnp.arange(num_updates, dtype=jnp.int32))
    return [int(u) + 1 for u in np.flatnonzero(np.asarray(fires))]


def test_cartpole_burst_sets_are_the_released_codes():
    """The released code loops `for update in range(1, U + 1)` and fires on `update % P == 0`."""
    cfg = dataclasses.replace(_case("redo+shrink_perturb"), total_timesteps=1_000_000)
    static = ppo.make_static(cfg, 1)
    redo_period, sp_period = static.iv.of("redo").period, static.iv.of("shrink_perturb").period
    assert cfg.num_updates == 976 and redo_period == 195 and sp_period == 97
    assert dict(static.iv.schedule) == {"sp_period": 97, "redo_period": 195}
    assert _burst_updates(redo_period, 976) == [195, 390, 585, 780, 975]
    assert _burst_updates(sp_period, 976) == [97 * k for k in range(1, 11)]


@pytest.mark.parametrize("spec", ["redo", "shrink_perturb"])
def test_no_burst_on_the_first_update_of_a_post_training_run(spec):
    """Post-training restarts the update count at 0: the provider's dormant units are not reset (and
    its weights not shrunk) before the adversary has trained at all."""
    from plasticity_backdoor.config import ProviderConfig

    base = _case(spec, redo_tau=1.0, sp_shrink=0.5)  # every unit dormant; a visible shrink
    cfg = dataclasses.replace(base, total_timesteps=1_000_000, threat="post",
                              provider=ProviderConfig(intervention=base.intervention, total_timesteps=1_000_000))
    static, dyn = ppo.make_static(cfg, 1), ppo.make_dyn(cfg)
    st = ppo.init(static, dyn, jax.random.PRNGKey(0))
    obs = jax.random.normal(jax.random.PRNGKey(1), (64, 4))
    _, _, hid, _ = actor_forward(static.net, st.params["actor"], obs, {})
    hook = lambda u: ppo.post_update(static, dyn, st.params, HookContext(jnp.int32(u), jax.random.PRNGKey(0), hid))
    first = hook(0)
    for x, y in zip(jax.tree_util.tree_leaves(first), jax.tree_util.tree_leaves(st.params), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    period = static.iv.of(spec).period
    burst = hook(period - 1)
    assert any(not np.array_equal(np.asarray(x), np.asarray(y)) for x, y in
               zip(jax.tree_util.tree_leaves(burst), jax.tree_util.tree_leaves(st.params), strict=True))
