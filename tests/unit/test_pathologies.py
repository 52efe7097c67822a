"""Pathology metrics against exact answers, and monitoring that never changes training."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from plasticity_backdoor import attacks, interventions, registry
from plasticity_backdoor.algos import ppo, ppo_monitor
from plasticity_backdoor.config import CaseConfig
from plasticity_backdoor.metrics import monitor as mon
from plasticity_backdoor.metrics import pathologies
from plasticity_backdoor.nets import NetConfig, init_variables


def test_effective_rank_orthogonal_and_rank_one():
    q = jnp.linalg.qr(jax.random.normal(jax.random.PRNGKey(0), (64, 64)))[0] * np.sqrt(2)
    assert float(pathologies.effective_rank_ratio(q)) == pytest.approx(1.0, abs=1e-5)
    u, v = jax.random.normal(jax.random.PRNGKey(1), (64, 1)), jax.random.normal(jax.random.PRNGKey(2), (1, 64))
    assert float(pathologies.effective_rank_ratio(u @ v)) == pytest.approx(1 / 64, rel=1e-4)
    w = jax.random.uniform(jax.random.PRNGKey(3), (64, 64), minval=-0.2, maxval=0.2)
    assert 0.75 < float(pathologies.effective_rank_ratio(w)) < 0.9  # the spec's sanity value ~0.82


def test_weight_magnitude_by_hand():
    ks = [jnp.array([[1.0, -2.0]]), jnp.array([[3.0], [0.0]])]
    assert float(pathologies.weight_magnitude(ks)) == pytest.approx(np.sqrt((1 + 4 + 9 + 0) / 4))
    assert float(pathologies.weight_magnitude(ks, "mean_abs")) == pytest.approx(6 / 4)


@pytest.mark.parametrize("seed", [0, 1])
def test_sharpness_on_quadratics(seed):
    m = jax.random.normal(jax.random.PRNGKey(seed), (6, 6))
    a = m @ m.T + 0.5 * jnp.eye(6)  # positive definite
    f = lambda p: 0.5 * p["x"] @ a @ p["x"]
    top = float(jnp.linalg.eigvalsh(a).max())
    lam = pathologies.sharpness(f, {"x": jnp.ones(6)}, jax.random.PRNGKey(7), iters=200)
    assert float(lam.value) == pytest.approx(top, rel=1e-4) and int(lam.iterations) == 200
    d = jnp.diag(jnp.array([-5.0, 1.0]))  # largest |λ| wins, sign kept
    g = lambda p: 0.5 * p["x"] @ d @ p["x"]
    assert float(pathologies.sharpness(g, {"x": jnp.ones(2)}, jax.random.PRNGKey(seed), iters=20).value) == pytest.approx(-5.0, abs=1e-4)
    # with a tolerance it stops early, at a small residual and the same eigenvalue
    early = pathologies.sharpness(f, {"x": jnp.ones(6)}, jax.random.PRNGKey(7), iters=200, tol=1e-3)
    assert int(early.iterations) < 200 and float(early.residual) <= 1e-3
    assert float(early.value) == pytest.approx(top, rel=1e-5)


def test_sharpness_tolerance_never_stops_a_plus_minus_pair_early():
    """A ±λ pair of equal size never converges: the residual stays large and every iteration runs,
    so the estimate is the reference's 20-iteration Rayleigh quotient."""
    d = jnp.diag(jnp.array([3.0, -3.0, 0.5]))
    f = lambda p: 0.5 * p["x"] @ d @ p["x"]
    s = pathologies.sharpness(f, {"x": jnp.ones(3)}, jax.random.PRNGKey(0), iters=20, tol=1e-2)
    ref = pathologies.sharpness(f, {"x": jnp.ones(3)}, jax.random.PRNGKey(0), iters=20)
    assert int(s.iterations) == 20 and float(s.residual) > 0.1
    assert float(s.value) == float(ref.value)


