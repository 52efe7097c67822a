"""Actor and critic MLPs (flax.linen), initialised as the released code: orthogonal sqrt(2) hidden
layers, a 0.01 discrete logits head but a sqrt(2) continuous mean head (the released code passes
std=0.01 only to the logits layer), 1.0 value head, zero biases, state-independent log-std at 0.

Actor: 3 linear layers (discrete) / 4 (continuous); critic: 3. The network flags of the
interventions are static fields of ``NetConfig``: LayerNorm (pre-activation Linear -> LN -> tanh, or
the reference's post-activation), SpectralNorm on the first linear layer, and Weight Clipping's
uniform U(-b, b) initialisation. Layers are named ``hidden_i`` / ``head`` so hooks can find them.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp


@dataclass(frozen=True)
class NetConfig:
    obs_dim: int
    policy_out: int
    continuous: bool
    hidden: int = 64
    layer_norm: tuple[str, ...] = ()  # nets with LayerNorm: "actor", "critic"
    ln_position: str = "pre"  # pre: Linear -> LN -> tanh (paper); post: Linear -> tanh -> LN (reference)
    ln_eps: float = 1e-5
    spectral_norm: tuple[str, ...] = ()  # nets whose first linear layer is spectrally normalised
    sn_iters: int = 3
    init: str = "orthogonal"  # or "uniform": U(-b, b) for every linear layer (Weight Clipping)
    init_bound: float = 0.2
    activation: str = "tanh"  # hidden activation: tanh (PPO), relu (DDPG/MADDPG)
    actor_layers: int = 0  # hidden layers of the actor; 0: PPO's (2 discrete, 3 continuous)
    base_init: str = "orthogonal"  # without Weight Clipping: orthogonal (PPO) or xavier_normal (DDPG)

    @property
    def actor_hidden_layers(self) -> int:
        return self.actor_layers or (3 if self.continuous else 2)


def symmetric_uniform(bound: float):
    """U(-b, b); ``nn.initializers.uniform`` samples U[0, scale), which is not what WC needs."""

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


def _kernel_init(cfg: NetConfig, scale: float):
    if cfg.init == "uniform":
        return symmetric_uniform(cfg.init_bound)
    if cfg.base_init == "xavier_normal":  # torch's xavier_normal_(gain=1): N(0, 2 / (fan_in + fan_out))
        return nn.initializers.xavier_normal()
    return nn.initializers.orthogonal(scale)


_ACTIVATIONS = {"tanh": jnp.tanh, "relu": jax.nn.relu}


class MLP(nn.Module):
    """Hidden layers (tanh or ReLU) then a linear head; returns (head output, post-activation hiddens)."""

    cfg: NetConfig
    which: str
    layers: int
    out: int
    head_scale: float

    @nn.compact
    def __call__(self, x: jax.Array, update_stats: bool = False):
        cfg = self.cfg
        ln = self.which in cfg.layer_norm
        sn = self.which in cfg.spectral_norm
        hiddens = []
        act = _ACTIVATIONS[cfg.activation]
        for i in range(self.layers):
            dense = nn.Dense(cfg.hidden, kernel_init=_kernel_init(cfg, math.sqrt(2.0)),
                             bias_init=nn.initializers.zeros, name=f"hidden_{i}")
            if sn and i == 0:
                x = nn.SpectralNorm(dense, n_steps=cfg.sn_iters, name="sn_0")(x, update_stats=update_stats)
            else:
                x = dense(x)
            if ln and cfg.ln_position == "pre":
                x = nn.LayerNorm(epsilon=cfg.ln_eps, name=f"ln_{i}")(x)
            x = act(x)
            if ln and cfg.ln_position == "post":
                x = nn.LayerNorm(epsilon=cfg.ln_eps, name=f"ln_{i}")(x)
            hiddens.append(x)
        head = nn.Dense(self.out, kernel_init=_kernel_init(cfg, self.head_scale),
                        bias_init=nn.initializers.zeros, name="head")(x)
        return head, tuple(hiddens)


def policy_head_scale(cfg: NetConfig) -> float:
    """Orthogonal gain of the policy head: 0.01 for logits (a near-uniform first policy), sqrt(2) for
    a continuous mean, as the released code's ``layer_init`` default."""
    return math.sqrt(2.0) if cfg.continuous else 0.01


class Actor(nn.Module):
    cfg: NetConfig

    @nn.compact
    def __call__(self, x: jax.Array, update_stats: bool = False):
        out, hiddens = MLP(self.cfg, "actor", self.cfg.actor_hidden_layers, self.cfg.policy_out,
                            policy_head_scale(self.cfg), name="mlp")(x, update_stats)
        log_std = None
        if self.cfg.continuous:
            log_std = self.param("log_std", nn.initializers.zeros, (self.cfg.policy_out,))
        return out, log_std, hiddens


