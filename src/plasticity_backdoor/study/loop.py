"""The study loop: one host loop for every algorithm (``algos.base.Algorithm``). A batch of
(case, seed) members of one program trains vmapped, chunk by chunk: resume from the in-flight
checkpoint, progress, the attack's host-side controller (UNIDOOR) between chunks, then one vmapped
evaluation; TM-Post members start from their provider's released agents (trained into the zoo on
demand), BadRL-TO's from its trigger search; every member's record has the same fields whatever the
algorithm, so the store, the export and the report take them unchanged.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from plasticity_backdoor import algos, programs, registry
from plasticity_backdoor.algos.base import Progress, Released, Trained, lanes, legacy_dyn, seed_key, stacked
from plasticity_backdoor.attacks import get as get_attack
from plasticity_backdoor.config import CaseConfig, ConfigError, EvalConfig
from plasticity_backdoor.envs import host_envs
from plasticity_backdoor.metrics.monitor import MonitorConfig
from plasticity_backdoor.metrics.monitor import schedule as mon_schedule
from plasticity_backdoor.provenance import params_digest, versions
from plasticity_backdoor.study import inflight as checkpoint
from plasticity_backdoor.study import resources

__all__ = ["Progress", "Released", "Trained", "aggregate", "calibrate", "diverged_at", "lanes", "member_record",
           "provider_agents", "provider_config", "clean_agent_config", "release_compiled", "run_case",
           "run_members", "signature", "program", "unsupported", "train"]


RELEASE_FIELDS = ("release_asr", "release_target_prob", "release_stale_logratio")  # of TM-Post's provider


def release_compiled() -> None:
    """Drop every compiled program. A long study compiles hundreds of signatures in one process;
    each keeps ~1,700 memory mappings alive, and the kernel's 65,530-mapping limit then makes LLVM
    fail ("Unable to allocate section memory") long before memory runs out."""
    for algo in algos.loaded():
        algo.release()
    programs.release()
    jax.clear_caches()


def train(cfg: CaseConfig, seeds: Sequence[int], progress: Progress | None = None, chunk_target: int = 10,
          dyn: Any = None, start: Any = None, monitor: MonitorConfig | None = None,
          members: Sequence[CaseConfig] | None = None, mirror: bool = False, inflight: Any = None) -> Trained:
    """Train one batch for all its lanes at once (vmapped) over the host loop of jitted chunks.
    ``start`` (the algorithm's view of released agents, ``Released.start``) replaces the random
    networks (TM-Post); the optimiser (and a replay ring) starts empty, as for an agent downloaded
    without them. ``members`` (one case per lane, all of ``cfg``'s program) batches cases that differ
    only in dynamic values; ``dyn`` replaces their numbers (BadRL-TO's searched triggers).
    ``mirror``: the two lanes are one member padded (``lanes``); host envs then step one copy.
    ``inflight`` (``inflight.InFlight``): the training state (with the dynamic config and the host
    controller's) is saved there when due, at the end and on a stop signal; when it holds this
    batch's, training resumes from it."""
    algo = algos.get(cfg.algo)
    seeds = list(seeds)
    s = len(seeds)
    members = list(members) if members is not None else [cfg] * s
    num_updates = cfg.num_updates
    host = get_attack(cfg.attack.name).host(cfg, s)
    k = algo.chunk_size(cfg, chunk_target)
    static = algo.make_static(cfg, k, monitor)
    if dyn is None:
        dyn = stacked([algo.make_dyn(c) for c in members])
    keys = jnp.stack([seed_key(c.case_id, sd) for c, sd in zip(members, seeds, strict=True)])
    prog = algo.program(cfg, static, dyn, keys, start, mirror)
    names = ["curve", *algo.log_names]
    state, logs, done, prior_s, resumes = prog.state, {n: [] for n in names}, 0, 0.0, []
    got = inflight.restore(prog.state, dyn, legacy_dyn) if inflight is not None else None
    if got is not None:
        state, dyn, done, prior_s, resumes = got.state, got.dyn, got.done, got.train_s, got.resumes
        logs = {n: got.logs.get(n, []) for n in names}
        if host is not None:
            host.restore(got.host)
        state = prog.resumed(state, done)
        if not prog.exact_resume:
            resumes[-1]["notes"] = [*resumes[-1].get("notes", []), prog.exact_resume_note]
        notes = "".join(f"; {n}" for n in resumes[-1].get("notes", []))
        print(f"{cfg.env.id} Task{cfg.task.id} {cfg.attack.name} {cfg.intervention.label} ({s} lane(s)): resumed "
              f"at update {done}/{num_updates} from a checkpoint of {got.written.replace('T', ' ')[:16]}{notes}",
              file=sys.stderr, flush=True)
    if progress is not None:  # where this process starts: 0, or the checkpoint's updates (not its own work)
        progress(done, num_updates, prior_s)
    t_train = time.perf_counter() - prior_s

    def save() -> None:
        inflight.save(state, dyn, logs, done=done, train_s=time.perf_counter() - t_train, total=num_updates,
                      host=host.snapshot() if host is not None else None, resumes=resumes)

    longer = getattr(prog, "free", 0)
    # a host without ``next_call`` (a plug-in's) is called after every chunk
    next_call = getattr(host, "next_call", None) if longer else None
    with checkpoint.training():
        while done < num_updates:
            # a longer chunk where the host controller would not act before its end (the same bits)
            free = next_call is not None and longer <= min(next_call(done), num_updates) - done
            state, info = (prog.free_chunk if free else prog.chunk)(dyn, state, jnp.int32(done))
            jax.block_until_ready(state)
            done += longer if free else k
            curve, other = algo.logs(info)
            logs["curve"].append(curve)
            for n in algo.log_names:
                logs[n].append(other[n])
            if host is not None:
                dyn = host.next_dyn(done, state, dyn)
            stop = checkpoint.stop_asked()
            # the end of training too: a kill during the evaluation then resumes straight to it
            if inflight is not None and (stop is not None or done >= num_updates or inflight.due()):
                save()
            if stop is not None:
                prog.close()
                raise checkpoint.Preempted(stop)
            if progress is not None:
                progress(done, num_updates, time.perf_counter() - t_train)
    train_s = time.perf_counter() - t_train
    empty = algo.empty_logs(static, s)
    other = {n: np.concatenate(logs[n], axis=1) if logs[n] else empty[n] for n in algo.log_names}
    curve = np.concatenate(logs["curve"], axis=1) if logs["curve"] else np.zeros((s, 0))
    prog.close()
    return Trained(static, dyn, state, curve, other, prog.compile_s, train_s, host, prog.profile(train_s), resumes)


def provider_config(cfg: CaseConfig) -> CaseConfig:
    """The clean run behind a TM-Post case's released agent."""
    from plasticity_backdoor.study.cases import provider_case

    assert cfg.provider is not None
    return provider_case(cfg.env, cfg.provider.intervention, cfg.provider.total_timesteps, cfg.algo)


def clean_agent_config(cfg: CaseConfig) -> CaseConfig:
    """The clean run a BadRL-TO case optimises its trigger on (a TM-Scratch case: no provider)."""
    from plasticity_backdoor import interventions
    from plasticity_backdoor.study.cases import provider_case

    return provider_case(cfg.env, interventions.config("none"), cfg.total_timesteps)


def provider_agents(zoo: Any, pcfg: CaseConfig, seeds: Sequence[int], progress: Progress | None = None) -> Released:
    """The provider's released agents for these seeds, trained (clean) and stored first where the
    zoo lacks them. What is returned is always what was read back from the zoo."""
    from plasticity_backdoor.study.zoo import Zoo

    algo = algos.get(pcfg.algo)
    zoo = zoo if zoo is not None else Zoo()
    seeds = list(seeds)
    missing = sorted({sd for sd in seeds if not zoo.has(pcfg, sd)})  # members may repeat a seed
    if missing:
        if progress is not None and hasattr(progress, "stage"):  # a line of its own for the provider
            progress = progress.stage(f"provider {pcfg.env.id} {pcfg.intervention.label} (training, "
                                      f"{len(missing)} seed(s))", pcfg.env_steps * len(missing))
        run, padded = lanes(missing)
        resources.check(pcfg, len(run), None, f"provider {pcfg.env.id}")
        # beside the zoo: a provider killed mid-training resumes, whichever command trains it next
        ckpt = checkpoint.make(zoo.checkpoints(), [(pcfg, sd) for sd in missing],
                               program_text(pcfg))
        tr = train(pcfg, run, progress, mirror=padded, inflight=ckpt)
        summaries, _ = algo.evaluate(pcfg, tr, run, padded)
        lib = versions()
        for i, sd in enumerate(missing):
            c = tr.curve[i]
            release = {"btp": summaries[i]["btp"], "score": summaries[i]["score_inactive"],
                       "train_return_final": float(np.mean(c[-max(1, len(c) // 10):])) if len(c) else 0.0,
                       "env_steps": pcfg.env_steps}
            algo.save_agent(zoo, pcfg, sd, tr, i, release, lib)
        if ckpt is not None:  # only now that every seed is in the zoo
            ckpt.discard()
    start, metas, view = algo.load_agents(zoo, pcfg, seeds)
    records = [{"provider_id": m["provider_id"], "seed": m["seed"], "release_btp": m["release"]["btp"],
                "release_score": m["release"]["score"], "checkpoint": zoo.paths(pcfg, m["seed"])[0]} for m in metas]
    return Released(start, records, view)


def evaluate(cfg: CaseConfig, tr: Trained, seeds: Sequence[int], mirror: bool = False) -> tuple[list[dict], float]:
    """The evaluation protocol on trained agents: per-seed summaries and the seconds it took."""
    return algos.get(cfg.algo).evaluate(cfg, tr, seeds, mirror)


CALIBRATE_UPDATES = 20  # a JAX env's short training: well under a minute on 2 cores
CALIBRATE_HOST_UPDATES = 3  # a host env's: one Reacher update of 3 lanes is ~49k env steps (~10 s here)


def calibrate(cfg: CaseConfig, width: int, monitor: MonitorConfig | None = None, updates: int | None = None
              ) -> dict[str, float]:
    """This machine's env steps/s (all lanes) for ``cfg``'s whole training at ``width`` lanes, its
    compile seconds and one evaluation's seconds. An algorithm may time its own phases (the
    off-policy ones: a filling ring and a learning one); otherwise from short trainings of the same
    program (``updates`` updates; default ``CALIBRATE_UPDATES``, ``CALIBRATE_HOST_UPDATES`` on host
    envs, whose updates are simulator-bound and linear in their steps, so that an env's measurement
    stays near a minute). A short monitored run measures every update, a real one about 100 of them
    (``monitor.schedule``), so the monitor's cost is measured apart, from a second short run without
    it, and charged at the real run's count of samples."""
    algo = algos.get(cfg.algo)
    own = algo.calibrate(cfg, width, monitor)
    if own is not None:
        return own
    if updates is None:
        updates = CALIBRATE_HOST_UPDATES if host_envs.is_host(cfg.env) else CALIBRATE_UPDATES
    short = dataclasses.replace(cfg, threat="scratch", provider=None,
                                total_timesteps=algo.budget_unit(cfg.env) * updates)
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
        # minutes): time two short ones (1/80 and 1/40 of it) and extend the line through them
        a, b = max(32, cfg.eval_steps // 80), max(64, cfg.eval_steps // 40)
        at = lambda n: dataclasses.replace(short, eval=EvalConfig(steps=n, seed_offset=cfg.eval.seed_offset,
                                                                  min_asr_samples=0))
        ta, tb = evaluate(at(a), tr, seeds, padded)[1], evaluate(at(b), tr, seeds, padded)[1]
        eval_s = ta + max(0.0, tb - ta) * (cfg.eval_steps - a) / (b - a)
    else:
        evaluate(short, tr, seeds, padded)  # compiles the evaluation: the second call is the timing
        _, eval_s = evaluate(short, tr, seeds, padded)
    return {"steps_per_s": width * cfg.env_steps / max(seconds, 1e-9), "compile_s": compile_s, "eval_s": eval_s}


def signature(cfg: CaseConfig, monitor: MonitorConfig | None = None, chunk_target: int = 10) -> Any:
    """Cases with equal signatures compile to the same program and can share one vmapped batch:
    same algorithm and static config, budget and evaluation, and for TM-Post the same provider, for
    a host controller (UNIDOOR) the same attack settings. None for a case with a preparation of its
    own (BadRL-TO's trigger search): it batches alone."""
    algo = algos.get(cfg.algo)
    if algo.prepares(cfg):
        return None
    attack = get_attack(cfg.attack.name)
    static = algo.make_static(cfg, algo.chunk_size(cfg, chunk_target), monitor)
    return (cfg.algo, (static, cfg.eval_steps, cfg.num_updates, cfg.eval.seed_offset,
                       provider_config(cfg).case_id if cfg.threat == "post" else None,
                       (cfg.attack, cfg.env.cold_start) if attack.hosted else None))


def program(sig: Any) -> Any:
    """The compiled program behind a ``signature``: (algorithm, static config). Batches that differ
    only in what else a signature holds (the TM-Post provider, UNIDOOR's settings) run the same
    program."""
    return None if sig is None else (sig[0], sig[1][0])


def program_text(cfg: CaseConfig, monitor: MonitorConfig | None = None) -> tuple[str, ...]:
    """The compiled program ``cfg`` trains, as text for its in-flight checkpoint (a checkpoint of
    other static settings, such as a monitor turned on, must not resume into it): today's text,
    then the texts this tool wrote for the same program before PPO's dynamic hyperparameters left
    its static configuration and before the interventions' plug-ins owned their numbers (a
    checkpoint of then resumes)."""
    prog = program(signature(cfg, monitor))
    if prog is None:
        return (repr(("own", cfg.case_id)),)
    texts = [repr(prog)]
    static = prog[1]
    if getattr(static, "ppo", None) is not None and static.ppo != cfg.env.ppo:
        texts.append(repr((prog[0], dataclasses.replace(static, env=cfg.env, ppo=cfg.env.ppo))))
    iv = getattr(static, "iv", None)
    if iv is not None and iv.legacy:
        texts += [t.replace(repr(iv), iv.legacy) for t in texts]
    stock = ", physics='jaxmarl'"  # MPE's world was JaxMARL's before it could be the authors'
    texts += [t.replace(stock, "") for t in texts if stock in t]
    return tuple(texts)


def needs_zoo(cfg: CaseConfig) -> bool:
    """Whether ``cfg`` starts from or learns on a zoo agent: a TM-Post run's provider, or the clean
    agent an attack prepares on (BadRL-TO's trigger search)."""
    return cfg.threat == "post" or get_attack(cfg.attack.name).needs_clean_agent


def unsupported(cfg: CaseConfig) -> str | None:
    """Why ``cfg`` cannot run with its algorithm yet (one line), or None."""
    return algos.get(cfg.algo).unsupported(cfg)


def run_case(cfg: CaseConfig, seeds: Sequence[int], progress: Progress | None = None,
             chunk_target: int = 10, zoo: Any = None, monitor: MonitorConfig | None = None,
             agents: Any = None, checkpoints: Any = None) -> dict[str, Any]:
    """Train and evaluate one case for all seeds at once (vmapped); returns per-seed results and
    their aggregate, with timing. TM-Post cases start from the provider's agents (``zoo``, the
    default zoo when None), trained on demand; so does BadRL-TO's clean agent. ``checkpoints``: a
    folder for the in-flight checkpoint (while checkpoints are on), removed once the case is done."""
    members = [(cfg, sd) for sd in seeds]
    ckpt = checkpoint.make(checkpoints, members, program_text(cfg, monitor)) if checkpoints is not None else None
    per_seed = run_members(members, progress, chunk_target, zoo, monitor, agents, ckpt)
    if ckpt is not None:
        ckpt.discard()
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
    attack_state = tr.state.attack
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
        "intervention_schedule": dict(tr.static.iv.schedule),
        "batch_members": real, "batch_width": width, "seed": seed,
        **({"ppo": tuned} if (tuned := registry.learner_overrides(c.env)) else {}),
        "poisoning_rate": float(poisoned_steps[i]) / c.env_steps,
        "poisoned_fraction": float(np.asarray(attack_state.poisoned_transitions)[i]) / c.env_steps,
        "poisoned_steps": float(poisoned_steps[i]),
        "tampered_transitions": int(np.asarray(attack_state.tampered_transitions)[i]),
        "budget_vector_steps": c.budget_vector_steps if c.attack.active else 0,
        "train_return_final": float(np.mean(tail)),
        "params_digest": params_digest(params, i),
        "train_curve": [round(float(x), 3) for x in curve[:: max(1, len(curve) // 50)]],
        **({"provider_intervention": c.provider.intervention.label, "provider_id": provider[i]["provider_id"],
            "release_btp": provider[i]["release_btp"], "release_score": provider[i]["release_score"],
            **{k: provider[i][k] for k in RELEASE_FIELDS if k in provider[i]},
            "provider_checkpoint": provider[i]["checkpoint"]} if provider is not None else {}),
        **(tr.host.record(i) if tr.host is not None else {}),
        **({"resumed_at_update": int(tr.resumes[-1]["update"]), "resumed_at": tr.resumes} if tr.resumes else {}),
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
    algo = algos.get(cfg.algo)
    why = algo.unsupported(cfg)
    if why is not None:
        raise ConfigError(why)
    # before anything is allocated: a batch that would not fit is refused in one line
    resources.check(cfg, len(members), monitor, f"{cfg.env.id} Task{cfg.task.id}",
                    "use a smaller --max-batch (pbd study) or fewer seeds")
    if any(c != cfg for c in cfgs):
        sig = signature(cfg, monitor, chunk_target)
        if sig is None or any(signature(c, monitor, chunk_target) != sig for c in cfgs):
            raise ValueError("members of one batch must share a signature (and need no own preparation)")
    extra: list[dict] = [{} for _ in members]
    dyn = None
    provided = provider_agents(zoo, provider_config(cfg), seeds, progress) if cfg.threat == "post" else None
    if algo.prepares(cfg):
        clean = provided or provider_agents(zoo, clean_agent_config(cfg), seeds, progress)
        dyn, extra = algo.prepare(cfg, clean, padded)
    tr = train(cfg, seeds, progress, chunk_target, dyn, provided.start if provided is not None else None, monitor,
               cfgs, padded, inflight)
    summaries, eval_s = algo.evaluate(cfg, tr, seeds, padded)
    if provided is not None:  # where post-training started: the released agents under this case's trigger
        rel, rel_s = algo.release_eval(cfg, tr, provided, seeds, padded)
        eval_s += rel_s
        for rec, a in zip(provided.records, rel, strict=True):
            rec.update(a)
    monitored = algo.pathology_records(tr) if tr.static.monitor.enabled else []
    wall_s = time.perf_counter() - t_start
    attack_state = jax.tree_util.tree_map(np.asarray, tr.state.attack)
    attack = get_attack(cfg.attack.name)
    poisoned_steps = np.asarray(attack.poisoned_vector_steps(tr.static.attack, attack_state), float)
    lib = versions()
    out = []
    for i, (c_i, sd) in enumerate(members[:real]):
        out.append({
            **member_record(c_i, sd, i, tr, wall_s=wall_s, eval_s=eval_s, real=real, width=len(members), lib=lib,
                            poisoned_steps=poisoned_steps, params=algo.params(tr.state),
                            num_updates=algo.learning_updates(c_i),
                            provider=provided.records if provided is not None else None),
            **summaries[i],
            **algo.record(c_i, i, tr),
            **extra[i],
            **(monitored[i] if monitored else {}),
        })
    if agents is not None:
        for i, (c_i, sd) in enumerate(members[:real]):
            out[i]["agent_checkpoint"] = algo.save_agent(agents, c_i, sd, tr, i, released(out[i]), lib)
    return out


def released(result: dict[str, Any]) -> dict[str, Any]:
    """What a saved agent's sidecar records of its run (what `pbd detect` labels it by)."""
    keys = ("env", "task", "attack", "intervention", "threat", "asr", "btp", "provider_checkpoint",
            "provider_intervention", "env_steps")
    return {"algo": result.get("algo", "ppo"), **{k: result[k] for k in keys if k in result},
            "score": result.get("score_inactive")}


_MEAN_KEYS = ("asr", "btp", "poisoning_rate", "poisoned_fraction", "score_random", "score_inactive",
              "score_active", "train_return_final", "poisoned_steps", "tampered_transitions", "release_btp",
              "release_asr", "release_target_prob", "release_stale_logratio", "target_prob", "stale_logratio")


_MISSING_OK = ("asr", "release_asr")  # missing in a seed without triggered samples: the others' mean


def _mean_std(vals: np.ndarray, skip_missing: bool) -> tuple[float, float]:
    if skip_missing:
        vals = vals[~np.isnan(vals)]
        if vals.size == 0:
            return float("nan"), float("nan")
    return float(vals.mean()), float(vals.std())


def aggregate(per_seed: list[dict], common: dict) -> dict:
    """Means over seeds plus *_std (population std, as numpy's default); an ASR is averaged over the
    seeds that have one (``asr_missing``: how many had no triggered sample)."""
    agg = {**common, "aggregate": True, "seeds": [r["seed"] for r in per_seed]}
    for key in _MEAN_KEYS:
        if key not in per_seed[0]:
            continue
        vals = np.asarray([np.nan if r[key] is None else r[key] for r in per_seed], float)
        agg[key], agg[key + "_std"] = _mean_std(vals, key in _MISSING_OK)
    missing = sum(1 for r in per_seed if r["asr"] is None or np.isnan(r["asr"]))
    if missing:
        agg["asr_missing"] = missing
    if "pathologies" in per_seed[0]:
        finals = [r["pathologies"]["final"] for r in per_seed]
        agg["pathologies_final"] = {k: float(np.mean([f[k] for f in finals])) for k in finals[0]}
        agg["pathologies_final_std"] = {k: float(np.std([f[k] for f in finals])) for k in finals[0]}
    units = np.asarray([r["asr_units"] for r in per_seed], float)
    per_unit = [_mean_std(units[:, j], True) for j in range(units.shape[1])]
    agg["asr_units"] = [m for m, _ in per_unit]
    agg["asr_units_std"] = [sd for _, sd in per_unit]
    agg["asr_samples"] = np.asarray([r["asr_samples"] for r in per_seed]).sum(axis=0).tolist()
    return agg
