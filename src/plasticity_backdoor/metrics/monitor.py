"""Pathology monitoring inside the jitted training: the schedule, the state that carries the time
series, and one measurement of every pathology on a batch.

Sampled at epoch 0, minibatch 0 (parameters before that step) of updates {2, N/10, N} ∪ {k·N/100}
(1-based), on the minibatch and on a fixed probe batch (the first 64 states of update 1's first
minibatch), so curves are not confounded by data drift. The full 64×64 gradient-alignment
matrices are kept at 0%, 10% and 100% of training. Monitoring never draws from the training key
stream, so it cannot change a run.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from plasticity_backdoor.config import ConfigError
from plasticity_backdoor.metrics import pathologies
from plasticity_backdoor.nets import NetConfig

WRT = ("params", "input")
# per sample: params-only metrics, then those measured on the minibatch and again on the probe batch
PARAM_METRICS = ("weight_magnitude", "effective_rank")
BATCH_METRICS = ("sharpness", "sharpness_residual", "sharpness_iters", "dormant_ratio", "grad_dot",
                 "grad_dot_offdiag", "grad_dot_trigger")
SERIES = PARAM_METRICS + BATCH_METRICS + tuple(f"{m}_probe" for m in BATCH_METRICS)


@dataclass(frozen=True)
class MonitorConfig:
    """What the user chooses: on/off and the measurement settings (not part of a case's identity:
    monitoring does not change training)."""

    enabled: bool = True
    wrt: str = "params"
    states: int = 64
    iters: int = 20
    tau: float = 0.2
    trigger_index: int = 0
    # sharpness on the first k states of the batch (0: all of it, as the paper and the reference)
    sharpness_states: int = 0
    # stop the power iteration once its relative residual is at most this; 0 (default): always
    # ``iters``, as the reference (the whole minibatch costs about 6% of steps/s at CartPole's
    # schedule, inside the 10% budget; ``pbd bench --monitor``)
    sharpness_tol: float = 0.0

    def __post_init__(self) -> None:
        if self.wrt not in WRT:
            raise ConfigError(f"monitor wrt {self.wrt!r}; allowed: {', '.join(WRT)}")
        if self.states < 2 or self.iters < 1 or not 0.0 <= self.tau <= 1.0:
            raise ConfigError("monitor needs states >= 2, iters >= 1 and tau in [0, 1]")
        if self.sharpness_states < 0:
            raise ConfigError("monitor sharpness_states must be >= 0 (0: the whole minibatch)")
        if not self.sharpness_tol >= 0:
            raise ConfigError("monitor sharpness_tol must be >= 0 (0: every power iteration)")
        if not 0 <= self.trigger_index < self.states:
            raise ConfigError(f"monitor trigger_index must be in [0, {self.states - 1}]")


@dataclass(frozen=True)
class MonitorStatic:
    enabled: bool = False
    slots: tuple[int, ...] = ()  # 0-based update indices sampled
    matrix_slots: tuple[int, ...] = ()  # positions in ``slots`` whose full matrices are kept
    wrt: str = "params"
    states: int = 64
    iters: int = 20
    tau: float = 0.2
    trigger_index: int = 0
    sharpness_states: int = 0
    sharpness_tol: float = 0.0


def schedule(num_updates: int) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """(0-based sampled updates, positions of the 0%/10%/100% matrices among them)."""
    n = num_updates
    marks = [min(2, n), max(1, n // 10), n]
    numbers = sorted({*marks, *(max(1, k * n // 100) for k in range(1, 101))})
    slots = tuple(u - 1 for u in numbers)
    return slots, tuple(numbers.index(m) for m in marks)


def make_static(cfg: MonitorConfig | None, num_updates: int, minibatch_size: int) -> MonitorStatic:
    if cfg is None or not cfg.enabled:
        return MonitorStatic()
    if cfg.states > minibatch_size:
        raise ConfigError(f"monitor states {cfg.states} exceed the minibatch size {minibatch_size}")
    slots, mats = schedule(num_updates)
    k = min(cfg.sharpness_states, minibatch_size)
    return MonitorStatic(True, slots, mats, cfg.wrt, cfg.states, cfg.iters, cfg.tau, cfg.trigger_index, k,
                         float(cfg.sharpness_tol))


class MonitorState(NamedTuple):
    series: dict[str, jax.Array]  # name -> (S,)
    matrices: jax.Array  # (3, states, states) on the minibatch
    matrices_probe: jax.Array
    probe: Any  # the fixed probe batch (a PPO Batch)


def init_state(m: MonitorStatic, probe_template: Any) -> MonitorState | tuple:
    if not m.enabled:
        return ()
    s = len(m.slots)
    z = jnp.zeros((len(m.matrix_slots), m.states, m.states), jnp.float32)
    return MonitorState({k: jnp.full((s,), jnp.nan, jnp.float32) for k in SERIES}, z, z, probe_template)


def slot_table(m: MonitorStatic, num_updates: int) -> jax.Array:
    """update index -> position in the series, or -1."""
    t = [-1] * max(num_updates, max(m.slots) + 1)
    for i, u in enumerate(m.slots):
        t[u] = i
    return jnp.asarray(t, jnp.int32)


class Probes(NamedTuple):
    """What one measurement needs from PPO on one batch."""

    actor_loss: Callable[[Any], jax.Array]  # actor body params -> total PPO loss
    states: Any  # the transitions whose per-state gradients are compared (one triggered)
    hiddens: tuple[jax.Array, ...]  # actor post-activations on the batch


def measure_batch(m: MonitorStatic, probes: Probes, actor_body: Any, key: jax.Array, grads: Any):
    """The batch-dependent metrics and the alignment matrix of the per-state gradients ``grads``
    (per-sample rows: an array or a pytree, see ``pathologies.gram``)."""
    sharp = pathologies.sharpness(probes.actor_loss, actor_body, key, m.iters, m.sharpness_tol)
    c = pathologies.cosine_matrix(grads)
    return {"sharpness": sharp.value, "sharpness_residual": sharp.residual, "sharpness_iters": sharp.iterations,
            "dormant_ratio": pathologies.dormant_ratio(probes.hiddens, m.tau),
            **pathologies.matrix_summary(c, m.trigger_index)}, c


def measure_params(net: NetConfig, actor_params: Any, actor_state: Any) -> dict[str, jax.Array]:
    kernels = pathologies.actor_kernels(net, actor_params, actor_state)
    return {"weight_magnitude": pathologies.weight_magnitude(kernels),
            "effective_rank": pathologies.effective_rank_ratio(kernels[-2])}


def record(m: MonitorStatic, state: MonitorState, slot: jax.Array, values: dict[str, jax.Array],
           c: jax.Array, c_probe: jax.Array) -> MonitorState:
    """Write one measurement at ``slot``; slot -1 (not a sampled update) writes nothing."""
    at = jnp.where(slot >= 0, slot, len(m.slots))  # out of range: dropped
    series = {k: v.at[at].set(values[k], mode="drop") for k, v in state.series.items()}
    mats, mats_p = state.matrices, state.matrices_probe
    for k, pos in enumerate(m.matrix_slots):  # tiny runs: one update can be 0%, 10% and 100% at once
        j = jnp.where(slot == pos, k, len(m.matrix_slots))
        mats = mats.at[j].set(c, mode="drop")
        mats_p = mats_p.at[j].set(c_probe, mode="drop")
    return state._replace(series=series, matrices=mats, matrices_probe=mats_p)


def records(m: MonitorStatic, ms: Any, acts: dict, second: np.ndarray, sharpness_states: int) -> list[dict[str, Any]]:
    """Per lane, what the store keeps of a monitored run (any algorithm): the series with their
    sampled updates (1-based), finals, the 0%/10%/100% matrices, the activation comparison and the
    actor's second kernel. ``ms``, ``acts``, ``second``: numpy, leading axis over lanes."""
    r4 = lambda a: np.round(np.asarray(a, float), 4).tolist()
    out = []
    for i in range(ms.matrices.shape[0]):
        series = {k: r4(v[i]) for k, v in ms.series.items()}
        out.append({"pathologies": {
            "updates": [u + 1 for u in m.slots], "wrt": m.wrt, "states": m.states, "tau": m.tau,
            "trigger_index": m.trigger_index, "iters": m.iters,
            "sharpness_states": sharpness_states, "sharpness_tol": m.sharpness_tol,
            "series": series,
            "final": {k: float(v[i][-1]) for k, v in ms.series.items()},
            "matrices": {"updates": [m.slots[j] + 1 for j in m.matrix_slots],
                         "minibatch": r4(ms.matrices[i]), "probe": r4(ms.matrices_probe[i])},
            "activations": {k: r4(v[i]) for k, v in acts.items()},
            "second_layer": r4(second[i]),
        }})
    return out
