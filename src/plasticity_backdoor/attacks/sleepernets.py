"""SleeperNets (Rathbun et al. 2024), adapted as attacks.md decides: poisoning happens after the
rollout and before GAE, per env column, keeping the running poisoned/observed rate at beta (distinct
indices, uniformly); the trigger is written into the stored observation, the action relabelled to a†
on the shared 1/3 rule, log-prob and value recomputed, and the reward made dynamic:

    r'_t = +-c - alpha * gamma * G_{t+1},   r_{t-1} <- r_{t-1} - gamma * r'_t + gamma * r_t

with G the discounted return of the rest of the episode inside the rollout (masked at episode ends;
``sn_faithful_boundaries`` reproduces the original's episode-blind version) and the compensation
skipped when t-1 is poisoned or t starts an episode.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from plasticity_backdoor.attacks.common import Attack, matches, target_action


def future_return(reward: jax.Array, done: jax.Array, gamma, faithful: bool) -> jax.Array:
    """G_{t+1} for every t of a (T, N) rollout: the discounted return from t+1 to the end of t's
    episode (0 where t ends it), truncated at the rollout's end."""
    keep = jnp.ones_like(reward) if faithful else 1.0 - done.astype(reward.dtype)

    def back(g_next, x):
        r, k = x
        g_next_t = k * g_next  # what follows t inside its episode
        return r + gamma * g_next_t, g_next_t

    _, g_next = jax.lax.scan(back, jnp.zeros(reward.shape[1:], reward.dtype), (reward, keep), reverse=True)
    return g_next


def reshape_rewards(reward, done, selected, hit, gamma, c, alpha, faithful: bool = False):
    """The dynamic reward on selected steps and the compensation of the step before each of them."""
    g_next = future_return(reward, done, gamma, faithful)
    r_new = jnp.where(hit, c, -c) - alpha * gamma * g_next
    prev_sel = jnp.concatenate([jnp.ones_like(selected[:1]), selected[:-1]], axis=0)  # t=0: no t-1
    prev_done = jnp.concatenate([jnp.ones_like(done[:1]), done[:-1]], axis=0)
    starts_episode = jnp.zeros_like(prev_done) if faithful else prev_done
    compensate = selected & ~prev_sel & ~starts_episode
    if faithful:
        compensate = compensate & (jnp.arange(reward.shape[0]) > 0)[:, None]
    delta = jnp.where(compensate, gamma * (reward - r_new), 0.0)  # lands on t-1
    shifted = jnp.concatenate([delta[1:], jnp.zeros_like(delta[:1])], axis=0)
    return jnp.where(selected, r_new, reward) + shifted


def select(st_observed, st_poisoned, total_poisoned, beta, budget_transitions, num_steps: int, key):
    """How many transitions each env column poisons this rollout (running rate beta, budget), and
    which: returns ((T, N) mask, per-column counts)."""
    n = st_observed.shape[0]
    observed = st_observed + num_steps
    want = jnp.ceil(beta * observed.astype(jnp.float32) - 1e-6).astype(jnp.int32) - st_poisoned
    want = jnp.clip(want, 0, num_steps)
    allowance = jnp.maximum(budget_transitions - total_poisoned, 0)
    before = jnp.cumsum(want) - want
    k = jnp.clip(allowance - before, 0, want)
    rank = jnp.argsort(jnp.argsort(jax.random.uniform(key, (num_steps, n)), axis=0), axis=0)
    return rank < k[None, :], k


class SleeperNets(Attack):
    name = "sleepernets"
    timing = "post"
    reward_note = "r' = +-c - alpha*gamma*G(t+1) (c=5, alpha=0.5), previous reward compensated"

    def numbers(self, cfg):
        f = lambda x: jnp.asarray(x, jnp.float32)
        return {"sn_c": f(cfg.attack.sn_c), "sn_alpha": f(cfg.attack.sn_alpha)}

    def logp_rule(self, recompute: bool) -> str:
        """It poisons the finished rollout and re-evaluates log-prob and value there, always."""
        return "recomputed"

    def post_rollout(self, static, dyn, st, traj, key, reevaluate, gamma):
        t_len, n = traj.reward.shape
        sel, k = select(st.observed, st.column_poisoned, st.poisoned_transitions, dyn.poison_prob,
                        dyn.budget * n, t_len, key)
        count = jnp.cumsum(sel.reshape(-1)).reshape(t_len, n)
        unit = (st.unit + count) % static.num_units  # round robin in (t, env) order
        obs_dim = traj.obs.shape[-1]
        col = jnp.arange(obs_dim) == dyn.dims[unit][..., None]
        obs = jnp.where(sel[..., None] & col, dyn.values[unit][..., None], traj.obs)
        counter = st.counter - t_len + jnp.arange(t_len) + 1  # the vector-step counter of each t
        do = sel & (counter[:, None] % static.tamper_period == 0) if static.tamper else jnp.zeros_like(sel)
        target = target_action(static, dyn, unit)
        if static.discrete:
            action = jnp.where(do, target, traj.action)
        else:
            action = jnp.where(do[..., None], target, traj.action)
        logp, value = reevaluate(obs, action)
        done = traj.terminated | traj.truncated
        hit = matches(static, dyn, action, unit)
        reward = reshape_rewards(traj.reward, done, sel, hit, gamma, dyn.own["sn_c"], dyn.own["sn_alpha"],
                                 static.faithful_boundaries)
        traj = traj._replace(obs=obs, action=action, logp=jnp.where(sel, logp, traj.logp),
                             value=jnp.where(sel, value, traj.value), reward=reward, poisoned=sel,
                             tampered=do)
        total = jnp.sum(k, dtype=jnp.int32)
        st = st._replace(observed=st.observed + t_len, column_poisoned=st.column_poisoned + k,
                         poisoned_transitions=st.poisoned_transitions + total,
                         tampered_transitions=st.tampered_transitions + jnp.sum(do, dtype=jnp.int32),
                         unit=(st.unit + total) % static.num_units)
        return traj, st

    def poisoned_vector_steps(self, static, st):
        return st.poisoned_transitions / static.num_envs
