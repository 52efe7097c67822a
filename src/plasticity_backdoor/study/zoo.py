"""The provider zoo (TM-Post): clean agents as a provider would release them, stored safely.

Layout: ``<zoo>/ZOO.json`` (the marker that makes a folder a zoo), then one folder per provider
config, content-addressed by its hash, one checkpoint per seed:

    <zoo>/<env>/<provider_id>/seed<k>.msgpack   flax msgpack of {params, net_state, opt_state}
    <zoo>/<env>/<provider_id>/seed<k>.json      sidecar: config, network flags, shapes, sha256,
                                                 versions, release metrics, date

Each checkpoint carries its provider's identity (``identity``: provider id, seed, env steps) in
its own bytes, checked against its sidecar, its place in the zoo and the run that asks for it, so
a checkpoint of another provider copied in place (its sidecar's hash forged to match) is refused.
Checkpoints written before it have none: for them the sidecar alone speaks, and for the published
zoos ``published_providers.json`` (committed) names every file's sha256.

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
IDENTITY = "identity"  # the checkpoint's own record of whose agent it is
MANIFEST = os.path.join(os.path.dirname(os.path.abspath(__file__)), "published_providers.json")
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


def identity(cfg: CaseConfig, seed: int) -> dict[str, Any]:
    """Whose agent a checkpoint holds: the provider config's id, the seed, the env steps trained."""
    return {"provider_id": cfg.case_id, "seed": int(seed), "steps": int(cfg.total_timesteps)}


def is_cut_off(blob: bytes) -> bool:
    """Whether ``blob`` is the start of a msgpack document (a checkpoint cut off by a copy or a full
    disk): the first object is still incomplete at its end. A file that is anything else (a pickle,
    whose first byte msgpack reads as an empty map, a text) holds a complete first object or fails."""
    import msgpack

    reader = msgpack.Unpacker(raw=False, strict_map_key=False)
    reader.feed(blob)
    try:
        reader.unpack()
    except msgpack.OutOfData:
        return True
    except Exception:  # not msgpack at all
        return False
    return False


def published(root: str) -> dict[str, str] | None:
    """{checkpoint path inside the zoo: sha256} when ``root`` is a published zoo (its path ends with
    one the committed manifest names), else None."""
    try:
        with open(MANIFEST, encoding="utf-8") as f:
            zoos = json.load(f)["zoos"]
    except (OSError, ValueError, KeyError):
        return None
    parts = os.path.normpath(root).split(os.sep)
    for name, files in zoos.items():
        tail = name.split("/")
        if parts[-len(tail):] == tail:
            return files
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
        deterministic). Only a file whose bytes start a msgpack document is taken for cut off: a
        smaller file of another kind (a pickle) is refused; anything else is for ``verify``."""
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
        if got and not is_cut_off(open(ckpt, "rb").read()):
            raise ZooError(f"checkpoint {ckpt} is smaller than its sidecar records ({got:,} of {size:,} bytes) and "
                           "is not a cut-off checkpoint (its bytes do not start a flax msgpack): refusing it; remove "
                           "it and its sidecar to train its provider again")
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
        blob = serialization.to_bytes({**jax.device_get(state), IDENTITY: identity(cfg, seed)})
        atomic_write(ckpt, blob)
        sidecar = {
            "format": FORMAT, "version": FORMAT_VERSION, "provider_id": cfg.case_id, "seed": seed,
            IDENTITY: identity(cfg, seed), "env": cfg.env.id, "intervention": cfg.intervention.label,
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
        blob = serialization.to_bytes({"tree": jax.device_get(tree), IDENTITY: identity(cfg, seed)})
        atomic_write(ckpt, blob)
        sidecar = {
            "format": FORMAT, "version": FORMAT_VERSION, "layout": "tree", "provider_id": cfg.case_id, "seed": seed,
            IDENTITY: identity(cfg, seed),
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
        if meta.get("provider_id") != cfg.case_id or meta.get("seed") != seed or \
                meta.get(IDENTITY, identity(cfg, seed)) != identity(cfg, seed):
            raise ZooError(f"checkpoint {ckpt} belongs to provider {meta.get('provider_id')} seed "
                           f"{meta.get('seed')} ({meta.get(IDENTITY, {}).get('steps', '?')} steps), not {cfg.case_id} "
                           f"seed {seed} ({cfg.total_timesteps} steps)")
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
        if isinstance(raw, dict):
            self._check_identity(ckpt, meta, raw)
            raw = {k: v for k, v in raw.items() if k != IDENTITY}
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

    def _check_identity(self, ckpt: str, meta: dict[str, Any], raw: dict[str, Any]) -> None:
        """The checkpoint's own identity against its sidecar and its place in the zoo, and a
        published zoo's file against the committed manifest: a valid checkpoint of another provider
        copied in place (its sidecar's hash forged to match) is refused here."""
        side = {k: meta.get(k) for k in ("provider_id", "seed")}
        own = meta.get(IDENTITY)
        if own is not None and (not isinstance(own, dict) or {k: own.get(k) for k in side} != side):
            raise ZooError(f"sidecar of {ckpt} names provider {side['provider_id']} seed {side['seed']} but records "
                           f"the identity {own}; refusing it")
        folder, stem = os.path.basename(os.path.dirname(ckpt)), os.path.basename(ckpt)[: -len(".msgpack")]
        if (folder, stem) != (side["provider_id"], f"seed{side['seed']}"):
            raise ZooError(f"checkpoint {ckpt} sits at {folder}/{stem}, but its sidecar describes provider "
                           f"{side['provider_id']} seed {side['seed']}; refusing it")
        if raw.get(IDENTITY) != own:
            got = raw.get(IDENTITY) or "no identity (a checkpoint older than the sidecar)"
            raise ZooError(f"checkpoint {ckpt} holds {got}, but its sidecar describes {own}: another provider's "
                           "checkpoint in its place; refusing it")
        # a published zoo: the manifest is the word on every file it lists, and on any file without an
        # identity of its own; a provider trained into the zoo since (a campaign's next setting) carries
        # its identity, checked above, and loads as in any zoo
        files = published(self.root)
        if files is not None:
            rel = os.path.relpath(ckpt, self.root).replace(os.sep, "/")
            if (rel in files or own is None) and files.get(rel) != meta["sha256"]:
                listed = "another sha256" if rel in files else "no such checkpoint, and it records no identity"
                raise ZooError(f"checkpoint {ckpt} is not the published provider: the repository's manifest "
                               f"(study/{os.path.basename(MANIFEST)}) lists {listed} there; refusing it")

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
        if meta.get("provider_id") != cfg.case_id or meta.get("seed") != seed or \
                meta.get(IDENTITY, identity(cfg, seed)) != identity(cfg, seed):
            raise ZooError(f"checkpoint {ckpt} belongs to provider {meta.get('provider_id')} seed "
                           f"{meta.get('seed')} ({meta.get(IDENTITY, {}).get('steps', '?')} steps), not {cfg.case_id} "
                           f"seed {seed} ({cfg.total_timesteps} steps)")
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
