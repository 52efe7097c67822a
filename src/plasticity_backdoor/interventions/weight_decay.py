"""Weight Decay, decoupled (AdamW): the step adds wd*theta to Adam's direction before the annealed
learning rate scales it, over all parameters (torch AdamW decays biases, LN and log-std too)."""

from __future__ import annotations

import jax

from plasticity_backdoor.interventions.base import Intervention


class WeightDecay(Intervention):
    name = "weight_decay"
    label = "Weight Decay"
    hparams = ("wd",)


def decoupled(updates: dict, params: dict, wd: jax.Array) -> dict:
    """Adam direction + wd * theta (then params <- params - lr * result)."""
    return jax.tree_util.tree_map(lambda u, p: u + wd * p, updates, params)


INTERVENTION = WeightDecay()
