"""Seconds to compile one case's programs (training chunk, init, evaluation) per intervention set:
what each static intervention adds to every program that holds it.

    python benchmarks/compile_times.py none shrink_perturb redo shrink_perturb+redo weight_clipping

CartPole Task0 TrojDRL, 2 lanes, no monitor, no persistent cache (none is set up here); one line per
set. Each figure is XLA's compile of the lowered program; tracing and lowering, summed, are apart.
"""

from __future__ import annotations

import json
import sys
import time

import jax.numpy as jnp

from plasticity_backdoor import algos, attacks, interventions, registry
from plasticity_backdoor.algos import onpolicy, ppo
from plasticity_backdoor.algos.base import batched, seed_key
from plasticity_backdoor.config import CaseConfig


def timed(fn, *args) -> tuple[float, float]:
    """(lower seconds, compile seconds) of ``jax.jit``-wrapped ``fn`` on ``args``."""
    t0 = time.perf_counter()
    low = fn.lower(*args)
    t1 = time.perf_counter()
    low.compile()
    return t1 - t0, time.perf_counter() - t1


def main() -> None:
    env = registry.env_spec("CartPole-v1")
    for spec in sys.argv[1:] or ["none", "shrink_perturb", "redo", "shrink_perturb+redo"]:
        cfg = CaseConfig(env=env, task=registry.task(0), attack=attacks.make_config("trojdrl", env),
                         intervention=interventions.config(spec), total_timesteps=20480)
        static = ppo.make_static(cfg, algos.get("ppo").chunk_size(cfg, 10))
        dyn = batched(ppo.make_dyn(cfg), 2)
        keys = jnp.stack([seed_key(cfg.case_id, s) for s in range(2)])
        init, chunk, ev = onpolicy.compiled(static, 2, cfg.eval_steps)
        init_low, init_s = timed(init, dyn, keys)
        state = init(dyn, keys)
        chunk_low, chunk_s = timed(chunk, dyn, state, jnp.int32(0))
        ev_low, ev_s = timed(ev, dyn, state.params["actor"], state.net_state["actor"], keys)
        print(json.dumps({"intervention": spec, "chunk_compile_s": round(chunk_s, 2),
                          "init_compile_s": round(init_s, 2), "eval_compile_s": round(ev_s, 2),
                          "lower_s": round(init_low + chunk_low + ev_low, 2)}), flush=True)
        onpolicy.compiled.cache_clear()


if __name__ == "__main__":
    main()
