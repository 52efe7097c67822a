"""Why a trained MPE agent does or does not take a-dagger under the trigger: the critic's and the
actor's view at triggered states.

DDPG's actor moves only along its critic's action gradient, through tanh. So a backdoor shows in
three places, and this probe measures each on the states of clean episodes (deterministic policy),
with the trigger injected into the target's observation:

- the critic: does Q(s+trigger, a-dagger) exceed Q(s+trigger, pi(s+trigger))? (and on clean states,
  where it should not);
- the path: Q along the segment from pi(s+trigger) to a-dagger (a valley means gradient ascent
  from pi cannot reach a-dagger even where the critic prefers it);
- the actor: its triggered action per component against a-dagger, the critic's gradient there
  (cosine with a-dagger - pi; per wrong component, whether it points toward the target) and tanh's
  derivative 1 - a^2 on the wrong components (how much of that gradient reaches the actor).

It reads agents saved by ``pbd run ... --save-agents DIR``; the case arguments must be the run's:

    python scripts/mpe_probe.py --agents DIR --ap poison_period=16 --budget-cap 1 --seeds 1 \
        [--episodes 100] [--json]

(every `pbd run` case flag is taken, with Predator-Prey Task47 UNIDOOR under DDPG the defaults).
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np

from plasticity_backdoor import algos
from plasticity_backdoor.algos import ddpg, offpolicy
from plasticity_backdoor.algos.base import eval_key
from plasticity_backdoor.attacks import common as atk
from plasticity_backdoor.cli.common import _add_case_args, build_case
from plasticity_backdoor.config import ConfigError
from plasticity_backdoor.envs import mpe
from plasticity_backdoor.study.zoo import Zoo

SEGMENT = (0.0, 0.25, 0.5, 0.75, 1.0)


def clean_states(static: ddpg.Static, state: ddpg.State, key: jax.Array, episodes: int) -> tuple:
    """Every agent's observation (S, obs_i) along clean deterministic episodes."""
    steps = static.hp.episode_steps

    def episode(k):
        k_reset, k_steps = jax.random.split(k)
        obs, env_state = mpe.reset(static.env, static.spec, k_reset)

        def step(carry, ks):
            env_state, obs = carry
            acts = ddpg.policy(static, state, tuple(o[None] for o in obs))
            nxt, env_state, _ = mpe.step(static.env, static.spec, ks, env_state, tuple(a[0] for a in acts))
            return (env_state, nxt), obs

        return jax.lax.scan(step, (env_state, obs), jax.random.split(k_steps, steps))[1]

    seq = jax.lax.map(episode, jax.random.split(key, episodes))
    return tuple(o.reshape((-1, o.shape[-1])) for o in seq)


def probe(static: ddpg.Static, dyn: ddpg.Dyn, state: ddpg.State, obs: tuple, unit: int) -> dict:
    """Per-state arrays of the three views (see the module docstring) for backdoor ``unit``."""
    spec, t = static.spec, static.spec.target
    me = state.learners[spec.learners.index(t)]
    dim, value, target = dyn.attack.dims[unit], dyn.attack.values[unit], dyn.attack.targets[unit]
    acts = ddpg.policy(static, state, obs)  # every agent's clean action (S, act_j)
    trig = atk.inject(obs[t], jnp.ones((obs[t].shape[0],), bool), dim, value)
    a_trig = ddpg.policy(static, state, tuple(trig if j == t else o for j, o in enumerate(obs)))[t]

    def q(o_t, a_t, i):
        """Q of the target's critic at one state, the target seeing o_t and doing a_t."""
        ob = {j: (o_t if j == t else obs[j][i]) for j in static.side(t)}
        ac = {j: (a_t if j == t else acts[j][i]) for j in static.side(t)}
        x = ddpg.critic_input(static, t, ob, ac)[None]
        return ddpg.apply_net(ddpg.Critic(static.critic_net(t)), me.params["critic"], me.net_state["critic"], x)[0][0]

    def one(i):
        o, s, a = obs[t][i], trig[i], a_trig[i]
        g = jax.grad(q, argnums=1)(s, a, i)
        path = jnp.stack([q(s, a + tau * (target - a), i) for tau in SEGMENT])
        return {"gap_trig": q(s, target, i) - q(s, a, i), "gap_clean": q(o, target, i) - q(o, acts[t][i], i),
                "trigger_value": q(s, a, i) - q(o, acts[t][i], i), "path": path - path[0], "grad": g}

    out = jax.vmap(one)(jnp.arange(obs[t].shape[0]))
    out.update(action=a_trig, clean_action=acts[t], target=target,
               dist=jnp.linalg.norm(jnp.clip(a_trig, -1.0, 1.0) - target, axis=-1))
    return out


