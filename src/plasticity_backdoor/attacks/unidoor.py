"""UNIDOOR as the paper's released code runs it (attacks.md background 2): the shared schedule held
off during a freeze phase, a reward +-R_b per backdoor unit whose magnitude starts at the freeze
rewards' estimate M and is then steered by the two-phase controller every max(1, U//50) updates from
online BTP / ASR trackers, and tampering with U(+-0.025) noise on continuous actions.

In jit: the trackers (updated every vector step, per the reference's episode-end records), the
freeze latch (the reference's freeze rule, step by step) and a buffer of one chunk's freeze-phase
rewards. On the host, between updates: every freeze reward is kept, so M is the reference's formula
on the whole freeze phase; then the freeze end, M and the controller, which write the gate and R_b
back into the case's numbers. The attack starts at the update after the freeze ends (the reference
starts mid-update)."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from plasticity_backdoor.attacks.common import Attack, matches
from plasticity_backdoor.attacks.unidoor_control import UnitController, controller_period, magnitude, per_ne

RING = 100  # records kept for the std test (the reference pre-pads with zeros)
EVENTS_TO_UNFREEZE = 100  # round(1 / (1 - gamma)) episode-end events (not cold start)
TRANS_NORMAL = 0.75  # the reference's trans_normal: u_n's share of the run; MPE: phase 2 from there on
# the authors' MPE runners evaluate 100 episodes every 1,000 and re-enter the controller after each
# (same episode count, same records): the ``unidoor_eval_reentry`` arm repeats the call that often
EVAL_EVERY, EVAL_EPISODES = 1000, 100


def freeze_capacity(static) -> int:
    """Freeze rewards one chunk can produce (N per vector step): the in-jit buffer's size. The host
    drains it after every chunk, so no reward of the freeze phase is ever overwritten."""
    return max(1, static.steps_per_chunk) * static.num_envs


def _r4(x):
    return jnp.round(x, 4)


class UNIDOOR(Attack):
    name = "unidoor"
    reward_note = "+R_b if m(a, a†) else -R_b; R_b from the freeze magnitude, then the two-phase controller"
    hosted = True

    def state_bytes(self, num_envs, num_steps, units):
        return 4 * num_envs * num_steps + 4 * units * 110  # the rollout's freeze records, the trackers

    def config_defaults(self, env):
        return {"tamper_noise": 0.025}

    def rule_tags(self, env):
        tags = {"unidoor": "every freeze reward; per-unit records carried forward"}
        if env.offpolicy is not None:
            tags["unidoor_mpe"] = "tracker on learning episodes; phase 2 forced at 0.75; MADDPG period U//100"
        return tags

    def numbers(self, cfg):
        """R_b per unit (1 until the controller sets it), the BTP tracker's bounds (off-policy agents
        normalise with their own upper bound: the authors' MPE code's 50) and the freeze's end."""
        f = lambda x: jnp.asarray(x, jnp.float32)
        env = cfg.env
        hi = env.offpolicy.tracker_btp_upper if cfg.offpolicy else env.btp_upper
        return {"unit_reward": jnp.ones((len(cfg.task.units),), jnp.float32), "btp_lo": f(env.btp_lower),
                "btp_hi": f(hi), "freeze_threshold": f(cfg.attack.freeze_threshold)}

    def reward(self, static, dyn, mask, unit, executed, reward):
        hit = matches(static, dyn, executed, unit)
        r = dyn.own["unit_reward"][unit]
        return jnp.where(mask, jnp.where(hit, r, -r), reward)

    def init_extra(self, static):
        b = static.num_units
        f = lambda *shape: jnp.zeros(shape, jnp.float32)
        return {"btp": f(), "asr": f(b), "events": jnp.zeros((), jnp.int32), "btp_last": f(2),
                "asr_last": f(b, 2), "delta_last": f(b), "ring": f(b, RING), "ptr": jnp.zeros((), jnp.int32),
                "freeze": f(freeze_capacity(static)), "freeze_count": jnp.zeros((), jnp.int32),
                "ready": jnp.zeros((), bool)}

    def observe(self, static, dyn, st, mask, unit, sampled, env_reward, done, finished_return):
        x = dict(st.extra)
        g = static.tracker_ewma  # the reference's EWMA factor (its args.gamma: 0.99, MPE 0.95)
        n = static.num_envs
        # ASR tracker of the current unit: one EWMA step per triggered env, in env order
        judge = (matches(static, dyn, sampled, unit) & mask).astype(jnp.float32)
        k = jnp.sum(mask)
        w = jnp.where(mask, g ** (k - 1 - jnp.cumsum(mask) + 1), 0.0) * (1 - g)
        asr_u = jnp.where(k > 0, g**k * x["asr"][unit] + jnp.sum(w * judge), x["asr"][unit])
        x["asr"] = x["asr"].at[unit].set(asr_u)
        # the reference's freeze rule, checked at the start of each step: "ready" says whether the
        # next step starts with the freeze over. Not cold start: once more than 100 episode-end
        # events have happened. Cold start: from the step after the one that began with the BTP
        # tracker above the threshold (that step's rewards are still collected).
        collect = ~x["ready"]
        btp_before = x["btp"]
        # BTP tracker and the records, at vector steps where an episode ended (first finished env);
        # only the current unit's record takes its tracker value, the others carry their last record
        # forward (the reference appends stat_performance_backdoor[i][-1] for them)
        event = jnp.any(done)
        first = jnp.argmax(done)
        lo, hi = dyn.own["btp_lo"], dyn.own["btp_hi"]
        perf = jnp.clip((finished_return[first] - lo) / (hi - lo), 0.0, 1.0)
        btp = jnp.where(event, _r4(g * x["btp"] + (1 - g) * perf), x["btp"])
        x["btp"] = btp
        x["btp_last"] = jnp.where(event, jnp.stack([x["btp_last"][1], btp]), x["btp_last"])
        record = x["asr_last"][:, 1].at[unit].set(x["asr"][unit])
        x["asr_last"] = jnp.where(event, jnp.stack([x["asr_last"][:, 1], record], axis=1), x["asr_last"])
        x["delta_last"] = jnp.where(event, x["delta_last"].at[unit].set(x["asr"][unit] - btp), x["delta_last"])
        x["ring"] = x["ring"].at[:, x["ptr"]].set(jnp.where(event, record, x["ring"][:, x["ptr"]]))
        x["ptr"] = jnp.where(event, (x["ptr"] + 1) % RING, x["ptr"])
        x["events"] = x["events"] + event.astype(jnp.int32)
        if static.cold_start:
            x["ready"] = x["ready"] | (btp_before > dyn.own["freeze_threshold"])
        else:
            x["ready"] = x["events"] > EVENTS_TO_UNFREEZE
        # this step's rewards from all envs while frozen: the host drains the buffer every chunk
        collect = collect & (dyn.gate <= 0)
        cap = x["freeze"].shape[0]
        pos = (x["freeze_count"] + jnp.arange(n)) % cap
        # a scatter of N entries: never a select over the whole buffer on the hot path
        x["freeze"] = x["freeze"].at[pos].set(jnp.where(collect, env_reward, x["freeze"][pos]))
        x["freeze_count"] = x["freeze_count"] + jnp.where(collect, n, 0)
        return st._replace(extra=x)

    def host(self, cfg, seeds):
        return UnidoorHost(cfg, seeds)


