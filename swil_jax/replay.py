"""On-device FIFO replay buffer of `Transition`s (pure, jit/vmap friendly).

The capacity is the static leading size of the stored arrays
(`state.data.observation.shape[0]`); `position` and `size` are traced int32
scalars, so a buffer can be carried through `lax.scan` and vmapped over seeds.
"""
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp

from swil_jax.types import Transition


@flax.struct.dataclass
class ReplayState:
  """Ring buffer contents and counters.

  Attributes:
    data: Transition whose every field has leading axis `capacity`.
    position: int32 scalar, index the next insert writes to.
    size: int32 scalar, number of filled entries (<= capacity).
  """
  data: Transition
  position: jax.Array
  size: jax.Array

  @property
  def capacity(self) -> int:
    """Static number of slots."""
    return self.data.observation.shape[0]


def init(capacity: int, example: Transition) -> ReplayState:
  """Allocates an empty buffer of zeros.

  Args:
    capacity: number of slots (static).
    example: one Transition without batch axis (arrays or shape/dtype structs);
      only shapes and dtypes are used.

  Returns:
    ReplayState with `capacity` zero entries, position 0 and size 0.
  """
  if capacity < 1:
    raise ValueError(f'capacity must be >= 1, got {capacity}')
  data = jax.tree.map(
      lambda x: jnp.zeros((capacity,) + tuple(x.shape), x.dtype), example)
  return ReplayState(data=data, position=jnp.zeros((), jnp.int32),
                     size=jnp.zeros((), jnp.int32))


def insert(state: ReplayState, batch: Transition) -> ReplayState:
  """Writes a batch at the ring position, overwriting the oldest entries.

  Args:
    state: buffer.
    batch: Transition with leading axis E (E <= capacity; E need not divide
      the capacity).

  Returns:
    Buffer with batch[i] at slot (position + i) % capacity, position advanced
    by E modulo capacity and size min(size + E, capacity).
  """
  capacity = state.capacity
  num = batch.observation.shape[0]
  if num > capacity:
    raise ValueError(f'batch of {num} transitions exceeds capacity {capacity}')
  for name, stored, new in zip(Transition._fields, state.data, batch):
    if new.shape != (num,) + stored.shape[1:]:
      raise ValueError(f'{name}: batch shape {new.shape} does not match '
                       f'buffer entries {stored.shape[1:]} with batch {num}')
  index = (state.position + jnp.arange(num, dtype=jnp.int32)) % capacity
  data = jax.tree.map(
      lambda stored, new: stored.at[index].set(
          new.astype(stored.dtype), unique_indices=True),
      state.data, batch)
  return state.replace(
      data=data,
      position=((state.position + num) % capacity).astype(jnp.int32),
      size=jnp.minimum(state.size + num, capacity).astype(jnp.int32))


def sample(state: ReplayState, key: jax.Array, batch_size: int) -> Transition:
  """Draws `batch_size` entries uniformly (with replacement) among the filled.

  Filled entries are slots [0, size): the ring only wraps once it is full.
  On an empty buffer this returns slot 0 (zeros); the trainer prefills first.

  Args:
    state: buffer.
    key: PRNG key.
    batch_size: B (static).

  Returns:
    Transition with leading axis B.
  """
  return sample_uniform(state.data, key, batch_size, jnp.maximum(state.size, 1))


def sample_uniform(tree: Any, key: jax.Array, batch_size: int, count: Any) -> Any:
  """`batch_size` rows drawn uniformly, with replacement, from the first `count`.

  The one sampler of replay batches, demo batches (`demos.sample_expert`) and PPO's
  discriminator batches. Pure and jit/vmap friendly.

  Args:
    tree: a pytree whose leaves share a leading axis of at least `count` rows (host
      NumPy arrays are moved to the device).
    key: PRNG key.
    batch_size: B (static).
    count: how many leading rows to draw from (an int or an int32 scalar, >= 1).

  Returns:
    The pytree with leading axis B.
  """
  index = jax.random.randint(key, (batch_size,), 0, count)
  return jax.tree.map(lambda x: jnp.asarray(x)[index], tree)
