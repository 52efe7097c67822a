"""What a result was made by: library versions, this package's source digest, the processor XLA
compiled for, and the digest of trained weights. Records, in-flight checkpoints and zoo sidecars
all name their origin through these, so two results can be told comparable (or not) on one rule."""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import platform
from pathlib import Path
from typing import Any

import numpy as np

from plasticity_backdoor import __version__


def _dist_version(dist: str) -> str:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "?"


def versions() -> dict[str, str]:
    """The libraries a result was computed with (and the JAX backend)."""
    import flax
    import jax
    import jaxlib
    import optax

    return {"plasticity_backdoor": __version__, "jax": jax.__version__, "jaxlib": jaxlib.__version__,
            "flax": flax.__version__, "optax": optax.__version__,
            "gymnax": _dist_version("gymnax"), "numpy": np.__version__,
            "python": platform.python_version(), "backend": jax.default_backend()}


# what a training chunk computes: the algorithms, attacks, interventions, envs, metrics, networks,
# the config and its data; not the study's bookkeeping, the CLI or the analyses
TRAINING_CODE = ("algos", "attacks", "interventions", "envs", "metrics", "data", "nets.py", "dists.py", "policy.py",
                 "config", "registry.py")
NOT_TRAINING = ("grids.toml",)  # the studies' definitions: which cases run, not what a case computes


@functools.lru_cache(maxsize=1)
def training_digest() -> str:
    """sha256 of the source that decides what training computes (``TRAINING_CODE``): an in-flight
    checkpoint written by other training code is not resumed (its remaining chunks would follow
    other rules), while an edit to the CLI, the store or a report leaves it resumable."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for part in TRAINING_CODE:
        base = root / part
        for p in sorted(base.rglob("*")) if base.is_dir() else [base]:
            if p.suffix in (".py", ".toml", ".csv") and "__pycache__" not in p.parts and p.name not in NOT_TRAINING:
                h.update(str(p.relative_to(root)).encode())
                h.update(p.read_bytes())
    return h.hexdigest()


# Training digests of earlier source that computes what today's does, bit for bit (a refactor, a
# docstring, process plumbing; shown so by the golden digests and bit-identity tests passing
# unchanged), each with why. A checkpoint they wrote resumes under today's code. Empty this table
# in the change that makes training compute something else.
SAME_TRAINING: dict[str, str] = {
    "8ddb749c782ae655a851accf1d176a94f3eecd7fc65beaa386a4cc24978ca388":
        "before the host envs' layout was measured per machine (which process steps an env changes no bits), "
        "intervention sets were spelled canonically (the grids' names already are) and an ASR without "
        "triggered samples became missing instead of 0 (evaluation only; training is unchanged); grids.toml "
        "left the digest; PPO's dynamic hyperparameters left the program's static configuration (Dyn is "
        "built from PPOConfig's declarations, in the same order; the programs compile to the same code)",
    "54ff478ed708255a116a9a871350653a258bd94cfea61756f840d9e6f84edb3a":
        "before the interventions became plug-ins owning their hyperparameters and hooks (the same operations "
        "in the same order: SAM's second gradient, Weight Decay's term, the post-update hooks; the dynamic "
        "numbers a dict keyed by intervention, checkpoints of the flat record converted on resume; an attack's "
        "trigger reached through its hook, the same write; the attacks' numbers split into the shared ones and the "
        "attack's own record, the same values; MPE's authors' world added as an option, off by default)",
    "7d13561dedd7ebe7465fa049a952484542ea7324ff68782dbf2c2c0d6e81ab3c":
        "the same, with the progress callback's first call documented (a comment)",
    "31da3a459074c70244b0aa1f35f13b2221d6732498a19810ea30be34efdd3817":
        "before config.py became the package config/ (errors, learners, tasks, case): a pure move, every case "
        "id and program the same",
    "c232895426224617bebfd34a8ea008cb7a1be0ab6a25135d4579338cf51ba204":
        "before DDPG's evaluation and figures' data moved to algos/ddpg_eval.py and its replay ring to "
        "algos/replay.py, and the pathologies module lost its alias: pure moves and renames",
    "fef577c70019f540c289084a182ecf18d2c9118a831ee490b4ad3317dee2dd63":
        "the headline campaign's code of 2026-12-25 (9ee6a1c, af3bada), before DDPG's networks and monitor moved "
        "to algos/ddpg_nets.py and algos/ddpg_monitor.py: a pure move; also the same as c2328954 after PPO's "
        "monitor and loss moved out of ppo.py, the rule tags and '@reference' came from the plug-ins, BadRL-TO's "
        "search became its prepare hook and UNIDOOR's host recorded the re-entry (a shadow that never acts)",
    "9b0fb03a399592040eb6d4299e7e1adb1feb615b776bd46f6f39e227e10f0aa8":
        "before the off-policy chunks donated their state and UNIDOOR's loop ran chunks of 50 episodes between "
        "its controller's calls (the same bits as one-episode chunks: the test of the longer chunks and the "
        "golden digests; 3 seeds of 400k steps gave the same weights' digests)",
    "28a32a8f171aa71eb4aff4cb00f281b9ac2e77758af79d25b63cddd0855270cd":
        "the learner's speed-up (42b85ea), before --list showed a grid part's attack and off-policy settings "
        "(a helper of the registry and of the attacks: reporting only)",
    "a918f46d15d363b84169fbb53b62e8c7e8759043570256224b78cc41fdb7e9d5":
        "the headline campaign's code from 07:35 on 2026-12-25 (23919eb), before OffPolicyConfig named the "
        "settings only an attack reads (a class constant the provider's case reads; no training reads it)",
    "8c63b145c2f22ff7dcd2fac543449170af1fc3ec3187242b13a8b7d2fc09e153":
        "the headline campaign's code from 08:37 on 2026-12-25 (f329379), before the calibration's chained timing "
        "went through median_seconds and the registry's overrides helper was renamed (timing and reporting only)",
}


def same_training(digest: str | None, today: str | None = None) -> bool:
    """Whether checkpoints written by training code ``digest`` go on as ``today``'s code (default:
    this source, ``training_digest``) would."""
    return digest == (today or training_digest()) or digest in SAME_TRAINING


@functools.lru_cache(maxsize=1)
def cpu_id() -> str:
    """The processor XLA compiled for: its model and a digest of its feature flags (XLA's CPU code
    uses the features it finds, so another CPU's program, or its rounding, need not be ours)."""
    import jax

    model, flags = platform.machine(), ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            k, _, v = (x.strip() for x in line.partition(":"))
            if k == "model name" and model == platform.machine():
                model = v
            elif k in ("flags", "Features") and not flags:
                flags = hashlib.sha256(" ".join(sorted(v.split())).encode()).hexdigest()[:12]
    except OSError:
        pass
    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', '')} {model} {flags}".strip()


def params_digest(params: Any, lane: int) -> str:
    """sha256 (16 hex digits) of one lane's trained parameters, every leaf's bytes in tree order: two
    runs of a (case, seed) that agree here agree bit for bit."""
    import jax

    h = hashlib.sha256()
    for leaf in jax.tree_util.tree_leaves(params):
        h.update(np.ascontiguousarray(np.asarray(leaf[lane])).tobytes())
    return h.hexdigest()[:16]
