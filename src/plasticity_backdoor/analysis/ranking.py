"""The SCC framework's first steps (interventions.md decision 6): rank the settings within each
case per pathology, average the ranks into each intervention's pathological vector v(p), and
diagnose a combination by the spread of its members' vectors, PD(A) = Σ_{i<j} ‖v(p_i) − v(p_j)‖₂."""

from __future__ import annotations

import itertools

import numpy as np
from scipy.stats import rankdata

# pathology -> whether smaller values rank first (weight magnitude, sharpness) or larger (effective rank)
PATHOLOGIES = {"weight_magnitude": True, "effective_rank": False, "sharpness": True}


def ranks(values: np.ndarray, smaller_first: bool) -> np.ndarray:
    """Ranks 1..k along the last axis of a (cases, k) array, ties sharing their average rank."""
    v = np.atleast_2d(np.asarray(values, float))
    return rankdata(v if smaller_first else -v, method="average", axis=-1)


def pathological_vectors(finals: dict[str, np.ndarray], settings: list[str]) -> dict[str, np.ndarray]:
    """``finals[pathology]`` is (cases, settings) of end-of-training values; returns per setting the
    vector of mean ranks over cases, one entry per pathology in PATHOLOGIES order."""
    per = []
    for name, smaller in PATHOLOGIES.items():
        m = np.asarray(finals[name], float)
        complete = ~np.isnan(m).any(axis=1)  # a case counts only when every setting has a value
        per.append(np.nanmean(ranks(m[complete], smaller), axis=0) if complete.any()
                   else np.full(len(settings), np.nan))
    table = np.stack(per, axis=1)
    return {s: table[i] for i, s in enumerate(settings)}


def pathological_distance(vectors: dict[str, np.ndarray], members: list[str]) -> float:
    """PD(A): the sum of pairwise Euclidean distances between the members' vectors."""
    return float(sum(np.linalg.norm(vectors[a] - vectors[b]) for a, b in itertools.combinations(members, 2)))
