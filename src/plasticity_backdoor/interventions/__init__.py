"""Plasticity interventions: one file each, combinations as sets, one registry.

``resolve("lac")`` / ``resolve("layer_norm+sam")`` gives the canonical set; ``make_static`` and
``make_dyn`` turn a config into what PPO's jitted functions take.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from plasticity_backdoor.config import ConfigError, InterventionConfig, InterventionHParams
from plasticity_backdoor.interventions import (
    layer_norm,
    redo,
    sam,
    shrink_perturb,
    spectral_norm,
    weight_clipping,
    weight_decay,
)
from plasticity_backdoor.interventions.base import HookContext, Intervention, IvDyn, IvStatic
from plasticity_backdoor.interventions.combinations import COMBINATIONS, SINGLE

REGISTRY: dict[str, Intervention] = {m.INTERVENTION.name: m.INTERVENTION for m in (
    shrink_perturb, weight_clipping, spectral_norm, weight_decay, layer_norm, redo, sam)}
POST_UPDATE_ORDER = ("redo", "weight_clipping", "shrink_perturb")
KNOWN = ("none",) + SINGLE + tuple(COMBINATIONS)

assert tuple(REGISTRY) == SINGLE


def resolve(spec: str) -> tuple[str, ...]:
    """A name, a combination or a '+'-joined set -> the canonical ordered set of single interventions."""
    parts = [p.strip() for p in spec.split("+")] if spec else ["none"]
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
    return tuple(n for n in SINGLE if n in seen)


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


def config(spec: str, placement: str = "paper", hp: InterventionHParams | None = None) -> InterventionConfig:
    names = resolve(spec)
    return InterventionConfig(names=names, placement=placement, hp=hp or InterventionHParams(),
                              hparam_names=hparams_of(names), spec=canonical(spec))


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
    return tuple(k for n in names for k in REGISTRY[n].hparams)


def net_flags(iv: InterventionConfig) -> dict:
    flags: dict = {}
    for n in iv.names:
        flags.update(REGISTRY[n].net_flags(iv.hp, iv.placement))
    return flags


def make_static(iv: InterventionConfig, num_updates: int) -> IvStatic:
    """The program's part: the static interventions only (``Intervention.static``) and the burst
    periods (every case of a budget has the same default ones); SAM's Adam eps only under SAM."""
    hp = iv.hp
    names = tuple(n for n in iv.names if REGISTRY[n].static)
    return IvStatic(names=names, sp_noise=hp.sp_noise,
                    sp_period=hp.sp_period or max(1, num_updates // 10),
                    redo_period=hp.redo_period or max(1, num_updates // 5),
                    sam_adam_eps=float(hp.sam_adam_eps) if "sam" in names else IvStatic.sam_adam_eps)


def make_dyn(iv: InterventionConfig) -> IvDyn:
    """The numbers, with the dynamic interventions' gates: off, each is the identity (WD's
    coefficient is 0, WC's clamp +-inf)."""
    f = lambda x: jnp.asarray(x, jnp.float32)
    hp = iv.hp
    return IvDyn(sp_shrink=f(hp.sp_shrink), sp_perturb=f(hp.sp_perturb), wc_bound=f(hp.wc_bound),
                 wc_kappa=f(hp.wc_kappa), wd=f(hp.wd if "weight_decay" in iv.names else 0.0),
                 redo_tau=f(hp.redo_tau), sam_rho=f(hp.sam_rho), wc_on=f(1.0 if "weight_clipping" in iv.names else 0.0))


def apply_hooks(static: Any, dyn: Any, params: dict, ctx: HookContext) -> dict:
    """The interventions' hooks after an optimizer step, in order ReDo -> WC -> S&P, on one
    {"actor", "critic"} parameter tree. ``static`` carries ``iv`` and ``fresh_params(key, dyn)`` (each
    algorithm's own initialisation), ``dyn`` carries ``iv``. A static hook runs where the program has
    it; Weight Clipping runs in every program, gated by ``dyn``. The key each hook sees is folded as
    it would be with only the case's own hooks present."""
    for name in POST_UPDATE_ORDER:
        iv = REGISTRY[name]
        if iv.static and not static.iv.has(name):
            continue
        folded = jax.random.fold_in(ctx.key, len(name))
        ctx = ctx._replace(key=folded if iv.static else jnp.where(iv.gate(dyn) > 0, folded, ctx.key))
        params = iv.post_update(static, dyn, params, ctx)
    return params
