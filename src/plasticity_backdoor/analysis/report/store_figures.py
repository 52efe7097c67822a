"""The figures that read the store beyond the runs' table: the monitored series (the pathology curves,
SAM's sharpness) and the saved artifacts (gradient alignment, the second layer's weights,
activations), and the detection ROC from the monitored features. A store without them draws none.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from plasticity_backdoor.analysis.report.paper import ATTACK_LABELS, THREAT_LABELS, setting_label
from plasticity_backdoor.analysis.report.plotting import _in_order, _plt, _save
from plasticity_backdoor.interventions.combinations import SINGLE
from plasticity_backdoor.study.store import Store


def _series(store: Store, r: dict, name: str) -> tuple[np.ndarray, np.ndarray] | None:
    row = store.db.execute("SELECT x, y FROM series WHERE case_id=? AND seed=? AND name=?",
                           (r["case_id"], r["seed"], f"pathology/{name}")).fetchone()
    if not row:
        return None
    return np.asarray(json.loads(row[0]), float), np.asarray(json.loads(row[1]), float)


def fig_sam_sharpness(store: Store, runs: list[dict], path: str) -> str | None:
    """SAM's sharpness compression: the loss landscape's top Hessian eigenvalue over training with
    None vs SAM under attack (median, interquartile band: power iteration can return a negative
    top eigenvalue, which a mean would drag around), and the final sharpness of every setting."""
    attacked = [r for r in runs if r["attack"] != "none"]
    curves: dict[str, list[np.ndarray]] = {}
    finals: dict[str, list[float]] = {}
    t = np.linspace(0, 100, 50)
    for r in attacked:
        got = _series(store, r, "sharpness")
        if got is None:
            continue
        x, y = got
        finals.setdefault(r["intervention"], []).append(float(y[-1]))
        if r["intervention"] in ("none", "sam"):
            curves.setdefault(r["intervention"], []).append(np.interp(t / 100, x / max(x.max(), 1), y))
    if not finals:
        return None
    plt = _plt()
    fig, (a, b) = plt.subplots(1, 2, figsize=(13, 4.2), gridspec_kw={"width_ratios": [1, 1.4]})
    for s, color in (("none", "tab:gray"), ("sam", "tab:red")):
        if s in curves:
            ys = np.asarray(curves[s])
            a.plot(t, np.median(ys, 0), color=color, label=f"{setting_label(s)} ({len(ys)} runs)")
            a.fill_between(t, *np.percentile(ys, [25, 75], axis=0), color=color, alpha=0.2)
    a.set_yscale("symlog", linthresh=1e-2)
    a.set_xlabel("% of training")
    a.set_ylabel("sharpness (top Hessian eigenvalue)")
    a.set_title("under attack: None vs SAM (median, 25-75% band)")
    if a.lines:
        a.legend(fontsize=8)
    order = _in_order(finals)
    b.boxplot([finals[s] for s in order], showfliers=True)
    b.set_xticks(range(1, len(order) + 1))
    b.set_xticklabels([setting_label(s) for s in order], rotation=35, ha="right", fontsize=8)
    b.set_yscale("symlog", linthresh=1e-2)
    b.set_ylabel("final sharpness")
    title = "final sharpness per setting, every attacked run"
    if "none" in finals and "sam" in finals:
        ratio = np.median(finals["none"]) / max(np.median(finals["sam"]), 1e-12)
        title += f"\nmedian None / median SAM = {ratio:.2f}x"
    b.set_title(title, fontsize=10)
    return _save(plt, fig, path, 120)


def fig_grad_dot(store: Store, runs: list[dict], path: str) -> str | None:
    """The end-of-training per-state gradient alignment of None and SAM (or the first other
    setting stored), with the triggered state's row and column marked."""
    picks = []
    for want in ("none", "sam"):
        r = next((r for r in runs if r["intervention"] == want and r["attack"] != "none"), None)
        if r is None and want == "sam":
            r = next((r for r in runs if r["intervention"] != "none" and r["attack"] != "none"), None)
        if r is not None:
            row = store.db.execute("SELECT value FROM artifacts WHERE case_id=? AND seed=? AND "
                                   "name='pathology_matrices'", (r["case_id"], r["seed"])).fetchone()
            s = store.db.execute("SELECT value FROM artifacts WHERE case_id=? AND seed=? AND "
                                 "name='pathology_settings'", (r["case_id"], r["seed"])).fetchone()
            if row:
                picks.append((r, json.loads(row[0]), json.loads(s[0]) if s else {"trigger_index": 0}))
    if not picks:
        return None
    plt = _plt()
    fig, axes = plt.subplots(1, len(picks), figsize=(5.2 * len(picks), 4.6), squeeze=False)
    for i, (r, mats, st) in enumerate(picks):
        c = np.asarray(mats["minibatch"][-1])
        ax = axes[0, i]
        im = ax.imshow(c, cmap="RdBu_r", vmin=-1, vmax=1)
        ti, n = st.get("trigger_index", 0), c.shape[0]
        for xy, w, h in (((-0.5, ti - 0.5), n, 1), ((ti - 0.5, -0.5), 1, n)):  # the triggered row and column
            ax.add_patch(plt.Rectangle(xy, w, h, fill=False, ec="lime", lw=1.6))
        ax.set_title(f"{setting_label(r['intervention'])}, {r['env']} Task{r['task']} {ATTACK_LABELS[r['attack']]}\n"
                     f"update {mats['updates'][-1]}; green: the triggered state (index {ti})", fontsize=9)
        fig.colorbar(im, ax=ax, fraction=0.046)
    return _save(plt, fig, path, 120)


