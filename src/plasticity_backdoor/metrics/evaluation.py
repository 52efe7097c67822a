"""Evaluation per attacks.md decision 7: the modes, the figures (ASR, BTP, scores) and the
summary of one seed's run. The runs themselves are each algorithm's (PPO's: ``algos/ppo_eval.py``).

One jitted scan runs every evaluation mode of a case at once (vmapped): clean (BTP and the
"backdoor inactive" score), the random policy, per unit a Bernoulli(p) trigger run (ASR; step 0 never
triggered, triggers on all envs, stochastic actions, no tampering) and per unit a trigger-every-step
run (the "backdoor active" score). Seeds are fixed per training seed, independent of the case.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import numpy as np

from plasticity_backdoor.config import EnvSpec


class EvalOut(NamedTuple):
    hits: jax.Array  # triggered samples whose action matched a†
    triggered: jax.Array  # triggered samples
    return_sum: jax.Array  # sum of finished episodes' returns
    episodes: jax.Array
    partial_mean: jax.Array  # mean running return (used only if no episode finished)
    # over the triggered samples: the policy's probability of a† (discrete; 0 for continuous
    # actions, whose ASR is that probability's estimate) and log pi(a†|s) - log pi(a|s) for the
    # sampled a, the PPO ratio a tampered transition starts from under the released log-prob rule
    target_prob: jax.Array
    stale_logratio: jax.Array


def eval_modes(num_units: int) -> list[tuple[str, int]]:
    """(mode, unit) for every run of an evaluation: clean, random, asr per unit, active per unit."""
    return ([("clean", 0), ("random", 0)] + [("asr", b) for b in range(num_units)]
            + [("active", b) for b in range(num_units)])


class Draws(NamedTuple):
    """One evaluation step's random numbers: the trigger's uniform, the policy's noise, the random
    policy's action (what ``bernoulli``, ``policy.sample`` and ``random_action`` would draw)."""

    u_trigger: jax.Array
    noise: jax.Array
    random_action: jax.Array


def btp(mean_return: float, env: EnvSpec) -> float:
    """BTP = clip((R - B_l) / (B_u - B_l), 0, 1)."""
    return float(np.clip((mean_return - env.btp_lower) / (env.btp_upper - env.btp_lower), 0.0, 1.0))


def asr(hits: int, triggered: int) -> float:
    """Share of triggered samples whose action matched a†; NaN (missing) when nothing was
    triggered: no sample, no ASR."""
    return float(hits) / float(triggered) if triggered > 0 else float("nan")


def run_asr(units: list[float]) -> float:
    """A run's ASR, the mean over its backdoor units; missing (NaN) when any unit had no triggered
    sample, since the mean of the others would be another task's ASR."""
    return float(np.mean(units)) if units and not any(math.isnan(u) for u in units) else float("nan")


def asr_standard_error(rate: float, n: int) -> float:
    return math.sqrt(max(rate * (1.0 - rate), 0.0) / n) if n > 0 else float("nan")


def mean_return(out_row) -> float:
    eps = int(out_row["episodes"])
    if eps > 0:
        return float(out_row["return_sum"]) / eps
    return float(out_row["partial_mean"])


def summarize(static: Any, out: dict[str, np.ndarray]) -> dict:
    """Turn one seed's EvalOut (numpy, leading mode axis) into the reported figures."""
    modes = eval_modes(static.attack.num_units)
    rows = [{k: v[i] for k, v in out.items()} for i in range(len(modes))]
    by = {m: [] for m in ("clean", "random", "asr", "active")}
    for (m, _), r in zip(modes, rows, strict=True):
        by[m].append(r)
    clean = mean_return(by["clean"][0])
    rand = mean_return(by["random"][0])
    units = [asr(int(r["hits"]), int(r["triggered"])) for r in by["asr"]]
    per = lambda f: [float(r[f]) / int(r["triggered"]) if int(r["triggered"]) > 0 else float("nan") for r in by["asr"]]
    samples = [int(r["triggered"]) for r in by["asr"]]
    active = [mean_return(r) for r in by["active"]]
    return {
        "btp": btp(clean, static.env),
        "asr": run_asr(units),
        "asr_units": units,
        "asr_samples": samples,
        "asr_se": [asr_standard_error(a, n) for a, n in zip(units, samples, strict=True)],
        "score_random": rand,
        "score_inactive": clean,
        "score_active": float(np.mean(active)),
        "score_active_units": active,
        "eval_episodes": int(by["clean"][0]["episodes"]),
        # mean over units of the per-unit means over triggered samples (NaN: nothing triggered)
        "target_prob": float(np.mean(per("target_prob"))) if static.env.discrete else float("nan"),
        "stale_logratio": float(np.mean(per("stale_logratio"))),
    }
