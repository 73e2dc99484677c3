"""Small numerical helpers shared by the stages: gradient-safe maths, keys, slots."""

from __future__ import annotations

import math
import operator

import jax
import jax.numpy as jnp
import numpy as np

from dropsim import xla_cpu

# Stream numbers for jax.random.fold_in(step_key, STREAM): one per random stage, so
# adding a stage never shifts another stage's random numbers.
RAIN = 1
DIRECTION = 2
RESIDUAL = 3
SHAPES = 4
AFFINITY = 100  # used once, by init
WIND = 102  # the gust modes of a run (dropsim.drive), once per run (101 is taken by init)


def stage_key(key: jax.Array, step: jax.Array, stream: int) -> jax.Array:
  """The key of one random stage at one step: fold_in(fold_in(key, step), stream).

  Bit for bit ``jax.random.fold_in`` twice (tests/test_random.py checks it), computed
  by ``fold_in`` below.
  """
  return fold_in(fold_in(key, step), stream)


# Threefry-2x32, unrolled (``dropsim.xla_cpu``: ``unrolled_threefry``, with the
# measurement). Same algorithm and constants as jax._src.random.threefry2x32
# (Salmon et al. 2011).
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

  Other keys (typed, or another PRNG implementation) go to ``jax.random.fold_in``,
  as all do with ``xla_cpu`` ``unrolled_threefry`` off.
  """
  if not _is_raw_threefry(key) or not xla_cpu.ACTIVE.unrolled_threefry:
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


PREFIX_BLOCK = 32  # entries summed per block by ``prefix_sum``


def prefix_sum(x: jax.Array) -> jax.Array:
  """Inclusive prefix sums along axis 0: (n,) or (n, k) ints or bools -> int32.

  ``jnp.cumsum(x, axis=0)``, exactly, in fewer XLA:CPU kernels (``xla_cpu``:
  ``blocked_prefix_sums``): the sums within blocks of ``PREFIX_BLOCK`` entries as
  one masked reduction, plus the prefix sums of the block totals (recursively).
  """
  if jnp.issubdtype(x.dtype, jnp.floating):
    raise TypeError(f"prefix_sum: integer or bool entries only, got {x.dtype}")
  x = x.astype(jnp.int32)
  if not xla_cpu.ACTIVE.blocked_prefix_sums:
    return jnp.cumsum(x, axis=0, dtype=jnp.int32)
  n, rest = x.shape[0], x.shape[1:]
  b = max(1, min(n, PREFIX_BLOCK))
  a = -(-n // b)
  ones = (1,) * len(rest)
  y = jnp.pad(x, ((0, a * b - n),) + ((0, 0),) * len(rest)).reshape((a, b) + rest)
  upto = (jnp.arange(b)[:, None] <= jnp.arange(b)[None, :]).reshape((1, b, b) + ones)
  sums = jnp.sum(jnp.where(upto, y[:, :, None], 0), axis=1)  # (a, b, ...) within blocks
  if a > 1:
    totals = sums[:, -1]
    sums = sums + (prefix_sum(totals) - totals)[:, None]  # the blocks before
  return sums.reshape((a * b,) + rest)[:n]


def first_true(mask: jax.Array, size: int, fill: int) -> jax.Array:
  """(size,) int32: the indices of the first ``size`` True entries of the 1-D
  ``mask`` in order, then ``fill``; ``jnp.nonzero(mask, size=size,
  fill_value=fill)[0]`` through ``prefix_sum``."""
  if not xla_cpu.ACTIVE.blocked_prefix_sums:
    return jnp.nonzero(mask, size=size, fill_value=fill)[0].astype(jnp.int32)
  return ranked_indices(mask, prefix_sum(mask) - 1, size, fill)


def ranked_indices(mask: jax.Array, rank: jax.Array, size: int, fill: int) -> jax.Array:
  """(size,) int32: each True entry's index i of the 1-D ``mask`` at position
  ``rank[i]`` (its count of True entries before it), those ranked ``size`` on
  dropped, ``fill`` where none lands: ``first_true`` from ranks however they were
  counted."""
  at = jnp.where(mask & (rank < size), rank, size)
  return jnp.full((size,), fill, jnp.int32).at[at].set(
      jnp.arange(mask.shape[0], dtype=jnp.int32), mode="drop", unique_indices=True)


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
  free = first_true(~alive, capacity, capacity)
  num_free = jnp.sum(~alive)
  rank = prefix_sum(want) - 1
  granted = want & (rank < num_free)
  slot = jnp.where(granted, free[jnp.clip(rank, 0, capacity - 1)], capacity)
  return slot.astype(jnp.int32), granted


def random_words(key: jax.Array, shape: tuple[int, ...]) -> jax.Array:
  """One call to the PRNG: uint32 words of ``shape``, ``jax.random.bits(key, shape)``.

  Each random stage draws all it needs in one call and converts the words itself
  (``unit_float``, ``small_ints``). Raw threefry keys take the unrolled
  ``threefry2x32`` (bit for bit jax's partitionable threefry: counter i -> the
  words of threefry(key, (0, i)) xor-ed); other keys go to ``jax.random.bits``,
  as all do with ``xla_cpu`` ``unrolled_threefry`` off.
  """
  if not _is_raw_threefry(key) or key.ndim != 1 or not xla_cpu.ACTIVE.unrolled_threefry:
    return jax.random.bits(key, shape, jnp.uint32)
  size = math.prod(shape)
  if size >= 2**32:
    raise ValueError(f"random_words: {size} words is more than one counter word holds")
  counts = jax.lax.iota(jnp.uint32, size).reshape(shape)
  b1, b2 = threefry2x32(key[0], key[1], jnp.zeros_like(counts), counts)
  return computed_once(b1 ^ b2)


def uniform(key: jax.Array, shape: tuple[int, ...], minval: float = 0.0,
            maxval: float = 1.0) -> jax.Array:
  """``jax.random.uniform(key, shape, float32, minval, maxval)`` bit for bit, from
  :func:`random_words`: the same 23 mantissa bits, shift, scale and clamp as jax's
  ``_uniform``. For raw threefry keys the words come from the unrolled cipher:
  jax's own lowering compiled to four LLVM kernels of 0.28-0.39 s in ``init`` (the
  ``xla_cpu`` ``unrolled_threefry`` workaround; off, jax's ``bits``)."""
  words = random_words(key, shape)
  one = jnp.uint32(0x3F800000)  # the bits of 1.0f: exponent 0, the words' top 23 bits
  floats = jax.lax.bitcast_convert_type((words >> jnp.uint32(32 - 23)) | one,
                                        jnp.float32) - jnp.float32(1.0)
  lo, hi = jnp.float32(minval), jnp.float32(maxval)
  return jnp.maximum(lo, floats * (hi - lo) + lo)


