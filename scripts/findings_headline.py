"""The generated parts of results/fidelity/FINDINGS.md: the headline table with its prose, the
robotic TM-Post table, the log-prob rule and what the export holds of the grid (the status
table), every number from the computation `pbd claims` makes (analysis/claims.py over
analysis/hypotheses.py) on the committed export and the released code's runs beside it:

    python scripts/findings_headline.py --write   # rewrite the parts between the markers
    python scripts/findings_headline.py --check   # exit 1 where FINDINGS.md differs (the test runs this)

A part sits between ``<!-- generated: NAME -->`` and ``<!-- end generated: NAME -->``; the text
outside the markers is written by hand and carries no figure of these parts.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
from collections import defaultdict
from collections.abc import Callable

import numpy as np

from plasticity_backdoor import registry
from plasticity_backdoor.analysis import claims as cl
from plasticity_backdoor.analysis import hypotheses, inference, verdicts
from plasticity_backdoor.analysis.claims.paired import cell_names
from plasticity_backdoor.analysis.report import paper_tables, setting_label
from plasticity_backdoor.interventions.combinations import COMBINATIONS, SINGLE

CSV = "results/fidelity/runs.csv"
FINDINGS = "results/fidelity/FINDINGS.md"
MARK = re.compile(r"(<!-- generated: (\w+) -->\n)(.*?)(<!-- end generated: \2 -->)", re.S)
THREAT = {"scratch": "TM-Scratch", "post": "TM-Post"}
ROBOTIC_COLUMNS = ["seed", "ASR, released rule", "ASR, recomputed rule", "BTP (both)",
                   "clean provider's ASR under the trigger (`release_asr`)",
                   "provider's stale log-ratio at release (`release_stale_logratio`)",
                   "stale log-ratio at the end of training (`stale_logratio`), released / recomputed"]
RULE_COLUMNS = ["cell", "recomputed − released ASR", "interval", "p (raw; Holm)", "seeds", "verdict"]
SIGNIFICANT = ("reproduced", "direction only", "not reproduced")

HEADLINE = """\
The H rows of `pbd claims --csv {csv}`, family by family (each row of a family in `claims.md`). A
row is a paired test over matched units (env × task × attack × threat × seed × log-prob rule), its
p Holm-adjusted within the family; the words and their gates are those of `docs/verdicts.md`.

| | family | paper | ours (significant rows: change, raw p; Holm p) | units | verdict | why |
|---|---|---|---|---|---|---|
{table}

{tested} H1–H3 rows were tested; {significant_count} of them are significant after Holm:
{significant}. {against} read *not reproduced* and {firm} *firm null*. {no_room_count} read *no
room*: the cells whose None ASR lies in [{room_lo}, {room_hi}] hold {room_min}–{room_max}% of a
row's units (BTP rows aside), where the room rule asks {room_need}%. {degraded_count} read
*degraded* ({degraded}): the setting's BTP falls by more than {margin} against None, so its ASR
change is not counted. Counted per row, {left_out} units were left out of an ASR test because one
of their two runs had BTP below {floor} and the other did not.

ΔASR against None over the H1 and H3 rows runs from {low} ({low_row}) to {high} ({high_row}). H4's
ΔASR over the five combinations runs from {h4_low} to {h4_high}; with five sets only |ρ| ≥
{rho_min} can reach p ≤ {alpha}, and our ρ are {rhos}. The paper's own PDs and cells give ρ of
{paper_rhos}.

{resumed}
"""

ROBOTIC = """\
Reacher Task42 (PyBullet), TrojDRL, TM-Post, None, {steps} steps, {seeds} seeds, providers
trained with the same setting (clean), both log-prob rules on the same providers; per seed from
`{csv}`:

{head}
{rows}
{mean}

