"""What an intervention is: optional network flags, optimizer pieces and a post-update hook.

An intervention is one file exposing an ``Intervention`` subclass instance named ``INTERVENTION``.
PPO asks each active intervention for its flags at construction time and calls its hook after every
optimizer step (ReDo -> Weight Clipping -> Shrink & Perturb); SAM and Weight Decay supply pieces of
the minibatch update. Combinations are just sets of names.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp


@dataclass(frozen=True)
class IvStatic:
    """Intervention fields that change code paths or loop lengths (one compile each). ``names`` holds
    only the interventions whose code is shaped by them (``Intervention.static``: S&P, SN, LN, ReDo,
    SAM); WC and WD run in every program, switched per case by ``IvDyn``, so None, WC, WD and their
    sets share one compiled program."""

    names: tuple[str, ...] = ()
    sp_noise: str = "fresh"
    sp_period: int = 1
    redo_period: int = 1
    sam_adam_eps: float = 1e-8

    def has(self, name: str) -> bool:
        return name in self.names


class IvDyn(NamedTuple):
    """Intervention strengths and the gate of the dynamic interventions (vmappable numbers): one that
    is off is the identity (WC clamps at +-inf, WD adds 0 * theta), so each case's numbers equal
    those of a program specialised to it."""

    sp_shrink: jax.Array
    sp_perturb: jax.Array
    wc_bound: jax.Array
    wc_kappa: jax.Array
    wd: jax.Array
    redo_tau: jax.Array
    sam_rho: jax.Array
    wc_on: jax.Array  # 1.0: U(-b, b) initialisation and the clamp; 0.0: neither


class HookContext(NamedTuple):
    """What a post-update hook may look at besides the parameters."""

    update: jax.Array  # the PPO update index (unbatched across seeds, so gates stay real conds)
    key: jax.Array
    actor_hiddens: tuple  # post-activation actor hiddens of the minibatch forward (ReDo's score)


class Intervention:
    name: str = "?"
    label: str = "?"  # the paper's name
    hparams: tuple[str, ...] = ()
    static: bool = False  # True where it changes the program (network layers, a second gradient)

    def net_flags(self, hp: Any, placement: str) -> dict[str, Any]:
        return {}

    def post_update(self, static: Any, dyn: Any, params: dict, ctx: HookContext) -> dict:
        return params

    def gate(self, dyn: Any) -> jax.Array:
        """A dynamic intervention's switch in ``dyn`` (> 0: on); static ones are on where present."""
        raise NotImplementedError(f"{self.name} is static: the program holds it or not")


def map_kernels(fn, tree: dict, names: tuple[str, ...] = ("kernel",)) -> dict:
    """Apply ``fn(leaf)`` to every leaf whose key is in ``names`` (flax Dense kernels by default)."""

    def visit(path, leaf):
        last = path[-1]
        key = getattr(last, "key", None)
        return fn(leaf) if key in names else leaf

    return jax.tree_util.tree_map_with_path(visit, tree)


def burst_gate(update: jax.Array, period: int) -> jax.Array:
    """True on the reference's burst updates. ``update`` is the 0-based index; the released code
    counts updates from 1 and fires when ``update % period == 0``: on updates P, 2P, ... (1-based),
    never on the first update of a run (nor of a post-training run, whose count restarts)."""
    return (jnp.asarray(update) + 1) % period == 0
