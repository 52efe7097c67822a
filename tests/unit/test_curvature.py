"""The audit's curvature: Lanczos and power iteration on an exact quadratic, and the policy Fisher
(Gauss-Newton) of a linear-softmax actor against its closed form."""

import jax
import jax.numpy as jnp
import numpy as np

from plasticity_backdoor.metrics import curvature, pathologies


def _quadratic(n=24, seed=0):
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    eig = np.concatenate([[9.0, 4.0], rng.uniform(-3.0, 3.0, n - 2)])
    return (q * eig) @ q.T, eig


def test_lanczos_and_power_iteration_find_lambda_max_of_a_quadratic():
    a, eig = _quadratic()
    A = jnp.asarray(a, jnp.float32)
    f = lambda th: 0.5 * th @ A @ th
    mv, dim = curvature.hessian_matvec(f, jnp.zeros(a.shape[0]))
    got = curvature.lanczos(mv, dim, jax.random.PRNGKey(1), steps=30)
    assert abs(float(got.top) - eig.max()) < 1e-4
    assert float(got.residual) < 1e-3
    pw = pathologies.sharpness(f, jnp.zeros(a.shape[0]), jax.random.PRNGKey(2), iters=200)
    assert abs(float(pw.value) - eig.max()) < 1e-4


def test_lanczos_reports_an_unconverged_estimate():
    a, _ = _quadratic(n=200, seed=3)
    A = jnp.asarray(a, jnp.float32)
    mv, dim = curvature.hessian_matvec(lambda th: 0.5 * th @ A @ th, jnp.zeros(200))
    few = curvature.lanczos(mv, dim, jax.random.PRNGKey(0), steps=3)
    assert float(few.residual) > 1e-2  # three steps can't pin the top of 200 eigenvalues


def test_fisher_of_a_linear_softmax_actor_matches_the_hand_computation():
    rng = np.random.default_rng(0)
    s = rng.normal(size=(16, 3)).astype(np.float32)
    w = rng.normal(size=(3, 4)).astype(np.float32) * 0.5
    out = lambda W: (jnp.asarray(s) @ W, None)
    mv, dim = curvature.fisher_matvec(out, jnp.asarray(w), continuous=False)
    F = np.stack([np.asarray(mv(e)) for e in np.eye(dim, dtype=np.float32)], axis=1)
    # F[(i,a),(j,b)] = mean_s s_i s_j (p_a delta_ab - p_a p_b), parameters flattened row-major (i, a)
    logits = s @ w
    p = np.exp(logits - logits.max(1, keepdims=True))
    p /= p.sum(1, keepdims=True)
    want = np.zeros((3, 4, 3, 4))
    for k in range(len(s)):
        cov = np.diag(p[k]) - np.outer(p[k], p[k])
        want += np.einsum("i,j,ab->iajb", s[k], s[k], cov)
    want = (want / len(s)).reshape(12, 12)
    np.testing.assert_allclose(F, want, atol=1e-5)
    top = curvature.lanczos(mv, dim, jax.random.PRNGKey(0), steps=12)
    assert abs(float(top.top) - np.linalg.eigvalsh(want).max()) < 1e-4


def test_gaussian_kl_is_zero_at_theta0_and_its_hessian_is_sigma_weighted():
    mean0, ls = jnp.asarray([[0.3, -0.2]]), jnp.asarray([0.1, -0.5])
    assert float(curvature.kl(True, (mean0, ls), (mean0, ls))[0]) == 0.0
    mv, dim = curvature.fisher_matvec(lambda m: (m, ls), mean0, continuous=True)
    F = np.stack([np.asarray(mv(e)) for e in np.eye(dim, dtype=np.float32)], axis=1)
    np.testing.assert_allclose(F, np.diag(np.exp(-2 * np.asarray(ls))), rtol=1e-5)
