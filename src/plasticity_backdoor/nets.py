"""Actor and critic MLPs (flax.linen), initialised as the released code: orthogonal sqrt(2) hidden
layers, 0.01 policy head, 1.0 value head, zero biases, state-independent log-std at 0.

Actor: 3 linear layers (discrete) / 4 (continuous); critic: 3. Network flags that later
interventions add (LayerNorm, SpectralNorm, placement, init) are static fields of ``NetConfig``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import flax.linen as nn
import jax
import jax.numpy as jnp


@dataclass(frozen=True)
class NetConfig:
    obs_dim: int
    policy_out: int
    continuous: bool
    hidden: int = 64

    @property
    def actor_hidden_layers(self) -> int:
        return 3 if self.continuous else 2


def _dense(features: int, scale: float) -> nn.Dense:
    return nn.Dense(features, kernel_init=nn.initializers.orthogonal(scale),
                    bias_init=nn.initializers.zeros)


class Actor(nn.Module):
    cfg: NetConfig

    @nn.compact
    def __call__(self, x: jax.Array) -> tuple[jax.Array, jax.Array | None]:
        for _ in range(self.cfg.actor_hidden_layers):
            x = jnp.tanh(_dense(self.cfg.hidden, math.sqrt(2.0))(x))
        out = _dense(self.cfg.policy_out, 0.01)(x)
        if self.cfg.continuous:
            log_std = self.param("log_std", nn.initializers.zeros, (self.cfg.policy_out,))
            return out, log_std
        return out, None


class Critic(nn.Module):
    cfg: NetConfig

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for _ in range(2):
            x = jnp.tanh(_dense(self.cfg.hidden, math.sqrt(2.0))(x))
        return _dense(1, 1.0)(x)[..., 0]


def init_params(cfg: NetConfig, key: jax.Array) -> dict:
    """Params as a plain pytree: {"actor": ..., "critic": ...}."""
    ka, kc = jax.random.split(key)
    dummy = jnp.zeros((1, cfg.obs_dim), jnp.float32)
    return {
        "actor": Actor(cfg).init(ka, dummy)["params"],
        "critic": Critic(cfg).init(kc, dummy)["params"],
    }


def actor_apply(cfg: NetConfig, actor_params: dict, obs: jax.Array):
    return Actor(cfg).apply({"params": actor_params}, obs)


def critic_apply(cfg: NetConfig, critic_params: dict, obs: jax.Array) -> jax.Array:
    return Critic(cfg).apply({"params": critic_params}, obs)
