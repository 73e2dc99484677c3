"""§5.1, §5.3, §5.4: stamping, the max rule, the ID map, trails without gaps."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dropsim
from dropsim.stages import assign_drop_shapes, compute_height_map
from dropsim.stages.heightmap import drop_radius, stamp_rounding

import reference
from conftest import dry_state, with_drops_anywhere

stamp_jit = jax.jit(compute_height_map, static_argnums=0)


def random_scene(config, params, seed, n=30, margin=2.0):
  rng = np.random.default_rng(seed)
  state = dry_state(config, params, seed)
  pos = rng.uniform([margin, margin], [config.width - margin, config.height - margin],
                    (n, 2))
  mass = rng.uniform(2e-6, 3e-4, n)
  state = with_drops_anywhere(config, state, pos, mass)  # margin < 0: over the edges
  p = state.particles
  moving = jnp.asarray(rng.uniform(size=config.capacity) < 0.5) & p.alive
  step = jnp.asarray(rng.uniform(-3, 3, (config.capacity, 2)), jnp.float32)
  p = p.replace(prev_pos=jnp.where(moving[:, None], p.pos - step, p.pos),
                vel=jnp.where(moving[:, None], step / params.dt, 0.0))
  p = p.replace(residual=jnp.asarray(rng.uniform(size=config.capacity) < 0.3) & p.alive)
  state = state.replace(particles=p)
  state = assign_drop_shapes(config, params, state)  # shapes for the resting ones
  prior = jnp.asarray(rng.uniform(0, 1.5, (config.height, config.width)) *
                      (rng.uniform(size=(config.height, config.width)) < 0.2), jnp.float32)
  return state.replace(height=prior)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_height_and_id_map_match_numpy_reference(seed, params):
  config = dropsim.SimConfig(height=40, width=36, capacity=48, big_windows=24)
  state = random_scene(config, params, seed)
  assert int(jnp.sum(state.particles.n_hemispheres > 1)) > 0  # multi-hemisphere shapes
  out = stamp_jit(config, params, state)
  assert int(out.stats.window_overflow) == 0
  ref_h, ref_ids, best = reference.height_and_ids(config, params, state)
  # Stamps are rounded down by the key packing (heightmap.stamp_rounding);
  # float32 r^2 - d^2 loses digits near a rim, hence the absolute tolerance.
  rel = stamp_rounding(config) * 2
  np.testing.assert_allclose(np.asarray(out.height), ref_h, rtol=rel, atol=2e-4)
  ids = np.asarray(out.ids)
  residual = np.asarray(state.particles.residual)
  np.testing.assert_array_equal(np.asarray(out.residual_cells), (ids >= 0) & residual[ids])
  covered = best > 1e-3
  assert np.all(ids[covered] >= 0) and np.all(ids[best == 0] == -1)
  # Where two stamps tie within the rounding, either owner is right.
  stamps = reference.stamps(config, params, state.particles)
  for y, x in zip(*np.nonzero((ids != ref_ids) & covered)):
    assert stamps[ids[y, x]].get((x, y), 0.0) == pytest.approx(best[y, x], rel=rel, abs=2e-4)


@pytest.mark.parametrize("shape", [(40, 36), (12, 10)])
def test_shapes_over_the_pane_edges_match_numpy_reference(shape, params):
  # Windows are clamped into the pane (heightmap._origin): drops centred on and
  # beyond the edges, and a pane smaller than one window (extended scratch grid),
  # must still get exactly their on-pane stamps.
  config = dropsim.SimConfig(height=shape[0], width=shape[1], capacity=48, big_windows=24)
  state = random_scene(config, params, 7, n=20 if shape[0] > 12 else 6, margin=-2.5)
  out = stamp_jit(config, params, state)
  ref_h, ref_ids, best = reference.height_and_ids(config, params, state)
  rel = stamp_rounding(config) * 2
  np.testing.assert_allclose(np.asarray(out.height), ref_h, rtol=rel, atol=2e-4)
  ids = np.asarray(out.ids)
  assert np.all(ids[best > 1e-3] >= 0) and np.all(ids[best == 0] == -1)
  edge = np.zeros(best.shape, bool)
  edge[:3], edge[-3:], edge[:, :3], edge[:, -3:] = True, True, True, True
  assert np.any((best > 0) & edge)  # the scene does stamp along the edges


def big_and_small_shapes(config, params, heavy_moving, heavy_wide):
  """Drops that need a big window, more than 4 cells (the reach of a small window
  of 10 cells) from their centre, and light ones that fit a small one."""
  pos, mass, moving, step = [], [], [], []
  for i in range(heavy_moving):  # capsules: half the segment 1.5 + r 3 = 4.5 > 4
    pos.append([4.0 + 6.0 * i, 8.0]), mass.append(2 * np.pi * 1000 * 0.003 ** 3 / 3)
    moving.append(True), step.append([3.0, -2.0])
  for i in range(heavy_wide):  # r = max_radius = 5, half the segment 1.5: 6.5 > 4
    pos.append([6.0 + 12.0 * i, 22.0]), mass.append(3e-4), moving.append(True)
    step.append([3.0, 2.0])
  for i in range(6):  # r = 1.7 resting, or r = 0.75 moving one cell: small windows
    pos.append([3.0 + 6.0 * i, 34.0]), mass.append(1e-5 if i % 2 else 1e-6)
    moving.append(i % 2 == 0), step.append([1.0, 0.0] if i % 2 == 0 else [0.0, 0.0])
  state = dropsim.add_drops(config, dry_state(config, params), pos, mass)
  p = state.particles
  k = len(pos)
  moving = jnp.zeros(config.capacity, bool).at[:k].set(jnp.asarray(moving))
  step = jnp.zeros((config.capacity, 2), jnp.float32).at[:k].set(jnp.asarray(step))
  return state.replace(particles=p.replace(
      prev_pos=p.pos - step, vel=step / params.dt,
      n_hemispheres=jnp.where(p.alive & ~moving, 1, 0)))


@pytest.mark.parametrize("heavy_moving, heavy_wide, overflow", [(5, 2, 3), (2, 1, 0)])
def test_particles_without_a_window_of_their_size_are_counted_and_stamped_exactly(
    params, heavy_moving, heavy_wide, overflow):
  """stats.window_overflow adds, per step, the particles that needed a big window
  beyond SimConfig.num_big_windows (here big_windows = 4); the spill pass stamps
  them, so every drop gets its exact stamp either way."""
  config = dropsim.SimConfig(height=40, width=36, capacity=48, big_windows=4,
                             small_window=10, max_radius=5.0)
  state = big_and_small_shapes(config, params, heavy_moving, heavy_wide)
  state = state.replace(stats=state.stats.replace(window_overflow=jnp.int32(10)))
  out = stamp_jit(config, params, state)
  assert int(out.stats.window_overflow) == 10 + overflow
  assert int(out.windows.num_spill) == overflow
  assert int(stamp_jit(config, params, out).stats.window_overflow) == 10 + 2 * overflow
  ref_h, ref_ids, best = reference.height_and_ids(config, params, state)
  err = np.abs(np.asarray(out.height) - ref_h) - 2 * stamp_rounding(config) * ref_h
  assert np.max(err) < 2e-4
  ids = np.asarray(out.ids)
  for i in range(heavy_moving + heavy_wide + 6):  # every drop owns its cells
    assert np.any(ref_ids == i) and np.all(ids[(ref_ids == i) & (best > 1e-3)] == i)


def test_a_run_does_not_depend_on_how_many_big_windows_there_are(params):
  """Spilled particles are stamped and read for merging in big windows: rain with
  heavy runners gives the same state with one big window as with a big window for
  every particle (only the window bookkeeping differs): the particles bit for bit,
  the height map to a couple of ulps (the two configs compile to different XLA
  programs, which may round a fused smoothing pass differently)."""
  def run(big_windows):
    config = dropsim.SimConfig(height=48, width=40, capacity=40, big_windows=big_windows)
    # Fast heavy runners (less drag): trail capsules of 2-6 cells behind 5-cell caps.
    p = params.replace(spawn_rate=jnp.float32(600.0), drag=jnp.float32(150.0))
    state = dropsim.init(config, p, jax.random.key(4))
    state = dropsim.add_drops(config, state, [[8.0, 4.0], [20.0, 6.0], [31.0, 3.0]],
                              [3e-4, 2e-4, 4e-4])
    state, _ = dropsim.rollout(config, p, state, 60)
    return state

  few, all_big = run(1), run(40)
  assert int(few.stats.window_overflow) > 20 and int(all_big.stats.window_overflow) == 0
  assert int(few.stats.merges) > 0
  drop_windows = lambda s: s.replace(windows=None, stats=s.stats.replace(window_overflow=0))
  np.testing.assert_array_max_ulp(np.asarray(few.height), np.asarray(all_big.height), 2)
  drop_height = lambda s: drop_windows(s).replace(height=None)
  for a, b in zip(jax.tree.leaves(drop_height(few)), jax.tree.leaves(drop_height(all_big))):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_hemisphere_radius_is_cbrt_3m_over_2_pi_rho(params):
  """At a 90 degree contact angle the caps are the paper's hemispheres (§5.1)."""
  config = dropsim.SimConfig(cell_size=1e-3, max_radius=50.0)
  params = params.replace(contact_angle=jnp.float32(math.pi / 2))
  m = jnp.array([1e-6, 3.4e-5, 2e-4], jnp.float32)
  r = drop_radius(config, params, m, jnp.ones(3, jnp.int32))
  expected = np.cbrt(3 * np.asarray(m) / (2 * np.pi * 1000.0)) / 1e-3
  np.testing.assert_allclose(np.asarray(r), expected, rtol=1e-6)
  # N hemispheres of mass m / N (NOTES.md's corrected §5.3 formula).
  r5 = drop_radius(config, params, m, jnp.full(3, 5, jnp.int32))
  np.testing.assert_allclose(np.asarray(r5), expected / np.cbrt(5.0), rtol=1e-6)