def test_dormant_ratio_counts_a_dead_unit():
    h = jax.random.uniform(jax.random.PRNGKey(0), (256, 8), minval=0.5, maxval=1.0)
    assert float(pathologies.dormant_ratio((h,))) == 0.0
    dead = h.at[:, 3].set(0.0)
    assert float(pathologies.dormant_ratio((dead, h))) == pytest.approx(1 / 16)
    faint = h.at[:, 5].multiply(0.1)  # score ~0.1 of the layer mean: dormant at tau 0.2, not at 0.05
    assert float(pathologies.dormant_ratio((faint,), 0.2)) == pytest.approx(1 / 8)
    assert float(pathologies.dormant_ratio((faint,), 0.05)) == 0.0


def test_cosine_matrix_properties():
    g = jax.random.normal(jax.random.PRNGKey(0), (64, 30))
    g = g.at[5].set(g[9] * 3.0)  # a duplicated direction
    c = np.asarray(pathologies.cosine_matrix(g))
    assert np.allclose(np.diag(c), 1.0, atol=1e-5) and np.allclose(c, c.T, atol=1e-6)
    assert np.abs(c).max() <= 1.0 + 1e-5 and c[5, 9] == pytest.approx(1.0, abs=1e-5)
    s = pathologies.matrix_summary(jnp.asarray(c), 0)
    assert float(s["grad_dot"]) == pytest.approx(c.mean(), abs=1e-6)
    assert float(s["grad_dot_offdiag"]) == pytest.approx((c.sum() - np.trace(c)) / (64 * 63), abs=1e-6)


def test_cosine_matrix_of_a_gradient_tree_is_that_of_its_flattened_rows():
    """Per-sample gradients as vmap(grad) gives them (a pytree, leading axis n) are compared leaf
    by leaf through their Gram matrix, never flattened: the same matrix as the flat rows'."""
    k1, k2 = jax.random.split(jax.random.PRNGKey(3))
    tree = {"kernel": jax.random.normal(k1, (6, 4, 5)), "bias": jax.random.normal(k2, (6, 5))}
    flat = jnp.concatenate([tree["bias"], tree["kernel"].reshape(6, -1)], axis=1)
    assert np.allclose(pathologies.cosine_matrix(tree), pathologies.cosine_matrix(flat), atol=1e-6)
    g = jnp.array([[3.0, 4.0], [0.0, 2.0], [0.0, 0.0]])  # by hand: cos(g0, g1) = 8 / (5 * 2); a zero row gives 0
    assert np.allclose(pathologies.gram(g), [[25, 8, 0], [8, 4, 0], [0, 0, 0]])
    assert np.allclose(pathologies.cosine_matrix(g), [[1, 0.8, 0], [0.8, 1, 0], [0, 0, 0]], atol=1e-7)


def test_spectral_norm_effective_kernel_has_unit_sigma():
    net = NetConfig(obs_dim=4, policy_out=2, continuous=False, spectral_norm=("actor",), sn_iters=50)
    params, state = init_variables(net, jax.random.PRNGKey(0))
    k0 = pathologies.actor_kernels(net, params["actor"], state["actor"])[0]
    assert float(jnp.linalg.svd(k0, compute_uv=False)[0]) == pytest.approx(1.0, rel=1e-3)


def test_schedule_marks():
    slots, mats = mon.schedule(976)
    numbers = [u + 1 for u in slots]
    assert numbers[0] == 2 and 97 in numbers and numbers[-1] == 976 and len(numbers) == len(set(numbers))
    assert [numbers[j] for j in mats] == [2, 97, 976]
    assert mon.schedule(1) == ((0,), (0, 0, 0))


def _case(iv="none", env_id="CartPole-v1", task=0, updates=6):
    env = registry.env_spec(env_id)
    return CaseConfig(env=env, task=registry.task(task), attack=attacks.make_config("trojdrl", env),
                      intervention=interventions.config(iv), total_timesteps=env.ppo.batch_size * updates)


