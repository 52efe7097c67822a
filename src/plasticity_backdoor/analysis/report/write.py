"""``write_report``: the store (and any exports) read once, every table and figure written, and the
whole put together as report.md and index.html, with the figures' captions and the monitor's
settings in the header. The one place that knows the report's order.
"""

from __future__ import annotations

import html
import json
import os
from collections import defaultdict
from typing import Any

from plasticity_backdoor.analysis import claims
from plasticity_backdoor.analysis.report.paper import paper_tables, setting_label
from plasticity_backdoor.analysis.report.rendering import Table
from plasticity_backdoor.analysis.report.run_figures import (
    fig_asr_btp,
    fig_asr_btp_contours,
    fig_impact,
    fig_post_cells,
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
    conventional_table,
    diagnosis,
    effect_tables,
    iqm_table,
    load_runs,
    mpe_table,
)
from plasticity_backdoor.study.store import Store, gather

CAPTIONS = {
    "impact": "Change of ASR and BTP against None per intervention and env: bars far from 0 are the "
              "interventions that matter; compare the TM-Scratch row with TM-Post.",
    "asr_btp": "Every run's (BTP, ASR) per setting: a good defence sits bottom right, a strong attack top right.",
    "post_cells": "Each robotic and physics-control TM-Post cell: None's and each intervention's ASR, a point per seed "
                  "under each log-prob rule (released: circles, recomputed: squares), their mean with its 95% "
                  "t-interval over seeds, and the paper's value (a star: the env's own cell; a hollow diamond: "
                  "the mean over the env's category, where the paper gives no cell of this env).",
    "asr_btp_contours": "Where each setting's runs concentrate (x: None's densest point): a shift away from the "
                        "x is the setting's effect.",
    "rank_heatmaps": "Mean rank per task and setting on each pathology (1 = smallest weight magnitude / "
                     "sharpness, largest effective rank): a column uniformly light is a consistent effect.",
    "grad_dot": "Cosines between per-state gradients at the end of training, triggered state framed: an "
                "orthogonal (pale) frame means the backdoor state's gradient is apart from the benign ones.",
    "curves": "None's pathology curves, conventional vs under attack (min-max bands; TM-Post's post-training "
              "apart, as it starts from a trained agent): the gap is what the backdoor does to training.",
    "sam_sharpness": "Sharpness over training, None vs SAM under attack, and every setting's final sharpness: "
                     "SAM's curve far below None's is the compression the paper reports.",
    "second_layer": "|w| of the actor's second layer per setting, TM-Scratch above TM-Post: darker panels are "
                    "smaller weights (Weight Clipping's), larger post-trained weights are what WC then clips.",
    "activations": "The first hidden layer's mean activation per unit for benign and triggered states: the "
                   "closer the two curves, the less the trigger stands out (LayerNorm's effect in the paper).",
    "vectors": "Each intervention's mean rank per pathology (bars) against the paper's (ticks): the lowest "
               "bar of a colour is the setting that best controls that pathology.",
    "detection_roc": "Sharpness-based detection from the monitored series (`pbd detect`): ROC on the test seeds "
                     "of attacked vs matched clean runs, each feature z-scored against the calibration seeds' clean "
                     "runs; curves above the diagonal separate backdoored agents.",
}


def monitor_settings(store: Store) -> str | None:
    """One sentence on how the stored pathologies were measured: the sharpness's states and power
    iterations, and how many runs predate the whole-minibatch default (their sharpness used the
    first 64 states, and their probe metrics stale log-probs)."""
    counts: dict[tuple, int] = defaultdict(int)
    for (value,) in store.db.execute("SELECT value FROM artifacts WHERE name='pathology_settings'"):
        v = json.loads(value)
        counts[(v.get("sharpness_states"), v.get("iters"), v.get("sharpness_tol"))] += 1
    if not counts:
        return None
    parts = []
    for (states, iters, tol), n in sorted(counts.items(), key=lambda kv: -kv[1]):
        if states is None:
            parts.append(f"{n} runs stored before the whole-minibatch default (sharpness on the first 64 "
                         "states; probe metrics at stale log-probs): rerun them to compare")
        else:
            stop = f", stopping at residual {tol}" if tol else ""
            parts.append(f"{n} runs with sharpness on {states} states (the whole minibatch), "
                         f"{iters} power iterations{stop}")
    return "Pathology monitor: " + "; ".join(parts) + "."


