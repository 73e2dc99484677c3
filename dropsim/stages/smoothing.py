"""Stage 7, smoothing and erosion of the height map (§5.2, §5.5, Figs. 8-9).

Smoothing: every cell becomes the average of its 3x3 neighbourhood (itself included;
beyond the pane counts as dry), blended with weight ``Params.smoothing`` (1 = the
paper), then heights below eps_h are set to zero.

Erosion: a boundary cell is a wet cell with a dry 4-neighbour (NOTES.md: the printed
"H(x+1, y) = 0" alone is a typo). "Shifting the boundary inward" is read as the
boundary losing height at a rate: each step a boundary cell keeps a fraction
exp(-erosion_rate * dt) of its height, so trails thin from their edges at a speed set
in physical time (1/s) rather than per step (docs/paper.md). Boundary cells inside a
residual droplet's footprint (``state.residual_cells``) are left unchanged (§5.2). Cells under resting drops are
restamped each step (§5.5), so they keep their height.

Drainage (an extension, docs/paper.md): after erosion every cell keeps
exp(-drain_rate * dt) of its height. Smoothing conserves volume and the max-rule
stamps add it, so without a sink trails of heights ~ r (cells) never fall below
eps_h and a rainy pane floods; drops are restamped every step and do not drain.

Volume is not conserved by these operators (§7.1); mass lives in the particles.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dropsim.types import Params, SimConfig, State


def box_average(height: jax.Array) -> jax.Array:
  """3x3 mean with zero padding, (H, W) -> (H, W)."""
  p = jnp.pad(height, 1)
  rows = p[:-2] + p[1:-1] + p[2:]
  return (rows[:, :-2] + rows[:, 1:-1] + rows[:, 2:]) / 9.0


def smooth(params: Params, height: jax.Array) -> jax.Array:
  """The smoothing operator of §5.2, with the eps_h cut-off."""
  blended = height + params.smoothing * (box_average(height) - height)
  return jnp.where(blended < params.eps_h, 0.0, blended)


def boundary_cells(height: jax.Array) -> jax.Array:
  """(H, W) bool: wet cells with at least one dry 4-neighbour (outside is dry)."""
  dry = jnp.pad(height <= 0, 1, constant_values=True)
  # Left and right neighbours through a 1x3 max ``reduce_window`` (it also sees the
  # cell itself, which is wet wherever the result counts). It is a kernel of its own
  # that XLA:CPU does not fuse, so ``height`` (the smoothed map, in a step) is
  # materialised once; with four shifted slices XLA recomputed the 3x3 average inside
  # every neighbour test: 1.15 -> 0.52 ms at 500^2, 4.0 -> 1.5 ms at 1000^2.
  side = jax.lax.reduce_window(dry[1:-1].astype(jnp.int8), jnp.int8(0), jax.lax.max,
                               (1, 3), (1, 1), "VALID") > 0
  any_dry = side | dry[:-2, 1:-1] | dry[2:, 1:-1]
  return (height > 0) & any_dry


def erode(params: Params, height: jax.Array, exempt: jax.Array) -> jax.Array:
  """Boundary cells not in ``exempt`` keep exp(-erosion_rate dt) of their height."""
  keep = jnp.exp(-params.erosion_rate * params.dt)
  eroding = boundary_cells(height) & ~exempt
  return jnp.where(eroding, height * keep, height)


def smooth_and_erode(config: SimConfig, params: Params, state: State) -> State:
  """Applies smoothing then erosion to the whole height map.

  Differentiable in H, smoothing, erosion_rate and dt (the cut-off and the boundary
  test are masks).
  """
  del config
  height = smooth(params, state.height)
  height = erode(params, height, state.residual_cells)
  height = height * jnp.exp(-params.drain_rate * params.dt)
  return state.replace(height=height)