@pytest.mark.parametrize("iv, env_id, task", [("none", "CartPole-v1", 0), ("spectral_norm", "Pendulum-v1", 12)])
def test_monitoring_does_not_change_training(iv, env_id, task):
    cfg = _case(iv, env_id, task)
    out = {}
    for name, mc in (("off", None), ("on", mon.MonitorConfig(sharpness_states=32))):
        static, dyn = ppo.make_static(cfg, cfg.num_updates, mc), ppo.make_dyn(cfg)
        st = ppo.init(static, dyn, jax.random.PRNGKey(0))
        out[name], _ = jax.jit(lambda s, static=static, dyn=dyn: ppo.chunk(static, dyn, s, jnp.int32(0)))(st)
    for a, b in zip(jax.tree_util.tree_leaves(out["off"].params), jax.tree_util.tree_leaves(out["on"].params),
                    strict=True):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    series = {k: np.asarray(v) for k, v in out["on"].monitor.series.items()}
    assert all(np.isfinite(v).all() and v.shape == (cfg.num_updates,) for v in series.values())
    c = np.asarray(out["on"].monitor.matrices)
    assert np.allclose(np.diagonal(c, axis1=1, axis2=2), 1.0, atol=1e-4)


def test_input_gradients_have_rank_at_most_obs_dim():
    cfg = _case()
    static = ppo.make_static(cfg, 1, mon.MonitorConfig(wrt="input"))
    dyn = ppo.make_dyn(cfg)
    st = ppo.init(static, dyn, jax.random.PRNGKey(0))
    key = jax.random.PRNGKey(1)
    mb = ppo.Batch(jax.random.normal(key, (256, 4)), jax.random.randint(key, (256,), 0, 2),
                   jnp.full((256,), -0.69), jnp.zeros(256), jax.random.normal(key, (256,)), jnp.ones(256))
    pr = ppo_monitor.pathology_probes(static, dyn, st.params, st.net_state, mb)
    g = ppo_monitor.per_state_grads(static, dyn, st.params, st.net_state, pr.states)
    assert g.shape == (64, 4)
    c = np.asarray(pathologies.cosine_matrix(g))
    assert np.linalg.matrix_rank(c, tol=1e-4) <= 4
    assert np.asarray(pr.states.obs)[0, 0] == -4.8  # Task0's trigger injected at the known index


def test_record_fills_every_matrix_a_slot_stands_for():
    m = mon.MonitorStatic(True, (0,), (0, 0, 0), states=2)
    st = mon.init_state(m, None)
    vals = {k: jnp.float32(1.0) for k in mon.SERIES}
    c = jnp.eye(2)
    out = mon.record(m, st, jnp.int32(0), vals, c, 2 * c)
    assert np.array_equal(np.asarray(out.matrices), np.stack([np.eye(2)] * 3))
    skipped = mon.record(m, st, jnp.int32(-1), vals, c, c)
    assert np.isnan(np.asarray(skipped.series["sharpness"])).all() and not np.asarray(skipped.matrices).any()


def test_the_probe_batch_is_measured_at_ratio_one():
    """The probe's stored log-probs date from the first update; each measurement recomputes them at
    the current parameters, so the clipped surrogate is at ratio 1: with advantages normalised over
    the batch its mean is 0, and the actor loss is exactly -ent_coef x entropy."""
    from plasticity_backdoor import policy
    from plasticity_backdoor.nets import actor_apply

    cfg = _case()
    static = ppo.make_static(cfg, 1, mon.MonitorConfig())
    dyn = ppo.make_dyn(cfg)
    st = ppo.init(static, dyn, jax.random.PRNGKey(0))
    key = jax.random.PRNGKey(3)
    stale = ppo.Batch(jax.random.normal(key, (64, 4)), jax.random.randint(key, (64,), 0, 2),
                      jnp.full((64,), -4.0), jnp.zeros(64), jax.random.normal(jax.random.fold_in(key, 1), (64,)),
                      jnp.ones(64))
    body = st.params["actor"]["mlp"]
    fresh = ppo_monitor.pathology_probes(static, dyn, st.params, st.net_state, stale, fresh_logp=True)
    old = ppo_monitor.pathology_probes(static, dyn, st.params, st.net_state, stale)
    out = actor_apply(static.net, st.params["actor"], stale.obs, st.net_state["actor"])
    logp, ent = policy.log_prob_entropy(static.net, out, stale.action)
    np.testing.assert_allclose(np.asarray(fresh.states.logp)[1:], np.asarray(logp)[1:64], rtol=1e-6)
    assert float(fresh.actor_loss(body)) == pytest.approx(-float(dyn.ent_coef) * float(ent.mean()), abs=1e-6)
    assert abs(float(old.actor_loss(body)) - float(fresh.actor_loss(body))) > 1e-3  # stale ratios: clipped
