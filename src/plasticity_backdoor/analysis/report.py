"""`pbd report`: a study store -> index.html, Markdown / LaTeX / CSV tables and PNG figures.

Every table with a counterpart in the paper shows the paper's value beside ours. A partial store
gives a partial report: each section says what it is missing instead of failing.
"""

from __future__ import annotations

import csv
import html
import io
import json
import os
from collections import defaultdict
from importlib import resources
from typing import Any

import numpy as np

from plasticity_backdoor import registry
from plasticity_backdoor.analysis import claims, ranking, scc, stats
from plasticity_backdoor.config import ConfigError
from plasticity_backdoor.interventions import REGISTRY
from plasticity_backdoor.interventions.combinations import COMBINATIONS, LABELS, SINGLE
from plasticity_backdoor.study.store import Store, gather

ATTACK_LABELS = {"trojdrl": "TrojDRL", "badrl": "BadRL", "badrl-to": "BadRL-TO", "sleepernets": "SleeperNets",
                 "unidoor": "UNIDOOR", "none": "none"}
CATEGORIES = ("classic_control", "physics_control", "robotic")
THREAT_LABELS = {"scratch": "TM-Scratch", "post": "TM-Post"}


def setting_label(spec: str) -> str:
    spec, _, placement = spec.partition("@")
    where = f" ({placement})" if placement else ""
    if spec == "none":
        return "None"
    if spec in LABELS:
        return LABELS[spec] + where
    return " + ".join(REGISTRY[p].label if p in REGISTRY else p for p in spec.split("+")) + where


def paper_tables() -> dict[str, list[dict[str, str]]]:
    """Every packaged paper table by name (data/paper/*.csv)."""
    names = [f.name[:-4] for f in resources.files("plasticity_backdoor.data").joinpath("paper").iterdir()
             if f.name.endswith(".csv")]
    return {n: paper_table(n) for n in names}


def paper_table(name: str) -> list[dict[str, str]]:
    text = resources.files("plasticity_backdoor.data").joinpath(f"paper/{name}.csv").read_text(encoding="utf-8")
    return list(csv.DictReader(io.StringIO(text)))


