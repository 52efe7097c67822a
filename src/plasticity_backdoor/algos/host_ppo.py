"""PPO on host envs (Box2D, PyBullet, MuJoCo): a Python loop over vector steps, and the JAX path's
own pieces everywhere else.

Per vector step the host makes two jitted calls: ``act`` (the critical path: normalise the new
observations, then ``ppo.act``: schedule, trigger, sample, tamper) and, after sending the action to
the envs, ``book`` (the previous step's ``ppo.after_env_step``: reward normalisation, the attack's
reward rule and trackers, episode bookkeeping), which runs while the envs step. The host assembles
the rollout's records; the key stream, ``finish_rollout`` (values, SleeperNets) and
``update_from_rollout`` are those of ``ppo.rollout`` and ``ppo.chunk``. Seeds are vmapped, and all
seeds' envs sit in one vector env. The evaluation protocol and the clean states BadRL-TO searches
on are ``algos/host_eval.py``.
"""

from __future__ import annotations

import functools
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from plasticity_backdoor import programs
from plasticity_backdoor.algos import host_layout, packing, ppo
from plasticity_backdoor.attacks import common as attack_common
from plasticity_backdoor.envs import normalize
from plasticity_backdoor.envs.host_envs import HostStep, HostVecEnv, seed_ints


def init_norm(static: ppo.Static) -> Any:
    env = static.env
    return normalize.init(env.obs_dim, static.ppo.num_envs) if (env.normalize_obs or env.normalize_reward) else ()


def _clip(static: ppo.Static) -> float:
    return float(static.env.obs_clip or 10.0)


def see(static: ppo.Static, norm: Any, obs: jax.Array, learn: bool = True) -> tuple[Any, jax.Array]:
    """Raw observations -> what the agent sees (normalised and clipped where the env asks for it)."""
    if not static.env.normalize_obs:
        return norm, obs
    return normalize.observe(norm, obs, _clip(static), learn)


def init(static: ppo.Static, dyn: ppo.Dyn, key: jax.Array, raw_obs: jax.Array, norm: Any) -> ppo.CaseState:
    """``ppo.init`` around an env the host has just reset; ``norm`` carries statistics over (TM-Post)."""
    k_net, _, k_run = jax.random.split(key, 3)
    norm, obs = see(static, norm, raw_obs)
    return ppo.init_with_env(static, dyn, k_net, k_run, norm, obs)


def reenter(static: ppo.Static, state: ppo.CaseState, raw_obs: jax.Array) -> ppo.CaseState:
    """A state read from a checkpoint around envs the host has just reset: the simulators' state
    is not in the arrays, so the resumed run starts fresh episodes (the statistics go on)."""
    norm, obs = see(static, state.env_state, raw_obs)
    if static.env.normalize_reward:
        norm = norm._replace(acc_return=jnp.zeros_like(norm.acc_return))
    return state._replace(env_state=norm, obs=obs.astype(jnp.float32), ep_return=jnp.zeros_like(state.ep_return),
                          ep_length=jnp.zeros_like(state.ep_length))


def actor_of(state: ppo.CaseState) -> tuple[Any, Any]:
    """What acting needs of a state (the per-step call takes only this)."""
    return state.params["actor"], state.net_state["actor"]


class Acting(NamedTuple):
    """What the critical path (raw obs -> action) reads and changes: the observation statistics and
    the attack's schedule counters. Acting never reads an attack's own trackers (``extra``), so it
    can run ahead of the bookkeeping of the previous step."""

    obs_stats: Any  # normalize.Moments, or () without observation normalisation
    attack_state: attack_common.AttackState  # with extra = ()


class Book(NamedTuple):
    """What the bookkeeping of a finished step changes, off the critical path."""

    ret: Any  # (return Moments, discounted return (N,), previous done (N,)), or ()
    extra: Any  # the attack's own trackers (UNIDOOR)
    episodes: tuple  # (return (N,), length (N,), finished returns' sum, finished count)


class Acted(NamedTuple):
    """One act's outputs that the bookkeeping needs: the mask, unit, executed and sampled action,
    the attack counters right after it and the observation statistics it used."""

    mask: jax.Array
    unit: jax.Array
    executed: jax.Array
    sampled: jax.Array
    attack_state: attack_common.AttackState
    obs_stats: Any


