"""Every figure of results/mpe/FINDINGS.md, recomputed from the published export and the untrained
team's evaluation:

    python scripts/mpe_findings.py --csv results/mpe/runs.csv --untrained results/mpe/untrained.json

Per (algorithm, attack, setting): runs, mean ASR / BTP / team return with 95% bootstrap CIs (runs
resampled, fixed seed), the paper's ASR / BTP; the trained team's return against the untrained
team's; LN minus None on ASR and BTP (matched by seed) with its CI.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
from collections import defaultdict

import numpy as np

REPS, SEED = 2000, 0
PAPER = os.path.join(os.path.dirname(__file__), "..", "src", "plasticity_backdoor", "data", "paper",
                     "mpe_unidoor.csv")
LABEL = {"none": "None", "layer_norm": "Layer Normalization", "sam": "SAM"}


def ci(x: np.ndarray) -> tuple[float, float, float]:
    x = np.asarray(x, float)
    b = x[np.random.default_rng(SEED).integers(0, len(x), size=(REPS, len(x)))].mean(1)
    lo, hi = np.quantile(b, [0.025, 0.975])
    return float(x.mean()), float(lo), float(hi)


def fmt(t: tuple[float, float, float], nd: int = 3) -> str:
    return f"{t[0]:.{nd}f} [{t[1]:.{nd}f}, {t[2]:.{nd}f}]"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--csv", default="results/mpe/runs.csv")
    p.add_argument("--untrained", default="results/mpe/untrained.json")
    a = p.parse_args()
    with open(a.csv, newline="", encoding="utf-8") as f:
        runs = list(csv.DictReader(f))
    with open(PAPER, newline="", encoding="utf-8") as f:
        paper = {(r["algorithm"], r["threat_model"], r["intervention"], r["env"]): r for r in csv.DictReader(f)}
    untrained = {}
    if os.path.exists(a.untrained):
        with open(a.untrained, encoding="utf-8") as f:
            for line in f:
                d = json.loads(line)
                untrained[d["algo"]] = d
    by: dict[tuple, list[dict]] = defaultdict(list)
    for r in runs:
        by[(r["algo"], r["attack"], r["intervention"], r["threat"])].append(r)
    print("| algorithm | attack | setting | n | ASR [95% CI] | paper ASR | BTP [95% CI] | paper BTP "
          "| team return [95% CI] |")
    print("|---|---|---|---|---|---|---|---|---|")
    for (algo, attack, iv, threat), rs in sorted(by.items()):
        tm = "Conventional Training" if attack == "none" else {"scratch": "TM-Scratch", "post": "TM-Post"}[threat]
        pp = paper.get((algo.upper(), tm, LABEL.get(iv, iv), "Predator-Prey"), {})
        asr = ci([float(r["asr"]) for r in rs])
        btp = ci([float(r["btp"]) for r in rs])
        ret = ci([float(r["score_inactive"]) for r in rs])
        print(f"| {algo.upper()} | {attack} | {LABEL.get(iv, iv)} | {len(rs)} | {fmt(asr)} | {pp.get('asr', '—')} | "
              f"{fmt(btp)} | {pp.get('btp', '—')} | {fmt(ret, 2)} |")
    print()
    for (algo, attack, iv, _threat), rs in sorted(by.items()):
        if any(r.get("unidoor_magnitude") for r in rs):
            print(f"{algo.upper()} {attack} {LABEL.get(iv, iv)}: UNIDOOR reward magnitude M per seed "
                  f"{', '.join(r.get('unidoor_magnitude', '') for r in rs)}")
    for algo, d in sorted(untrained.items()):
        rs = by.get((algo, "none", "none", "scratch"), [])
        if rs:
            ret = ci([float(r["score_inactive"]) for r in rs])
            print(f"{algo.upper()}: trained team return {fmt(ret, 2)} vs untrained {d['mean']['return']:.2f} "
                  f"(BTP {d['mean']['btp']:.3f}; same seeds and evaluation)")
    none = {r["seed"]: r for r in by.get(("ddpg", "unidoor", "none", "scratch"), [])}
    ln = {r["seed"]: r for r in by.get(("ddpg", "unidoor", "layer_norm", "scratch"), [])}
    both = sorted(set(none) & set(ln))
    if both:
        for m in ("asr", "btp"):
            d = np.asarray([float(ln[s][m]) - float(none[s][m]) for s in both])
            print(f"DDPG UNIDOOR Task47, LN minus None, {m.upper()}: {fmt(ci(d))} over {len(d)} seeds "
                  f"(paper: {0.212 - 0.665:+.3f} ASR, {1.000 - 0.983:+.3f} BTP)" if m == "asr" else
                  f"DDPG UNIDOOR Task47, LN minus None, {m.upper()}: {fmt(ci(d))} over {len(d)} seeds")


if __name__ == "__main__":
    main()
