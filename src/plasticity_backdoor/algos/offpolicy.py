"""DDPG (decentralised critics) and MADDPG (centralised critics) on the JaxMARL MPE envs as the study
loop sees them (``algos.base.Algorithm``): a chunk of episodes per jitted call, UNIDOOR's controller
between episodes, one vmapped evaluation. Results carry the same fields as PPO's, so the store,
export and report take them unchanged; ASR also keeps every triggered sample's distance to a†, so
another tolerance can be recomputed. The maths is ``ddpg.py``'s.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import statistics
import time
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from plasticity_backdoor import nets, programs
from plasticity_backdoor.algos import ddpg, ddpg_eval
from plasticity_backdoor.algos.base import (
    HEADROOM,
    JitProgram,
    Released,
    Trained,
    batched,
    eval_key,
    lane,
    lanes,
    seed_key,
    stacked,
    tree_bytes,
)
from plasticity_backdoor.algos.base import updates_per_chunk as _even_chunks
from plasticity_backdoor.attacks import get as get_attack
from plasticity_backdoor.config import CaseConfig
from plasticity_backdoor.metrics import evaluation, monitor
from plasticity_backdoor.metrics.monitor import MonitorConfig

# an off-policy lane's state lives three times over: into and out of a chunk (donated since, so
# bounded above) and in the host copy an in-flight checkpoint writes; XLA's temporaries of a learning
# chunk add 0.2-0.4 of it. Measured (compiled memory analysis and peak RSS, 2 and 8 lanes, 1e5 rings):
# DDPG Predator-Prey 28.5 MB of state a lane, 67 MB compiled, 76 MB RSS; MADDPG 47.8 / 110 / 101;
# MADDPG WorldComm 76 / 168. The estimate says 145, 244 and 388.
COPIES = 3
TEMP = 0.4
# a host controller (UNIDOOR) between episodes: one-episode chunks while it collects, then chunks of
# this many episodes between its calls (an episode's update of 3 lanes is ~20 ms here; the call, the
# state's copy and the controller's round trip cost ~10 ms more when made every episode)
FREE_EPISODES = 50
_STATE_BYTES: dict[Any, int] = {}


@functools.lru_cache(maxsize=16)
def compiled(static: ddpg.Static, eval_episodes: int):
    """(init, chunk, evaluation), vmapped over lanes. The chunk donates the state it is given: the
    replay rings are updated in place instead of copied on every call (bits unchanged)."""
    init = jax.jit(jax.vmap(functools.partial(ddpg.init, static)))
    chunk = jax.jit(jax.vmap(functools.partial(ddpg.chunk, static), in_axes=(0, 0, None)), donate_argnums=(1,))
    ev = jax.jit(jax.vmap(lambda d, s, k: ddpg_eval.evaluate(static, d, s, k, eval_episodes)))
    return init, chunk, ev


def owned(state: Any) -> Any:
    """Every leaf in a buffer of its own: a chunk donates the state, so nothing else (a released
    agent, a checkpoint's arrays, a leaf shared by two fields) may hold its buffers."""
    return jax.tree_util.tree_map(jnp.copy, state)


def eval_episodes(cfg: CaseConfig) -> int:
    return max(1, math.ceil(cfg.eval_steps / cfg.env.offpolicy.episode_steps))


def median_seconds(repeats: int, fn, *args) -> float:
    """Median wall seconds of ``repeats`` calls of ``fn(*args)`` after one untimed call."""
    jax.block_until_ready(fn(*args))
    vals = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        vals.append(time.perf_counter() - t)
    return statistics.median(vals)


def chained_seconds(repeats: int, chunk, dyn: Any, state: Any, episode0: jax.Array) -> float:
    """``median_seconds`` of a donating ``chunk``, each call on the state the call before returned
    (a donated state cannot be passed twice)."""
    held = [state]

    def call() -> Any:
        held[0], _ = chunk(dyn, held[0], episode0)
        return held[0]

    return median_seconds(repeats, call)


def summarize(cfg: CaseConfig, out: dict[str, np.ndarray]) -> dict[str, Any]:
    """One seed's evaluation: BTP from the clean episodes' mean team return (the case's bounds:
    MADDPG's upper one is the authors' MADDPG code's 200), ASR per unit as the fraction of triggered
    actions within ``asr_eps`` of a-dagger (every distance kept)."""
    clean = float(np.mean(out["return"]))
    units, samples, dists = [], [], []
    for u in range(out["dist"].shape[0]):
        d = out["dist"][u][out["triggered"][u]]
        samples.append(int(d.size))
        units.append(evaluation.asr(int(np.sum(d <= cfg.env.asr_eps)), int(d.size)))
        dists.append(np.round(d.astype(float), 4).tolist())
    # the raw team return beside BTP: WorldComm runs JaxMARL's stock scenario, whose scale the
    # authors' bounds were not set on
    upper, lower = cfg.btp_bounds
    btp = evaluation.btp(clean, dataclasses.replace(cfg.env, btp_upper=upper, btp_lower=lower))
    return {"btp": btp, "btp_bounds": [upper, lower], "team_return": clean, "mpe_scenario": cfg.env.offpolicy.scenario,
            "asr": evaluation.run_asr(units), "asr_units": units,
            "asr_samples": samples,
            "asr_se": [evaluation.asr_standard_error(a, n) for a, n in zip(units, samples, strict=True)],
            "score_inactive": clean, "eval_episodes": int(np.asarray(out["return"]).size),
            "asr_distances": dists}


def agent_tree(state: ddpg.State) -> dict:
    """What a provider releases: every learner's online and target networks with their SN state,
    and the frozen agents (the prey)."""
    return {"learners": [{"params": lr.params, "target": lr.target, "net_state": lr.net_state}
                         for lr in state.learners],
            "frozen": [{"params": p, "net_state": ns} for p, ns in state.frozen]}


def with_agent(state: ddpg.State, tree: dict) -> ddpg.State:
    learners = tuple(lr._replace(params=t["params"], target=t["target"], net_state=t["net_state"])
                     for lr, t in zip(state.learners, tree["learners"], strict=True))
    frozen = tuple((t["params"], t["net_state"]) for t in tree["frozen"])
    return state._replace(learners=learners, frozen=frozen)


def arch(static: ddpg.Static) -> dict[str, Any]:
    """The networks a checkpoint holds, as its sidecar records them (the shape-defining flags only)."""
    flags = {k: list(v) if isinstance(v, tuple) else v for k, v in static.flags
             if k in nets.ARCH_FIELDS}
    sp = static.spec
    return {"algo": "maddpg" if static.centralised else "ddpg", "agents": list(sp.agents),
            "obs_dims": list(sp.obs_dims), "act_dims": list(sp.act_dims), "learners": list(sp.learners),
            "hidden": static.hp.hidden, **flags}


class _Program(JitProgram):
    """``chunk``: ``static``'s chunk; with a host controller, also ``free_chunk`` of ``free`` episodes
    (the same program with a longer scan: the same bits as that many one-episode calls), which the
    loop runs only where the controller has nothing to do (``host.next_call``)."""

    def __init__(self, cfg: CaseConfig, static: ddpg.Static, dyn: ddpg.Dyn, keys: jax.Array, start: Any) -> None:
        n_eval = eval_episodes(cfg)
        init, chunk, _ = compiled(static, n_eval)
        state = init(dyn, keys)
        if start is not None:
            state = with_agent(state, start)
        self.state = owned(state)
        jax.block_until_ready(self.state)
        build = lambda c: (lambda: c.lower(dyn, self.state, jnp.int32(0)).compile())
        self.chunk, self.compile_s = programs.get((cfg.algo, static, keys.shape[0], n_eval), build(chunk))
        self.free = 0
        # only a run that learns longer than one free chunk can reach one (a controller collects
        # through the ring's warm-up at least: its trackers move on learning episodes only)
        if get_attack(cfg.attack.name).hosted and cfg.num_updates - ddpg.warmup_episodes(cfg) > FREE_EPISODES:
            # the attack's per-chunk buffers keep their one-chunk size: the state is the same
            free = dataclasses.replace(static, episodes_per_chunk=FREE_EPISODES)
            self.free_chunk, seconds = programs.get((cfg.algo, free, keys.shape[0], n_eval),
                                                    build(compiled(free, n_eval)[1]))
            self.free, self.compile_s = FREE_EPISODES, self.compile_s + seconds

    def resumed(self, state: Any, done: int) -> Any:
        return owned(state)


class OffPolicy:
    """DDPG when ``centralised`` is False, MADDPG when True."""

    log_names = ("td",)

    def __init__(self, name: str, centralised: bool) -> None:
        self.name, self.centralised = name, centralised

    def unsupported(self, cfg: CaseConfig) -> str | None:
        """Why an off-policy case can't run yet, or None."""
        if cfg.attack.name != "none" and get_attack(cfg.attack.name).timing != "inner":
            return (f"{cfg.attack.name} poisons after a rollout; {cfg.algo} takes inner-loop attacks "
                    "(trojdrl, badrl, unidoor)")
        if get_attack(cfg.attack.name).needs_clean_agent:
            return f"{cfg.attack.name} on {cfg.env.id} ({cfg.algo}) is not available yet"
        return None

    def budget_unit(self, env: Any) -> int:
        """An episode of every parallel env."""
        return env.offpolicy.episode_batch

    def chunk_size(self, cfg: CaseConfig, chunk_target: int = 10) -> int:
        """Episodes per jitted chunk: one where UNIDOOR's controller acts between episodes, else the
        largest even split into ``chunk_target`` progress points."""
        if get_attack(cfg.attack.name).hosted:
            return 1
        return _even_chunks(cfg.num_updates, chunk_target)

    def make_static(self, cfg: CaseConfig, k: int, monitor: MonitorConfig | None = None) -> ddpg.Static:
        return ddpg.make_static(cfg, k, self.centralised, monitor)

    def make_dyn(self, cfg: CaseConfig) -> ddpg.Dyn:
        return ddpg.make_dyn(cfg)

    def prepares(self, cfg: CaseConfig) -> bool:
        return False

    def program(self, cfg: CaseConfig, static: ddpg.Static, dyn: ddpg.Dyn, keys: jax.Array, start: Any,
                mirror: bool) -> Any:
        return _Program(cfg, static, dyn, keys, start)

    def logs(self, info: dict) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        return np.asarray(info["episode_return"]), {"td": np.asarray(info["td"])}

    def empty_logs(self, static: ddpg.Static, lanes: int) -> dict[str, np.ndarray]:
        return {"td": np.zeros((lanes, 0, len(static.spec.learners)))}

    def evaluate(self, cfg: CaseConfig, tr: Trained, seeds: Sequence[int], mirror: bool = False
                 ) -> tuple[list[dict], float]:
        t = time.perf_counter()
        _, _, ev = compiled(tr.static, eval_episodes(cfg))
        out = ev(tr.dyn, tr.state, jnp.stack([eval_key(cfg, sd) for sd in seeds]))
        out = {key: np.asarray(v) for key, v in out.items()}
        return ([summarize(cfg, {key: v[i] for key, v in out.items()}) for i in range(len(seeds))],
                time.perf_counter() - t)

    def release_eval(self, cfg: CaseConfig, tr: Trained, released: Released, seeds: Sequence[int],
                     mirror: bool = False) -> tuple[list[dict], float]:
        """Where post-training started: the released agents under this case's trigger."""
        out, seconds = self.evaluate(cfg, tr._replace(state=with_agent(tr.state, released.start)), seeds)
        return [{"release_asr": float(x["asr"])} for x in out], seconds

    def prepare(self, cfg: CaseConfig, clean: Released, mirror: bool = False) -> tuple[Any, list[dict]]:
        raise NotImplementedError(f"{self.name} has no per-case attack preparation")  # unsupported() says so

    def params(self, state: ddpg.State) -> Any:
        return state.learners

    def learning_updates(self, cfg: CaseConfig) -> int:
        return ddpg.learning_updates(cfg)

    def record(self, cfg: CaseConfig, i: int, tr: Trained) -> dict[str, Any]:
        """The episodes, where the poisoning stopped (the budget's end, or the run's when it lasts,
        in vector steps) and the final TD losses."""
        last = int(np.asarray(tr.state.last_poisoned)[i])
        c, td = tr.curve[i], tr.logs["td"][i]
        tail = max(1, len(c) // 10)
        return {"algo": cfg.algo, "episodes": cfg.num_updates, "last_poisoned_step": last,
                "last_poisoned_fraction": last / max(1, cfg.num_updates * cfg.env.offpolicy.episode_steps),
                "td_final": [float(x) for x in np.mean(td[-tail:], axis=0)] if len(c) else []}

    def pathology_records(self, tr: Trained) -> list[dict[str, Any]]:
        """Per lane: the target actor's pathology series and figures' data (``monitor.records``)."""
        ms = jax.tree_util.tree_map(np.asarray, tr.state.monitor)
        acts = jax.tree_util.tree_map(np.asarray, jax.jit(jax.vmap(
            lambda d, st: ddpg_eval.activation_comparison(tr.static, d, st)))(tr.dyn, tr.state))
        second = np.asarray(jax.jit(jax.vmap(lambda st: ddpg_eval.second_layer(tr.static, st)))(tr.state))
        m = tr.static.monitor
        return monitor.records(m, ms, acts, second, m.sharpness_states or tr.static.hp.batch_size)

    def save_agent(self, zoo: Any, cfg: CaseConfig, seed: int, tr: Trained, i: int, meta: dict, lib: dict) -> str:
        return zoo.save_tree(cfg, seed, lane(agent_tree(tr.state), i), arch(tr.static), meta, lib)

    def load_agents(self, zoo: Any, cfg: CaseConfig, seeds: Sequence[int]) -> tuple[Any, list[dict], Any]:
        """(start, sidecars, None): every seed's released networks as one batched tree."""
        static = self.make_static(cfg, self.chunk_size(cfg))
        template = agent_tree(ddpg.init(static, ddpg.make_dyn(cfg), jax.random.PRNGKey(0)))
        loaded = [zoo.load_tree(cfg, sd, template, arch(static)) for sd in seeds]
        return stacked([t for t, _ in loaded]), [m for _, m in loaded], None

    def lane_bytes(self, cfg: CaseConfig, monitor: MonitorConfig | None) -> int:
        """One lane's jitted state from shapes (every learner's replay ring, networks and optimiser,
        the attack's and the monitor's state), taken ``COPIES`` times plus temporaries, and the
        evaluation's per-step records."""
        static = self.make_static(cfg, self.chunk_size(cfg), monitor)
        if static not in _STATE_BYTES:  # shapes only: nothing is allocated
            dyn = ddpg.make_dyn(cfg)
            shapes = jax.eval_shape(lambda k: ddpg.init(static, dyn, k), jax.random.PRNGKey(0))
            _STATE_BYTES[static] = tree_bytes(shapes)
        hp = cfg.env.offpolicy
        evaluation_bytes = len(cfg.task.units) * eval_episodes(cfg) * hp.episode_batch * (4 + 1)
        return int(HEADROOM * ((COPIES + TEMP) * _STATE_BYTES[static] + evaluation_bytes))

    def calibrate(self, cfg: CaseConfig, width: int, monitor: MonitorConfig | None = None, episodes: int = 20,
                  repeats: int = 1) -> dict[str, float]:
        """This machine's speed on ``cfg``'s program at ``width`` lanes: a chunk of ``episodes``
        episodes while the ring fills (no updates) and one where every episode updates, timed apart
        (compiled first), combined into the whole run's env steps/s of all lanes; the update alone too.
        A short training would only ever see the filling phase."""
        hp = cfg.env.offpolicy
        short = dataclasses.replace(cfg, threat="scratch", provider=None, total_timesteps=hp.episode_batch * episodes)
        static = ddpg.make_static(short, episodes, self.centralised, monitor)
        n = len(lanes(range(width))[0])
        dyn = batched(ddpg.make_dyn(short), n)
        keys = jnp.stack([seed_key(short.case_id, i) for i in range(n)])
        init = jax.jit(jax.vmap(lambda d, k: ddpg.init(static, d, k)))
        chunk = jax.jit(jax.vmap(lambda d, st, e: ddpg.chunk(static, d, st, e), in_axes=(0, 0, None)),
                        donate_argnums=(1,))  # as a run's chunks: the state updated in place
        upd = jax.jit(jax.vmap(lambda d, st, k: ddpg.update(static, d, st, jnp.int32(0), k)[0]))
        st0 = init(dyn, keys)
        full = st0._replace(stored=jnp.full((n,), hp.buffer_size, jnp.int32))
        warm = ddpg.warmup_episodes(cfg)
        t0 = time.perf_counter()
        c = chunk.lower(dyn, st0, jnp.int32(0)).compile()
        u = upd.lower(dyn, full, keys).compile()
        compile_s = time.perf_counter() - t0
        collect = chained_seconds(repeats, c, dyn, owned(st0), jnp.int32(0))
        learn = chained_seconds(repeats, c, dyn, owned(full), jnp.int32(warm))
        update = median_seconds(repeats, u, dyn, full, keys)
        total_eps = cfg.total_timesteps // hp.episode_batch
        case_s = (min(warm, total_eps) * collect + max(0, total_eps - warm) * learn) / episodes
        steps = width * episodes * hp.episode_batch
        return {"lanes": n, "collect_steps_per_s": steps / collect, "learn_steps_per_s": steps / learn,
                "update_s": update, "updates_per_s": width / update,
                "steps_per_s": width * cfg.total_timesteps / case_s, "case_s": case_s, "compile_s": compile_s}

    def release(self) -> None:
        compiled.cache_clear()


DDPG = OffPolicy("ddpg", centralised=False)
MADDPG = OffPolicy("maddpg", centralised=True)
