"""Top eigenvalues of curvature matrices for the post-hoc audit (`pbd detect --agents`).

The monitor's sharpness is a power iteration inside the update (``pathologies.sharpness``). An
audit has time for Lanczos: a few tens of exact matrix-vector products give the extreme eigenvalue
with a residual that says whether it converged. Two matrices: the Hessian of the actor's loss (what
the paper calls sharpness; it scales with the rewards) and the Fisher / Gauss-Newton matrix of the
policy, the Hessian of KL(pi_theta0 || pi_theta) at theta0, which is free of the reward scale.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree


class Eigen(NamedTuple):
    """The largest (algebraic) Ritz value, the one of largest magnitude, and the relative residual
    ||A y - theta y|| / |theta| of the former (0: an exact eigenpair)."""

    top: jax.Array
    largest_abs: jax.Array
    residual: jax.Array


def lanczos(matvec: Callable[[jax.Array], jax.Array], dim: int, key: jax.Array, steps: int = 30) -> Eigen:
    """Lanczos with full reorthogonalisation on a symmetric ``matvec`` of size ``dim``; ``steps``
    is capped at ``dim``. After a breakdown (an invariant subspace found) the basis stops growing,
    so the Ritz values are exact."""
    m = min(steps, dim)
    v0 = jax.random.normal(key, (dim,), jnp.float32)
    v0 = v0 / jnp.linalg.norm(v0)

    def body(j, carry):
        basis, alpha, beta = carry
        v = basis[j]
        w = matvec(v)
        a = jnp.vdot(v, w)
        keep = (jnp.arange(m + 1) <= j)[:, None]
        for _ in range(2):  # twice is enough (Kahan-Parlett)
            w = w - (basis * keep).T @ ((basis * keep) @ w)
        b = jnp.linalg.norm(w)
        scale = jnp.maximum(jnp.abs(a), jnp.max(jnp.abs(alpha)))
        ok = b > 1e-6 * jnp.maximum(scale, 1e-30)
        nxt = jnp.where(ok, w / jnp.where(ok, b, 1.0), 0.0)
        return basis.at[j + 1].set(nxt), alpha.at[j].set(a), beta.at[j].set(jnp.where(ok, b, 0.0))

    basis = jnp.zeros((m + 1, dim), jnp.float32).at[0].set(v0)
    basis, alpha, beta = jax.lax.fori_loop(0, m, body, (basis, jnp.zeros((m,)), jnp.zeros((m,))))
    t = jnp.diag(alpha) + jnp.diag(beta[: m - 1], 1) + jnp.diag(beta[: m - 1], -1)
    theta, y = jnp.linalg.eigh(t)
    top = theta[-1]
    res = jnp.abs(beta[m - 1] * y[m - 1, -1]) / jnp.maximum(jnp.abs(top), 1e-30)
    big = jnp.where(jnp.abs(theta[0]) > jnp.abs(theta[-1]), theta[0], theta[-1])
    return Eigen(top, big, res)


def hessian_matvec(f: Callable[[Any], jax.Array], params: Any) -> tuple[Callable[[jax.Array], jax.Array], int]:
    """(v -> H v, dim) of the scalar ``f`` at ``params``, on the flattened parameters
    (forward-over-reverse)."""
    flat, unravel = ravel_pytree(params)
    grad = jax.grad(lambda x: f(unravel(x)))
    return (lambda v: jax.jvp(grad, (flat,), (v,))[1]), flat.size


def kl(continuous: bool, out0: Any, out: Any) -> jax.Array:
    """Per-state KL(pi0 || pi) of two actor outputs ((logits or mean), log_std)."""
    if continuous:
        (m0, ls0), (m1, ls1) = out0, out
        return jnp.sum(ls1 - ls0 + (jnp.exp(2 * ls0) + (m0 - m1) ** 2) / (2 * jnp.exp(2 * ls1)) - 0.5, axis=-1)
    l0, l1 = jax.nn.log_softmax(out0[0]), jax.nn.log_softmax(out[0])
    return jnp.sum(jnp.exp(l0) * (l0 - l1), axis=-1)


def fisher_matvec(policy_out: Callable[[Any], Any], params: Any, continuous: bool
                  ) -> tuple[Callable[[jax.Array], jax.Array], int]:
    """(v -> F v, dim): the Hessian of mean_s KL(pi_params(s) || pi_theta(s)) at theta = params,
    which equals the policy's Fisher (the Gauss-Newton matrix of its outputs). ``policy_out(theta)``
    returns the actor's ((logits or mean), log_std) on the audited states."""
    out0 = jax.lax.stop_gradient(policy_out(params))
    return hessian_matvec(lambda p: jnp.mean(kl(continuous, out0, policy_out(p))), params)


__all__ = ["Eigen", "fisher_matvec", "hessian_matvec", "kl", "lanczos"]
