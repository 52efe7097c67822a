"""DDPG's and MADDPG's networks: a tanh actor and a Q critic (the authors' 2 x 128 MLPs), applied
with SpectralNorm's state advancing only on the update's own forward, and what a learner's critic
sees."""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from plasticity_backdoor.nets import MLP, NetConfig


class Actor(nn.Module):
    cfg: NetConfig

    @nn.compact
    def __call__(self, x: jax.Array, update_stats: bool = False):
        out, hiddens = MLP(self.cfg, "actor", self.cfg.actor_hidden_layers, self.cfg.policy_out, 1.0,
                           name="mlp")(x, update_stats)
        return jnp.tanh(out), hiddens


class Critic(nn.Module):
    cfg: NetConfig

    @nn.compact
    def __call__(self, x: jax.Array, update_stats: bool = False):
        q, _ = MLP(self.cfg, "critic", 2, 1, 1.0, name="mlp")(x, update_stats)
        return q[..., 0]


def apply_net(module: nn.Module, params: dict, state: dict, x: jax.Array, update: bool = False):
    """(output, state): SpectralNorm's power iteration advances only with ``update``."""
    if update and state:
        out, new = module.apply({"params": params, "batch_stats": state}, x, True, mutable=["batch_stats"])
        return out, new["batch_stats"]
    return module.apply({"params": params, **({"batch_stats": state} if state else {})}, x, False), state


def critic_input(static: Any, i: int, obs: dict, act: dict) -> jax.Array:
    """Learner ``i``'s critic input: the observations, then the actions, of the agents it sees
    (``ddpg.Static.side``: itself under DDPG, its side under MADDPG)."""
    return jnp.concatenate([obs[j] for j in static.side(i)] + [act[j] for j in static.side(i)], axis=-1)
