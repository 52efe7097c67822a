"""Memory a vmapped batch will need, estimated from shapes before anything compiles, against what
this machine has: a batch that cannot fit is refused (a run) or split (a study) in one line, instead
of growing until the machine swaps.

The estimate per lane counts the arrays that scale with it: the training state (parameters, network
state, the optimiser's two moments), one rollout and its flattened batch with their temporaries,
the pathology monitor's per-state gradients and Hessian-vector products, UNIDOOR's buffers and, on
host envs, the simulators (training and evaluation copies). An off-policy (MPE) lane is its jitted
state instead, replay rings first (``offpolicy_lane_bytes``). It is deliberately generous (see
``HEADROOM``); ``PBD_MEMORY_LIMIT`` (bytes, or with K/M/G) overrides what the machine reports.
"""

from __future__ import annotations

import math
import os
from typing import Any

import jax
import numpy as np

from plasticity_backdoor.config import CaseConfig, ConfigError
from plasticity_backdoor.metrics import evaluation
from plasticity_backdoor.metrics.monitor import MonitorConfig
from plasticity_backdoor.nets import NetConfig, init_variables

HEADROOM = 1.5  # XLA temporaries, copies between chunks, allocator slack
PROCESS_BYTES = 1_500 * 2**20  # the interpreter, jax, compiled programs: what one lane-free process holds
# one simulator (RSS measured per env over 32 envs in one process: Box2D 0.1 MB, MuJoCo 1.0, PyBullet 29)
HOST_ENV_BYTES = {"box2d": 2**20, "mujoco": 2 * 2**20, "pybullet": 32 * 2**20}
USABLE = 0.8  # of the memory the machine reports as available
# an off-policy lane's state lives three times over: into and out of a chunk (its buffers are not
# donated) and in the host copy an in-flight checkpoint writes; XLA's temporaries of a learning chunk
# add 0.2-0.4 of it. Measured (compiled memory analysis and peak RSS, 2 and 8 lanes, 1e5 rings):
# DDPG Predator-Prey 28.5 MB of state a lane, 67 MB compiled, 76 MB RSS; MADDPG 47.8 / 110 / 101;
# MADDPG WorldComm 76 / 168. The estimate below says 145, 244 and 388.
OFFPOLICY_COPIES = 3
OFFPOLICY_TEMP = 0.4
_OFFPOLICY_STATE: dict[Any, int] = {}


def parse_bytes(text: str) -> int:
    """'12G', '512M', '1e9' -> bytes."""
    t = text.strip().upper()
    scale = {"K": 2**10, "M": 2**20, "G": 2**30, "T": 2**40}.get(t[-1:], 1)
    try:
        value = float(t[:-1] if scale > 1 else t) * scale
    except ValueError:
        raise ConfigError(f"PBD_MEMORY_LIMIT {text!r} is not a size (bytes, or a number with K, M, G)") from None
    if not math.isfinite(value) or value <= 0:
        raise ConfigError(f"PBD_MEMORY_LIMIT {text!r} must be a positive size")
    return int(value)


def available_bytes() -> int:
    """What a batch may use: PBD_MEMORY_LIMIT, else 80% of the memory the kernel reports available."""
    forced = os.environ.get("PBD_MEMORY_LIMIT")
    if forced:
        return parse_bytes(forced)
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            info = dict(line.split(":", 1) for line in f if ":" in line)
        avail = int(info["MemAvailable"].split()[0]) * 1024
    except (OSError, KeyError, ValueError):
        avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    return int(USABLE * avail)


def _tree_bytes(tree: Any) -> int:
    return sum(int(np.prod(x.shape)) * np.dtype(x.dtype).itemsize for x in jax.tree_util.tree_leaves(tree))


