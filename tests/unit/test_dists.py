"""Log-probs and entropies against scipy."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from scipy import stats

from plasticity_backdoor import dists


def test_categorical_matches_scipy():
    logits = jnp.asarray([[0.3, -1.2, 2.0], [0.0, 0.0, 0.0]], jnp.float32)
    p = np.asarray(jax.nn.softmax(logits, -1), np.float64)
    actions = jnp.asarray([2, 1])
    lp = dists.categorical_log_prob(logits, actions)
    for i, a in enumerate([2, 1]):
        assert np.isclose(float(lp[i]), np.log(p[i, a]), atol=1e-6)
        assert np.isclose(float(dists.categorical_entropy(logits)[i]), stats.entropy(p[i]), atol=1e-6)


def test_gaussian_matches_scipy():
    mean = jnp.asarray([[0.5, -1.0]], jnp.float32)
    log_std = jnp.asarray([0.2, -0.7], jnp.float32)
    a = jnp.asarray([[1.1, -0.4]], jnp.float32)
    std = np.exp(np.asarray(log_std, np.float64))
    ref = stats.norm(np.asarray(mean[0], np.float64), std)
    assert np.isclose(float(dists.gaussian_log_prob(mean, log_std, a)[0]),
                      ref.logpdf(np.asarray(a[0], np.float64)).sum(), atol=1e-5)
    assert np.isclose(float(dists.gaussian_entropy(mean, log_std)[0]), ref.entropy().sum(), atol=1e-5)


def test_samples_follow_the_distribution():
    key = jax.random.PRNGKey(0)
    logits = jnp.log(jnp.asarray([0.2, 0.8]))
    s = dists.categorical_sample(key, jnp.broadcast_to(logits, (20000, 2)))
    assert abs(float(s.mean()) - 0.8) < 0.02
    g = dists.gaussian_sample(key, jnp.zeros((20000, 1)), jnp.log(jnp.asarray([2.0])))
    assert abs(float(g.std()) - 2.0) < 0.05
