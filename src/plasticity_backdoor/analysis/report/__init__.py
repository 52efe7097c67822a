"""`pbd report`: a study store -> index.html, Markdown / LaTeX / CSV tables and PNG figures.

Every table with a counterpart in the paper shows the paper's value beside ours. A partial store
gives a partial report: each section says what it is missing instead of failing.

The package, each module importing only those above it:

- ``paper``: the paper's labels (settings, attacks, threat models) and its packaged tables;
- ``rendering``: ``Table``, rows of cells written as Markdown, LaTeX, CSV and HTML;
- ``tables``: the store's runs loaded, and every table of ours beside the paper's;
- ``plotting``: what the figures share (matplotlib, saving, the paper's order of settings);
- ``run_figures``: the figures drawn from the runs alone;
- ``store_figures``: the figures that read the store's series and artifacts;
- ``write``: ``write_report``, the whole report put together.
"""

from importlib import resources as resources  # the packaged data, as the single module exposed it

from plasticity_backdoor.analysis.report.paper import (
    ATTACK_LABELS,
    CATEGORIES,
    THREAT_LABELS,
    paper_table,
    paper_tables,
    setting_label,
)
from plasticity_backdoor.analysis.report.rendering import LONG_CELL, VERDICT_CLASS, Table
from plasticity_backdoor.analysis.report.run_figures import (
    density,
    fig_asr_btp,
    fig_asr_btp_contours,
    fig_impact,
    fig_rank_heatmaps,
    fig_vectors,
)
from plasticity_backdoor.analysis.report.store_figures import (
    fig_activations,
    fig_curves,
    fig_detection_roc,
    fig_grad_dot,
    fig_sam_sharpness,
    fig_second_layer,
)
from plasticity_backdoor.analysis.report.tables import (
    MPE_ENVS,
    conventional_table,
    diagnosis,
    effect_tables,
    iqm_table,
    load_runs,
    mpe_table,
    significance,
)
from plasticity_backdoor.analysis.report.write import CAPTIONS, monitor_settings, write_report

__all__ = [  # in the order the single module defined them (the API page follows it)
    "ATTACK_LABELS", "CATEGORIES", "THREAT_LABELS", "setting_label", "paper_tables", "paper_table", "Table",
    "LONG_CELL", "VERDICT_CLASS", "CAPTIONS", "load_runs", "significance", "effect_tables", "iqm_table",
    "conventional_table", "MPE_ENVS", "mpe_table", "diagnosis", "fig_impact", "fig_asr_btp", "density",
    "fig_asr_btp_contours", "fig_sam_sharpness", "fig_rank_heatmaps", "fig_grad_dot", "fig_second_layer",
    "fig_activations", "fig_detection_roc", "fig_vectors", "fig_curves", "monitor_settings", "write_report",
]