@pytest.mark.parametrize("degrees", [30.0, 45.0, 60.0])
def test_drops_are_spherical_caps_of_their_volume(params, degrees):
  """A resting drop's stamp is the cap of contact angle theta holding its volume: its
  contact radius a, height R (1 - cos theta) and summed stamp volume match the cap's,
  worked out by hand from V = pi/3 R^3 (2 + cos)(1 - cos)^2, a = R sin."""
  th = math.radians(degrees)
  config = dropsim.SimConfig(height=40, width=40, capacity=8, max_radius=12.0)
  params = params.replace(contact_angle=jnp.float32(th))
  m = 4e-5
  R = (m / 1000.0 / (math.pi / 3 * (2 + math.cos(th)) * (1 - math.cos(th)) ** 2)) ** (1 / 3)
  a, top = R * math.sin(th) / 1e-3, R * (1 - math.cos(th)) / 1e-3
  state = dropsim.add_drops(config, dry_state(config, params), [[20.0, 20.0]], [m])
  p = state.particles
  state = state.replace(particles=p.replace(n_hemispheres=p.n_hemispheres.at[0].set(1)))
  h = np.asarray(stamp_jit(config, params, state).height)
  assert float(drop_radius(config, params, jnp.array([m]), jnp.ones(1, jnp.int32))[0]) == (
      pytest.approx(a, rel=1e-5))
  assert h.max() == pytest.approx(top, rel=1e-3)
  wet = h > 0
  assert abs(wet.sum() - math.pi * a * a) < 2 * math.pi * a  # the contact disc, +-1 cell rim
  assert h.sum() * 1e-9 == pytest.approx(m / 1000.0, rel=0.03)  # the drop's volume
  # Flatter lenses at smaller angles: the same mass covers more glass.
  if degrees < 90:
    hemi = float(drop_radius(config, params.replace(contact_angle=jnp.float32(math.pi / 2)),
                             jnp.array([m]), jnp.ones(1, jnp.int32))[0])
    assert a > hemi


