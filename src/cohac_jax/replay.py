"""Fixed-capacity ring buffers as pytrees, with a leading module axis.

A buffer holds `n_buffers` independent rings (one per module of a moduled level; 1 for a plain
level). Writes are in bulk: a whole episode's transitions, each tagged with its ring and a validity
mask, land in one scatter, so buffers never ride in a loop carry (SPEC section 7).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

PyTree = Any


@struct.dataclass
class Buffer:
    data: PyTree  # leaves (n_buffers, capacity, ...)
    ptr: jax.Array  # int32 (n_buffers,): next write position
    size: jax.Array  # int32 (n_buffers,): rows filled

    @property
    def capacity(self) -> int:
        return jax.tree_util.tree_leaves(self.data)[0].shape[1]

    @property
    def n_buffers(self) -> int:
        return jax.tree_util.tree_leaves(self.data)[0].shape[0]


def init(example: PyTree, capacity: int, n_buffers: int = 1) -> Buffer:
    """An empty buffer whose rows look like `example` (one transition, no leading axis)."""
    data = jax.tree_util.tree_map(
        lambda x: jnp.zeros((n_buffers, capacity, *jnp.shape(x)), jnp.result_type(x)), example
    )
    zeros = jnp.zeros((n_buffers,), jnp.int32)
    return Buffer(data, zeros, zeros)


def add(buffer: Buffer, rows: PyTree, valid: jax.Array, which: jax.Array | None = None) -> Buffer:
    """Append the valid rows of `rows` (leaves (T, ...)) to ring `which[t]` (default 0), in order."""
    n, cap = buffer.n_buffers, buffer.capacity
    which = jnp.zeros(valid.shape, jnp.int32) if which is None else which.astype(jnp.int32)
    onehot = jax.nn.one_hot(which, n, dtype=jnp.int32) * valid[:, None].astype(jnp.int32)  # (T, n)
    rank = jnp.take_along_axis(jnp.cumsum(onehot, axis=0), which[:, None], axis=1)[:, 0] - 1
    # invalid rows scatter out of bounds and are dropped; configs guarantee one episode never overfills a ring
    # (duplicate scatter indices would make the surviving row unspecified)
    pos = jnp.where(valid, (buffer.ptr[which] + rank) % cap, cap)
    count = jnp.sum(onehot, axis=0)
    # a 2-d (ring, row) scatter updates the rings in place; reshaping them to one flat axis first made XLA
    # copy every ring on every write (28 ms vs 0.1 ms for an 800k-row ring on a 2-core CPU)
    data = jax.tree_util.tree_map(
        lambda store, x: store.at[which, pos].set(x.astype(store.dtype), mode="drop"), buffer.data, rows
    )
    return Buffer(data, (buffer.ptr + count) % cap, jnp.minimum(buffer.size + count, cap))


def sample(buffer: Buffer, key: jax.Array, batch_size: int, which: jax.Array | int = 0) -> PyTree:
    """A uniform minibatch (with replacement) from ring `which`; from an empty ring, row 0 repeated."""
    return gather(buffer, sample_indices(buffer, key, batch_size, which), which)


def sample_indices(buffer: Buffer, key: jax.Array, batch_size: int, which: jax.Array | int = 0) -> jax.Array:
    """The rows `sample` draws: drawn apart from the gather, many minibatches' draws can be one batched call."""
    size = jnp.maximum(buffer.size[which], 1)
    return jax.random.randint(key, (batch_size,), 0, size)


def gather(buffer: Buffer, idx: jax.Array, which: jax.Array | int = 0) -> PyTree:
    return jax.tree_util.tree_map(lambda x: x[which, idx], buffer.data)


def size(buffer: Buffer, which: jax.Array | int = 0) -> jax.Array:
    return buffer.size[which]
