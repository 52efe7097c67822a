"""Weight Clipping (Elsayed et al. 2024, as the released code): initialise every linear layer
U(-b, b) and clamp kernels (and LayerNorm gains, as the reference) to +-kappa*b after every step.
Dynamic: the algorithm draws both initialisations and keeps this one where ``wc_on``; off, the clamp
is at +-inf (the identity)."""

from __future__ import annotations

import jax.numpy as jnp

from plasticity_backdoor.interventions.base import Intervention, map_kernels


class WeightClipping(Intervention):
    name = "weight_clipping"
    label = "Weight Clipping"
    hparams = ("wc_bound", "wc_kappa")

    def net_flags(self, hp, placement):
        return {"init": "uniform", "init_bound": float(hp.wc_bound)}

    def gate(self, dyn):
        return dyn.iv.wc_on

    def post_update(self, static, dyn, params, ctx):
        c = jnp.where(self.gate(dyn) > 0, dyn.iv.wc_kappa * dyn.iv.wc_bound, jnp.inf)
        return map_kernels(lambda w: jnp.clip(w, -c, c), params, ("kernel", "scale"))


INTERVENTION = WeightClipping()
