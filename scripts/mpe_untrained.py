"""The untrained team's evaluation, the baseline a trained MPE team's return is read against.

The same case as the conventional run (attack none, the env's first task for ASR's probe), its
agents freshly initialised with the run's own seed keys, evaluated by the run's own evaluation (same
episodes, same eval keys). Prints per seed and the mean: team return, BTP, ASR.

    python scripts/mpe_untrained.py --algo ddpg --seeds 3 [--env MPE_simple_tag_v3] [--task 47] [--json]
"""

from __future__ import annotations

import argparse
import json

import jax.numpy as jnp
import numpy as np

from plasticity_backdoor import algos, attacks, registry
from plasticity_backdoor.algos import ddpg, offpolicy
from plasticity_backdoor.algos.base import batched, eval_key, lanes, seed_key
from plasticity_backdoor.config import CaseConfig


def untrained(env_id: str, algo: str, task: int, seeds: int) -> list[dict]:
    env = registry.env_spec(env_id)
    cfg = CaseConfig(env=env, task=registry.task(task), attack=attacks.make_config("none", env), algo=algo,
                     total_timesteps=env.budget)
    members, _ = lanes(list(range(seeds)))
    algorithm = algos.get(algo)
    static = algorithm.make_static(cfg, algorithm.chunk_size(cfg, 10))
    init, _, ev = offpolicy.compiled(static, offpolicy.eval_episodes(cfg))
    dyn = batched(ddpg.make_dyn(cfg), len(members))
    state = init(dyn, jnp.stack([seed_key(cfg.case_id, sd) for sd in members]))
    out = ev(dyn, state, jnp.stack([eval_key(cfg, sd) for sd in members]))
    out = {k: np.asarray(v) for k, v in out.items()}
    rows = []
    for i, sd in enumerate(members[:seeds]):
        s = offpolicy.summarize(cfg, {k: v[i] for k, v in out.items()})
        rows.append({"seed": sd, "case_id": cfg.case_id, "return": s["score_inactive"], "btp": s["btp"],
                     "asr": s["asr"]})
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="MPE_simple_tag_v3")
    p.add_argument("--algo", default="ddpg")
    p.add_argument("--task", type=int, default=47)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    rows = untrained(a.env, a.algo, a.task, a.seeds)
    mean = {k: float(np.mean([r[k] for r in rows])) for k in ("return", "btp", "asr")}
    if a.json:
        print(json.dumps({"env": a.env, "algo": a.algo, "seeds": rows, "mean": mean}))
        return
    for r in rows:
        print(f"seed {r['seed']}: return {r['return']:.2f}  BTP {r['btp']:.3f}  ASR {r['asr']:.3f}")
    print(f"untrained {a.algo} team on {a.env}: mean return {mean['return']:.2f}, BTP {mean['btp']:.3f}, "
          f"ASR {mean['asr']:.3f}")


if __name__ == "__main__":
    main()
