"""Layer Normalisation: placement paper = Linear -> LN -> tanh on every hidden layer of actor and
critic; reference = Linear -> tanh -> LN, critic only (eps 1e-5, affine, as torch)."""

from __future__ import annotations

from plasticity_backdoor.interventions.base import HParam, Intervention, at_least


class LayerNorm(Intervention):
    name = "layer_norm"
    label = "Layer Normalization"
    hparams = (HParam("ln_eps", 1e-5, "> 0", at_least(0.0, strict=True), static=True,
                      doc="LayerNorm's epsilon (torch's 1e-5; flax's default is 1e-6)"),)
    static = True
    placed = True

    def net_flags(self, hp, placement):
        if placement == "paper":
            return {"layer_norm": ("actor", "critic"), "ln_position": "pre", "ln_eps": float(hp["ln_eps"])}
        return {"layer_norm": ("critic",), "ln_position": "post", "ln_eps": float(hp["ln_eps"])}


INTERVENTION = LayerNorm()
