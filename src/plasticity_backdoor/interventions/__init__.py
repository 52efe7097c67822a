"""Plasticity interventions: one file each (a plug-in owning its hyperparameters and hooks),
combinations as sets, one registry.

``resolve("lac")`` / ``resolve("layer_norm+sam")`` gives the canonical set; ``make_static`` and
``make_dyn`` turn a config into what the algorithms' jitted functions take, and the hook functions
below (``gradient``, ``direction``, ``adam_eps``, ``apply_hooks``, ``program_net_flags``,
``init_gate``) are what they call, never naming an intervention.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from plasticity_backdoor import plugins
from plasticity_backdoor.config import ConfigError, HParams, InterventionConfig
from plasticity_backdoor.interventions import (
    layer_norm,
    redo,
    sam,
    shrink_perturb,
    spectral_norm,
    weight_clipping,
    weight_decay,
)
from plasticity_backdoor.interventions.base import HookContext, HParam, Intervention, IvStatic
from plasticity_backdoor.interventions.combinations import COMBINATIONS, SINGLE

# the registry, in the canonical order of a set (the paper's seven first)
REGISTRY: dict[str, Intervention] = {m.INTERVENTION.name: m.INTERVENTION for m in (
    shrink_perturb, weight_clipping, spectral_norm, weight_decay, layer_norm, redo, sam)}
KNOWN = ("none",) + SINGLE + tuple(COMBINATIONS)

assert tuple(REGISTRY) == SINGLE


def register(plugin: Intervention) -> Intervention:
    """Add a user's intervention (the one registry line of its own file); it comes after the
    paper's seven in a set's canonical order, and its hyperparameters join ``--hp``'s."""
    global KNOWN
    if not plugin.name.isidentifier() or plugin.name in KNOWN:
        raise ConfigError(f"intervention name {plugin.name!r} is taken or not an identifier; taken: {', '.join(KNOWN)}")
    clash = sorted({h.name for h in plugin.hparams} & set(HPARAMS))
    if clash:
        raise ConfigError(f"intervention {plugin.name!r} declares hyperparameter {clash[0]!r}, which "
                          f"{HPARAMS[clash[0]][0]} already declares")
    REGISTRY[plugin.name] = plugin
    HPARAMS.update({h.name: (plugin.name, h) for h in plugin.hparams})
    KNOWN = (*KNOWN, plugin.name)
    return plugin


def post_update_order() -> tuple[str, ...]:
    """The interventions whose ``after_update`` runs, in the paper's order (ReDo -> Weight Clipping
    -> Shrink & Perturb), a user's after them, whatever order a set is named in."""
    hooked = [n for n, iv in REGISTRY.items() if type(iv).after_update is not Intervention.after_update]
    return tuple(sorted(hooked, key=lambda n: (REGISTRY[n].rank, list(REGISTRY).index(n))))


# every hyperparameter, by the key users write: (the intervention declaring it, its declaration)
HPARAMS: dict[str, tuple[str, HParam]] = {h.name: (n, h) for n, iv in REGISTRY.items() for h in iv.hparams}


def hparams(values: dict[str, Any] | None = None) -> HParams:
    """Every declared hyperparameter at its default, ``values`` (user key=value pairs, strings or
    TOML values) on top, each parsed and checked by its declaration: an unknown key or a bad value
    is one line naming what is allowed."""
    if any(k not in HPARAMS for k in values or {}):
        plugins.load()
    out = {k: h.default for k, (_, h) in HPARAMS.items()}
    for k, v in (values or {}).items():
        if k not in HPARAMS:
            raise ConfigError(f"unknown intervention hyperparameter {k!r}; known: {', '.join(HPARAMS)}")
        out[k] = HPARAMS[k][1].parse(v)
    return HParams(tuple(out.items()))


def resolve(spec: str) -> tuple[str, ...]:
    """A name, a combination or a '+'-joined set -> the canonical ordered set of single interventions."""
    parts = [p.strip() for p in spec.split("+")] if spec else ["none"]
    if any(part not in KNOWN for part in parts):
        plugins.load()  # a user's intervention registers when its module is imported
    seen: dict[str, str] = {}
    for part in parts:
        if part == "none" and len(parts) == 1:
            return ()
        if part not in KNOWN or part == "none":
            raise ConfigError(f"unknown intervention {part!r}; known: {', '.join(KNOWN)} "
                              "(join several with '+')")
        for name in COMBINATIONS.get(part, (part,)):
            if name in seen:
                raise ConfigError(f"intervention set {spec!r} names {name} twice "
                                  f"(via {seen[name]} and {part})")
            seen[name] = part
    return tuple(n for n in REGISTRY if n in seen)


