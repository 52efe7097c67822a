"""Weight Decay, decoupled (AdamW): the step adds wd*theta to Adam's direction before the annealed
learning rate scales it, over all parameters (torch AdamW decays biases, LN and log-std too)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from plasticity_backdoor.interventions.base import HParam, Intervention, at_least


class WeightDecay(Intervention):
    name = "weight_decay"
    label = "Weight Decay"
    hparams = (HParam("wd", 1e-5, ">= 0", at_least(0.0), doc="the decoupled decay coefficient"),)

    def numbers(self, hp, on):
        """Off, the coefficient is 0: the step adds 0 * theta (the identity)."""
        return {"wd": jnp.asarray(hp["wd"] if on else 0.0, jnp.float32)}

    def gate(self, numbers):
        return numbers["wd"]

    def direction(self, updates, params, numbers):
        return decoupled(updates, params, numbers["wd"])


def decoupled(updates: dict, params: dict, wd: jax.Array) -> dict:
    """Adam direction + wd * theta (then params <- params - lr * result)."""
    return jax.tree_util.tree_map(lambda u, p: u + wd * p, updates, params)


INTERVENTION = WeightDecay()
