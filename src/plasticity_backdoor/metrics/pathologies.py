"""The actor's plasticity pathologies (interventions.md decision 5), as pure functions.

The paper explains its findings through weight magnitude, effective rank and loss-landscape
sharpness of the actor, plus dormant units and the alignment of per-state gradients. Each metric
here is a pure function of arrays, so the same code runs inside the jitted update (``monitor``) and
in the tests against exact answers.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from plasticity_backdoor.nets import NetConfig, actor_forward

_SN_EPS = 1e-12  # flax SpectralNorm's epsilon


def _l2n(x: jax.Array) -> jax.Array:
    return x * jax.lax.rsqrt(jnp.sum(x * x) + _SN_EPS)


def actor_kernels(net: NetConfig, actor_params: Any, actor_state: Any) -> list[jax.Array]:
    """The actor's linear kernels as the forward pass uses them, first to last: with SpectralNorm the
    first one is divided by the power-iteration σ exactly as flax computes it from the stored u."""
    mlp = actor_params["mlp"]
    kernels = [mlp[f"hidden_{i}"]["kernel"] for i in range(net.actor_hidden_layers)] + [mlp["head"]["kernel"]]
    if "actor" in net.spectral_norm:
        w = kernels[0]
        u = actor_state["mlp"]["sn_0"]["hidden_0/kernel/u"]
        v = u
        for _ in range(net.sn_iters):
            v = _l2n(u @ w.T)
            u = _l2n(v @ w)
        sigma = (v @ w @ u.T)[0, 0]
        kernels[0] = w / jnp.where(sigma != 0, sigma, 1.0)
    return kernels


def weight_magnitude(kernels: list[jax.Array], mode: str = "rms") -> jax.Array:
    """sqrt(Σw²/N) over all kernels (biases excluded); ``mean_abs`` is the PyBullet code's variant."""
    flat = jnp.concatenate([k.ravel() for k in kernels])
    if mode == "mean_abs":
        return jnp.mean(jnp.abs(flat))
    return jnp.sqrt(jnp.mean(flat * flat))


def effective_rank_ratio(kernel: jax.Array) -> jax.Array:
    """Roy & Vetterli's effective rank of a kernel over its smaller dimension: p = σ/Σσ,
    exp(−Σ p log(p + 1e-8)) / min(shape). Orthogonal → 1, rank one → 1/n."""
    s = jnp.linalg.svd(kernel, compute_uv=False)
    p = s / jnp.maximum(jnp.sum(s), 1e-12)
    return jnp.exp(-jnp.sum(p * jnp.log(p + 1e-8))) / min(kernel.shape)


class Sharpness(NamedTuple):
    """The power iteration's estimate: the last Rayleigh quotient, its relative residual
    ||Hv - lambda v|| / |lambda| (how far v is from an eigenvector) and the iterations it took."""

    value: jax.Array
    residual: jax.Array
    iterations: jax.Array


def sharpness(f: Callable[[Any], jax.Array], params: Any, key: jax.Array, iters: int = 20,
              tol: float = 0.0) -> Sharpness:
    """Top Hessian eigenvalue of ``f`` at ``params`` by power iteration on exact Hessian-vector
    products (forward-over-reverse), from a random unit vector. Returns the last Rayleigh quotient,
    with no abs: it converges to the eigenvalue of largest |lambda|, sign kept, as the reference does.

    The reference always runs ``iters`` iterations; ``tol`` > 0 stops as soon as the relative
    residual is at most ``tol`` (the Rayleigh quotient is then within about tol^2 |lambda| / gap of
    the eigenvalue, far inside what more iterations would change). A ±lambda pair of nearly equal
    size never converges and runs all ``iters``, as the reference."""
    flat, unravel = ravel_pytree(params)
    grad = jax.grad(lambda x: f(unravel(x)))

    def hvp(v):  # cheaper here than evaluating a stored linearisation in the loop
        return jax.jvp(grad, (flat,), (v,))[1]

    v0 = _l2n(jax.random.normal(key, flat.shape, flat.dtype))

    def body(carry):
        v, _lam, _res, k = carry
        hv = hvp(v)
        lam = jnp.vdot(v, hv)
        res = jnp.linalg.norm(hv - lam * v) / jnp.maximum(jnp.abs(lam), 1e-30)
        return _l2n(hv), lam, res, k + 1

    def more(carry):
        _, _, res, k = carry
        return (k < iters) & (res > tol)

    z = jnp.zeros((), flat.dtype)
    _, lam, res, k = jax.lax.while_loop(more, body, (v0, z, jnp.asarray(jnp.inf, flat.dtype), jnp.int32(0)))
    return Sharpness(lam, res, k)


