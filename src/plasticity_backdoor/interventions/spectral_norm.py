"""Spectral Normalisation (Gogianu et al. 2021): the first linear layer's kernel divided by its top
singular value, estimated by power iteration (flax ``SpectralNorm``). The power-iteration state is
advanced only in the loss forward; rollouts, evaluation and SAM's perturbed pass leave it alone.
Placement paper: actor and critic; reference: critic only."""

from __future__ import annotations

from plasticity_backdoor.interventions.base import HParam, Intervention


class SpectralNorm(Intervention):
    name = "spectral_norm"
    label = "Spectral Normalization"
    hparams = (HParam("sn_iters", 3, "an integer >= 1", lambda v: v >= 1, static=True, alias="power iterations",
                      doc="power iterations per forward"),)
    static = True
    placed = True

    def net_flags(self, hp, placement):
        nets = ("actor", "critic") if placement == "paper" else ("critic",)
        return {"spectral_norm": nets, "sn_iters": int(hp["sn_iters"])}


INTERVENTION = SpectralNorm()
