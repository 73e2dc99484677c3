"""One simulation step (the paper's §3 pipeline) and rollouts on ``lax.scan``."""

from __future__ import annotations

from typing import Any, Callable

import jax

from dropsim.stages import PIPELINE
from dropsim.types import Params, SimConfig, State


def step(config: SimConfig, params: Params, state: State) -> State:
  """Advances the state by one time step ``params.dt``.

  The stages run in the order of §3: rain (§4), external force (§4.1), direction of
  movement (§4.1), residual droplets (§4.2), shapes of resting drops (§5.3), height
  map and ID map (§5.1, §5.4), smoothing and erosion (§5.2), merging (§6), and
  removal of particles that left the pane. Pure; use
  ``jax.jit(dropsim.step, static_argnums=0)``.
  """
  for name, stage in PIPELINE:
    with jax.named_scope(name):
      state = stage(config, params, state)
  return state.replace(step=state.step + 1)


def rollout(config: SimConfig, params: Params, state: State, num_steps: int,
            observe: Callable[[State], Any] | None = None) -> tuple[State, Any]:
  """Runs ``num_steps`` steps with ``lax.scan``.

  Args:
    config: static configuration.
    params: physical parameters.
    state: the initial state.
    num_steps: a static int.
    observe: ``observe(state)`` after each step returns a pytree; the stacked
      observations (leading axis ``num_steps``) are returned. None keeps nothing.

  Returns:
    (final state, observations or None). Random streams depend on ``state.step``
    only, so ``rollout(n)`` then ``rollout(m)`` equals ``rollout(n + m)``.
  """
  def body(s, _):
    s = step(config, params, s)
    return s, (None if observe is None else observe(s))

  return jax.lax.scan(body, state, None, length=num_steps)