def record_width(static: ppo.Static) -> tuple[int, int]:
    """Columns of one env's record: [seen obs | action | logp | poisoned | tampered] written when
    acting, then [reward | terminated | truncated | final obs] when the step is finished."""
    d, a = static.env.obs_dim, (1 if static.env.discrete else static.env.action_dim)
    first = d + a + 3
    return first, first + 3 + d


def _to_rollout(static: ppo.Static, rec: jax.Array) -> ppo.Rollout:
    d, a = static.env.obs_dim, (1 if static.env.discrete else static.env.action_dim)
    col = lambda lo, hi: rec[..., lo:hi]
    action = col(d, d + a)
    action = action[..., 0].astype(jnp.int32) if static.env.discrete else action
    k = d + a
    flag = lambda j: rec[..., j] > 0.5
    return ppo.Rollout(obs=col(0, d), action=action, logp=rec[..., k], value=jnp.zeros_like(rec[..., k]),
                       reward=rec[..., k + 3], terminated=flag(k + 4), truncated=flag(k + 5),
                       final_obs=col(k + 6, k + 6 + d), poisoned=flag(k + 1), tampered=flag(k + 2))


def _flat(x: jax.Array) -> jax.Array:
    return x.astype(jnp.float32).reshape((x.shape[0], -1))


def _act(static, dyn, actor, plan, a: Acting, obs: jax.Array, t) -> tuple[Acting, Acted, jax.Array, jax.Array]:
    """``ppo.act`` on step t from what the agent sees; returns the record's first columns."""
    step_keys, draws, (eps, u) = plan
    seen, executed, logp, mask, tampered, unit, attack_state, sampled = ppo.act(
        static, dyn, {"actor": actor[0]}, {"actor": actor[1]}, obs, a.attack_state, step_keys[t, 0], draws.z[t],
        draws.pick[t], noise=(eps[t], u[t]))
    row = jnp.concatenate([seen, _flat(executed), _flat(logp), _flat(mask), _flat(tampered)], axis=1)
    acted = Acted(mask, unit, executed, sampled, attack_state, a.obs_stats)
    return a._replace(attack_state=attack_state), acted, row, executed


def _observe(static, a: Acting, raw_obs: jax.Array) -> tuple[Acting, jax.Array]:
    """Raw observations -> what the agent sees, updating the observation statistics."""
    if not static.env.normalize_obs:
        return a, raw_obs
    stats = normalize.update(a.obs_stats, raw_obs)
    return a._replace(obs_stats=stats), normalize.scale_obs(stats, raw_obs, _clip(static))


def _book(static, dyn, b: Book, acted: Acted, stats_after, env: HostStep) -> tuple[Book, jax.Array]:
    """``ppo.after_env_step`` for the step ``acted`` took: reward normalisation, the attack's reward
    rule and trackers, episode bookkeeping; returns the record's last columns. ``stats_after``: the
    observation statistics after this step's observations (they scale its final observation)."""
    done = env.terminated | env.truncated
    final = normalize.scale_obs(stats_after, env.final_obs, _clip(static)) \
        if static.env.normalize_obs else env.final_obs
    reward, ret = env.reward, b.ret
    if static.env.normalize_reward:
        moments, acc, prev = b.ret
        ns = normalize.NormState(stats_after, moments, acc, prev)
        ns, reward = normalize.reward(ns, env.reward, done, dyn.gamma)
        ret = (ns.ret, ns.acc_return, ns.prev_done)
    attack_state = acted.attack_state._replace(extra=b.extra)
    how = (acted.mask, acted.unit, acted.executed, acted.sampled)
    reward, attack_state, episodes = ppo.after_env_step(static, dyn, attack_state, how, reward, env.reward, done,
                                                        b.episodes)
    row = jnp.concatenate([_flat(reward), _flat(env.terminated), _flat(env.truncated), final], axis=1)
    return Book(ret, attack_state.extra, episodes), row


