"""Ring buffer of the last M batches, and its time-ordered view for the V-trace scan."""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from .rollout import Transition


class ReplayBuffer(struct.PyTreeNode):
    data: Transition  # every leaf [M, T, E, ...]
    slot_valid: jax.Array  # [M] bool
    write_ptr: jax.Array  # int32: the slot the next batch goes to (= the oldest slot once full)

    @property
    def num_slots(self) -> int:
        return self.slot_valid.shape[0]


def init_buffer(example_batch: Transition, num_slots: int) -> ReplayBuffer:
    data = jax.tree_util.tree_map(lambda x: jnp.zeros((num_slots,) + x.shape, x.dtype), example_batch)
    return ReplayBuffer(data, jnp.zeros((num_slots,), bool), jnp.zeros((), jnp.int32))


def add_batch(buffer: ReplayBuffer, batch: Transition) -> ReplayBuffer:
    ptr = buffer.write_ptr
    data = jax.tree_util.tree_map(lambda buf, x: jax.lax.dynamic_update_index_in_dim(buf, x, ptr, 0),
                                  buffer.data, batch)
    return ReplayBuffer(data, buffer.slot_valid.at[ptr].set(True), (ptr + 1) % buffer.num_slots)


def slot_order(buffer: ReplayBuffer) -> jax.Array:
    """Slot indices oldest → newest. Never-written slots come first, so they never feed valid rows
    in the backward V-trace recursion."""
    return (buffer.write_ptr + jnp.arange(buffer.num_slots)) % buffer.num_slots


def time_ordered(buffer: ReplayBuffer) -> tuple[Transition, jax.Array]:
    """The buffer as one stream: leaves [M·T, E, ...] oldest → newest (the newest batch is the
    last T rows), and slot validity [M] in that order."""
    order = slot_order(buffer)

    def flat(x):
        x = jnp.take(x, order, axis=0)
        return x.reshape((x.shape[0] * x.shape[1],) + x.shape[2:])

    return jax.tree_util.tree_map(flat, buffer.data), buffer.slot_valid[order]
