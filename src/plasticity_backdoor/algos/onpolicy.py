"""PPO as the study loop sees it (``algos.base.Algorithm``): on the JAX envs one jitted chunk of
updates per call, on the host envs the same update behind a Python rollout (``host_ppo``); its
evaluation loop (``ppo_eval``), BadRL-TO's trigger search, its agents in the zoo and its memory
estimate. The maths is ``ppo.py``'s.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from plasticity_backdoor import programs
from plasticity_backdoor.algos import host_eval, host_ppo, ppo, ppo_eval
from plasticity_backdoor.algos.base import (
    HEADROOM,
    JitProgram,
    Released,
    Trained,
    batched,
    eval_key,
    lane,
    seed_key,
    stacked,
    tree_bytes,
)
from plasticity_backdoor.algos.base import updates_per_chunk as _even_chunks
from plasticity_backdoor.attacks import get as get_attack
from plasticity_backdoor.config import CaseConfig
from plasticity_backdoor.envs import host_envs
from plasticity_backdoor.metrics import evaluation, monitor, pathologies
from plasticity_backdoor.metrics.monitor import MonitorConfig
from plasticity_backdoor.nets import init_variables

# one simulator (RSS measured per env over 32 envs in one process: Box2D 0.1 MB, MuJoCo 1.0, PyBullet 29)
HOST_ENV_BYTES = {"box2d": 2**20, "mujoco": 2 * 2**20, "pybullet": 32 * 2**20}


@functools.lru_cache(maxsize=64)
def compiled(static: ppo.Static, num_seeds: int, eval_steps: int):
    """Jitted (init, chunk, evaluate) for one static signature and seed count."""
    init = jax.jit(jax.vmap(functools.partial(ppo.init, static)))
    chunk = jax.jit(jax.vmap(functools.partial(ppo.chunk, static), in_axes=(0, 0, None)))
    ev = jax.jit(jax.vmap(lambda d, p, s, k: ppo_eval.evaluate(static, d, p, s, k, eval_steps)))
    return init, chunk, ev


class _JaxProgram(JitProgram):
    """A batch on the JAX envs: the whole chunk is one compiled program."""

    def __init__(self, cfg: CaseConfig, static: ppo.Static, dyn: ppo.Dyn, keys: jax.Array, start: Any) -> None:
        s = keys.shape[0]
        init, chunk, _ = compiled(static, s, cfg.eval_steps)
        state = init(dyn, keys)
        if start is not None:
            state = state._replace(params=start[0], net_state=start[1])
        jax.block_until_ready(state)
        self.state = state
        self.chunk, self.compile_s = programs.get(("ppo", static, s, cfg.eval_steps),
                                                  lambda: chunk.lower(dyn, state, jnp.int32(0)).compile())


class _HostProgram:
    """A batch on host envs: the rollout steps Python simulators, the update is compiled."""

    exact_resume = False  # the simulators' state is outside the arrays
    exact_resume_note = "fresh episodes: a host env's simulator is not checkpointed"

    def __init__(self, static: ppo.Static, dyn: ppo.Dyn, keys: jax.Array, start: Any, mirror: bool) -> None:
        self._runner = host_ppo.Runner(static, keys, mirror)
        state = self._runner.init(dyn, keys, start[2] if start is not None else None)
        if start is not None:
            state = state._replace(params=start[0], net_state=start[1])
        jax.block_until_ready(state)
        self.state = state
        t = time.perf_counter()
        self._runner.compile(dyn, state)
        self.compile_s = time.perf_counter() - t
        self.chunk = self._runner.chunk

    def resumed(self, state: ppo.CaseState, done: int) -> ppo.CaseState:
        return self._runner.restart(state, done)

    def close(self) -> None:
        self._runner.close()

    def profile(self, train_s: float) -> dict | None:
        return self._runner.profile(train_s)


class PPO:
    """PPO, discrete and continuous, on JAX and host envs (the paper's main study)."""

    name = "ppo"
    log_names: tuple[str, ...] = ()

    def unsupported(self, cfg: CaseConfig) -> str | None:
        return None  # every PPO case the config accepts can run

    def budget_unit(self, env: Any) -> int:
        """One rollout (num_envs x num_steps)."""
        return env.ppo.batch_size

    def chunk_size(self, cfg: CaseConfig, chunk_target: int = 10) -> int:
        """Updates per jitted chunk: one where the host acts between updates (UNIDOOR's controller,
        host envs' Python rollout), else the largest even split into ``chunk_target`` progress points."""
        if get_attack(cfg.attack.name).hosted or host_envs.is_host(cfg.env):
            return 1
        return _even_chunks(cfg.num_updates, chunk_target)

    def make_static(self, cfg: CaseConfig, k: int, monitor: MonitorConfig | None = None) -> ppo.Static:
        return ppo.make_static(cfg, k, monitor)

    def make_dyn(self, cfg: CaseConfig) -> ppo.Dyn:
        return ppo.make_dyn(cfg)

    def prepares(self, cfg: CaseConfig) -> bool:
        return get_attack(cfg.attack.name).needs_clean_agent  # its search is per case: it batches alone

    def program(self, cfg: CaseConfig, static: ppo.Static, dyn: ppo.Dyn, keys: jax.Array, start: Any,
                mirror: bool) -> Any:
        if host_envs.is_host(cfg.env):
            return _HostProgram(static, dyn, keys, start, mirror)
        return _JaxProgram(cfg, static, dyn, keys, start)

    def logs(self, info: dict) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        return np.asarray(info["episode_return_sum"]) / np.maximum(np.asarray(info["episodes"]), 1), {}

    def empty_logs(self, static: ppo.Static, lanes: int) -> dict[str, np.ndarray]:
        return {}

    def evaluate(self, cfg: CaseConfig, tr: Trained, seeds: Sequence[int], mirror: bool = False
                 ) -> tuple[list[dict], float]:
        """The evaluation protocol on trained agents: per-seed summaries and the seconds it took."""
        t = time.perf_counter()
        keys = jnp.stack([eval_key(cfg, sd) for sd in seeds])
        if host_envs.is_host(cfg.env):
            out = host_eval.evaluate(tr.static, tr.dyn, tr.state, keys, cfg.eval_steps, host_envs.seed_ints(keys),
                                    mirror)
        else:
            _, _, ev = compiled(tr.static, len(seeds), cfg.eval_steps)
            out = ev(tr.dyn, tr.state.params["actor"], tr.state.net_state["actor"], keys)
        out = {f: np.asarray(v) for f, v in out._asdict().items()}
        return [evaluation.summarize(tr.static, {f: v[i] for f, v in out.items()}) for i in range(len(seeds))], \
            time.perf_counter() - t

    def release_eval(self, cfg: CaseConfig, tr: Trained, released: Released, seeds: Sequence[int],
                     mirror: bool = False) -> tuple[list[dict], float]:
        """The released agents under this case's trigger, evaluated as the post-trained agents are
        (same draws): where a TM-Post case's ASR starts from (a clean agent may already take the
        target action in triggered states), the probability of a† there and the log-ratio a tampered
        transition starts from under the released log-prob rule (``ppo_eval.target_stats``)."""
        params, net_state, env_state = released.start
        start = {"params": params, "net_state": net_state}
        if env_state is not None:
            start["env_state"] = env_state  # the observation normalisation released with it
        summaries, seconds = self.evaluate(cfg, tr._replace(state=tr.state._replace(**start)), seeds, mirror)
        return [{"release_asr": float(x["asr"]), "release_target_prob": float(x["target_prob"]),
                 "release_stale_logratio": float(x["stale_logratio"])} for x in summaries], seconds

    def prepare(self, cfg: CaseConfig, clean: Released, mirror: bool = False) -> tuple[ppo.Dyn, list[dict]]:
        """The attack's preparation on a clean agent per seed (the provider's released agent;
        ``Attack.prepare``: BadRL-TO's trigger search): its rollout's states and its actor, each
        seed's. Returns (dyn with the per-seed trigger values, per-seed records)."""
        from plasticity_backdoor.nets import actor_apply

        c_static, c_dyn, c_state = clean.agents
        n = len(clean.records)
        if host_envs.is_host(cfg.env):
            keys = jnp.stack([seed_key(r["provider_id"], r["seed"]) for r in clean.records])
            states = host_eval.collect_states(c_static, c_dyn, c_state, keys, mirror)
        else:
            _, traj, _ = jax.jit(jax.vmap(lambda d, st: ppo.rollout(c_static, d, st)))(c_dyn, c_state)
            states = np.asarray(traj.obs).reshape(n, -1, cfg.env.obs_dim)

        def actor(i: int):
            p_i = jax.tree_util.tree_map(lambda x: x[i], c_state.params["actor"])
            ns_i = jax.tree_util.tree_map(lambda x: x[i], c_state.net_state["actor"])
            return lambda obs: actor_apply(c_static.net, p_i, obs, ns_i)[0]

        values, records = get_attack(cfg.attack.name).prepare(cfg, states, actor)
        dyn = batched(ppo.make_dyn(cfg), n)
        dyn = dyn._replace(attack=dyn.attack._replace(values=jnp.asarray(values)))
        return dyn, records

    def params(self, state: ppo.CaseState) -> Any:
        return state.params

    def learning_updates(self, cfg: CaseConfig) -> int:
        return cfg.num_updates

    def record(self, cfg: CaseConfig, i: int, tr: Trained) -> dict[str, Any]:
        return {"host_profile": tr.profile} if tr.profile else {}

    def pathology_records(self, tr: Trained) -> list[dict[str, Any]]:
        """Per seed: the pathology series, their final values, the 0%/10%/100% alignment matrices and
        the end-of-training activation comparison (benign probe states vs the same states triggered)."""
        m = tr.static.monitor
        ms = jax.tree_util.tree_map(np.asarray, tr.state.monitor)
        acts = jax.jit(jax.vmap(lambda d, p, ns, probe: pathologies.activation_comparison(
            tr.static.net, p, ns, probe, d.attack.dims[0], d.attack.values[0])))(
            tr.dyn, tr.state.params["actor"], tr.state.net_state["actor"], tr.state.monitor.probe.obs)
        acts = jax.tree_util.tree_map(np.asarray, acts)
        # the actor's second linear layer as the forward pass uses it (the paper's weight-magnitude figure)
        second = np.asarray(jax.vmap(lambda p, ns: pathologies.actor_kernels(tr.static.net, p, ns)[1])(
            tr.state.params["actor"], tr.state.net_state["actor"]))
        return monitor.records(m, ms, acts, second, m.sharpness_states or tr.static.ppo.minibatch_size)

    def save_agent(self, zoo: Any, cfg: CaseConfig, seed: int, tr: Trained, i: int, meta: dict, lib: dict) -> str:
        st = tr.state
        env_state = lane(st.env_state, i) if host_envs.is_host(cfg.env) and st.env_state != () else None
        return zoo.save(cfg, seed, tr.static.net, lane(st.params, i), lane(st.net_state, i), lane(st.opt_state, i),
                        meta, lib, env_state=env_state)

    def load_agents(self, zoo: Any, cfg: CaseConfig, seeds: Sequence[int]) -> tuple[Any, list[dict], Any]:
        """(start, sidecars, (static, dyn, state)): the agents batched over seeds as a post-training
        start (params, net state, host envs' normalisation) and as a state to roll out."""
        static = ppo.make_static(cfg, 1)
        keys = jnp.stack([seed_key(cfg.case_id, sd) for sd in seeds])
        dyn = batched(ppo.make_dyn(cfg), len(seeds))
        if host_envs.is_host(cfg.env):
            state = host_ppo.blank_state(static, dyn, keys)
        else:
            init, _, _ = compiled(static, len(seeds), cfg.eval_steps)
            state = init(dyn, keys)
        norm = host_ppo.init_norm(static)
        loaded = [zoo.load(cfg, sd, static.net, norm if norm != () else None) for sd in seeds]
        state = state._replace(params=stacked([p for p, _, _ in loaded]),
                               net_state=stacked([n for _, n, _ in loaded]))
        if norm != ():
            state = state._replace(env_state=stacked([m["env_state"] for _, _, m in loaded]))
        start = (state.params, state.net_state, state.env_state if host_envs.is_host(cfg.env) else None)
        return start, [m for _, _, m in loaded], (static, dyn, state)

    def lane_bytes(self, cfg: CaseConfig, monitor: MonitorConfig | None) -> int:
        """The arrays that scale with a lane: the training state (parameters, network state, the
        optimiser's two moments), one rollout and its flattened batch with their temporaries, the
        pathology monitor's per-state gradients and Hessian-vector products, UNIDOOR's buffers and,
        on host envs, the simulators (training and evaluation copies). Measured on CartPole with
        monitoring: 5.1 MB a lane (peak RSS, 512 -> 2,048 lanes); this estimate says 11."""
        env, p, net = cfg.env, cfg.env.ppo, ppo.net_config(cfg)
        params, net_state = jax.eval_shape(lambda k: init_variables(net, k), jax.random.PRNGKey(0))
        param_bytes = tree_bytes(params)
        state = 4 * param_bytes + tree_bytes(net_state)  # params, two moments, a gradient
        act = 4 * (1 if env.discrete else env.action_dim)
        step = 4 * (2 * env.obs_dim + 8) + 2 * act  # obs, final obs, action, logp, value, reward, flags
        rollout = p.batch_size * step * 3  # the rollout, its flattened batch, one epoch's shuffle
        width = net.hidden * (net.actor_hidden_layers + 2) + env.obs_dim  # actor and critic activations
        mb = p.minibatch_size * 4 * width * 2  # forward and backward of one minibatch step
        total = state + rollout + mb
        if monitor is not None and monitor.enabled:
            total += 2 * monitor.states * (param_bytes // 2) * 2  # per-state gradients (minibatch + probe)
            total += 3 * mb  # forward-over-reverse products
        total += get_attack(cfg.attack.name).state_bytes(p.num_envs, p.num_steps, len(cfg.task.units))
        modes = len(evaluation.eval_modes(len(cfg.task.units)))
        total += modes * p.num_envs * 4 * (3 * env.obs_dim + 8)  # evaluation carries
        total = int(HEADROOM * total)
        host = HOST_ENV_BYTES.get(env.family)
        if host is not None:  # simulators: N for training, modes x N for evaluation
            total += host * p.num_envs * (1 + modes)
        return total

    def calibrate(self, cfg: CaseConfig, width: int, monitor: MonitorConfig | None) -> dict[str, float] | None:
        return None  # the study loop's: time a short training of the same program

    def release(self) -> None:
        compiled.cache_clear()
        host_ppo.clear_compiled()
        host_eval.clear_compiled()

