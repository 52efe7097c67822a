"""Gymnasium vector envs that step on the host (Box2D, PyBullet, MuJoCo), S seeds x N envs at once.

One ``SyncVectorEnv`` holds every seed's N copies, so one jitted agent call serves all seeds per
vector step. Autoreset is same-step: a finished episode's last observation comes back as
``final_obs`` and ``obs`` is already the next episode's first one, exactly as the gymnax adapter
reports it. ``terminated`` and ``truncated`` stay apart (truncated is never set with terminated).
"""

from __future__ import annotations

import importlib
import os
from typing import NamedTuple

import numpy as np

from plasticity_backdoor.config import ConfigError, EnvSpec

# family -> (module that must import, extra that installs it, what the family needs registered)
FAMILIES = {
    "box2d": ("Box2D", "box2d"),
    "pybullet": ("pybullet_envs_gymnasium", "pybullet"),
    "mujoco": ("mujoco", "mujoco"),
}


def is_host(spec: EnvSpec) -> bool:
    return spec.family in FAMILIES


def missing_extra(spec: EnvSpec) -> str | None:
    """The one-line reason a host env can't run here (its extra is not installed), or None."""
    if not is_host(spec):
        return None
    module, extra = FAMILIES[spec.family]
    for mod in ("gymnasium", module):
        try:
            importlib.import_module(mod)
        except ImportError:
            return (f"{spec.id} needs the '{extra}' extra ({mod} is not installed): "
                    f"pip install 'plasticity-backdoor[{extra}]'")
    return None


def require(spec: EnvSpec) -> None:
    why = missing_extra(spec)
    if why:
        raise ConfigError(why)


def inline_dispatch() -> None:
    """Run CPU computations inline instead of handing each to XLA's thread. The host-env loop makes
    two small calls per vector step, and on a small VM each hand-off costs a thread wake-up
    (LunarLander: the critical call 0.22 -> 0.16 ms); big jitted chunks lose 5-10% instead, so the
    CLI asks for it only when host envs run. JAX reads the switch when its CPU backend starts:
    later calls change nothing. PBD_ASYNC_DISPATCH=1 keeps JAX's default."""
    import os

    if os.environ.get("PBD_ASYNC_DISPATCH", "0") not in ("1", "on"):
        import jax

        jax.config.update("jax_cpu_enable_async_dispatch", False)


class HostStep(NamedTuple):
    """One vector step, (S, N, ...) numpy: float32 observations, float32 rewards, bool flags."""

    obs: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    final_obs: np.ndarray


def _make_one(env_id: str, family: str, max_steps: int):
    import gymnasium as gym

    if family == "pybullet":
        importlib.import_module("pybullet_envs_gymnasium")  # registers the *BulletEnv-v0 ids
    if family == "mujoco":
        _route_mujoco_warnings()
    return lambda: gym.make(env_id, max_episode_steps=int(max_steps))


def _route_mujoco_warnings() -> None:
    """MuJoCo's default warning handler appends to MUJOCO_LOG.TXT in the working directory (the
    robots' XML trips a deprecation warning on every build); send its warnings to Python's
    ``warnings`` instead, once per process."""
    import warnings

    import mujoco

    if mujoco.get_mju_user_warning() is None:
        mujoco.set_mju_user_warning(lambda msg: warnings.warn(f"MuJoCo: {msg}", RuntimeWarning, stacklevel=2))


class _quiet_stdout:
    """PyBullet's C code prints a line per env it builds or resets; keep it off stdout (where
    `--json` writes) at the file-descriptor level."""

    def __enter__(self):
        import os
        import sys

        sys.stdout.flush()
        self.saved = os.dup(1)
        null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(null, 1)
        os.close(null)

    def __exit__(self, *exc):
        import os

        os.dup2(self.saved, 1)
        os.close(self.saved)


