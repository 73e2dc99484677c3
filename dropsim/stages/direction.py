"""Stage 3, direction of movement (§4.1, Fig. 5), and the move p = p^0 + v dt (§4).

Three 3x3 regions in front of the drop, relative to gravity (+y): ahead-left,
ahead and ahead-right. The paper does not say how far ahead (NOTES.md); dropsim puts
their centres at (dx, dy) = (-3, d), (0, d), (3, d) cells from the drop's cell with
d = ceil(r) + 2 (r the contact radius of the drop's cap, ``dropsim.footprint``), so each block lies just beyond the
rim and does not count the drop's own water. The drop moves towards the centre of

1. the region with the most water (sum of H over its 9 cells), if any has water;
2. else the region with the highest affinity (sum over its 9 cells);
3. else (no difference in affinity) a region drawn uniformly at random,

and v = s w with w the unit vector to that centre. Cells beyond the pane count as
dry with zero affinity; across a wrapped edge (``SimConfig.wrap_x``, ``wrap_y``)
they are the cells beyond the seam. In ``relaxed_direction`` mode the choice is a softmax over
the three regions' normalised scores at ``Params.direction_temperature`` (the random
tie-break becomes an even split); as the temperature goes to 0 it tends to the hard
choice.

Beyond §7.1: "in front" is relative to the drive a (``dropsim.drive``: gravity at
``Params.gravity_angle`` on an inclined pane, plus wind), not to +y. With f = a / |a|
and the side s = (f_y, -f_x), the region centres are dx s + d f for dx in
(-3, 0, 3): each 3x3 block is centred on the cell nearest to that point, and a drop
moves towards the point itself. For f = (0, 1), the paper's gravity, s = (1, 0) and
the centres are the integers (dx, d) above, exactly. With ``SimConfig.stretch`` a
moving drop's footprint reaches a s along its motion (``footprint.stretch_factor``),
so d = ceil(a s) + 2: the regions still lie beyond its own water.

Cost: only a moving particle (s > 0) needs its regions read; a resting or dead
one stays where it is whatever the choice. In the hard mode the moving
particles are listed (``_util.first_true``) and their 27-cell reads of both maps
run ``DIRECTION_CHUNK`` at a time in a while loop of as many trips as there are
moving particles, not over every slot: in rain most drops rest (~80 of 500
move at 500^2), so the cost follows the moving drops, not the live count nor the
capacity (benchmarks/README.md, "Seventh round"). The choice is an integer
(stop-gradient) either way; the region centres and the unit vectors, through
which gradients reach the drive, are computed for every slot outside the loop.
The relaxed mode reads every slot's regions (its softmax is differentiable in
the maps).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dropsim import _util, drive, footprint
from dropsim.footprint import drop_radius
from dropsim.types import Params, SimConfig, State

REGION_DX = (-3, 0, 3)
DIRECTION_CHUNK = 64  # moving particles whose regions one trip of the hard choice reads


def region_cells(pos: jax.Array, radius: jax.Array, forward: jax.Array | None = None
                 ) -> tuple[jax.Array, jax.Array, jax.Array]:
  """The three regions in front of each particle.

  Args:
    pos: (n, 2) float32 cells.
    radius: (n,) float32 stamp radius, cells.
    forward: (n, 2) unit vectors, the direction "in front" (None: +y, the paper's).

  Returns:
    xs, ys: (n, 3, 9) int32 cell coordinates of the 3 regions' 9 cells;
    centre: (n, 3, 2) float32 offsets of the region centres from the drop's cell.
  """
  cell = jnp.round(jax.lax.stop_gradient(pos)).astype(jnp.int32)
  ahead = jnp.ceil(jax.lax.stop_gradient(radius)).astype(jnp.int32) + 2
  dx = jnp.array(REGION_DX, jnp.float32)
  if forward is None:
    forward = jnp.broadcast_to(jnp.array([0.0, 1.0], jnp.float32), pos.shape)
  local = jnp.stack([jnp.broadcast_to(dx, ahead.shape + (3,)),
                     jnp.broadcast_to(ahead[:, None].astype(jnp.float32),
                                      ahead.shape + (3,))], axis=-1)  # (n, 3, 2)
  centre = drive.to_pane(forward[:, None, :], local)
  block = jnp.round(jax.lax.stop_gradient(centre)).astype(jnp.int32)
  ox, oy = jnp.meshgrid(jnp.arange(-1, 2), jnp.arange(-1, 2), indexing="xy")
  ox, oy = ox.reshape(-1), oy.reshape(-1)
  xs = cell[:, 0, None, None] + block[..., 0, None] + ox[None, None, :]
  ys = cell[:, 1, None, None] + block[..., 1, None] + oy[None, None, :]
  return xs, ys, centre


def _sum_regions(grid: jax.Array, xs: jax.Array, ys: jax.Array,
                 wrap: tuple[bool, bool] = (False, False)) -> jax.Array:
  """Sums of ``grid`` over the cells (xs, ys) along the last axis; cells beyond the
  pane count 0, except along a wrapped axis (``wrap`` = (x, y)), where they are
  read modulo the pane (``dropsim.periodic``)."""
  grid = jnp.asarray(grid)  # maps set by hand may be NumPy arrays
  h, w = grid.shape
  if wrap[0]:
    xs = jnp.remainder(xs, w)
  if wrap[1]:
    ys = jnp.remainder(ys, h)
  inside = (xs >= 0) & (xs < w) & (ys >= 0) & (ys < h)
  flat = jnp.where(inside, ys * w + xs, h * w)
  values = grid.reshape(-1).at[flat].get(mode="fill", fill_value=0.0)
  return jnp.sum(values, axis=-1)


def choose_direction(config: SimConfig, params: Params, state: State) -> State:
  """Turns v~ into v = s w and moves the particles: p <- p + v dt.

  ``prev_pos`` records where each particle was, for the trail (§5.4). Resting
  particles (s = 0) stay where they are. Random tie-breaks come from
  ``stage_key(key, step, DIRECTION)``.

  Gradients: the speed s carries them in both modes, and the direction of the drive
  (gravity_angle, wind) through the region centres; in the hard mode the region
  choice is an integer (stop-gradient); in the relaxed mode they reach the height
  and affinity maps through the softmax.
  """
  p = state.particles
  speed = _util.safe_norm(p.vel)
  radius = drop_radius(config, params, p.mass)
  if config.stretch:  # a stretched drop's own water reaches a s ahead, not a
    radius = radius * footprint.stretch_factor(config, params, p.vel)
  safe_mass = jnp.where(p.alive & (p.mass > 0), p.mass, 1.0)
  wind = drive.wind_velocity(config, params, state.key, state.step)
  forward = drive.drive_direction(params, drive.drive_vector(params, safe_mass, wind))
  # Every slot's centres (the gradients' path); its cells xs, ys are read by the
  # relaxed mode only (unused in the hard mode, and removed by XLA there).
  xs, ys, centre = region_cells(p.pos, radius, forward)
  wrap = (config.wrap_x, config.wrap_y)
  # |centre| as x^2 + y^2 written out: the same bits as jnp.linalg.norm, whose sum
  # over 2 entries XLA:CPU hands to a library reduction (-2.4 to -3.6 % of the
  # 500^2 step at capacity 1152, in-process A/B; equal at 576).
  length = jnp.sqrt(centre[..., 0] * centre[..., 0] + centre[..., 1] * centre[..., 1])
  unit = centre / length[..., None]  # (n, 3, 2)

  if config.relaxed_direction:
    water = _sum_regions(state.height, xs, ys, wrap)  # (n, 3)
    affinity = _sum_regions(state.affinity, xs, ys, wrap)
    has_water = jnp.max(water, axis=-1) > 0
    score = jnp.where(has_water[:, None], water, affinity)
    scale = jnp.max(jnp.abs(score), axis=-1, keepdims=True)
    score = score / jnp.where(scale > 0, scale, 1.0)
    weights = jax.nn.softmax(score / params.direction_temperature, axis=-1)
    w = jnp.sum(weights[..., None] * unit, axis=1)
    w = w / _util.safe_norm(w)[:, None]
  else:
    words = _util.random_words(_util.stage_key(state.key, state.step, _util.DIRECTION),
                               speed.shape)
    random_choice = _util.small_ints(words, 3, 1)[:, 0]
    choice = _hard_choice(config, state, p.alive & (speed > 0), p.pos, radius, forward,
                          random_choice)
    w = jnp.take_along_axis(unit, choice[:, None, None], axis=1)[:, 0]
  vel = speed[:, None] * w
  pos = p.pos + vel * params.dt
  return state.replace(particles=p.replace(vel=vel, prev_pos=p.pos, pos=pos))


def _choose(water: jax.Array, affinity: jax.Array, random_choice: jax.Array) -> jax.Array:
  """§4.1's rule for (k, 3) region sums: the most water, else the highest affinity,
  else ``random_choice`` (k,): (k,) int32 in 0..2."""
  has_water = jnp.max(water, axis=-1) > 0
  distinct = jnp.max(affinity, axis=-1) > jnp.min(affinity, axis=-1)
  return jnp.where(has_water, jnp.argmax(water, axis=-1),
                   jnp.where(distinct, jnp.argmax(affinity, axis=-1),
                             random_choice)).astype(jnp.int32)


def _hard_choice(config: SimConfig, state: State, moving: jax.Array, pos: jax.Array,
                 radius: jax.Array, forward: jax.Array, random_choice: jax.Array
                 ) -> jax.Array:
  """The hard mode's region choice, (n,) int32 in 0..2, for the ``moving`` (n,)
  particles; 1 (straight ahead) for the others, whose speed is 0.

  The moving particles are listed in slot order and read ``DIRECTION_CHUNK`` at a
  time, in a while loop of ceil(moving / DIRECTION_CHUNK) trips (module
  docstring, "Cost"): each particle's choice is what reading every slot gives,
  the same sums of the same cells. Integer, so nothing here is differentiated
  (inputs stop-gradient; the while loop is not reverse-differentiable).
  """
  n = config.capacity
  k = min(DIRECTION_CHUNK, n)
  order = _util.first_true(moving, -(-n // k) * k, n)  # then n: no particle
  count = jnp.sum(moving, dtype=jnp.int32)
  pos, radius, forward = (jax.lax.stop_gradient(x) for x in (pos, radius, forward))
  height, affinity = (jax.lax.stop_gradient(x) for x in (state.height, state.affinity))
  wrap = (config.wrap_x, config.wrap_y)

  def trip(carry):
    t, choice = carry
    slots = jax.lax.dynamic_slice(order, (t * k,), (k,))
    at = jnp.minimum(slots, n - 1)  # the fill rows read a real slot; not written
    xs, ys, _ = region_cells(pos[at], radius[at], forward[at])
    picked = _choose(_sum_regions(height, xs, ys, wrap),
                     _sum_regions(affinity, xs, ys, wrap), random_choice[at])
    return t + 1, choice.at[slots].set(picked, mode="drop")

  init = (jnp.int32(0), jnp.ones((n,), jnp.int32))
  return jax.lax.while_loop(lambda c: c[0] * k < count, trip, init)[1]