def _split(static, state: ppo.CaseState) -> tuple[Acting, Book]:
    norm = state.env_state
    a = Acting(norm.obs if static.env.normalize_obs else (), state.attack._replace(extra=()))
    ret = (norm.ret, norm.acc_return, norm.prev_done) if static.env.normalize_reward else ()
    ep = (state.ep_return, state.ep_length, jnp.zeros((), jnp.float32), jnp.zeros((), jnp.int32))
    return a, Book(ret, state.attack.extra, ep)


def _acted0(static, state: ppo.CaseState) -> Acted:
    a, _ = _split(static, state)
    n, env = static.ppo.num_envs, static.env
    action = jnp.zeros((n,), jnp.int32) if env.discrete else jnp.zeros((n, env.action_dim), jnp.float32)
    return Acted(jnp.zeros((n,), bool), state.attack.unit, action, action, a.attack_state, a.obs_stats)


class ActOut(NamedTuple):
    """Everything one act returns, packed into one float32 and one int32 vector: on this path many
    separate outputs of a call make XLA's CPU runtime run them as concurrent tasks, and each
    hand-off between threads costs more than the work (LunarLander's act: 0.19 -> 0.04 ms)."""

    acting: Acting
    mask: jax.Array
    unit: jax.Array
    executed: jax.Array
    sampled: jax.Array
    row: jax.Array  # the record's first columns for this step


def _acted_of(o: ActOut) -> Acted:
    return Acted(o.mask, o.unit, o.executed, o.sampled, o.acting.attack_state, o.acting.obs_stats)


class Layouts(NamedTuple):
    out: packing.Layout
    book: packing.Layout


def _layouts(static, one_state) -> Layouts:
    """The packing layouts for one seed's state (arrays or shapes)."""
    def first(st):
        a, _ = _split(static, st)
        acted = _acted0(static, st)
        row = jnp.zeros((static.ppo.num_envs, record_width(static)[0]), jnp.float32)
        return ActOut(a, acted.mask, acted.unit, acted.executed, acted.sampled, row)

    return Layouts(packing.layout(jax.eval_shape(first, one_state)),
                   packing.layout(jax.eval_shape(functools.partial(_split, static), one_state)[1]))


class HostView:
    """Reads chosen fields of a packed ActOut on the host ((S, ...) numpy), for the action and the
    record row: slicing two leaves instead of rebuilding the whole tree."""

    def __init__(self, lay: packing.Layout, fields: tuple[str, ...] = ("executed", "row")) -> None:
        index = jax.tree_util.tree_unflatten(lay.treedef, list(range(len(lay.specs))))
        self.fields = {name: lay.specs[getattr(index, name)] for name in fields}

    def __call__(self, packed) -> dict[str, np.ndarray]:
        f, i = (np.asarray(x) for x in packed[:2])
        out = {}
        for name, (shape, dtype, group, off) in self.fields.items():
            src = f if group == "f" else i
            size = int(np.prod(shape, dtype=np.int64))
            out[name] = src[:, off: off + size].reshape((src.shape[0],) + shape).astype(dtype, copy=False)
        return out


def _pack_out(lay: Layouts, a: Acting, acted: Acted, row) -> tuple:
    f, i, _ = packing.pack(lay.out, ActOut(a, acted.mask, acted.unit, acted.executed, acted.sampled, row))
    return f, i


def begin(static, lay: Layouts, dyn, state: ppo.CaseState):
    """Split the rollout's keys as ``ppo.rollout`` does and act on step 0 (``state.obs`` is already
    what the agent sees). Returns (plan, packed book, packed act output)."""
    _, draws, _, step_keys = ppo.rollout_keys(static, dyn, state.key)
    # the rollout's random numbers in one vectorised draw: no threefry loop on the per-step path
    plan = (step_keys, draws, jax.vmap(functools.partial(ppo.act_noise, static))(step_keys[:, 0]))
    a, b = _split(static, state)
    a, acted, row, _ = _act(static, dyn, actor_of(state), plan, a, state.obs, 0)
    return plan, packing.pack(lay.book, b), _pack_out(lay, a, acted, row)


def act(static, lay: Layouts, dyn, actor, plan, prev, t, raw_obs):
    """The critical path of vector step t: see the env's new observations, act (``prev``: the
    previous act's packed output, which carries the acting state)."""
    a, seen = _observe(static, packing.unpack(lay.out, (*prev, ())).acting, raw_obs)
    a, acted, row, _ = _act(static, dyn, actor, plan, a, seen, t)
    return _pack_out(lay, a, acted, row)


