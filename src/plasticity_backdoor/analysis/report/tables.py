"""The report's tables: the store's runs as the tables read them (``load_runs``), and each table with a
counterpart in the paper, ours beside the paper's: the effect of interventions and combinations per
threat model (with the significance marks), IQMs, conventional training, MPE and the pathological
diagnosis.
"""

from __future__ import annotations

import json
from collections import defaultdict
from typing import Any

import numpy as np

from plasticity_backdoor import registry
from plasticity_backdoor.analysis import scc, stats
from plasticity_backdoor.analysis.report.paper import (
    ATTACK_LABELS,
    CATEGORIES,
    THREAT_LABELS,
    paper_table,
    setting_label,
)
from plasticity_backdoor.analysis.report.rendering import Table
from plasticity_backdoor.config import ConfigError
from plasticity_backdoor.interventions.combinations import COMBINATIONS, LABELS, SINGLE
from plasticity_backdoor.study.store import Store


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
