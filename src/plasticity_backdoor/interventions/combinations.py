"""The paper's combinations, as sets of the seven interventions (interventions.md decision 4)."""

from __future__ import annotations

SINGLE = ("shrink_perturb", "weight_clipping", "spectral_norm", "weight_decay", "layer_norm", "redo", "sam")

COMBINATIONS: dict[str, tuple[str, ...]] = {
    "swiss_cheese": ("weight_decay", "layer_norm"),
    "plastic": ("layer_norm", "sam", "redo"),
    "lac": ("weight_clipping", "layer_norm"),
    "slac": ("weight_clipping", "layer_norm", "sam"),
    "ssw": ("weight_clipping", "spectral_norm", "sam"),
    "all": SINGLE,
}

LABELS = {"swiss_cheese": "Swiss Cheese", "plastic": "Plastic", "lac": "Lac", "slac": "SLac",
          "ssw": "SSW", "all": "All"}
