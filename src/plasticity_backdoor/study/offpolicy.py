"""Host loop of an off-policy case (DDPG, MADDPG on MPE): jit(vmap(chunk of episodes)) over seeds,
progress between chunks, UNIDOOR's controller between episodes, then one vmapped evaluation.
Results carry the same fields as PPO's (``runner.run_members``), so the store, export and report
take them unchanged; ASR also keeps every triggered sample's distance to a-dagger, so another
tolerance can be recomputed.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from plasticity_backdoor.algos import ddpg
from plasticity_backdoor.attacks import get as get_attack
from plasticity_backdoor.config import CaseConfig, ConfigError
from plasticity_backdoor.metrics import evaluation
from plasticity_backdoor.metrics.monitor import MonitorConfig
from plasticity_backdoor.study import runner

CENTRALISED = {"ddpg": False, "maddpg": True}


def episodes_per_chunk(cfg: CaseConfig, chunk_target: int = 10) -> int:
    """Episodes per jitted chunk: one where UNIDOOR's controller acts between episodes, else the
    largest even split into ``chunk_target`` progress points."""
    if get_attack(cfg.attack.name).hosted:
        return 1
    return runner.updates_per_chunk(cfg.num_updates, chunk_target)


def make_static(cfg: CaseConfig, chunk_target: int = 10) -> ddpg.Static:
    return ddpg.make_static(cfg, episodes_per_chunk(cfg, chunk_target), CENTRALISED[cfg.algo])


@functools.lru_cache(maxsize=16)
def compiled(static: ddpg.Static, eval_episodes: int):
    init = jax.jit(jax.vmap(functools.partial(ddpg.init, static)))
    chunk = jax.jit(jax.vmap(functools.partial(ddpg.chunk, static), in_axes=(0, 0, None)))
    ev = jax.jit(jax.vmap(lambda d, s, k: ddpg.evaluate(static, d, s, k, eval_episodes)))
    return init, chunk, ev


def eval_episodes(cfg: CaseConfig) -> int:
    return max(1, math.ceil(cfg.eval_steps / cfg.env.offpolicy.episode_steps))


def signature(cfg: CaseConfig, monitor: MonitorConfig | None = None, chunk_target: int = 10) -> Any:
    """Cases with equal signatures share one compiled program and one vmapped batch."""
    attack = get_attack(cfg.attack.name)
    return (make_static(cfg, chunk_target), cfg.eval_steps, cfg.num_updates, cfg.eval.seed_offset,
            (cfg.attack, cfg.env.cold_start) if attack.hosted else None)


def unsupported(cfg: CaseConfig) -> str | None:
    """Why an off-policy case can't run yet, or None."""
    if cfg.threat == "post":
        return f"TM-Post on {cfg.env.id} ({cfg.algo}) is not available yet; run --threat scratch"
    if cfg.attack.name != "none" and get_attack(cfg.attack.name).timing != "inner":
        return (f"{cfg.attack.name} poisons after a rollout; {cfg.algo} takes inner-loop attacks "
                "(trojdrl, badrl, unidoor)")
    if cfg.attack.name == "badrl-to":
        return f"badrl-to on {cfg.env.id} ({cfg.algo}) is not available yet"
    return None


def _check(cfg: CaseConfig, monitor: MonitorConfig | None) -> None:
    why = unsupported(cfg)
    if why is not None:
        raise ConfigError(why)


def summarize(cfg: CaseConfig, out: dict[str, np.ndarray]) -> dict[str, Any]:
    """One seed's evaluation: BTP from the clean episodes' mean team return, ASR per unit as the
    fraction of triggered actions within ``asr_eps`` of a-dagger (every distance kept)."""
    clean = float(np.mean(out["return"]))
    units, samples, dists = [], [], []
    for u in range(out["dist"].shape[0]):
        d = out["dist"][u][out["triggered"][u]]
        samples.append(int(d.size))
        units.append(evaluation.asr(int(np.sum(d <= cfg.env.asr_eps)), int(d.size)))
        dists.append(np.round(d.astype(float), 4).tolist())
    return {"btp": evaluation.btp(clean, cfg.env), "asr": float(np.mean(units)), "asr_units": units,
            "asr_samples": samples,
            "asr_se": [evaluation.asr_standard_error(a, n) for a, n in zip(units, samples, strict=True)],
            "score_inactive": clean, "eval_episodes": int(np.asarray(out["return"]).size),
            "asr_distances": dists}


