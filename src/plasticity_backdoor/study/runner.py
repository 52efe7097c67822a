"""Host loop of a case (Stoix style): jit(vmap(chunk)) over seeds, block, report progress, repeat;
then one vmapped evaluation. One compile per static signature, reused across calls in a process.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import importlib.metadata
import math
import platform
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from plasticity_backdoor import __version__, programs
from plasticity_backdoor.algos import host_ppo, ppo
from plasticity_backdoor.attacks import get as get_attack
from plasticity_backdoor.config import CaseConfig, EvalConfig
from plasticity_backdoor.envs import host_envs
from plasticity_backdoor.metrics import evaluation, pathologies
from plasticity_backdoor.metrics.monitor import MonitorConfig
from plasticity_backdoor.metrics.monitor import schedule as mon_schedule
from plasticity_backdoor.study import inflight as checkpoint
from plasticity_backdoor.study import resources

Progress = Callable[[int, int, float], None]


def enable_compilation_cache() -> None:
    """Persistent XLA cache so repeated runs skip compiles; PBD_JAX_CACHE=0 turns it off."""
    import os

    where = os.environ.get("PBD_JAX_CACHE", os.path.join(os.path.expanduser("~"), ".cache",
                                                         "plasticity_backdoor", "jax"))
    if where in ("", "0", "off"):
        return
    jax.config.update("jax_compilation_cache_dir", where)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def release_compiled() -> None:
    """Drop every compiled program. A long study compiles hundreds of signatures in one process;
    each keeps ~1,700 memory mappings alive, and the kernel's 65,530-mapping limit then makes LLVM
    fail ("Unable to allocate section memory") long before memory runs out."""
    compiled.cache_clear()
    programs.release()
    host_ppo.clear_compiled()
    jax.clear_caches()


def updates_per_chunk(num_updates: int, target_chunks: int = 10) -> int:
    """The largest divisor of num_updates not above num_updates / target_chunks (so every chunk
    has the same static shape and there are at least ``target_chunks`` progress points)."""
    limit = max(1, math.ceil(num_updates / target_chunks))
    return max(d for d in range(1, limit + 1) if num_updates % d == 0)


def seed_key(case_id: str, seed: int) -> jax.Array:
    """fold_in(root, hash(case_id), seed): the same case and seed give the same numbers."""
    root = jax.random.PRNGKey(0)
    return jax.random.fold_in(jax.random.fold_in(root, int(case_id[:8], 16) & 0x7FFFFFFF), seed)


def eval_key(cfg: CaseConfig, seed: int) -> jax.Array:
    """Fixed evaluation seeds: depend on the seed only, so cases are evaluated on the same draws."""
    return jax.random.PRNGKey(cfg.eval.seed_offset + seed)


def _dist_version(dist: str) -> str:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "?"


def versions() -> dict[str, str]:
    import flax
    import jaxlib
    import optax

    return {"plasticity_backdoor": __version__, "jax": jax.__version__, "jaxlib": jaxlib.__version__,
            "flax": flax.__version__, "optax": optax.__version__,
            "gymnax": _dist_version("gymnax"), "numpy": np.__version__,
            "python": platform.python_version(), "backend": jax.default_backend()}


def lanes(members: Sequence[Any]) -> tuple[list[Any], bool]:
    """The members a vmapped program runs: a lone member runs as two identical lanes and the copy
    is dropped. XLA compiles a batch of width 1 differently from every wider one: the degenerate
    batch axis turns batched dots into plain ones (another kernel, another summation order) and
    changes how LLVM contracts multiply-adds into FMAs in the fused env and policy loops, so a
    (case, seed) trained alone drifted from the same (case, seed) trained beside others. Widths
    >= 2 agree bit for bit. Returns (lanes, padded)."""
    members = list(members)
    return (members * 2, True) if len(members) == 1 else (members, False)


def params_digest(params: Any, lane: int) -> str:
    """sha256 (16 hex digits) of one lane's trained parameters, every leaf's bytes in tree order: two
    runs of a (case, seed) that agree here agree bit for bit."""
    h = hashlib.sha256()
    for leaf in jax.tree_util.tree_leaves(params):
        h.update(np.ascontiguousarray(np.asarray(leaf[lane])).tobytes())
    return h.hexdigest()[:16]


def batched(dyn: ppo.Dyn, n: int) -> ppo.Dyn:
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), dyn)


@functools.lru_cache(maxsize=64)
def compiled(static: ppo.Static, num_seeds: int, eval_steps: int):
    """AOT-compiled (init, chunk, evaluate) for one static signature and seed count."""
    init = jax.jit(jax.vmap(functools.partial(ppo.init, static)))
    chunk = jax.jit(jax.vmap(functools.partial(ppo.chunk, static), in_axes=(0, 0, None)))
    ev = jax.jit(jax.vmap(lambda d, p, s, k: evaluation.evaluate(static, d, p, s, k, eval_steps)))
    return init, chunk, ev


class Trained(NamedTuple):
    static: ppo.Static
    dyn: ppo.Dyn
    state: ppo.CaseState
    curve: np.ndarray  # (seeds, updates) mean return of episodes finished in each update
    compile_s: float
    train_s: float
    host: Any = None  # the host-side controller, if the attack has one
    profile: dict | None = None  # host envs: where the training time went
    resumed_at: int = 0  # the update an in-flight checkpoint resumed from (0: trained in one go)


def train(cfg: CaseConfig, seeds: Sequence[int], progress: Progress | None = None, chunk_target: int = 10,
          dyn: ppo.Dyn | None = None, start: tuple[Any, Any] | None = None,
          monitor: MonitorConfig | None = None, members: Sequence[CaseConfig] | None = None,
          mirror: bool = False, inflight: Any = None) -> Trained:
    """Train one case for all seeds at once (vmapped) over the host loop of jitted chunks. ``start``
    (params, net_state), batched over seeds, replaces the random init (TM-Post); the optimiser
    starts fresh, as it would for an agent downloaded without one. ``members`` (one case per seed,
    all of ``cfg``'s static signature) batches different cases that differ only in dynamic values.
    ``mirror``: the two lanes are one member padded (``lanes``); host envs then step one copy.
    ``inflight`` (``inflight.InFlight``): the state is saved there after every chunk and, when it
    holds this batch's, training resumes from it (JAX envs without a host-side attack only)."""
    seeds = list(seeds)
    s = len(seeds)
    members = list(members) if members is not None else [cfg] * s
    num_updates = cfg.num_updates
    host = get_attack(cfg.attack.name).host(cfg, s)
    k = chunk_size(cfg, chunk_target)
    static = ppo.make_static(cfg, k, monitor)
    if dyn is None:
        dyns = [ppo.make_dyn(c) for c in members]
        dyn = jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *dyns)
    keys = jnp.stack([seed_key(c.case_id, sd) for c, sd in zip(members, seeds, strict=True)])
    runner = None
    if host_envs.is_host(cfg.env):
        runner = host_ppo.Runner(static, keys, mirror)
        state = runner.init(dyn, keys, start[2] if start is not None else None)
    else:
        init, chunk, _ = compiled(static, s, cfg.eval_steps)
        state = init(dyn, keys)
    if start is not None:
        state = state._replace(params=start[0], net_state=start[1])
    jax.block_until_ready(state)
    t_compile = time.perf_counter()
    if runner is not None:
        runner.compile(dyn, state)
        chunk_c = runner.chunk
        compile_s = time.perf_counter() - t_compile
    else:
        chunk_c, compile_s = programs.get(("ppo", static, s, cfg.eval_steps),
                                          lambda: chunk.lower(dyn, state, jnp.int32(0)).compile())
    if host is not None or runner is not None:
        inflight = None  # Python state outside the arrays: not checkpointed
    state, logs, done, prior_s = checkpoint.resume(inflight, state, ["curve"], num_updates, progress)
    curves = logs["curve"]
    resumed_at = done
    t_train = time.perf_counter() - prior_s
    while done < num_updates:
        state, info = chunk_c(dyn, state, jnp.int32(done))
        jax.block_until_ready(state.params)
        done += k
        curves.append(np.asarray(info["episode_return_sum"]) / np.maximum(np.asarray(info["episodes"]), 1))
        if inflight is not None and done < num_updates:
            inflight.save(state, {"curve": curves}, done, time.perf_counter() - t_train, num_updates)
        if host is not None:
            dyn = host.next_dyn(done, state, dyn)
        if progress is not None:
            progress(done, num_updates, time.perf_counter() - t_train)
    curve = np.concatenate(curves, axis=1) if curves else np.zeros((s, 0))
    train_s = time.perf_counter() - t_train
    if runner is not None:
        runner.close()
    return Trained(static, dyn, state, curve, compile_s, train_s, host,
                   runner.profile(train_s) if runner is not None else None, resumed_at)