def book(static, lay: Layouts, dyn, packed_book, prev, now, env: HostStep):
    """The bookkeeping of vector step t-1 (``prev``: its act's output), run while the env steps t
    (``now``: step t's act output, whose statistics scale step t-1's final observations)."""
    acted = _acted_of(packing.unpack(lay.out, (*prev, ())))
    stats_after = packing.unpack(lay.out, (*now, ())).acting.obs_stats
    b, row = _book(static, dyn, packing.unpack(lay.book, packed_book), acted, stats_after, env)
    return packing.pack(lay.book, b), row


def finish(static, lay: Layouts, dyn, state: ppo.CaseState, last, packed_book, rec, env: HostStep, update):
    """Finish the last step, then what ``ppo.train_update`` does after its rollout (``last``: the
    last act's output; ``rec``: the (T, N, W) records the host assembled)."""
    o = packing.unpack(lay.out, (*last, ()))
    a, seen = _observe(static, o.acting, env.obs)
    b, row = _book(static, dyn, packing.unpack(lay.book, packed_book), _acted_of(o), a.obs_stats, env)
    rec = rec.at[-1, :, record_width(static)[0]:].set(row)
    next_key, _, post_key, _ = ppo.rollout_keys(static, dyn, state.key)
    attack_state = a.attack_state._replace(extra=b.extra)
    traj, attack_state = ppo.finish_rollout(static, dyn, state, _to_rollout(static, rec), attack_state, post_key)
    ep_ret, ep_len, fin_sum, fin_cnt = b.episodes
    norm = state.env_state
    if static.env.normalize_obs:
        norm = norm._replace(obs=a.obs_stats)
    if static.env.normalize_reward:
        norm = norm._replace(ret=b.ret[0], acc_return=b.ret[1], prev_done=b.ret[2])
    state = state._replace(env_state=norm, obs=seen, key=next_key, attack=attack_state, ep_return=ep_ret,
                           ep_length=ep_len)
    state, info = ppo.update_from_rollout(static, dyn, state, traj, update)
    info = {**info, "episode_return_sum": fin_sum, "episodes": fin_cnt,
            "poisoned_transitions": jnp.sum(traj.poisoned, dtype=jnp.int32),
            "tampered_transitions": jnp.sum(traj.tampered, dtype=jnp.int32)}
    return state, info


class Records:
    """The rollout's (S, T, N, W) records, filled on the host row by row."""

    def __init__(self, static: ppo.Static, s: int) -> None:
        self.first, w = record_width(static)
        self.rec = np.zeros((s, static.ppo.num_steps, static.ppo.num_envs, w), np.float32)

    def acted(self, t: int, row) -> None:
        self.rec[:, t, :, : self.first] = np.asarray(row)

    def booked(self, t: int, row) -> None:
        self.rec[:, t, :, self.first:] = np.asarray(row)


def collect(fns: dict[str, Any], lay: Layouts, env: HostVecEnv, dyn: ppo.Dyn, state: ppo.CaseState, steps: int,
            recs: Records, clock: dict[str, float] | None = None):
    """One rollout on the host: per vector step the critical call (observe, act), the action sent
    to the envs, then the previous step's bookkeeping while they step. Returns what ``finish``
    takes besides the records: (last act output, book, last env outputs)."""
    view = HostView(lay.out)
    plan, pb, prev = fns["begin"](dyn, state)
    o = view(prev)
    recs.acted(0, o["row"])
    actor = actor_of(state)
    env.send(o["executed"])
    out = env.receive()
    for t in range(1, steps):
        now = fns["act"](dyn, actor, plan, prev, np.int32(t), out.obs)
        o = view(now)
        env.send(o["executed"])
        pb, done_row = fns["book"](dyn, pb, prev, now, out)
        recs.acted(t, o["row"])
        recs.booked(t - 1, done_row)
        prev = now
        t0 = time.perf_counter()
        out = env.receive()
        if clock is not None:
            clock["env_wait_s"] = clock.get("env_wait_s", 0.0) + time.perf_counter() - t0
    return prev, pb, out