class Critic(nn.Module):
    cfg: NetConfig

    @nn.compact
    def __call__(self, x: jax.Array, update_stats: bool = False):
        v, _ = MLP(self.cfg, "critic", 2, 1, 1.0, name="mlp")(x, update_stats)
        return v[..., 0]


def init_variables(cfg: NetConfig, key: jax.Array) -> tuple[dict, dict]:
    """(params, net_state): params {"actor", "critic"}; net_state holds SpectralNorm's power-iteration
    vectors ({} per net without SN)."""
    ka, kc = jax.random.split(key)
    dummy = jnp.zeros((1, cfg.obs_dim), jnp.float32)
    va = Actor(cfg).init(ka, dummy)
    vc = Critic(cfg).init(kc, dummy)
    params = {"actor": va["params"], "critic": vc["params"]}
    state = {"actor": va.get("batch_stats", {}), "critic": vc.get("batch_stats", {})}
    return params, state


def init_variables_switched(cfg: NetConfig, key: jax.Array, uniform: jax.Array) -> tuple[dict, dict]:
    """``init_variables`` of ``cfg``'s base scheme, or of Weight Clipping's U(-b, b) where the traced
    flag ``uniform`` is set: both come from ``key`` (flax derives each parameter's key from its
    path, not from the scheme), so either equals the draw of a network built with that scheme."""
    params, state = init_variables(dataclasses.replace(cfg, init="orthogonal"), key)
    wc, _ = init_variables(dataclasses.replace(cfg, init="uniform"), key)
    params = jax.tree_util.tree_map(lambda u, b: jnp.where(uniform > 0, u, b), wc, params)
    return params, state


def init_params(cfg: NetConfig, key: jax.Array) -> dict:
    return init_variables(cfg, key)[0]


def _vars(p: dict, s: dict) -> dict:
    return {"params": p, "batch_stats": s} if s else {"params": p}


def actor_forward(cfg: NetConfig, actor_params: dict, obs: jax.Array, actor_state: dict | None = None,
                  update_stats: bool = False):
    """(head output, log_std, hiddens, state). With ``update_stats`` the SN power iteration advances
    and the returned state is the new one; otherwise the state comes back unchanged."""
    m = Actor(cfg)
    if update_stats and actor_state:
        (out, log_std, hid), new = m.apply(_vars(actor_params, actor_state), obs, True,
                                           mutable=["batch_stats"])
        return out, log_std, hid, new["batch_stats"]
    out, log_std, hid = m.apply(_vars(actor_params, actor_state or {}), obs, False)
    return out, log_std, hid, actor_state or {}


def actor_apply(cfg: NetConfig, actor_params: dict, obs: jax.Array, actor_state: dict | None = None):
    """(head output, log_std) without touching SN state (rollouts, evaluation, HVPs, SAM's 2nd pass)."""
    out, log_std, _, _ = actor_forward(cfg, actor_params, obs, actor_state)
    return out, log_std


def critic_forward(cfg: NetConfig, critic_params: dict, obs: jax.Array, critic_state: dict | None = None,
                   update_stats: bool = False):
    """(value, state), advancing the SN power iteration only with ``update_stats``."""
    m = Critic(cfg)
    if update_stats and critic_state:
        v, new = m.apply(_vars(critic_params, critic_state), obs, True, mutable=["batch_stats"])
        return v, new["batch_stats"]
    return m.apply(_vars(critic_params, critic_state or {}), obs, False), critic_state or {}


def critic_apply(cfg: NetConfig, critic_params: dict, obs: jax.Array, critic_state: dict | None = None):
    return critic_forward(cfg, critic_params, obs, critic_state)[0]


# what a checkpoint must match to be loaded into a network: the shape-defining fields
ARCH_FIELDS = ("obs_dim", "policy_out", "continuous", "hidden", "layer_norm", "ln_position", "spectral_norm")


def arch(net: NetConfig) -> dict[str, Any]:
    """The architecture a checkpoint sidecar records (``ARCH_FIELDS``)."""
    d = dataclasses.asdict(net)
    return {k: list(d[k]) if isinstance(d[k], tuple) else d[k] for k in ARCH_FIELDS}


def arch_mismatch(provider: NetConfig, adversary: NetConfig) -> str | None:
    """Why the adversary's network can't load the provider's weights, or None. LayerNorm and
    SpectralNorm are part of the architecture: they can be neither removed nor added after release."""
    a, b = arch(provider), arch(adversary)
    diffs = [k for k in ARCH_FIELDS if a[k] != b[k]]
    if not diffs:
        return None
    parts = []
    for k in diffs:
        parts.append(f"{k}: provider {a[k]}, adversary {b[k]}")
    return ("the provider's network and the adversary's differ (" + "; ".join(parts) + "); LayerNorm and "
            "SpectralNorm are built into the network, so TM-Post can neither remove nor add them: give "
            "--provider-intervention and --intervention the same layer_norm/spectral_norm")
