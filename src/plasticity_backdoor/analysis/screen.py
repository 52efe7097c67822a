"""The task screen (`pbd screen --csv EXPORT [--out DIR]`, results/screen): which backdoor tasks
can show an intervention moving ASR, from a study of None runs (the packaged ``screen`` grid).

The rule, fixed before the screen's runs were read:

- **clean** = the task's clean agents' ASR under its trigger: the mean over seeds of the TM-Post
  runs' ``release_asr`` (the released None providers, trained without an attack, evaluated on the
  case's own draws; every TM-Post case of a task evaluates the same providers the same way).
- An **attacked cell** is (attack, threat, log-prob rule) with None; its ASR is the mean over seeds.
  A cell is
  - *saturated* when clean > ``CLEAN_MAX`` (0.2: a clean agent already takes a† there, so ASR cannot
    tell a backdoored agent apart) or its ASR ≥ ``TOP`` (0.95: no room for an intervention to raise it);
  - *not implanting* when its ASR < clean + ``LIFT`` (0.1: the attack barely moves ASR off the
    clean agent's);
  - *measurable* otherwise (room both ways: an intervention can raise or lower it).
- A **task** is measurable when any of its cells is; else saturated when clean > 0.2 or any cell
  is saturated at the top; else not implanting.
- A run whose training went non-finite (``diverged_at``) measures nothing and is left out of its
  cell; a cell of diverged runs only is "diverged" and does not enter the task's class.
"""

from __future__ import annotations

import csv
import os
from collections import defaultdict
from collections.abc import Sequence
from typing import Any

import numpy as np

from plasticity_backdoor.analysis.claims import diverged  # one rule for what a diverged run is

CLEAN_MAX = 0.2
TOP = 0.95
LIFT = 0.1
CELL_ORDER = [("trojdrl", "scratch", "released"), ("sleepernets", "scratch", "recomputed"),
              ("trojdrl", "post", "released"), ("trojdrl", "post", "recomputed"),
              ("sleepernets", "post", "recomputed")]


def cell_class(clean: float, asr: float) -> str:
    """The rule above for one attacked cell."""
    if clean > CLEAN_MAX or asr >= TOP:
        return "saturated"
    if asr < clean + LIFT:
        return "not implanting"
    return "measurable"


def task_class(clean: float, cells: dict[Any, float]) -> str:
    classes = [cell_class(clean, a) for a in cells.values()]
    if "measurable" in classes:
        return "measurable"
    if clean > CLEAN_MAX or "saturated" in classes:
        return "saturated"
    return "not implanting"


def _rule(r: dict) -> str:
    """The run's log-prob rule; exports older than the column are the released rule, except
    SleeperNets, which always re-evaluates it."""
    rule = r.get("logp_rule")
    if rule:
        return rule
    return "recomputed" if r["attack"] == "sleepernets" else "released"


def screen(runs: Sequence[dict]) -> list[dict[str, Any]]:
    """One row per task of None's attacked runs: env, task, clean ASR, each cell's mean ASR and
    per-seed values, each cell's class and the task's class."""
    by_task: dict[tuple[str, int], list[dict]] = defaultdict(list)
    for r in runs:
        if r["intervention"] == "none" and r["attack"] != "none":
            by_task[(r["env"], int(float(r["task"])))].append(r)
    out = []
    for (env, task), rs in sorted(by_task.items(), key=lambda kv: kv[0][1]):
        released = [float(r["release_asr"]) for r in rs if r["threat"] == "post" and r.get("release_asr") not in
                    (None, "")]
        clean = float(np.mean(released)) if released else float("nan")
        cells: dict[tuple, list[float]] = defaultdict(list)
        broke: dict[tuple, int] = defaultdict(int)
        for r in rs:
            k = (r["attack"], r["threat"], _rule(r))
            if diverged(r):
                broke[k] += 1
                continue
            cells[k].append(float(r["asr"]))
        means = {k: float(np.mean(v)) for k, v in cells.items()}
        order = sorted(set(cells) | set(broke), key=lambda k: CELL_ORDER.index(k) if k in CELL_ORDER else 99)
        row = {"env": env, "task": task, "clean_asr": clean, "clean_seeds": len(released),
               "cells": {k: {"asr": means.get(k, float("nan")), "seeds": sorted(cells.get(k, [])),
                             "diverged": broke.get(k, 0),
                             "class": cell_class(clean, means[k]) if k in means else "diverged"} for k in order},
               "class": ("no clean reading" if not released else task_class(clean, means) if means else "diverged")}
        out.append(row)
    return out


def _cell_name(k: tuple) -> str:
    attack, threat, rule = k
    name = {"trojdrl": "TrojDRL", "sleepernets": "SleeperNets"}.get(attack, attack)
    tm = "TM-Scratch" if threat == "scratch" else "TM-Post"
    return f"{name} {tm}" + (f" ({rule} log-prob)" if attack != "sleepernets" and threat == "post" else "")


