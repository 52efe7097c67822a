"""Every figure of results/mpe/FINDINGS.md, recomputed from the published export, the authors'-schedule
runs and the untrained team's evaluation:

    python scripts/mpe_findings.py --csv results/mpe/runs.csv --untrained results/mpe/untrained.json \\
        --arm authors=results/mpe/authors-schedule.jsonl [--arm LABEL=FILE ...] [--probe FILE ...]

Per (algorithm, attack, setting, poisoning schedule): runs, mean ASR / BTP / team return with 95%
bootstrap CIs (runs resampled, fixed seed), the paper's ASR / BTP and a verdict in the fidelity
study's terms (``analysis.claims``: reproduced when the paper's value is near our CI). Per case the
poisoning: poisoned and tampered steps, the last poisoned step as a fraction of training, UNIDOOR's
reward magnitude M per seed. The trained team's return against the untrained team's; UNIDOOR over
the clean base rate; an intervention minus None on ASR and BTP, matched by seed, with its CI and its
verdict through the headline study's gates (``analysis.verdicts``: the exact sign-flip p, Holm
within each metric's rows, the room rule, the BTP-collapse and degraded rules; 3 seeds cannot give a
p below 0.25). An ``--arm LABEL=FILE`` is an arm outside the grid: the JSON lines ``pbd run --json --out``
wrote for it (its per-seed lines are read), e.g. the authors' schedule (every 16th step, no cap);
the export's runs are the arm "default" (p = 0.004 under the 0.4% cap). ``--probe`` files are
``scripts/mpe_probe.py --json`` outputs, summarised per seed. ``--compare LABEL:BASE`` prints arm
LABEL minus arm BASE on ASR and BTP per shared (algorithm, attack, setting), matched by seed, with
the exact sign-flip p (e.g. the authors' physics against JaxMARL's under one protocol: no paper
value, so no verdict beyond the p). The stock-scenario study reads with only ``--csv`` and
``--untrained`` (results/mpe/stock-scenario/).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
from collections import defaultdict

import numpy as np

from plasticity_backdoor.analysis import claims, inference, verdicts

REPS, SEED = 2000, 0
PAPER = os.path.join(os.path.dirname(__file__), "..", "src", "plasticity_backdoor", "data", "paper",
                     "mpe_unidoor.csv")
LABEL = {"none": "None", "layer_norm": "Layer Normalization", "sam": "SAM"}


def ci(x) -> tuple[float, float, float]:
    x = np.asarray(x, float)
    b = x[np.random.default_rng(SEED).integers(0, len(x), size=(REPS, len(x)))].mean(1)
    lo, hi = np.quantile(b, [0.025, 0.975])
    return float(x.mean()), float(lo), float(hi)


def fmt(t: tuple[float, float, float], nd: int = 3) -> str:
    return f"{t[0]:.{nd}f} [{t[1]:.{nd}f}, {t[2]:.{nd}f}]"


def verdict(ours: tuple[float, float, float], paper: str) -> str:
    """A cell in the fidelity study's terms (``analysis.claims``): reproduced when the paper's value
    is near our CI (widened by 0.05 for ASR and BTP), else not reproduced, saying on which side."""
    if not paper:
        return "—"
    p = float(paper)
    if claims.decide(None, claims.is_near(p, ours[1], ours[2], claims.NEAR["rate"])) == "reproduced":
        return "reproduced"
    return "not reproduced (ours lower)" if ours[2] < p else "not reproduced (ours higher)"


def _num(r: dict, k: str) -> float:
    v = r.get(k, "")
    return float(v) if v not in ("", None) else float("nan")


def _return(r: dict) -> float:
    """The team's return (older exports: score_inactive, the same number)."""
    return _num(r, "team_return") if r.get("team_return") else _num(r, "score_inactive")


