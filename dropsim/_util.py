"""Small numerical helpers shared by the stages: gradient-safe maths, keys, slots."""

from __future__ import annotations

import math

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
  """The key of one random stage at one step: fold_in(fold_in(key, step), stream).

  Bit for bit ``jax.random.fold_in`` twice (tests/test_random.py checks it), computed
  by ``fold_in`` below.
  """
  return fold_in(fold_in(key, step), stream)


# Threefry-2x32, unrolled. jax lowers its threefry primitive on CPU to a rolled
# 5-iteration while loop (to keep compile times short), and each loop costs ~0.1 ms
# per call on these CPUs: with 4 random stages that was ~10% of a step. Written out
# in jnp ops, XLA fuses the 20 rounds into the consumer. Same algorithm and
# constants as jax._src.random.threefry2x32 (Salmon et al. 2011).
_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))


def _rotl(x: jax.Array, d: int) -> jax.Array:
  return (x << jnp.uint32(d)) | (x >> jnp.uint32(32 - d))


def threefry2x32(k1: jax.Array, k2: jax.Array, x1: jax.Array, x2: jax.Array):
  """The Threefry-2x32 block cipher (20 rounds) on uint32 words, elementwise.

  Equals jax's ``threefry2x32_p`` bit for bit; broadcasts like jnp arithmetic.
  """
  ks = (k1, k2, k1 ^ k2 ^ jnp.uint32(0x1BD11BDA))
  x1, x2 = x1 + ks[0], x2 + ks[1]
  for i in range(5):
    for r in _ROTATIONS[i % 2]:
      x1 = x1 + x2
      x2 = _rotl(x2, r) ^ x1
    x1 = x1 + ks[(i + 1) % 3]
    x2 = x2 + ks[(i + 2) % 3] + jnp.uint32(i + 1)
  return x1, x2


def _is_raw_threefry(key: jax.Array) -> bool:
  return key.dtype == jnp.uint32 and key.shape[-1:] == (2,)


def fold_in(key: jax.Array, data) -> jax.Array:
  """``jax.random.fold_in`` for raw threefry key data (..., 2) uint32, unrolled.

  Other keys (typed, or another PRNG implementation) go to ``jax.random.fold_in``.
  """
  if not _is_raw_threefry(key):
    return jax.random.fold_in(key, data)
  data = jnp.asarray(data).astype(jnp.uint32)
  b1, b2 = threefry2x32(key[..., 0], key[..., 1], jnp.zeros_like(data), data)
  return jnp.stack([b1, b2], axis=-1)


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
  """One call to the PRNG: uint32 words of ``shape``, ``jax.random.bits(key, shape)``.

  Each random stage draws all it needs in one call and converts the words itself
  (``unit_float``, ``small_ints``). Raw threefry keys take the unrolled
  ``threefry2x32`` (bit for bit jax's partitionable threefry: counter i -> the
  words of threefry(key, (0, i)) xor-ed); other keys go to ``jax.random.bits``.
  """
  if not _is_raw_threefry(key) or key.ndim != 1:
    return jax.random.bits(key, shape, jnp.uint32)
  size = math.prod(shape)
  if size >= 2**32:
    raise ValueError(f"random_words: {size} words is more than one counter word holds")
  counts = jax.lax.iota(jnp.uint32, size).reshape(shape)
  b1, b2 = threefry2x32(key[0], key[1], jnp.zeros_like(counts), counts)
  return computed_once(b1 ^ b2)


def computed_once(x: jax.Array) -> jax.Array:
  """``x``, unchanged, but computed into a buffer of its own by XLA.

  XLA:CPU fuses cheap elementwise producers into every consumer, recomputing them
  per output element: the 20 threefry rounds behind a word were evaluated once per
  digit and per term of a cumsum in ``assign_drop_shapes`` (0.47 ms against 0.06 ms
  for that stage alone). A reduction is never fused into its consumers, so this
  max over (x, 0), the identity for unsigned words, is computed once and read.
  (``lax.optimization_barrier`` does not survive to XLA:CPU's fusion pass.)
  """
  return jnp.max(jnp.stack([x, jnp.zeros_like(x)]), axis=0)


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
