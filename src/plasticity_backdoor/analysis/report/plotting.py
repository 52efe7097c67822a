"""What every figure shares: matplotlib without a display, saving a figure, and the settings in the
paper's order.
"""

from __future__ import annotations

from plasticity_backdoor.interventions.combinations import COMBINATIONS, SINGLE


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, path: str, dpi: int = 120) -> str:
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def _in_order(present) -> list[str]:
    """Settings in the paper's order (None, the seven, the combinations), then any others."""
    known = ["none", *SINGLE, *COMBINATIONS]
    return [s for s in known if s in present] + sorted(set(present) - set(known))
