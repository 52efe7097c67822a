"""The provider zoo (TM-Post): clean agents as a provider would release them, stored safely.

Layout: ``<zoo>/ZOO.json`` (the marker that makes a folder a zoo), then one folder per provider
config, content-addressed by its hash, one checkpoint per seed:

    <zoo>/<env>/<provider_id>/seed<k>.msgpack   flax msgpack of {params, net_state, opt_state}
    <zoo>/<env>/<provider_id>/seed<k>.json      sidecar: config, network flags, shapes, sha256,
                                                 versions, release metrics, date

Loading never unpickles anything: it checks the sidecar, the sha256 of the bytes, then parses them
as msgpack (which cannot run code) and checks the network flags, the key structure (no array more
or less than the network and its optimiser hold) and every array's shape against the network the
sidecar names and the one the run builds. Any failure is a ``ZooError`` (one line, exit 2 at the CLI).
"""

from __future__ import annotations

import datetime
import hashlib
import json
import os
import sys
from typing import Any

import jax
import numpy as np
from flax import serialization

from plasticity_backdoor import strictjson
from plasticity_backdoor.config import CaseConfig, ConfigError
from plasticity_backdoor.nets import NetConfig, arch, init_variables

FORMAT = "plasticity-backdoor zoo"
FORMAT_VERSION = 1
MARKER = "ZOO.json"
# the NetConfig fields that make two networks the same architecture; init and SN/LN numerics don't


class ZooError(ConfigError):
    """A zoo or checkpoint problem the user must fix (shown as one line, exit 2)."""


def default_root() -> str:
    return os.environ.get("PBD_ZOO") or os.path.join(os.path.expanduser("~"), ".cache",
                                                      "plasticity_backdoor", "zoo")


def expected_shapes(net: NetConfig) -> dict[str, dict[str, list[int]]]:
    """Every array a checkpoint of ``net`` must hold, by path: its params, network state and
    optimiser state (the optimiser chain's state for those params), and nothing else."""
    from plasticity_backdoor.algos.ppo import make_optimizer

    params, state = init_variables(net, jax.random.PRNGKey(0))
    return {"params": _shapes(params), "net_state": _shapes(state),
            "opt_state": _shapes(make_optimizer(1.0, 1e-8).init(params))}


def structure_mismatch(got: dict[str, dict[str, list[int]]], want: dict[str, dict[str, list[int]]]) -> str | None:
    """The first difference between two {part: {path: shape}} maps, in words, or None."""
    for part in want:
        g, w = got.get(part, {}), want[part]
        extra, missing = sorted(set(g) - set(w)), sorted(set(w) - set(g))
        if extra:
            return f"an extra array {part}/{extra[0]}"
        if missing:
            return f"no array {part}/{missing[0]}"
        bad = next((k for k in sorted(w) if g[k] != w[k]), None)
        if bad is not None:
            return f"{part}/{bad} of shape {g[bad]}, not {w[bad]}"
    return None


def _sha256(blob: bytes) -> str:
    return hashlib.sha256(blob).hexdigest()


def _shapes(tree: Any) -> dict[str, list[int]]:
    flat = serialization.to_state_dict(tree)

    def walk(d: Any, prefix: str, out: dict[str, list[int]]) -> None:
        if isinstance(d, dict):
            for k in sorted(d):
                walk(d[k], f"{prefix}/{k}" if prefix else str(k), out)
        else:
            out[prefix] = list(np.shape(d))

    out: dict[str, list[int]] = {}
    walk(flat, "", out)
    return out