class Runner:
    """The host loop of one case: S seeds' envs in one vector env and the jitted, seed-vmapped
    pieces above (compiled ahead of time once per static signature and seed count)."""

    def __init__(self, static: ppo.Static, keys: jax.Array, mirror: bool = False, workers: int | None = None) -> None:
        """``workers``: 0 steps the envs in this process, N in N env processes; None: the layout
        ``host_layout`` measured on this machine (measured at ``init`` when nothing is cached)."""
        self.static = static
        self.seeds = seed_ints(keys)
        # mirror: two lanes of one padded member (algos.base.lanes); its envs step once
        self.env_seeds, self.copies = (self.seeds[:1], 2) if mirror else (self.seeds, 1)
        self.workers = workers
        self.env: HostVecEnv | None = None
        if workers is None:
            total = len(self.env_seeds) * static.ppo.num_envs
            self.workers = host_layout.forced(total)
            if self.workers is None:
                self.workers = host_layout.cached(static.env, total, self.copies)
        if self.workers is not None:
            self.env = self._vec_env(self.workers)
        self.fns: dict[str, Any] = {}
        self.clock: dict[str, float] = {}

    def _vec_env(self, workers: int) -> HostVecEnv:
        return HostVecEnv(self.static.env, self.static.ppo.num_envs, self.env_seeds, process=workers > 0,
                          copies=self.copies, workers=max(1, workers))

    def init(self, dyn: ppo.Dyn, keys: jax.Array, norm: Any = None) -> ppo.CaseState:
        """Reset the envs and build the seeds' states; ``norm`` carries statistics over (TM-Post)."""
        if norm is None:
            norm = jax.vmap(lambda _: init_norm(self.static))(jnp.arange(len(self.seeds)))
        start = jax.jit(jax.vmap(functools.partial(init, self.static)))
        if self.env is None:
            total = len(self.env_seeds) * self.static.ppo.num_envs
            self.workers = host_layout.choose(self.static.env, total, self.copies,
                                              lambda layouts: self._time_layouts(layouts, dyn, keys, norm, start))
            self.env = self._vec_env(self.workers)
        return start(dyn, keys, jnp.asarray(self.env.reset()), norm)

    def _time_layouts(self, layouts: list[int], dyn, keys, norm, start) -> dict[int, float]:
        """Vector steps per second of a short stretch of this case's rollout loop in each layout,
        on envs of their own (the run's envs are built afterwards, untouched by the timing)."""
        steps = min(host_layout.STEPS, self.static.ppo.num_steps)
        envs = {w: self._vec_env(w) for w in layouts}
        try:
            runs = {}
            for w, env in envs.items():
                state = start(dyn, keys, jnp.asarray(env.reset()), norm)
                fns = _compiled(self.static, len(self.seeds), dyn, state)
                collect(fns, fns["layouts"], env, dyn, state, min(host_layout.WARMUP, steps),
                        Records(self.static, len(self.seeds)))
                runs[w] = (fns, state)
            best = dict.fromkeys(envs, 0.0)
            for _ in range(host_layout.ROUNDS):
                for w, env in envs.items():
                    fns, state = runs[w]
                    recs = Records(self.static, len(self.seeds))
                    t = time.perf_counter()
                    collect(fns, fns["layouts"], env, dyn, state, steps, recs)
                    best[w] = max(best[w], steps / (time.perf_counter() - t))
            return best
        finally:
            for env in envs.values():
                env.close()

    def restart(self, state: ppo.CaseState, update: int) -> ppo.CaseState:
        """Fresh episodes for a state read from a checkpoint at ``update`` (``reenter``)."""
        raw = self.env.reset(salt=update)
        return jax.jit(jax.vmap(functools.partial(reenter, self.static)))(state, jnp.asarray(raw))

    def compile(self, dyn: ppo.Dyn, state: ppo.CaseState) -> None:
        self.fns = _compiled(self.static, len(self.seeds), dyn, state)

    def chunk(self, dyn: ppo.Dyn, state: ppo.CaseState, update) -> tuple[ppo.CaseState, dict]:
        """One rollout on the host envs and one PPO update, shaped like a JAX chunk of one update
        (info leaves (S, 1))."""
        t0 = time.perf_counter()
        recs = Records(self.static, len(self.seeds))
        last, pb, out = collect(self.fns, self.fns["layouts"], self.env, dyn, state, self.static.ppo.num_steps,
                                recs, self.clock)
        t1 = time.perf_counter()
        state, info = self.fns["finish"](dyn, state, last, pb, recs.rec, out, np.int32(update))
        jax.block_until_ready(state.params)
        self.clock["rollout_s"] = self.clock.get("rollout_s", 0.0) + t1 - t0
        self.clock["update_s"] = self.clock.get("update_s", 0.0) + time.perf_counter() - t1
        return state, {k: v[:, None] for k, v in info.items()}

    def profile(self, train_s: float) -> dict[str, float]:
        """Where the training time went: waiting for the simulator, the agent's calls and the host
        loop around them (rollout minus that wait), the closing update."""
        c = self.clock
        wait, roll, upd = c.get("env_wait_s", 0.0), c.get("rollout_s", 0.0), c.get("update_s", 0.0)
        return {"env_s": round(wait, 3), "agent_step_s": round(roll - wait, 3), "update_s": round(upd, 3),
                "other_s": round(train_s - roll - upd, 3)}

    def close(self) -> None:
        if self.env is not None:
            self.env.close()


