"""XLA:CPU workarounds, in one place, each with the measurement behind it and a
switch (issue 13).

The step is written for XLA:CPU, where every kernel costs compile time and memory
maps (a launch itself is cheap: ~0.15 us measured) and the fusion pass recomputes
cheap producers per consumer element. These rewrites help there and may not
elsewhere; each is exact (a run is bit for bit the same with it
on or off, a rendered frame the same to float32 rounding: ``tests/test_xla_cpu.py``),
so a GPU run can measure without them:

``unrolled_threefry``
  jax lowers its threefry primitive on CPU to a rolled 5-trip while loop (short
  compiles); each loop cost ~0.1 ms per call on these CPUs, and with 4 random
  stages that was ~10 % of a step. Written out in jnp ops (``dropsim._util``), the
  20 rounds fuse into their consumer. ``init``'s affinity draws go the same way
  (``_util.uniform``, ``_util.normal``: jax's conversions of the words): through
  ``jax.random.uniform`` and ``normal`` they were four LLVM kernels of 0.28-0.39 s
  each (timed with tests beside), and the 48x40 ``init`` compiled in 0.91-1.07 s
  with 39 kernels against 0.72-0.73 s with 21. Off: ``jax.random.fold_in`` /
  ``bits``.
``computed_once``
  XLA:CPU fused the 20 threefry rounds behind a random word into every consumer
  element, once per digit and per term of a cumsum in ``assign_drop_shapes``
  (0.47 ms against 0.06 ms for that stage alone). A reduction is never fused into
  its consumers, so ``_util.computed_once`` (a max over (x, 0)) forces one buffer.
  Off: the identity.
``one_trip_loops``
  ``windows.relabel`` skips the grid in steps where nothing moved. As a ``cond``,
  XLA copied the ID map out of the conditional (0.07 ms at 500^2); a while loop of
  zero or one trip whose body is one fused pass updates the map in place. Off:
  ``lax.cond``.
``own_kernel``
  XLA:CPU fuses a per-pixel producer into each consumer element: under a
  (rows, cols, 3) frame every pixel's normal, refraction and table coordinates were
  recomputed once per colour channel. :func:`own_kernel` computes them in the
  branch of a conditional (a fusion boundary; an optimization_barrier is not, on
  XLA:CPU) whose two branches are the same function (``dropsim.render``; part of
  the 22-32 -> 7-8 ms frame at 500^2, benchmarks/README.md "Render"). Under
  ``vmap`` over environment maps the conditional becomes a select and the pass may
  run twice. Off: the function inline.

``blocked_prefix_sums``
  XLA:CPU lowers a cumulative sum over the particles (``jnp.cumsum``, and the one
  inside ``jnp.nonzero``) to a blocked reduce-window in about 6 kernels; the step
  ranks particles with ~15 of them (window classes, spill ranks, busy windows,
  free slots, the slots merging moved). :func:`dropsim._util.prefix_sum` writes
  the same sums as two masked reductions (within blocks of 32, and over the block
  totals): 3 kernels, 3.3-3.8 against 7.0 us for 576 ints; 480 -> 457 kernels in
  a step at 96^2, capacity 64 (``benchmarks/README.md``, "Third round"). Exact
  (integers). Off: ``jnp.cumsum`` and ``jnp.nonzero``.

``dry_mask_once``
  Erosion's boundary test (§5.2) asks whether any 4-neighbour of a wet cell is
  dry. It read float32 counts of dry neighbours, summed along each axis as the
  interior sums and the two edge rows (columns) put together with a
  ``concatenate``: three passes over the grid, two of them written in float32
  (that form had replaced bool masks of a ``jnp.pad`` and a 1x3 max
  reduce-window, the 500^2 step 1.31 -> 1.24 ms). Now the padded bool mask of dry
  cells is written once (``_util.computed_once``: one byte a cell) and the test
  reads its four taps in the erosion pass itself: the step 0.91-0.99 x at 500^2
  and 0.85-0.94 x at 1000^2 (``benchmarks/ab_commits.py``, interleaved in one
  process, slow and fast phases; ``benchmarks/README.md``, "Tenth round"). Fused instead, XLA:CPU evaluates the
  pad inside the test, a branch per tap. Exact (the same truth values). Off: the
  same four taps of the pad, fused (as with ``computed_once`` off, which this
  rewrite goes through).

``dynamic_pad``
  Smoothing's drained, signed map (§5.2) was padded with ``jnp.pad``. XLA fused
  the map's computation (the height decode, the drain's rsqrt) into the pad,
  wrote the rsqrt factor apart for its second reader, and the 3x3 pass read the
  centre cell again from the height, the key grid and that factor (XLA folds a
  slice of a pad back to the operand). :func:`zero_pad1` writes the map into a
  zero grid with a ``dynamic_update_slice`` at an offset XLA cannot fold (1,
  through an ``optimization_barrier``; a plain constant offset is rewritten to
  the same pad): one pass less, and the 3x3 pass reads only the padded map. The
  500^2 step in-process: 2.04 -> 1.85 ms in a slow phase of the machine, 4.97 ->
  4.49 under load 5 (``benchmarks/README.md``, "Fourth round").
  ``dropsim.periodic.pad1`` pads with zeros this way wherever no axis wraps, so
  the paper's unpinned average (``smoothing.box_average``) is written the same.
  Exact. Off: ``jnp.pad``.
``dry_tiles``
  A rain frame is ~90 % dry, flat glass, whose pixels are the (defocused)
  background exactly; XLA:CPU emits the shader's gathers one element at a time
  (~24 scalar reads a pixel), so shading them cost most of the frame.
  ``dropsim.render`` starts the frame as the background and shades only the 4x4
  tiles that hold water or border it, listed by prefix sums over the tiles, in a
  loop of 2048 tiles a pass while that many are left, then 256
  (``render._shade_tiles``): the 500^2 rain frame 6.4-6.6 -> 3.4-3.6 ms
  in-process, then ~10 % less with the 2048-tile passes (``benchmarks/README.md``
  "Render", second and third rounds). The same
  frame to float32 rounding (uint8 frames identical); derivatives are the whole
  frame's. Frames under 128x128 pixels are shaded whole either way. Off: every
  pixel shaded.

Switches: the environment variable ``DROPSIM_XLA_CPU_WORKAROUNDS=0`` (read at
import) turns them all off; :func:`configure` sets them one by one in a running
process. They are read when a function is traced, so :func:`configure` clears
jax's caches: later calls retrace with the new setting.
"""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
from jax import custom_batching