def canonical(spec: str) -> str:
    """The one spelling of the set ``spec`` names, so that every spelling of a set is one case (one
    case id, one random stream, the same bits): the set's own name where it has one (a single
    intervention, or the combination with exactly these members: ``layer_norm+weight_clipping`` is
    ``lac``), else its members joined by '+' in the fixed order (``sam + layer_norm`` is
    ``layer_norm+sam``). Spaces around the names are dropped; the names the grids use are their
    own canonical spelling, so every stored case keeps its id."""
    names = resolve(spec)
    if not names:
        return "none"
    if len(names) == 1:
        return names[0]
    for combo, members in COMBINATIONS.items():
        if set(members) == set(names):
            return combo
    return "+".join(names)


def config(spec: str, placement: str = "paper", hp: HParams | None = None) -> InterventionConfig:
    names = resolve(spec)
    full = hparams(dict(hp.items) if hp is not None else None)
    return InterventionConfig(names=names, placement=placement, hp=full, hparam_names=hparams_of(names),
                              spec=canonical(spec), placed=tuple(n for n in names if REGISTRY[n].placed),
                              tags=tuple(dict(t for n in names for t in REGISTRY[n].rule_tags).items()))


def env_hparams(env: Any, spec: str) -> dict[str, Any]:
    """The env's own defaults for exactly the set ``spec`` names (the reference clips its PyBullet
    robots at kappa = 40 for Weight Clipping alone; Lac, SLac, SSW keep 20); the user's values go on
    top. A set matches by its resolved members, so ``weight_clipping`` matches and ``lac`` does not."""
    names = resolve(spec)
    for key, values in getattr(env, "intervention_hparams", ()):
        if resolve(key) == names:
            return dict(values)
    return {}


def hparams_of(names: tuple[str, ...]) -> tuple[str, ...]:
    return tuple(h.name for n in names for h in REGISTRY[n].hparams)


def _hp(iv: InterventionConfig) -> HParams:
    """The set's hyperparameters, every declared one present (a bare ``InterventionConfig()`` too)."""
    return iv.hp if len(iv.hp.items) == len(HPARAMS) else hparams(dict(iv.hp.items))


def net_flags(iv: InterventionConfig) -> dict:
    hp, flags = _hp(iv), {}
    for n in iv.names:
        flags.update(REGISTRY[n].net_flags(hp, iv.placement))
    return flags


def fixes_init(names: tuple[str, ...]) -> bool:
    """Whether the program holds the dynamic interventions' initialisation schemes itself (a set with
    an intervention that draws from the program's own initialisation: Shrink & Perturb's theta_fresh,
    whose draw from a data-selected pair of schemes differed from the specialised one in the last
    bits, ``benchmarks/program_equivalence.py``)."""
    return any(REGISTRY[n].fixes_init for n in names)


def program_net_flags(iv: InterventionConfig) -> dict:
    """The network flags of the program a case shares with others: the static interventions' own,
    and each dynamic intervention's shared part (its switched parts are per case, ``init_gate``),
    except where ``fixes_init``: then the case's own flags."""
    if fixes_init(iv.names):
        return net_flags(iv)
    hp, flags = _hp(iv), {}
    for n in iv.names:
        if REGISTRY[n].static:
            flags.update(REGISTRY[n].net_flags(hp, iv.placement))
    for plugin in REGISTRY.values():
        if not plugin.static:
            flags.update(plugin.program_flags(hp))
    return flags


def _in_program(names: tuple[str, ...]) -> tuple[str, ...]:
    """The interventions a program with the static ones ``names`` runs: those, and every dynamic one."""
    return tuple(n for n, iv in REGISTRY.items() if n in names or not iv.static)


def make_static(iv: InterventionConfig, num_updates: int) -> IvStatic:
    """The program's part: the static interventions of the set and their static numbers (the burst
    periods from the run's number of updates)."""
    hp = _hp(iv)
    names = tuple(n for n in iv.names if REGISTRY[n].static)
    return IvStatic(names=names, fixed=tuple((n, REGISTRY[n].fixed(hp, num_updates)) for n in names),
                    schedule=tuple(schedule(iv, num_updates).items()), legacy=_legacy_text(names, hp, num_updates))


def make_dyn(iv: InterventionConfig) -> dict[str, dict[str, jax.Array]]:
    """The case's numbers, keyed by intervention: those of the static interventions the program
    holds and of every dynamic one, each of which is the identity where the case lacks it."""
    hp = _hp(iv)
    static = tuple(n for n in iv.names if REGISTRY[n].static)
    return {n: REGISTRY[n].numbers(hp, n in iv.names) for n in _in_program(static)}


