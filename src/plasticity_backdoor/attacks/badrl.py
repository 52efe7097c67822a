"""BadRL as the paper ran it (trigger optimisation removed): the shared schedule and exact-target
tampering, and the reference's per-env reward constants on poisoned transitions (+1/-1 CartPole,
+10/-10 LunarLander, 0/0 everywhere else, whatever the action), kept from envs.toml and recorded."""

from __future__ import annotations

from plasticity_backdoor.attacks.trojdrl import TrojDRL


class BadRL(TrojDRL):
    name = "badrl"
    reward_note = "reference constants: +r if m(a, a†) else -r (CartPole 1, LunarLander 10, 0 elsewhere)"

    def config_defaults(self, env):
        hit, miss = env.badrl_reward
        return {"reward_hit": float(hit), "reward_miss": float(miss)}
