"""Stamping windows: where each particle's footprint is evaluated (§5.1) and where
merging reads the ID map (§6). Shared by the height-map and merging stages; it
imports no stage. It also holds ``relabel``, the ID map after slots moved (merging
and drops leaving the pane).

Every particle is stamped into one fixed-size square window around its shape, so
that stamping is a batch of equal-sized windows and a scatter (no per-cell loop and
no data-dependent shape). Shapes differ in size: a raindrop fits 8 cells, a fast
flow needs the full ``SimConfig.window``. The windows come in classes of static
sides and counts (``SimConfig.window_layout``): each step the particles are ranked
by the class they need, biggest first, and the classes take them in that order, so
a class holds the particles that need most room among those left.

A particle that finds no window of its size left (more particles need big windows
than there are) *spills*: it is stamped in its too-small window as the others are,
and then again in a ``SimConfig.window``-sized one, ``SimConfig.spill_chunk``
particles at a time in a while loop that runs only as many trips as there are
spilled particles (none in default rain). A stamp is a scatter-max of keys that
depend only on the particle and the cell, so stamping a cell twice is exact: the
spill costs time, not accuracy (``stats.window_overflow`` counts it). Merging reads
the spilled particles' contacts in their big windows likewise.

Each class lists its live particles first (``assign``), and a class of more than
``LIVE_CHUNK`` windows is stamped, and read by merging, a chunk at a time in a
while loop that stops at its last live particle (``for_each_live_chunk``): the
cost follows the live particles, not the capacity a user reserves.

Heights follow every particle's own window, so the cost of stamping goes with the
sizes particles need, not with the largest size: at 500 drops on 500^2 (capacity
575) the default layout (one big window in eight) evaluates 96k window cells where
one in four evaluated 109k; a third class of 10 cells would evaluate 80k but adds
~50 XLA kernels a step and measured no faster.

One scatter/gather element is a whole window row: ``size`` contiguous cells of the
scratch grid. Besides being 2x faster than scattering single cells, this form
is exact: XLA's CPU scatter-max over single flat indices was seen to lose updates
where windows overlap (tests/test_heightmap.py compares with NumPy).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from dropsim import _util, xla_cpu
from dropsim.types import SimConfig, Windows


class WindowClass(NamedTuple):
  """Particles stamped with windows of one size."""
  slots: jax.Array   # (m,) int32 particle slots
  origin: jax.Array  # (m, 2) int32 top-left cell (x, y) of each window
  size: int          # static side of the square windows, cells
  valid: jax.Array | None = None  # (m,) bool, rows in use (None: all)


def reach(size: int) -> int:
  """Half-width, in cells, that a window of side ``size`` covers around its centre."""
  return (size - 2) // 2


def scratch_shape(config: SimConfig) -> tuple[int, int]:
  """(rows, columns) of the grid that windows are stamped into and read from.

  The pane itself when it is at least ``window + 2`` cells each way (the window and
  the one-cell rim merging reads); a tiny pane is extended at its bottom and right.
  Along a wrapped axis (``dropsim.periodic``) rows are taken modulo the height, so
  a wrapped y keeps the pane's rows, and a wrapped x has ``window + 2`` columns of
  margin on the right, where window rows that cross the seam land (``fold``).
  """
  side = config.window + 2
  rows = config.height if config.wrap_y else max(config.height, side)
  cols = config.width + side if config.wrap_x else max(config.width, side)
  return rows, cols


def clamp_corner(config: SimConfig, corner: jax.Array, size: int) -> jax.Array:
  """Corners (x, y) of windows of side ``size`` clamped into the scratch grid along
  the axes that do not wrap; along a wrapped axis they stay where they are (a
  window may lie across the seam: ``row_starts`` takes its cells modulo the pane)."""
  hs, ws = scratch_shape(config)
  clamped = jnp.clip(corner, 0, jnp.array([ws - size, hs - size], jnp.int32))
  if not (config.wrap_x or config.wrap_y):
    return clamped
  return jnp.where(jnp.array([config.wrap_x, config.wrap_y]), corner, clamped)


def origin(config: SimConfig, centre: jax.Array, size: int) -> jax.Array:
  """Top-left cells (x, y) of windows of side ``size`` around ``centre``, clamped
  into the scratch grid.

  A shape fits its unclamped window; clamping moves the window towards the pane
  by whole cells, and the part of the unclamped window that lies on the pane stays
  inside the clamped one. Cell centres are integers either way, so every cell on
  the pane gets exactly the stamp it would get unclamped, and no padded scratch
  grid (and no crop) is needed. Along a wrapped axis the corner is not clamped:
  the window is evaluated where the shape is, across the seam if need be.
  """
  corner = jnp.floor(centre).astype(jnp.int32) - reach(size)
  if config.wrap_x or config.wrap_y:
    return clamp_corner(config, corner, size)
  hs, ws = scratch_shape(config)
  return jnp.clip(corner, 0, jnp.array([ws - size, hs - size], jnp.int32))


def empty(config: SimConfig) -> Windows:
  """The windows of a state no height map has been built for: every slot in its
  slot order, every window in the corner, nothing spilled."""
  n = config.capacity
  return Windows(slots=jnp.arange(n, dtype=jnp.int32),
                 origin=jnp.zeros((n, 2), jnp.int32),
                 spill=jnp.full((n,), n, jnp.int32),
                 spill_origin=jnp.zeros((n, 2), jnp.int32),
                 num_spill=jnp.zeros((), jnp.int32))


def assign(config: SimConfig, alive: jax.Array, need: jax.Array,
           centre: jax.Array) -> Windows:
  """Each particle's window, from the room it needs.

  Args:
    alive: (n,) bool. need: (n,) float32, cells from ``centre`` to the farthest
      cell the particle stamps. centre: (n, 2) float32 cells, the window centres.

  Returns:
    :class:`~dropsim.types.Windows`. Live particles are ranked by the smallest
    class that fits them, biggest first and in slot order within a class, and the
    dead slots after them (in slot order; with two classes, those the big class
    has room for beyond the particles that need it come right after those); class j
    of ``config.window_layout`` takes the next ``count_j`` of them, so each class
    lists its live particles first. Those whose class is smaller than they need
    are listed in ``spill``.
  """
  n = config.capacity
  layout = config.window_layout
  sizes = [s for s, _ in layout]
  # The class each particle needs: the number of classes whose reach is too short,
  # counted from the smallest (dead particles need the smallest).
  need_class = jnp.full((n,), len(layout) - 1, jnp.int32)
  for j in range(len(layout) - 1):
    need_class = need_class - (alive & (need > reach(sizes[j + 1]))).astype(jnp.int32)
  # A stable partition into groups, as cumsums and one scatter (a sort of the
  # capacity cost ~0.1 ms on these CPUs): the live particles by need_class, then
  # the dead slots, so that every class lists its live particles first and
  # ``for_each_live_chunk`` stops there. Where fewer particles need the big class
  # than it has windows, dead slots fill it before particles that need a smaller
  # class: those keep their small windows, and the big class's loop stops at the
  # particles that need it.
  group = jnp.where(alive, need_class, len(layout))
  onehot = (group[:, None] == jnp.arange(len(layout) + 1, dtype=jnp.int32)[None, :])
  running = _util.prefix_sum(onehot)
  counts = running[-1]
  first = _util.prefix_sum(counts) - counts
  within = jnp.sum(jnp.where(onehot, running, 0), axis=1) - 1
  rank = first[group] + within
  if len(layout) == 2:
    free = jnp.clip(layout[0][1] - counts[0], 0, counts[2])
    filler = ~alive & (within < free)  # the first `free` dead slots
    rank = jnp.where(filler, counts[0] + within,
                     jnp.where(alive & (group == 1), rank + free, rank))
  slots = jnp.zeros((n,), jnp.int32).at[rank].set(jnp.arange(n, dtype=jnp.int32),
                                                  unique_indices=True)
  corners, spills = [], []
  start = 0
  for j, (size, count) in enumerate(layout):
    cls = slots[start:start + count]
    corners.append(origin(config, centre[cls], size))
    spills.append(need_class[cls] < j)
    start += count
  spilled = jnp.concatenate(spills)
  spill_rank = jnp.where(spilled, _util.prefix_sum(spilled) - 1, n)
  spill = jnp.full((n,), n, jnp.int32).at[spill_rank].set(slots, mode="drop",
                                                         unique_indices=True)
  spill_origin = origin(config, centre[jnp.minimum(spill, n - 1)], config.window)
  return Windows(slots=slots, origin=jnp.concatenate(corners, axis=0), spill=spill,
                 spill_origin=spill_origin, num_spill=jnp.sum(spilled, dtype=jnp.int32))


def classes(config: SimConfig, windows: Windows) -> tuple[WindowClass, ...]:
  """The static classes of ``windows``, biggest first (``config.window_layout``)."""
  out, start = [], 0
  for size, count in config.window_layout:
    out.append(WindowClass(windows.slots[start:start + count],
                           windows.origin[start:start + count], size))
    start += count
  return tuple(out)


LIVE_CHUNK = 64  # most windows per trip of ``for_each_live_chunk``


def live_chunk(count: int) -> int:
  """Rows per trip for a class of ``count`` windows: at most ``LIVE_CHUNK``, in
  trips of equal size (72 windows: 2 x 36, not 64 + 64)."""
  trips = -(-count // LIVE_CHUNK)
  return -(-count // trips)


def for_each_live_chunk(cls: WindowClass, alive: jax.Array, body, carry):
  """``carry = body(chunk, start, carry)`` over the rows of ``cls`` up to its last live
  particle (``alive``: (capacity,) bool), ``live_chunk(m)`` rows at a time, as
  ``WindowClass`` slices (rows ``start`` on) in a while loop: the cost of stamping and of reading
  windows follows the live particles, not the capacity (``assign`` lists each
  class's live particles first; a class in another order is still covered up to
  its last live row). The last trip's slice is clamped to end at the class's last
  row, so it may repeat rows of the one before: ``body`` must be idempotent per
  row (a scatter-max, or a set of values that depend on the row only). A class
  of at most ``LIVE_CHUNK`` rows is one static call of ``body`` on all of them,
  without a loop (fewer kernels; a small class costs little). Not
  reverse-differentiable: callers stop gradients."""
  if cls.valid is not None:
    raise ValueError("for_each_live_chunk: a class with a valid mask (a spill chunk) "
                     "is not looped over live rows")
  m = cls.slots.shape[0]
  if m <= LIVE_CHUNK:
    return body(cls, jnp.int32(0), carry)
  k = live_chunk(m)
  rows = jnp.arange(1, m + 1, dtype=jnp.int32)
  extent = jnp.max(jnp.where(alive[cls.slots], rows, 0))  # rows to cover

  def trip(c):
    t, carry = c
    start = jnp.minimum(t * k, m - k)
    chunk = WindowClass(jax.lax.dynamic_slice(cls.slots, (start,), (k,)),
                        jax.lax.dynamic_slice(cls.origin, (start, 0), (k, 2)), cls.size)
    return t + 1, body(chunk, start, carry)

  return jax.lax.while_loop(lambda c: c[0] * k < extent, trip, (jnp.int32(0), carry))[1]


def for_each_spill_chunk(config: SimConfig, windows: Windows, body, carry):
  """``carry = body(cls, carry)`` for each chunk of spilled particles, as a
  ``WindowClass`` of ``config.spill_chunk`` rows of side ``config.window`` with a
  ``valid`` mask, in a while loop of ceil(num_spill / spill_chunk) trips (none
  when nothing spilled). Not reverse-differentiable: callers stop gradients."""
  n, k = config.capacity, config.spill_chunk

  def trip(c):
    t, carry = c
    start = t * k
    slots = jax.lax.dynamic_slice(windows.spill, (start,), (k,))
    corner = jax.lax.dynamic_slice(windows.spill_origin, (start, 0), (k, 2))
    valid = slots < n
    cls = WindowClass(jnp.minimum(slots, n - 1), corner, config.window, valid)
    return t + 1, body(cls, carry)

  if n % k:  # dynamic_slice clamps its start: pad so every chunk is its own
    pad = k - n % k
    windows = windows.replace(
        spill=jnp.concatenate([windows.spill, jnp.full((pad,), n, jnp.int32)]),
        spill_origin=jnp.concatenate([windows.spill_origin,
                                      jnp.zeros((pad, 2), jnp.int32)]))
  return jax.lax.while_loop(lambda c: c[0] * k < windows.num_spill, trip,
                            (jnp.int32(0), carry))[1]


# Row gathers and scatters over the 2-D scratch grid (see the module docstring). The
# grid stays 2-D: a flat grid read through a reshape made XLA:CPU index every cell of
# the full-grid passes fused with it (the decoding of heights, IDs and residual cells
# in smoothing and erosion) through a 1-D <-> 2-D bitcast, 2-5x slower than 2-D.
_ROWS = jax.lax.ScatterDimensionNumbers(
    update_window_dims=(1,), inserted_window_dims=(0,), scatter_dims_to_operand_dims=(0, 1))
_ROWS_GATHER = jax.lax.GatherDimensionNumbers(
    offset_dims=(1,), collapsed_slice_dims=(0,), start_index_map=(0, 1))
_IN_BOUNDS = jax.lax.GatherScatterMode.PROMISE_IN_BOUNDS


def row_starts(config: SimConfig, corner: jax.Array, size: int) -> jax.Array:
  """(m * size, 2) int32 (row, column) of the first cell of every window row.

  Along a wrapped axis (``dropsim.periodic``) the rows are taken modulo the height
  and the first column modulo the width; a row that then runs past the last
  column lies in the scratch grid's margin (``scratch_shape``, ``fold``).
  """
  ys = corner[:, 1, None] + jnp.arange(size, dtype=jnp.int32)[None, :]
  if config.wrap_y:
    ys = jnp.remainder(ys, config.height)
  x0 = jnp.remainder(corner[:, 0], config.width) if config.wrap_x else corner[:, 0]
  xs = jnp.broadcast_to(x0[:, None], ys.shape)
  return jnp.stack([ys, xs], axis=-1).reshape(-1, 2)


def fold(config: SimConfig, grid: jax.Array, combine=jnp.maximum) -> jax.Array:
  """A scratch grid with ``wrap_x``: its margin columns (``width`` on) combined onto
  the pane columns they are images of (``combine``, the max rule for stamp keys),
  and the margin then refilled with periodic copies, so that every column holds
  its cell's value. Other configs: ``grid`` unchanged."""
  if not config.wrap_x:
    return grid
  w, ws = config.width, grid.shape[1]
  pane = grid[:, :w]
  for start in range(w, ws, w):  # static: one trip unless the pane is narrower
    part = grid[:, start:min(start + w, ws)]
    pane = pane.at[:, :part.shape[1]].set(combine(pane[:, :part.shape[1]], part))
  reps = -(-ws // w)
  return jnp.tile(pane, (1, reps))[:, :ws]


def crop_folded(config: SimConfig, grid: jax.Array) -> jax.Array:
  """The pane's (height, width) cells of a scratch grid of stamp heights. With
  ``wrap_x`` the grid's margin holds copies of cells (``fold``) whose tangents
  (from the stamps written there) are added to their cells: the value is the
  pane's, exactly (x - x = 0), the derivative that of every stamp of the cell."""
  pane = grid[:config.height, :config.width]
  if not config.wrap_x:
    return pane
  w, ws = config.width, grid.shape[1]
  for start in range(w, ws, w):
    part = grid[:config.height, start:min(start + w, ws)]
    pane = pane.at[:, :part.shape[1]].add(part - jax.lax.stop_gradient(part))
  return pane


def scatter_rows(op, grid, row_start, rows):
  """``op`` (a ``jax.lax.scatter_*``) of ``rows`` (r, w) into the 2-D ``grid`` at
  ``row_start`` (r, 2)."""
  return op(grid, row_start, rows, _ROWS, indices_are_sorted=False,
            unique_indices=False, mode=_IN_BOUNDS)


def gather_rows(grid, row_start, width):
  """(r, width) rows of the 2-D ``grid`` starting at ``row_start`` (r, 2)."""
  return jax.lax.gather(grid, row_start, _ROWS_GATHER, slice_sizes=(1, width),
                        mode=_IN_BOUNDS)


# The ID map ----------------------------------------------------------------------

REMAP_UNROLL = 8  # absorbed slots relabelled by compares, above it by a table look-up


def relabel(ids: jax.Array, moved: jax.Array, new_slot: jax.Array, *,
            map_still_read: bool = False) -> jax.Array:
  """The ID map after the slots ``moved`` became ``new_slot[moved]``.

  Args:
    ids: (H, W) int32 slots, -1 where empty. moved: (n,) bool.
    new_slot: (n,) int32, the slot each moved slot's cells now belong to (-1: none).
    map_still_read: whether the caller reads ``ids`` again after this (merging
      does: its contacts). Only the speed depends on it, never the result.

  Up to ``REMAP_UNROLL`` moved slots (nearly every step) are relabelled by that
  many compare-and-selects in one fused pass; a table look-up per cell (a gather,
  2-3x slower on XLA:CPU) is used beyond. Each pass is skipped in steps that do
  not need it, and updates the map in place (loops of zero or one trip, below).
  Where the old map is still read, XLA copies it for that (0.05-0.07 ms at
  500^2, more than the compares): with ``map_still_read`` the compares run every
  step into a new map (a slot that did not move matches no cell), and only the
  look-up is skipped. Under vmap a pass runs while any member needs it (the
  others keep their map).
  """
  n = moved.shape[0]
  k = min(REMAP_UNROLL, n)
  which = _util.first_true(moved, k, n)  # n: unused, matches no cell
  target = new_slot.at[which].get(mode="fill", fill_value=-1)
  count = jnp.sum(moved, dtype=jnp.int32)

  def few(ids):
    out = ids
    for j in range(k):
      out = jnp.where(ids == which[j], target[j], out)
    return out

  def many(ids):
    return jnp.where(ids >= 0, new_slot[jnp.maximum(ids, 0)], -1)

  # While loops of zero or one trip, not conds (``dropsim.xla_cpu``:
  # ``one_trip_loops``): XLA copies the grid out of a cond (0.07 ms at 500^2) and
  # out of a loop body that holds one, while a loop body that is one fused pass
  # updates its carry in place.
  def once(todo, fn, ids):
    if not xla_cpu.ACTIVE.one_trip_loops:
      return jax.lax.cond(todo, fn, lambda x: x, ids)
    return jax.lax.while_loop(lambda c: c[0], lambda c: (False, fn(c[1])), (todo, ids))[1]

  if map_still_read:
    # The look-up reads the old map, so the loop carries the compares' new one.
    return once(count > k, lambda _: many(ids), few(ids))
  ids = once((count > 0) & (count <= k), few, ids)
  return once(count > k, many, ids)
