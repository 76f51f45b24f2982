"""Split a pytree into traced numbers and hashable static structure (as equinox.partition)."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


def _is_number(leaf: Any) -> bool:
    return isinstance(leaf, (jax.Array, np.ndarray, np.generic, float, int, complex)) and not isinstance(leaf, bool)


class Static(NamedTuple):
    """Hashable remainder of a pytree: its structure and its non-numeric leaves."""

    treedef: Any
    leaves: tuple  # non-numeric leaves, None where a number was taken out


def partition(tree: Any) -> tuple[list, Static]:
    """(numeric leaves, Static).  Non-numeric leaves (functions, strings) become static."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    dynamic = [leaf if _is_number(leaf) else None for leaf in leaves]
    static = tuple(None if _is_number(leaf) else leaf for leaf in leaves)
    return dynamic, Static(treedef, static)


def combine(dynamic: list, static: Static) -> Any:
    leaves = [d if s is None else s for d, s in zip(dynamic, static.leaves)]
    return jax.tree_util.tree_unflatten(static.treedef, leaves)


def anchor(tree: Any) -> jax.Array:
    """An exact float 0 that depends on every inexact leaf of tree.

    ``lax.scan``'s vmap and jvp rules find which carries are batched (or carry
    tangents) by a fixpoint: a carry that starts as a constant zero but comes
    out batched costs one more pass of batching the whole body, and in nested
    scans the passes multiply (2 x 2 x 2 for the closed loop's three levels,
    more again under jvp inside vmap).  Zeros plus this anchor start out with
    the batch and tangent structure of the inputs, so every rule settles in
    one pass.  It is exactly 0 (non-finite leaves are masked), so adding it
    changes no value.
    """
    total = jnp.zeros(())
    for leaf in jax.tree_util.tree_leaves(tree):
        if hasattr(leaf, "dtype") and jnp.issubdtype(leaf.dtype, jnp.inexact):
            total = total + jnp.sum(jnp.where(jnp.isfinite(leaf), leaf, 0.0)) * 0.0
    return total


def anchored_zeros(tree: Any, like: Any) -> Any:
    """Zeros shaped as the leaves of tree that depend on like (see :func:`anchor`)."""
    a = anchor(like)

    def zeros(x):
        z = jnp.zeros_like(x)
        return z + (a.astype(z.dtype) if jnp.issubdtype(z.dtype, jnp.inexact) else (a != 0).astype(z.dtype))

    return jax.tree_util.tree_map(zeros, tree)