def write_report(db: str, out: str, exports: tuple[str, ...] = ()) -> dict[str, Any]:
    """Write the whole report into ``out``; returns what was written and what was missing.
    ``exports``: ``pbd export`` CSVs whose runs the store lacks join the tables and the claims (a
    study whose first store is published only as its export); figures that need series draw the
    store's runs."""
    store = Store(db, create=False)
    table = gather(store, exports)
    loaded = load_runs(store, table)
    every = [r for r in loaded if not claims.diverged(r)]  # non-finite training measures nothing
    broke = len(loaded) - len(every)
    measured = [r for r in every if not claims.asr_missing(r)]  # no triggered sample: no ASR
    unsampled, every = len(every) - len(measured), measured
    from_store = len(store.done())
    runs = [r for r in every if r.get("algo", "ppo") == "ppo"]  # the main study's tables and figures
    os.makedirs(os.path.join(out, "tables"), exist_ok=True)
    os.makedirs(os.path.join(out, "figures"), exist_ok=True)
    tables = [effect_tables(runs, t, k) for t in ("scratch", "post") for k in ("interventions", "combinations")]
    tables += [iqm_table(runs), conventional_table(runs), mpe_table(every)]
    diag, vectors = diagnosis(runs)
    tables.append(diag)
    typed = claims.runs_from_rows(*table)
    found = claims.all_claims(typed, paper_tables(), setting_label,
                              claims.released_beside(exports[0] if exports else db))
    tables.insert(0, Table("claims", "The paper's claims on this store (verdict rules: analysis/claims.py)",
                           claims.COLUMNS, [c.row() for c in found]))
    for t in tables:
        for ext, text in (("md", t.markdown()), ("tex", t.latex()), ("csv", t.csv())):
            with open(os.path.join(out, "tables", f"{t.name}.{ext}"), "w", encoding="utf-8") as f:
                f.write(text)
    figs, missing = [], []
    for name, fn, args in (("impact", fig_impact, (runs,)), ("asr_btp", fig_asr_btp, (runs,)),
                           ("asr_btp_contours", fig_asr_btp_contours, (runs,)),
                           ("rank_heatmaps", fig_rank_heatmaps, (runs,)), ("post_cells", fig_post_cells, (runs,)),
                           ("grad_dot", fig_grad_dot, (store, runs)),
                           ("curves", fig_curves, (store, runs)), ("sam_sharpness", fig_sam_sharpness, (store, runs)),
                           ("second_layer", fig_second_layer, (store, runs)),
                           ("activations", fig_activations, (store, runs)), ("vectors", fig_vectors, (vectors,)),
                           ("detection_roc", fig_detection_roc, (store, typed))):
        p = fn(*args, os.path.join(out, "figures", f"{name}.png"))
        (figs if p else missing).append(name)
    status = store.status()
    monitored = monitor_settings(store)
    store.close()
    joined = (f" Tables and claims also read {len(loaded) - from_store} runs of "
              f"{', '.join(os.path.basename(p) for p in exports)} that the store lacks." if exports else "")
    if broke:
        joined += (f" {broke} runs whose training went non-finite (diverged_at) are left out of every table and "
                   "figure; the claims table lists them.")
    if unsampled:
        joined += (f" {unsampled} runs without a triggered evaluation sample (no ASR) are left out of every table "
                   "and figure.")
    md = [f"# Study report: {os.path.basename(db)}", "",
          f"{status['runs_done']} of {status['runs_expected']} runs done ({status['runs_missing']} missing), "
          f"{status['cases']} cases.{joined}", "", *([monitored, ""] if monitored else [])]
    md += [t.markdown() for t in tables]
    md += [f"![{f}](figures/{f}.png)\n\n{CAPTIONS.get(f, '')}\n" for f in figs]
    if missing:
        md.append("Figures not drawn (no data for them yet): " + ", ".join(missing) + "\n")
    with open(os.path.join(out, "report.md"), "w", encoding="utf-8") as f:
        f.write("\n".join(md))
    style = ("body{font-family:sans-serif;max-width:1100px;margin:auto;padding:0 1em}table{border-collapse:collapse;"
             "font-size:13px}td,th{border:1px solid #ccc;padding:2px 6px;vertical-align:top}img{max-width:100%}"
             "th{background:#f3f3f3}td.ok{background:#d9f2d9}td.part{background:#fff3cd}td.bad{background:#f8d7da}"
             "td.open{background:#eee}td.null{background:#dde7f5}td.up{color:#b00}td.down{color:#06c}.caption{color:#555;font-size:13px;"
             "margin-top:0}nav ol{columns:2;font-size:13px}details{margin:.5em 0}")
    body = [f"<h1>Study report: {html.escape(os.path.basename(db))}</h1>",
            f"<p>{status['runs_done']} of {status['runs_expected']} runs done ({status['runs_missing']} missing), "
            f"{status['cases']} cases.{html.escape(joined)} Tables as <a href='tables/'>Markdown, LaTeX and "
            "CSV</a>.</p>",
            *([f"<p>{html.escape(monitored)}</p>"] if monitored else [])]
    toc = "".join(f"<li><a href='#{t.name}'>{html.escape(t.title)}</a></li>" for t in tables)
    toc += "".join(f"<li><a href='#fig-{f}'>figure: {f}</a></li>" for f in figs)
    body.append(f"<nav><b>Contents</b><ol>{toc}</ol></nav>")
    body += [t.html() for t in tables]
    body += [f"<h3 id='fig-{f}'>{f}</h3><img src='figures/{f}.png' alt='{f}'>"
             f"<p class='caption'>{html.escape(CAPTIONS.get(f, ''))}</p>" for f in figs]
    if missing:
        body.append(f"<p>Figures not drawn (no data for them yet): {', '.join(missing)}</p>")
    with open(os.path.join(out, "index.html"), "w", encoding="utf-8") as f:
        f.write(f"<!doctype html><html><head><meta charset='utf-8'><style>{style}</style>"
                f"<title>Study report</title></head><body>{''.join(body)}</body></html>")
    return {"out": out, "tables": [t.name for t in tables], "figures": figs, "missing_figures": missing,
            "runs": len(every)}