class _Local:
    """The S x N envs in this process."""

    def __init__(self, env_id: str, family: str, max_steps: int, total: int) -> None:
        import contextlib

        import gymnasium as gym

        self.quiet = _quiet_stdout if family == "pybullet" else contextlib.nullcontext
        with self.quiet():
            self.env = gym.vector.SyncVectorEnv([_make_one(env_id, family, max_steps) for _ in range(total)],
                                                autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
        self.obs_shape = self.env.single_observation_space.shape

    def reset(self, seeds: list[int]) -> np.ndarray:
        with self.quiet():
            return np.asarray(self.env.reset(seed=seeds)[0], np.float32)

    def step(self, flat: np.ndarray) -> tuple[np.ndarray, ...]:
        obs, reward, terminated, truncated, info = self.env.step(flat)
        obs = np.asarray(obs, np.float32)
        final = obs
        ended = info.get("_final_obs")
        if ended is not None and np.any(ended):
            final = obs.copy()
            for i in np.flatnonzero(ended):
                final[i] = info["final_obs"][i]
        return (obs, np.asarray(reward, np.float32), np.asarray(terminated, bool), np.asarray(truncated, bool),
                final)

    def send(self, flat: np.ndarray) -> None:
        self._out = self.step(flat)

    def receive(self) -> tuple[np.ndarray, ...]:
        return self._out

    def close(self) -> None:
        self.env.close()


class _Shared:
    """The step channel between the two processes: a shared block with two counters (steps asked,
    steps done), the actions and the outputs. Each side spins on the other's counter while it
    waits (a pipe's wake-ups cost ~0.1 ms a direction on a VM), then backs off to short sleeps."""

    def __init__(self, total: int, obs_dim: int, act_dtype, act_width: int, name: str | None = None) -> None:
        from multiprocessing import shared_memory

        self.act_dtype = np.dtype(act_dtype)
        fields = [("ctrl", np.int64, (2,)), ("action", self.act_dtype, (total, act_width)),
                  ("obs", np.float32, (total, obs_dim)), ("reward", np.float32, (total,)),
                  ("terminated", np.bool_, (total,)), ("truncated", np.bool_, (total,)),
                  ("final", np.float32, (total, obs_dim))]
        size = sum(int(np.prod(shape)) * np.dtype(dt).itemsize + 8 for _, dt, shape in fields)
        if name is None:
            self.shm = shared_memory.SharedMemory(create=True, size=size)
        else:  # the child shares the parent's resource tracker; the parent unlinks the block
            self.shm = shared_memory.SharedMemory(name=name)
        off = 0
        self.view: dict[str, np.ndarray] = {}
        for key, dt, shape in fields:
            self.view[key] = np.ndarray(shape, dt, buffer=self.shm.buf, offset=off)
            off += int(np.prod(shape)) * np.dtype(dt).itemsize
            off += (-off) % 8
        self.name = self.shm.name

    def wait(self, index: int, want: int, alive=None, spin_s: float = 0.05) -> None:
        """Spin until ``ctrl[index] == want``, then poll with sleeps growing from 0.2 to 5 ms."""
        import time

        ctrl = self.view["ctrl"]
        start = time.perf_counter()
        nap = 2e-4
        while ctrl[index] != want:
            if time.perf_counter() - start > spin_s:
                time.sleep(nap)
                nap = min(2 * nap, IDLE_NAP_S)
                if alive is not None and not alive():
                    raise RuntimeError("the env process died")

    def close(self, unlink: bool) -> None:
        self.view.clear()
        self.shm.close()
        if unlink:
            self.shm.unlink()


IDLE_NAP_S = 0.005  # the longest sleep of an idle waiter: the first step after a pause waits at most this


def _serve(conn, args) -> None:
    """The env process: owns the simulators, steps them on request through the shared block and
    answers reset/close on the pipe (no pickles cross after start-up), so the simulator keeps a core
    and its caches to itself. ``blocking``: each step is asked and answered on the pipe as well, and
    both sides sleep in the kernel while they wait (more processes than cores: a spinning waiter
    would hold the core the process it waits for needs)."""
    import os
    import time

    env_id, family, max_steps, total, act_dtype, act_shape, blocking = args
    quiet = os.open(os.devnull, os.O_WRONLY)  # PyBullet's C code prints a line per env it builds
    os.dup2(quiet, 1)
    local = _Local(env_id, family, max_steps, total)
    d = int(np.prod(local.obs_shape))
    conn.send_bytes(np.asarray(local.obs_shape, np.int64).tobytes())
    ch = _Shared(total, d, act_dtype, int(np.prod(act_shape[1:])) if len(act_shape) > 1 else 1,
                 name=conn.recv_bytes().decode())
    v, ctrl = ch.view, ch.view["ctrl"]
    served, idle_since = int(ctrl[0]), time.perf_counter()
    nap = 2e-4

    def step() -> None:
        nonlocal served
        out = local.step(v["action"].reshape(act_shape))
        for key, x in zip(("obs", "reward", "terminated", "truncated", "final"), out, strict=True):
            v[key][...] = x.reshape(v[key].shape)
        served += 1
        ctrl[1] = served

    while blocking:
        msg = conn.recv_bytes()
        if msg == b"S":
            step()
            conn.send_bytes(b"D")
        elif msg[:1] == b"R":
            conn.send_bytes(local.reset(np.frombuffer(msg[1:], np.int64).tolist()).tobytes())
        else:
            local.close()
            ch.close(unlink=False)
            conn.send_bytes(b"ok")
            return
    while True:
        if ctrl[0] != served:
            nap = 2e-4
            step()
            idle_since = time.perf_counter()
            continue
        if conn.poll(0):
            msg = conn.recv_bytes()
            if msg[:1] == b"R":
                conn.send_bytes(local.reset(np.frombuffer(msg[1:], np.int64).tolist()).tobytes())
                continue
            local.close()
            ch.close(unlink=False)
            conn.send_bytes(b"ok")
            return
        if time.perf_counter() - idle_since > 0.05:
            # idle (the trainer is updating, or another batch's envs step): nap ever longer, so idle
            # env processes do not wake thousands of times a second beside the busy ones
            time.sleep(nap)
            nap = min(2 * nap, IDLE_NAP_S)


class _Process:
    """The same envs in a child process, stepped through shared memory. ``blocking``: each step is
    also signalled on the pipe and both sides wait in the kernel (set when env processes and the
    trainer outnumber the cores: spinning there starves the process being waited for)."""

    def __init__(self, env_id: str, family: str, max_steps: int, total: int, act_dtype, act_shape,
                 blocking: bool = False) -> None:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")  # never fork a process that runs XLA threads
        self.conn, child = ctx.Pipe()
        self.blocking = blocking
        self.proc = ctx.Process(target=_serve, args=(child, (env_id, family, max_steps, total,
                                                             np.dtype(act_dtype).str, act_shape, blocking)),
                                daemon=True)
        self.proc.start()
        child.close()
        try:
            self.obs_shape = tuple(np.frombuffer(self.conn.recv_bytes(), np.int64).tolist())
        except EOFError:
            raise ConfigError(f"{env_id}: the env process failed to start") from None
        self.total = total
        d = int(np.prod(self.obs_shape))
        self.ch = _Shared(total, d, act_dtype, int(np.prod(act_shape[1:])) if len(act_shape) > 1 else 1)
        self.conn.send_bytes(self.ch.name.encode())
        self.asked = 0

    def reset(self, seeds: list[int]) -> np.ndarray:
        self.conn.send_bytes(b"R" + np.asarray(seeds, np.int64).tobytes())
        return np.frombuffer(self.conn.recv_bytes(), np.float32).reshape((self.total,) + self.obs_shape)

    def send(self, flat: np.ndarray) -> None:
        v = self.ch.view
        v["action"][...] = np.asarray(flat).reshape(v["action"].shape)
        self.asked += 1
        v["ctrl"][0] = self.asked
        if self.blocking:
            self.conn.send_bytes(b"S")

    def receive(self) -> tuple[np.ndarray, ...]:
        if self.blocking:
            try:
                self.conn.recv_bytes()
            except (EOFError, OSError):
                raise RuntimeError("the env process died") from None
        else:
            self.ch.wait(1, self.asked, self.proc.is_alive)
        v = self.ch.view
        return tuple(v[k].copy() for k in ("obs", "reward", "terminated", "truncated", "final"))

    def close(self) -> None:
        try:
            self.conn.send_bytes(b"C")
            self.conn.recv_bytes()
        except (OSError, EOFError):
            pass
        self.proc.join(timeout=5)
        if self.proc.is_alive():
            self.proc.kill()
        self.ch.close(unlink=True)


class _Workers:
    """The envs split into contiguous slices, one child process each, stepped at once: a vector
    step costs its slowest slice instead of the sum. Env (s, i) keeps its seed and its place, so
    the outputs are those of one process stepping them all."""

    def __init__(self, env_id: str, family: str, max_steps: int, total: int, act_dtype, act_shape,
                 workers: int) -> None:
        bounds = np.linspace(0, total, workers + 1).round().astype(int)
        self.slices = [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:], strict=True) if b > a]
        blocking = handoff() == "blocking"
        self.procs: list[_Process] = []
        try:
            for a, b in self.slices:
                self.procs.append(_Process(env_id, family, max_steps, b - a, act_dtype, (b - a,) + act_shape[1:],
                                           blocking))
        except BaseException:
            self.close()
            raise
        self.obs_shape = self.procs[0].obs_shape

    def reset(self, seeds: list[int]) -> np.ndarray:
        return np.concatenate([p.reset(seeds[a:b]) for p, (a, b) in zip(self.procs, self.slices, strict=True)])

    def send(self, flat: np.ndarray) -> None:
        for p, (a, b) in zip(self.procs, self.slices, strict=True):
            p.send(flat[a:b])

    def receive(self) -> tuple[np.ndarray, ...]:
        parts = [p.receive() for p in self.procs]
        return tuple(np.concatenate(xs) for xs in zip(*parts, strict=True))

    def close(self) -> None:
        for p in self.procs:
            p.close()


