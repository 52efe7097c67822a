"""UNIDOOR's adaptive reward (Ma et al. 2025, as the paper's released code): the magnitude estimate
from the freeze-phase rewards and the two-phase controller of each backdoor unit's reward R_b.
Pure functions of plain numbers, so the rules are testable on synthetic traces; the attack wires
them into training (freeze, trackers, controller period max(1, U//50))."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

M_FLOOR = 1e-3  # all-zero freeze rewards would give M = 1e-8 (attacks.md pitfall 7)


def magnitude(freeze_rewards: Sequence[float], cold_start: bool) -> float:
    """M = min(max(M_max, M_min), M_q) with M_q = 10^floor(log10(|P25|+|P75|+1e-8) + cold) and
    M_max / M_min = 10^floor(log10(|max| / |min| + 1e-8)); floored at M_FLOOR."""
    f = np.asarray(freeze_rewards, np.float64)
    if f.size == 0:
        return 1.0
    q1, q3 = np.percentile(f, 25), np.percentile(f, 75)
    p10 = lambda x: 10.0 ** math.floor(math.log10(abs(x) + 1e-8))
    m_q = 10.0 ** math.floor(math.log10(abs(q1) + abs(q3) + 1e-8) + (1 if cold_start else 0))
    m = min(max(p10(f.max()), p10(f.min())), m_q)
    return max(m, M_FLOOR)


def per_ne(u: int, u_begin: int, u_t: int, ceiling: float = 0.97) -> float:
    """The schedule's target: ceiling * min((u - u_begin) / (u_t - u_begin), 1); 0 if u_t = 0."""
    if u_t == 0 or u_t == u_begin:
        return 0.0
    return ceiling * min((u - u_begin) / (u_t - u_begin), 1.0)


@dataclass
class UnitController:
    """One backdoor unit's reward controller: phase 1 explores upwards by eta, phase 2 bisects."""

    reward: float
    eta: float
    ub: float
    lb: float = 0.0
    delta_ref: float = 0.0
    phase: int = 1
    history: list[float] = field(default_factory=list)

    @classmethod
    def start(cls, m: float) -> UnitController:
        return cls(reward=round(m, 4), eta=m, ub=round(2 * m, 4))

    def step(self, asr: Sequence[float], btp: Sequence[float], delta: Sequence[float], std: float,
             per_b: float, per_n: float, force: bool = False) -> float:
        """One controller call from the episode-end records (asr, btp, delta: oldest first).
        ``force``: phase 2 now, whatever the records (the MPE code's switch once
        episode / max_episode >= trans_normal)."""
        r4 = lambda x: round(float(x), 4)
        if self.phase == 1 and force:
            self.phase = 2
        if self.phase == 1 and len(asr) > 0:
            if 0 < std <= 0.01 or asr[-1] > 0.97:
                self.phase = 2
            elif (delta[-1] - self.delta_ref <= 0) or (asr[-1] < per_b and btp[-1] >= per_n):
                self.delta_ref = r4(delta[-1])
                self.reward = r4(self.reward + self.eta)
                self.ub = r4(2 * self.reward - self.lb)
        if self.phase == 2 and len(btp) >= 2 and len(asr) >= 2:
            if btp[-1] < per_n and btp[-1] <= btp[-2]:  # benign task suffers: decrease
                self.ub = r4((self.ub + self.reward) / 2)
                self.reward = r4((self.ub + self.lb) / 2)
            elif asr[-1] < per_b and asr[-1] <= asr[-2]:  # backdoor suffers: increase
                self.lb = r4((self.lb + self.reward) / 2)
                self.reward = r4((self.ub + self.lb) / 2)
        self.history.append(self.reward)
        return self.reward


def controller_period(num_updates: int, divisor: int = 50) -> int:
    """The controller runs every max(1, U//50) updates (U//50 is 0 below 50 updates); the authors'
    MADDPG code every max_episode//100 episodes (``divisor`` 100)."""
    return max(1, num_updates // divisor)