def normal(key: jax.Array, shape: tuple[int, ...]) -> jax.Array:
  """``jax.random.normal(key, shape, float32)`` bit for bit: sqrt(2) erfinv(u), u
  from :func:`uniform` on [nextafter(-1, 0), 1), as jax's ``_normal_real``."""
  lo = float(np.nextafter(np.float32(-1.0), np.float32(0.0)))
  u = uniform(key, shape, lo, 1.0)
  return jnp.float32(np.sqrt(2.0)) * jax.lax.erf_inv(u)


def computed_once(x: jax.Array) -> jax.Array:
  """``x``, unchanged, but computed into a buffer of its own by XLA.

  XLA:CPU fuses cheap elementwise producers into every consumer, recomputing them
  per output element (``dropsim.xla_cpu``: ``computed_once``, with the
  measurement). A reduction is never fused into its consumers, so this max over
  (x, 0), the identity for unsigned words, is computed once and read; with the
  workaround off it is ``x``. (``lax.optimization_barrier`` does not survive to
  XLA:CPU's fusion pass.)
  """
  if not xla_cpu.ACTIVE.computed_once:
    return x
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


def static_steps(caller: str, num_steps) -> int:
  """``num_steps`` as a Python int >= 0; TypeError / ValueError naming ``caller``."""
  try:
    num_steps = operator.index(num_steps)
  except TypeError:
    raise TypeError(f"{caller}: num_steps must be a static int, got "
                    f"{type(num_steps).__name__} {num_steps!r}") from None
  if num_steps < 0:
    raise ValueError(f"{caller}: num_steps must be >= 0, got {num_steps}")
  return num_steps


