"""The paper's side of every table: its labels for settings, attacks and threat models, and its
packaged tables (data/paper/*.csv). The tables, the figures and the claims all name cells this way.
"""

from __future__ import annotations

import csv
import io
from importlib import resources

from plasticity_backdoor.interventions import REGISTRY
from plasticity_backdoor.interventions.combinations import LABELS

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


def paper_post_asr(paper: dict[str, list[dict[str, str]]], env: str, category: str, attack: str,
                   setting: str) -> tuple[float, str]:
    """The paper's TM-Post ASR of a cell and what it is: the env's own value where its robotic table
    has one (``scc_robotic_tm_post``: None, Plastic, SLac, SSW), else the mean over the env's
    category (``interventions_tm_post`` / ``combinations_tm_post``); NaN where neither has it.
    ``env`` is the paper's name of the env (``EnvSpec.paper_name``)."""
    name, lab, who = env.replace(" ", ""), ATTACK_LABELS.get(attack, attack), setting_label(setting)
    for r in paper.get("scc_robotic_tm_post", []):
        if r["env"] == name and r["attack"] == lab and r["combination"] == who:
            return float(r["asr_mean"]), "env"
    for table, key in (("interventions_tm_post", "intervention"), ("combinations_tm_post", "combination")):
        for r in paper.get(table, []):
            if r[key] == who and r["attack"] == lab and r["category"] == category:
                return float(r["asr_mean"]), "category"
    return float("nan"), ""
