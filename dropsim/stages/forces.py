"""Stage 2, external force and speed (§4.1).

a~_i = (m_i g - f_i) / m_i with friction f_i = m_static g, and v~_i = v_i^0 + a~_i dt;
the speed is s_i = |v~_i|. With this friction a drop with m_i <= m_static has no
positive acceleration and rests. Two settlements of open points (docs/paper.md):

* friction only brakes: when the braked velocity no longer points down the pane
  (v~ . g <= 0), the drop stops (s = 0) instead of being pushed uphill;
* nothing in the paper bounds the speed of a heavy drop; dropsim limits it softly,
  s <- v_max tanh(s / v_max) with v_max = max_step / dt cells/s, a terminal speed
  that keeps a particle within ``max_step`` cells per step (the size of the trail
  window, §5.4) and keeps gradients non-zero. At the default 1 mm cells and
  dt = 5 ms, v_max = 0.6 m/s. Applied every step the limit acts as a drag: a heavy
  drop settles at the speed v* = v_max tanh((v* + a~ dt) / v_max), about 0.34 m/s
  (343 cells/s) at the defaults, a plausible speed for a rivulet on glass.

The direction is chosen in the next stage; this one stores v~ (speed-limited) in
``particles.vel``.
"""

from __future__ import annotations

import jax.numpy as jnp

from dropsim import _util
from dropsim.types import Params, SimConfig, State


def apply_external_force(config: SimConfig, params: Params, state: State) -> State:
  """Sets ``particles.vel`` to v~ = v^0 + a~ dt, braked and speed-limited.

  Differentiable in gravity, m_static, dt, masses and velocities of moving drops.
  """
  p = state.particles
  g_cells = params.gravity / config.cell_size  # cells / s^2
  safe_mass = jnp.where(p.alive & (p.mass > 0), p.mass, 1.0)
  accel = g_cells * (1.0 - params.m_static / safe_mass)  # along +y
  v = p.vel.at[:, 1].add(accel * params.dt)
  moving = p.alive & (v[:, 1] > 0)
  speed = _util.safe_norm(v)
  v_max = config.max_step / params.dt
  limited = v_max * jnp.tanh(speed / v_max)
  scale = jnp.where(moving, limited / jnp.where(moving, speed, 1.0), 0.0)
  return state.replace(particles=p.replace(vel=v * scale[:, None]))
