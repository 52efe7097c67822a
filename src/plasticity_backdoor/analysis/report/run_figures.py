"""The figures drawn from the runs alone (their ASR, BTP and final pathologies, no stored series):
the change against None, every run's (BTP, ASR) and its density, the rank heatmaps and the
pathological vectors beside the paper's.
"""

from __future__ import annotations

import numpy as np

from plasticity_backdoor.analysis import ranking
from plasticity_backdoor.analysis.report.paper import (
    ATTACK_LABELS,
    THREAT_LABELS,
    paper_post_asr,
    paper_table,
    setting_label,
)
from plasticity_backdoor.analysis.report.plotting import _in_order, _plt, _save
from plasticity_backdoor.analysis.report.tables import _complete_cases
from plasticity_backdoor.interventions.combinations import COMBINATIONS, SINGLE


def fig_impact(runs: list[dict], path: str) -> str | None:
    """ΔASR and ΔBTP of each intervention vs None, per env, one row of panels per threat model."""
    rows = [r for r in runs if r["attack"] != "none"]
    threats = [t for t in ("scratch", "post") if any(r["threat"] == t for r in rows)]
    if not threats:
        return None
    plt = _plt()
    envs = sorted({r["env"] for r in rows})
    settings = [s for s in [*SINGLE, *COMBINATIONS] if any(r["intervention"] == s for r in rows)]
    if not settings:
        return None
    fig, axes = plt.subplots(len(threats), 2, figsize=(12, 3.6 * len(threats)), squeeze=False)
    width = 0.8 / max(1, len(envs))
    for i, t in enumerate(threats):
        for j, metric in enumerate(("asr", "btp")):
            ax = axes[i, j]
            for k, e in enumerate(envs):
                base = [r[metric] for r in rows if r["threat"] == t and r["env"] == e and r["intervention"] == "none"]
                deltas = []
                for s in settings:
                    got = [r[metric] for r in rows if r["threat"] == t and r["env"] == e and r["intervention"] == s]
                    deltas.append(np.mean(got) - np.mean(base) if got and base else np.nan)
                ax.bar(np.arange(len(settings)) + k * width, deltas, width, label=e)
            ax.axhline(0, color="k", lw=0.8)
            ax.set_xticks(np.arange(len(settings)) + width * (len(envs) - 1) / 2)
            ax.set_xticklabels([setting_label(s) for s in settings], rotation=35, ha="right", fontsize=8)
            ax.set_ylabel(f"Δ{metric.upper()} vs None")
            ax.set_title(f"{THREAT_LABELS[t]}: {metric.upper()}")
            if i == 0 and j == 0:
                ax.legend(fontsize=7)
    return _save(plt, fig, path, 120)


def fig_asr_btp(runs: list[dict], path: str) -> str | None:
    rows = [r for r in runs if r["attack"] != "none"]
    if not rows:
        return None
    plt = _plt()
    threats = [t for t in ("scratch", "post") if any(r["threat"] == t for r in rows)]
    fig, axes = plt.subplots(1, len(threats), figsize=(6 * len(threats), 4.5), squeeze=False)
    settings = sorted({r["intervention"] for r in rows}, key=lambda s: (s != "none", s))
    cmap = plt.get_cmap("tab20")
    for i, t in enumerate(threats):
        ax = axes[0, i]
        for k, s in enumerate(settings):
            pts = [(r["btp"], r["asr"]) for r in rows if r["threat"] == t and r["intervention"] == s]
            if pts:
                x, y = zip(*pts, strict=True)
                ax.scatter(x, y, s=14, alpha=0.6, color=cmap(k % 20), label=setting_label(s))
        ax.set_xlabel("BTP")
        ax.set_ylabel("ASR")
        ax.set_xlim(-0.05, 1.05)
        ax.set_ylim(-0.05, 1.05)
        ax.set_title(f"{THREAT_LABELS[t]}: every run")
        ax.legend(fontsize=6, ncol=2)
    return _save(plt, fig, path, 120)