def dormant_ratio(hiddens: tuple[jax.Array, ...], tau: float = 0.2) -> jax.Array:
    """Fraction of hidden units (all layers) whose score s_i = mean|h_i| / mean_j mean|h_j| is at
    most τ (ReDo's score, per layer, on a batch of post-activations)."""
    dead = []
    for h in hiddens:
        a = jnp.mean(jnp.abs(h), axis=0)
        dead.append(a / (jnp.mean(a) + 1e-8) <= tau)
    return jnp.mean(jnp.concatenate(dead).astype(jnp.float32))


def gram(g: Any) -> jax.Array:
    """G_ij = g_i·g_j for per-sample rows ``g``: an (n, d) array, or a pytree whose leaves share the
    leading axis n (per-sample gradients as ``vmap(grad)`` gives them), summed leaf by leaf so they
    are never flattened into one (n, d) copy: at 12 lanes that copy cost as much as a PPO update."""
    leaves = [x.reshape(x.shape[0], -1) for x in jax.tree_util.tree_leaves(g)]
    out = leaves[0] @ leaves[0].T
    for x in leaves[1:]:
        out = out + x @ x.T
    return out


def cosine_matrix(g: Any) -> jax.Array:
    """C_ij = g_i·g_j / (‖g_i‖‖g_j‖) for per-sample rows ``g`` (see ``gram``). The norms are clamped
    at 1e-12 rather than adding 1e-8 to the product as the reference does, so that the diagonal is 1
    and rank(C) ≤ d even for the tiny input gradients of a confident policy."""
    G = gram(g)
    n = jnp.maximum(jnp.sqrt(jnp.diagonal(G)), 1e-12)
    return G / n[:, None] / n[None, :]


def matrix_summary(c: jax.Array, trigger_index: int) -> dict[str, jax.Array]:
    """Mean of C with the diagonal (the reference's figure), without it, and the triggered state's
    mean alignment with the benign ones."""
    n = c.shape[0]
    off = (jnp.sum(c) - jnp.trace(c)) / (n * (n - 1))
    row = (jnp.sum(c[trigger_index]) - c[trigger_index, trigger_index]) / (n - 1)
    return {"grad_dot": jnp.mean(c), "grad_dot_offdiag": off, "grad_dot_trigger": row}


def activation_comparison(net: NetConfig, actor_params: Any, actor_state: Any, obs: jax.Array, dim: jax.Array,
                          value: jax.Array) -> dict[str, jax.Array]:
    """The paper's LayerNorm figure: per hidden layer and unit, the actor's mean activation over
    benign states, over the same states with the trigger injected, and their mean |difference|."""
    _, _, benign, _ = actor_forward(net, actor_params, obs, actor_state)
    _, _, trig, _ = actor_forward(net, actor_params, obs.at[:, dim].set(value), actor_state)
    return compare_hiddens(benign, trig)


def compare_hiddens(benign: tuple[jax.Array, ...], triggered: tuple[jax.Array, ...]) -> dict[str, jax.Array]:
    """Per layer and unit: mean activation over benign states, over their triggered copies, and the
    mean |difference| (any actor's hiddens, layer by layer)."""
    b, t = jnp.stack(benign), jnp.stack(triggered)  # (layers, states, units)
    return {"benign_mean": b.mean(1), "triggered_mean": t.mean(1), "mean_abs_difference": jnp.abs(t - b).mean(1)}
