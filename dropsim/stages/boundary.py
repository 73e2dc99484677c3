"""Stage 9, leaving the pane: particles whose centre is off the grid are removed.

The pane covers cell centres 0..width-1 and 0..height-1, i.e. x in [-0.5, width - 0.5)
and y in [-0.5, height - 0.5). A particle outside is removed; its mass is booked in
``ledger.left`` (mass conservation, §7.1) and its ID-map cells are cleared.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dropsim.types import Params, SimConfig, State


def remove_departed(config: SimConfig, params: Params, state: State) -> State:
  del params
  p = state.particles
  x, y = p.pos[:, 0], p.pos[:, 1]
  gone = p.alive & ((x < -0.5) | (x >= config.width - 0.5)
                    | (y < -0.5) | (y >= config.height - 0.5))
  left = jnp.sum(jnp.where(gone, p.mass, 0.0))
  table = jnp.concatenate([jnp.zeros((1,), bool), gone])
  # Most steps nobody leaves: skip the pass over the grid then (under vmap the
  # cond becomes a select and both branches run).
  ids = jax.lax.cond(jnp.any(gone), lambda ids: jnp.where(table[ids + 1], -1, ids),
                     lambda ids: ids, state.ids)
  particles = p.replace(alive=p.alive & ~gone, mass=jnp.where(gone, 0.0, p.mass))
  return state.replace(particles=particles, ids=ids,
                       ledger=state.ledger.replace(left=state.ledger.left + left))
