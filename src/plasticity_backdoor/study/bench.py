"""Throughput of the training loop (``pbd bench``): the full TrojDRL case on CartPole Task0 with
1 seed (as a run executes it: two lanes, see ``algos.base.lanes``; and one lane, for the padding's
cost) and with K seeds vmapped, and a bare PPO (attack none) through the same code, in one process.

Compilation is excluded (AOT before timing); each figure is the median of ``repeats`` timed runs.
"""

from __future__ import annotations

import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp

from plasticity_backdoor import registry
from plasticity_backdoor.algos import base, onpolicy, ppo
from plasticity_backdoor.config import AttackConfig, CaseConfig
from plasticity_backdoor.metrics.monitor import MonitorConfig


def prepare(cfg: CaseConfig, seeds: int, monitor: MonitorConfig | None = None, width: int | None = None):
    """A zero-argument timed run of the whole training (compiled first): returns its seconds. The
    program runs ``width`` lanes: by default as a run would (a lone seed padded to two lanes)."""
    seeds = width if width is not None else len(base.lanes(range(seeds))[0])
    k = base.updates_per_chunk(cfg.num_updates)
    static = ppo.make_static(cfg, k, monitor)
    dyn = base.batched(ppo.make_dyn(cfg), seeds)
    keys = jnp.stack([base.seed_key(cfg.case_id, s) for s in range(seeds)])
    init, chunk, _ = onpolicy.compiled(static, seeds, cfg.eval_steps)
    chunk_c = chunk.lower(dyn, init(dyn, keys), jnp.int32(0)).compile()

    def timed() -> float:
        state = init(dyn, keys)
        jax.block_until_ready(state)
        t = time.perf_counter()
        for i in range(cfg.num_updates // k):
            state, _ = chunk_c(dyn, state, jnp.int32(i * k))
        jax.block_until_ready(state)
        return time.perf_counter() - t

    return timed


def measure(cfg: CaseConfig, seeds: int, repeats: int, monitor: MonitorConfig | None = None,
            width: int | None = None) -> dict:
    """Env steps per second (the real seeds together; a padded lane is not counted) of the jitted
    training chunks (median of runs)."""
    timed = prepare(cfg, seeds, monitor, width)
    med = statistics.median(timed() for _ in range(repeats))
    return {"steps_per_s": seeds * cfg.env_steps / med, "seconds": med, "seeds": seeds}


def compare(cfgs: dict, seeds: int, repeats: int) -> dict[str, float]:
    """Median seconds of several variants timed in turn (A B A B ...), so that drift in the
    machine's speed falls on all of them alike."""
    runs = {name: prepare(cfg, seeds, mon) for name, (cfg, mon) in cfgs.items()}
    times: dict[str, list[float]] = {name: [] for name in runs}
    for _ in range(repeats):
        for name, timed in runs.items():
            times[name].append(timed())
    return {name: statistics.median(t) for name, t in times.items()}


def run_bench(timesteps: int | None = None, seeds_vmapped: int = 8, repeats: int = 3,
              progress: bool = True, intervention: str | None = None, intervention_seeds: int = 1,
              monitor: bool = False, sharpness_states: int = 0, sharpness_tol: float = 0.0) -> dict:
    env = registry.env_spec("CartPole-v1")
    task = registry.task(0)
    if monitor:  # the schedule's density depends on the number of updates: default to the real budget
        mc = MonitorConfig(sharpness_states=sharpness_states, sharpness_tol=sharpness_tol)
        return _bench_monitor(env, task, timesteps or env.budget, repeats, progress, intervention_seeds, mc)
    timesteps = timesteps or 300_000
    if intervention is not None:
        return _bench_intervention(env, task, intervention, timesteps, repeats, progress, intervention_seeds)
    troj = CaseConfig(env=env, task=task, attack=AttackConfig(name="trojdrl"), total_timesteps=timesteps)
    bare = CaseConfig(env=env, task=task, attack=AttackConfig(name="none"), total_timesteps=timesteps)
    out = {}
    for name, cfg, s, width in (("case", troj, 1, None), ("case_width1", troj, 1, 1), ("bare", bare, 1, None),
                                ("case_vmapped", troj, seeds_vmapped, None)):
        if progress:
            print(f"bench {name}: {s} seed(s) x {cfg.env_steps:,} steps ...", file=sys.stderr, flush=True)
        out[name] = measure(cfg, s, repeats if s == 1 else 1, width=width)  # K seeds: one (long) timed run
    res = {
        "env": env.id, "task": 0, "env_steps": troj.env_steps, "repeats": repeats,
        "case_steps_per_s": out["case"]["steps_per_s"],
        "case_width1_steps_per_s": out["case_width1"]["steps_per_s"],
        "bare_steps_per_s": out["bare"]["steps_per_s"],
        "ratio": out["case"]["steps_per_s"] / out["bare"]["steps_per_s"],
        "vmapped_seeds": seeds_vmapped,
        "vmapped_steps_per_s": out["case_vmapped"]["steps_per_s"],
        "vmapped_speedup": out["case_vmapped"]["steps_per_s"] / out["case"]["steps_per_s"],
        "backend": jax.default_backend(), "devices": len(jax.devices()),
    }
    if progress:
        print(f"TrojDRL case, 1 seed      : {res['case_steps_per_s']:>12,.0f} env steps/s (two lanes, as runs pad it)")
        print(f"  the same, one lane      : {res['case_width1_steps_per_s']:>12,.0f} env steps/s "
              f"(not bit-identical to wider batches)")
        print(f"bare PPO (attack none)    : {res['bare_steps_per_s']:>12,.0f} env steps/s")
        print(f"ratio case / bare         : {res['ratio']:>12.3f}")
        print(f"TrojDRL, {seeds_vmapped} seeds vmapped  : {res['vmapped_steps_per_s']:>12,.0f} env steps/s "
              f"({res['vmapped_speedup']:.2f}x one seed)")
    return res


def _bench_intervention(env, task, spec: str, timesteps: int, repeats: int, progress: bool,
                        seeds: int) -> dict:
    """The TrojDRL case with intervention ``spec`` vs with none, same process, ``seeds`` seeds
    vmapped (1 by default)."""
    from plasticity_backdoor import interventions

    iv = interventions.config(spec)
    base = CaseConfig(env=env, task=task, attack=AttackConfig(name="trojdrl"), total_timesteps=timesteps)
    case = CaseConfig(env=env, task=task, attack=AttackConfig(name="trojdrl"), intervention=iv,
                      total_timesteps=timesteps)
    if progress:
        print(f"bench none vs {iv.label}, interleaved: {seeds} seed(s) x {base.env_steps:,} steps x {repeats} ...",
              file=sys.stderr, flush=True)
    t = compare({"none": (base, None), "case": (case, None)}, seeds, repeats)
    none_sps, sps = seeds * base.env_steps / t["none"], seeds * case.env_steps / t["case"]
    res = {"env": env.id, "task": task.id, "env_steps": base.env_steps, "repeats": repeats,
           "intervention": iv.label, "set": list(iv.names), "seeds": seeds, "none_steps_per_s": none_sps,
           "intervention_steps_per_s": sps, "time_ratio": none_sps / sps,
           "backend": jax.default_backend()}
    if progress:
        print(f"TrojDRL, intervention none : {none_sps:>12,.0f} env steps/s")
        print(f"TrojDRL, {iv.label:<17} : {sps:>12,.0f} env steps/s")
        print(f"time ratio {iv.label} / none : {res['time_ratio']:.3f}x")
    return res


def _bench_monitor(env, task, timesteps: int, repeats: int, progress: bool, seeds: int,
                   mc: MonitorConfig) -> dict:
    """The TrojDRL case with pathology monitoring (default schedule) vs without, same process."""
    cfg = CaseConfig(env=env, task=task, attack=AttackConfig(name="trojdrl"), total_timesteps=timesteps)
    where = f"{mc.sharpness_states} states" if mc.sharpness_states else "the whole minibatch"
    if progress:
        print(f"bench monitor off/on, interleaved: {seeds} seed(s) x {cfg.env_steps:,} steps x {repeats}, "
              f"sharpness on {where}, tol {mc.sharpness_tol} ...", file=sys.stderr, flush=True)
    t = compare({"off": (cfg, None), "on": (cfg, mc)}, seeds, repeats)
    off, on = seeds * cfg.env_steps / t["off"], seeds * cfg.env_steps / t["on"]
    samples = len(ppo.make_static(cfg, 1, mc).monitor.slots)
    res = {"env": env.id, "task": task.id, "env_steps": cfg.env_steps, "updates": cfg.num_updates,
           "monitor_samples": samples, "repeats": repeats, "seeds": seeds, "off_steps_per_s": off,
           "on_steps_per_s": on, "cost": 1.0 - on / off, "sharpness_states": mc.sharpness_states,
           "sharpness_tol": mc.sharpness_tol, "backend": jax.default_backend()}
    if progress:
        print(f"TrojDRL, monitor off : {off:>12,.0f} env steps/s")
        print(f"TrojDRL, monitor on  : {on:>12,.0f} env steps/s ({samples} samples over {cfg.num_updates} updates, "
              f"sharpness on {where}, tol {mc.sharpness_tol})")
        print(f"cost                 : {100 * res['cost']:.1f}% of steps/s")
    return res


def bench_host(env_id: str, repeats: int = 3, rollouts: int = 2, progress: bool = True, lanes: int = 1,
               workers: tuple[int | None, ...] = (1, None)) -> dict:
    """Host env throughput at the env's own N per lane (8 for most host envs), ``lanes`` seeds
    vmapped: the raw Gymnasium vector env of all lanes' envs stepped with random actions in this
    process vs PPO's rollout collection (the jitted agent call per vector step, attack included)
    and the whole case (rollout + update), with the envs in each of ``workers`` env processes
    (0: in the trainer's process; None: the layout a run takes here, ``host_layout``), all
    interleaved over ``repeats``."""
    import gymnasium as gym

    from plasticity_backdoor import attacks
    from plasticity_backdoor.algos import host_layout, host_ppo
    from plasticity_backdoor.envs import host_envs

    env = registry.env_spec(env_id)
    host_envs.require(env)
    task = next(t for t in sorted(registry.tasks().values(), key=lambda t: t.id)
                if t.env in (env.id, env.alternative_to))
    n, t_steps = env.ppo.num_envs, env.ppo.num_steps
    cfg = CaseConfig(env=env, task=task, attack=attacks.make_config("trojdrl", env),
                     total_timesteps=rollouts * env.ppo.batch_size)
    static = ppo.make_static(cfg, 1)
    dyn = base.batched(ppo.make_dyn(cfg), lanes)
    keys = jnp.stack([base.seed_key(cfg.case_id, s) for s in range(lanes)])
    counts = list(dict.fromkeys(None if w is None else min(w, n * lanes) for w in workers))
    runs, default = {}, None
    for w in counts:
        run = host_ppo.Runner(static, keys, workers=w)
        state = run.init(dyn, keys)
        run.compile(dyn, state)
        if w is None:  # the layout a run takes here (forced, cached or measured just now)
            default = run.workers
            if default in counts:
                run.close()
                continue
        runs[run.workers] = [run, state, [], []]
    raw_env = gym.vector.SyncVectorEnv([host_envs._make_one(env.id, env.family, env.max_episode_steps)
                                        for _ in range(n * lanes)], autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    raw_env.reset(seed=list(range(n * lanes)))
    space = raw_env.action_space
    space.seed(0)
    actions = [space.sample() for _ in range(t_steps)]
    if progress:
        print(f"bench {env.id}: raw vector env vs rollout vs case, {lanes} lane(s) x {n} envs x {t_steps} steps x "
              f"{rollouts} rollouts x {repeats}, layouts {', '.join(host_layout.label(w) for w in runs)} ...",
              file=sys.stderr, flush=True)
    raw_t = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(rollouts):
            for a in actions:
                raw_env.step(a)
        raw_t.append(time.perf_counter() - t)
        for entry in runs.values():
            run, state = entry[0], entry[1]
            before = run.clock.get("rollout_s", 0.0)
            t = time.perf_counter()
            for u in range(rollouts):
                state, _ = run.chunk(dyn, state, u)
            entry[1] = state
            entry[3].append(time.perf_counter() - t)
            entry[2].append(run.clock["rollout_s"] - before)
    raw_env.close()
    steps = lanes * rollouts * env.ppo.batch_size
    raw_sps = steps / statistics.median(raw_t)
    by = {}
    for w, (run, _, roll_t, case_t) in runs.items():
        profile = run.profile(sum(case_t))
        run.close()
        roll_sps = steps / statistics.median(roll_t)
        by[w] = {"rollout_steps_per_s": roll_sps, "rollout_ratio": roll_sps / raw_sps,
                 "case_steps_per_s": steps / statistics.median(case_t), "profile_s": profile}
    main = by.get(default, next(iter(by.values())))
    res = {"env": env.id, "task": task.id, "num_envs": n, "lanes": lanes, "num_steps": t_steps, "rollouts": rollouts,
           "repeats": repeats, "raw_env_steps_per_s": raw_sps, **{k: main[k] for k in main},
           "env_workers": default,
           "by_env_workers": {str(w): v for w, v in by.items()}, "cpus": os.cpu_count(),
           "backend": jax.default_backend()}
    if progress:
        print(f"raw Gymnasium vector env ({n * lanes} envs, this process) : {raw_sps:>10,.0f} env steps/s")
        for w, r in by.items():
            mark = " (the default here)" if w == default else ""
            print(f"{host_layout.label(w)}{mark}:")
            print(f"  PPO rollout collection (TrojDRL) : {r['rollout_steps_per_s']:>10,.0f} env steps/s "
                  f"({100 * r['rollout_ratio']:.0f}% of raw)")
            print(f"  whole case (rollout + update)    : {r['case_steps_per_s']:>10,.0f} env steps/s")
            print("  where the case's time went (s)   : " + ", ".join(f"{k} {v:.2f}"
                                                                     for k, v in r["profile_s"].items()))
    return res


def bench_offpolicy(env_id: str, algo: str = "", repeats: int = 3, episodes: int = 20, seeds: tuple[int, ...] = (1, 8),
                    progress: bool = True) -> dict:
    """DDPG / MADDPG on an MPE env (TrojDRL on the env's first task, paper settings): env steps/s of
    the collection phase (episodes while the replay ring fills), of the learning phase (an episode
    plus one update of every learner) and of the update alone, at 1 (two lanes, as a run) and K
    seeds vmapped; the whole 1M-step case's steps/s from the two phases; the ``mpe`` grid's ETA."""
    from plasticity_backdoor import algos, attacks
    from plasticity_backdoor.study import grid as grids
    from plasticity_backdoor.study import loop

    env = registry.env_spec(env_id)
    registry.require_runnable(env)
    algo = algo or env.algos[0]
    task = next(t for t in sorted(registry.tasks().values(), key=lambda t: t.id) if t.env == env.id)
    cfg = CaseConfig(env=env, task=task, attack=attacks.make_config("trojdrl", env), algo=algo,
                     total_timesteps=env.budget)
    out: dict = {"env": env.id, "algo": algo, "device": jax.devices()[0].device_kind, "by_seeds": {}}
    for s in seeds:
        row = algos.get(cfg.algo).calibrate(cfg, s, None, episodes, repeats)
        row["case_steps_per_s"] = row["steps_per_s"]
        out["by_seeds"][str(s)] = row
        update, case_s, compile_s = row["update_s"], row["case_s"], row["compile_s"]
        if progress:
            print(f"{env.id} {algo} x{s} seed(s): collection {row['collect_steps_per_s']:,.0f} env steps/s, learning "
                  f"{row['learn_steps_per_s']:,.0f} (update alone {update * 1e3:.1f} ms = {row['updates_per_s']:,.1f} "
                  f"updates/s per seed), a {env.budget:,}-step case {row['case_steps_per_s']:,.0f} env steps/s "
                  f"({case_s / 60:.1f} min), compile {compile_s:.0f} s", file=sys.stderr, flush=True)
    # the mpe grid at paper budget: its batches (a signature's seeds and tasks together) at the
    # widest measured rate, plus a compile each
    exp = grids.expand(grids.load("mpe"))
    widest = out["by_seeds"][str(max(seeds))]
    per_run = env.budget / (widest["case_steps_per_s"] / max(seeds))
    batches = len({loop.signature(c) for c in exp.cases})
    eta = len(exp.cases) * len(exp.seeds) * per_run / max(seeds) + batches * widest["compile_s"]
    out["mpe_grid"] = {"runs": exp.runs, "batches": batches, "eta_h": eta / 3600,
                       "note": f"at this env's and algo's rate ({max(seeds)} lanes per batch); TM-Post providers "
                               "and other envs/algos not timed separately"}
    if progress:
        print(f"mpe grid: {exp.runs} runs in {batches} batches, ETA {eta / 3600:.1f} h on this machine "
              f"({out['mpe_grid']['note']})", file=sys.stderr)
    return out