def _env_out_shape(static: ppo.Static, s: int) -> HostStep:
    n, d = static.ppo.num_envs, static.env.obs_dim
    f = lambda *shape: jax.ShapeDtypeStruct((s, n) + shape, jnp.float32)
    b = jax.ShapeDtypeStruct((s, n), jnp.bool_)
    return HostStep(f(d), f(), b, b, f(d))


_CACHE: dict[Any, dict[str, Any]] = {}


def _compiled(static: ppo.Static, s: int, dyn: ppo.Dyn, state: ppo.CaseState) -> dict[str, Any]:
    """begin / act / book / finish, vmapped over seeds and compiled ahead of time; the per-step
    calls donate the state they replace."""
    key = (static, s)
    if key not in _CACHE:
        t0 = time.perf_counter()
        shape = lambda x: jax.ShapeDtypeStruct(np.shape(x), x.dtype)
        dyn_s, state_s = jax.tree_util.tree_map(shape, dyn), jax.tree_util.tree_map(shape, state)
        lay = _layouts(static, jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), state_s))
        vm = lambda f, axes: jax.vmap(functools.partial(f, static, lay), in_axes=axes)
        bg = jax.jit(vm(begin, (0, 0)))
        plan_s, pb_s, out_s = jax.eval_shape(bg, dyn_s, state_s)
        env_s, t_s = _env_out_shape(static, s), jax.ShapeDtypeStruct((), jnp.int32)
        rec_s = jax.ShapeDtypeStruct((s, static.ppo.num_steps, static.ppo.num_envs, record_width(static)[1]),
                                     jnp.float32)
        _CACHE[key] = {
            "layouts": lay,
            "begin": bg.lower(dyn_s, state_s).compile(),
            "act": jax.jit(vm(act, (0, 0, 0, 0, None, 0))).lower(
                dyn_s, actor_of(state_s), plan_s, out_s, t_s, env_s.obs).compile(),
            "book": jax.jit(vm(book, (0, 0, 0, 0, 0)), donate_argnums=(1,)).lower(
                dyn_s, pb_s, out_s, out_s, env_s).compile(),
            "finish": jax.jit(vm(finish, (0, 0, 0, 0, 0, 0, None))).lower(
                dyn_s, state_s, out_s, pb_s, rec_s, env_s, t_s).compile(),
        }
        programs.record(time.perf_counter() - t0)
    return _CACHE[key]


def clear_compiled() -> None:
    _CACHE.clear()


def blank_state(static: ppo.Static, dyn: ppo.Dyn, keys: jax.Array) -> ppo.CaseState:
    """Seed-batched states without envs (for agents read from a checkpoint)."""
    raw = jnp.zeros((keys.shape[0], static.ppo.num_envs, static.env.obs_dim), jnp.float32)
    norm = jax.vmap(lambda _: init_norm(static))(jnp.arange(keys.shape[0]))
    return jax.jit(jax.vmap(functools.partial(init, static)))(dyn, keys, raw, norm)