def chunk_size(cfg: CaseConfig, chunk_target: int = 10) -> int:
    """Updates per jitted chunk: one where the host acts between updates (UNIDOOR's controller,
    host envs' Python rollout), else the largest even split into ``chunk_target`` progress points."""
    if get_attack(cfg.attack.name).hosted or host_envs.is_host(cfg.env):
        return 1
    return updates_per_chunk(cfg.num_updates, chunk_target)


class Agents(NamedTuple):
    """Trained agents of one config, batched over seeds, ready to roll out or post-train."""

    static: ppo.Static
    dyn: ppo.Dyn
    state: ppo.CaseState
    records: list[dict]  # per seed: provider id, seed, release metrics, checkpoint path


def provider_agents(zoo: Any, pcfg: CaseConfig, seeds: Sequence[int], progress: Progress | None = None) -> Agents:
    """The provider's released agents for these seeds, trained (clean) and stored first where the
    zoo lacks them. What is returned is always what was read back from the zoo."""
    from plasticity_backdoor.study.zoo import Zoo

    zoo = zoo if zoo is not None else Zoo()
    seeds = list(seeds)
    missing = sorted({sd for sd in seeds if not zoo.has(pcfg, sd)})  # members may repeat a seed
    if missing:
        if progress is not None and hasattr(progress, "stage"):  # a line of its own for the provider
            progress = progress.stage(f"provider {pcfg.env.id} {pcfg.intervention.label} (training, "
                                      f"{len(missing)} seed(s))", pcfg.env_steps * len(missing))
        run, padded = lanes(missing)
        resources.check(pcfg, len(run), None, ppo.net_config(pcfg), f"provider {pcfg.env.id}")
        tr = train(pcfg, run, progress, mirror=padded)
        summaries, _ = evaluate(pcfg, tr, run, mirror=padded)
        for i, sd in enumerate(missing):
            pick = lambda t, i=i: jax.tree_util.tree_map(lambda x: np.asarray(x[i]), t)
            c = tr.curve[i]
            release = {"btp": summaries[i]["btp"], "score": summaries[i]["score_inactive"],
                       "train_return_final": float(np.mean(c[-max(1, len(c) // 10):])) if len(c) else 0.0,
                       "env_steps": pcfg.env_steps}
            env_state = pick(tr.state.env_state) if host_envs.is_host(pcfg.env) and tr.state.env_state != () \
                else None
            zoo.save(pcfg, sd, tr.static.net, pick(tr.state.params), pick(tr.state.net_state),
                     pick(tr.state.opt_state), release, versions(), env_state=env_state)
    static = ppo.make_static(pcfg, 1)
    keys = jnp.stack([seed_key(pcfg.case_id, sd) for sd in seeds])
    dyn = batched(ppo.make_dyn(pcfg), len(seeds))
    if host_envs.is_host(pcfg.env):
        state = host_ppo.blank_state(static, dyn, keys)
    else:
        init, _, _ = compiled(static, len(seeds), pcfg.eval_steps)
        state = init(dyn, keys)
    norm = host_ppo.init_norm(static)
    loaded = [zoo.load(pcfg, sd, static.net, norm if norm != () else None) for sd in seeds]
    stack = lambda trees: jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *trees)
    state = state._replace(params=stack([p for p, _, _ in loaded]), net_state=stack([n for _, n, _ in loaded]))
    if norm != ():
        state = state._replace(env_state=stack([m["env_state"] for _, _, m in loaded]))
    records = [{"provider_id": m["provider_id"], "seed": m["seed"], "release_btp": m["release"]["btp"],
                "release_score": m["release"]["score"], "checkpoint": zoo.paths(pcfg, m["seed"])[0]}
               for _, _, m in loaded]
    return Agents(static, dyn, state, records)


def provider_config(cfg: CaseConfig) -> CaseConfig:
    """The clean run behind a TM-Post case's released agent."""
    from plasticity_backdoor.study.zoo import provider_case

    assert cfg.provider is not None
    return provider_case(cfg.env, cfg.provider.intervention, cfg.provider.total_timesteps, cfg.algo)


def clean_agent_config(cfg: CaseConfig) -> CaseConfig:
    """The clean run a BadRL-TO case optimises its trigger on (a TM-Scratch case: no provider)."""
    from plasticity_backdoor import interventions
    from plasticity_backdoor.study.zoo import provider_case

    return provider_case(cfg.env, interventions.config("none"), cfg.total_timesteps)


def optimise_triggers(cfg: CaseConfig, clean: Agents, mirror: bool = False):
    """BadRL-TO: grid-search each unit's trigger value on the states of a clean agent per seed
    (the provider's released agent). Returns (dyn with per-seed values, record)."""
    from plasticity_backdoor.attacks.badrl_to import search_range, search_trigger
    from plasticity_backdoor.nets import actor_apply

    n = len(clean.records)
    if host_envs.is_host(cfg.env):
        states = host_ppo.collect_states(clean.static, clean.dyn, clean.state,
                                         jnp.stack([seed_key(r["provider_id"], r["seed"]) for r in clean.records]),
                                         mirror)
    else:
        _, traj, _ = jax.jit(jax.vmap(lambda d, st: ppo.rollout(clean.static, d, st)))(clean.dyn, clean.state)
        states = np.asarray(traj.obs).reshape(n, -1, cfg.env.obs_dim)
    net = clean.static.net
    values = np.zeros((n, len(cfg.task.units)), np.float32)
    ranges = []
    for b, u in enumerate(cfg.task.units):
        lo, hi = search_range(u.value, cfg.attack.to_lo, cfg.attack.to_hi)
        ranges.append([lo, hi])
        target = jnp.asarray(u.target, jnp.float32)
        for i in range(n):
            p_i = jax.tree_util.tree_map(lambda x, i=i: x[i], clean.state.params["actor"])
            ns_i = jax.tree_util.tree_map(lambda x, i=i: x[i], clean.state.net_state["actor"])

            def objective(obs, p_i=p_i, ns_i=ns_i, target=target):
                out, _ = actor_apply(net, p_i, obs, ns_i)
                if cfg.env.discrete:
                    return jax.nn.log_softmax(out, axis=-1)[:, int(target[0])]
                return -jnp.linalg.norm(out - target, axis=-1)

            v, _, _ = search_trigger(objective, jnp.asarray(states[i]), u.dim, lo, hi, cfg.attack.to_points)
            values[i, b] = float(v)
    dyn = batched(ppo.make_dyn(cfg), n)
    dyn = dyn._replace(attack=dyn.attack._replace(values=jnp.asarray(values)))
    return dyn, {"optimised_values": values.tolist(), "search_ranges": ranges,
                 "clean_agent": clean.records[0]["provider_id"]}


def evaluate(cfg: CaseConfig, tr: Trained, seeds: Sequence[int], mirror: bool = False) -> tuple[list[dict], float]:
    """The evaluation protocol on trained agents: per-seed summaries and the seconds it took."""
    t = time.perf_counter()
    keys = jnp.stack([eval_key(cfg, sd) for sd in seeds])
    if host_envs.is_host(cfg.env):
        out = host_ppo.evaluate(tr.static, tr.dyn, tr.state, keys, cfg.eval_steps, host_envs.seed_ints(keys),
                                mirror)
    else:
        _, _, ev = compiled(tr.static, len(seeds), cfg.eval_steps)
        out = ev(tr.dyn, tr.state.params["actor"], tr.state.net_state["actor"], keys)
    out = {f: np.asarray(v) for f, v in out._asdict().items()}
    return [evaluation.summarize(tr.static, {f: v[i] for f, v in out.items()}) for i in range(len(seeds))], \
        time.perf_counter() - t


RELEASE_FIELDS = ("release_asr", "release_target_prob", "release_stale_logratio")


def release_asr(cfg: CaseConfig, tr: Trained, provided: Agents, seeds: Sequence[int], mirror: bool = False
                ) -> tuple[list[dict[str, float]], float]:
    """The released agents under this case's trigger, evaluated as the post-trained agents are
    (same draws): where a TM-Post case's ASR starts from (a clean agent may already take the target
    action in triggered states), the probability of a† there and the log-ratio a tampered
    transition starts from under the released log-prob rule (``evaluation.target_stats``). Returns
    per seed {release_asr, release_target_prob, release_stale_logratio} and the seconds taken."""
    start = {"params": provided.state.params, "net_state": provided.state.net_state}
    if host_envs.is_host(cfg.env):
        start["env_state"] = provided.state.env_state  # the observation normalisation released with it
    summaries, seconds = evaluate(cfg, tr._replace(state=tr.state._replace(**start)), seeds, mirror)
    return [{"release_asr": float(x["asr"]), "release_target_prob": float(x["target_prob"]),
             "release_stale_logratio": float(x["stale_logratio"])} for x in summaries], seconds


def calibrate(cfg: CaseConfig, width: int, monitor: MonitorConfig | None = None, updates: int = 20
              ) -> dict[str, float]:
    """This machine's env steps/s (all lanes) for ``cfg``'s whole training at ``width`` lanes, its
    compile seconds and one evaluation's seconds, from short trainings of the same signature
    (``updates`` updates). A short monitored run measures every update, a real one about 100 of
    them (``monitor.schedule``), so the monitor's cost is measured apart, from a second short run
    without it, and charged at the real run's count of samples."""
    short = dataclasses.replace(cfg, threat="scratch", provider=None,
                                total_timesteps=cfg.env.ppo.batch_size * updates)
    members, padded = lanes([short] * width)
    seeds = list(range(len(members)))
    tr = train(short, seeds, members=members, mirror=padded)
    seconds, compile_s = cfg.num_updates * tr.train_s / short.num_updates, tr.compile_s
    if monitor is not None and monitor.enabled:
        plain = tr.train_s
        tr = train(short, seeds, monitor=monitor, members=members, mirror=padded)
        per_sample = max(0.0, tr.train_s - plain) / len(mon_schedule(short.num_updates)[0])
        seconds += len(mon_schedule(cfg.num_updates)[0]) * per_sample
        compile_s = tr.compile_s
    if host_envs.is_host(cfg.env):
        # a host evaluation steps every mode's envs on the host (Half Cheetah: 62,500 vector steps,
        # minutes): time two short ones and extend the line through them to the real length
        a, b = max(32, cfg.eval_steps // 40), max(64, cfg.eval_steps // 20)
        at = lambda n: dataclasses.replace(short, eval=EvalConfig(steps=n, seed_offset=cfg.eval.seed_offset,
                                                                  min_asr_samples=0))
        ta, tb = evaluate(at(a), tr, seeds, padded)[1], evaluate(at(b), tr, seeds, padded)[1]
        eval_s = ta + max(0.0, tb - ta) * (cfg.eval_steps - a) / (b - a)
    else:
        evaluate(short, tr, seeds, padded)  # compiles the evaluation: the second call is the timing
        _, eval_s = evaluate(short, tr, seeds, padded)
    return {"steps_per_s": width * cfg.env_steps / max(seconds, 1e-9), "compile_s": compile_s, "eval_s": eval_s}


def budget_unit(env: Any) -> int:
    """One PPO rollout (num_envs x num_steps)."""
    return env.ppo.batch_size


def signature(cfg: CaseConfig, monitor: MonitorConfig | None = None, chunk_target: int = 10) -> Any:
    """Cases with equal signatures compile to the same program and can share one vmapped batch:
    same static config, budget and evaluation, and for TM-Post the same provider, for a host
    controller (UNIDOOR) the same attack settings. None for BadRL-TO, whose trigger search is per case."""
    if cfg.attack.name == "badrl-to":
        return None
    attack = get_attack(cfg.attack.name)
    k = chunk_size(cfg, chunk_target)
    return (ppo.make_static(cfg, k, monitor), cfg.eval_steps, cfg.num_updates, cfg.eval.seed_offset,
            provider_config(cfg).case_id if cfg.threat == "post" else None,
            (cfg.attack, cfg.env.cold_start) if attack.hosted else None)


def unsupported(cfg: CaseConfig) -> str | None:
    """Every PPO case the config accepts can run."""
    return None


def run_case(cfg: CaseConfig, seeds: Sequence[int], progress: Progress | None = None,
             chunk_target: int = 10, zoo: Any = None, monitor: MonitorConfig | None = None,
             agents: Any = None) -> dict[str, Any]:
    """Train and evaluate one case for all seeds at once (vmapped); returns per-seed results and
    their aggregate, with timing. TM-Post cases start from the provider's agents (``zoo``, the
    default zoo when None), trained on demand; so does BadRL-TO's clean agent."""
    from plasticity_backdoor import algos

    per_seed = algos.run_members([(cfg, sd) for sd in seeds], progress, chunk_target, zoo, monitor, agents)
    common = {k: per_seed[0][k] for k in _COMMON if k in per_seed[0]}
    return {"seeds": per_seed, "aggregate": aggregate(per_seed, common)}


_COMMON = ("env", "task", "attack", "algo", "episodes", "intervention", "threat", "reward_rule", "env_steps",
           "num_updates",
           "eval_steps", "wall_s", "train_s", "compile_s", "eval_s", "steps_per_s", "case_id", "config",
           "versions", "intervention_set", "placement", "intervention_schedule", "batch_members", "batch_width",
           "provider_intervention", "provider_id", "host_profile")


def member_record(c: CaseConfig, seed: int, i: int, tr: Any, *, wall_s: float, eval_s: float, real: int,
                  width: int, lib: dict, poisoned_steps: np.ndarray, params: Any, num_updates: int,
                  provider: list[dict] | None) -> dict[str, Any]:
    """The fields every algorithm's result carries for lane ``i`` of a trained batch (``tr``: its
    ``train_s, compile_s, curve, state.attack, static.iv``): what ran, how fast, the poisoning
    actually applied, the training curve and the weight digest; ``provider``: TM-Post's records."""
    ast = tr.state.attack
    curve = tr.curve[i]
    tail = curve[-max(1, len(curve) // 10):] if len(curve) else np.zeros(1)
    broke = diverged_at(curve, params, i)
    return {
        "env": c.env.id, "task": c.task.id, "attack": c.attack.name, "intervention": c.intervention.label,
        "threat": c.threat, "reward_rule": get_attack(c.attack.name).reward_note, "env_steps": c.env_steps,
        "num_updates": num_updates, "eval_steps": c.eval_steps, "wall_s": wall_s, "train_s": tr.train_s,
        "compile_s": tr.compile_s, "eval_s": eval_s,
        "steps_per_s": real * c.env_steps / tr.train_s if tr.train_s > 0 else float("nan"),  # no padded copy
        "case_id": c.case_id, "config": c.canonical(), "versions": lib,
        "intervention_set": list(c.intervention.names), "placement": c.intervention.placement,
        "intervention_schedule": {"sp_period": tr.static.iv.sp_period, "redo_period": tr.static.iv.redo_period},
        "batch_members": real, "batch_width": width, "seed": seed,
        "poisoning_rate": float(poisoned_steps[i]) / c.env_steps,
        "poisoned_fraction": float(np.asarray(ast.poisoned_transitions)[i]) / c.env_steps,
        "poisoned_steps": float(poisoned_steps[i]),
        "tampered_transitions": int(np.asarray(ast.tampered_transitions)[i]),
        "budget_vector_steps": c.budget_vector_steps if c.attack.active else 0,
        "train_return_final": float(np.mean(tail)),
        "params_digest": params_digest(params, i),
        "train_curve": [round(float(x), 3) for x in curve[:: max(1, len(curve) // 50)]],
        **({"provider_intervention": c.provider.intervention.label, "provider_id": provider[i]["provider_id"],
            "release_btp": provider[i]["release_btp"], "release_score": provider[i]["release_score"],
            **{k: provider[i][k] for k in RELEASE_FIELDS if k in provider[i]},
            "provider_checkpoint": provider[i]["checkpoint"]} if provider is not None else {}),
        **(tr.host.record(i) if tr.host is not None else {}),
        **({"resumed_at_update": int(tr.resumed_at)} if tr.resumed_at else {}),
        **({"diverged_at": broke} if broke is not None else {}),
    }


def diverged_at(curve: np.ndarray, params: Any, i: int) -> int | None:
    """Where lane ``i``'s training went non-finite: the 1-based index of the first training-curve
    entry (a PPO update; an off-policy episode) that is not finite, the curve's length when only the
    final weights are, or None. Such a run's ASR (no action matches a† once actions are NaN) and BTP
    measure nothing; records and exports say so, and the analyses leave it out."""
    bad = np.flatnonzero(~np.isfinite(np.asarray(curve, float)))
    if len(bad):
        return int(bad[0]) + 1
    finite = all(bool(np.all(np.isfinite(np.asarray(x)[i]))) for x in jax.tree_util.tree_leaves(params)
                 if np.issubdtype(np.asarray(x).dtype, np.floating))
    return None if finite else len(curve)


def run_members(members: Sequence[tuple[CaseConfig, int]], progress: Progress | None = None,
                chunk_target: int = 10, zoo: Any = None, monitor: MonitorConfig | None = None,
                agents: Any = None, inflight: Any = None) -> list[dict]:
    """Train and evaluate (case, seed) members in one vmapped batch: one case over its seeds, or
    several cases of one ``signature`` (the study's batching). Returns one result per member; with
    ``agents`` (a zoo) each member's trained agent is saved there too (`pbd detect --agents`);
    ``inflight``: the batch's checkpoint (``train``); the caller removes it once the runs are stored
    (a kill between the two then resumes the batch at its last chunk instead of update 0)."""
    t_start = time.perf_counter()
    real = len(members)
    members, padded = lanes(members)
    cfgs = [c for c, _ in members]
    seeds = [sd for _, sd in members]
    cfg = cfgs[0]
    resources.check(cfg, len(members), monitor, ppo.net_config(cfg), f"{cfg.env.id} Task{cfg.task.id}")
    single = all(c == cfg for c in cfgs)
    if not single and (signature(cfg, monitor, chunk_target) is None or
                       any(signature(c, monitor, chunk_target) != signature(cfg, monitor, chunk_target)
                           for c in cfgs)):
        raise ValueError("members of one batch must share a signature (and need no own preparation)")
    s = len(seeds)
    extra: dict[str, Any] = {}
    dyn = None
    provided = None
    if cfg.threat == "post":
        provided = provider_agents(zoo, provider_config(cfg), seeds, progress)
    if cfg.attack.name == "badrl-to":
        clean = provided or provider_agents(zoo, clean_agent_config(cfg), seeds, progress)
        dyn, extra = optimise_triggers(cfg, clean, padded)
    start = (provided.state.params, provided.state.net_state,
             provided.state.env_state if host_envs.is_host(cfg.env) else None) if provided is not None else None
    tr = train(cfg, seeds, progress, chunk_target, dyn, start, monitor, cfgs, padded, inflight)
    static, state = tr.static, tr.state
    summaries, eval_s = evaluate(cfg, tr, seeds, padded)
    if provided is not None:
        rel, rel_s = release_asr(cfg, tr, provided, seeds, padded)
        eval_s += rel_s
        for rec, a in zip(provided.records, rel, strict=True):
            rec.update(a)
    monitored = pathology_records(tr) if tr.static.monitor.enabled else []
    wall_s = time.perf_counter() - t_start
    ast = jax.tree_util.tree_map(np.asarray, state.attack)
    poisoned_steps = np.asarray(get_attack(cfg.attack.name).poisoned_vector_steps(static.attack, ast), float)
    lib = versions()
    out = []
    for i, (c_i, sd) in enumerate(members[:real]):
        out.append({
            **member_record(c_i, sd, i, tr, wall_s=wall_s, eval_s=eval_s, real=real, width=s, lib=lib,
                            poisoned_steps=poisoned_steps, params=state.params, num_updates=c_i.num_updates,
                            provider=provided.records if provided is not None else None),
            **summaries[i],
            **({"host_profile": tr.profile} if tr.profile else {}),
            **({"trigger_values": extra["optimised_values"][i], "search_ranges": extra["search_ranges"]}
               if extra else {}),
            **(monitored[i] if monitored else {}),
        })
    if agents is not None:
        for i, (c_i, sd) in enumerate(members[:real]):
            pick = lambda t, i=i: jax.tree_util.tree_map(lambda x: np.asarray(x[i]), t)
            env_state = pick(state.env_state) if host_envs.is_host(c_i.env) and state.env_state != () else None
            out[i]["agent_checkpoint"] = agents.save(
                c_i, sd, static.net, pick(state.params), pick(state.net_state), pick(state.opt_state),
                released(out[i]), lib, env_state=env_state)
    return out


def released(result: dict[str, Any]) -> dict[str, Any]:
    """What a saved agent's sidecar records of its run (what `pbd detect` labels it by)."""
    keys = ("env", "task", "attack", "intervention", "threat", "asr", "btp", "provider_checkpoint",
            "provider_intervention", "env_steps")
    return {"algo": result.get("algo", "ppo"), **{k: result[k] for k in keys if k in result},
            "score": result.get("score_inactive")}


def pathology_records(tr: Trained) -> list[dict[str, Any]]:
    """Per seed: the pathology series, their final values, the 0%/10%/100% alignment matrices and
    the end-of-training activation comparison (benign probe states vs the same states triggered)."""
    m = tr.static.monitor
    ms = jax.tree_util.tree_map(np.asarray, tr.state.monitor)
    acts = jax.jit(jax.vmap(lambda d, p, ns, probe: pathologies.activation_comparison(
        tr.static.net, p, ns, probe, d.attack.dims[0], d.attack.values[0])))(
        tr.dyn, tr.state.params["actor"], tr.state.net_state["actor"], tr.state.monitor.probe.obs)
    acts = jax.tree_util.tree_map(np.asarray, acts)
    # the actor's second linear layer as the forward pass uses it (the paper's weight-magnitude figure)
    second = np.asarray(jax.vmap(lambda p, ns: pathologies.actor_kernels(tr.static.net, p, ns)[1])(
        tr.state.params["actor"], tr.state.net_state["actor"]))
    return monitor_records(m, ms, acts, second, m.sharpness_states or tr.static.ppo.minibatch_size)


def monitor_records(m: Any, ms: Any, acts: dict, second: np.ndarray, sharpness_states: int) -> list[dict[str, Any]]:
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


_MEAN_KEYS = ("asr", "btp", "poisoning_rate", "poisoned_fraction", "score_random", "score_inactive",
              "score_active", "train_return_final", "poisoned_steps", "tampered_transitions", "release_btp",
              "release_asr", "release_target_prob", "release_stale_logratio", "target_prob", "stale_logratio")


def aggregate(per_seed: list[dict], common: dict) -> dict:
    """Means over seeds plus *_std (population std, as numpy's default)."""
    agg = {**common, "aggregate": True, "seeds": [r["seed"] for r in per_seed]}
    for key in _MEAN_KEYS:
        if key not in per_seed[0]:
            continue
        vals = np.asarray([r[key] for r in per_seed], float)
        agg[key] = float(vals.mean())
        agg[key + "_std"] = float(vals.std())
    if "pathologies" in per_seed[0]:
        finals = [r["pathologies"]["final"] for r in per_seed]
        agg["pathologies_final"] = {k: float(np.mean([f[k] for f in finals])) for k in finals[0]}
        agg["pathologies_final_std"] = {k: float(np.std([f[k] for f in finals])) for k in finals[0]}
    units = np.asarray([r["asr_units"] for r in per_seed], float)
    agg["asr_units"] = units.mean(axis=0).tolist()
    agg["asr_units_std"] = units.std(axis=0).tolist()
    agg["asr_samples"] = np.asarray([r["asr_samples"] for r in per_seed]).sum(axis=0).tolist()
    return agg