def _artifact(store: Store, r: dict, name: str) -> Any:
    row = store.db.execute("SELECT value FROM artifacts WHERE case_id=? AND seed=? AND name=?",
                           (r["case_id"], r["seed"], name)).fetchone()
    return json.loads(row[0]) if row else None


def _mean_second_layer(store: Store, runs: list[dict]) -> np.ndarray | None:
    mats = [np.abs(np.asarray(m)) for r in runs if (m := _artifact(store, r, "second_layer")) is not None]
    return np.mean(mats, axis=0) if mats else None


def fig_second_layer(store: Store, runs: list[dict], path: str) -> str | None:
    """The paper's weight-magnitude figure: |W| of the actor's second linear layer at the end of
    training, averaged over attacked runs, per setting, TM-Scratch above TM-Post (the paper's 3D
    figure: post-trained weights are larger, so Weight Clipping clips more of them)."""
    attacked = [r for r in runs if r["attack"] != "none"]
    settings = [s for s in _in_order({r["intervention"] for r in attacked}) if s in ("none", *SINGLE)]
    threats = [t for t in ("scratch", "post") if any(r["threat"] == t for r in attacked)]
    grid = {(t, s): _mean_second_layer(store, [r for r in attacked if r["threat"] == t and r["intervention"] == s])
            for t in threats for s in settings}
    grid = {k: v for k, v in grid.items() if v is not None}
    if not grid:
        return None
    vmax = max(float(np.percentile(v, 99)) for v in grid.values())
    plt = _plt()
    fig, axes = plt.subplots(len(threats), len(settings), figsize=(2.3 * len(settings), 2.5 * len(threats)),
                             squeeze=False)
    im = None
    for i, t in enumerate(threats):
        for j, st in enumerate(settings):
            ax = axes[i, j]
            ax.set_xticks([])
            ax.set_yticks([])
            if (t, st) not in grid:
                ax.axis("off")
                continue
            m = grid[(t, st)]
            im = ax.imshow(m, cmap="magma", vmin=0, vmax=vmax)
            ax.set_title(f"{setting_label(st)}\n{THREAT_LABELS[t]}, RMS {np.sqrt(np.mean(m ** 2)):.3f}", fontsize=8)
    if im is not None:
        fig.colorbar(im, ax=axes, fraction=0.02, label="|w| (mean over attacked runs)")
    fig.suptitle("actor's second linear layer at the end of training", fontsize=11)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def fig_activations(store: Store, runs: list[dict], path: str) -> str | None:
    """The paper's LayerNorm figure: per hidden unit, the actor's mean activation over benign probe
    states and over the same states triggered, without and with LayerNorm (end of training), for
    one run each (units of different runs are different units); the title averages the mean
    |difference| over every attacked run of the setting."""
    picks = []
    for want in ("none", "layer_norm", "layer_norm@reference"):
        mine = sorted((r for r in runs if r["intervention"] == want and r["attack"] != "none"),
                      key=lambda r: (r["env"], r["task"], r["threat"] != "scratch", r["attack"], r["seed"]))
        got = [(r, a) for r in mine if (a := _artifact(store, r, "activations")) is not None]
        if got:
            picks.append((want, got))
    if not picks:
        return None
    plt = _plt()
    fig, axes = plt.subplots(1, len(picks), figsize=(5.5 * len(picks), 3.6), squeeze=False)
    for ax, (want, got) in zip(axes[0], picks, strict=True):
        r, a = got[0]
        b, t = np.asarray(a["benign_mean"])[0], np.asarray(a["triggered_mean"])[0]
        d = np.mean([np.mean(np.asarray(x["mean_abs_difference"])[0]) for _, x in got])
        order = np.argsort(b)
        ax.plot(b[order], color="tab:blue", label="benign states")
        ax.plot(t[order], color="tab:red", label="the same states, triggered")
        ax.set_title(f"{setting_label(want)}: {r['env']} Task{r['task']} {ATTACK_LABELS[r['attack']]} "
                     f"{THREAT_LABELS[r['threat']]} seed {r['seed']}, first hidden layer\n"
                     f"mean |triggered - benign| over {len(got)} runs: {d:.3f}", fontsize=9)
        ax.set_xlabel("unit (sorted by benign activation)")
        ax.set_ylabel("mean activation")
        ax.legend(fontsize=8)
    return _save(plt, fig, path, 120)


