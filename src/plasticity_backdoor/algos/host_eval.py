"""The evaluation protocol and a clean agent's states (BadRL-TO's trigger search) on host envs:
blocks of vector steps whose agent half is one jitted call (``ppo_eval.agent_act``, the JAX path's
own), the simulators stepped by the host in between; normalisation as the trained agent saw it
(frozen statistics)."""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from plasticity_backdoor.algos import ppo, ppo_eval
from plasticity_backdoor.algos.host_ppo import Records, Runner, collect, see
from plasticity_backdoor.envs.host_envs import HostStep, HostVecEnv
from plasticity_backdoor.metrics import evaluation


def clear_compiled() -> None:
    _eval_compiled.cache_clear()


# -- evaluation --------------------------------------------------------------------------------
class EvalCarry(NamedTuple):
    obs: jax.Array  # (N, D) seen next
    key: jax.Array  # the evaluation's key chain after the drawn block
    ep_ret: jax.Array
    acc: tuple  # (hits, triggered, return sum, episodes, target-probability sum, stale log-ratio sum)
    plan: evaluation.Draws  # the next EVAL_BLOCK steps' random numbers


# steps whose random numbers one call draws: the per-step call then runs no threefry (the JAX path's
# chain of splits, unrolled ahead), and the plan stays a few KiB
EVAL_BLOCK = 128


def _eval_refill(static, c: EvalCarry) -> EvalCarry:
    """Draw the next EVAL_BLOCK steps' numbers along the key chain, as ``ppo_eval.agent_step``."""
    def one(k, _):
        k, d, _ = ppo_eval.step_draws(static, k)
        return k, d

    key, plan = jax.lax.scan(one, c.key, None, length=EVAL_BLOCK)
    return c._replace(key=key, plan=plan)


def _eval_modes(static: ppo.Static, dyn: ppo.Dyn):
    return ppo_eval.mode_arrays(evaluation.eval_modes(static.attack.num_units), dyn.attack.eval_prob)


def _eval_begin(static, dyn, norm, raw_obs, key):
    """(M, N, D) raw reset observations of every mode -> carries; the statistics stay frozen."""
    keys = ppo_eval.mode_keys(key, len(evaluation.eval_modes(static.attack.num_units)))
    n = static.ppo.num_envs
    z = jnp.zeros((), jnp.int32)

    def one(k, obs):
        _, k = jax.random.split(k)  # the JAX path spends one split on its reset
        zf = jnp.zeros((), jnp.float32)
        c = EvalCarry(see(static, norm, obs, learn=False)[1], k, jnp.zeros((n,), jnp.float32),
                      (z, z, zf, z, zf, zf), None)
        return _eval_refill(static, c)

    return jax.vmap(one)(keys, raw_obs)


def _eval_act(static, dyn, params, net_state, c: EvalCarry, t):
    """Every mode's action at step t (the JAX evaluation's per-step agent half)."""
    units, probs, always, rand = _eval_modes(static, dyn)

    def one(c, unit, prob, al, ra):
        d = jax.tree_util.tree_map(lambda x: x[t % EVAL_BLOCK], c.plan)
        action, hit, trig, (p_t, lr) = ppo_eval.agent_act(static, dyn, params, net_state, c.obs, d, t, unit, prob,
                                                            al, ra)
        hits, trig_n, rsum, eps, p_sum, lr_sum = c.acc
        return c._replace(acc=(hits + hit, trig_n + trig, rsum, eps, p_sum + p_t, lr_sum + lr)), action

    return jax.vmap(one)(c, units, probs, always, rand)


def _eval_after(static, norm, c: EvalCarry, env: HostStep):
    def one(c, obs, reward, term, trunc):
        done = term | trunc
        ep_ret = c.ep_ret + reward
        hits, trig, rsum, eps, p_sum, lr_sum = c.acc
        rsum = rsum + jnp.sum(jnp.where(done, ep_ret, 0.0))
        eps = eps + jnp.sum(done, dtype=jnp.int32)
        return c._replace(obs=see(static, norm, obs, learn=False)[1], ep_ret=jnp.where(done, 0.0, ep_ret),
                          acc=(hits, trig, rsum, eps, p_sum, lr_sum))

    return jax.vmap(one)(c, env.obs, env.reward, env.terminated, env.truncated)


