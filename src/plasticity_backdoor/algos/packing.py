"""A pytree as one float32 and one int32 vector (and its big leaves by themselves), for the host
path's per-step jitted calls: a call's cost on the CPU grows with its outputs (about 1.5 us per
array), so small state travels packed; big leaves (UNIDOOR's reward buffer) travel as themselves."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

BIG = 1024  # a leaf with more elements than this travels by itself


class Layout(NamedTuple):
    treedef: Any
    specs: tuple  # per leaf: (shape, dtype, group "f" | "i" | "big", offset)


def layout(tree: Any) -> Layout:
    """Where each leaf of ``tree`` goes: the float vector, the int vector, or by itself (``BIG``)."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    specs, off = [], {"f": 0, "i": 0}
    for x in leaves:
        shape, dtype = tuple(np.shape(x)), np.dtype(x.dtype)
        size = int(np.prod(shape, dtype=np.int64))
        group = "big" if size > BIG else ("f" if jnp.issubdtype(dtype, jnp.floating) else "i")
        specs.append((shape, dtype, group, off.get(group, 0)))
        if group != "big":
            off[group] += size
    return Layout(treedef, tuple(specs))


def pack(lay: Layout, tree: Any) -> tuple[jax.Array, jax.Array, tuple]:
    """``tree`` as (float32 vector, int32 vector, its big leaves), as ``lay`` says."""
    leaves = jax.tree_util.tree_leaves(tree)
    f = [jnp.ravel(x).astype(jnp.float32) for x, sp in zip(leaves, lay.specs, strict=True) if sp[2] == "f"]
    i = [jnp.ravel(x).astype(jnp.int32) for x, sp in zip(leaves, lay.specs, strict=True) if sp[2] == "i"]
    cat = lambda xs, dt: jnp.concatenate(xs) if xs else jnp.zeros((0,), dt)
    return cat(f, jnp.float32), cat(i, jnp.int32), tuple(x for x, sp in zip(leaves, lay.specs, strict=True)
                                                      if sp[2] == "big")


def unpack(lay: Layout, packed: tuple) -> Any:
    """The tree ``pack`` packed, each leaf in its own shape and dtype again."""
    f, i, big = packed
    big = iter(big)
    out = []
    for shape, dtype, group, off in lay.specs:
        if group == "big":
            out.append(next(big))
            continue
        size = int(np.prod(shape, dtype=np.int64))
        src = f if group == "f" else i
        out.append(jax.lax.dynamic_slice_in_dim(src, off, size).reshape(shape).astype(dtype))
    return jax.tree_util.tree_unflatten(lay.treedef, out)
