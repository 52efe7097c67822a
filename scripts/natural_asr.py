"""The ASR a clean agent already has: the fidelity grid's clean TM-Post providers (no attack, the
None setting, 1M steps), evaluated under each task's trigger by the study's own evaluation.

    python scripts/natural_asr.py --zoo results/fidelity/zoo
    python scripts/natural_asr.py --zoo runs/fidelity-zoo --settings all   # every setting's providers

ASR counts the triggered states in which the agent takes the target action. A clean agent's
figure is what the trigger alone does to it: the floor an attack starts from. If an attacked
agent's ASR is no higher, the backdoor did not implant; a clean ASR near 0 says the task's target
action is one the trained policy avoids in such states. Reads the None providers committed under
``results/fidelity/zoo`` (copied from the zoo `pbd study --grid fidelity --zoo DIR` trained; any
such zoo will do); it trains nothing. With ``--settings`` (names, or ``all``) it reads those
settings' providers instead and ends with one mean per setting and task: the release ASR every
TM-Post case of the grid starts from (the same evaluation draws as the post-trained agents').
"""

from __future__ import annotations

import argparse

import numpy as np

from plasticity_backdoor import algos
from plasticity_backdoor.algos import ppo
from plasticity_backdoor.algos.base import Trained, batched
from plasticity_backdoor.study import grid as grids
from plasticity_backdoor.study import loop
from plasticity_backdoor.study.zoo import Zoo


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--zoo", default="results/fidelity/zoo")
    ap.add_argument("--grid", default="fidelity")
    ap.add_argument("--settings", default="none", help="comma-separated settings (labels as in the export), "
                                                       "or all: every setting of the grid's TM-Post cases")
    args = ap.parse_args()
    zoo = Zoo(args.zoo, create=False)
    exp = grids.expand(grids.load(args.grid), "paper", grids.Filters())
    post = [c for c in exp.cases if c.threat == "post" and c.attack.name == "trojdrl"]
    known = sorted({c.intervention.label for c in post})
    wanted = known if args.settings == "all" else args.settings.split(",")
    if unknown := [w for w in wanted if w not in known]:
        raise SystemExit(f"unknown setting(s) {', '.join(unknown)}; the grid's are: {', '.join(known)}, or all")
    cases = {(c.env.id, c.task.id, c.intervention.label): c for c in post if c.intervention.label in wanted}
    several = len(wanted) > 1
    means: dict[str, dict[str, float]] = {}
    head = "| env | task | target | seed | clean ASR | triggered states | clean BTP |"
    lead = ("| setting ", "|---") if several else ("", "")
    print(lead[0] + head + "\n" + lead[1] + "|---|---|---|---|---|---|---|")
    for (env, task, setting), cfg in sorted(cases.items()):
        seeds = list(exp.seeds)
        pcfg = loop.provider_config(cfg)
        missing = [sd for sd in seeds if not zoo.has(pcfg, sd)]
        if missing:  # provider_agents would train them: this script only reads
            raise SystemExit(f"{args.zoo} lacks the clean {env} provider {pcfg.case_id} for seeds {missing}")
        provided = loop.provider_agents(zoo, pcfg, seeds)
        _, _, state = provided.agents  # (static, dyn, state) of the released agents
        static = ppo.make_static(cfg, algos.get("ppo").chunk_size(cfg))
        dyn = batched(ppo.make_dyn(cfg), len(seeds))
        tr = Trained(static, dyn, state, np.zeros((len(seeds), 0)), {}, 0.0, 0.0)
        summaries, _ = loop.evaluate(cfg, tr, seeds)
        target = cfg.task.units[0].target
        for sd, s in zip(seeds, summaries, strict=True):
            print((f"| {setting} " if several else "") + f"| {env} | Task{task} | {target} | {sd} | {s['asr']:.3f} | "
                  f"{sum(s['asr_samples'])} | {s['btp']:.3f} |")
        means.setdefault(setting, {})[f"{env.split('-')[0]} Task{task}"] = float(
            np.mean([s["asr"] for s in summaries]))
    if several:
        cols = sorted({k for row in means.values() for k in row})
        print("\nrelease ASR, mean over seeds\n| setting | " + " | ".join(cols) + " |\n|---" + "|---" * len(cols) + "|")
        for setting, row in means.items():
            print(f"| {setting} | " + " | ".join(f"{row[c]:.3f}" if c in row else "—" for c in cols) + " |")


if __name__ == "__main__":
    main()
