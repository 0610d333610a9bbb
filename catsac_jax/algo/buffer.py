"""A pure, device-resident circular replay buffer (a pytree; O(1) in capacity per add/sample).

`add` writes a batch of N transitions at (ptr + arange(N)) % capacity, so the oldest slots are
overwritten first (FIFO); `sample` draws uniformly among the filled slots. Each field keeps its
own dtype: observations float32, flags bool.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
from flax import struct

from catsac_jax.algo.transition import Transition


@struct.dataclass
class ReplayBuffer:
    data: Transition  # every leaf [capacity, ...]
    ptr: jnp.ndarray  # int32 scalar: the next slot to write
    size: jnp.ndarray  # int32 scalar: filled slots, <= capacity

    @property
    def capacity(self) -> int:
        return self.data.reward.shape[0]


def init(example: Transition, capacity: int) -> ReplayBuffer:
    """An empty buffer with `capacity` slots shaped and typed like the unbatched `example`."""
    if capacity < 1:
        raise ValueError(f"buffer capacity must be >= 1, got {capacity}")
    data = jax.tree.map(lambda x: jnp.zeros((capacity,) + x.shape, x.dtype), example)
    return ReplayBuffer(data=data, ptr=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32))


def write_indices(buffer: ReplayBuffer, n: int) -> jnp.ndarray:
    """The slots the next `add` of n transitions writes: (ptr + arange(n)) % capacity."""
    return (buffer.ptr + jnp.arange(n, dtype=jnp.int32)) % buffer.capacity


def add(buffer: ReplayBuffer, batch: Transition) -> ReplayBuffer:
    """Write the N transitions of `batch` (leading axis N <= capacity) in FIFO order."""
    n = batch.reward.shape[0]
    if n > buffer.capacity:
        raise ValueError(f"cannot add {n} transitions to a buffer of capacity {buffer.capacity}")
    chex.assert_trees_all_equal_dtypes(batch, buffer.data)
    chex.assert_trees_all_equal_shapes(
        jax.tree.map(lambda x: x[0], batch), jax.tree.map(lambda x: x[0], buffer.data)
    )
    idx = write_indices(buffer, n)
    data = jax.tree.map(lambda store, x: store.at[idx].set(x), buffer.data, batch)
    return ReplayBuffer(
        data=data,
        ptr=(buffer.ptr + n) % buffer.capacity,
        size=jnp.minimum(buffer.size + n, buffer.capacity).astype(jnp.int32),
    )


def sample_indices(buffer: ReplayBuffer, key: jax.Array, shape: tuple[int, ...]) -> jnp.ndarray:
    """Slots drawn uniformly, with replacement, among the filled ones."""
    return jax.random.randint(key, shape, 0, jnp.maximum(buffer.size, 1), dtype=jnp.int32)


def gather(buffer: ReplayBuffer, idx: jnp.ndarray) -> Transition:
    """The stored transitions at slots `idx` (any shape): leaves shaped idx.shape + [...]."""
    return jax.tree.map(lambda store: store[idx], buffer.data)


def sample(buffer: ReplayBuffer, key: jax.Array, batch_size: int) -> Transition:
    """A uniform minibatch of filled slots; leaves shaped [batch_size, ...]."""
    return gather(buffer, sample_indices(buffer, key, (batch_size,)))