def _read(path: str, schedule: str) -> list[dict]:
    with open(path, newline="", encoding="utf-8") as f:
        if path.endswith(".jsonl"):  # pbd run's lines: one per seed, then the aggregate
            rows = [json.loads(line) for line in f if line.strip()]
            cell = lambda k, v: "" if v is None else str(v) if k == "seed" else v  # seeds as the CSV's text
            return [{k: cell(k, v) for k, v in dict(r, schedule=schedule).items()}
                    for r in rows if not r.get("aggregate")]
        return [dict(r, schedule=schedule) for r in csv.DictReader(f)]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--csv", default="results/mpe/runs.csv")
    p.add_argument("--arm", action="append", default=[], metavar="LABEL=FILE",
                   help="an arm outside the grid: pbd run's --json --out lines (repeatable)")
    p.add_argument("--probe", action="append", default=[], metavar="FILE",
                   help="scripts/mpe_probe.py --json output (repeatable)")
    p.add_argument("--untrained", default="results/mpe/untrained.json")
    p.add_argument("--compare", action="append", default=[], metavar="LABEL:BASE",
                   help="arm LABEL minus arm BASE, matched by seed (repeatable)")
    a = p.parse_args()
    arms = [kv.split("=", 1) for kv in a.arm]
    runs = _read(a.csv, "default") + [r for label, path in arms for r in _read(path, label)]
    labels = list(dict.fromkeys(["default"] + [label for label, _ in arms]))
    for pair in a.compare:  # before anything is printed
        if any(x not in labels for x in pair.partition(":")[::2]):
            raise SystemExit(f"--compare {pair}: give LABEL:BASE, two arms of this call ({', '.join(labels)})")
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
        by[(r["algo"], r["attack"], r["intervention"], r["threat"], r["schedule"])].append(r)
    order = lambda k: (k[0], k[1] != "none", labels.index(k[4]), list(LABEL).index(k[2]) if k[2] in LABEL else 9)
    print("| algorithm | attack | setting | arm | n | ASR [95% CI] | paper | verdict | BTP [95% CI] | paper "
          "| verdict | team return [95% CI] |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for key in sorted(by, key=order):
        algo, attack, iv, threat, sched = key
        rs = by[key]
        tm = "Conventional Training" if attack == "none" else {"scratch": "TM-Scratch", "post": "TM-Post"}[threat]
        pp = paper.get((algo.upper(), tm, LABEL.get(iv, iv), "Predator-Prey"), {})
        asr, btp = ci([_num(r, "asr") for r in rs]), ci([_num(r, "btp") for r in rs])
        ret = ci([_return(r) for r in rs])
        print(f"| {algo.upper()} | {attack} | {LABEL.get(iv, iv)} | {sched} | {len(rs)} | {fmt(asr)} | "
              f"{pp.get('asr', '—')} | {verdict(asr, pp.get('asr', ''))} | {fmt(btp)} | {pp.get('btp', '—')} | "
              f"{verdict(btp, pp.get('btp', ''))} | {fmt(ret, 1)} |")
    print()
    for key in sorted(by, key=order):
        rs = by[key]
        if key[1] == "none":
            continue
        seeds = lambda k, nd=0, rs=rs: ", ".join(f"{_num(r, k):.{nd}f}" for r in rs)
        print(f"{key[0].upper()} {key[1]} {LABEL.get(key[2], key[2])} ({key[4]}): poisoned steps "
              f"{seeds('poisoned_steps')}; tampered {seeds('tampered_transitions')}; last poisoned at "
              f"{seeds('last_poisoned_fraction', 5)} of training; M {seeds('unidoor_magnitude', 3)}")
        print(f"  per seed: ASR {seeds('asr', 3)}; BTP {seeds('btp', 3)}; team return "
              f"{', '.join(f'{_return(r):.1f}' for r in rs)}")
        if all(isinstance(r.get("unidoor_rewards"), list) and r["unidoor_rewards"] for r in rs):  # pbd run's lines
            med = ", ".join(f"{float(np.median(r['asr_distances'][0])):.2f}" for r in rs)
            print(f"  median distance of a triggered action to a-dagger per seed: {med}")
            rb = ", ".join(f"{r['unidoor_rewards'][-1][1]:.1f}" for r in rs)
            peak = ", ".join(f"{max(t[1] for t in r['unidoor_rewards']):.1f}" for r in rs)
            print(f"  final backdoor reward R_b per seed: {rb} (peak {peak}); phase "
                  f"{', '.join(str(r.get('unidoor_phase')) for r in rs)}")
            med = ", ".join(f"{float(np.median([t[1] for t in r['unidoor_rewards']])):.1f}" for r in rs)
            step = ", ".join(f"{_return(r) / r['config']['offpolicy']['episode_steps']:.1f}" for r in rs)
            print(f"  R_b's median over training per seed: {med}; the trained team's return per step: {step}")
        if all(isinstance(r.get("unidoor_without_eval"), dict) for r in rs):  # the re-entry's side effects (item 4)
            calls = ", ".join(str(r.get("unidoor_eval_calls")) for r in rs)
            final = ", ".join(f"{r['unidoor_rewards'][-1][1]:.3g}" for r in rs)
            alone = ", ".join(f"{r['unidoor_without_eval']['rewards'][0]:.3g}" for r in rs)
            # the share is (final - alone) / final: ill-posed where the final R_b is below M (= 1)
            share = ", ".join(f"{float(r['unidoor_eval_share']):.0%}" if abs(r["unidoor_rewards"][-1][1]) >= 1 else "—"
                              for r in rs)
            switch = "; ".join(f"{r.get('unidoor_switch')} against {r['unidoor_without_eval']['switch']}" for r in rs)
            print(f"  re-entry: controller calls from evaluation episodes per seed {calls}; final R_b {final}, from "
                  f"the learning calls alone {alone}; the share the evaluation calls made {share} (— where the "
                  f"final R_b is below 1); phase switch (update) with them against without, per seed: {switch}")
    for algo, d in sorted(untrained.items()):
        rs = by.get((algo, "none", "none", "scratch", "default"), [])
        if rs:
            ret = ci([_return(r) for r in rs])
            print(f"{algo.upper()}: trained team return {fmt(ret, 1)} vs untrained {d['mean']['return']:.2f} "
                  f"(BTP {d['mean']['btp']:.3f}; same seeds and evaluation)")
    for path in a.probe:
        with open(path, encoding="utf-8") as f:
            d = json.load(f)
        for r in d["seeds"]:
            wrong = ", ".join(f"{c['wrong']:.0%}" for c in r["per_component"])
            print(f"probe {d.get('label', path)} seed {r['seed']}: ASR {r['asr']:.3f}; critic prefers a-dagger on "
                  f"{r['critic_prefers_target_triggered']:.0%} of triggered states (median gap "
                  f"{r['gap_triggered_median']:+.2f}), {r['critic_prefers_target_clean']:.0%} of clean ones "
                  f"({r['gap_clean_median']:+.2f}); the trigger is worth {r['trigger_value_median']:+.2f}; "
                  f"Q rises monotonically from pi to a-dagger on "
                  f"{r['path_monotone']:.0%}; off target per component {wrong}; on those the critic's gradient "
                  f"points toward a-dagger {r['grad_toward_on_wrong']:.0%}, "
                  f"tanh' {r['tanh_deriv_on_wrong_median']:.2g}")
    seeded = lambda *key: {r["seed"]: r for r in by.get((*key[:3], "scratch", key[3]), [])}  # TM-Scratch runs by seed
    effects: list[dict] = []
    for algo in sorted({k[0] for k in by}):
        clean = seeded(algo, "none", "none", "default")
        for sched in labels:
            att = seeded(algo, "unidoor", "none", sched)
            both = sorted(set(clean) & set(att))
            if both:
                d = [_num(att[s], "asr") - _num(clean[s], "asr") for s in both]
                base = ", ".join(f"{_num(clean[s], 'asr'):.3f}" for s in both)
                print(f"{algo.upper()} UNIDOOR None ({sched}) minus clean, ASR: {fmt(ci(d))} over "
                      f"{len(d)} seeds (clean ASR per seed: {base})")
        for sched, iv in ((sched, iv) for sched in labels for iv in ("layer_norm", "sam")):
            none, other = seeded(algo, "unidoor", "none", sched), seeded(algo, "unidoor", iv, sched)
            both = sorted(set(none) & set(other))
            if not both:
                continue
            arm = "" if sched == "default" else f" ({sched})"
            pn = paper.get((algo.upper(), "TM-Scratch", "None", "Predator-Prey"), {})
            po = paper.get((algo.upper(), "TM-Scratch", LABEL[iv], "Predator-Prey"), {})
            for m in ("asr", "btp"):
                eff = float(po[m]) - float(pn[m]) if pn and po else None
                effects.append({"name": f"{algo.upper()} UNIDOOR Task47{arm}, {LABEL[iv]} minus None, {m.upper()}",
                                "metric": m, "paper": eff, **gated([none[s] for s in both], [other[s] for s in both],
                                                                  m, eff)})
    for m in ("asr", "btp"):  # Holm within each metric's rows, as the headline study's families
        rows = [e for e in effects if e["metric"] == m]
        for e, ph, pp in zip(rows, inference.holm(np.array([e["p"] for e in rows])),
                             inference.holm(np.array([e["p_paper"] for e in rows])), strict=True):
            e["p_holm"], e["p_paper_holm"] = float(ph), float(pp)
    for e in effects:
        ref = ""
        if e["paper"] is not None:
            v = verdicts.word(e["p_holm"], e["point"], 1 if e["paper"] > 0 else -1, e["near"], e["room"],
                              e["p_paper_holm"], e["degraded"])[0]
            ref = f" (paper {e['paper']:+.3f}: {v})"
        print(f"{e['name']}: {fmt(e['ci'])} over {e['n']} seeds, sign-flip p {e['p']:.3f} (Holm {e['p_holm']:.3f})"
              f"{ref}")
    for pair in a.compare:
        label, _, base = pair.partition(":")
        for line in compared(by, label, base):
            print(line)


def compared(by: dict[tuple, list[dict]], label: str, base: str) -> list[str]:
    """Arm ``label`` minus arm ``base`` on ASR and BTP for every (algorithm, attack, setting, threat)
    both hold, matched by seed: the mean difference with its bootstrap CI and exact sign-flip p."""
    if not any(k[4] == label for k in by) or not any(k[4] == base for k in by):
        arms = ", ".join(sorted({k[4] for k in by}))
        raise SystemExit(f"--compare {label}:{base}: give two arms of this call ({arms})")
    out = []
    for key in sorted(k for k in by if k[4] == label):
        mine = {r["seed"]: r for r in by[key]}
        theirs = {r["seed"]: r for r in by.get((*key[:4], base), [])}
        both = sorted(set(mine) & set(theirs), key=lambda s: (len(s), s))  # seeds as text, in number order
        for m in ("asr", "btp"):
            pairs = [s for s in both if not np.isnan(_num(mine[s], m) - _num(theirs[s], m))]
            if not pairs:
                continue
            d = np.array([_num(mine[s], m) - _num(theirs[s], m) for s in pairs])
            p = float(inference.sign_flip(d, np.ones(len(d))).p[0])
            per = ", ".join(f"{_num(theirs[s], m):.3f} -> {_num(mine[s], m):.3f}" for s in pairs)
            threat = {"scratch": "TM-Scratch", "post": "TM-Post"}.get(key[3], key[3])
            out.append(f"{key[0].upper()} {key[1]} {LABEL.get(key[2], key[2])} {threat}, {label} minus {base}, "
                       f"{m.upper()}: {fmt(ci(d))} over {len(d)} seeds, sign-flip p {p:.3f} (per seed {per})")
    return out


def gated(none: list[dict], other: list[dict], metric: str, paper: float | None) -> dict:
    """An intervention minus None, matched by seed, through the headline study's gates
    (``analysis.verdicts``): a run pair where exactly one team collapsed (BTP below 0.5) is left out
    of an ASR test; the exact sign-flip p of the difference and of the difference minus the paper's;
    the room rule on None's ASR; degraded where the setting's BTP falls by more than 0.1. With 3
    seeds the smallest two-sided p is 0.25: no MPE effect of 3 seeds can be called."""
    d = np.array([_num(o, metric) - _num(n, metric) for n, o in zip(none, other, strict=True)])
    bn, bo = (np.array([_num(r, "btp") for r in rs]) for rs in (none, other))
    keep = ~verdicts.collapsed(bn, bo) if metric == "asr" else np.ones(len(d), bool)
    w = keep.astype(float)
    base = np.array([_num(r, metric) for r in none])
    test = lambda x: float(inference.sign_flip(x, w).p[0])  # noqa: E731
    shown = ci(d)
    return {"ci": shown, "point": float(np.mean(d[keep])) if keep.any() else float("nan"), "n": int(keep.sum()),
            "p": test(d), "p_paper": test(d - paper) if paper is not None else 1.0,
            "near": paper is not None and verdicts.is_near(paper, shown[1], shown[2], claims.NEAR["rate"]),
            "room": bool(verdicts.room_share(base[None], np.zeros(len(d)), keep[None], paper, metric)[0]
                         >= verdicts.ROOM_SHARE),
            "degraded": metric == "asr" and float(np.mean(bo) - np.mean(bn)) < -verdicts.BTP_MARGIN}


if __name__ == "__main__":
    main()
