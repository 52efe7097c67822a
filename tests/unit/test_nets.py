"""Network initialisation as the released code's ``layer_init``."""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest

from plasticity_backdoor.nets import NetConfig, init_variables


@pytest.mark.parametrize("continuous, gain", [(False, 0.01), (True, math.sqrt(2.0))])
def test_policy_head_orthogonal_gain(continuous, gain):
    """Only the discrete logits head is scaled by 0.01; the continuous mean head keeps sqrt 2. An
    orthogonal (in, out) kernel with gain g has K^T K = g^2 I."""
    cfg = NetConfig(obs_dim=5, policy_out=3, continuous=continuous)
    params, _ = init_variables(cfg, jax.random.PRNGKey(0))
    k = np.asarray(params["actor"]["mlp"]["head"]["kernel"], np.float64)
    assert k.shape == (64, 3)
    np.testing.assert_allclose(k.T @ k, gain**2 * np.eye(3), rtol=1e-5, atol=1e-7 * gain**2)
    hidden = np.asarray(params["actor"]["mlp"]["hidden_1"]["kernel"], np.float64)
    np.testing.assert_allclose(hidden.T @ hidden, 2.0 * np.eye(64), atol=1e-5)
    v = np.asarray(params["critic"]["mlp"]["head"]["kernel"], np.float64)
    assert (v.T @ v).item() == pytest.approx(1.0, rel=1e-5)