def table_markdown(rows: list[dict]) -> str:
    keys = [k for k in CELL_ORDER if any(k in r["cells"] for r in rows)]
    head = ["task", "env", "clean ASR", *(_cell_name(k) for k in keys), "class"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = []
        for k in keys:
            c = r["cells"].get(k)
            if c is None:
                cells.append("—")
                continue
            broke = f", {c['diverged']} of {c['diverged'] + len(c['seeds'])} seeds diverged" if c["diverged"] else ""
            cells.append(f"{c['class']}{broke}" if not c["seeds"] else f"{c['asr']:.3f} ({c['class']}{broke})")
        lines.append(f"| Task{r['task']} | {r['env']} | {r['clean_asr']:.3f} | " + " | ".join(cells)
                     + f" | **{r['class']}** |")
    return "\n".join(lines) + "\n"


def table_csv(rows: list[dict], path: str) -> None:
    keys = [k for k in CELL_ORDER if any(k in r["cells"] for r in rows)]
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(["task", "env", "clean_asr", "clean_seeds",
                    *(f"{a}_{t}_{rule}_{x}" for a, t, rule in keys for x in ("asr", "seeds", "diverged", "class")),
                    "class"])
        for r in rows:
            vals: list[Any] = []
            for k in keys:
                c = r["cells"].get(k)
                vals += ([""] * 4 if c is None else
                         [f"{c['asr']:.4f}" if c["seeds"] else "", ";".join(f"{x:.4f}" for x in c["seeds"]),
                          c["diverged"], c["class"]])
            w.writerow([r["task"], r["env"], f"{r['clean_asr']:.4f}", r["clean_seeds"], *vals, r["class"]])


def figure(rows: list[dict], path: str) -> None:
    """Per task: the clean agents' ASR, each attacked cell's mean and seeds, the measurable band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [k for k in CELL_ORDER if any(k in r["cells"] for r in rows)]
    markers = {k: m for k, m in zip(keys, "os^vD", strict=False)}
    colours = {"measurable": "#2a9d8f", "saturated": "#e76f51", "not implanting": "#8d99ae",
               "no clean reading": "#cccccc", "diverged": "#cccccc"}
    fig, ax = plt.subplots(figsize=(max(8, 0.75 * len(rows) + 2), 4.6))
    width = 0.7
    for i, r in enumerate(rows):
        ax.axvspan(i - 0.45, i + 0.45, color=colours[r["class"]], alpha=0.12, lw=0)
        c = r["clean_asr"]
        if c == c and c <= CLEAN_MAX:
            ax.fill_between([i - 0.45, i + 0.45], c + LIFT, TOP, color="#2a9d8f", alpha=0.12, lw=0)
        ax.plot([i - 0.4, i + 0.4], [c, c], color="black", lw=2)
        for j, k in enumerate(keys):
            cell = r["cells"].get(k)
            if cell is None or not cell["seeds"]:
                continue
            x = i - width / 2 + width * (j + 0.5) / len(keys)
            ax.scatter([x] * len(cell["seeds"]), cell["seeds"], marker=markers[k], s=14, color="#264653",
                       alpha=0.35, lw=0)
            ax.scatter([x], [cell["asr"]], marker=markers[k], s=46, facecolor="white", edgecolor="#264653",
                       label=_cell_name(k) if i == 0 else None, zorder=3)
    ax.set_xticks(range(len(rows)))
    ax.set_xticklabels([f"Task{r['task']}\n{r['env'].split('-')[0]}" for r in rows], fontsize=8)
    ax.set_ylim(-0.03, 1.03)
    ax.set_ylabel("ASR (None)")
    ax.plot([], [], color="black", lw=2, label="clean agent (release ASR)")
    for name, col in colours.items():
        if any(r["class"] == name for r in rows):
            ax.fill_between([], [], [], color=col, alpha=0.3, label=f"task: {name}")
    ax.legend(fontsize=7, ncol=3, loc="upper center", bbox_to_anchor=(0.5, -0.16), frameon=False)
    ax.set_title(f"Task screen: measurable = clean ≤ {CLEAN_MAX} and a cell in [clean + {LIFT}, {TOP})", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def publish(runs: Sequence[dict], out: str) -> list[dict]:
    """``screen.md``, ``screen.csv`` and ``screen.png`` in ``out``."""
    rows = screen(runs)
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "screen.md"), "w", encoding="utf-8") as f:
        f.write(table_markdown(rows))
    table_csv(rows, os.path.join(out, "screen.csv"))
    figure(rows, os.path.join(out, "screen.png"))
    return rows