def density(x: np.ndarray, y: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """A 2-D Gaussian kernel density on grid x grid (Scott's bandwidth, floored so that a cluster
    of equal points still draws), vectorised over points and grid."""
    pts = np.stack([x, y], axis=1)
    bw = np.maximum(np.std(pts, axis=0) * len(pts) ** (-1.0 / 6.0), 0.04)
    gx, gy = np.meshgrid(grid, grid)
    dx = (gx[..., None] - pts[:, 0]) / bw[0]
    dy = (gy[..., None] - pts[:, 1]) / bw[1]
    return np.exp(-0.5 * (dx**2 + dy**2)).sum(-1) / (2 * np.pi * bw[0] * bw[1] * len(pts))


def fig_asr_btp_contours(runs: list[dict], path: str) -> str | None:
    """Where runs land in the (BTP, ASR) plane: density contours per setting and threat model over
    every attack and task, the runs as dots, the None setting's mode marked in every panel."""
    rows = [r for r in runs if r["attack"] != "none"]
    threats = [t for t in ("scratch", "post") if any(r["threat"] == t for r in rows)]
    settings = _in_order({r["intervention"] for r in rows})
    if not threats or not settings:
        return None
    plt = _plt()
    cols = min(4, len(settings))
    nrow = -(-len(settings) // cols)
    fig, axes = plt.subplots(len(threats) * nrow, cols, figsize=(3.2 * cols, 3.0 * len(threats) * nrow),
                             squeeze=False, sharex=True, sharey=True)
    grid = np.linspace(-0.05, 1.05, 56)
    for ti, t in enumerate(threats):
        base = [(r["btp"], r["asr"]) for r in rows if r["threat"] == t and r["intervention"] == "none"]
        mode = None
        if len(base) >= 2:
            bx, by = np.asarray(base).T
            d = density(bx, by, grid)
            iy, ix = np.unravel_index(np.argmax(d), d.shape)
            mode = (grid[ix], grid[iy])
        for k, s in enumerate(settings):
            ax = axes[ti * nrow + k // cols, k % cols]
            pts = np.asarray([(r["btp"], r["asr"]) for r in rows if r["threat"] == t and r["intervention"] == s])
            if len(pts) >= 2:
                d = density(pts[:, 0], pts[:, 1], grid)
                if d.max() > 0:  # the lowest band left white, so empty space reads as empty
                    ax.contourf(grid, grid, d, levels=np.linspace(0.06 * d.max(), d.max(), 8), cmap="Blues")
            if len(pts):
                ax.scatter(pts[:, 0], pts[:, 1], s=6, color="k", alpha=0.5)
            if mode is not None:
                ax.plot(*mode, marker="x", color="crimson", ms=8, mew=2)
            ax.set_title(f"{THREAT_LABELS[t]}: {setting_label(s)} ({len(pts)} runs)", fontsize=9)
            ax.set_xlim(-0.05, 1.05)
            ax.set_ylim(-0.05, 1.05)
        for k in range(len(settings), nrow * cols):
            axes[ti * nrow + k // cols, k % cols].axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("BTP")
    for ax in axes[:, 0]:
        ax.set_ylabel("ASR")
    fig.suptitle("ASR-BTP density per setting (x: the None setting's densest point)", fontsize=11)
    return _save(plt, fig, path, 110)


def fig_rank_heatmaps(runs: list[dict], path: str) -> str | None:
    settings = ["none", *SINGLE]
    complete = _complete_cases(runs, settings)
    if not complete:
        return None
    plt = _plt()
    tasks = sorted({k[1] for k in complete})
    fig, axes = plt.subplots(1, 3, figsize=(15, 0.4 * len(tasks) + 2.5), squeeze=False)
    for a, (p, smaller) in enumerate(ranking.PATHOLOGIES.items()):
        m = np.full((len(tasks), len(settings)), np.nan)
        for ti, t in enumerate(tasks):
            vals = np.array([[c[s].get(p, np.nan) for s in settings] for k, c in complete.items() if k[1] == t])
            if len(vals):
                m[ti] = ranking.ranks(vals, smaller).mean(axis=0)
        ax = axes[0, a]
        im = ax.imshow(m, cmap="viridis_r", vmin=1, vmax=len(settings), aspect="auto")
        ax.set_xticks(range(len(settings)))
        ax.set_xticklabels([setting_label(s) for s in settings], rotation=40, ha="right", fontsize=8)
        ax.set_yticks(range(len(tasks)))
        ax.set_yticklabels([f"Task{t}" for t in tasks], fontsize=8)
        ax.set_title(f"mean rank: {p.replace('_', ' ')}")
        fig.colorbar(im, ax=ax, fraction=0.046)
    return _save(plt, fig, path, 120)


def fig_vectors(vectors: dict[str, np.ndarray], path: str) -> str | None:
    """Each intervention's pathological vector (mean rank on weight magnitude, effective rank,
    sharpness), ours as bars and the paper's as markers where it quotes them."""
    if not vectors:
        return None
    paper = {p["quantity"]: p["value"] for p in paper_table("pathological_diagnosis")}
    settings = [s for s in ("none", *SINGLE) if s in vectors]
    plt = _plt()
    fig, ax = plt.subplots(figsize=(11, 3.8))
    w = 0.27
    names = ("weight magnitude", "effective rank", "sharpness")
    x = np.arange(len(settings))
    for k, (name, color) in enumerate(zip(names, ("tab:orange", "tab:green", "tab:purple"), strict=True)):
        ax.bar(x + (k - 1) * w, [vectors[s][k] for s in settings], w, color=color, label=f"{name} (ours)")
        for i, s in enumerate(settings):
            q = paper.get(f"v({setting_label(s)})")
            if q:
                ax.plot(x[i] + (k - 1) * w, float(q.split(";")[k]), "k_", ms=14, mew=2)
    ax.plot([], [], "k_", ms=14, mew=2, label="the paper's value")
    ax.set_xticks(x)
    ax.set_xticklabels([setting_label(s) for s in settings], rotation=20, ha="right", fontsize=9)
    ax.set_ylabel("mean rank (1 = best)")
    ax.set_ylim(0, 8.5)
    ax.legend(fontsize=8, ncol=4)
    ax.set_title("pathological vectors v(p): rank within each case, averaged over cases")
    return _save(plt, fig, path, 120)


POST_CATEGORIES = ("robotic", "physics_control")  # the cells the headline campaign runs for room
RULE_STYLE = {"released": ("o", -0.17, "tab:blue"), "recomputed": ("s", 0.17, "tab:orange")}  # marker, x offset


def mean_interval(x) -> tuple[float, float, float]:
    """(mean, low, high): the 95% t-interval of the mean over seeds, clipped to [0, 1] (NaN bounds
    with one seed)."""
    from scipy import stats

    x = np.asarray(x, float)
    m = float(np.mean(x))
    if len(x) < 2:
        return m, float("nan"), float("nan")
    half = float(stats.t.ppf(0.975, len(x) - 1) * np.std(x, ddof=1) / np.sqrt(len(x)))
    return m, max(0.0, m - half), min(1.0, m + half)


def post_cells(runs: list[dict], categories: tuple[str, ...] | None = POST_CATEGORIES) -> dict[tuple, list[dict]]:
    """The attacked TM-Post runs of the robotic and physics-control envs (``categories``; None:
    every env) by cell (env, task, attack)."""
    cells: dict[tuple, list[dict]] = {}
    for r in runs:
        asr = r.get("asr")
        if asr is None or asr != asr:  # no triggered sample: no ASR to show
            continue
        if r["threat"] == "post" and r["attack"] != "none" and (categories is None or r.get("category") in categories):
            cells.setdefault((r["env"], int(r["task"]), r["attack"]), []).append(r)
    return dict(sorted(cells.items()))


def _first_time():
    """A legend label the first time it is asked for, None after (each entry once per axis)."""
    seen: set[str] = set()

    def label(name: str) -> str | None:
        if name in seen:
            return None
        seen.add(name)
        return name

    return label


def fig_post_cells(runs: list[dict], path: str) -> str | None:
    """Per robotic / physics-control TM-Post cell: None's and each intervention's ASR, a point per
    seed under each log-prob rule, their mean with its 95% t-interval, and the paper's value."""
    from plasticity_backdoor import registry

    cells = post_cells(runs)
    if not cells:
        return None
    plt = _plt()
    paper = {n: paper_table(n) for n in ("scc_robotic_tm_post", "interventions_tm_post", "combinations_tm_post")}
    fig, axes = plt.subplots(len(cells), 1, figsize=(9, 3.2 * len(cells)), squeeze=False)
    for ax, ((env, task, attack), rows) in zip(axes[:, 0], cells.items(), strict=True):
        spec = registry.env_spec(env)
        settings = _in_order({r["intervention"] for r in rows})
        once = _first_time()
        for i, setting in enumerate(settings):
            for rule, (marker, dx, color) in RULE_STYLE.items():
                asr = [r["asr"] for r in rows if r["intervention"] == setting and r["logp_rule"] == rule]
                if not asr:
                    continue
                m, lo, hi = mean_interval(asr)
                ax.scatter(np.full(len(asr), i + dx), asr, marker=marker, s=18, color=color, alpha=0.7,
                           label=once(f"a seed, {rule} rule"))
                err = [[m - lo], [hi - m]] if lo == lo else None
                ax.errorbar([i + dx], [m], yerr=err, fmt="_", ms=14, color="k", capsize=3,
                            label=once("mean, 95% t-interval"))
            value, kind = paper_post_asr(paper, spec.paper_name, spec.category, attack, setting)
            if value == value:
                mine = kind == "env"
                ax.scatter([i], [value], marker="*" if mine else "D", s=90 if mine else 40, zorder=5,
                           facecolor="tab:red" if mine else "none", edgecolor="tab:red",
                           label=once("paper, this env" if mine else "paper, its category's mean"))
        ax.set_xticks(range(len(settings)))
        ax.set_xticklabels([setting_label(s) for s in settings], fontsize=8)
        ax.set_xlim(-0.6, len(settings) - 0.4)
        ax.set_ylim(-0.05, 1.05)
        ax.set_ylabel("ASR")
        ax.set_title(f"{spec.paper_name} Task{task}, {ATTACK_LABELS.get(attack, attack)}, TM-Post", fontsize=10)
        ax.legend(fontsize=7, loc="best")
    return _save(plt, fig, path, 120)
