"""Whole-step properties: mass ledger, reproducibility, tracing, vmap, residual flows."""

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dropsim

from conftest import dry_state

CONFIG = dropsim.SimConfig(height=48, width=40, capacity=64)
RAIN = dropsim.Params(spawn_rate=300.0)
# The eager entry point, as users call it: without an observer one executable per
# config serves every step count (the count is a loop bound; test_eager checks the
# bits against a jitted scan), and observers compare by what they compute.
rollout = dropsim.rollout


def ledger_error(state):
  lg = state.ledger
  return lg.added - (dropsim.total_mass(state) + lg.left + lg.refused), lg.added


@pytest.mark.parametrize("capacity", [64, 12])
def test_mass_ledger_balances_after_every_step(capacity):
  config = dropsim.SimConfig(height=48, width=40, capacity=capacity)
  state = dry_state(config, RAIN)
  state = dropsim.add_drops(config, state, [[20.0, 5.0]], [2e-3])  # a flow, too
  final, (err, added) = rollout(config, RAIN, state, 1000, ledger_error)
  err, added = np.asarray(err), np.asarray(added)
  assert np.all(np.abs(err) <= 1e-5 * added + 1e-10)
  assert float(final.ledger.left) > 0 and int(final.stats.merges) > 0
  if capacity == 12:
    assert float(final.ledger.refused) > 0  # the small capacity overflowed
  else:
    assert float(final.ledger.refused) == 0
  chex.assert_tree_all_finite(final)


def run_200(state):
  """200 steps as two rollouts of 100 (the length the vmap test below compiles too;
  chunks equal one straight rollout bit for bit, test_chunked_rollout_...)."""
  return rollout(CONFIG, RAIN, rollout(CONFIG, RAIN, state, 100, None)[0], 100, None)[0]


def test_same_key_same_run_bit_for_bit_and_different_keys_differ():
  a = run_200(dry_state(CONFIG, RAIN, seed=1))
  b = run_200(dry_state(CONFIG, RAIN, seed=1))
  c = run_200(dry_state(CONFIG, RAIN, seed=2))
  chex.assert_trees_all_equal(a, b)
  assert not np.array_equal(np.asarray(a.height), np.asarray(c.height))
  assert not np.array_equal(np.asarray(a.affinity), np.asarray(c.affinity))


def test_chunked_rollout_equals_straight_rollout():
  """rollout(100) then rollout(100) is 200 single steps, and rollout(100) the first
  100 of them, bit for bit: each equals the steps it stands for, however it is cut
  (a rollout drawing its random numbers from its own loop counter, not
  ``state.step``, would repeat the first chunk's rain in the second). One compiled
  length only (100, as in the tests around it), and the step."""
  s0 = dropsim.add_drops(CONFIG, dry_state(CONFIG, RAIN, seed=3), [[20.0, 4.0]], [1e-3])
  straight = rollout(CONFIG, RAIN, s0, 100, None)[0]
  chunked = rollout(CONFIG, RAIN, straight, 100, None)[0]
  step = jax.jit(dropsim.step, static_argnums=0)
  stepped = s0
  for i in range(200):
    stepped = step(CONFIG, RAIN, stepped)
    if i == 99:
      chex.assert_trees_all_equal(straight, stepped)
  chex.assert_trees_all_equal(chunked, stepped)


def test_step_traces_once_per_config():
  @jax.jit
  @chex.assert_max_traces(n=1)
  def step(params, state):
    return dropsim.step(CONFIG, params, state)

  state = dry_state(CONFIG, RAIN)
  for i in range(4):
    params = RAIN.replace(gravity=jnp.float32(9.0 + i), mu=jnp.float32(1.1 + 0.1 * i))
    state = step(params, state)
  chex.assert_tree_all_finite(state)


