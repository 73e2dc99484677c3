"""Small numerical helpers shared by the stages: gradient-safe maths, keys, slots."""

from __future__ import annotations

import jax
import jax.numpy as jnp

# Stream numbers for jax.random.fold_in(step_key, STREAM): one per random stage, so
# adding a stage never shifts another stage's random numbers.
RAIN = 1
DIRECTION = 2
RESIDUAL = 3
SHAPES = 4
AFFINITY = 100  # used once, by init


def stage_key(key: jax.Array, step: jax.Array, stream: int) -> jax.Array:
  """The key of one random stage at one step: fold_in(fold_in(key, step), stream)."""
  return jax.random.fold_in(jax.random.fold_in(key, step), stream)


def safe_sqrt(x: jax.Array) -> jax.Array:
  """sqrt(x) for x > 0, else 0; its gradient is finite (0) where x <= 0."""
  positive = x > 0
  return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


def safe_cbrt(x: jax.Array) -> jax.Array:
  """cbrt(x) for x > 0, else 0; its gradient is finite (0) where x <= 0."""
  positive = x > 0
  return jnp.where(positive, jnp.cbrt(jnp.where(positive, x, 1.0)), 0.0)


def safe_norm(v: jax.Array) -> jax.Array:
  """Euclidean norm over the last axis, with a finite gradient at 0."""
  return safe_sqrt(jnp.sum(v * v, axis=-1))


def allocate_slots(alive: jax.Array, want: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Assigns free particle slots to requests, in request order.

  Args:
    alive: (capacity,) bool, occupied slots.
    want: (n,) bool, which requests want a slot.

  Returns:
    slot: (n,) int32, the slot granted to each request, or ``capacity`` (an
      out-of-range sentinel, dropped by scatters) where none is granted.
    granted: (n,) bool, want and a free slot was left for it.
  """
  capacity = alive.shape[0]
  free = jnp.nonzero(~alive, size=capacity, fill_value=capacity)[0]
  num_free = jnp.sum(~alive)
  rank = jnp.cumsum(want.astype(jnp.int32)) - 1
  granted = want & (rank < num_free)
  slot = jnp.where(granted, free[jnp.clip(rank, 0, capacity - 1)], capacity)
  return slot.astype(jnp.int32), granted


def random_words(key: jax.Array, shape: tuple[int, ...]) -> jax.Array:
  """One call to the PRNG: uint32 words of ``shape``.

  Each random stage draws all it needs in one call and converts the words itself
  (``unit_float``, ``small_ints``): on CPU every threefry call costs a loop, so one
  call per stage instead of one per quantity saves a large part of a step.
  """
  return jax.random.bits(key, shape, jnp.uint32)


def unit_float(words: jax.Array) -> jax.Array:
  """Uniform float32 in [0, 1) from uint32 words (24 random bits)."""
  return (words >> 8).astype(jnp.float32) * jnp.float32(2.0**-24)


def small_ints(words: jax.Array, base: int, count: int) -> jax.Array:
  """``count`` digits in [0, base) from each uint32 word (base ** count << 2**32).

  Returns an array of shape ``words.shape + (count,)``. The bias is below
  base ** count / 2 ** 32 (7e-7 for 5 digits of base 5).
  """
  digits = []
  for _ in range(count):
    digits.append((words % base).astype(jnp.int32))
    words = words // base
  return jnp.stack(digits, axis=-1)


def normal_from_words(w1: jax.Array, w2: jax.Array) -> jax.Array:
  """Standard normal float32 from two uint32 words (Box-Muller)."""
  u1 = 1.0 - unit_float(w1)  # (0, 1]
  u2 = unit_float(w2)
  return jnp.sqrt(-2.0 * jnp.log(u1)) * jnp.cos(2.0 * jnp.pi * u2)
