"""Sharpness-Aware Minimisation (Foret et al. 2021) as the released code: eps = rho*g/(||g||+1e-12)
over all parameters, the gradient taken again at w+eps on the same minibatch, and the base optimizer
(global-norm clip -> Adam, eps 1e-8) stepping from w with that second gradient. Both passes live in
the one jitted minibatch update; rho = 0 gives plain Adam exactly."""

from __future__ import annotations

import jax
import optax

from plasticity_backdoor.interventions.base import Intervention


class SAM(Intervention):
    name = "sam"
    label = "SAM"
    hparams = ("sam_rho", "sam_adam_eps")
    static = True


def ascent(params: dict, grads: dict, rho: jax.Array) -> dict:
    """w + rho * g / (||g|| + 1e-12): finite at g = 0 (optax.contrib's normalize is not)."""
    scale = rho / (optax.tree.norm(grads) + 1e-12)
    return jax.tree_util.tree_map(lambda p, g: p + scale * g, params, grads)


INTERVENTION = SAM()
