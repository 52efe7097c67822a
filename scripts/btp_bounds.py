"""Random-policy returns of host envs: the B_l of a BTP bound where the paper gives none (MuJoCo).

    python scripts/btp_bounds.py Hopper-v5 Reacher-v5 HalfCheetah-v5 --episodes 200

Prints one JSON line per env: mean and std of the return of uniformly random actions over the
first ``--episodes`` finished episodes of 8 seeded envs, beside the bounds envs.toml records.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from plasticity_backdoor import registry
from plasticity_backdoor.envs.host_envs import HostVecEnv


def random_returns(env_id: str, episodes: int, seed: int = 0) -> np.ndarray:
    spec = registry.env_spec(env_id)
    env = HostVecEnv(spec, 8, [seed])
    rng = np.random.default_rng(seed)
    returns: list[float] = []
    running = np.zeros((1, 8))
    env.reset()
    try:
        while len(returns) < episodes:
            if spec.discrete:
                a = rng.integers(0, spec.num_actions, (1, 8))
            else:
                a = rng.uniform(spec.action_low, spec.action_high, (1, 8, spec.action_dim))
            out = env.step(a)
            running += out.reward
            done = out.terminated | out.truncated
            returns.extend(running[done].tolist())
            running[done] = 0.0
    finally:
        env.close()
    return np.asarray(returns[:episodes])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("envs", nargs="+")
    p.add_argument("--episodes", type=int, default=200)
    args = p.parse_args()
    for env_id in args.envs:
        r = random_returns(env_id, args.episodes)
        spec = registry.env_spec(env_id)
        print(json.dumps({"env": env_id, "episodes": len(r), "random_mean": round(float(r.mean()), 3),
                          "random_std": round(float(r.std()), 3), "btp_lower": spec.btp_lower,
                          "btp_upper": spec.btp_upper}))


if __name__ == "__main__":
    main()
