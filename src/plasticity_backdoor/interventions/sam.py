"""Sharpness-Aware Minimisation (Foret et al. 2021) as the released code: eps = rho*g/(||g||+1e-12)
over all parameters, the gradient taken again at w+eps on the same minibatch, and the base optimizer
(global-norm clip -> Adam, eps 1e-8) stepping from w with that second gradient. Both passes live in
the one jitted minibatch update; rho = 0 gives plain Adam exactly."""

from __future__ import annotations

import jax
import optax

from plasticity_backdoor.interventions.base import HParam, Intervention, at_least


class SAM(Intervention):
    name = "sam"
    label = "SAM"
    hparams = (
        HParam("sam_rho", 0.01, ">= 0 and finite", lambda v: 0 <= v < float("inf"), doc="the ascent radius rho"),
        HParam("sam_adam_eps", 1e-8, "> 0", at_least(0.0, strict=True), static=True,
               doc="the base optimizer's Adam eps (the reference's SAM base is torch Adam, eps 1e-8)"),
    )
    static = True

    def gradient(self, grad_fn, params, grads, aux, numbers):
        """The gradient again at w + rho g / ||g||, on the same minibatch."""
        return grad_fn(ascent(params, grads, numbers["sam_rho"]))

    def adam_eps(self, fixed, eps):
        return float(fixed.sam_adam_eps)


def ascent(params: dict, grads: dict, rho: jax.Array) -> dict:
    """w + rho * g / (||g|| + 1e-12): finite at g = 0 (optax.contrib's normalize is not)."""
    scale = rho / (optax.tree.norm(grads) + 1e-12)
    return jax.tree_util.tree_map(lambda p, g: p + scale * g, params, grads)


INTERVENTION = SAM()