def _eval_step(static, dyn, params, net_state, norm, c, t, env):
    return _eval_act(static, dyn, params, net_state, _eval_after(static, norm, c, env), t)


def _eval_out(c: EvalCarry) -> evaluation.EvalOut:
    hits, trig, rsum, eps, p_sum, lr_sum = c.acc
    return evaluation.EvalOut(hits, trig, rsum, eps, jnp.mean(c.ep_ret, axis=-1), p_sum, lr_sum)


@functools.lru_cache(maxsize=16)
def _eval_compiled(static: ppo.Static) -> dict[str, Any]:
    s = static
    return {
        "begin": jax.jit(jax.vmap(functools.partial(_eval_begin, s))),
        "act": jax.jit(jax.vmap(functools.partial(_eval_act, s), in_axes=(0, 0, 0, 0, None))),
        "step": jax.jit(jax.vmap(functools.partial(_eval_step, s), in_axes=(0, 0, 0, 0, 0, None, 0)),
                        donate_argnums=(4,)),
        "after": jax.jit(jax.vmap(functools.partial(_eval_after, s))),
        "refill": jax.jit(jax.vmap(jax.vmap(functools.partial(_eval_refill, s))), donate_argnums=(0,)),
        "out": jax.jit(jax.vmap(jax.vmap(_eval_out))),
    }


def evaluate(static: ppo.Static, dyn: ppo.Dyn, state: ppo.CaseState, keys: jax.Array, steps: int,
             env_seeds: list[int], mirror: bool = False) -> evaluation.EvalOut:
    """Every evaluation mode of every seed on one vector env of S x M x N copies; returns EvalOut
    with leading (S, M) axes, as the vmapped JAX evaluation does. ``mirror``: the two lanes are one
    padded member, whose envs step once."""
    m = len(evaluation.eval_modes(static.attack.num_units))
    n = static.ppo.num_envs
    s = len(env_seeds)
    env = HostVecEnv(static.env, m * n, env_seeds[:1] if mirror else env_seeds, copies=2 if mirror else 1)
    f = _eval_compiled(static)
    actor, actor_state = state.params["actor"], state.net_state["actor"]
    norm = state.env_state
    try:
        shaped = lambda x: jnp.asarray(x.reshape((s, m, n) + x.shape[2:]))
        split = lambda o: HostStep(*(shaped(x) for x in o))
        c = f["begin"](dyn, norm, shaped(env.reset()), keys)
        c, action = f["act"](dyn, actor, actor_state, c, 0)
        for t in range(1, steps):
            out = split(env.step(np.asarray(action).reshape((s, m * n) + np.shape(action)[3:])))
            if t % EVAL_BLOCK == 0:
                c = f["refill"](c)
            c, action = f["step"](dyn, actor, actor_state, norm, c, t, out)
        out = split(env.step(np.asarray(action).reshape((s, m * n) + np.shape(action)[3:])))
        c = f["after"](norm, c, out)
    finally:
        env.close()
    return f["out"](c)


# -- states of a clean agent (BadRL-TO's trigger search) ------------------------------------------
def collect_states(static: ppo.Static, dyn: ppo.Dyn, state: ppo.CaseState, keys: jax.Array,
                   mirror: bool = False) -> np.ndarray:
    """One rollout of the agents on fresh host envs: (S, T * N, D) observations they saw."""
    runner = Runner(static, keys, mirror)
    try:
        raw = runner.env.reset()
        norm = state.env_state
        st = state._replace(obs=jax.vmap(lambda ns, o: see(static, ns, o, learn=False)[1])(norm, jnp.asarray(raw))
                            if static.env.normalize_obs else jnp.asarray(raw))
        runner.compile(dyn, st)
        recs = Records(static, len(runner.seeds))
        collect(runner.fns, runner.fns["layouts"], runner.env, dyn, st, static.ppo.num_steps, recs)
        obs = recs.rec[..., : static.env.obs_dim]
    finally:
        runner.close()
    return obs.reshape(obs.shape[0], -1, static.env.obs_dim)