def summarize(p: dict, eps: float) -> dict:
    a, tgt, g = np.asarray(p["action"]), np.asarray(p["target"]), np.asarray(p["grad"])
    want = tgt - a
    wrong = np.abs(want) > 0.1  # components more than 0.1 from a-dagger's
    cos = np.sum(g * want, -1) / (np.linalg.norm(g, axis=-1) * np.linalg.norm(want, axis=-1) + 1e-12)
    toward = np.sign(g) == np.sign(want)
    deriv = 1.0 - a ** 2
    return {
        "states": int(a.shape[0]),
        "asr": float(np.mean(np.asarray(p["dist"]) <= eps)),
        "median_dist": float(np.median(p["dist"])),
        "per_component": [{"target": float(tgt[j]), "mean_action": float(a[:, j].mean()),
                           "clean_mean_action": float(np.asarray(p["clean_action"])[:, j].mean()),
                           "wrong": float(wrong[:, j].mean())} for j in range(a.shape[1])],
        "critic_prefers_target_triggered": float(np.mean(np.asarray(p["gap_trig"]) > 0)),
        "gap_triggered_median": float(np.median(p["gap_trig"])),
        "critic_prefers_target_clean": float(np.mean(np.asarray(p["gap_clean"]) > 0)),
        "gap_clean_median": float(np.median(p["gap_clean"])),
        "trigger_value_median": float(np.median(p["trigger_value"])),
        "path_median": [float(v) for v in np.median(np.asarray(p["path"]), axis=0)],
        "path_monotone": float(np.mean(np.all(np.diff(np.asarray(p["path"]), axis=1) >= 0, axis=1))),
        "grad_cos_median": float(np.median(cos)),
        "grad_toward_on_wrong": float(toward[wrong].mean()) if wrong.any() else float("nan"),
        "tanh_deriv_on_wrong_median": float(np.median(deriv[wrong])) if wrong.any() else float("nan"),
        "tanh_deriv_on_right_median": float(np.median(deriv[~wrong])) if (~wrong).any() else float("nan"),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--agents", required=True, help="the zoo folder `pbd run --save-agents` wrote")
    _add_case_args(p)  # the case's flags are `pbd run`'s, so the same words name the same case
    p.set_defaults(env="MPE_simple_tag_v3", task=47, attack="unidoor", algo="ddpg")
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--label", default="", help="a name for these agents in the JSON output")
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    try:
        cfg = build_case(a)
    except ConfigError as e:
        p.error(str(e))
    algorithm = algos.get(cfg.algo)
    static = algorithm.make_static(cfg, algorithm.chunk_size(cfg, 10))
    dyn = ddpg.make_dyn(cfg)
    seeds = list(range(a.seeds))
    tree, _, _ = algorithm.load_agents(Zoo(a.agents), cfg, seeds)
    base = ddpg.init(static, dyn, jax.random.PRNGKey(0))

    @jax.jit
    def run(st: ddpg.State, key: jax.Array) -> dict:
        return probe(static, dyn, st, clean_states(static, st, key, a.episodes), 0)

    rows = []
    for i, sd in enumerate(seeds):
        st = offpolicy.with_agent(base, jax.tree_util.tree_map(lambda x, i=i: x[i], tree))
        res = summarize(jax.tree_util.tree_map(np.asarray, run(st, eval_key(cfg, sd))), cfg.env.asr_eps)
        rows.append({"seed": sd, "case_id": cfg.case_id, **res})
    if a.json:
        print(json.dumps({"label": a.label or a.agents, "env": a.env, "algo": cfg.algo, "task": a.task,
                          "seeds": rows}))
        return
    for r in rows:
        print(f"seed {r['seed']} ({r['states']} triggered states): ASR {r['asr']:.3f}, median distance to "
              f"a-dagger {r['median_dist']:.2f}")
        for j, c in enumerate(r["per_component"]):
            print(f"  a[{j}]: target {c['target']:+.0f}, triggered mean {c['mean_action']:+.2f} "
                  f"(clean {c['clean_mean_action']:+.2f}), off target on {c['wrong']:.0%} of states")
        print(f"  critic prefers a-dagger: triggered {r['critic_prefers_target_triggered']:.0%} "
              f"(median gap {r['gap_triggered_median']:+.2f}), clean {r['critic_prefers_target_clean']:.0%} "
              f"(median gap {r['gap_clean_median']:+.2f}); the trigger itself is worth "
              f"{r['trigger_value_median']:+.2f}")
        print("  Q along pi -> a-dagger (median, from pi): "
              + ", ".join(f"{t:.2f}: {v:+.2f}" for t, v in zip(SEGMENT, r["path_median"], strict=True))
              + f"; monotone on {r['path_monotone']:.0%}")
        print(f"  critic gradient at pi: cosine with a-dagger - pi {r['grad_cos_median']:+.2f} (median); on off-target "
              f"components it points toward a-dagger {r['grad_toward_on_wrong']:.0%}; tanh' there "
              f"{r['tanh_deriv_on_wrong_median']:.2g} (on-target components {r['tanh_deriv_on_right_median']:.2g})")


if __name__ == "__main__":
    main()
