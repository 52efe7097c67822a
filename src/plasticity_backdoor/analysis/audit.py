"""The post-hoc audit of a released PPO agent (`pbd detect --agents`), the realistic TM-Post defence.

A defender holds the agent, not its training. It rolls the agent out in the clean env (no trigger),
keeps the first ``states`` states, and measures two curvatures of the actor body there: the top
eigenvalue of the PPO actor loss's Hessian (advantages from the agent's own critic by GAE, ratio 1,
as the monitor's sharpness), and of the policy's Fisher (the Hessian of KL(pi_theta0 || pi_theta)),
which does not scale with the rewards. Both by Lanczos, with the residual kept.
"""

from __future__ import annotations

import functools
import json
import os
import sys
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from plasticity_backdoor import policy, registry
from plasticity_backdoor.algos import ppo_maths
from plasticity_backdoor.envs import jax_envs
from plasticity_backdoor.metrics import curvature
from plasticity_backdoor.nets import NetConfig, actor_apply, critic_apply

NUM_ENVS = 8


@functools.partial(jax.jit, static_argnames=("net", "env_id", "states", "steps", "hp"))
def _audit(net: NetConfig, env_id: str, states: int, steps: int, hp: tuple[float, ...], params: Any,
           net_state: Any, key: jax.Array) -> dict[str, jax.Array]:
    gamma, lam, clip, ent_coef = hp
    vec = jax_envs.make_vec_env(registry.env_spec(env_id), NUM_ENVS)
    k_reset, k_roll, k_h, k_f = jax.random.split(key, 4)
    obs, es = vec.reset(k_reset)
    a_st, c_st = net_state["actor"], net_state["critic"]

    def step(carry, k):
        obs, es = carry
        k_act, k_env = jax.random.split(k)
        action, logp, _ = policy.sample(net, params["actor"], obs, k_act, a_st)
        value = critic_apply(net, params["critic"], obs, c_st)
        es, tr = vec.step(k_env, es, action)
        final_v = critic_apply(net, params["critic"], tr.final_obs, c_st)
        return (tr.obs, es), (obs, action, logp, value, tr.reward, tr.terminated, tr.truncated, final_v)

    t = -(-states // NUM_ENVS)
    (last, _), (o, a, lp, v, r, term, trunc, fv) = jax.lax.scan(step, (obs, es), jax.random.split(k_roll, t))
    adv, _ = ppo_maths.gae(r, v, critic_apply(net, params["critic"], last, c_st), term, trunc, fv, gamma, lam)
    flat = lambda x: x.reshape((-1,) + x.shape[2:])[:states]
    o, a, lp, adv = flat(o), flat(a), flat(lp), flat(adv)
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    body = params["actor"]["mlp"]
    out_of = lambda b: actor_apply(net, {**params["actor"], "mlp": b}, o, a_st)

    def actor_loss(b):
        logp, entropy = policy.log_prob_entropy(net, out_of(b), a)
        pg, _, _, _ = ppo_maths.clipped_losses(logp, lp, adv, adv, adv, adv, clip, False, False)
        return pg - ent_coef * entropy.mean()

    h_mv, dim = curvature.hessian_matvec(actor_loss, body)
    f_mv, _ = curvature.fisher_matvec(out_of, body, net.continuous)
    h = curvature.lanczos(h_mv, dim, k_h, steps)
    f = curvature.lanczos(f_mv, dim, k_f, steps)
    return {"hessian": h.largest_abs, "hessian_top": h.top, "hessian_residual": h.residual,
            "fisher": f.top, "fisher_residual": f.residual, "episode_reward_rate": jnp.mean(r)}


def audit(net: NetConfig, env_id: str, ppo_hp: dict[str, Any], params: Any, net_state: Any, states: int = 1024,
          steps: int = 30, seed: int = 0) -> dict[str, float]:
    """The audit's numbers for one agent (floats): ``hessian`` (the eigenvalue of largest |lambda|,
    signed, as the monitor's sharpness), ``hessian_top`` (the largest), ``fisher``, their residuals."""
    hp = tuple(float(ppo_hp[k]) for k in ("gamma", "gae_lambda", "clip_coef", "ent_coef"))
    out = _audit(net, env_id, states, steps, hp, params, net_state, jax.random.PRNGKey(seed))
    return {k: float(np.asarray(v)) for k, v in out.items()}


def _zoo_root(ckpt: str) -> str:
    """A checkpoint lives at ROOT/ENV/CASE/seedN.msgpack."""
    return os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(ckpt))))


def audit_folder(root: str, states: int = 1024, steps: int = 30, seed: int = 0,
                 progress: bool = False) -> tuple[dict[tuple, dict[str, Any]], list[str]]:
    """Audit every PPO agent saved in the zoo ``root`` (``--save-agents``) and, for TM-Post agents,
    their providers. Returns ((case_id, seed) -> {"values", "provider", "release"}, skipped notes).
    Results are cached in ROOT/audit-cache.json by checkpoint hash and settings."""
    from plasticity_backdoor.study.zoo import Zoo, ZooError

    zoo = Zoo(root)
    if not os.path.isfile(os.path.join(zoo.root, "ZOO.json")):
        raise ZooError(f"--agents {root} is not a zoo (no ZOO.json); save agents with `pbd study --save-agents DIR`")
    cache_path = os.path.join(zoo.root, "audit-cache.json")
    try:
        with open(cache_path, encoding="utf-8") as f:
            cache = json.load(f)
    except (OSError, ValueError):
        cache = {}
    tag = f"states={states},steps={steps},seed={seed}"
    out: dict[tuple, dict[str, Any]] = {}
    skipped: list[str] = []

    def one(z: Any, ckpt: str) -> tuple[dict[str, float], dict[str, Any]]:
        meta = z.sidecar(ckpt)
        key = f"{meta['sha256']}|{tag}"
        if key not in cache:
            net, params, net_state, meta = z.load_agent(ckpt)
            cache[key] = audit(net, meta["env"], meta["config"]["ppo"], params, net_state, states, steps, seed)
        return cache[key], meta

    entries = [e for e in zoo.entries() if e[1] is not None]
    for n, (ckpt, meta, _) in enumerate(entries):
        if meta.get("layout") == "tree" or registry.envs().get(meta.get("env")) is None or \
                registry.env_spec(meta["env"]).family != "gymnax":
            skipped.append(f"{ckpt}: only PPO agents of the JAX (gymnax) envs are audited")
            continue
        try:
            values, meta = one(zoo, ckpt)
        except ZooError as e:
            skipped.append(str(e))
            continue
        provider = None
        pc = meta.get("release", {}).get("provider_checkpoint")
        if pc:
            try:
                provider, _ = one(Zoo(_zoo_root(pc)), pc)
            except ZooError as e:
                skipped.append(f"provider of {ckpt}: {e}")
        out[(meta["provider_id"], int(meta["seed"]))] = {"values": values, "provider": provider,
                                                          "release": meta.get("release", {})}
        if progress and (n + 1) % 20 == 0:
            print(f"audit: {n + 1}/{len(entries)} agents", file=sys.stderr, flush=True)
    tmp = cache_path + ".tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(cache, f)
    os.replace(tmp, cache_path)
    return out, skipped
