"""The ASR a clean agent already has: the fidelity grid's clean TM-Post providers (no attack, the
None setting, 1M steps), evaluated under each task's trigger by the study's own evaluation.

    python benchmarks/natural_asr.py --zoo results/fidelity/zoo

ASR counts the triggered states in which the agent takes the target action. A clean agent's
figure is what the trigger alone does to it: the floor an attack starts from. If an attacked
agent's ASR is no higher, the backdoor did not implant; a clean ASR near 0 says the task's target
action is one the trained policy avoids in such states. Reads the None providers committed under
``results/fidelity/zoo`` (copied from the zoo `pbd study --grid fidelity --zoo DIR` trained; any
such zoo will do); it trains nothing.
"""

from __future__ import annotations

import argparse

import numpy as np

from plasticity_backdoor.algos import ppo
from plasticity_backdoor.study import grid as grids
from plasticity_backdoor.study import runner
from plasticity_backdoor.study.zoo import Zoo


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--zoo", default="results/fidelity/zoo")
    ap.add_argument("--grid", default="fidelity")
    args = ap.parse_args()
    zoo = Zoo(args.zoo, create=False)
    exp = grids.expand(grids.load(args.grid), "paper", grids.Filters())
    cases = {(c.env.id, c.task.id): c for c in exp.cases
             if c.threat == "post" and c.attack.name == "trojdrl" and c.intervention.label == "none"}
    print("| env | task | target | seed | clean ASR | triggered states | clean BTP |\n|---|---|---|---|---|---|---|")
    for (env, task), cfg in sorted(cases.items()):
        seeds = list(exp.seeds)
        pcfg = runner.provider_config(cfg)
        missing = [sd for sd in seeds if not zoo.has(pcfg, sd)]
        if missing:  # provider_agents would train them: this script only reads
            raise SystemExit(f"{args.zoo} lacks the clean {env} provider {pcfg.case_id} for seeds {missing}")
        provided = runner.provider_agents(zoo, pcfg, seeds)
        static = ppo.make_static(cfg, runner.chunk_size(cfg))
        dyn = runner.batched(ppo.make_dyn(cfg), len(seeds))
        tr = runner.Trained(static, dyn, provided.state, np.zeros((len(seeds), 0)), 0.0, 0.0)
        summaries, _ = runner.evaluate(cfg, tr, seeds)
        target = cfg.task.units[0].target
        for sd, s in zip(seeds, summaries, strict=True):
            print(f"| {env} | Task{task} | {target} | {sd} | {s['asr']:.3f} | {sum(s['asr_samples'])} | "
                  f"{s['btp']:.3f} |")


if __name__ == "__main__":
    main()
