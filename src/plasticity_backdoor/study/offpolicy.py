"""Host loop of an off-policy case (DDPG, MADDPG on MPE): jit(vmap(chunk of episodes)) over seeds,
progress between chunks, UNIDOOR's controller between episodes, then one vmapped evaluation.
Results carry the same fields as PPO's (``runner.run_members``), so the store, export and report
take them unchanged; ASR also keeps every triggered sample's distance to a-dagger, so another
tolerance can be recomputed.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import statistics
import time
from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from plasticity_backdoor import programs
from plasticity_backdoor.algos import ddpg
from plasticity_backdoor.attacks import get as get_attack
from plasticity_backdoor.config import CaseConfig, ConfigError
from plasticity_backdoor.metrics import evaluation
from plasticity_backdoor.metrics.monitor import MonitorConfig
from plasticity_backdoor.study import inflight as checkpoint
from plasticity_backdoor.study import resources, runner

CENTRALISED = {"ddpg": False, "maddpg": True}


def episodes_per_chunk(cfg: CaseConfig, chunk_target: int = 10) -> int:
    """Episodes per jitted chunk: one where UNIDOOR's controller acts between episodes, else the
    largest even split into ``chunk_target`` progress points."""
    if get_attack(cfg.attack.name).hosted:
        return 1
    return runner.updates_per_chunk(cfg.num_updates, chunk_target)


def make_static(cfg: CaseConfig, chunk_target: int = 10, monitor: MonitorConfig | None = None) -> ddpg.Static:
    return ddpg.make_static(cfg, episodes_per_chunk(cfg, chunk_target), CENTRALISED[cfg.algo], monitor)


@functools.lru_cache(maxsize=16)
def compiled(static: ddpg.Static, eval_episodes: int):
    init = jax.jit(jax.vmap(functools.partial(ddpg.init, static)))
    chunk = jax.jit(jax.vmap(functools.partial(ddpg.chunk, static), in_axes=(0, 0, None)))
    ev = jax.jit(jax.vmap(lambda d, s, k: ddpg.evaluate(static, d, s, k, eval_episodes)))
    return init, chunk, ev


def eval_episodes(cfg: CaseConfig) -> int:
    return max(1, math.ceil(cfg.eval_steps / cfg.env.offpolicy.episode_steps))


def median_seconds(repeats: int, fn, *args) -> float:
    """Median wall seconds of ``repeats`` calls of ``fn(*args)`` after one untimed call."""
    jax.block_until_ready(fn(*args))
    vals = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        vals.append(time.perf_counter() - t)
    return statistics.median(vals)


def calibrate(cfg: CaseConfig, width: int, monitor: MonitorConfig | None = None, episodes: int = 20,
              repeats: int = 1) -> dict[str, float]:
    """This machine's speed on ``cfg``'s program at ``width`` lanes: a chunk of ``episodes``
    episodes while the ring fills (no updates) and one where every episode updates, timed apart
    (compiled first), combined into the whole run's env steps/s of all lanes; the update alone too.
    A short training would only ever see the filling phase."""
    hp = cfg.env.offpolicy
    short = dataclasses.replace(cfg, threat="scratch", provider=None, total_timesteps=hp.episode_batch * episodes)
    static = ddpg.make_static(short, episodes, CENTRALISED[cfg.algo], monitor)
    lanes, _ = runner.lanes(range(width))
    n = len(lanes)
    dyn = runner.batched(ddpg.make_dyn(short), n)
    keys = jnp.stack([runner.seed_key(short.case_id, i) for i in range(n)])
    init = jax.jit(jax.vmap(lambda d, k: ddpg.init(static, d, k)))
    chunk = jax.jit(jax.vmap(lambda d, st, e: ddpg.chunk(static, d, st, e), in_axes=(0, 0, None)))
    upd = jax.jit(jax.vmap(lambda d, st, k: ddpg.update(static, d, st, jnp.int32(0), k)[0]))
    st0 = init(dyn, keys)
    full = st0._replace(stored=jnp.full((n,), hp.buffer_size, jnp.int32))
    warm = ddpg.warmup_episodes(cfg)
    t0 = time.perf_counter()
    c = chunk.lower(dyn, st0, jnp.int32(0)).compile()
    u = upd.lower(dyn, full, keys).compile()
    compile_s = time.perf_counter() - t0
    collect = median_seconds(repeats, c, dyn, st0, jnp.int32(0))
    learn = median_seconds(repeats, c, dyn, full, jnp.int32(warm))
    update = median_seconds(repeats, u, dyn, full, keys)
    total_eps = cfg.total_timesteps // hp.episode_batch
    case_s = (min(warm, total_eps) * collect + max(0, total_eps - warm) * learn) / episodes
    steps = width * episodes * hp.episode_batch
    return {"lanes": n, "collect_steps_per_s": steps / collect, "learn_steps_per_s": steps / learn,
            "update_s": update, "updates_per_s": width / update,
            "steps_per_s": width * cfg.total_timesteps / case_s, "case_s": case_s, "compile_s": compile_s}


def budget_unit(env: Any) -> int:
    """An episode of every parallel env."""
    return env.offpolicy.episode_batch


def signature(cfg: CaseConfig, monitor: MonitorConfig | None = None, chunk_target: int = 10) -> Any:
    """Cases with equal signatures share one compiled program and one vmapped batch."""
    attack = get_attack(cfg.attack.name)
    return (make_static(cfg, chunk_target, monitor), cfg.eval_steps, cfg.num_updates, cfg.eval.seed_offset,
            runner.provider_config(cfg).case_id if cfg.threat == "post" else None,
            (cfg.attack, cfg.env.cold_start) if attack.hosted else None)


def unsupported(cfg: CaseConfig) -> str | None:
    """Why an off-policy case can't run yet, or None."""
    if cfg.attack.name != "none" and get_attack(cfg.attack.name).timing != "inner":
        return (f"{cfg.attack.name} poisons after a rollout; {cfg.algo} takes inner-loop attacks "
                "(trojdrl, badrl, unidoor)")
    if cfg.attack.name == "badrl-to":
        return f"badrl-to on {cfg.env.id} ({cfg.algo}) is not available yet"
    return None


