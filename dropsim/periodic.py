"""Periodic boundaries for tileable panes (``SimConfig.wrap_x``, ``wrap_y``; beyond
§7.1, docs/paper.md "Periodic boundaries").

The paper's pane has edges: a drop that runs off it is gone (§7.1's mass balance,
``stages.boundary``). A pane meant to be tiled as a texture (a game shader's rain
on glass) has none along a wrapped axis: the cell past the last column is the
first column, so the pane is a torus (both axes), a cylinder (one) or the paper's
pane (neither). What this means for each stage:

* particles: positions are taken modulo the pane at the end of each step
  (``stages.boundary``: x into [-0.5, width - 0.5), the trail start ``prev_pos``
  shifted with it), so a drop that leaves through the right edge comes back
  through the left; within a step a moved drop may lie up to ``max_step`` cells
  beyond an edge, and every reader below takes cells modulo the pane;
* stamping (§5.1): a window's cells are evaluated at their unwrapped positions
  and written to cells modulo the pane (``dropsim.windows``): rows modulo the
  height, and a window row that crosses the right seam lands in a margin of the
  scratch grid that is folded back onto the first columns with the same max rule;
* smoothing and erosion (§5.2): the 3x3 neighbourhoods read across the seam
  (``pad1``);
* merging (§6): the ID map is read in the windows modulo the pane, and "lowest
  member" compares positions as seen from the group (``nearest_image``);
* direction (§4.1): the regions in front read cells modulo the pane;
* rendering: the normal map's central differences read across the seam.

Axes that do not wrap keep the paper's behaviour exactly, and with neither the
step is the same program as without this module. Helpers only: it imports no stage.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dropsim import xla_cpu
from dropsim.types import SimConfig


def wraps(config: SimConfig) -> tuple[bool, bool]:
  """(wrap_x, wrap_y): which axes are periodic, in (x, y) order."""
  return bool(config.wrap_x), bool(config.wrap_y)


def any_wrap(config: SimConfig) -> bool:
  return bool(config.wrap_x or config.wrap_y)


def wrap_positions(config: SimConfig, pos: jax.Array) -> jax.Array:
  """(..., 2) positions (x, y), cells, taken into [-0.5, size - 0.5) along the
  wrapped axes (others untouched). The shift is a whole number of panes, so the
  gradient with respect to ``pos`` is the identity."""
  out = []
  for axis, (wrap, size) in enumerate(zip(wraps(config), (config.width, config.height))):
    v = pos[..., axis]
    if wrap:
      shift = jax.lax.stop_gradient(jnp.floor((v + 0.5) / size)) * size
      v = v - shift
      # floor can leave v == size - 0.5 by rounding (v just below -0.5): fold it.
      v = jnp.where(v >= size - 0.5, v - size, v)
    out.append(v)
  return jnp.stack(out, axis=-1)


def off_pane(config: SimConfig, pos: jax.Array) -> jax.Array:
  """(...,) bool: positions beyond an edge that does not wrap (a particle there has
  left the pane, ``stages.boundary``)."""
  x, y = pos[..., 0], pos[..., 1]
  off = jnp.zeros(x.shape, bool)
  if not config.wrap_x:
    off = off | (x < -0.5) | (x >= config.width - 0.5)
  if not config.wrap_y:
    off = off | (y < -0.5) | (y >= config.height - 0.5)
  return off


def nearest_image(config: SimConfig, pos: jax.Array, ref: jax.Array) -> jax.Array:
  """``pos`` moved by whole panes along the wrapped axes to the image nearest ``ref``
  (both (..., 2) cells): how ``ref`` sees ``pos`` across a seam."""
  out = []
  for axis, (wrap, size) in enumerate(zip(wraps(config), (config.width, config.height))):
    v = pos[..., axis]
    if wrap:
      d = v - ref[..., axis]
      v = v - jax.lax.stop_gradient(jnp.round(d / size)) * size
    out.append(v)
  return jnp.stack(out, axis=-1)


def wrap_cells(config: SimConfig, xs: jax.Array, ys: jax.Array):
  """Integer cell coordinates taken modulo the pane along the wrapped axes."""
  if config.wrap_x:
    xs = jnp.remainder(xs, config.width)
  if config.wrap_y:
    ys = jnp.remainder(ys, config.height)
  return xs, ys


def pad1(config: SimConfig, grid: jax.Array, value) -> jax.Array:
  """``grid`` (H, W) padded by one cell on every side: periodically along the
  wrapped axes, with ``value`` along the others. Without wrapping it is
  ``jnp.pad(grid, 1, constant_values=value)``, written for a zero ``value`` as
  ``xla_cpu.zero_pad1`` (an update of a zero grid XLA does not fold back into
  its readers' inputs)."""
  if not any_wrap(config):
    if isinstance(value, (int, float)) and value == 0:
      return xla_cpu.zero_pad1(grid)
    return jnp.pad(grid, 1, constant_values=value)
  if config.wrap_y:
    grid = jnp.concatenate([grid[-1:], grid, grid[:1]], axis=0)
  else:
    grid = jnp.pad(grid, ((1, 1), (0, 0)), constant_values=value)
  if config.wrap_x:
    grid = jnp.concatenate([grid[:, -1:], grid, grid[:, :1]], axis=1)
  else:
    grid = jnp.pad(grid, ((0, 0), (1, 1)), constant_values=value)
  return grid


def extend_columns(grid: jax.Array, columns: int) -> jax.Array:
  """(H, W) -> (H, columns >= W): the grid followed by periodic copies of itself."""
  w = grid.shape[1]
  reps = -(-columns // w)
  return jnp.tile(grid, (1, reps))[:, :columns] if reps > 1 else grid[:, :columns]