def schedule(iv: InterventionConfig, num_updates: int) -> dict[str, int]:
    """The burst periods a run records, of every intervention that has one."""
    hp, out = _hp(iv), {}
    for plugin in REGISTRY.values():
        out.update(plugin.schedule(hp, num_updates))
    return out


# -- the hooks the algorithms call ---------------------------------------------------------------


def gradient(static: IvStatic, dyn_iv: dict, grad_fn: Callable, params: Any, grads: Any, aux: Any
             ) -> tuple[Any, Any]:
    """The gradient after the program's interventions' second looks (SAM: at w + eps).
    ``grad_fn(p) -> (grads, aux)`` is the algorithm's gradient at ``p`` on the same minibatch."""
    for n in _in_program(static.names):
        grads, aux = REGISTRY[n].gradient(grad_fn, params, grads, aux, dyn_iv[n])
    return grads, aux


def direction(static: IvStatic, dyn_iv: dict, updates: Any, params: Any) -> Any:
    """The optimizer's direction with the interventions' terms (Weight Decay: + wd * theta, 0 when off)."""
    for n in _in_program(static.names):
        updates = REGISTRY[n].direction(updates, params, dyn_iv[n])
    return updates


def adam_eps(static: IvStatic, eps: float) -> float:
    """The base Adam's eps under the program's interventions (SAM's: 1e-8, the reference)."""
    for n in static.names:
        eps = REGISTRY[n].adam_eps(static.of(n), eps)
    return eps


def init_gate(static: IvStatic, dyn_iv: dict) -> jax.Array | None:
    """Where the program draws both initialisations and keeps one per case: the gate (Weight
    Clipping's U(-b, b) where on), else None (the program's own scheme)."""
    if fixes_init(static.names):
        return None
    for n in _in_program(static.names):
        gate = REGISTRY[n].init_gate(dyn_iv[n])
        if gate is not None:
            return gate
    return None


def apply_hooks(static: Any, dyn: Any, params: dict, ctx: HookContext) -> dict:
    """The interventions' hooks after an optimizer step, in ``post_update_order``, on one
    {"actor", "critic"} parameter tree. ``static`` carries ``iv`` and ``fresh_params(key, dyn)`` (each
    algorithm's own initialisation), ``dyn`` carries ``iv``. A static hook runs where the program has
    it; a dynamic one in every program, gated by ``dyn``. The key each hook sees is folded as it
    would be with only the case's own hooks present."""
    for name in post_update_order():
        iv = REGISTRY[name]
        if iv.static and not static.iv.has(name):
            continue
        folded = jax.random.fold_in(ctx.key, len(name))
        gated = folded if iv.static else jnp.where(iv.gate(dyn.iv[name]) > 0, folded, ctx.key)
        ctx = ctx._replace(key=gated)
        params = iv.after_update(static, dyn, params, ctx)
    return params


def _legacy_text(names: tuple[str, ...], hp: HParams, num_updates: int) -> str:
    """How the program's interventions read in checkpoints written before the plug-ins owned their
    numbers (one flat record of every intervention's), so those checkpoints resume."""
    eps = float(hp["sam_adam_eps"]) if "sam" in names else 1e-8
    sp, redo = hp["sp_period"] or max(1, num_updates // 10), hp["redo_period"] or max(1, num_updates // 5)
    return (f"IvStatic(names={names!r}, sp_noise={hp['sp_noise']!r}, sp_period={sp!r}, redo_period={redo!r}, "
            f"sam_adam_eps={eps!r})")


# the flat record's fields in its leaf order, each as (intervention, number): checkpoints of before
LEGACY_DYN = (("shrink_perturb", "sp_shrink"), ("shrink_perturb", "sp_perturb"), ("weight_clipping", "wc_bound"),
              ("weight_clipping", "wc_kappa"), ("weight_decay", "wd"), ("redo", "redo_tau"), ("sam", "sam_rho"),
              ("weight_clipping", "on"))


def from_legacy(leaves: list, template: dict) -> dict:
    """The interventions' part of a checkpoint's dynamic config as it was before the plug-ins owned
    their numbers (one flat record of eight, ``LEGACY_DYN``), as ``template`` (today's dict keyed by
    intervention): each number from its old place."""
    old = dict(zip(LEGACY_DYN, leaves, strict=True))
    return {n: {k: old.get((n, k), v) for k, v in rec.items()} for n, rec in template.items()}
