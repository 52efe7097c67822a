"""PPO's evaluation loop (attacks.md decision 7): every mode of ``metrics.evaluation.eval_modes``
in one vmapped scan per seed, on the JAX envs; the host-env loop (``host_ppo``) replays the same
draws step by step, so a case's figures agree whichever loop ran it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from plasticity_backdoor import policy
from plasticity_backdoor.algos.ppo import Dyn, Static
from plasticity_backdoor.attacks import common as attack_common
from plasticity_backdoor.envs.jax_envs import make_vec_env
from plasticity_backdoor.metrics.evaluation import Draws, EvalOut, eval_modes


def step_draws(static: Static, key: jax.Array) -> tuple[jax.Array, Draws, jax.Array]:
    """(next key, this step's draws, env key): the evaluation's key chain, one step."""
    n = static.ppo.num_envs
    key, k_z, k_act, k_rand, k_env = jax.random.split(key, 5)
    draws = Draws(jax.random.uniform(k_z, (), jnp.float32), policy.noise(static.net, k_act, n),
                  policy.random_action(static.net, k_rand, n, static.env.action_low, static.env.action_high))
    return key, draws, k_env


def agent_act(static: Static, dyn: Dyn, actor_params, actor_state, obs, d: Draws, t, unit, trig_prob, always,
              use_random):
    """The agent's half of one evaluation step from its draws: trigger (never at step 0; all envs
    at once), sampled or random action, hit count. Returns (action, hits, triggered, (sum of
    pi(a†|s), sum of the stale log-ratio) over the triggered samples)."""
    n = static.ppo.num_envs
    a_dyn = dyn.attack
    z = ((d.u_trigger < trig_prob) & (t > 0)) | always  # jax.random.bernoulli on the same bits
    mask = jnp.broadcast_to(z, (n,))
    seen = attack_common.trigger(static.attack, a_dyn, obs, mask, unit)
    action, logp, out = policy.sample_from(static.net, actor_params, seen, d.noise, actor_state)
    p_t, ratio = target_stats(static, a_dyn, out, logp, unit)
    action = jnp.where(use_random, d.random_action, action)
    hit = attack_common.matches(static.attack, a_dyn, action, unit)
    sums = (jnp.sum(jnp.where(mask, p_t, 0.0)), jnp.sum(jnp.where(mask, ratio, 0.0)))
    return action, jnp.sum(hit & mask, dtype=jnp.int32), jnp.sum(mask, dtype=jnp.int32), sums


def target_stats(static: Static, a_dyn: attack_common.AttackDyn, actor_out, logp: jax.Array,
                 unit) -> tuple[jax.Array, jax.Array]:
    """Per env: pi(a†|s) (discrete; 0 for continuous actions) and log pi(a†|s) - log pi(a|s) of the
    sampled a. Under the released rule a tampered transition stores log pi(a|s) with a† as its
    action, so exp of the second is where its PPO ratio starts: near 0, its gradient is too."""
    n = logp.shape[0]
    target = attack_common.target_action(static.attack, a_dyn, unit)
    target = (jnp.broadcast_to(target, (n,)) if static.env.discrete
              else jnp.broadcast_to(target, (n, static.env.action_dim)))
    logp_t, _ = policy.log_prob_entropy(static.net, actor_out, target)
    p_t = jnp.exp(logp_t) if static.env.discrete else jnp.zeros_like(logp_t)
    return p_t, logp_t - logp


def agent_step(static: Static, dyn: Dyn, actor_params, actor_state, obs, key, t, unit, trig_prob, always,
               use_random):
    """The agent's half of one evaluation step: draws, then ``agent_act``. Returns (next key,
    action, hits, triggered, env key)."""
    key, d, k_env = step_draws(static, key)
    action, hits, trig, sums = agent_act(static, dyn, actor_params, actor_state, obs, d, t, unit, trig_prob,
                                         always, use_random)
    return key, action, hits, trig, sums, k_env


def _eval_run(static: Static, dyn: Dyn, actor_params, actor_state, key, unit, trig_prob, always,
              use_random, steps: int) -> EvalOut:
    n = static.ppo.num_envs
    venv = make_vec_env(static.env, n)
    k_reset, key = jax.random.split(key)
    obs, env_state = venv.reset(k_reset)

    def step(carry, _):
        (env_state, obs, key, ep_ret, hits, trig, rsum, eps, tsum), t = carry
        key, action, hit, triggered, sums, k_env = agent_step(static, dyn, actor_params, actor_state, obs, key, t,
                                                              unit, trig_prob, always, use_random)
        hits, trig = hits + hit, trig + triggered
        tsum = (tsum[0] + sums[0], tsum[1] + sums[1])
        env_state, tr = venv.step(k_env, env_state, action)
        done = tr.terminated | tr.truncated
        ep_ret = ep_ret + tr.reward
        rsum = rsum + jnp.sum(jnp.where(done, ep_ret, 0.0))
        eps = eps + jnp.sum(done, dtype=jnp.int32)
        ep_ret = jnp.where(done, 0.0, ep_ret)
        return ((env_state, tr.obs, key, ep_ret, hits, trig, rsum, eps, tsum), t + 1), None

    z32 = jnp.zeros((), jnp.int32)
    zf = jnp.zeros((), jnp.float32)
    carry0 = (env_state, obs.astype(jnp.float32), key, jnp.zeros((n,), jnp.float32), z32, z32, zf, z32, (zf, zf))
    # the step index rides in the carry: an arange of ``steps`` would be a constant of that size
    (carry, _), _ = jax.lax.scan(step, (carry0, z32), None, length=steps)
    _, _, _, ep_ret, hits, trig, rsum, eps, tsum = carry
    return EvalOut(hits, trig, rsum, eps, jnp.mean(ep_ret), *tsum)


def mode_arrays(modes: list[tuple[str, int]], eval_prob: jax.Array):
    """Per mode: (unit, trigger probability, trigger every step, random policy) as arrays."""
    units = jnp.asarray([u for _, u in modes], jnp.int32)
    probs = jnp.stack([eval_prob if m == "asr" else jnp.zeros_like(eval_prob) for m, _ in modes])
    always = jnp.asarray([m == "active" for m, _ in modes])
    rand = jnp.asarray([m == "random" for m, _ in modes])
    return units, probs, always, rand


def mode_keys(key: jax.Array, n: int) -> jax.Array:
    """One key per evaluation mode, from the seed's evaluation key."""
    return jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(n))


def evaluate(static: Static, dyn: Dyn, actor_params, actor_state, key: jax.Array, steps: int) -> EvalOut:
    """All modes of one seed; outputs have a leading axis over ``eval_modes``."""
    modes = eval_modes(static.attack.num_units)
    units, probs, always, rand = mode_arrays(modes, dyn.attack.eval_prob)
    keys = mode_keys(key, len(modes))
    run = lambda k, u, pr, al, ra: _eval_run(static, dyn, actor_params, actor_state, k, u, pr, al, ra, steps)
    return jax.vmap(run)(keys, units, probs, always, rand)