def test_vmap_over_keys_and_params_matches_single_runs():
  keys = jax.random.split(jax.random.key(7), 3)
  params = jax.tree.map(lambda *x: jnp.stack(x), *[
      RAIN.replace(spawn_rate=jnp.float32(r), gravity=jnp.float32(g))
      for r, g in [(100.0, 9.81), (400.0, 5.0), (250.0, 20.0)]])
  states = jax.vmap(dropsim.init, in_axes=(None, 0, 0))(CONFIG, params, keys)
  run = jax.jit(jax.vmap(lambda p, s: dropsim.rollout(CONFIG, p, s, 100)[0]))
  batch = run(params, states)
  for i in range(3):
    p_i = jax.tree.map(lambda x: x[i], params)
    single = rollout(CONFIG, p_i, dropsim.init(CONFIG, p_i, keys[i]), 100, None)[0]
    chex.assert_trees_all_close(jax.tree.map(lambda x: x[i], batch), single,
                                rtol=1e-5, atol=1e-6)
  counts = np.asarray(jnp.sum(batch.particles.alive, axis=1))
  assert len(set(counts.tolist())) > 1  # members really differ


def expected_residuals(params, moving_steps, max_tau_steps=400):
  """E[# droplets] of a flow moving for n steps, from the discrete hazard (1)."""
  dt = float(params.dt)
  tau = np.arange(max_tau_steps) * dt  # eq. (1), by hand
  tau_max = float(params.tau_max)
  pr = np.minimum(1.0, float(params.beta) * dt / tau_max * np.minimum(1.0, tau / tau_max))
  out = []
  dist = np.zeros(max_tau_steps)
  dist[0] = 1.0
  total = 0.0
  for _ in range(max(moving_steps) + 1):
    out.append(total)
    emit = dist * pr
    total += emit.sum()
    stay = dist - emit
    dist = np.concatenate([[emit.sum()], stay[:-1]])
    dist[-1] += stay[-1]  # tau beyond the table: same (saturated) hazard
  return np.array([out[n] for n in moving_steps])


def test_flow_leaves_resting_residual_droplets_at_the_rate_of_eq_1():
  """A heavy flow down a tall pane (§4.2, Fig. 6): droplets stay behind and rest."""
  config = dropsim.SimConfig(height=300, width=24, capacity=32, max_new_drops=1)
  params = dropsim.Params(spawn_rate=0.0)
  m0 = 2e-3
  n_panes = 48

  def start(key):
    state = dropsim.init(config, params, key)
    return dropsim.add_drops(config, state, [[12.0, 3.0]], [m0])

  def flows_moving(s):
    p = s.particles
    return jnp.sum(p.alive & ~p.residual & jnp.any(p.vel != 0, axis=-1))

  states = jax.vmap(start)(jax.random.split(jax.random.key(11), n_panes))
  run = jax.jit(jax.vmap(lambda s: dropsim.rollout(config, params, s, 260, flows_moving)))
  final, moving = run(states)
  moving = np.asarray(moving)  # (panes, steps)
  assert moving.max() <= 1  # one flow per pane, never split into two movers
  p = final.particles
  alive, res = np.asarray(p.alive), np.asarray(p.residual)
  assert not np.any(alive & ~res)  # every flow ran off the bottom of the pane
  droplets = alive & res
  count = droplets.sum()
  # They stay behind, at rest, lighter than m_static, and hold the missing mass.
  assert np.all(np.asarray(p.vel)[droplets] == 0)
  assert np.all(np.asarray(p.mass)[droplets] <= float(params.m_static) * (1 + 1e-6))
  np.testing.assert_allclose(np.asarray(final.ledger.left) + np.sum(np.where(droplets, np.asarray(p.mass), 0), axis=1), m0, rtol=1e-5)
  # Their number follows the hazard of eq. (1), given each flow's time on the pane.
  n_steps = moving.sum(axis=1)
  expected = expected_residuals(params, n_steps).sum()
  assert count == pytest.approx(expected, abs=3.5 * math.sqrt(expected))
  per_second = count / (n_steps.sum() * float(params.dt))
  assert per_second > 1.0  # a visible trail of droplets
