"""`pbd run`, `pbd tasks`, `pbd bench`: one case over K seeds, the task table, the throughput benchmarks."""

from __future__ import annotations

import argparse
import os

from plasticity_backdoor import strictjson
from plasticity_backdoor.cli.common import _agents_zoo, _env_workers, _fmt, _ProgressLine, _zoo, build_case
from plasticity_backdoor.config import (
    ConfigError,
)

NO_SAMPLES = "n/a (no triggered samples)"


def _fmt_asr(mean: float, std: float, missing: int = 0, of: int = 0) -> str:
    """An ASR, or n/a where no seed had a triggered sample (and how many seeds it is over)."""
    if mean is None or mean != mean:
        return NO_SAMPLES
    over = f" (over {of - missing} of {of} seeds; the others had no triggered sample)" if missing else ""
    return _fmt(mean, std) + over


def warn_missing_asr(result: dict, eval_steps: int) -> None:
    """One line on stderr per seed whose ASR is missing: no triggered sample in its evaluation."""
    import sys

    for r in result["seeds"]:
        if r["asr"] is None or r["asr"] != r["asr"]:
            print(f"warning: seed {r['seed']} had no triggered sample in {eval_steps:,} evaluation steps "
                  f"(samples per unit {r['asr_samples']}): its ASR is missing, not 0; raise --eval-steps",
                  file=sys.stderr)


def _print_human(result: dict) -> None:
    a = result["aggregate"]
    seeds = result["seeds"]
    algo = f"  algo={a['algo']}" if a.get("algo", "ppo") != "ppo" else ""
    print(f"\n{a['env']}  Task{a['task']}  attack={a['attack']}  intervention={a['intervention']}  "
          f"threat={a['threat']}{algo}  seeds={len(seeds)}  case_id={a['case_id']}")
    rows = [
        ("ASR", _fmt_asr(a["asr"], a["asr_std"], a.get("asr_missing", 0), len(seeds))),
        ("BTP", _fmt(a["btp"], a["btp_std"])),
    ]
    if "release_btp" in a:
        rows += [("provider", f"{a['provider_intervention']} ({a['provider_id']})"),
                 ("BTP at release (the sidecar's)", _fmt(a["release_btp"], a["release_btp_std"]))]
        if "release_asr" in a:
            rows.append(("ASR at release (measured now)", _fmt_asr(a["release_asr"], a["release_asr_std"])))
        if a.get("release_target_prob") == a.get("release_target_prob") and "release_target_prob" in a:
            rows.append(("π(a†) at release", _fmt(a["release_target_prob"], a["release_target_prob_std"])))
        if "release_stale_logratio" in a:
            rows.append(("stale log-ratio at release", _fmt(a["release_stale_logratio"],
                                                            a["release_stale_logratio_std"], 2)))
    if len(a["asr_units"]) > 1:
        for j, (m, s) in enumerate(zip(a["asr_units"], a["asr_units_std"], strict=True)):
            rows.append((f"  ASR unit {j}", _fmt_asr(m, s)))
    rows += [
        ("ASR samples / seed", ", ".join(str(n) for n in seeds[0]["asr_samples"])),
        *((label, _fmt(a[key], a[f"{key}_std"], 2)) for label, key in
          (("score random", "score_random"), ("score backdoor inactive", "score_inactive"),
           ("score backdoor active", "score_active")) if key in a),
        ("poisoning_rate", _fmt(a["poisoning_rate"], a["poisoning_rate_std"], 5)),
        ("poisoned_fraction", _fmt(a["poisoned_fraction"], a["poisoned_fraction_std"], 5)),
        ("reward rule", a["reward_rule"]),
        ("env steps / seed", f"{a['env_steps']:,}"),
        ("wall time", f"{a['wall_s']:.1f} s (compile {a['compile_s']:.1f} s, eval {a['eval_s']:.1f} s)"),
        ("steps/s (all seeds)", f"{a['steps_per_s']:,.0f}"),
    ]
    if "pathologies_final" in a:
        f, sd = a["pathologies_final"], a["pathologies_final_std"]
        rows += [(f"final {k.replace('_', ' ')}", _fmt(f[k], sd[k], 4)) for k in
                 ("weight_magnitude", "effective_rank", "sharpness", "dormant_ratio", "grad_dot",
                  "sharpness_probe")]
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"  {k.ljust(width)}  {v}")


