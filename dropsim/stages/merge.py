"""Stage 8, merging through the ID map (§6, Figs. 12-15).

Two drops i0, i1 touch when their regions overlap or are adjacent: cells (x0, y0),
(x1, y1) with I(x0, y0) = i0, I(x1, y1) = i1, |x0 - x1| <= 1 and |y0 - y1| <= 1. All
drops that touch, directly or through others, merge in the same step ("similarly, we
can handle the merging of multiple water drops"): connected components of the contact
graph. The new drop has the summed mass, velocity mu * (sum m v) / (sum m) and the
position of the lowest member (largest y; ties: lowest slot).

How it is computed, without a Python loop or a grid-wide edge list:

* contacts: each particle reads the ID map in its own stamping window plus a
  one-cell rim, dilates the cells it owns by one cell (8-adjacency), and keeps the
  smallest and the largest other IDs found there, and the next smallest up to
  ``max_contacts`` in all. Overlap is contained in
  this test wherever the smaller drop owns a cell; a drop covered completely by a
  larger one owns no cell, so each particle also reports the owner of the cell
  under its centre.
* components: min-label propagation over those contact lists, symmetrised by a
  scatter-min and sped up by pointer jumping, in a ``while_loop`` over
  capacity-sized arrays only (a few iterations: O(log) in the size of a cluster).

Settled here (docs/paper.md): the merged particle lives in the lowest member's slot
and takes the identity (serial ``id``, ``tau``, ``parent``) of the heaviest member,
the drop that absorbs the others (§7.1: "one is absorbed by another"), so a flow that
picks up a raindrop keeps its residual timer. A residual droplet never merges with its
parent (the flow that left it), so it is not swallowed straight back.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dropsim import _util, drive, periodic, windows
from dropsim.windows import relabel
from dropsim.windows import gather_rows as _gather_rows, scratch_shape
from dropsim.types import Params, SimConfig, State


# Busy windows (holding another particle's cell) taken per pass of the contact
# loop, at most. In the rain benchmark at 500 drops on 500^2, 14-19 % of the live
# particles' small windows were busy (60-80) and most of the big windows' (the
# drops that need one, 17-30), so one pass nearly always suffices; more take more
# passes. Fixed numbers, not fractions of the class: the busy count follows the
# drops on the pane, not the capacity.
BUSY_CHUNK_SMALL = 128
BUSY_CHUNK_BIG = 64


def _contacts_of(config: SimConfig, owner: jax.Array, slots: jax.Array):
  """Contacts from windows ``owner`` (rim, rim, k) of the particles ``slots`` (k,)."""
  n = config.capacity
  k = slots.shape[0]
  own = jnp.pad(owner == slots, ((1, 1), (1, 1), (0, 0)))
  rows = own[:-2] | own[1:-1] | own[2:]
  near = rows[:, :-2] | rows[:, 1:-1] | rows[:, 2:]  # 3x3 dilation
  cand = jnp.where(near & (owner >= 0) & (owner != slots), owner, n).reshape(-1, k)
  # Written once (``xla_cpu``: ``computed_once``): fused, each of the reductions
  # below recomputed the transposed windows and their dilation per element.
  cand = _util.computed_once(cand)
  # The smallest and the largest contact, then the next smallest ones; what is
  # left over is counted as overflow.
  lo = jnp.min(cand, axis=0)
  hi = jnp.max(jnp.where(cand < n, cand, -1), axis=0)
  found = [lo, jnp.where(hi > lo, hi, n)]
  last = lo
  for _ in range(config.max_contacts - 2):
    last = jnp.min(jnp.where(cand > last, cand, n), axis=0)
    found.append(jnp.where(last < hi, last, n))
  # A contact between the last one kept and the largest is one too many: the
  # smallest above the last, below hi. (As a min, like the reductions above: an
  # any() over a bool mask cost a pass of its own; the step 2.50 -> 2.44 ms at
  # load 3.3, 1.954 -> 1.942 with both cores free.)
  overflow = jnp.min(jnp.where(cand > last, cand, n), axis=0) < hi
  return jnp.stack(found, axis=1), overflow


def _owner_windows(config: SimConfig, grid: jax.Array, origin: jax.Array, size: int):
  """(m, size + 2, size + 2) int32: the ID map in windows of side ``size`` at
  ``origin`` (m, 2) and a one-cell rim, clamped into the grid like the windows: it
  still holds every cell the particle owns and their neighbours on the pane."""
  m, rim = origin.shape[0], size + 2
  if config.wrap_x or config.wrap_y:  # read across the seam (dropsim.periodic)
    corner = windows.clamp_corner(config, origin - 1, rim)
  else:
    hs, ws = scratch_shape(config)
    corner = jnp.clip(origin - 1, 0, jnp.array([ws - rim, hs - rim], jnp.int32))
  # Read as m * rim rows of the grid (one gather element per row).
  starts = windows.row_starts(config, corner, rim)
  return _gather_rows(grid, starts, rim).reshape(m, rim, rim)


def _window_contacts(config: SimConfig, grid: jax.Array, slots: jax.Array,
                     origin: jax.Array, size: int, alive: jax.Array):
  """Contacts of the particles ``slots`` whose windows (side ``size``) start at
  ``origin`` (``alive``: (capacity,) bool): (m, max_contacts) int32 slots
  (``capacity`` if unused), overflow (m,).

  Most windows hold no other particle's cell. Only those of live particles that do
  (``busy``) go through the dilation and the reductions, a fixed number at a time
  in a while loop (one trip in nearly every step): the others have no contact.
  (Dead slots' windows all sit in the pane's corner; they must not count.)
  """
  n = config.capacity
  m = slots.shape[0]

  def is_busy(part, start, busy):
    owner = _owner_windows(config, grid, part.origin, size)
    b = alive[part.slots] & jnp.any((owner >= 0) & (owner != part.slots[:, None, None]),
                                    axis=(1, 2))
    return jax.lax.dynamic_update_slice_in_dim(busy, b, start, axis=0)

  # Read up to the class's last live particle, a chunk at a time (the cost
  # follows the live count, not the capacity).
  busy = windows.for_each_live_chunk(windows.WindowClass(slots, origin, size), alive,
                                     is_busy, jnp.zeros((m,), bool))
  k = min(m, BUSY_CHUNK_BIG if size == config.window else BUSY_CHUNK_SMALL)
  rank = _util.prefix_sum(busy) - 1
  num_busy = jnp.sum(busy, dtype=jnp.int32)

  def body(carry):
    start, contacts, overflow = carry
    # Columns of the busy particles ranked start .. start + k - 1 (m: none).
    # (Ranks below ``start``, done in earlier passes, must not index from the end.)
    slot_of = jnp.full((k,), m, jnp.int32).at[
        jnp.where(busy & (rank >= start), rank - start, k)].set(
            jnp.arange(m, dtype=jnp.int32), mode="drop")
    col = jnp.minimum(slot_of, m - 1)
    # (rim, rim, k): particles on the minor axis, so the shifts and the reductions
    # vectorise over particles.
    chunk = jnp.transpose(_owner_windows(config, grid, origin[col], size), (1, 2, 0))
    c, o = _contacts_of(config, chunk, jnp.where(slot_of < m, slots[col], -2))
    contacts = contacts.at[slot_of].set(c, mode="drop", unique_indices=True)
    overflow = overflow.at[slot_of].set(o, mode="drop", unique_indices=True)
    return start + k, contacts, overflow

  init = (jnp.int32(0), jnp.full((m, config.max_contacts), n, jnp.int32),
          jnp.zeros((m,), bool))
  _, contacts, overflow = jax.lax.while_loop(lambda c: c[0] < num_busy, body, init)
  return contacts, overflow


def find_contacts(config: SimConfig, params: Params, state: State):
  """Touching drops of each particle, read from the ID map in the windows it was
  stamped with (``state.windows``, set by the height-map stage; spilled particles
  in their big windows).

  Returns:
    contacts: (capacity, max_contacts + 1) int32 slots, ``capacity`` where unused;
    overflow: (capacity,) bool, more contacts than ``max_contacts`` were seen.
  """
  del params
  p = state.particles
  n = config.capacity
  h, w = config.height, config.width
  hs, ws = scratch_shape(config)
  if config.wrap_x or config.wrap_y:
    # Wrapped x: the margin holds the first columns again; rows wrap in row_starts.
    grid = periodic.extend_columns(state.ids, ws) if config.wrap_x else state.ids
    grid = jnp.pad(grid, ((0, hs - h), (0, ws - grid.shape[1])), constant_values=-1)
  else:
    grid = jnp.pad(state.ids, ((0, hs - h), (0, ws - w)), constant_values=-1)  # no-op unless tiny
  contacts = jnp.full((n, config.max_contacts), n, jnp.int32)
  overflow = jnp.zeros((n,), bool)
  for cls in windows.classes(config, state.windows):
    c, o = _window_contacts(config, grid, cls.slots, cls.origin, cls.size, p.alive)
    contacts = contacts.at[cls.slots].set(c, unique_indices=True)
    overflow = overflow.at[cls.slots].set(o, unique_indices=True)

  # Spilled particles were stamped beyond their class window: read their contacts
  # again in the big windows they were stamped in (a superset of the first read).
  # (Rare: all of a chunk's windows go through the dilation, without the busy test.)
  def spilled(cls, carry):
    contacts, overflow = carry
    owner = jnp.transpose(_owner_windows(config, grid, cls.origin, cls.size), (1, 2, 0))
    read = cls.valid & p.alive[cls.slots]
    c, o = _contacts_of(config, owner, jnp.where(read, cls.slots, -2))
    at = jnp.where(read, cls.slots, n)
    return (contacts.at[at].set(c, mode="drop", unique_indices=True),
            overflow.at[at].set(o, mode="drop", unique_indices=True))

  contacts, overflow = windows.for_each_spill_chunk(config, state.windows, spilled,
                                                    (contacts, overflow))
  slot = jnp.arange(n, dtype=jnp.int32)
  cell = jnp.round(p.pos).astype(jnp.int32)
  if config.wrap_x or config.wrap_y:
    cell = jnp.stack(periodic.wrap_cells(config, cell[:, 0], cell[:, 1]), axis=-1)
  in_pane = (cell[:, 0] >= 0) & (cell[:, 0] < w) & (cell[:, 1] >= 0) & (cell[:, 1] < h)
  under = state.ids.reshape(-1).at[jnp.where(in_pane, cell[:, 1] * w + cell[:, 0], h * w)
                                   ].get(mode="fill", fill_value=-1)
  under = jnp.where((under >= 0) & (under != slot), under, n)
  contacts = jnp.concatenate([contacts, under[:, None]], axis=1)
  return jnp.where(p.alive[:, None], contacts, n), overflow & p.alive


def connected_components(contacts: jax.Array, valid: jax.Array) -> jax.Array:
  """Smallest slot of each particle's component of the (symmetrised) contact graph.

  Args:
    contacts: (n, k) int32 slots. valid: (n, k) bool, which entries are edges.

  Returns:
    (n,) int32 labels; particles without edges are their own label.
  """
  n = contacts.shape[0]
  target = jnp.where(valid, contacts, n)  # n: dropped by the scatter below
  safe = jnp.where(valid, contacts, 0)

  def body(carry):
    labels, _ = carry
    pulled = jnp.min(jnp.where(valid, labels[safe], n), axis=1)
    new = jnp.minimum(labels, pulled)
    pushed = jnp.broadcast_to(new[:, None], target.shape)
    new = new.at[target.reshape(-1)].min(pushed.reshape(-1), mode="drop")
    new = new[new]
    new = new[new]
    return new, jnp.any(new != labels)

  labels, _ = jax.lax.while_loop(lambda c: c[1], body,
                                 (jnp.arange(n, dtype=jnp.int32), jnp.array(True)))
  return labels


def merge_drops(config: SimConfig, params: Params, state: State) -> State:
  """Merges every connected group of touching drops into one particle.

  Differentiable in the members' masses and velocities and in mu (sums); the group
  structure is discrete (stop-gradient).
  """
  p = state.particles
  n = config.capacity
  contacts, overflow = find_contacts(config, params, state)
  other = jnp.clip(contacts, 0, n - 1)
  valid = (contacts < n) & p.alive[:, None] & p.alive[other]
  # A residual droplet and the flow that left it never merge (§4.2, docs/paper.md).
  # Live serials are >= 0 and parent is -1 for non-residuals, so -1 never matches.
  kin = (p.parent[:, None] == p.id[other]) | (p.parent[other] == p.id[:, None])
  valid = valid & ~kin
  root = connected_components(contacts, valid)

  seg = lambda x, op: op(x, root, num_segments=n)
  slots = jnp.arange(n, dtype=jnp.int32)
  size = seg(p.alive.astype(jnp.int32), jax.ops.segment_sum)
  grouped = p.alive & (size[root] > 1)
  # "Lowest" along in-plane gravity (dropsim.drive; exactly pos[:, 1] at angle 0).
  down = drive.gravity_direction(params)
  pos = p.pos
  if config.wrap_x or config.wrap_y:
    # Across a seam, members compare as the group sees them: each at its image
    # nearest the group's first slot (dropsim.periodic).
    pos = periodic.nearest_image(config, pos, p.pos[root])
  y = jnp.where(p.alive, pos[:, 0] * down[0] + pos[:, 1] * down[1], -jnp.inf)
  lowest = seg(jnp.where(p.alive & (y == seg(y, jax.ops.segment_max)[root]), slots, n),
               jax.ops.segment_min)
  mass = jnp.where(p.alive, p.mass, 0.0)
  heaviest = seg(jnp.where(p.alive & (mass == seg(mass, jax.ops.segment_max)[root]),
                           slots, n), jax.ops.segment_min)
  total = seg(mass, jax.ops.segment_sum)
  momentum = seg(mass[:, None] * p.vel, jax.ops.segment_sum)

  survivor = grouped & (slots == lowest[root])
  absorbed = grouped & ~survivor
  r = root
  h = jnp.clip(heaviest[r], 0, n - 1)
  safe_total = jnp.where(survivor, total[r], 1.0)
  pick = lambda new, old: jnp.where(survivor.reshape((-1,) + (1,) * (old.ndim - 1)),
                                    new, old)
  particles = p.replace(
      mass=jnp.where(absorbed, 0.0, pick(total[r], p.mass)),
      vel=jnp.where(absorbed[:, None], 0.0,
                    pick(params.mu * momentum[r] / safe_total[:, None], p.vel)),
      id=pick(p.id[h], p.id), tau=pick(p.tau[h], p.tau), parent=pick(p.parent[h], p.parent),
      residual=p.residual & ~grouped,
      n_hemispheres=jnp.where(grouped, 0, p.n_hemispheres),
      offsets=jnp.where(grouped[:, None, None], 0.0, p.offsets),
      alive=p.alive & ~absorbed)

  new_slot = jnp.where(grouped, lowest[root], slots)
  ids = relabel(state.ids, absorbed, new_slot, map_still_read=True)
  stats = state.stats.replace(
      merges=state.stats.merges + jnp.sum(absorbed, dtype=jnp.int32),
      contact_overflow=state.stats.contact_overflow + jnp.any(overflow).astype(jnp.int32))
  return state.replace(particles=particles, ids=ids, stats=stats)
