"""Weight Clipping (Elsayed et al. 2024, as the released code): initialise every linear layer
U(-b, b) and clamp kernels (and LayerNorm gains, as the reference) to +-kappa*b after every step.
Dynamic: the algorithm draws both initialisations and keeps this one where ``wc_on``; off, the clamp
is at +-inf (the identity)."""

from __future__ import annotations

import jax.numpy as jnp

from plasticity_backdoor.interventions.base import HParam, Intervention, at_least, map_kernels


class WeightClipping(Intervention):
    name = "weight_clipping"
    label = "Weight Clipping"
    hparams = (
        HParam("wc_bound", 0.2, "> 0", at_least(0.0, strict=True), alias="b", doc="the initialisation U(-b, b)"),
        HParam("wc_kappa", 20.0, "> 0", at_least(0.0, strict=True), doc="kernels clipped to +-kappa * b"),
    )
    rank = 1

    def numbers(self, hp, on):
        f = lambda x: jnp.asarray(x, jnp.float32)
        return {"wc_bound": f(hp["wc_bound"]), "wc_kappa": f(hp["wc_kappa"]), "on": f(1.0 if on else 0.0)}

    def net_flags(self, hp, placement):
        return {"init": "uniform", "init_bound": float(hp["wc_bound"])}

    def program_flags(self, hp):
        """The shared program draws the base scheme and U(-b, b) and keeps one per case."""
        return {"init": "orthogonal", "init_bound": float(hp["wc_bound"])}

    def init_gate(self, numbers):
        return numbers["on"]

    def gate(self, numbers):
        return numbers["on"]

    def after_update(self, static, dyn, params, ctx):
        mine = dyn.iv[self.name]
        c = jnp.where(self.gate(mine) > 0, mine["wc_kappa"] * mine["wc_bound"], jnp.inf)
        return map_kernels(lambda w: jnp.clip(w, -c, c), params, ("kernel", "scale"))


INTERVENTION = WeightClipping()