def _check(cfg: CaseConfig) -> None:
    why = unsupported(cfg)
    if why is not None:
        raise ConfigError(why)


def summarize(cfg: CaseConfig, out: dict[str, np.ndarray]) -> dict[str, Any]:
    """One seed's evaluation: BTP from the clean episodes' mean team return (the case's bounds:
    MADDPG's upper one is the authors' MADDPG code's 200), ASR per unit as the fraction of triggered
    actions within ``asr_eps`` of a-dagger (every distance kept)."""
    clean = float(np.mean(out["return"]))
    units, samples, dists = [], [], []
    for u in range(out["dist"].shape[0]):
        d = out["dist"][u][out["triggered"][u]]
        samples.append(int(d.size))
        units.append(evaluation.asr(int(np.sum(d <= cfg.env.asr_eps)), int(d.size)))
        dists.append(np.round(d.astype(float), 4).tolist())
    # the raw team return beside BTP: WorldComm runs JaxMARL's stock scenario, whose scale the
    # authors' bounds were not set on
    upper, lower = cfg.btp_bounds
    btp = evaluation.btp(clean, dataclasses.replace(cfg.env, btp_upper=upper, btp_lower=lower))
    return {"btp": btp, "btp_bounds": [upper, lower], "team_return": clean, "mpe_scenario": cfg.env.offpolicy.scenario,
            "asr": float(np.mean(units)), "asr_units": units,
            "asr_samples": samples,
            "asr_se": [evaluation.asr_standard_error(a, n) for a, n in zip(units, samples, strict=True)],
            "score_inactive": clean, "eval_episodes": int(np.asarray(out["return"]).size),
            "asr_distances": dists}


def pathology_records(tr: Trained) -> list[dict[str, Any]]:
    """Per lane: the target actor's pathology series and figures' data (``runner.monitor_records``)."""
    ms = jax.tree_util.tree_map(np.asarray, tr.state.monitor)
    acts = jax.tree_util.tree_map(np.asarray, jax.jit(jax.vmap(
        lambda d, st: ddpg.activation_comparison(tr.static, d, st)))(tr.dyn, tr.state))
    second = np.asarray(jax.jit(jax.vmap(lambda st: ddpg.second_layer(tr.static, st)))(tr.state))
    m = tr.static.monitor
    return runner.monitor_records(m, ms, acts, second, m.sharpness_states or tr.static.hp.batch_size)


class Trained(NamedTuple):
    static: ddpg.Static
    dyn: ddpg.Dyn
    state: ddpg.State
    curve: np.ndarray  # (lanes, episodes) mean team return
    td: np.ndarray  # (lanes, episodes, learners) TD loss (0 before the first update)
    compile_s: float
    train_s: float
    host: Any
    resumed_at: int = 0  # the episode an in-flight checkpoint resumed from (0: trained in one go)


