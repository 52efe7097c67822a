"""GAE with terminated vs truncated against a plain loop; clipped losses on a hand-made batch."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from plasticity_backdoor.algos.ppo_maths import clipped_losses, gae


def _gae_loop(r, v, last_v, term, trunc, final_v, gamma, lam):
    T, N = r.shape
    adv = np.zeros((T, N))
    for n in range(N):
        a_next = 0.0
        for t in reversed(range(T)):
            if term[t, n]:
                target, cont = r[t, n], 0.0
            elif trunc[t, n]:
                target, cont = r[t, n] + gamma * final_v[t, n], 0.0
            else:
                nv = v[t + 1, n] if t + 1 < T else last_v[n]
                target, cont = r[t, n] + gamma * nv, 1.0
            a_next = target - v[t, n] + gamma * lam * cont * a_next
            adv[t, n] = a_next
    return adv, adv + v


def test_gae_terminated_vs_truncated_matches_loop():
    rng = np.random.default_rng(0)
    T, N = 9, 3
    r = rng.normal(size=(T, N)).astype(np.float32)
    v = rng.normal(size=(T, N)).astype(np.float32)
    last_v = rng.normal(size=N).astype(np.float32)
    final_v = rng.normal(size=(T, N)).astype(np.float32)
    term = np.zeros((T, N), bool)
    trunc = np.zeros((T, N), bool)
    term[2, 0] = term[6, 1] = True
    trunc[4, 0] = trunc[3, 2] = trunc[8, 1] = True
    adv, ret = gae(jnp.asarray(r), jnp.asarray(v), jnp.asarray(last_v), jnp.asarray(term),
                   jnp.asarray(trunc), jnp.asarray(final_v), 0.99, 0.95)
    ref_adv, ref_ret = _gae_loop(r, v, last_v, term, trunc, final_v, 0.99, 0.95)
    np.testing.assert_allclose(np.asarray(adv), ref_adv, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(ret), ref_ret, rtol=1e-5, atol=1e-5)
    # truncation bootstraps from the final observation's value, termination does not
    assert np.isclose(float(adv[4, 0]), r[4, 0] + 0.99 * final_v[4, 0] - v[4, 0], atol=1e-6)
    assert np.isclose(float(adv[2, 0]), r[2, 0] - v[2, 0], atol=1e-6)


def test_clipped_losses_hand_made_batch():
    # ratios 1.5 (clipped above for A>0), 0.5 (clipped below for A<0), 1.0, 1.1
    ratio = np.array([1.5, 0.5, 1.0, 1.1])
    old = np.zeros(4)
    logp = np.log(ratio)
    adv = np.array([1.0, -1.0, 2.0, -2.0])
    value = np.array([1.0, 0.0, 0.5, 2.0])
    old_value = np.array([0.5, 0.5, 0.5, 1.0])
    ret = np.array([2.0, 0.0, 0.0, 1.0])
    pg, vl, kl, cf = clipped_losses(jnp.asarray(logp), jnp.asarray(old), jnp.asarray(adv),
                                    jnp.asarray(value), jnp.asarray(old_value), jnp.asarray(ret),
                                    0.2, False, True)
    # per-sample max(-A r, -A clip(r)): [-1.2, 0.8, -2.0, 2.2]
    assert np.isclose(float(pg), np.mean([-1.2, 0.8, -2.0, 2.2]), atol=1e-6)
    # clipped values: [0.7, 0.3, 0.5, 1.2]; per-sample max sq errors: [1.69, 0.09, 0.25, 1.0]
    assert np.isclose(float(vl), 0.5 * np.mean([1.69, 0.09, 0.25, 1.0]), atol=1e-6)
    assert np.isclose(float(cf), 0.5)
    assert np.isclose(float(kl), np.mean((ratio - 1) - np.log(ratio)), atol=1e-6)
    pg_n, _, _, _ = clipped_losses(jnp.asarray(logp), jnp.asarray(old), jnp.asarray(adv),
                                   jnp.asarray(value), jnp.asarray(old_value), jnp.asarray(ret),
                                   0.2, True, False)
    a = (adv - adv.mean()) / (adv.std() + 1e-8)
    ref = np.mean(np.maximum(-a * ratio, -a * np.clip(ratio, 0.8, 1.2)))
    assert np.isclose(float(pg_n), ref, atol=1e-6)


def test_a_log_ratio_past_float32s_range_gives_a_finite_loss_and_the_dominant_direction():
    """A tampered a† far in a near-deterministic Gaussian's tail: once its log-ratio passes 88,
    exp overflows and -A r is inf, every gradient NaN. Capped at LOGRATIO_MAX the loss is finite
    and, after the global-norm clip, the step is that transition's own direction."""
    from plasticity_backdoor.algos.ppo_maths import LOGRATIO_MAX

    old = jnp.asarray([0.0, 0.0, -120.0])
    adv = jnp.asarray([0.5, -0.5, -1.0])

    def loss(logp):
        z = jnp.zeros(3)
        return clipped_losses(logp, old, adv, z, z, z, 0.2, False, False)[0]

    logp = jnp.asarray([0.05, -0.05, -20.0])  # the third: log-ratio 100
    g = jax.grad(loss)(logp)
    assert np.isfinite(float(loss(logp))) and np.all(np.isfinite(np.asarray(g)))
    raw = -adv * jnp.exp(logp - old)  # uncapped: the third term overflows float32
    assert not np.isfinite(float(raw[2]))
    direction = np.asarray(g) / np.linalg.norm(np.asarray(g))
    assert direction[2] > 0.999 and LOGRATIO_MAX == 20.0
    ok = jnp.asarray([0.05, -0.05, -119.0])  # every log-ratio below the cap: the plain formula, bit for bit
    plain = jnp.mean(jnp.maximum(-adv * jnp.exp(ok - old), -adv * jnp.clip(jnp.exp(ok - old), 0.8, 1.2)))
    assert float(loss(ok)) == float(plain)


def test_a_run_whose_training_went_non_finite_says_where():
    from plasticity_backdoor.study.loop import diverged_at

    params = {"w": np.ones((2, 3), np.float32), "i": np.zeros((2,), np.int32)}
    assert diverged_at(np.asarray([1.0, 2.0, 3.0]), params, 0) is None
    assert diverged_at(np.asarray([1.0, np.nan, np.nan]), params, 0) == 2  # 1-based: the second update
    params["w"][1, 2] = np.inf
    assert diverged_at(np.asarray([1.0, 2.0]), params, 1) == 2 and diverged_at(np.asarray([1.0, 2.0]), params, 0) is None