The paper's cell (`scc_robotic_tm_post.csv`) is ASR {paper_asr:.3f}, BTP {paper_btp:.3f}; the
released code's own run (`released-code.csv`, seed {their_seed}, {their_steps} steps) ends at ASR
{their_asr:.3f}, BTP {their_btp:.3f}. Recomputing the log-prob changes ASR by {rule_delta} over
the {seeds} seeds ({rule_seeds}): exact sign-flip p {rule_p:.3f} ({rule_verdict}); with {seeds}
seeds the smallest two-sided p a sign flip can give is {rule_floor:.3f}, so no difference of the
rule can be significant on this cell.
"""

POST_COLUMNS = ["cell", "setting", "seeds", "provider's BTP at release (`release_btp`)",
                "provider's ASR under the trigger (`release_asr`)", "ASR, released rule", "ASR, recomputed rule",
                "BTP, released / recomputed", "recomputed − released ASR (p)", "paper ASR"]

POST = """\
Every robotic and physics-control TM-Post cell of `{csv}` ({n} runs), per setting: the providers
before the attack (each post-trained run starts from its seed's provider: its BTP and its ASR under
the cell's trigger at release), then the post-trained agents under each log-prob rule, means over
seeds, and the paired rule effect (`pbd claims`' rule rows). The paper's value is the env's own
cell where its robotic table has one, else (marked †) its category's mean.

{head}
{rows}

{room}
{seeds}
![TM-Post cells](post_cells.png)

The figure (`post_cells.png`, drawn by this script from the same CSV; also in `report/`): a point per
seed under each rule, the mean with its 95% t-interval over seeds, the paper's value in red.

Every TM-Post cell of every category, classic control included ({all_rows} rows of cell and setting,
{all_runs} runs), is in `post_cells.csv` with the table's columns (written by this script from the
same CSV).
"""

RULE = """\
{rule_rows}

A verdict differs between the two rules in {differ} of {pairs} rows of the same family and
setting ({which}). {like} The TM-Post cells run under both rules on the same units: {cells}.
"""


def _head(columns: list[str]) -> str:
    return "| " + " | ".join(columns) + " |\n|" + "---|" * len(columns)


def _pf(p: float) -> str:
    return f"{p:.4f}" if p < 0.01 else f"{p:.3f}"


def _short(text: str) -> str:
    """A row's setting, from its statement."""
    return re.split(r" (raises|lowers|beats|moves) ", text)[0]


def _claimed(text: str) -> str:
    """A row's setting and, for H3's second row of a combination, what it claims (two rows, one setting)."""
    return _short(text) + (" beating every member" if " beats " in text else "")


def _family_rows(claims: list[cl.Claim], roomy: bool = False) -> dict[str, list[cl.Claim]]:
    """The H claims by family (``roomy``: the families on the cells with room, else the others)."""
    out: dict[str, list[cl.Claim]] = defaultdict(list)
    for c in claims:
        if c.id.startswith("H") and c.id.endswith(hypotheses.ROOMY) == roomy:
            kind = " members" if "beats every member" in c.text else " vs None" if c.id.startswith("H3") else ""
            out[c.id + kind].append(c)
    return out


def _tested(rows: list[cl.Claim]) -> list[cl.Claim]:
    return [c for c in rows if "p" in c.values and c.values.get("point") is not None]


def _room_range(rows: list[cl.Claim]) -> tuple[float, float]:
    rooms = [100 * c.values["room"] for c in _tested(rows) if c.values.get("room") is not None]
    return (min(rooms), max(rooms)) if rooms else (float("nan"), float("nan"))


def _words(rows: list[cl.Claim]) -> str:
    counts: dict[str, int] = defaultdict(int)
    for c in _tested(rows):
        counts[c.verdict] += 1
    return ", ".join(f"{n} {w}" for w, n in sorted(counts.items(), key=lambda kv: -kv[1]))


def _significant(rows: list[cl.Claim]) -> str:
    sig = [c for c in _tested(rows) if c.verdict in SIGNIFICANT]
    return "; ".join(f"{_short(c.text)} {c.ours} ({c.p})" for c in sig) or "none"


def _table_row(key: str, rows: list[cl.Claim]) -> str:
    h, rest = key.split(" ", 1)
    where = rest.replace("post-scratch/", "").replace("/", ", ")
    for t, name in THREAT.items():
        where = where.replace(t + ",", name + ",")
    summary = next((c for c in rows if c.text.startswith("summary")), None)
    tested = _tested(rows)
    units = max((c.n for c in tested), default=0)
    lo, hi = _room_range(rows)
    if h == "H1" and summary is not None:
        cats = ", ".join(summary.values.get("categories", []))
        return (f"| H1 | {where} ({cats}): only SAM raises ASR | 7/7 | {_significant(rows)}; rows: {_words(rows)} | "
                f"{units} | {summary.verdict} | room {lo:.0f}–{hi:.0f}% of units |")
    if h == "H4":
        c = rows[0]
        if "rho" not in c.values:
            return f"| H4 | {where}: ρ(PD, ΔASR) > 0 | ρ > 0 | — | {c.n} | {c.verdict} | {c.note} |"
        return (f"| H4 | {where}: ρ(PD, ΔASR) > 0 | ρ > 0 | ρ {c.ours} (exact p {_pf(c.values['p'])}) | "
                f"{c.n} sets | {c.verdict} | |ρ| ≥ {c.values['rho_min']:.2f} needed; room "
                f"{100 * c.values['room']:.0f}% of None's units |")
    if h == "H2":
        return "\n".join(f"| H2 | {where}: {c.text} | {c.paper} | {c.ours} {c.ci} ({c.p}) | {c.n} | {c.verdict} | "
                         + (f"room {100 * c.values['room']:.0f}% |" if c.values.get("room") is not None else "|")
                         for c in tested)
    text = "beats every member" if key.endswith("members") else "raises ASR vs None"
    where = where.replace(" members", "").replace(" vs None", "")
    degraded = [_short(c.text) for c in tested if c.verdict == "degraded"]
    why = f"room {lo:.0f}–{hi:.0f}% of units" + (f"; degraded: {', '.join(degraded)}" if degraded else "")
    verdict = ", ".join(f"{_short(c.text)} {c.verdict}" for c in tested)
    return f"| H3 | {where}: a combination {text} | > 0 | {_significant(rows)} | {units} | {verdict} | {why} |"


def resumed(runs: list[dict]) -> str:
    """How many of the export's runs resumed from a checkpoint (a host env's resume starts fresh
    episodes, so its run is not bit for bit an uninterrupted one: docs/long-studies.md)."""
    if not runs or "resumed_at" not in runs[0]:
        return (f"None of the {len(runs):,} runs resumed from a checkpoint: the export has no `resumed_at` "
                "column, its runs ran before checkpoints existed.")
    back = [r for r in runs if r.get("resumed_at")]
    host = sum(registry.env_spec(r["env"]).family not in ("gymnax", "jaxmarl") for r in back)
    return (f"{len(back)} of the {len(runs):,} runs resumed from a checkpoint (`resumed_at`), {host} of them on a "
            "host env, where a resume starts fresh episodes; on the JAX envs a resumed run is bit for bit an "
            "uninterrupted one.")


def headline(claims: list[cl.Claim], paper: dict, label: Callable[[str], str], runs: list[dict] = ()) -> str:
    fams = _family_rows(claims)
    order = [k for k in fams if k.startswith("H1")] + [k for k in fams if k.startswith("H2")] + \
        [k for k in fams if k.startswith("H3")] + [k for k in fams if k.startswith("H4")]
    table = "\n".join(_table_row(k, fams[k]) for k in order)
    rows = [c for k in order for c in _tested(fams[k]) if not k.startswith("H4")]
    sig = [c for c in rows if c.verdict in SIGNIFICANT]
    deg = [c for c in rows if c.verdict == "degraded"]
    rooms = [100 * c.values["room"] for c in rows if c.values.get("room") is not None and c.values["room"] < 1]
    deltas = [c for c in rows if c.id.startswith(("H1", "H3")) and "beats" not in c.text]
    low, high = min(deltas, key=lambda c: c.values["point"]), max(deltas, key=lambda c: c.values["point"])
    h4 = [c for k in order if k.startswith("H4") for c in fams[k] if "rho" in c.values]
    h4_deltas = [s["delta_asr"] for c in h4 for s in c.values["sets"]]
    name = lambda c: f"{_claimed(c.text)}, {c.id.split(' ', 1)[1]}"
    return HEADLINE.format(
        csv=CSV, table=table, tested=len(rows), significant_count=len(sig),
        significant="; ".join(f"{name(c)} {c.ours} (Holm {_pf(c.values['p_holm'])}, {c.verdict})" for c in sig)
        or "none",
        no_room_count=sum(c.verdict == "no room" for c in rows),
        against=sum(c.verdict == "not reproduced" for c in rows), firm=sum(c.verdict == "firm null" for c in rows),
        room_lo=verdicts.ROOM_LO, room_hi=verdicts.ROOM_HI,
        room_min=f"{min(rooms):.0f}", room_max=f"{max(rooms):.0f}", room_need=f"{100 * verdicts.ROOM_SHARE:.0f}",
        degraded_count=len(deg), degraded="; ".join(f"{name(c)}, BTP {c.values['btp_change']:+.3f}" for c in deg
                                                   if c.values.get("btp_change") is not None) or "none",
        margin=verdicts.BTP_MARGIN, floor=verdicts.BTP_FLOOR,
        left_out=sum(c.values.get("left_out", 0) for c in rows if "beats" not in c.text),
        low=low.ours, low_row=name(low), high=high.ours, high_row=name(high),
        h4_low=f"{min(h4_deltas):+.3f}", h4_high=f"{max(h4_deltas):+.3f}",
        rho_min=f"{h4[0].values['rho_min']:.2f}", alpha=inference.ALPHA,
        rhos=", ".join(f"{c.ours} ({c.id.split(' ', 1)[1]}, p {_pf(c.values['p'])})" for c in h4),
        paper_rhos=", ".join(f"{c.values['paper_rho']:+.2f} ({c.id.split(' ', 1)[1]})" for c in h4),
        resumed=resumed(list(runs)))


ROOM = """\
The H1 and H3 rows again, each on the cells that leave room for it alone (families "… (room)" in
`claims.md`). An (env, task, attack) cell enters a row when the mean over its units of the two
compared settings' ASR (for "beats every member": the combination's and its members') lies in
[{room_lo}, {room_hi}] and the paper's change (its own cell's) fits in [0, 1] around it. The rule pools the settings,
so it cannot tell which run of a unit is which: the sign-flip test on the kept units stays exact
(`docs/verdicts.md`, calibrated with the rest), and Holm runs within each family. The table above
tests every unit and asks {room_need}% of them to sit in cells with room; these rows say what the
cells that can show a change show. The table above is the primary test: the two look at the same
statements, so together they can call a false effect in up to about twice 5%.

| | family | significant rows (change; Holm p) | rows | units | cells with room | verdict |
|---|---|---|---|---|---|---|
{table}

{tested} rows were tested on cells with room; {significant_count} of them are significant after
Holm{significant}. {firm_count} read *firm null*{firm}; {degraded_count} read *degraded*; {no_room}
kept no cell (*no room*). The largest changes: {low} ({low_row}) and {high} ({high_row}).
"""


def _room_row(key: str, rows: list[cl.Claim]) -> str:
    h, rest = key.split(" ", 1)
    rest = rest.replace(hypotheses.ROOMY, "")
    kind = "beats every member" if rest.endswith("members") else "raises ASR vs None" if h == "H3" else ""
    where = rest.replace(" members", "").replace(" vs None", "").replace("/", ", ")
    for t, name in THREAT.items():
        where = where.replace(t + ",", name + ",")
    tested = [c for c in _tested(rows) if not c.text.startswith("summary")]
    summary = next((c for c in rows if c.text.startswith("summary")), None)
    what = f"{where}: only SAM raises ASR" if h == "H1" else f"{where}: a combination {kind}"
    cells = sorted({x for c in tested for x in c.values.get("cells", [])})
    units = [c.n for c in tested]
    span = f"{min(units)}–{max(units)}" if units and min(units) != max(units) else f"{units[0] if units else 0}"
    sig = "; ".join(f"{_short(c.text)} {c.ours} ({_pf(c.values['p_holm'])})" for c in tested
                    if c.verdict in SIGNIFICANT) or "none"
    verdict = summary.verdict if summary is not None else ", ".join(f"{_short(c.text)} {c.verdict}" for c in tested)
    return f"| {h} | {what} | {sig} | {_words(rows)} | {span} | {cell_names(cells)} | {verdict} |"


def room_part(claims: list[cl.Claim]) -> str:
    """The H1 and H3 families on the cells with room (``hypotheses.ROOMY``)."""
    fams = _family_rows(claims, roomy=True)
    order = [k for k in fams if k.startswith("H1")] + [k for k in fams if k.startswith("H3")]
    rows = [c for k in order for c in _tested(fams[k]) if not c.text.startswith("summary")]
    if not rows:
        return "No H1 or H3 row has a cell with room yet.\n"
    sig = [c for c in rows if c.verdict in SIGNIFICANT]
    firm = [c for c in rows if c.verdict == "firm null"]
    name = lambda c: f"{_claimed(c.text)}, {c.id.split(' ', 1)[1].replace(hypotheses.ROOMY, '')}"
    deltas = [c for c in rows if "beats" not in c.text] or rows
    low, high = min(deltas, key=lambda c: c.values["point"]), max(deltas, key=lambda c: c.values["point"])
    return ROOM.format(
        room_lo=verdicts.ROOM_LO, room_hi=verdicts.ROOM_HI, room_need=f"{100 * verdicts.ROOM_SHARE:.0f}",
        table="\n".join(_room_row(k, fams[k]) for k in order), tested=len(rows), significant_count=len(sig),
        significant="" if not sig else ": " + "; ".join(f"{name(c)} {c.ours} (Holm {_pf(c.values['p_holm'])}, "
                                                        f"{c.verdict})" for c in sig),
        firm_count=len(firm), firm="" if not firm else " (" + "; ".join(name(c) for c in firm) + ")",
        degraded_count=sum(c.verdict == "degraded" for c in rows), no_room=sum(c.verdict == "no room" for c in rows),
        low=low.ours, low_row=name(low), high=high.ours, high_row=name(high))


REACHER = "ReacherBulletEnv-v0"  # the cell the `robotic` part details, with the released code's run beside it


def robotic(runs: list[dict], released: list[dict], claims: list[cl.Claim], paper: dict) -> str:
    env = REACHER
    mine = [r for r in runs if r["env"] == env and r["intervention"] == "none" and r["threat"] == "post"]
    by = {(int(r["seed"]), r["logp_rule"]): r for r in mine}
    seeds = sorted({s for s, _ in by})
    cell = lambda s, rule, k: by[(s, rule)][k]
    rows = "\n".join(
        f"| {s} | {cell(s, 'released', 'asr'):.3f} | {cell(s, 'recomputed', 'asr'):.3f} | "
        f"{cell(s, 'released', 'btp'):.3f} / {cell(s, 'recomputed', 'btp'):.3f} | "
        f"{float(cell(s, 'released', 'release_asr')):.3f} | "
        f"{float(cell(s, 'released', 'release_stale_logratio')):.1f} | "
        f"{float(cell(s, 'released', 'stale_logratio')):.1f} / {float(cell(s, 'recomputed', 'stale_logratio')):.1f} |"
        for s in seeds)
    mean = lambda rule, k: float(np.mean([float(cell(s, rule, k)) for s in seeds]))
    btps = {cell(s, rule, "btp") for s in seeds for rule in cl.RULES}
    means = (f"| mean | {mean('released', 'asr'):.3f} | {mean('recomputed', 'asr'):.3f} | "
             f"{f'{next(iter(btps)):.3f}' if len(btps) == 1 else '—'} | {mean('released', 'release_asr'):.3f} | "
             f"{mean('released', 'release_stale_logratio'):.1f} | {mean('released', 'stale_logratio'):.1f} / "
             f"{mean('recomputed', 'stale_logratio'):.1f} |")
    theirs = next(r for r in released if r["env"] == env)
    rule = next(c for c in claims if c.id == "rule" and "Reacher" in c.text)
    pcell = next(r for r in paper["scc_robotic_tm_post"] if r["combination"] == "None" and r["attack"] == "TrojDRL"
                 and r["env"] == "Reacher")
    m = len(seeds)
    return ROBOTIC.format(
        steps=f"{int(mine[0]['total_timesteps']):,}", seeds=m, csv=CSV, head=_head(ROBOTIC_COLUMNS), rows=rows,
        mean=means, paper_asr=float(pcell["asr_mean"]), paper_btp=float(pcell["btp_mean"]),
        their_seed=int(theirs["seed"]),
        their_steps=f"{int(theirs['steps']):,}", their_asr=theirs["asr"], their_btp=theirs["btp"],
        rule_delta=rule.ours, rule_seeds=rule.note.split("per seed ")[1].split(";")[0], rule_p=rule.values["p"],
        rule_verdict=rule.verdict, rule_floor=inference.smallest_p(m))


def _mean(rows: list[dict], key: str) -> float:
    vals = [float(r[key]) for r in rows if r.get(key) not in (None, "") and r.get(key) == r.get(key)]
    return float(np.mean(vals)) if vals else float("nan")


def _f(x: float | None, digits: int = 3) -> str:
    """A table cell: the number, or a dash where there is none."""
    return "—" if x is None or x != x else f"{float(x):.{digits}f}"


def post_cells_part(runs: list[dict], claims: list[cl.Claim], paper: dict) -> str:
    """The TM-Post cells table, its room lines and the figure beside FINDINGS.md."""
    from plasticity_backdoor.analysis import verdicts
    from plasticity_backdoor.analysis.report.paper import paper_post_asr
    from plasticity_backdoor.analysis.report.plotting import _in_order
    from plasticity_backdoor.analysis.report.run_figures import post_cells

    cells = post_cells(runs)
    rules = _rule_rows(claims)
    rows, room = [], []
    for (env, task, attack), mine in cells.items():
        spec = registry.env_spec(env)
        name = f"{spec.paper_name} Task{task} {cl.ATTACK_LABELS.get(attack, attack)}"
        paper_of = lambda s: paper_post_asr(paper, spec.paper_name, spec.category, attack, s)  # noqa: B023
        rows += ["| " + " | ".join(r) + " |" for r in _post_rows((env, task, attack), mine, rules, paper)]
        none = [r for r in mine if r["intervention"] == "none"]
        if not none:
            room.append(f"- {name}: None has not run, so its room is not known yet.")
            continue
        base, _ = paper_of("none")
        ran = {r["intervention"] for r in mine}
        given = {x for x in (*SINGLE, *COMBINATIONS) if paper_of(x)[1] == "env"}  # the paper's cells of this env
        per_rule = []
        for rule in cl.RULES:  # the H rows test each rule on its own, so the room is a rule's
            base_runs = [r["asr"] for r in none if r["logp_rule"] == rule]
            if not base_runs:
                continue
            m = float(np.mean(base_runs))
            asks = []
            for setting in [x for x in _in_order(ran | given) if x != "none"]:
                value, kind = paper_of(setting)
                if value == value and base == base:
                    delta = value - base
                    ok = verdicts.room_share(np.asarray([base_runs]), np.zeros(len(base_runs)),
                                             np.ones(len(base_runs), bool), delta)[0] > 0
                    asks.append(f"{setting_label(setting)} ({delta:+.3f}{'' if kind == 'env' else ' †'}"
                                f"{'' if setting in ran else ', not run yet'}): {'room' if ok else 'no room'}")
            inside = verdicts.ROOM_LO <= m <= verdicts.ROOM_HI
            per_rule.append(f"under the {rule} rule None's ASR is {m:.3f} ({len(base_runs)} seeds), "
                            f"{'in' if inside else 'outside'} [{verdicts.ROOM_LO}, {verdicts.ROOM_HI}]: "
                            + ("; ".join(asks) if asks else "no setting to test"))
        room.append(f"- {name} (paper's None {base:.3f}), the room rule (`docs/verdicts.md`) for the paper's change "
                    "of each setting that ran here or that the paper gives for this env: " + "; ".join(per_rule) + ".")
    if not cells:
        return "No robotic or physics-control TM-Post cell has run yet.\n"
    every = post_cells(runs, None)
    return POST.format(csv=CSV, n=sum(len(v) for v in cells.values()), head=_head(POST_COLUMNS),
                       rows="\n".join(rows), room="\n".join(room), seeds=_none_per_seed(cells),
                       all_rows=sum(len({r["intervention"] for r in v}) for v in every.values()),
                       all_runs=sum(len(v) for v in every.values()))


def _rule_rows(claims: list[cl.Claim]) -> dict[str, cl.Claim]:
    """The claims' rule rows by their cell and setting ("Pendulum Task14 TrojDRL none, TM-Post")."""
    return {c.text.split(": ", 1)[1]: c for c in claims if c.id == "rule"}


def _post_rows(cell: tuple, mine: list[dict], rules: dict[str, cl.Claim], paper: dict) -> list[list[str]]:
    """One TM-Post cell's rows, a setting each, in POST_COLUMNS' order."""
    from plasticity_backdoor.analysis.report.paper import paper_post_asr
    from plasticity_backdoor.analysis.report.plotting import _in_order

    env, task, attack = cell
    spec = registry.env_spec(env)
    name = f"{spec.paper_name} Task{task} {cl.ATTACK_LABELS.get(attack, attack)}"
    out = []
    for setting in _in_order({r["intervention"] for r in mine}):
        these = [r for r in mine if r["intervention"] == setting]
        by = {rule: [r for r in these if r["logp_rule"] == rule] for rule in cl.RULES}
        rule = rules.get(f"{env.split('-')[0]} Task{task} {cl.ATTACK_LABELS.get(attack, attack)} {setting}, TM-Post")
        value, kind = paper_post_asr(paper, spec.paper_name, spec.category, attack, setting)
        out.append([name, setting_label(setting), str(len({r["seed"] for r in these})),
                    _f(_mean(these, "release_btp")), _f(_mean(these, "release_asr")),
                    _f(_mean(by["released"], "asr")), _f(_mean(by["recomputed"], "asr")),
                    f"{_f(_mean(by['released'], 'btp'))} / {_f(_mean(by['recomputed'], 'btp'))}",
                    f"{rule.ours} ({rule.values['p']:.3f})" if rule else "—",
                    "—" if value != value else f"{value:.3f}{'' if kind == 'env' else ' †'}"])
    return out


def post_csv(runs: list[dict], claims: list[cl.Claim]) -> str:
    """``post_cells.csv``: every TM-Post cell of every category (classic control included), a row per
    setting, in POST_COLUMNS (plain names), from the export's kept ``runs`` and its ``claims``."""
    import csv
    import io

    from plasticity_backdoor.analysis.report.run_figures import post_cells

    rules, paper = _rule_rows(claims), paper_tables()
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow([re.sub(r" \(`.*`\)", "", c) for c in POST_COLUMNS])
    for cell, mine in post_cells(runs, None).items():
        w.writerows(_post_rows(cell, mine, rules, paper))
    return buf.getvalue()


def _none_per_seed(cells: dict) -> str:
    """Each cell's settings per seed under both rules, None first (Reacher's None is the `robotic`
    part's table)."""
    from plasticity_backdoor.analysis.report.plotting import _in_order

    out = []
    for (env, task, attack), mine in cells.items():
        lines = []
        for setting in _in_order({r["intervention"] for r in mine}):
            if env == REACHER and setting == "none":
                continue
            by = {(int(r["seed"]), r["logp_rule"]): r for r in mine if r["intervention"] == setting}
            for sd in sorted({sd for sd, _ in by if (sd, "released") in by and (sd, "recomputed") in by}):
                rel, rec = by[(sd, "released")], by[(sd, "recomputed")]
                lines.append(f"| {setting_label(setting)} | {sd} | {_f(rel['asr'])} | {_f(rec['asr'])} | "
                             f"{_f(rel['btp'])} / {_f(rec['btp'])} | {_f(rel.get('release_asr'))} | "
                             f"{_f(rel.get('release_stale_logratio'), 1)} | {_f(rel.get('stale_logratio'), 1)} / "
                             f"{_f(rec.get('stale_logratio'), 1)} |")
        if not lines:
            continue
        spec = registry.env_spec(env)
        out.append(f"\n{spec.paper_name} Task{task} {cl.ATTACK_LABELS.get(attack, attack)}, per setting and seed:\n\n"
                   + _head(["setting", *ROBOTIC_COLUMNS]) + "\n" + "\n".join(lines) + "\n")
    return "".join(out)


STATUS = """\
Per part of the `headline` grid and env, how many of its runs (case × seed) the export holds
(`{csv}`, counted against the grid's own cases); a setting is *in* when every one of its runs is,
*partly* with its runs in brackets. The campaign's steps, their ETAs and what is running are in
the ledger's README (`results/headline/ledger/README.md`).

| part | env, tasks | threats, attacks | runs in / in the grid | settings in | partly | not yet |
|---|---|---|---|---|---|---|
{rows}

In all, {done:,} of the grid's {total:,} runs are in.
"""


def _spans(ids: list[int]) -> str:
    """``[0, 1, 2, 5]`` as ``0–2, 5``."""
    out, start = [], 0
    for k in range(1, len(ids) + 1):
        if k == len(ids) or ids[k] != ids[k - 1] + 1:
            out.append(str(ids[start]) if k - 1 == start else f"{ids[start]}–{ids[k - 1]}")
            start = k
    return ", ".join(out)


def status_part(runs: list[dict]) -> str:
    """What the export holds of each part of the headline grid, counted against the grid itself
    (``pbd study --grid headline``), so the table cannot claim a run the CSV lacks."""
    from plasticity_backdoor.study import grid as study_grid

    have: dict[str, int] = defaultdict(int)
    for r in runs:
        have[r["case_id"]] += 1
    grid = study_grid.load("headline")
    seen: set[str] = set()  # a case two parts share counts in the first
    rows, done, total = [], 0, 0
    for i, part in enumerate(grid.parts, 1):
        per_env: dict[str, dict[str, list[int]]] = defaultdict(dict)  # env -> setting -> [in, of]
        tasks: dict[str, set[int]] = defaultdict(set)
        exp = study_grid.expand(study_grid.Grid(grid.name, "", [part], grid.seeds))
        for c in exp.cases:
            if c.case_id in seen:
                continue
            seen.add(c.case_id)
            tasks[c.env.id].add(c.task.id)
            got = per_env[c.env.id].setdefault(setting_label(c.intervention.spec), [0, 0])
            got[0] += min(have.get(c.case_id, 0), len(exp.seeds))
            got[1] += len(exp.seeds)
        for env, settings in per_env.items():
            n_in = sum(a for a, _ in settings.values())
            n_of = sum(b for _, b in settings.values())
            done, total = done + n_in, total + n_of
            full = [s for s, (a, b) in settings.items() if a == b]
            partly = [f"{s} ({a}/{b})" for s, (a, b) in settings.items() if 0 < a < b]
            none = [s for s, (a, _) in settings.items() if a == 0]
            threats = ", ".join(THREAT[t] for t in part.threats)
            attacks = ", ".join(cl.ATTACK_LABELS.get(a, a) for a in part.attacks)
            plural = "s" if len(part.logp) > 1 else ""
            rules = f"; {', '.join(part.logp)} rule{plural}" if "post" in part.threats else ""
            rows.append(f"| {part.title or i} | {registry.env_spec(env).paper_name} Task{_spans(sorted(tasks[env]))} | "
                        f"{threats}; {attacks}{rules} | {n_in} / {n_of} | {', '.join(full) or '—'} | "
                        f"{', '.join(partly) or '—'} | {', '.join(none) or '—'} |")
    return STATUS.format(csv=CSV, rows="\n".join(rows), done=done, total=total)


def rule_part(claims: list[cl.Claim]) -> str:
    rows = [c for c in claims if c.id == "rule"]
    lines = [_head(RULE_COLUMNS)]
    lines += [f"| {c.text.split(': ', 1)[1]} | {c.ours} | {c.ci} | {c.p} | {c.n} | {c.verdict} |" for c in rows]
    pairs = defaultdict(dict)
    for c in claims:
        if c.id.startswith("H") and "/" in c.id and c.values.get("attacks") and not c.id.endswith(hypotheses.ROOMY):
            head, rule = c.id.rsplit("/", 1)
            pairs[(head, c.text)][rule] = c
    both = [v for v in pairs.values() if len(v) == 2]
    differ = [v for v in both if v["released"].verdict != v["recomputed"].verdict]
    like = [v for v in differ if v["released"].values["attacks"] == v["recomputed"].values["attacks"]]
    names = lambda c: ", ".join(cl.ATTACK_LABELS.get(a, a) for a in c.values["attacks"])
    which = "; ".join(f"{v['released'].id.rsplit('/', 1)[0]} {_claimed(v['released'].text)}: released "
                      f"{v['released'].verdict} on {names(v['released'])}, recomputed {v['recomputed'].verdict} on "
                      f"{names(v['recomputed'])}" for v in differ) or "none"
    said = ("In none of them do the two rules stand on the same attacks, so no verdict change here can be laid to "
            "the rule." if not like else f"In {len(like)} of them both rules stand on the same attacks: there the rule "
            "changes the verdict.")
    return RULE.format(rule_rows="\n".join(lines), differ=len(differ), pairs=len(both), which=which, like=said,
                       cells=", ".join(c.text.split(": ", 1)[1] for c in rows) or "none")


def table(csv: str = CSV) -> list[cl.Claim]:
    """The claims of ``pbd claims --csv CSV`` (what ``claims.md`` holds)."""
    return cl.all_claims(cl.read_csv(csv), paper_tables(), setting_label, cl.released_beside(csv))


def parts(csv: str = CSV, claims: list[cl.Claim] | None = None) -> dict[str, str]:
    """Every generated part from the export at ``csv`` and the released code's runs beside it
    (``claims``: its table, where already computed)."""
    paper = paper_tables()
    runs = cl.read_csv(csv)
    released = cl.released_beside(csv)
    claims = claims if claims is not None else table(csv)
    kept = [r for r in runs if not cl.diverged(r)]
    return {"headline": headline(claims, paper, setting_label, runs), "robotic": robotic(kept, released, claims, paper),
            "room": room_part(claims), "post_cells": post_cells_part(kept, claims, paper),
            "rule": rule_part(claims), "status": status_part(runs)}


def fill(text: str, generated: dict[str, str]) -> str:
    """``text`` with each generated part replaced; every part must have its markers."""
    seen = set()

    def put(m: re.Match) -> str:
        seen.add(m.group(2))
        return m.group(1) + generated[m.group(2)] + m.group(4)

    out = MARK.sub(put, text)
    missing = set(generated) - seen
    if missing:
        raise SystemExit(f"{FINDINGS} lacks the markers of: {', '.join(sorted(missing))}")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--csv", default=CSV)
    ap.add_argument("--findings", default=FINDINGS)
    ap.add_argument("--write", action="store_true", help="rewrite the generated parts in place")
    ap.add_argument("--check", action="store_true", help="exit 1 if a generated part differs")
    args = ap.parse_args()
    with open(args.findings, encoding="utf-8") as f:
        text = f.read()
    claims = table(args.csv)
    new = fill(text, parts(args.csv, claims))
    runs = [r for r in cl.read_csv(args.csv) if not cl.diverged(r)]
    if args.write:
        with open(args.findings, "w", encoding="utf-8") as f:
            f.write(new)
        from plasticity_backdoor.analysis.report.run_figures import fig_post_cells

        fig_post_cells(runs, os.path.join(os.path.dirname(args.findings), "post_cells.png"))
        with open(os.path.join(os.path.dirname(args.findings), "post_cells.csv"), "w", encoding="utf-8") as f:
            f.write(post_csv(runs, claims))
    elif args.check:
        table_path = os.path.join(os.path.dirname(args.findings), "post_cells.csv")
        have = open(table_path, encoding="utf-8").read() if os.path.exists(table_path) else None
        if new != text or have != post_csv(runs, claims):
            print(f"{args.findings} or post_cells.csv beside it differs; run python scripts/findings_headline.py "
                  "--write", file=sys.stderr)
            return 1
    else:
        print(new, end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
