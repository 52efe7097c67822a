"""What is read from a trained DDPG/MADDPG agent: evaluation episodes (BTP's return, ASR's
distances to a-dagger) and the figures' data (the LayerNorm figure's hiddens, the weight-magnitude
figure's second kernel). The training program is ``ddpg.py``'s."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from plasticity_backdoor.algos.ddpg import Dyn, State, Static, policy, vec_reset, vec_step
from plasticity_backdoor.algos.ddpg_nets import Actor, apply_net
from plasticity_backdoor.attacks import common as attack_common
from plasticity_backdoor.metrics import pathologies


def eval_episode(static: Static, dyn: Dyn, state: State, key: jax.Array, unit: jax.Array | None):
    """One evaluation episode of every parallel env with deterministic actions and no tampering.
    With ``unit``, each step triggers the target's observation with probability ``eval_prob``
    (unit's dim and value) and records the distance of its action to a-dagger in [-1, 1].
    Returns (mean learner return per env, distances (T, N), triggered (T, N))."""
    spec, t_agent, steps = static.spec, static.spec.target, static.hp.episode_steps
    k_reset, k_trig, k_steps = jax.random.split(key, 3)
    obs, env_state = vec_reset(static, k_reset)
    n = static.hp.num_envs
    trig = (jax.random.bernoulli(k_trig, dyn.attack.eval_prob, (steps, n)) if unit is not None
            else jnp.zeros((steps, n), bool))
    target = dyn.attack.targets[unit] if unit is not None else jnp.zeros((spec.act_dims[t_agent],))

    def step(carry, xs):
        env_state, obs, ret = carry
        k, mask = xs
        seen = list(obs)
        if unit is not None:
            seen[t_agent] = attack_common.trigger(static.attack, dyn.attack, obs[t_agent], mask, unit)
        acts = policy(static, state, tuple(seen))
        dist = jnp.linalg.norm(jnp.clip(acts[t_agent], -1.0, 1.0) - target, axis=-1)
        obs, env_state, rew = vec_step(static, k, env_state, acts)
        return (env_state, obs, ret + jnp.mean(rew[:, list(spec.team)], axis=1)), (dist, mask)

    (_, _, ret), (dist, mask) = jax.lax.scan(step, (env_state, obs, jnp.zeros((n,), jnp.float32)),
                                             (jax.random.split(k_steps, steps), trig))
    return ret, dist, mask


def evaluate(static: Static, dyn: Dyn, state: State, key: jax.Array, episodes: int):
    """Clean episodes (BTP's return) and, per backdoor unit, triggered episodes (ASR's distances).
    Returns {"return": (episodes, N), "dist": (units, episodes, T, N), "triggered": same}."""
    k_clean, k_units = jax.random.split(key)
    clean = jax.lax.map(lambda k: eval_episode(static, dyn, state, k, None)[0], jax.random.split(k_clean, episodes))
    dists, masks = [], []
    for u, ku in enumerate(jax.random.split(k_units, static.attack.num_units)):
        _, d, m = jax.lax.map(lambda k, u=u: eval_episode(static, dyn, state, k, jnp.int32(u)),
                              jax.random.split(ku, episodes))
        dists.append(d)
        masks.append(m)
    return {"return": clean, "dist": jnp.stack(dists), "triggered": jnp.stack(masks)}


def activation_comparison(static: Static, dyn: Dyn, state: State) -> dict[str, jax.Array]:
    """The LayerNorm figure's data for the target's actor: its hiddens on the monitor's probe states
    and on the same states with the first unit's trigger."""
    i, ls = static.spec.target, static.spec.learners
    me = state.learners[ls.index(i)]
    obs = state.monitor.probe["obs"][ls.index(i)]
    act = Actor(static.actor_net(i))
    (_, benign), _ = apply_net(act, me.params["actor"], me.net_state["actor"], obs)
    (_, trig), _ = apply_net(act, me.params["actor"], me.net_state["actor"],
                          obs.at[:, dyn.attack.dims[0]].set(dyn.attack.values[0]))
    return pathologies.compare_hiddens(benign, trig)


def second_layer(static: Static, state: State) -> jax.Array:
    """The target actor's second linear kernel as the forward pass uses it (the weight-magnitude figure)."""
    i = static.spec.target
    me = state.learners[static.spec.learners.index(i)]
    return pathologies.actor_kernels(static.actor_net(i), me.params["actor"], me.net_state["actor"])[1]
