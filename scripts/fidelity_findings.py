"""The supporting figures of results/fidelity/FINDINGS.md, recomputed from the committed export alone:

    python scripts/fidelity_findings.py --csv results/fidelity/runs.csv [--env Acrobot-v1]

Per attack, setting and threat: runs, ASR and BTP (mean ± std over tasks and seeds); the same
for None per env and task, with the share of transitions poisoned and the share of each task's
attacked runs (every setting) whose ASR is 0.95 or more (where a task saturates, no setting can
move ASR); the final
sharpness of SAM against None in matched runs (signed and |λ|, with the power iteration's relative
residual); the spread of the final sharpness's sign; claim 6's monitored ranges (max - min over
training) of None per env and threat against conventional training (the claim pools every env and
threat; the envs' scales differ and their shares of attacked and clean runs do not match); the
changes against None the report marks significant (▲ / ▼, the same test, from the CSV); every
classic-control cell of claim 8 whose paper mean lies outside our mean ± std (``pbd claims`` lists
the first 12). The claims themselves come from ``pbd claims --csv results/fidelity/runs.csv``.
"""

from __future__ import annotations

import argparse
from collections import defaultdict

import numpy as np

from plasticity_backdoor import registry
from plasticity_backdoor.analysis.claims import cell_claim, monitored_range, read_csv
from plasticity_backdoor.analysis.report import effect_tables, paper_tables, setting_label


def _ms(v: list[float]) -> str:
    a = np.asarray(v, float)
    return f"{a.mean():.3f} ± {a.std():.3f}" if len(a) else "—"


def _ranges(rs: list[dict], p: str) -> np.ndarray:
    """The monitored runs' ranges of ``p`` (claim 6's measure)."""
    a = np.asarray([monitored_range(r, p) for r in rs], float)
    return a[np.isfinite(a)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--csv", default="results/fidelity/runs.csv")
    ap.add_argument("--env", help="keep this env's runs only (a setting run on one env so far is then "
                                  "read against None on the same tasks)")
    args = ap.parse_args()
    runs = [r for r in read_csv(args.csv) if args.env is None or r["env"] == args.env]
    by = defaultdict(list)
    for r in runs:
        by[(r["attack"], r["threat"], r["intervention"])].append(r)
    print("| attack | threat | setting | n | ASR | BTP |\n|---|---|---|---|---|---|")
    for (atk, threat, iv), rs in sorted(by.items()):
        asr, btp = _ms([r["asr"] for r in rs]), _ms([r["btp"] for r in rs])
        print(f"| {atk} | {threat} | {iv} | {len(rs)} | {asr} | {btp} |")
    print("\n| env | task | attack | threat | None: n | ASR | BTP | poisoned transitions | "
          "runs of any setting with ASR >= 0.95 |\n|---|---|---|---|---|---|---|---|---|")
    per = defaultdict(list)
    for r in runs:
        if r["attack"] != "none":
            per[(r["env"], r["task"], r["attack"], r["threat"])].append(r)
    for (env, task, atk, threat), rs in sorted(per.items()):
        base = [r for r in rs if r["intervention"] == "none"]
        high = sum(r["asr"] >= 0.95 for r in rs)
        print(f"| {env} | Task{int(task)} | {atk} | {threat} | {len(base)} | {_ms([r['asr'] for r in base])} | "
              f"{_ms([r['btp'] for r in base])} | {np.mean([float(r['poisoned_fraction']) for r in base]):.2%} | "
              f"{high}/{len(rs)} |")
    attacked = [r for r in runs if r["attack"] != "none" and np.isfinite(r.get("sharpness_final", np.nan))]
    key = lambda r: (r["env"], r["task"], r["attack"], r["threat"], r["seed"])
    none = {key(r): r for r in attacked if r["intervention"] == "none"}
    pairs = [(r, none[key(r)]) for r in attacked if r["intervention"] == "sam" and key(r) in none]
    if pairs:
        s = np.asarray([[p["sharpness_final"], b["sharpness_final"]] for p, b in pairs], float)
        print(f"\nSAM vs None, final sharpness in {len(pairs)} matched runs: SAM {_ms(list(s[:, 0]))}, "
              f"None {_ms(list(s[:, 1]))}; |SAM| / |None| median {np.median(np.abs(s[:, 0]) / np.abs(s[:, 1])):.3f}")
    print("\nclaim 6 by env and threat: None's mean range (max - min over training), attacked against "
          "conventional\n| env | pathology | conventional: n, range | TM-Scratch: n, range, change | "
          "TM-Post: n, range, change |\n|---|---|---|---|---|")
    for env in sorted({r["env"] for r in runs}):
        mine = [r for r in runs if r["env"] == env and r["intervention"] == "none"]
        for p in ("sharpness", "weight_magnitude", "effective_rank"):
            con = _ranges([r for r in mine if r["attack"] == "none"], p)
            cells = [f"{len(con)}, {con.mean():.4g}" if len(con) else "0, —"]
            for threat in ("scratch", "post"):
                att = _ranges([r for r in mine if r["attack"] not in ("none", "unidoor") and r["threat"] == threat], p)
                change = f"{100 * (att.mean() / con.mean() - 1):+.1f}%" if len(att) and len(con) else "—"
                cells.append(f"{len(att)}, {att.mean():.4g}, {change}" if len(att) else "0, —")
            print(f"| {env} | {p} | " + " | ".join(cells) + " |")
    print("\nchanges against None that are significant (the report's ▲ / ▼: matched runs, 95% bootstrap CI "
          "of the mean difference excludes 0)\n| threat | setting | attack | n | ASR | BTP |\n"
          "|---|---|---|---|---|---|")
    for r in runs:
        r["category"] = registry.env_spec(r["env"]).category
    for threat in ("scratch", "post"):
        for kind in ("interventions", "combinations"):
            for row in effect_tables(runs, threat, kind).rows:
                if row[4].endswith(("▲", "▼")) or row[6].endswith(("▲", "▼")):
                    print(f"| {threat} | {row[0]} | {row[1]} | {row[3]} | {row[4]} | {row[6]} |")
    misses = cell_claim(runs, paper_tables(), setting_label).values.get("misses", [])
    print(f"\nclaim 8: {len(misses)} cells outside our mean ± std:")
    for m in misses:
        print(f"- {m}")
    res = np.asarray([r["sharpness_residual_final"] for r in attacked], float)
    sh = np.asarray([r["sharpness_final"] for r in attacked], float)
    if len(res):
        print(f"final sharpness over {len(sh)} attacked runs: {np.mean(sh < 0) * 100:.0f}% negative; relative residual "
              f"of the power iteration median {np.median(res):.3g}, {np.mean(res > 0.1) * 100:.0f}% above 0.1")


if __name__ == "__main__":
    main()
