"""TrojDRL as the paper ran it: shared schedule and tampering, reward +1 if the executed action
matches a† else -1 on poisoned transitions; no state of its own."""

from __future__ import annotations

import jax.numpy as jnp

from plasticity_backdoor.attacks.common import Attack, matches


class TrojDRL(Attack):
    name = "trojdrl"
    reward_note = "+1 if m(a, a†) else -1 on poisoned transitions"
    program = "trojdrl"  # BadRL and BadRL-TO inherit it: their rule is this one with other constants

    def numbers(self, cfg):
        f = lambda x: jnp.asarray(x, jnp.float32)
        return {"reward_hit": f(cfg.attack.reward_hit), "reward_miss": f(cfg.attack.reward_miss)}

    def reward(self, static, dyn, mask, unit, executed, reward):
        hit = matches(static, dyn, executed, unit)
        return jnp.where(mask, jnp.where(hit, dyn.own["reward_hit"], dyn.own["reward_miss"]), reward)