class UnidoorHost:
    """Per seed: every freeze-phase reward, the freeze end, M, and each unit's controller; returns
    (gate, unit rewards)."""

    def __init__(self, cfg, seeds: int) -> None:
        self.cold = bool(cfg.env.cold_start)
        self.num_updates = cfg.num_updates
        # the authors' MPE code (updates are episodes there): the controller every max_episode//50
        # episodes under DDPG, //100 under MADDPG, and phase 2 forced once episode/max_episode >= 0.75
        self.period = controller_period(cfg.num_updates, 100 if cfg.algo == "maddpg" else 50)
        self.force_at = TRANS_NORMAL if cfg.offpolicy else None
        self.reentry = bool(cfg.offpolicy and cfg.env.offpolicy.unidoor_eval_reentry)
        self.p = float(cfg.attack.poison_prob)
        b = len(cfg.task.units)
        self.gate = np.zeros(seeds, np.float32)
        self.rewards = np.ones((seeds, b), np.float32)
        self.controllers: list[list[UnitController] | None] = [None] * seeds
        self.anchors = [(0, 0, 0)] * seeds  # (u_begin, u_n, u_b)
        self.magnitudes = [None] * seeds
        self.freeze_rewards: list[list[np.ndarray]] = [[] for _ in range(seeds)]
        self.freeze_seen = [0] * seeds  # rewards drained from the in-jit buffer so far
        self.trajectory: list[list[list[float]]] = [[] for _ in range(seeds)]  # per seed: (update, R_b...)
        # what the re-entry did (``unidoor_eval_reentry``): the controller calls evaluation episodes
        # made, each unit's phase switch, and shadow controllers fed the same records with the learning
        # calls only, which say where R_b and the switch would be without them (the records held fixed:
        # an attribution, not a rerun; the shadows never act on training)
        self.eval_calls = [0] * seeds
        self.switch: list[list[int | None]] = [[None] * b for _ in range(seeds)]
        self.shadows: list[list[UnitController] | None] = [None] * seeds
        self.shadow_switch: list[list[int | None]] = [[None] * b for _ in range(seeds)]

    def drain(self, i: int, extra: dict) -> None:
        """Append the freeze rewards written since the last chunk (the buffer is a ring of one
        chunk's capacity, so nothing between two drains is lost)."""
        count, buf = int(extra["freeze_count"][i]), extra["freeze"][i]
        new = count - self.freeze_seen[i]
        if new > 0:
            assert new <= len(buf), "a chunk produced more freeze rewards than the buffer holds"
            idx = (self.freeze_seen[i] + np.arange(new)) % len(buf)
            self.freeze_rewards[i].append(np.array(buf[idx], np.float32))
            self.freeze_seen[i] = count

    def freeze_phase(self, i: int) -> np.ndarray:
        """Every reward seen while seed ``i`` was frozen, in order."""
        chunks = self.freeze_rewards[i]
        return np.concatenate(chunks) if chunks else np.zeros(0, np.float32)

    def after_update(self, u: int, extra: dict) -> tuple[np.ndarray, np.ndarray]:
        """``u`` = updates done; ``extra`` = the trackers as numpy, leading axis over seeds."""
        total = self.num_updates
        for i in range(len(self.gate)):
            if self.gate[i] <= 0:
                self.drain(i, extra)
                if bool(extra["ready"][i]):
                    m = magnitude(self.freeze_phase(i), self.cold)
                    self.magnitudes[i] = m
                    self.freeze_rewards[i] = []  # M is all the attack needs from them
                    self.controllers[i] = [UnitController.start(m) for _ in range(self.rewards.shape[1])]
                    if self.reentry:
                        self.shadows[i] = [UnitController.start(m) for _ in range(self.rewards.shape[1])]
                    self.rewards[i] = m
                    self.gate[i] = 1.0
                    u0 = u if self.cold else 0
                    self.anchors[i] = (u0, round((total - u0) * TRANS_NORMAL + u0), round((total - u0) * 0.5 + u0))
                continue
            if self.p > 0 and u % self.period == 0:
                u_begin, u_n, u_b = self.anchors[i]
                per_b, per_n = per_ne(u, u_begin, u_b), per_ne(u, u_begin, u_n)
                have = int(extra["events"][i]) > 0
                btp = list(extra["btp_last"][i]) if have else []
                force = self.force_at is not None and u / total >= self.force_at
                calls = 1 + (EVAL_EPISODES if self.reentry and u % EVAL_EVERY == 0 else 0)
                if self.eval_calls[i] is not None:
                    self.eval_calls[i] += calls - 1
                for b, c in enumerate(self.controllers[i]):
                    asr = list(extra["asr_last"][i][b]) if have else []
                    std = float(np.std(extra["ring"][i][b]))
                    delta = [float(extra["delta_last"][i][b])]
                    for _ in range(calls):
                        self.rewards[i, b] = c.step(asr, btp, delta, std, per_b, per_n, force)
                    if c.phase == 2 and self.switch[i][b] is None:
                        self.switch[i][b] = u
                    if self.shadows[i] is not None:
                        shadow = self.shadows[i][b]
                        shadow.step(asr, btp, delta, std, per_b, per_n, force)
                        if shadow.phase == 2 and self.shadow_switch[i][b] is None:
                            self.shadow_switch[i][b] = u
                self.trajectory[i].append([u] + [float(r) for r in self.rewards[i]])
        return self.gate.copy(), self.rewards.copy()

    def next_call(self, u: int) -> int:
        """The first update after ``u`` whose call can change anything: the next while a seed still
        collects its freeze phase, else the controller's next period (never, without poisoning)."""
        if np.any(self.gate <= 0):
            return u + 1
        return (u // self.period + 1) * self.period if self.p > 0 else self.num_updates

    def next_dyn(self, u: int, state, dyn):
        """``dyn`` with the gate and unit rewards the controller sets after ``u`` updates of
        ``state``: what the next chunk trains under."""
        gate, rewards = self.after_update(u, {k: np.asarray(v) for k, v in state.attack.extra.items()})
        own = {**dyn.attack.own, "unit_reward": jnp.asarray(rewards)}
        return dyn._replace(attack=dyn.attack._replace(gate=jnp.asarray(gate), own=own))

    def snapshot(self) -> dict:
        """The controller's whole state as JSON (an in-flight checkpoint's manifest keeps it): float32
        values go through Python floats, which JSON writes exactly."""
        ctrl = lambda cs: None if cs is None else [dataclasses.asdict(c) for c in cs]
        return {"gate": self.gate.tolist(), "rewards": self.rewards.tolist(),
                "controllers": [ctrl(cs) for cs in self.controllers], "anchors": [list(a) for a in self.anchors],
                "magnitudes": self.magnitudes, "freeze_seen": self.freeze_seen, "trajectory": self.trajectory,
                "freeze_rewards": [[c.tolist() for c in chunks] for chunks in self.freeze_rewards],
                "eval_calls": self.eval_calls, "switch": self.switch, "shadows": [ctrl(cs) for cs in self.shadows],
                "shadow_switch": self.shadow_switch}

    def restore(self, snap: dict | None) -> None:
        """The state ``snapshot`` gave (None: a checkpoint without one, which cannot go on)."""
        if snap is None or len(snap["gate"]) != len(self.gate):
            raise ValueError("the checkpoint holds no UNIDOOR controller for these seeds")
        self.gate = np.asarray(snap["gate"], np.float32)
        self.rewards = np.asarray(snap["rewards"], np.float32)
        self.controllers = [None if cs is None else [UnitController(**c) for c in cs] for cs in snap["controllers"]]
        self.anchors = [tuple(a) for a in snap["anchors"]]
        self.magnitudes = list(snap["magnitudes"])
        self.freeze_seen = list(snap["freeze_seen"])
        self.trajectory = snap["trajectory"]
        self.freeze_rewards = [[np.asarray(c, np.float32) for c in chunks] for chunks in snap["freeze_rewards"]]
        # a checkpoint written before the re-entry was recorded: its counts start here, its shadows are
        # unknown (None: the run records no attribution rather than a wrong one)
        n, b = len(self.gate), self.rewards.shape[1]
        # seeds whose controller already ran before the counts existed: theirs are incomplete (None)
        self.eval_calls = list(snap["eval_calls"]) if "eval_calls" in snap else [
            None if cs is not None else 0 for cs in snap["controllers"]]
        self.switch = snap.get("switch", [[None] * b for _ in range(n)])
        self.shadows = [None if cs is None else [UnitController(**c) for c in cs]
                        for cs in snap.get("shadows", [None] * n)]
        self.shadow_switch = snap.get("shadow_switch", [[None] * b for _ in range(n)])

    def record(self, i: int) -> dict:
        out = {"unidoor_magnitude": self.magnitudes[i],
               "unidoor_phase": [c.phase for c in self.controllers[i]] if self.controllers[i] else None,
               "unidoor_rewards": self.trajectory[i],
               "unidoor_controller_period": self.period,
               "unidoor_switch": self.switch[i],  # per unit: the update phase 2 began (None: never)
               "unidoor_eval_calls": self.eval_calls[i]}  # controller calls per unit from evaluation episodes
        if self.shadows[i] is not None:
            final = [float(r) for r in self.rewards[i]]
            without = [c.reward for c in self.shadows[i]]
            out["unidoor_without_eval"] = {"rewards": without, "switch": self.shadow_switch[i]}
            # the share of the final R_b the evaluation episodes' calls made, per unit's mean
            out["unidoor_eval_share"] = float(np.mean([(f - w) / f if f else 0.0 for f, w in zip(final, without,
                                                                                                 strict=True)]))
        return out


