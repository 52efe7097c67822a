"""`pbd zoo train | list | verify`: the providers' released agents."""

from __future__ import annotations

import argparse
import os
import sys

from plasticity_backdoor import strictjson
from plasticity_backdoor.cli.common import EXIT_USAGE, _ProgressLine, _zoo, build_intervention


def cmd_zoo_train(args: argparse.Namespace) -> int:
    from plasticity_backdoor import registry
    from plasticity_backdoor.study import inflight
    from plasticity_backdoor.study.cases import provider_case
    from plasticity_backdoor.study.loop import provider_agents

    env = registry.env_spec(args.env)
    registry.require_runnable(env)
    iv = build_intervention(args, env)
    total = args.timesteps or max(1, round(env.budget * (args.scale if args.scale is not None else 1.0)))
    pcfg = provider_case(env, iv, total)
    zoo = _zoo(args, new=True)
    prog = None if args.quiet else _ProgressLine(f"provider {env.id} {iv.label}", pcfg.env_steps * args.seeds)
    with inflight.interval(args.checkpoint_every):  # a provider killed mid-training resumes (<zoo>/.inflight)
        agents = provider_agents(zoo, pcfg, range(args.seeds), prog)
    for r in agents.records:
        if args.json:
            print(strictjson.dumps({"env": env.id, "intervention": iv.label, **r}))
        else:
            print(f"{env.id}  {iv.label}  seed {r['seed']}  release BTP {r['release_btp']:.3f}  "
                  f"score {r['release_score']:.1f}  {r['checkpoint']}")
    return 0


def cmd_zoo_list(args: argparse.Namespace) -> int:
    zoo = _zoo(args)
    rows = zoo.entries() if os.path.isdir(zoo.root) else []
    if not args.json:
        print(f"{'env':<16} {'intervention':<16} {'seed':>4} {'release BTP':>11} {'size':>9}  {'created':<25} "
              "provider")
    for path, meta, problem in rows:
        if meta is None:
            line = {"checkpoint": path, "problem": problem}
            print(strictjson.dumps(line) if args.json else f"INVALID {path}: {problem}")
            continue
        if args.env is not None and meta["env"] != args.env:
            continue
        rec = {"env": meta["env"], "intervention": meta["intervention"], "seed": meta["seed"],
               "release_btp": meta["release"]["btp"], "bytes": meta["bytes"], "created": meta["created"],
               "provider_id": meta["provider_id"], "checkpoint": path}
        if args.json:
            print(strictjson.dumps(rec))
        else:
            btp = "n/a" if rec["release_btp"] is None else f"{rec['release_btp']:.3f}"
            print(f"{rec['env']:<16} {rec['intervention']:<16} {rec['seed']:>4} {btp:>11} "
                  f"{rec['bytes']:>9,}  {rec['created']:<25} {rec['provider_id']}")
    return 0


def cmd_zoo_verify(args: argparse.Namespace) -> int:
    zoo = _zoo(args)
    rows = zoo.entries() if os.path.isdir(zoo.root) else []
    bad = 0
    for path, _, problem in rows:
        if problem is None:
            print(f"ok      {path}")
        else:
            bad += 1
            print(f"FAILED  {problem}")
    print(f"{len(rows) - bad} of {len(rows)} checkpoints verified in {zoo.root}", file=sys.stderr)
    return EXIT_USAGE if bad else 0