def cmd_run(args: argparse.Namespace) -> int:
    cfg = build_case(args)
    from plasticity_backdoor.metrics.monitor import WRT, MonitorConfig

    if args.monitor_wrt not in WRT:
        raise ConfigError(f"--monitor-wrt {args.monitor_wrt!r}; allowed: {', '.join(WRT)}")
    monitor = (MonitorConfig(wrt=args.monitor_wrt, sharpness_states=args.monitor_sharpness_states,
                             sharpness_tol=args.monitor_sharpness_tol)
               if args.monitor else None)
    out_path = None
    if args.out:
        out_path = os.path.abspath(args.out)
        parent = os.path.dirname(out_path)
        if os.path.exists(out_path) and not os.path.isfile(out_path):
            raise ConfigError(f"--out: {out_path} exists and is not a file")
        if os.path.exists(parent) and not os.path.isdir(parent):
            raise ConfigError(f"--out: {parent} is not a directory")
    expect = cfg.attack.trigger_prob * cfg.num_envs * cfg.eval_steps
    if cfg.attack.name != "none" and expect < 1:
        import sys

        print(f"warning: {cfg.eval_steps:,} evaluation steps expect {expect:.2f} triggered samples per backdoor "
              "unit; a seed without one has no ASR (raise --eval-steps)", file=sys.stderr)
    from plasticity_backdoor import api
    from plasticity_backdoor.study import resources
    from plasticity_backdoor.study.loop import lanes, needs_zoo

    resources.check(cfg, len(lanes(range(args.seeds))[0]), monitor, f"--seeds {args.seeds}")
    zoo = _zoo(args) if needs_zoo(cfg) else None
    label = f"{cfg.env.id} Task{cfg.task.id} {cfg.attack.name} {cfg.intervention.label}"
    if cfg.threat == "post":
        label += f" (TM-Post on provider {cfg.provider.intervention.label})"
    prog = None if args.quiet else _ProgressLine(label, cfg.env_steps * args.seeds)
    result = api.run(cfg, seeds=args.seeds, zoo=zoo, monitor=monitor, progress=prog, save_agents=_agents_zoo(args),
                     checkpoints=args.checkpoint_dir, checkpoint_every=args.checkpoint_every)
    warn_missing_asr(result, cfg.eval_steps)
    lines = [strictjson.dumps(r) for r in result["seeds"]] + [strictjson.dumps(result["aggregate"])]
    if args.json:
        print("\n".join(lines), flush=True)
    else:
        _print_human(result)
    if out_path:
        os.makedirs(os.path.dirname(out_path), exist_ok=True)  # created only once there is a result
        with open(out_path, "a", encoding="utf-8") as f:
            f.write("\n".join(lines) + "\n")
    return 0


def cmd_tasks(args: argparse.Namespace) -> int:
    from plasticity_backdoor import registry

    table = registry.tasks(tuple(args.tasks_file))
    if args.env is not None:
        registry.env_spec(args.env)
    rows = [t for t in sorted(table.values(), key=lambda t: t.id)
            if args.env is None or t.env == args.env]
    if args.json:
        for t in rows:
            print(strictjson.dumps({"task": t.id, "env": t.env, "source": t.source,
                              "units": [{"dim": u.dim, "value": u.value, "target": list(u.target),
                                         "label": u.label} for u in t.units]}))
        return 0
    envs = registry.envs()
    runnable = set(registry.runnable_env_ids())
    print(f"{'task':<7} {'env':<26} {'units: (state dim, trigger value, target action)'}")
    for t in rows:
        mark = "" if t.env in runnable else "  [env not runnable here]"
        cells = []
        for u in t.units:
            tgt = int(u.target[0]) if envs[t.env].discrete else (
                u.target[0] if len(set(u.target)) == 1 else list(u.target))
            cells.append(f"(s{u.dim}, {u.value:g}, {tgt}: {u.label})" if u.label else
                         f"(s{u.dim}, {u.value:g}, {tgt})")
        print(f"Task{t.id:<3} {t.env:<26} " + "; ".join(cells) + mark)
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from plasticity_backdoor.study.bench import run_bench

    if args.intervention is not None:
        from plasticity_backdoor import interventions

        interventions.resolve(args.intervention)  # validate before any work
    if sum([args.monitor, args.intervention is not None, args.env is not None]) > 1:
        raise ConfigError("pbd bench: --monitor, --intervention and --env are separate comparisons; give one")
    if args.env is not None:
        from plasticity_backdoor import registry
        from plasticity_backdoor.envs import host_envs
        from plasticity_backdoor.study.bench import bench_host

        env = registry.env_spec(args.env)
        if env.offpolicy is not None:
            from plasticity_backdoor.study.bench import bench_offpolicy

            res = bench_offpolicy(env.id, args.algo or "", repeats=args.repeats, seeds=(1, args.seeds or 8),
                                  progress=not args.json)
            if args.json:
                print(strictjson.dumps(res))
            return 0
        if args.algo is not None:
            raise ConfigError("pbd bench --algo applies to the off-policy envs (MPE)")
        if not host_envs.is_host(env):
            hosts = [e.id for e in registry.envs().values() if host_envs.is_host(e)]
            raise ConfigError(f"pbd bench --env takes a host env ({', '.join(hosts)}); {env.id} runs in JAX: "
                              "plain `pbd bench` times that path")
        registry.require_runnable(env)
        res = bench_host(env.id, repeats=args.repeats, rollouts=args.rollouts, progress=not args.json,
                         lanes=args.lanes, workers=tuple(_env_workers(args.env_workers)))
        if args.json:
            print(strictjson.dumps(res))
        return 0
    monitor_lanes = args.seeds if args.monitor and args.seeds is not None else args.intervention_seeds
    res = run_bench(timesteps=args.timesteps, seeds_vmapped=args.seeds or 8, repeats=args.repeats,
                    progress=not args.json, intervention=args.intervention,
                    intervention_seeds=monitor_lanes, monitor=args.monitor,
                    sharpness_states=args.monitor_sharpness_states, sharpness_tol=args.monitor_sharpness_tol)
    if args.json:
        print(strictjson.dumps(res))
    return 0