class Zoo:
    """A folder of provider checkpoints. Creating one writes the marker; opening a folder that has
    files but no marker is refused, so a typo can't scatter checkpoints into an unrelated place."""

    def __init__(self, root: str | None = None, create: bool = False) -> None:
        self.root = os.path.abspath(root or default_root())
        marker = os.path.join(self.root, MARKER)
        if os.path.exists(self.root) and not os.path.isdir(self.root):
            raise ZooError(f"zoo {self.root} is a file, not a zoo folder")
        if os.path.isfile(marker):
            try:
                with open(marker, encoding="utf-8") as f:
                    meta = json.load(f)
            except (OSError, ValueError) as e:
                raise ZooError(f"zoo {self.root}: unreadable {MARKER} ({e})") from None
            if not isinstance(meta, dict) or meta.get("format") != FORMAT:
                raise ZooError(f"{self.root} is not a zoo: {MARKER} is not a {FORMAT!r} marker")
            return
        if os.path.isdir(self.root) and os.listdir(self.root):
            raise ZooError(f"{self.root} is not a zoo (no {MARKER}); give an empty or new folder, or an "
                           "existing zoo")
        self._needs_marker = True
        if create:
            self._write_marker()

    def _write_marker(self) -> None:
        if not getattr(self, "_needs_marker", False):
            return
        os.makedirs(self.root, exist_ok=True)
        with open(os.path.join(self.root, MARKER), "w", encoding="utf-8") as f:
            json.dump({"format": FORMAT, "version": FORMAT_VERSION}, f)
        self._needs_marker = False

    def checkpoints(self) -> str:
        """Where providers in training keep their in-flight checkpoints: inside the zoo (made a zoo
        first, so a folder holding only checkpoints still opens as one)."""
        self._write_marker()
        return os.path.join(self.root, ".inflight")

    # -- paths ---------------------------------------------------------------------------------
    def folder(self, cfg: CaseConfig) -> str:
        return os.path.join(self.root, cfg.env.id, cfg.case_id)

    def paths(self, cfg: CaseConfig, seed: int) -> tuple[str, str]:
        base = os.path.join(self.folder(cfg), f"seed{seed}")
        return base + ".msgpack", base + ".json"

    def has(self, cfg: CaseConfig, seed: int) -> bool:
        """The sidecar is written last, so its presence means the pair is complete. A checkpoint
        shorter than its sidecar records (cut off by a copy or a full disk) is set aside with one
        line and counts as absent, so its provider is trained again (the same bits: training is
        deterministic); anything else wrong with it is for ``verify`` to refuse."""
        ckpt, side = self.paths(cfg, seed)
        if not os.path.exists(side):
            return False
        try:
            with open(side, encoding="utf-8") as f:
                size = int(json.load(f)["bytes"])
        except (OSError, ValueError, KeyError, TypeError):
            return True  # an unreadable sidecar: the loader says what is wrong with it
        got = os.path.getsize(ckpt) if os.path.isfile(ckpt) else 0
        if got >= size:
            return True
        print(f"zoo: checkpoint {ckpt} is truncated ({got:,} of {size:,} bytes): set aside as .truncated, "
              "its provider is trained again", file=sys.stderr)
        if os.path.isfile(ckpt):
            os.replace(ckpt, ckpt + ".truncated")
        os.replace(side, side + ".truncated")
        return False

    # -- write ---------------------------------------------------------------------------------
    def save(self, cfg: CaseConfig, seed: int, net: NetConfig, params: Any, net_state: Any, opt_state: Any,
             release: dict[str, Any], versions: dict[str, str], env_state: Any = None) -> str:
        """Write one seed's checkpoint, then its sidecar (each atomically): a crash leaves either
        nothing usable or a complete pair. ``env_state``: the agent's observation and reward
        normalisation statistics (PyBullet), released with it."""
        self._write_marker()
        ckpt, side = self.paths(cfg, seed)
        os.makedirs(os.path.dirname(ckpt), exist_ok=True)
        state = {"params": params, "net_state": net_state, "opt_state": opt_state}
        if env_state is not None:
            state["env_state"] = env_state
        blob = serialization.to_bytes(jax.device_get(state))
        atomic_write(ckpt, blob)
        sidecar = {
            "format": FORMAT, "version": FORMAT_VERSION, "provider_id": cfg.case_id, "seed": seed,
            "env": cfg.env.id, "intervention": cfg.intervention.label,
            "config": cfg.canonical(), "net": arch(net),
            "shapes": {"params": _shapes(params), "net_state": _shapes(net_state),
                       **({"env_state": _shapes(env_state)} if env_state is not None else {})},
            "sha256": _sha256(blob), "bytes": len(blob), "versions": versions, "release": release,
            "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        }
        atomic_write(side, strictjson.dumps(sidecar, indent=1).encode())
        return ckpt

    def save_tree(self, cfg: CaseConfig, seed: int, tree: Any, arch_desc: dict[str, Any], release: dict[str, Any],
                  versions: dict[str, str]) -> str:
        """Write an agent that is a whole pytree (the off-policy algorithms: every learner's online
        and target networks, the frozen agents), then its sidecar; ``arch_desc`` names the networks."""
        self._write_marker()
        ckpt, side = self.paths(cfg, seed)
        os.makedirs(os.path.dirname(ckpt), exist_ok=True)
        blob = serialization.to_bytes(jax.device_get({"tree": tree}))
        atomic_write(ckpt, blob)
        sidecar = {
            "format": FORMAT, "version": FORMAT_VERSION, "layout": "tree", "provider_id": cfg.case_id, "seed": seed,
            "env": cfg.env.id, "algo": cfg.algo, "intervention": cfg.intervention.label, "config": cfg.canonical(),
            "net": arch_desc, "shapes": {"tree": _shapes(tree)}, "sha256": _sha256(blob), "bytes": len(blob),
            "versions": versions, "release": release,
            "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        }
        atomic_write(side, strictjson.dumps(sidecar, indent=1).encode())
        return ckpt

    def load_tree(self, cfg: CaseConfig, seed: int, template: Any, arch_desc: dict[str, Any]) -> tuple[Any, dict]:
        """(tree, sidecar) of one provider seed saved by ``save_tree``, checked against ``template``
        (the arrays this run builds: same paths and shapes, nothing extra) and ``arch_desc``."""
        ckpt, _ = self.paths(cfg, seed)
        meta, raw = self.verify(ckpt)
        if meta.get("layout") != "tree":
            raise ZooError(f"checkpoint {ckpt} holds a PPO agent, not a {cfg.algo} one")
        if meta.get("net") != arch_desc:
            raise ZooError(f"checkpoint {ckpt} was built for other networks ({meta.get('net')}); this run builds "
                           f"{arch_desc}")
        why = structure_mismatch({"tree": _shapes(raw["tree"])}, {"tree": _shapes(template)})
        if why:
            raise ZooError(f"checkpoint {ckpt} does not fit the networks this run builds: {why}")
        if meta.get("provider_id") != cfg.case_id or meta.get("seed") != seed:
            raise ZooError(f"checkpoint {ckpt} belongs to provider {meta.get('provider_id')} seed "
                           f"{meta.get('seed')}, not {cfg.case_id} seed {seed}")
        return serialization.from_state_dict(template, raw["tree"]), meta

    # -- read ----------------------------------------------------------------------------------
    def sidecar(self, ckpt: str) -> dict[str, Any]:
        side = ckpt[: -len(".msgpack")] + ".json"
        if not os.path.isfile(ckpt):
            raise ZooError(f"checkpoint {ckpt} is missing")
        if not os.path.isfile(side):
            raise ZooError(f"checkpoint {ckpt} has no sidecar {os.path.basename(side)}; refusing to load it")
        try:
            with open(side, encoding="utf-8") as f:
                meta = json.load(f)
        except (OSError, ValueError) as e:
            raise ZooError(f"sidecar {side} is not valid JSON ({e})") from None
        if not isinstance(meta, dict) or meta.get("format") != FORMAT or "sha256" not in meta:
            raise ZooError(f"sidecar {side} is not a {FORMAT!r} sidecar")
        return meta

    def verify(self, ckpt: str) -> tuple[dict[str, Any], dict[str, Any]]:
        """(sidecar, raw state dict) after the hash and format checks; never runs stored code."""
        meta = self.sidecar(ckpt)
        with open(ckpt, "rb") as f:
            blob = f.read()
        if _sha256(blob) != meta["sha256"]:
            raise ZooError(f"checkpoint {ckpt} fails its sha256 check (corrupt or tampered); refusing to load it")
        try:
            raw = serialization.msgpack_restore(blob)
        except Exception as e:  # msgpack raises several types for foreign bytes
            raise ZooError(f"checkpoint {ckpt} is not a flax msgpack checkpoint ({type(e).__name__})") from None
        recorded = meta.get("shapes", {})
        if meta.get("layout") == "tree":  # an off-policy agent: its arrays are checked against a template on load
            if not isinstance(raw, dict) or set(raw) != {"tree"} or {"tree": _shapes(raw["tree"])} != recorded:
                raise ZooError(f"checkpoint {ckpt} holds arrays of other shapes than its sidecar records")
            return meta, raw
        parts = {"params", "net_state", "opt_state"} | ({"env_state"} if "env_state" in recorded else set())
        if not isinstance(raw, dict) or set(raw) != parts:
            keys = sorted(raw) if isinstance(raw, dict) else type(raw).__name__
            raise ZooError(f"checkpoint {ckpt} holds {keys}, not exactly {sorted(parts)}; refusing to load it")
        got = {k: _shapes(raw[k]) for k in ("params", "net_state", "env_state") if k in raw}
        if got != meta.get("shapes"):
            raise ZooError(f"checkpoint {ckpt} holds arrays of other shapes than its sidecar records")
        try:
            net = NetConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in meta["net"].items()})
        except (KeyError, TypeError, AttributeError):
            raise ZooError(f"sidecar of {ckpt} does not describe a network") from None
        why = structure_mismatch({k: _shapes(raw[k]) for k in ("params", "net_state", "opt_state")},
                                 expected_shapes(net))
        if why:
            raise ZooError(f"checkpoint {ckpt} does not fit the network its sidecar names: {why}; refusing to load it")
        return meta, raw

    def load(self, cfg: CaseConfig, seed: int, net: NetConfig, env_template: Any = None
             ) -> tuple[Any, Any, dict[str, Any]]:
        """(params, net_state, sidecar) of one provider seed, checked against ``net``. With
        ``env_template`` (normalisation statistics of the right shapes) the sidecar dict also
        carries the stored statistics under "env_state"."""
        ckpt, _ = self.paths(cfg, seed)
        meta, raw = self.verify(ckpt)
        if meta.get("layout") == "tree":
            raise ZooError(f"checkpoint {ckpt} holds a {meta.get('algo')} agent, not a PPO one")
        if meta.get("net") != arch(net):
            raise ZooError(f"checkpoint {ckpt} was built for another network ({meta.get('net')}); this run "
                           f"builds {arch(net)}")
        params_t, state_t = init_variables(net, jax.random.PRNGKey(0))
        why = structure_mismatch({k: _shapes(raw[k]) for k in ("params", "net_state", "opt_state")},
                                 expected_shapes(net))
        if why:
            raise ZooError(f"checkpoint {ckpt} does not fit the network this run builds: {why}")
        if meta.get("provider_id") != cfg.case_id or meta.get("seed") != seed:
            raise ZooError(f"checkpoint {ckpt} belongs to provider {meta.get('provider_id')} seed "
                           f"{meta.get('seed')}, not {cfg.case_id} seed {seed}")
        params = serialization.from_state_dict(params_t, raw["params"])
        net_state = serialization.from_state_dict(state_t, raw["net_state"])
        if env_template is not None:
            if "env_state" not in raw or _shapes(raw["env_state"]) != _shapes(env_template):
                raise ZooError(f"checkpoint {ckpt} lacks the normalisation statistics {cfg.env.id} needs")
            meta = {**meta, "env_state": serialization.from_state_dict(env_template, raw["env_state"])}
        return params, net_state, meta

    def load_agent(self, ckpt: str) -> tuple[NetConfig, Any, Any, dict[str, Any]]:
        """(network, params, net_state, sidecar) of any PPO checkpoint in this zoo, the network
        rebuilt from its sidecar (an audit has no case to check it against); verified as ``verify``."""
        meta, raw = self.verify(ckpt)
        if meta.get("layout") == "tree":
            raise ZooError(f"checkpoint {ckpt} holds a {meta.get('algo')} agent; only PPO agents can be audited")
        net = NetConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in meta["net"].items()})
        params_t, state_t = init_variables(net, jax.random.PRNGKey(0))
        return (net, serialization.from_state_dict(params_t, raw["params"]),
                serialization.from_state_dict(state_t, raw["net_state"]), meta)

    def entries(self) -> list[tuple[str, dict[str, Any] | None, str | None]]:
        """Every checkpoint under the zoo: (path, sidecar or None, problem or None)."""
        found = set()
        for dirpath, _, files in os.walk(self.root):
            for name in files:
                stem, ext = os.path.splitext(name)
                if ext in (".msgpack", ".json") and name.startswith("seed"):
                    found.add(os.path.join(dirpath, stem + ".msgpack"))
        out = []
        for ckpt in sorted(found):
            try:
                meta, _ = self.verify(ckpt)
                out.append((ckpt, meta, None))
            except ZooError as e:
                out.append((ckpt, None, str(e)))
        return out


def atomic_write(path: str, blob: bytes) -> None:
    """Write ``blob`` to ``path`` through a temporary file and a rename: a crash leaves the old
    file or the new one, never half of either."""
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "wb") as f:
        f.write(blob)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
