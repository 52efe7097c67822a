"""What an intervention is: a plug-in that declares its hyperparameters once and implements only the
hooks it needs, from the fixed set every algorithm calls without naming an intervention.

An intervention is one file exposing an ``Intervention`` subclass instance named ``INTERVENTION``
and one line in the registry (``interventions.REGISTRY``, or ``interventions.register`` from a
user's own module). Its hooks:

- ``net_flags(hp, placement)``: flags for the network builder (LayerNorm, Spectral Norm, Weight
  Clipping's initialisation);
- ``gradient(grad_fn, params, grads, aux, numbers)``: a second look at the gradient (SAM's gradient
  at w + eps);
- ``direction(updates, params, numbers)`` and ``adam_eps(fixed, eps)``: optimiser pieces (Weight
  Decay's decoupled term; SAM's base-Adam eps);
- ``after_update(static, dyn, params, ctx)``: after every optimizer step (ReDo, Weight Clipping,
  Shrink & Perturb), in ``rank`` order.

Its numbers reach the jitted program in two records built from its declarations: the static ones
(``HParam.static``: they shape the program, so they are part of its identity, ``IvStatic``) and
the dynamic ones (vmapped per case: ``dyn.iv[name]``, a dict keyed by the plug-in's name).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

Numbers = dict[str, jax.Array]  # a plug-in's dynamic numbers in a case's ``dyn.iv``


@dataclass(frozen=True)
class HParam:
    """One hyperparameter, declared once by the intervention that owns it: the key users write
    (``--hp``, a grid's ``variants``), its default, the paper's value, what is allowed (checked at
    the edge: a bad value exits 2 with this line) and whether it shapes the program (``static``:
    one compile per value) or is a number vmapped across cases."""

    name: str
    default: Any
    allowed: str  # what a value must be, as the error says it: ">= 0", "in [0, 1]"
    ok: Callable[[Any], bool] = lambda v: True
    static: bool = False
    alias: str = ""  # the paper's symbol (b, lambda, p)
    paper: Any = None  # None: the default is the paper's value
    doc: str = ""

    @property
    def kind(self) -> type:
        return type(self.default)

    @property
    def paper_value(self) -> Any:
        return self.default if self.paper is None else self.paper

    def parse(self, value: Any) -> Any:
        """``value`` (a TOML value or a ``--hp`` string) as this hyperparameter's type, checked."""
        from plasticity_backdoor.config import ConfigError

        try:
            if self.kind is int:
                fv = float(value)
                if not fv.is_integer() or isinstance(value, bool):
                    raise ValueError
                out: Any = int(fv)
            elif self.kind is float:
                if isinstance(value, bool):
                    raise ValueError
                out = float(value)
            else:
                out = str(value)
        except (TypeError, ValueError):
            raise ConfigError(f"intervention hyperparameter {self.name} must be {self.kind.__name__} "
                              f"{self.allowed}, got {value!r}") from None
        if not self.ok(out):
            named = f"{self.name} ({self.alias})" if self.alias else self.name
            raise ConfigError(f"{named} must be {self.allowed}, got {out!r}")
        return out


def at_least(lo: float, strict: bool = False) -> Callable[[Any], bool]:
    """``v >= lo`` (``v > lo`` when strict); NaN fails."""
    return lambda v: v > lo if strict else v >= lo


def within(lo: float, hi: float) -> Callable[[Any], bool]:
    return lambda v: lo <= v <= hi


@dataclass(frozen=True)
class Fixed:
    """A plug-in's static numbers as (name, value) pairs: hashable, so they are part of the
    program's identity; read as attributes (``fixed.period``)."""

    items: tuple[tuple[str, Any], ...] = ()

    def __getattr__(self, key: str) -> Any:
        if key.startswith("__"):
            raise AttributeError(key)
        for k, v in self.__dict__.get("items", ()):
            if k == key:
                return v
        raise AttributeError(key)


@dataclass(frozen=True)
class IvStatic:
    """The program's part of the interventions: the static ones it holds (``Intervention.static``:
    S&P, SN, LN, ReDo, SAM) with their static numbers. The dynamic ones (WC, WD) run in every
    program, switched per case by ``dyn.iv``, so None, WC, WD and their sets share one program."""

    names: tuple[str, ...] = ()
    fixed: tuple[tuple[str, Fixed], ...] = ()
    # what a run records of the burst schedule (every intervention's, in or out of the set)
    schedule: tuple[tuple[str, int], ...] = field(default=(), repr=False, compare=False)
    legacy: str = field(default="", repr=False, compare=False)  # the text checkpoints of before wrote

    def has(self, name: str) -> bool:
        return name in self.names

    def of(self, name: str) -> Fixed:
        """The static numbers of ``name`` (one the program holds)."""
        return dict(self.fixed)[name]


class HookContext(NamedTuple):
    """What a post-update hook may look at besides the parameters."""

    update: jax.Array  # the update index (unbatched across seeds, so gates stay real conds)
    key: jax.Array
    actor_hiddens: tuple  # post-activation actor hiddens of the minibatch forward (ReDo's score)


class Intervention:
    """A plasticity intervention. ``static = True`` where it changes the program (network layers, a
    second gradient, a hook): a program holds it only where its cases use it. A dynamic one runs in
    every program and must be the identity when off (``numbers(hp, on=False)``)."""

    name: str = "?"
    label: str = "?"  # the paper's name
    hparams: tuple[HParam, ...] = ()
    static: bool = False
    rank: int = 100  # where ``after_update`` runs among the others (the paper's: ReDo 0, WC 1, S&P 2)
    fixes_init: bool = False  # it draws from the program's own initialisation: WC's scheme is then static
    placed: bool = False  # the placement decides where it sits (LN, SN): "@reference" names it
    # rules of it that changed after results were first stored (``config.rule_tags``): its cases
    # carry them in their canonical config, so they got new ids and a resumed store reran them
    rule_tags: tuple[tuple[str, str], ...] = ()

    # -- numbers -------------------------------------------------------------------------------

    def fixed(self, hp: Any, num_updates: int) -> Fixed:
        """The static numbers the program holds (its static hyperparameters)."""
        return Fixed(tuple((h.name, hp[h.name]) for h in self.hparams if h.static))

    def numbers(self, hp: Any, on: bool) -> Numbers:
        """The dynamic numbers of a case (vmapped); ``on`` is False where a dynamic intervention is in
        the program but not in the case."""
        return {h.name: jnp.asarray(hp[h.name], jnp.float32) for h in self.hparams if not h.static}

    def schedule(self, hp: Any, num_updates: int) -> dict[str, int]:
        """Burst periods a run records (``intervention_schedule``)."""
        return {}

    # -- hooks ---------------------------------------------------------------------------------

    def net_flags(self, hp: Any, placement: str) -> dict[str, Any]:
        return {}

    def program_flags(self, hp: Any) -> dict[str, Any]:
        """A dynamic intervention's network flags in the shared program (its switched parts left
        out): what every case of the program is built with, on or off."""
        return {}

    def init_gate(self, numbers: Numbers) -> jax.Array | None:
        """Where a dynamic intervention switches the network's initialisation per case: its gate."""
        return None

    def gradient(self, grad_fn: Callable, params: Any, grads: Any, aux: Any, numbers: Numbers) -> tuple[Any, Any]:
        return grads, aux

    def direction(self, updates: Any, params: Any, numbers: Numbers) -> Any:
        return updates

    def adam_eps(self, fixed: Fixed, eps: float) -> float:
        return eps

    def after_update(self, static: Any, dyn: Any, params: dict, ctx: HookContext) -> dict:
        return params

    def gate(self, numbers: Numbers) -> jax.Array:
        """A dynamic intervention's switch (> 0: on); static ones are on where present."""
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