class Table:
    """Rows of cells with a title; renders to Markdown, LaTeX, CSV and HTML."""

    def __init__(self, name: str, title: str, header: list[str], rows: list[list[str]], note: str = "") -> None:
        self.name, self.title, self.header, self.rows, self.note = name, title, header, rows, note

    def markdown(self) -> str:
        out = [f"### {self.title}", ""]
        if self.note:
            out += [self.note, ""]
        out += ["| " + " | ".join(self.header) + " |", "|" + " --- |" * len(self.header)]
        out += ["| " + " | ".join(r) + " |" for r in self.rows]
        return "\n".join(out) + "\n"

    def latex(self) -> str:
        esc = lambda s: s.replace("&", r"\&").replace("%", r"\%").replace("_", r"\_").replace("±", r"$\pm$")
        out = [r"\begin{table}[h]", r"\centering", rf"\caption{{{esc(self.title)}}}",
               r"\begin{tabular}{" + "l" * len(self.header) + "}", r"\hline",
               " & ".join(esc(h) for h in self.header) + r" \\ \hline"]
        out += [" & ".join(esc(c) for c in r) + r" \\" for r in self.rows]
        out += [r"\hline", r"\end{tabular}", r"\end{table}"]
        return "\n".join(out) + "\n"

    def csv(self) -> str:
        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(self.header)
        w.writerows(self.rows)
        return buf.getvalue()

    def _empty(self, row: list[str]) -> bool:
        """A row with none of our data (the paper's value alone): folded away in the HTML."""
        if "n" in self.header:
            return row[self.header.index("n")] in ("0", "—")
        ours = [i for i, h in enumerate(self.header) if "ours" in h]
        return bool(ours) and all(row[i] == "—" for i in ours)

    def html(self) -> str:
        head = "".join(f"<th>{html.escape(h)}</th>" for h in self.header)

        def cell(c: str) -> str:
            cls = (VERDICT_CLASS.get(c) or ("open" if c.startswith("inconclusive (needs") else "")
                   or ("up" if c.endswith(" ▲") else "down" if c.endswith(" ▼") else ""))
            text = html.escape(c)
            if len(c) > LONG_CELL:  # a list (claim 8's misses): its opening, the rest one click away
                cut = c.rfind(";", 0, LONG_CELL // 2) + 1 or LONG_CELL // 2
                text = f"<details><summary>{html.escape(c[:cut])} …</summary>{html.escape(c[cut:])}</details>"
            return f"<td class='{cls}'>{text}</td>" if cls else f"<td>{text}</td>"

        full = [r for r in self.rows if not self._empty(r)]
        empty = [r for r in self.rows if self._empty(r)]
        body = "".join("<tr>" + "".join(cell(c) for c in r) + "</tr>" for r in full)
        note = f"<p>{html.escape(self.note)}</p>" if self.note else ""
        table = f"<table><tr>{head}</tr>{body}</table>" if full else ""
        folded = ""
        if empty:
            rows = "".join("<tr>" + "".join(cell(c) for c in r) + "</tr>" for r in empty)
            folded = (f"<details><summary>{len(empty)} rows without our runs (the paper's values alone)</summary>"
                      f"<table><tr>{head}</tr>{rows}</table></details>")
        return f"<h3 id='{self.name}'>{html.escape(self.title)}</h3>{note}{table}{folded}"


LONG_CELL = 300  # characters; a longer cell folds in the HTML
VERDICT_CLASS = {"reproduced": "ok", "direction only": "part", "not reproduced": "bad", "inconclusive": "open",
                 "firm null": "null"}
CAPTIONS = {
    "impact": "Change of ASR and BTP against None per intervention and env: bars far from 0 are the "
              "interventions that matter; compare the TM-Scratch row with TM-Post.",
    "asr_btp": "Every run's (BTP, ASR) per setting: a good defence sits bottom right, a strong attack top right.",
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


def _ms(values: list[float]) -> str:
    if not values:
        return "—"
    v = np.asarray(values, float)
    return f"{v.mean():.3f} ± {v.std():.3f}"


def load_runs(store: Store, table: tuple[list[str], list[tuple]] | None = None) -> list[dict[str, Any]]:
    """Runs as dicts with their category and final pathologies (from the store's series, or an
    export's ``*_final`` summaries); ``table``: ``gather``'s (columns, rows), default the store's."""
    cols, rows = table if table is not None else store.results()
    runs = [dict(zip(cols, r, strict=True)) for r in rows]
    envs = registry.envs()
    finals: dict[tuple[str, int], dict[str, float]] = defaultdict(dict)
    for case_id, seed, name, y in store.db.execute(
            "SELECT case_id, seed, name, y FROM series WHERE name LIKE 'pathology/%'"):
        vals = json.loads(y)
        if vals:
            finals[(case_id, seed)][name.split("/", 1)[1]] = float(vals[-1])
    for r in runs:
        r["category"] = envs[r["env"]].category if r["env"] in envs else "?"
        r["pathology"] = finals.get((r["case_id"], r["seed"])) or {
            k[: -len("_final")]: float(v) for k, v in r.items() if k.endswith("_final") and v is not None}
    return runs


def significance(got: list[dict], base: dict[tuple, dict], metric: str, reps: int = 2000) -> str:
    """" ▲" / " ▼" when the mean change of ``metric`` against None in matched runs (same env, task,
    attack, seed) has a 95% bootstrap CI that excludes 0 (fixed seed), else ""."""
    d = np.asarray([g[metric] - base[k][metric] for g in got
                    if (k := (g["env"], g["task"], g["attack"], g["seed"])) in base], float)
    if len(d) < 3 or not np.any(d != 0):
        return ""
    boot = d[np.random.default_rng(0).integers(0, len(d), size=(reps, len(d)))].mean(1)
    lo, hi = np.quantile(boot, [0.025, 0.975])
    return " ▲" if lo > 0 else (" ▼" if hi < 0 else "")


def effect_tables(runs: list[dict], threat: str, kind: str) -> Table:
    """The paper's intervention (or combination) table for one threat model: ASR and BTP per
    setting x attack x category, ours (mean ± std over tasks and seeds, n runs) beside the paper's;
    ▲/▼ mark a change against None that is significant in matched runs (``significance``)."""
    settings = ["none", *SINGLE] if kind == "interventions" else ["none", *[c for c in COMBINATIONS if c != "all"]]
    if kind == "interventions":  # LN / SN under another placement, where the store has them
        settings += sorted({r["intervention"] for r in runs if "@" in r["intervention"]})
    paper_name = f"{kind}_tm_{threat}"
    key = "intervention" if kind == "interventions" else "combination"
    paper = {(p[key], p["attack"], p["category"]): p for p in paper_table(paper_name)}
    mine: dict[tuple[str, str, str], list[dict]] = defaultdict(list)
    base: dict[tuple, dict] = {}
    for r in runs:
        if r["threat"] == threat and r["attack"] != "none":
            mine[(r["intervention"], r["attack"], r["category"])].append(r)
            if r["intervention"] == "none":
                base[(r["env"], r["task"], r["attack"], r["seed"])] = r
    header = ["setting", "attack", "category", "n", "ASR (ours)", "ASR (paper)", "BTP (ours)", "BTP (paper)"]
    rows = []
    for s in settings:
        for atk in ("trojdrl", "badrl", "sleepernets", "unidoor"):
            for cat in CATEGORIES:
                got = mine.get((s, atk, cat), [])
                p = paper.get((setting_label(s), ATTACK_LABELS[atk], cat))
                if not got and p is None:
                    continue
                pa = f"{float(p['asr_mean']):.3f} ± {float(p['asr_std']):.3f}" if p else "—"
                pb = f"{float(p['btp_mean']):.3f} ± {float(p['btp_std']):.3f}" if p else "—"
                ma, mb = (significance(got, base, "asr"), significance(got, base, "btp")) if s != "none" else ("", "")
                rows.append([setting_label(s), ATTACK_LABELS[atk], cat, str(len(got)),
                             _ms([g["asr"] for g in got]) + ma, pa, _ms([g["btp"] for g in got]) + mb, pb])
    have = sum(int(r[3]) for r in rows)
    note = ("▲ / ▼: the change against None in matched runs (same env, task, attack, seed) is significant "
            "(95% bootstrap CI of the mean difference excludes 0)." if have else
            "No runs of this threat model in the store yet; the paper's values are shown alone.")
    title = f"Impact of {kind} in {THREAT_LABELS[threat]}"
    return Table(f"{kind}_{threat}", title, header, rows, note)


def iqm_table(runs: list[dict]) -> Table:
    """IQM of ASR and BTP per setting and threat, with 95% stratified-bootstrap CIs (strata: tasks)."""
    groups: dict[tuple[str, str], dict[int, list[tuple[float, float]]]] = defaultdict(lambda: defaultdict(list))
    for r in runs:
        if r["attack"] != "none":
            groups[(r["threat"], r["intervention"])][r["task"]].append((r["asr"], r["btp"]))
    rows = []
    for (threat, s), by_task in sorted(groups.items()):
        width = max(len(v) for v in by_task.values())
        cells = []
        for j in (0, 1):
            m = np.full((len(by_task), width), np.nan)
            for i, vals in enumerate(by_task.values()):
                m[i, : len(vals)] = [v[j] for v in vals]
            point, lo, hi = stats.stratified_bootstrap_ci(m)
            cells.append(f"{point:.3f} [{lo:.3f}, {hi:.3f}]")
        rows.append([THREAT_LABELS.get(threat, threat), setting_label(s), str(sum(len(v) for v in by_task.values())),
                     *cells])
    note = "" if rows else "No attacked runs in the store yet."
    return Table("iqm", "IQM with 95% stratified bootstrap confidence intervals (strata: tasks)",
                 ["threat", "setting", "runs", "IQM ASR [95% CI]", "IQM BTP [95% CI]"], rows, note)


def conventional_table(runs: list[dict]) -> Table:
    paper = {p["setting"]: p for p in paper_table("conventional_training")}
    by: dict[str, list[float]] = defaultdict(list)
    for r in runs:
        if r["attack"] == "none":
            by[r["intervention"]].append(r["btp"])
    base = np.mean(by["none"]) if by.get("none") else None
    rows = []
    for s in ["none", *SINGLE, *COMBINATIONS]:
        p = paper.get(setting_label(s))
        got = by.get(s, [])
        delta = f"{np.mean(got) - base:+.3f}" if got and base is not None and s != "none" else "—"
        rows.append([setting_label(s), str(len(got)), _ms(got), delta,
                     f"{float(p['btp_mean']):.3f} ± {float(p['btp_std']):.3f}" if p else "—",
                     (p.get("delta_btp") or "—") if p else "—"])
    note = "" if by else "No conventional-training runs (attack none) in the store yet: run the conventional grid."
    return Table("conventional", "Conventional training (no poisoning): BTP",
                 ["setting", "n", "BTP (ours)", "ΔBTP (ours)", "BTP (paper)", "ΔBTP (paper)"], rows, note)


MPE_ENVS = {"MPE_simple_tag_v3": "Predator-Prey", "MPE_simple_world_comm_v3": "WorldComm"}


def mpe_table(runs: list[dict]) -> Table:
    """The paper's MPE table: UNIDOOR's ASR and BTP per algorithm, threat (conventional training =
    no attack), setting and env, ours (mean ± std over Task47-50 and seeds) beside the paper's."""
    paper = {(p["algorithm"], p["threat_model"], p["intervention"], p["env"]): p for p in paper_table("mpe_unidoor")}
    mine: dict[tuple, list[dict]] = defaultdict(list)
    for r in runs:
        if r.get("algo") in ("ddpg", "maddpg") and r["env"] in MPE_ENVS and r["attack"] in ("none", "unidoor"):
            threat = "Conventional Training" if r["attack"] == "none" else THREAT_LABELS[r["threat"]]
            mine[(r["algo"].upper(), threat, setting_label(r["intervention"]), MPE_ENVS[r["env"]])].append(r)
    rows = []
    for algo in ("DDPG", "MADDPG"):
        for threat in ("Conventional Training", "TM-Scratch", "TM-Post"):
            for setting in ("None", "Layer Normalization", "SAM"):
                for env in ("Predator-Prey", "WorldComm"):
                    got = mine.get((algo, threat, setting, env), [])
                    p = paper.get((algo, threat, setting, env))
                    rows.append([algo, threat, setting, env, str(len(got)), _ms([g["asr"] for g in got]),
                                 f"{float(p['asr']):.3f}" if p else "—", _ms([g["btp"] for g in got]),
                                 f"{float(p['btp']):.3f}" if p else "—"])
    note = ("BTP normalises the predators' mean episode return with (300, -10) on Predator-Prey and (400, -10) on "
            "WorldComm under DDPG, and (200, -10) on both under MADDPG (the authors' MADDPG code); ASR counts "
            "triggered actions within 0.1 of a-dagger in [-1, 1]." if mine else
            "No MPE runs in the store yet: run `pbd study --grid mpe`; the paper's values are shown alone.")
    return Table("mpe", "Multi-agent (MPE): UNIDOOR against one predator under DDPG and MADDPG",
                 ["algorithm", "threat", "setting", "env", "n", "ASR (ours)", "ASR (paper)", "BTP (ours)",
                  "BTP (paper)"], rows, note)


def _complete_cases(runs: list[dict], settings: list[str]) -> dict[tuple, dict[str, dict[str, float]]]:
    """Attacked cases (env, task, attack, threat, seed) with pathology finals for every setting."""
    cases: dict[tuple, dict[str, dict[str, float]]] = defaultdict(dict)
    for r in runs:
        if r["attack"] != "none" and r["intervention"] in settings and r["pathology"]:
            cases[(r["env"], r["task"], r["attack"], r["threat"], r["seed"])][r["intervention"]] = r["pathology"]
    return {k: c for k, c in cases.items() if all(s in c for s in settings)}


def diagnosis(runs: list[dict]) -> tuple[Table, dict[str, np.ndarray]]:
    """Rank None and the seven interventions within each attacked case on each pathology's
    end-of-training value, average into v(p), and diagnose each combination (``scc.diagnose``, the
    function `pbd diagnose` calls)."""
    paper = {p["quantity"]: p["value"] for p in paper_table("pathological_diagnosis")}
    sets = {c: m for c, m in COMBINATIONS.items() if c != "all"}
    try:
        d = scc.diagnose(runs, sets)
    except ConfigError as e:
        return Table("diagnosis", "Pathological vectors and PD", ["quantity", "ours", "paper"],
                     [[k, "—", v] for k, v in paper.items() if k.startswith(("v(", "PD("))],
                     f"No diagnosis yet: {e} (run rq1 with --monitor)."), {}
    vec = {s: np.asarray(v["v"]) for s, v in d["vectors"].items()}
    rows = [[f"v({setting_label(s)})", ";".join(f"{x:.2f}" for x in v["v"]),
             paper.get(f"v({setting_label(s)})", "—")] for s, v in d["vectors"].items()]
    rows += [[f"PD({LABELS[r['set']]})", f"{r['pd']:.2f} [{r['pd_lo']:.2f}, {r['pd_hi']:.2f}]",
              paper.get(f"PD({LABELS[r['set']]})", "—")] for r in d["sets"]]
    return Table("diagnosis", f"Pathological vectors (mean rank on weight magnitude; effective rank; sharpness) "
                 f"and PD [95% case-bootstrap CI], over {d['cases']} cases (`pbd diagnose` adds roles, pairs and "
                 "ΔASR)", ["quantity", "ours", "paper"], rows), vec


# -- figures -----------------------------------------------------------------------------------------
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
                           ("rank_heatmaps", fig_rank_heatmaps, (runs,)), ("grad_dot", fig_grad_dot, (store, runs)),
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
