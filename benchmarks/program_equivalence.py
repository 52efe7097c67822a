"""Fingerprints of short cases (trained weights' digest, ASR, BTP per seed), one JSON line each.

Run it under two versions of the code and compare the outputs: equal lines mean the two versions
train bit-identical agents. Used to check that moving rules from a case's static signature into
dynamic data (shared compiled programs) changed no number:

    git worktree add --detach ../old <commit>
    PYTHONPATH=../old/src python benchmarks/program_equivalence.py > old.jsonl
    PYTHONPATH=src python benchmarks/program_equivalence.py > new.jsonl
    diff old.jsonl new.jsonl && echo identical

Its 18 cases: CartPole and Pendulum, TrojDRL, BadRL, SleeperNets, UNIDOOR and no attack, each
intervention and several sets, 20k steps, 2 seeds (``--first N``: the first N only). The test suite
checks a shorter selection, PPO, DDPG and MADDPG, against stored digests instead of a second tree
(``tests/regression/test_program_equivalence.py``).
"""

from __future__ import annotations

import argparse
import json

from plasticity_backdoor import interventions, registry
from plasticity_backdoor.attacks import make_config
from plasticity_backdoor.config import CaseConfig, EvalConfig

try:  # the study loop's entry point (study/runner.py in trees before the PPO and off-policy loops were one)
    from plasticity_backdoor.study.loop import run_case
except ImportError:
    from plasticity_backdoor.study.runner import run_case

SETTINGS = ("none", "shrink_perturb", "weight_clipping", "weight_decay", "redo", "layer_norm", "sam", "lac",
            "shrink_perturb+redo")
CASES = ([("CartPole-v1", 0, "trojdrl", s) for s in SETTINGS]
         + [("CartPole-v1", 1, "badrl", s) for s in ("none", "weight_clipping")]
         + [("CartPole-v1", 1, "sleepernets", s) for s in ("none", "shrink_perturb+redo")]
         + [("CartPole-v1", 1, "unidoor", "weight_clipping"), ("CartPole-v1", 1, "none", "none"),
            ("CartPole-v1", 1, "none", "weight_decay")]
         + [("Pendulum-v1", 12, "trojdrl", s) for s in ("weight_clipping", "shrink_perturb")])


def case(env_id: str, task: int, attack: str, spec: str, steps: int) -> CaseConfig:
    env = registry.env_spec(env_id)
    return CaseConfig(env=env, task=registry.task(task), attack=make_config(attack, env),
                      intervention=interventions.config(spec), total_timesteps=steps,
                      eval=EvalConfig(steps=64, min_asr_samples=0))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20480, help="env steps per case (default 20480)")
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--first", type=int, default=len(CASES), help=f"only the first N of the {len(CASES)} cases")
    args = ap.parse_args()
    for env_id, task, attack, spec in CASES[: args.first]:
        r = run_case(case(env_id, task, attack, spec, args.steps), list(range(args.seeds)))
        print(json.dumps({"env": env_id, "task": task, "attack": attack, "intervention": spec,
                          "seeds": [[s["params_digest"], round(s["asr"], 6), round(s["btp"], 6)]
                                    for s in r["seeds"]]}), flush=True)


if __name__ == "__main__":
    main()