def train(cfgs: Sequence[CaseConfig], seeds: Sequence[int], progress: runner.Progress | None = None,
          chunk_target: int = 10, start: Any = None, monitor: MonitorConfig | None = None,
          inflight: Any = None) -> Trained:
    """Train the lanes (one case per seed, one signature) vmapped; ``start`` (a batched agent tree,
    ``agent_tree``) replaces the random networks (TM-Post): the optimiser and the replay ring start
    empty, as for an agent downloaded without them. ``inflight``: as in ``runner.train``."""
    cfg = cfgs[0]
    s = len(cfgs)
    static = make_static(cfg, chunk_target, monitor)
    dyn = jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *[ddpg.make_dyn(c) for c in cfgs])
    keys = jnp.stack([runner.seed_key(c.case_id, sd) for c, sd in zip(cfgs, seeds, strict=True)])
    init, chunk, _ = compiled(static, eval_episodes(cfg))
    host = get_attack(cfg.attack.name).host(cfg, s)
    state = init(dyn, keys)
    if start is not None:
        state = with_agent(state, start)
    jax.block_until_ready(state)
    chunk_c, compile_s = programs.get((cfg.algo, static, s, eval_episodes(cfg)),
                                      lambda: chunk.lower(dyn, state, jnp.int32(0)).compile())
    k = static.episodes_per_chunk
    if host is not None:
        inflight = None  # the controller's Python state is outside the arrays: not checkpointed
    state, logs, done, prior_s = checkpoint.resume(inflight, state, ["curve", "td"], cfg.num_updates, progress)
    curves, td = logs["curve"], logs["td"]
    resumed_at = done
    t_train = time.perf_counter() - prior_s
    while done < cfg.num_updates:
        state, info = chunk_c(dyn, state, jnp.int32(done))
        jax.block_until_ready(state.learners)
        done += k
        curves.append(np.asarray(info["episode_return"]))
        td.append(np.asarray(info["td"]))
        if inflight is not None and done < cfg.num_updates:
            inflight.save(state, {"curve": curves, "td": td}, done, time.perf_counter() - t_train,
                          cfg.num_updates)
        if host is not None:
            dyn = host.next_dyn(done, state, dyn)
        if progress is not None:
            progress(done, cfg.num_updates, time.perf_counter() - t_train)
    cat = lambda xs, shape: np.concatenate(xs, axis=1) if xs else np.zeros(shape)
    return Trained(static, dyn, state, cat(curves, (s, 0)), cat(td, (s, 0, len(static.spec.learners))),
                   compile_s, time.perf_counter() - t_train, host, resumed_at)


def evaluate(cfg: CaseConfig, tr: Trained, seeds: Sequence[int]) -> tuple[list[dict], float]:
    t = time.perf_counter()
    _, _, ev = compiled(tr.static, eval_episodes(cfg))
    out = ev(tr.dyn, tr.state, jnp.stack([runner.eval_key(cfg, sd) for sd in seeds]))
    out = {key: np.asarray(v) for key, v in out.items()}
    return [summarize(cfg, {key: v[i] for key, v in out.items()}) for i in range(len(seeds))], time.perf_counter() - t


def agent_tree(state: ddpg.State) -> dict:
    """What a provider releases: every learner's online and target networks with their SN state,
    and the frozen agents (the prey)."""
    return {"learners": [{"params": lr.params, "target": lr.target, "net_state": lr.net_state}
                         for lr in state.learners],
            "frozen": [{"params": p, "net_state": ns} for p, ns in state.frozen]}


def with_agent(state: ddpg.State, tree: dict) -> ddpg.State:
    learners = tuple(lr._replace(params=t["params"], target=t["target"], net_state=t["net_state"])
                     for lr, t in zip(state.learners, tree["learners"], strict=True))
    frozen = tuple((t["params"], t["net_state"]) for t in tree["frozen"])
    return state._replace(learners=learners, frozen=frozen)


def arch(static: ddpg.Static) -> dict[str, Any]:
    """The networks a checkpoint holds, as its sidecar records them (the shape-defining flags only)."""
    flags = {k: list(v) if isinstance(v, tuple) else v for k, v in static.flags
             if k in ("layer_norm", "ln_position", "spectral_norm")}
    sp = static.spec
    return {"algo": "maddpg" if static.centralised else "ddpg", "agents": list(sp.agents),
            "obs_dims": list(sp.obs_dims), "act_dims": list(sp.act_dims), "learners": list(sp.learners),
            "hidden": static.hp.hidden, **flags}


