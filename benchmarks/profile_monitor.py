"""Where one pathology measurement's time goes on CartPole Task0 (TrojDRL), against a PPO update:
the sharpness power iteration on the minibatch and on the probe batch, the per-state gradients,
the parameter metrics. Milliseconds per call, at the width a 1-seed run executes (two lanes),
compilation excluded. The monitor's share of a run is about samples x sample / (U x update): an
estimate from a fresh agent (power iterations converge at another pace later in training);
``pbd bench --monitor`` measures the real share over a whole run.

    python benchmarks/profile_monitor.py            # the whole minibatch, all 20 iterations (default)
    python benchmarks/profile_monitor.py 64         # on its first 64 states
    python benchmarks/profile_monitor.py 0 0.01     # the whole minibatch, stopping at residual 0.01
    python benchmarks/profile_monitor.py 0 0 12     # at 12 lanes (the fidelity grid's CartPole batches)

The floor: a Hessian-vector product costs at least the gradient it differentiates, so ``iters`` plain
gradients of the same loss on the same states (``gradients_*``) bound what any exact power iteration
can cost; the last line is the monitor's share with both sharpness iterations at that bound.
"""

from __future__ import annotations

import sys
import time

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from plasticity_backdoor import attacks, registry
from plasticity_backdoor.algos import ppo, ppo_monitor
from plasticity_backdoor.algos.base import batched, seed_key
from plasticity_backdoor.config import CaseConfig
from plasticity_backdoor.metrics import monitor as mon
from plasticity_backdoor.metrics import pathologies


def _timed(fn, *args, repeats: int) -> float:
    jax.block_until_ready(fn(*args))
    t = time.perf_counter()
    for _ in range(repeats):
        out = fn(*args)
    jax.block_until_ready(out)
    return 1e3 * (time.perf_counter() - t) / repeats


def profile(sharpness_states: int, tol: float = 0.0, width: int = 2, repeats: int = 20) -> dict[str, float]:
    env = registry.env_spec("CartPole-v1")
    cfg = CaseConfig(env=env, task=registry.task(0), attack=attacks.make_config("trojdrl", env),
                     total_timesteps=env.budget)
    static = ppo.make_static(cfg, 1, mon.MonitorConfig(sharpness_states=sharpness_states, sharpness_tol=tol))
    plain = ppo.make_static(cfg, 1)
    dyn = batched(ppo.make_dyn(cfg), width)
    keys = jnp.stack([seed_key(cfg.case_id, s) for s in range(width)])
    state = jax.jit(jax.vmap(lambda d, k: ppo.init(static, d, k)))(dyn, keys)
    after, traj, _ = jax.jit(jax.vmap(lambda d, s: ppo.rollout(static, d, s)))(dyn, state)
    m = static.monitor

    def batch_of(st, tr):
        flat = lambda x: x.reshape((-1,) + x.shape[2:])[: static.ppo.minibatch_size]
        z = jnp.zeros(static.ppo.minibatch_size)
        return ppo.Batch(flat(tr.obs), flat(tr.action), flat(tr.logp), flat(tr.value), z + 1.0, z)

    mb = jax.vmap(batch_of)(after, traj)
    probe = jax.tree_util.tree_map(lambda x: x[:, : m.states], mb)
    key = jax.random.PRNGKey(0)
    v = lambda f: jax.jit(jax.vmap(f))

    def sharp(d, st, b):
        pr = ppo_monitor.pathology_probes(static, d, st.params, st.net_state, b)
        return pathologies.sharpness(pr.actor_loss, st.params["actor"]["mlp"], key, m.iters, m.sharpness_tol).value

    def gradients(d, st, b):  # the floor of `iters` exact HVPs: `iters` gradients of the same loss
        pr = ppo_monitor.pathology_probes(static, d, st.params, st.net_state, b)
        flat, unravel = ravel_pytree(st.params["actor"]["mlp"])
        g = jax.grad(lambda x: pr.actor_loss(unravel(x)))
        return jax.lax.fori_loop(0, m.iters, lambda i, acc: acc + g(flat + 1e-9 * acc), jnp.zeros_like(flat))

    def grads(d, st, b, p):
        pr, pp = (ppo_monitor.pathology_probes(static, d, st.params, st.net_state, x) for x in (b, p))
        both = jax.tree_util.tree_map(lambda a, c: jnp.concatenate([a, c]), pr.states, pp.states)
        return ppo_monitor.per_state_grads(static, d, st.params, st.net_state, both)

    def sample(d, st, b, p):
        return ppo_monitor.monitor_sample(static, d, st.params, st.net_state, b, p, key)

    return {
        "rollout": _timed(jax.jit(jax.vmap(lambda d, s: ppo.rollout(plain, d, s))), dyn, state, repeats=repeats),
        "update": _timed(jax.jit(jax.vmap(lambda d, s, t: ppo.update_from_rollout(plain, d, s, t, jnp.int32(5)))),
                         dyn, after, traj, repeats=repeats),
        "sample": _timed(v(sample), dyn, after, mb, probe, repeats=repeats),
        "sharpness_minibatch": _timed(v(sharp), dyn, after, mb, repeats=repeats),
        "sharpness_probe": _timed(v(sharp), dyn, after, probe, repeats=repeats),
        "gradients_minibatch": _timed(v(gradients), dyn, after, mb, repeats=repeats),
        "gradients_probe": _timed(v(gradients), dyn, after, probe, repeats=repeats),
        "per_state_grads": _timed(v(grads), dyn, after, mb, probe, repeats=repeats),
        "param_metrics": _timed(v(lambda st: mon.measure_params(static.net, st.params["actor"],
                                                                st.net_state["actor"])), after, repeats=repeats),
        "updates": cfg.num_updates, "samples": len(m.slots),
    }


if __name__ == "__main__":
    k = int(sys.argv[1]) if len(sys.argv) > 1 else 0
    tol = float(sys.argv[2]) if len(sys.argv) > 2 else 0.0
    width = int(sys.argv[3]) if len(sys.argv) > 3 else 2
    r = profile(k, tol, width)
    for name in ("rollout", "update", "sample", "sharpness_minibatch", "sharpness_probe", "gradients_minibatch",
                 "gradients_probe", "per_state_grads", "param_metrics"):
        print(f"{name:20s} {r[name]:8.2f} ms")

    def cost(sample: float) -> float:
        share = r["samples"] * sample / (r["updates"] * (r["rollout"] + r["update"]))
        return 100 * share / (1 + share)

    floor = r["sample"] - (r["sharpness_minibatch"] + r["sharpness_probe"]) + (r["gradients_minibatch"]
                                                                                + r["gradients_probe"])
    print(f"estimated monitoring cost: {cost(r['sample']):.1f}% of steps/s at {width} lanes "
          f"({r['samples']} samples over {r['updates']} updates, sharpness on "
          f"{k or 'the whole minibatch of'} {'states' if k else '256 states'}, tol {tol})")
    print(f"with the sharpness at its floor (each HVP costed as one plain gradient): {cost(floor):.1f}%")