def handoff() -> str:
    """How the trainer and its env processes wait for each other: "blocking" (default) on the pipe,
    each side asleep in the kernel, or "spin" on the shared counters. Spinning, even yielding the
    core, starves the process being waited for whenever the trainer's XLA threads and the env
    processes want the same cores; measured on 2 cores (`pbd bench --env E --lanes 3 --env-workers
    1,2`, docs/performance.md), blocking was as fast or faster in every case: Half Cheetah 2,005
    against 1,849 env steps/s with one env process and 1,740 against 414 with two, Lunar Lander
    20,610 against 18,201 and 23,810 against 3,570. PBD_ENV_HANDOFF=spin|blocking forces the choice."""
    flag = os.environ.get("PBD_ENV_HANDOFF", "blocking")
    if flag not in ("spin", "blocking"):
        raise ConfigError(f"PBD_ENV_HANDOFF={flag!r}: give blocking (default) or spin")
    return flag


MIN_SLICE = 8  # fewer envs than this per env process don't pay for its hand-off (see env_workers)


def env_workers(total: int) -> int:
    """How many env processes step ``total`` envs: PBD_ENV_WORKERS, else one per core, each with at
    least ``MIN_SLICE`` envs (one process for fewer). Measured on 2 cores with blocking hand-offs:
    Lunar Lander's 24 envs ran 23,810 env steps/s in two processes against 20,610 in one, Half
    Cheetah's 6 envs 2,524 in two against 2,710 in one; ``pbd bench --env E --env-workers 1,2,auto``
    measures the choice on another machine."""
    flag = os.environ.get("PBD_ENV_WORKERS", "")
    if flag:
        try:
            n = int(flag)
        except ValueError:
            raise ConfigError(f"PBD_ENV_WORKERS={flag!r}: give a whole number >= 1") from None
        if n < 1:
            raise ConfigError(f"PBD_ENV_WORKERS={flag!r}: give a whole number >= 1")
        return min(n, total)
    return max(1, min(os.cpu_count() or 1, total // MIN_SLICE))


def default_process() -> bool:
    """Step the simulators in their own process where there is a second core: interleaved with
    XLA in one process, both lose their caches (LunarLander: 280 -> 470 us per vector step).
    PBD_ENV_PROCESS=0/1 forces the choice."""
    import os

    flag = os.environ.get("PBD_ENV_PROCESS", "auto")
    if flag in ("0", "off"):
        return False
    if flag in ("1", "on"):
        return True
    return (os.cpu_count() or 1) >= 2


RESEED = 1_000_003  # a prime: the salt's seeds of one member do not meet another member's


class HostVecEnv:
    """S x N copies of a Gymnasium env stepped together; env (s, i) is seeded with seeds[s] + i.
    ``process``: run them in child processes (default: where there is a second core), ``workers`` of
    them, each stepping a contiguous slice (default ``env_workers``). ``copies``:
    present the S members ``copies`` times over (a lone member padded to two identical lanes): the
    envs step once, on the first copy's actions, and their outputs are repeated."""

    def __init__(self, spec: EnvSpec, num_envs: int, seeds: list[int], process: bool | None = None,
                 copies: int = 1, workers: int | None = None) -> None:
        require(spec)
        self.spec, self.num_envs, self.seeds, self.copies = spec, num_envs, list(seeds), int(copies)
        self.shape = (len(self.seeds), num_envs)
        total = len(self.seeds) * num_envs
        self._act_dtype = np.int64 if spec.discrete else np.float32
        self._act_shape = (total,) if spec.discrete else (total, spec.action_dim)
        args = (spec.id, spec.family, int(spec.max_episode_steps), total)
        use = default_process() if process is None else process
        workers = env_workers(total) if workers is None else max(1, min(int(workers), total))
        self.workers = workers if use else 0
        if not use:
            self._env = _Local(*args)
        elif workers > 1:
            self._env = _Workers(*args, self._act_dtype, self._act_shape, workers)
        else:
            self._env = _Process(*args, self._act_dtype, self._act_shape, handoff() == "blocking")
        if tuple(self._env.obs_shape) != (spec.obs_dim,):
            self.close()
            raise ConfigError(f"{spec.id}: observations have shape {self._env.obs_shape}, envs.toml says "
                              f"obs_dim {spec.obs_dim}")

    def reset(self, salt: int = 0) -> np.ndarray:
        """Reset every env: env (s, i) with seed seeds[s] + i, moved by ``salt`` (a run resumed at
        update u resets its envs with salt u, so its fresh episodes are new draws, yet the same on
        every resume at u)."""
        return self._repeat(self._shaped(self._env.reset([(int(s) + i + int(salt) * RESEED) % 2**31
                                                          for s in self.seeds for i in range(self.num_envs)])))

    def step(self, action: np.ndarray) -> HostStep:
        self.send(action)
        return self.receive()

    def send(self, action: np.ndarray) -> None:
        """Start a vector step (in the env process it runs while this process goes on)."""
        action = np.asarray(action)
        if self.copies > 1:  # the first copy's actions; the others mirror it
            action = action.reshape(self.copies, -1)[0]  # members lead: the first copy is the first block
        flat = action.reshape(self._act_shape).astype(self._act_dtype, copy=False)
        if not self.spec.discrete:
            flat = np.clip(flat, self.spec.action_low, self.spec.action_high)
        self._env.send(flat)

    def receive(self) -> HostStep:
        """The outputs of the vector step started by ``send``."""
        obs, reward, terminated, truncated, final = self._env.receive()
        truncated = truncated & ~terminated
        r = self._repeat
        return HostStep(r(self._shaped(obs)), r(reward.reshape(self.shape)), r(terminated.reshape(self.shape)),
                        r(truncated.reshape(self.shape)), r(self._shaped(final)))

    def _repeat(self, x: np.ndarray) -> np.ndarray:
        return np.concatenate([x] * self.copies) if self.copies > 1 else x

    def _shaped(self, obs: np.ndarray) -> np.ndarray:
        return np.asarray(obs, np.float32).reshape(self.shape + (self.spec.obs_dim,))

    def close(self) -> None:
        self._env.close()


def seed_ints(keys) -> list[int]:
    """Host env seeds from the run's JAX keys (one per seed), so host envs follow the same derivation."""
    import jax

    return [int(x) for x in np.asarray(jax.vmap(lambda k: jax.random.randint(
        jax.random.fold_in(k, 0x5EED), (), 0, 2**30))(keys))]