def offpolicy_lane_bytes(cfg: CaseConfig, monitor: MonitorConfig | None) -> int:
    """Estimated bytes one lane of an off-policy case needs: its jitted state from shapes (every
    learner's replay ring, networks and optimiser, the attack's and the monitor's state), taken
    ``OFFPOLICY_COPIES`` times plus temporaries, and the evaluation's per-step records."""
    from plasticity_backdoor.algos import ddpg
    from plasticity_backdoor.study import offpolicy

    static = offpolicy.make_static(cfg, monitor=monitor)
    if static not in _OFFPOLICY_STATE:  # shapes only: nothing is allocated
        dyn = ddpg.make_dyn(cfg)
        shapes = jax.eval_shape(lambda k: ddpg.init(static, dyn, k), jax.random.PRNGKey(0))
        _OFFPOLICY_STATE[static] = _tree_bytes(shapes)
    state = _OFFPOLICY_STATE[static]
    hp = cfg.env.offpolicy
    evaluation_bytes = len(cfg.task.units) * offpolicy.eval_episodes(cfg) * hp.episode_batch * (4 + 1)
    return int(HEADROOM * ((OFFPOLICY_COPIES + OFFPOLICY_TEMP) * state + evaluation_bytes))


def lane_bytes(cfg: CaseConfig, monitor: MonitorConfig | None, net: NetConfig | None) -> int:
    """Estimated bytes one lane of ``cfg``'s vmapped program needs (see the module docstring).
    Measured on CartPole with monitoring: 5.1 MB a lane (peak RSS, 512 -> 2,048 lanes); this
    estimate says 11. Off-policy cases: ``offpolicy_lane_bytes`` (``net`` is PPO's, unused)."""
    if cfg.offpolicy:
        return offpolicy_lane_bytes(cfg, monitor)
    env, p = cfg.env, cfg.env.ppo
    params, net_state = jax.eval_shape(lambda k: init_variables(net, k), jax.random.PRNGKey(0))
    param_bytes = _tree_bytes(params)
    state = 4 * param_bytes + _tree_bytes(net_state)  # params, two moments, a gradient
    act = 4 * (1 if env.discrete else env.action_dim)
    step = 4 * (2 * env.obs_dim + 8) + 2 * act  # obs, final obs, action, logp, value, reward, flags
    rollout = p.batch_size * step * 3  # the rollout, its flattened batch, one epoch's shuffle
    width = net.hidden * (net.actor_hidden_layers + 2) + env.obs_dim  # actor and critic activations
    mb = p.minibatch_size * 4 * width * 2  # forward and backward of one minibatch step
    total = state + rollout + mb
    if monitor is not None and monitor.enabled:
        total += 2 * monitor.states * (param_bytes // 2) * 2  # per-state gradients (minibatch + probe)
        total += 3 * mb  # forward-over-reverse products
    if cfg.attack.name == "unidoor":
        total += 4 * p.num_envs * p.num_steps + 4 * len(cfg.task.units) * 110
    modes = len(evaluation.eval_modes(len(cfg.task.units)))
    total += modes * p.num_envs * 4 * (3 * env.obs_dim + 8)  # evaluation carries
    total = int(HEADROOM * total)
    host = HOST_ENV_BYTES.get(env.family)
    if host is not None:  # simulators: N for training, modes x N for evaluation
        total += host * p.num_envs * (1 + modes)
    return total


def batch_bytes(cfg: CaseConfig, lanes: int, monitor: MonitorConfig | None, net: NetConfig | None) -> int:
    return PROCESS_BYTES + lanes * lane_bytes(cfg, monitor, net)


def max_lanes(cfg: CaseConfig, monitor: MonitorConfig | None, net: NetConfig | None) -> int:
    """The widest batch of ``cfg`` that fits (at least 1: a lone run is refused, not split, by
    ``check``)."""
    room = available_bytes() - PROCESS_BYTES
    return max(1, room // max(1, lane_bytes(cfg, monitor, net)))


def _mib(b: int) -> str:
    return f"{b / 2**30:.1f} GiB" if b >= 2**30 else f"{b / 2**20:.0f} MiB"


def check(cfg: CaseConfig, lanes: int, monitor: MonitorConfig | None, net: NetConfig | None, what: str) -> None:
    """Refuse, in one line, a batch of ``lanes`` that would not fit in memory."""
    need, limit = batch_bytes(cfg, lanes, monitor, net), available_bytes()
    if need > limit:
        fits = max(0, (limit - PROCESS_BYTES) // max(1, lane_bytes(cfg, monitor, net)))
        raise ConfigError(f"{what}: {lanes} vmapped lanes of {cfg.env.id} need about {_mib(need)}, more than the "
                          f"{_mib(limit)} this machine can give (80% of available memory; PBD_MEMORY_LIMIT "
                          f"overrides); at most {fits} lanes fit: use fewer seeds or a smaller --max-batch")