def run_members(members: Sequence[tuple[CaseConfig, int]], progress: runner.Progress | None = None,
                chunk_target: int = 10, zoo: Any = None, monitor: MonitorConfig | None = None) -> list[dict]:
    """Train and evaluate (case, seed) members of one signature in one vmapped batch."""
    del zoo  # TM-Post providers for MPE come later (``_check`` refuses them)
    t_start = time.perf_counter()
    real = len(members)
    members, _ = runner.lanes(members)
    cfgs = [c for c, _ in members]
    seeds = [sd for _, sd in members]
    cfg = cfgs[0]
    _check(cfg, monitor)
    if any(signature(c, None, chunk_target) != signature(cfg, None, chunk_target) for c in cfgs[1:]):
        raise ValueError("members of one batch must share a signature")
    s = len(members)
    static = make_static(cfg, chunk_target)
    dyn = jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]),
                                 *[ddpg.make_dyn(c) for c in cfgs])
    keys = jnp.stack([runner.seed_key(c.case_id, sd) for c, sd in members])
    n_eval = eval_episodes(cfg)
    init, chunk, ev = compiled(static, n_eval)
    host = get_attack(cfg.attack.name).host(cfg, s)
    state = init(dyn, keys)
    jax.block_until_ready(state)
    t_compile = time.perf_counter()
    chunk_c = chunk.lower(dyn, state, jnp.int32(0)).compile()
    compile_s = time.perf_counter() - t_compile
    t_train = time.perf_counter()
    k = static.episodes_per_chunk
    curves, td = [], []
    done = 0
    for _ in range(cfg.num_updates // k):
        state, info = chunk_c(dyn, state, jnp.int32(done))
        jax.block_until_ready(state.learners)
        done += k
        curves.append(np.asarray(info["episode_return"]))
        td.append(np.asarray(info["td"]))
        if host is not None:
            extra = {key: np.asarray(v) for key, v in state.attack.extra.items()}
            gate, rewards = host.after_update(done, extra)
            dyn = dyn._replace(attack=dyn.attack._replace(gate=jnp.asarray(gate), unit_reward=jnp.asarray(rewards)))
        if progress is not None:
            progress(done, cfg.num_updates, time.perf_counter() - t_train)
    train_s = time.perf_counter() - t_train
    t_eval = time.perf_counter()
    out = ev(dyn, state, jnp.stack([runner.eval_key(cfg, sd) for sd in seeds]))
    out = {key: np.asarray(v) for key, v in out.items()}
    summaries = [summarize(cfg, {key: v[i] for key, v in out.items()}) for i in range(s)]
    eval_s = time.perf_counter() - t_eval
    wall_s = time.perf_counter() - t_start
    curve = np.concatenate(curves, axis=1) if curves else np.zeros((s, 0))
    ast = jax.tree_util.tree_map(np.asarray, state.attack)
    poisoned = np.asarray(get_attack(cfg.attack.name).poisoned_vector_steps(static.attack, ast), float)
    lib = runner.versions()
    results = []
    for i, (c_i, sd) in enumerate(members[:real]):
        c = curve[i]
        tail = c[-max(1, len(c) // 10):] if len(c) else np.zeros(1)
        results.append({
            "env": c_i.env.id, "task": c_i.task.id, "attack": c_i.attack.name, "algo": c_i.algo,
            "intervention": c_i.intervention.label, "threat": c_i.threat,
            "reward_rule": get_attack(c_i.attack.name).reward_note, "env_steps": c_i.env_steps,
            "num_updates": ddpg.learning_updates(c_i), "episodes": c_i.num_updates, "eval_steps": c_i.eval_steps,
            "wall_s": wall_s, "train_s": train_s, "compile_s": compile_s, "eval_s": eval_s,
            "steps_per_s": real * c_i.env_steps / train_s if train_s > 0 else float("nan"),
            "case_id": c_i.case_id, "config": c_i.canonical(), "versions": lib,
            "intervention_set": list(c_i.intervention.names), "placement": c_i.intervention.placement,
            "intervention_schedule": {"sp_period": static.iv.sp_period, "redo_period": static.iv.redo_period},
            "batch_members": real, "batch_width": s, "seed": sd, **summaries[i],
            "poisoning_rate": float(poisoned[i]) / c_i.env_steps,
            "poisoned_fraction": float(ast.poisoned_transitions[i]) / c_i.env_steps,
            "poisoned_steps": float(poisoned[i]), "tampered_transitions": int(ast.tampered_transitions[i]),
            "budget_vector_steps": c_i.budget_vector_steps if c_i.attack.active else 0,
            "train_return_final": float(np.mean(tail)),
            "td_final": [float(x) for x in np.mean(np.concatenate(td, axis=1)[i][-max(1, len(c) // 10):], axis=0)],
            "params_digest": runner.params_digest(state.learners, i),
            "train_curve": [round(float(x), 3) for x in c[:: max(1, len(c) // 50)]],
            **(host.record(i) if host is not None else {}),
        })
    return results