def test_max_rule_keeps_higher_existing_water(params):
  # The pane of test_fast_particle_trail_has_no_gaps: one stamping program for both.
  config = dropsim.SimConfig(height=40, width=40, capacity=8)
  state = dropsim.add_drops(config, dry_state(config, params), [[20.0, 20.0]], [3e-5])
  state = state.replace(height=jnp.full((40, 40), 10.0, jnp.float32))
  out = stamp_jit(config, params, state)
  assert np.all(np.asarray(out.height) == 10.0)
  assert np.asarray(out.ids)[20, 20] == 0  # the ID map still records the drop


@pytest.mark.parametrize("delta", [(3.0, 2.6), (-2.9, 2.9), (0.4, 3.0), (2.99, -0.2)])
def test_fast_particle_trail_has_no_gaps(delta, params):
  """Every cell the segment p0 -> p passes through gets water (§5.4)."""
  config = dropsim.SimConfig(height=40, width=40, capacity=8)
  start = np.array([20.3, 15.6])
  end = start + np.array(delta)
  tiny = 1e-8  # radius well below a cell: only the trail rule can cover the path
  state = dropsim.add_drops(config, dry_state(config, params), [end], [tiny])
  p = state.particles
  state = state.replace(particles=p.replace(
      prev_pos=p.prev_pos.at[0].set(jnp.asarray(start, jnp.float32)),
      vel=p.vel.at[0].set(jnp.asarray(delta, jnp.float32) / params.dt)))
  h = np.asarray(stamp_jit(config, params, state).height)
  # Supercover: sample the segment densely and collect the cells it passes through.
  t = np.linspace(0, 1, 2001)[:, None]
  pts = start + t * (end - start)
  cells = {tuple(c) for c in np.round(pts).astype(int)}
  assert len(cells) >= 3
  for x, y in cells:
    assert h[y, x] > 0, f"gap at cell {(x, y)}"


