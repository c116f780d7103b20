"""Slot i of a pytree stacked over the detector's modules: read it, write it, choose between two trees."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

Array = jax.Array
PyTree = Any


def slot(tree: PyTree, i: Array) -> PyTree:
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def set_slot(tree: PyTree, i: Array, sub: PyTree) -> PyTree:
    return jax.tree_util.tree_map(lambda x, y: x.at[i].set(y), tree, sub)


def select(pred: Array, a: PyTree, b: PyTree) -> PyTree:
    return jax.tree_util.tree_map(lambda x, y: jnp.where(pred, x, y), a, b)