def provider_agents(zoo: Any, pcfg: CaseConfig, seeds: Sequence[int], progress: runner.Progress | None = None):
    """The provider's released agents for these seeds as one batched tree, trained (clean) and saved
    first where the zoo lacks them; what is returned is always what was read back. Also the
    per-seed records (provider id, release BTP and score, checkpoint)."""
    from plasticity_backdoor.study.zoo import Zoo

    zoo = zoo if zoo is not None else Zoo()
    seeds = list(seeds)
    missing = sorted({sd for sd in seeds if not zoo.has(pcfg, sd)})
    static = make_static(pcfg)
    if missing:
        run, _ = runner.lanes(missing)
        resources.check(pcfg, len(run), None, None, f"provider {pcfg.env.id}")
        tr = train([pcfg] * len(run), run, progress)
        summaries, _ = evaluate(pcfg, tr, run)
        tree = agent_tree(tr.state)
        for i, sd in enumerate(missing):
            pick = jax.tree_util.tree_map(lambda x, i=i: np.asarray(x[i]), tree)
            zoo.save_tree(pcfg, sd, pick, arch(static), {"btp": summaries[i]["btp"],
                                                           "score": summaries[i]["score_inactive"],
                                                           "env_steps": pcfg.env_steps}, runner.versions())
    template = agent_tree(ddpg.init(static, ddpg.make_dyn(pcfg), jax.random.PRNGKey(0)))
    loaded = [zoo.load_tree(pcfg, sd, template, arch(static)) for sd in seeds]
    tree = jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *[t for t, _ in loaded])
    records = [{"provider_id": m["provider_id"], "seed": m["seed"], "release_btp": m["release"]["btp"],
                "release_score": m["release"]["score"], "checkpoint": zoo.paths(pcfg, m["seed"])[0]}
               for _, m in loaded]
    return tree, records


def run_members(members: Sequence[tuple[CaseConfig, int]], progress: runner.Progress | None = None,
                chunk_target: int = 10, zoo: Any = None, monitor: MonitorConfig | None = None,
                agents: Any = None, inflight: Any = None) -> list[dict]:
    """Train and evaluate (case, seed) members of one signature in one vmapped batch; TM-Post
    members start from their provider's released agents (trained into ``zoo`` on demand); with
    ``agents`` (a zoo) every member's trained agents are saved there; ``inflight``: the batch's
    checkpoint (``runner.train``), which the caller removes once the runs are stored."""
    t_start = time.perf_counter()
    real = len(members)
    members, _ = runner.lanes(members)
    cfgs = [c for c, _ in members]
    seeds = [sd for _, sd in members]
    cfg = cfgs[0]
    _check(cfg)
    # before anything is allocated: a batch whose replay rings would not fit is refused in one line
    resources.check(cfg, len(members), monitor, None, f"{cfg.env.id} Task{cfg.task.id}")
    if any(signature(c, monitor, chunk_target) != signature(cfg, monitor, chunk_target) for c in cfgs[1:]):
        raise ValueError("members of one batch must share a signature")
    s = len(members)
    start, records = None, None
    if cfg.threat == "post":
        start, records = provider_agents(zoo, runner.provider_config(cfg), seeds, progress)
    tr = train(cfgs, seeds, progress, chunk_target, start, monitor, inflight)
    summaries, eval_s = evaluate(cfg, tr, seeds)
    if start is not None:  # where post-training started: the released agents under this case's trigger
        released, rel_s = evaluate(cfg, tr._replace(state=with_agent(tr.state, start)), seeds)
        eval_s += rel_s
        for rec, x in zip(records, released, strict=True):
            rec["release_asr"] = float(x["asr"])
    monitored = pathology_records(tr) if tr.static.monitor.enabled else []
    static, state = tr.static, tr.state
    wall_s = time.perf_counter() - t_start
    ast = jax.tree_util.tree_map(np.asarray, state.attack)
    poisoned = np.asarray(get_attack(cfg.attack.name).poisoned_vector_steps(static.attack, ast), float)
    last = np.asarray(state.last_poisoned)
    lib = runner.versions()
    results = []
    for i, (c_i, sd) in enumerate(members[:real]):
        c = tr.curve[i]
        tail = max(1, len(c) // 10)
        results.append({
            **runner.member_record(c_i, sd, i, tr, wall_s=wall_s, eval_s=eval_s, real=real, width=s, lib=lib,
                                   poisoned_steps=poisoned, params=state.learners,
                                   num_updates=ddpg.learning_updates(c_i), provider=records),
            "algo": c_i.algo, "episodes": c_i.num_updates, **summaries[i],
            # where the poisoning stopped: the budget's end, or the run's when it lasts (vector steps)
            "last_poisoned_step": int(last[i]),
            "last_poisoned_fraction": float(last[i]) / max(1, c_i.num_updates * c_i.env.offpolicy.episode_steps),
            "td_final": [float(x) for x in np.mean(tr.td[i][-tail:], axis=0)] if len(c) else [],
            **(monitored[i] if monitored else {}),
        })
    if agents is not None:
        tree = agent_tree(state)
        for i, (c_i, sd) in enumerate(members[:real]):
            pick = jax.tree_util.tree_map(lambda x, i=i: np.asarray(x[i]), tree)
            results[i]["agent_checkpoint"] = agents.save_tree(c_i, sd, pick, arch(static), runner.released(results[i]),
                                                              lib)
    return results
