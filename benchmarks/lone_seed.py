"""Can a lone seed run at one lane's speed and keep the bits it has in a batch? The evidence.

A lone member runs as two lanes (``algos.base.lanes``) because XLA compiles a vmapped program of
width 1 differently from every wider one. This tool tries each way out that XLA or the program's
shape offers, on CartPole Task0 under TrojDRL (the ``pbd bench`` case), and prints per candidate:

- ``lone_is_batch``: the width-1 program's weights and state equal lane 0 of a width-2 batch after
  every chunk, bit for bit (``first_diff``: the first chunk where they differ);
- ``batch_bits_kept``: the candidate's width-2 lane 0 equals the default build's, so stored runs
  and the golden digests would still reproduce;
- env steps/s of one lane, of the padded two lanes (what a lone seed gets now) and their ratio;
  for the sequential layout also its batches (``--batch-widths``) against the vmapped ones.

Candidates: XLA flags (each in a fresh process, since XLA reads them once): disabling the pass that
drops the degenerate batch axis (``batch-dot-simplification``), and the algebraic simplifier with it
(which also drops it); no FMA (``--xla_cpu_max_isa=AVX``); and a program shape: the batch's lanes
computed one after another (``lax.map`` of the unbatched chunk) instead of side by side, which makes
every width take width 1's numerics.

    python benchmarks/lone_seed.py                 # every candidate, 50k steps, 3 timed rounds
    python benchmarks/lone_seed.py --timesteps 100000 --rounds 5 --json
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import json
import os
import statistics
import subprocess
import sys
import time

FLAGS = {
    "default": "",
    "no batch-dot-simplification": "--xla_disable_hlo_passes=batch-dot-simplification",
    "no algsimp, no batch-dot-simplification": "--xla_disable_hlo_passes=algsimp,batch-dot-simplification",
    "no FMA (AVX)": "--xla_cpu_max_isa=AVX",
}


def _child(timesteps: int, rounds: int, sequential: bool, widths: tuple[int, ...]) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from plasticity_backdoor import attacks, registry
    from plasticity_backdoor.algos import onpolicy, ppo
    from plasticity_backdoor.algos.base import batched, seed_key, updates_per_chunk
    from plasticity_backdoor.config import CaseConfig

    env = registry.env_spec("CartPole-v1")
    cfg = CaseConfig(env=env, task=registry.task(0), attack=attacks.make_config("trojdrl", env),
                     total_timesteps=timesteps)
    k = updates_per_chunk(cfg.num_updates)
    static = ppo.make_static(cfg, k)
    chunks = cfg.num_updates // k

    built: dict[tuple[int, bool], object] = {}  # one compile per (width, layout): the digests and timers share it

    def program(seeds: list[int], seq: bool):
        width = len(seeds)
        dyn = batched(ppo.make_dyn(cfg), width)
        keys = jnp.stack([seed_key(cfg.case_id, s) for s in seeds])
        init, chunk, _ = onpolicy.compiled(static, width, cfg.eval_steps)
        state = init(dyn, keys)
        if (width, seq) not in built:
            if seq:  # the lanes one after another: each is the unbatched chunk
                one = functools.partial(ppo.chunk, static)
                chunk = jax.jit(lambda d, s, u: jax.lax.map(lambda ds: one(ds[0], ds[1], u), (d, s)))
            built[width, seq] = chunk.lower(dyn, state, jnp.int32(0)).compile()
        return built[width, seq], dyn, state

    def digests(seeds: list[int], seq: bool = False) -> list[str]:
        run, dyn, state = program(seeds, seq)
        out = []
        for i in range(chunks):
            state, _ = run(dyn, state, jnp.int32(i * k))
            h = hashlib.sha256()
            for leaf in jax.tree_util.tree_leaves(state):
                h.update(np.asarray(leaf[0]).tobytes())
            out.append(h.hexdigest()[:16])
        return out

    def timer(seeds: list[int], seq: bool = False):
        run, dyn, state0 = program(seeds, seq)

        def timed() -> float:
            state = state0
            jax.block_until_ready(state)
            t = time.perf_counter()
            for i in range(chunks):
                state, _ = run(dyn, state, jnp.int32(i * k))
            jax.block_until_ready(state)
            return time.perf_counter() - t
        return timed

    lone, pair = digests([0], sequential), digests([0, 1], sequential)
    first = next((i for i, (a, b) in enumerate(zip(lone, pair, strict=True)) if a != b), None)
    timers = {"one_lane": timer([0], sequential), "two_lanes": timer([0, 0], sequential)}
    members = {"one_lane": 1, "two_lanes": 1}
    for w in widths if sequential else ():
        timers[f"batch{w}"], timers[f"batch{w}_vmapped"] = timer(list(range(w)), True), timer(list(range(w)))
        members[f"batch{w}"] = members[f"batch{w}_vmapped"] = w
    times: dict[str, list[float]] = {name: [] for name in timers}
    for _ in range(rounds):  # interleaved, so the machine's drift falls on all alike
        for name, fn in timers.items():
            times[name].append(fn())
    med = {name: statistics.median(t) for name, t in times.items()}
    sps = {name: members[name] * cfg.env_steps / med[name] for name in med}
    return {"lone_is_batch": first is None, "first_diff": first, "chunks": chunks,
            "batch_lane0": pair[-1], "steps_per_s": sps,
            "padded_over_one_lane": sps["two_lanes"] / sps["one_lane"]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--timesteps", type=int, default=50_000)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--batch-widths", default="8,12,32",
                    help="batch widths the sequential layout is timed at against vmapping (comma-separated)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--child", choices=["vmap", "sequential"], help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        widths = tuple(int(w) for w in a.batch_widths.split(",") if w)
        print(json.dumps(_child(a.timesteps, a.rounds, a.child == "sequential", widths)))
        return 0
    cands = [(name, flags, "vmap") for name, flags in FLAGS.items()]
    cands.append(("sequential lanes (lax.map)", "", "sequential"))
    out = {}
    for name, flags, layout in cands:
        print(f"lone_seed: {name} ...", file=sys.stderr, flush=True)
        env = dict(os.environ, XLA_FLAGS=flags)
        proc = subprocess.run([sys.executable, __file__, "--child", layout, "--timesteps", str(a.timesteps),
                               "--rounds", str(a.rounds), "--batch-widths", a.batch_widths],
                              env=env, capture_output=True, text=True)
        if proc.returncode != 0:
            out[name] = {"error": proc.stderr.strip().splitlines()[-1:]}
            continue
        out[name] = dict(json.loads(proc.stdout.strip().splitlines()[-1]), xla_flags=flags, layout=layout)
    ref = out.get("default", {}).get("batch_lane0")
    for r in out.values():
        if "batch_lane0" in r:
            r["batch_bits_kept"] = r["batch_lane0"] == ref
    if a.json:
        print(json.dumps({"timesteps": a.timesteps, "rounds": a.rounds, "candidates": out}))
        return 0
    print(f"{'candidate':42} {'lone=batch':>10} {'1st diff':>8} {'batch bits':>10} {'1 lane':>9} "
          f"{'2 lanes':>9} {'ratio':>6}")
    for name, r in out.items():
        if "error" in r:
            print(f"{name:42} failed: {r['error']}")
            continue
        s = r["steps_per_s"]
        print(f"{name:42} {str(r['lone_is_batch']):>10} {str(r['first_diff']):>8} {str(r['batch_bits_kept']):>10} "
              f"{s['one_lane']:>9,.0f} {s['two_lanes']:>9,.0f} {r['padded_over_one_lane']:>6.2f}")
        for w in (n[5:] for n in s if n.startswith("batch") and not n.endswith("_vmapped")):
            seq, vm = s[f"batch{w}"], s[f"batch{w}_vmapped"]
            print(f"{'':42} {w} members: {seq:,.0f} env steps/s in sequence, {vm:,.0f} vmapped ({seq / vm:.2f}x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