def test_a_nan_height_wins_no_cell(params, monkeypatch):
  """NaN bits read as a large int: unguarded, a NaN stamp took every cell of its
  window in the scatter-max of packed keys (and inf likewise)."""
  from dropsim.stages import heightmap
  config = dropsim.SimConfig(height=32, width=32, capacity=8)
  state = dropsim.add_drops(config, dry_state(config, params), [[12.0, 16.0], [15.0, 16.0]],
                            [3e-5, 1e-4])
  # Jitted (one compile each) rather than run op by op; each through a lambda of its
  # own, so that the second one is traced anew and sees the poisoned window_heights.
  plan = jax.jit(lambda p: heightmap.plan_windows(config, params, p))(state.particles)
  clean = jax.jit(lambda plan: heightmap.stamp(config, plan))(plan)
  # window_heights gets the caps' sphere radii R = a / sin(theta).
  heavy = float(drop_radius(config, params, jnp.float32(1e-4), jnp.int32(1))) / float(
      jnp.sin(params.contact_angle))
  real = heightmap.window_heights

  def poisoned(start, end, radii, origin, size, depth=None):
    h = real(start, end, radii, origin, size, depth)
    # The heavy drop's stamps turn NaN where it has water, inf beside that.
    mine = (jnp.abs(radii[:, 0] - heavy) < 1e-6)[:, None, None]
    return jnp.where(mine & (h > 0), jnp.nan, jnp.where(mine & (h == 0), jnp.inf, h))

  monkeypatch.setattr(heightmap, "window_heights", poisoned)
  heights, ids, _ = jax.jit(lambda plan: heightmap.stamp(config, plan))(plan)
  heights, ids = np.asarray(heights), np.asarray(ids)
  assert np.all(np.isfinite(heights))
  assert not np.any(ids == 1)  # the poisoned drop owns no cell
  light = np.asarray(clean[1]) == 0
  np.testing.assert_array_equal(ids[light], 0)  # the other drop keeps its own cells
  np.testing.assert_array_equal(heights[light], np.asarray(clean[0])[light])
  assert np.all(heights[ids == -1] == 0) and np.all(heights[ids == 0] > 0)