@dataclasses.dataclass
class Workarounds:
  unrolled_threefry: bool = True
  computed_once: bool = True
  one_trip_loops: bool = True
  own_kernel: bool = True
  blocked_prefix_sums: bool = True
  dry_mask_once: bool = True
  dynamic_pad: bool = True
  dry_tiles: bool = True


def _from_environment() -> Workarounds:
  value = os.environ.get("DROPSIM_XLA_CPU_WORKAROUNDS", "1").strip().lower()
  if value not in ("0", "1", "false", "true", "off", "on"):
    raise ValueError(f"DROPSIM_XLA_CPU_WORKAROUNDS={value!r}: use 1 (on) or 0 (off)")
  on = value in ("1", "true", "on")
  return Workarounds(**{f.name: on for f in dataclasses.fields(Workarounds)})


ACTIVE = _from_environment()


def configure(**flags: bool) -> Workarounds:
  """Sets workarounds by name (``unrolled_threefry``, ``computed_once``,
  ``one_trip_loops``, ``own_kernel``, ``blocked_prefix_sums``,
  ``dry_mask_once``, ``dynamic_pad``, ``dry_tiles``) and
  clears jax's caches so that the next calls retrace.
  Returns the settings before the change (pass them back to restore)."""
  names = {f.name for f in dataclasses.fields(Workarounds)}
  unknown = sorted(set(flags) - names)
  if unknown:
    raise ValueError(f"configure: unknown workaround {unknown[0]!r}; known: {sorted(names)}")
  before = dataclasses.replace(ACTIVE)
  for name, on in flags.items():
    if not isinstance(on, bool):
      raise ValueError(f"configure: {name} must be True or False, got {on!r}")
    setattr(ACTIVE, name, on)
  jax.clear_caches()
  return before


def settings() -> dict[str, bool]:
  """The workarounds in force, by name."""
  return dataclasses.asdict(ACTIVE)


def own_kernel(fn, pred_source: jax.Array, *args):
  """``fn(*args)``, computed apart from its consumers (the ``own_kernel``
  workaround above; with it off, ``fn(*args)`` inline). ``pred_source``: any array
  of the computation, read only to make the conditional's predicate opaque to XLA;
  both branches are ``fn``, so the result never depends on it."""
  if not ACTIVE.own_kernel:
    return fn(*args)
  first = pred_source.reshape(-1)[0]
  return jax.lax.cond(first == first, fn, fn, *args)


def _update_of_zeros(x: jax.Array) -> jax.Array:
  """``x`` (..., H, W) in a zero grid (..., H + 2, W + 2) at offset 1 in the last
  two axes, the offset behind an ``optimization_barrier``."""
  one = jax.lax.optimization_barrier(jnp.int32(1))
  zeros = jnp.zeros(x.shape[:-2] + (x.shape[-2] + 2, x.shape[-1] + 2), x.dtype)
  start = (jnp.int32(0),) * (x.ndim - 2) + (one, one)
  return jax.lax.dynamic_update_slice(zeros, x, start)


@custom_batching.custom_vmap
def _update_of_zeros_batched(x):
  return _update_of_zeros(x)


@_update_of_zeros_batched.def_vmap
def _update_of_zeros_vmap(axis_size, in_batched, x):
  # jax batches a dynamic_update_slice as a scatter over every cell; one update of
  # the batched grids at offset (0, 1, 1) is the same.
  del axis_size
  return _update_of_zeros(x), in_batched[0]


@jax.custom_jvp
def _zero_pad1(x):
  return _update_of_zeros_batched(x)


@_zero_pad1.defjvp
def _zero_pad1_jvp(primals, tangents):
  # A custom_vmap is not reverse-differentiable: the tangent is the plain pad.
  (x,), (t,) = primals, tangents
  return _zero_pad1(x), jnp.pad(t, [(0, 0)] * (x.ndim - 2) + [(1, 1), (1, 1)])


def zero_pad1(x: jax.Array) -> jax.Array:
  """``jnp.pad(x, 1)`` for (H, W) ``x`` (zeros beyond every edge), written as an
  update of a zero grid at an offset of 1 that XLA cannot fold: the offset passes
  through an ``optimization_barrier`` (the ``dynamic_pad`` workaround above; with it
  off, ``jnp.pad``). Under ``vmap`` the update stays one update of the batched
  grids, not a scatter; derivatives are those of the pad."""
  if not ACTIVE.dynamic_pad:
    return jnp.pad(x, 1)
  return _zero_pad1(x)
