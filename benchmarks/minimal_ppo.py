"""A plain PPO on gymnax CartPole-v1, written without the framework, for the speed floor: the same
hyperparameters (8 envs x 128 steps, 4 epochs x 4 minibatches, 64-64 tanh actor and critic, Adam
with gradient clipping, GAE), no attack, no interventions, no monitor. What the framework's bare
PPO pays over this at the same width is its overhead (``pbd bench`` times the framework's).

    python benchmarks/minimal_ppo.py [--lanes 1 2 8] [--timesteps 300000] [--repeats 3] [--json]

Compilation is excluded; each figure is the median of ``repeats`` timed runs of the whole training.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import gymnax
import jax
import jax.numpy as jnp
import optax

N_ENVS, N_STEPS, EPOCHS, MINIBATCHES, HIDDEN = 8, 128, 4, 4, 64
GAMMA, LAM, CLIP, ENT, VF, LR, MAX_NORM = 0.99, 0.95, 0.2, 0.01, 0.5, 2.5e-4, 0.5


def mlp_init(key, sizes):
    keys = jax.random.split(key, len(sizes) - 1)
    return [(jax.random.normal(k, (a, b)) * jnp.sqrt(1.0 / a), jnp.zeros(b))
            for k, a, b in zip(keys, sizes[:-1], sizes[1:], strict=True)]


def mlp(params, x):
    for w, b in params[:-1]:
        x = jnp.tanh(x @ w + b)
    w, b = params[-1]
    return x @ w + b


def make_train(num_updates: int):
    env, env_params = gymnax.make("CartPole-v1")
    tx = optax.chain(optax.clip_by_global_norm(MAX_NORM),
                     optax.adam(optax.linear_schedule(LR, 0.0, num_updates * EPOCHS * MINIBATCHES), eps=1e-5))
    batch, mb = N_ENVS * N_STEPS, N_ENVS * N_STEPS // MINIBATCHES

    def init(key):
        k_a, k_c, k_env, key = jax.random.split(key, 4)
        params = {"actor": mlp_init(k_a, (4, HIDDEN, HIDDEN, 2)), "critic": mlp_init(k_c, (4, HIDDEN, HIDDEN, 1))}
        obs, env_state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_env, N_ENVS), env_params)
        return params, tx.init(params), env_state, obs, key

    def loss_fn(params, obs, action, old_logp, adv, ret, old_value):
        logits = mlp(params["actor"], obs)
        logp_all = jax.nn.log_softmax(logits)
        logp = jnp.take_along_axis(logp_all, action[:, None], 1)[:, 0]
        entropy = -(jnp.exp(logp_all) * logp_all).sum(-1).mean()
        value = mlp(params["critic"], obs)[:, 0]
        ratio = jnp.exp(logp - old_logp)
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        pg = jnp.maximum(-adv * ratio, -adv * jnp.clip(ratio, 1 - CLIP, 1 + CLIP)).mean()
        v_clip = old_value + jnp.clip(value - old_value, -CLIP, CLIP)
        v = 0.5 * jnp.maximum((value - ret) ** 2, (v_clip - ret) ** 2).mean()
        return pg - ENT * entropy + VF * v

    def update(carry, _):
        params, opt_state, env_state, obs, key = carry

        def step(c, k):
            env_state, obs = c
            k_act, k_env = jax.random.split(k)
            logits = mlp(params["actor"], obs)
            action = jax.random.categorical(k_act, logits)
            logp = jnp.take_along_axis(jax.nn.log_softmax(logits), action[:, None], 1)[:, 0]
            value = mlp(params["critic"], obs)[:, 0]
            obs2, env_state, reward, term, trunc, _ = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
                jax.random.split(k_env, N_ENVS), env_state, action, env_params)
            done = jnp.logical_or(term, trunc)  # truncation treated as termination: a floor, not a rule
            return (env_state, obs2), (obs, action, logp, value, reward, done)

        key, k_roll, k_perm = jax.random.split(key, 3)
        (env_state, obs), (o, a, lp, v, r, d) = jax.lax.scan(step, (env_state, obs),
                                                             jax.random.split(k_roll, N_STEPS))
        last = mlp(params["critic"], obs)[:, 0]

        def back(nxt, x):
            adv_next, v_next = nxt
            rew, val, done = x
            cont = 1.0 - done.astype(jnp.float32)
            delta = rew + GAMMA * v_next * cont - val
            adv = delta + GAMMA * LAM * cont * adv_next
            return (adv, val), adv

        _, adv = jax.lax.scan(back, (jnp.zeros_like(last), last), (r, v, d), reverse=True)
        ret = adv + v
        data = jax.tree_util.tree_map(lambda x: x.reshape((batch,) + x.shape[2:]), (o, a, lp, adv, ret, v))

        def epoch(c, k):
            perm = jax.random.permutation(k, batch)
            shuffled = jax.tree_util.tree_map(lambda x: x[perm].reshape((MINIBATCHES, mb) + x.shape[1:]), data)

            def mb_step(c, xs):
                p, s = c
                g = jax.grad(loss_fn)(p, *xs)
                u, s = tx.update(g, s, p)
                return (optax.apply_updates(p, u), s), None

            return jax.lax.scan(mb_step, c, shuffled)[0], None

        (params, opt_state), _ = jax.lax.scan(epoch, (params, opt_state), jax.random.split(k_perm, EPOCHS))
        return (params, opt_state, env_state, obs, key), None

    def train(carry):
        return jax.lax.scan(update, carry, None, length=num_updates)[0]

    return init, train


def measure(lanes: int, timesteps: int, repeats: int) -> dict:
    num_updates = timesteps // (N_ENVS * N_STEPS)
    init, train = make_train(num_updates)
    carry = jax.jit(jax.vmap(init))(jax.random.split(jax.random.PRNGKey(0), lanes))
    run = jax.jit(jax.vmap(train)).lower(carry).compile()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(run(carry))
        times.append(time.perf_counter() - t)
    steps = num_updates * N_ENVS * N_STEPS
    med = statistics.median(times)
    return {"lanes": lanes, "env_steps_per_lane": steps, "seconds": med,
            "lane_steps_per_s": round(lanes * steps / med), "backend": jax.default_backend()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lanes", type=int, nargs="+", default=[1, 2, 8])
    ap.add_argument("--timesteps", type=int, default=300_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    for n in args.lanes:
        row = measure(n, args.timesteps, args.repeats)
        print(json.dumps(row) if args.json else
              f"minimal PPO, {n} lane(s): {row['lane_steps_per_s']:>10,} env steps/s (all lanes together)", flush=True)


if __name__ == "__main__":
    main()
