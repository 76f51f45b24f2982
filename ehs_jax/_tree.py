"""Split a pytree into traced numbers and hashable static structure (as equinox.partition)."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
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