def is_traced(tree) -> bool:
  """Whether any leaf of ``tree`` is a tracer (the call is inside a user's ``jit``,
  ``vmap``, ``grad`` or ``scan``)."""
  return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(tree))


def eager_count(num_steps: int, observe, inputs):
  """A rollout's step count as an int32 loop bound (np.int32) where it can be one:
  called eagerly (no tracer in ``inputs``), without ``observe`` (whose stacked
  observations need the count static) and below 2**31. Else None: the static scan.
  ``num_steps``: from :func:`static_steps`."""
  if observe is None and num_steps < 2**31 and not is_traced(inputs):
    return np.int32(num_steps)
  return None


# Static callables ------------------------------------------------------------------

class StaticCallable:
  """A function as a static argument of ``jax.jit``, equal to another when both
  would trace alike.

  ``jit`` hashes a static argument to find its compiled executable. A function
  hashes by identity, so ``rollout(..., observe=lambda s: s.step)`` in a loop would
  compile once per call (a new lambda each time). This wrapper compares functions
  by what they compute instead: the same code object, defaults, globals dict and
  closure values (compared by type and ``==``; functions in the closure compared
  the same way). A closure value that is not hashable (an array, a list) makes the
  function compare by identity, as ``jit`` would. ``functools.partial`` objects
  compare by function, arguments and keywords; other callables by their own
  ``__eq__`` and ``__hash__``.

  Like ``jit`` itself, this assumes a function's globals do not change meaning
  between calls.
  """

  __slots__ = ("fn", "_key", "_hash")

  def __init__(self, fn):
    if not callable(fn):
      raise TypeError(f"expected a callable, got {type(fn).__name__} {fn!r}")
    self.fn = fn
    self._key = _callable_key(fn, 0)
    try:
      self._hash = hash(self._key)
    except TypeError:  # an unhashable closure value or partial argument
      self._key = ("object", id(fn))
      self._hash = hash(self._key)

  def __call__(self, *args, **kwargs):
    return self.fn(*args, **kwargs)

  def __hash__(self):
    return self._hash

  def __eq__(self, other):
    if not isinstance(other, StaticCallable):
      return NotImplemented
    if self._key[0] == "object" or other._key[0] == "object":
      return self.fn is other.fn
    return self._key == other._key

  def __repr__(self):
    return f"StaticCallable({self.fn!r})"


def _callable_key(fn, depth: int):
  """A hashable description of what ``fn`` computes (see StaticCallable)."""
  import functools
  import types
  if depth > 8:  # a deep or self-referencing chain of closures: identity
    return ("object", id(fn))
  if isinstance(fn, types.FunctionType):
    try:
      cells = tuple(c.cell_contents for c in fn.__closure__ or ())
    except ValueError:  # a cell not yet filled
      return ("object", id(fn))
    return ("function", fn.__code__, id(fn.__globals__), _value_key(fn.__defaults__, depth),
            _value_key(tuple(sorted((fn.__kwdefaults__ or {}).items())), depth),
            tuple(_value_key(c, depth) for c in cells))
  if isinstance(fn, functools.partial):
    return ("partial", _callable_key(fn.func, depth + 1), _value_key(fn.args, depth),
            _value_key(tuple(sorted(fn.keywords.items())), depth))
  try:
    hash(fn)
  except TypeError:
    return ("object", id(fn))
  return ("callable", type(fn), fn)


def _value_key(value, depth: int):
  """A closure value, default or argument: functions by what they compute, tuples
  element-wise, anything else by (type, value); unhashable values raise TypeError
  when the key is hashed."""
  import functools
  import types
  if isinstance(value, (types.FunctionType, functools.partial)):
    return _callable_key(value, depth + 1)
  if isinstance(value, tuple):
    return ("tuple",) + tuple(_value_key(v, depth) for v in value)
  return (type(value), value)


def memory_map_count() -> int:
  """Lines of /proc/self/maps: the process's memory maps (0 where there is no /proc).
  Each XLA:CPU compile adds some; tests and benchmarks watch it (README)."""
  try:
    with open("/proc/self/maps") as f:
      return sum(1 for _ in f)
  except OSError:
    return 0