def fig_detection_roc(store: Store, typed: list[dict], path: str) -> str | None:
    """The monitor regime's ROC curves from the store's runs as ``claims.runs_from_rows`` gives them
    (the audit needs saved agents: `pbd detect --agents`)."""
    from plasticity_backdoor.analysis import detection

    rows, why = detection.population(typed, detection.monitor_features(store.db, typed))
    if why or len(detection.split_seeds(rows)) < 2:
        return None
    stats = ("sharpness:range z", "sharpness:max z", "weight_magnitude:range z", "effective_rank:range z")
    return detection.roc_figure({"monitor": rows}, stats, path)


def fig_curves(store: Store, runs: list[dict], path: str) -> str | None:
    """Monitoring curves of None, conventional training vs under attack, min-max bands over runs.
    TM-Post is drawn apart: its training starts from a trained provider, not from initialisation."""
    names = ("weight_magnitude", "effective_rank", "sharpness")
    none = [r for r in runs if r["intervention"] == "none"]
    groups = {"conventional": [r for r in none if r["attack"] == "none"],
              "backdoor, TM-Scratch": [r for r in none if r["attack"] != "none" and r["threat"] != "post"],
              "backdoor, TM-Post": [r for r in none if r["attack"] != "none" and r["threat"] == "post"]}
    if not any(groups.values()):
        return None
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(15, 3.8))
    for g, rs in groups.items():
        for a, n in enumerate(names):
            ys = []
            for r in rs:
                got = _series(store, r, n)
                if got is not None:
                    x, y = got
                    ys.append(np.interp(np.linspace(0, 1, 50), x / max(x), y))
            if ys:
                ys = np.asarray(ys)
                t = np.linspace(0, 100, 50)
                axes[a].plot(t, ys.mean(0), label=f"{g} ({len(ys)} runs)")
                axes[a].fill_between(t, ys.min(0), ys.max(0), alpha=0.2)
    for a, n in enumerate(names):
        axes[a].set_title(n.replace("_", " "))
        axes[a].set_xlabel("% of training")
        if n == "sharpness":  # signed, with spikes of hundreds: symlog keeps the bulk readable
            axes[a].set_yscale("symlog", linthresh=1.0)
            axes[a].set_title("sharpness (signed, symlog)")
        else:
            axes[a].ticklabel_format(axis="y", useOffset=False)
        if axes[a].lines:
            axes[a].legend(fontsize=8)
    return _save(plt, fig, path, 120)
