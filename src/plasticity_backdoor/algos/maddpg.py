"""MADDPG (centralised training, decentralised execution): DDPG's program with each predator's critic
seeing every predator's observation and action (``ddpg.Static.side``); the actor step puts the
learner's own fresh action among the stored actions of its teammates.

The authors' MPE code has a bug in the TD target: it feeds every teammate's target actor the
*updating* agent's next observation. Here each teammate's target actor reads its own next
observation (``ddpg.update_learner``); a test pins it.
"""

from __future__ import annotations

from plasticity_backdoor.algos import ddpg
from plasticity_backdoor.config import CaseConfig

CENTRALISED = True


def make_static(cfg: CaseConfig, episodes_per_chunk: int) -> ddpg.Static:
    return ddpg.make_static(cfg, episodes_per_chunk, centralised=CENTRALISED)
