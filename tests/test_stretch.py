"""Stretched drops (beyond §7.1, its own proposal): with ``SimConfig.stretch`` a
moving drop is drawn as its cap stretched along its velocity, at the same height and
volume; resting drops and default runs are unchanged."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dropsim
from dropsim import footprint
from dropsim.stages import compute_height_map, merge_drops
from dropsim.stages.heightmap import stamp_rounding

import reference
from conftest import dry_state
from test_heightmap import random_scene

stamp_jit = jax.jit(compute_height_map, static_argnums=0)
merge_jit = jax.jit(merge_drops, static_argnums=0)


def hand_aspect(speed, stretch_speed=0.3, max_stretch=2.5):
  """Length / width of a drop at ``speed`` m/s: docs/paper.md, "Stretched drops"."""
  room = max_stretch - 1.0
  return 1.0 + room * math.tanh(speed / (stretch_speed * room))


def one_drop(config, params, speed, degrees, mass=1e-4, trail=False):
  """A moving drop at the pane's centre, at ``speed`` m/s heading ``degrees`` from
  +y towards +x; with ``trail`` it came one step's way (prev_pos), else prev_pos =
  pos (a stretched cap and no trail)."""
  state = dry_state(config, params)
  centre = [config.width // 2, config.height // 2]  # a cell centre: the top is sampled
  state = dropsim.add_drops(config, state, [centre], [mass])
  p = state.particles
  th = math.radians(degrees)
  v = jnp.array([math.sin(th), math.cos(th)], jnp.float32) * (speed / config.cell_size)
  prev = p.pos.at[0].add(-v * params.dt) if trail else p.pos
  return state.replace(particles=p.replace(vel=p.vel.at[0].set(v), prev_pos=prev))


def moments(h, cell):
  """(volume m^3, long-axis angle in degrees from +y towards +x in [-90, 90), aspect
  ratio) of a height map (cells) from its second moments. An ellipse's moments go
  with its semi-axes squared, so sqrt(ratio) is its length / width."""
  ys, xs = np.nonzero(h > 0)
  w = h[ys, xs].astype(np.float64)
  mx, my = (w * xs).sum() / w.sum(), (w * ys).sum() / w.sum()
  c = np.array([[(w * (xs - mx) ** 2).sum(), (w * (xs - mx) * (ys - my)).sum()],
                [(w * (xs - mx) * (ys - my)).sum(), (w * (ys - my) ** 2).sum()]])
  ev, vec = np.linalg.eigh(c)
  ax = vec[:, 1]
  angle = (math.degrees(math.atan2(ax[0], ax[1])) + 90.0) % 180.0 - 90.0
  return w.sum() * cell ** 3, angle, math.sqrt(ev[1] / ev[0])


STRETCH = dict(height=48, width=48, capacity=8, max_radius=12.0, stretch=True)


@pytest.mark.parametrize("speed", [0.05, 0.2, 0.6, 3.0])
def test_a_stretched_drop_keeps_its_volume_and_height(params, speed):
  """The stretch maps the round cap by a map of determinant 1: the stamped volume is
  the drop's m / rho (and the unstretched stamp's) to within the discretisation,
  and the top is the cap's height R (1 - cos theta) either way."""
  m = 1e-4
  on = np.asarray(stamp_jit(dropsim.SimConfig(**STRETCH), params,
                            one_drop(dropsim.SimConfig(**STRETCH), params, speed, 20.0)).height)
  plain = dropsim.SimConfig(**{**STRETCH, "stretch": False})
  off = np.asarray(stamp_jit(plain, params, one_drop(plain, params, speed, 20.0)).height)
  vol_on, _, aspect = moments(on, 1e-3)
  assert aspect == pytest.approx(hand_aspect(speed), rel=0.05)  # it is stretched
  assert aspect > 1.1
  assert vol_on == pytest.approx(off.sum() * 1e-9, rel=0.01)
  assert vol_on == pytest.approx(m / 1000.0, rel=0.02)
  th = float(params.contact_angle)
  R = (m / 1000.0 / (math.pi / 3 * (2 + math.cos(th)) * (1 - math.cos(th)) ** 2)) ** (1 / 3)
  assert on.max() == pytest.approx(off.max(), rel=1e-3)
  assert on.max() == pytest.approx(R * (1 - math.cos(th)) / 1e-3, rel=2e-3)


@pytest.mark.parametrize("degrees", [30.0, -45.0, 75.0])
def test_the_long_axis_follows_the_velocity(params, degrees):
  """A drop heading 30 degrees from +y towards +x has its long axis at 30 degrees
  (gravity may point at any in-plane angle, Params.gravity_angle: the stretch
  follows the velocity, whatever drives it), and its length / width is the hand
  value of the stretch law."""
  config = dropsim.SimConfig(**STRETCH)
  h = np.asarray(stamp_jit(config, params, one_drop(config, params, 0.3, degrees)).height)
  _, angle, aspect = moments(h, config.cell_size)
  assert angle == pytest.approx(degrees, abs=2.0)
  assert aspect == pytest.approx(hand_aspect(0.3), rel=0.05)


def test_the_stretch_depends_on_the_physical_speed_only(params):
  """The same drop at the same speed in m/s: the same aspect ratio on 1 mm and
  0.5 mm cells and at dt = 5 and 2.5 ms (the law reads U = |vel| cell_size, never
  dt), 1 exactly at rest."""
  fine = dropsim.SimConfig(**{**STRETCH, "height": 64, "width": 64, "cell_size": 5e-4})
  coarse = dropsim.SimConfig(**STRETCH)
  vel = lambda c: jnp.array([[0.0, 0.25 / c.cell_size]], jnp.float32)
  s_fine = float(footprint.stretch_factor(fine, params, vel(fine))[0])
  s_coarse = float(footprint.stretch_factor(coarse, params, vel(coarse))[0])
  assert s_fine == pytest.approx(s_coarse, rel=1e-6)
  assert s_fine ** 2 == pytest.approx(hand_aspect(0.25), rel=1e-5)
  assert float(footprint.stretch_factor(coarse, params, jnp.zeros((1, 2)))[0]) == 1.0
  aspects = []
  for config in (fine, coarse):
    for dt in (0.005, 0.0025):
      p = params.replace(dt=jnp.float32(dt))
      h = np.asarray(stamp_jit(config, p, one_drop(config, p, 0.25, 0.0)).height)
      aspects.append(moments(h, config.cell_size)[2])
  assert aspects[0] == aspects[1] and aspects[2] == aspects[3]  # dt does not enter
  assert aspects[0] == pytest.approx(aspects[2], rel=0.03)  # nor does the cell (to the grid)
  assert aspects[0] == pytest.approx(hand_aspect(0.25), rel=0.04)


def test_resting_and_still_drops_are_unchanged_bit_for_bit(params):
  """With the stretch on, a resting drop (any of its §5.3 shapes) and a moving drop
  at zero speed are stamped exactly as with it off: height, IDs, residual cells."""
  base = dict(height=40, width=36, capacity=48, big_windows=24)
  state = random_scene(dropsim.SimConfig(**base), params, 3)
  p = state.particles
  still = p.n_hemispheres == 0
  state = state.replace(particles=p.replace(vel=jnp.zeros_like(p.vel)))  # trails kept
  assert int(jnp.sum(p.alive & still)) > 0 and int(jnp.sum(p.n_hemispheres > 1)) > 0
  off = stamp_jit(dropsim.SimConfig(**base), params, state)
  on = stamp_jit(dropsim.SimConfig(**base, stretch=True), params, state)
  for name in ("height", "ids", "residual_cells"):
    np.testing.assert_array_equal(np.asarray(getattr(on, name)), np.asarray(getattr(off, name)))


@pytest.mark.parametrize("seed, big_windows", [(0, 24), (1, 24), (2, 2)])
def test_stretched_stamps_match_numpy_reference(params, seed, big_windows):
  """Moving drops at 0-0.85 m/s stretched along their velocities, swept along their
  trails, over resting drops and earlier water: the max rule and the ID map match
  the float64 reference (tests/reference.py, worked in each drop's own frame). With
  two big windows most stretched drops spill (the exact pass in big windows, which
  grow to hold the most stretched drop)."""
  config = dropsim.SimConfig(height=40, width=36, capacity=48, big_windows=big_windows,
                             stretch=True)
  state = random_scene(config, params, seed)
  out = stamp_jit(config, params, state)
  if big_windows == 2:
    assert int(out.stats.window_overflow) > 5
  else:
    assert int(out.stats.window_overflow) == 0
  ref_h, ref_ids, best = reference.height_and_ids(config, params, state)
  rel = stamp_rounding(config) * 2
  np.testing.assert_allclose(np.asarray(out.height), ref_h, rtol=rel, atol=2e-4)
  ids = np.asarray(out.ids)
  covered = best > 1e-3
  assert np.all(ids[covered] >= 0) and np.all(ids[best == 0] == -1)
  stamps = reference.stamps(config, params, state.particles)
  for y, x in zip(*np.nonzero((ids != ref_ids) & covered)):
    assert stamps[ids[y, x]].get((x, y), 0.0) == pytest.approx(best[y, x], rel=rel, abs=2e-4)
  # The scene has strongly stretched drops.
  s = np.asarray(footprint.stretch_factor(config, params, state.particles.vel))
  assert np.sum((s ** 2 > 2.0) & np.asarray(state.particles.alive)) >= 3


@pytest.mark.parametrize("big_windows, spilled", [(1, 4), (8, 0)])
def test_stretched_drops_get_the_room_they_need(params, big_windows, spilled):
  """A stretched drop asks for a window of its stretched extent: two heavy fast
  drops (contact radius 5, aspect ~2.2 along x, a trail of 2 cells: 9.6 cells from
  their windows' centres, more than a round one's 8) and three medium ones (radius
  3.8, stretched to 5.7 along y, more than the 5 of a small window) all need big
  windows. With one big window the other four spill and are stamped exactly in big
  windows, which hold the most stretched drop; the stamps match the reference."""
  config = dropsim.SimConfig(height=40, width=48, capacity=8, big_windows=big_windows,
                             small_window=12, stretch=True)
  th = float(params.contact_angle)
  k = math.pi / 3 * (2 + math.cos(th)) * (1 - math.cos(th)) ** 2 / math.sin(th) ** 3
  medium = k * 3.8e-3 ** 3 * 1000.0  # kg: a contact radius of 3.8 cells
  pos = [[10.0, 9.0], [34.0, 10.0], [8.0, 28.0], [24.0, 27.0], [40.0, 28.0], [20.0, 36.0]]
  mass = [1e-4, 1e-4, medium, medium, medium, 1e-6]
  state = dropsim.add_drops(config, dry_state(config, params), pos, mass)
  p = state.particles
  fast = 0.85 / config.cell_size  # cells/s
  vel = jnp.zeros_like(p.vel).at[:2].set(jnp.array([fast, 0.0])).at[2:5].set(
      jnp.array([0.0, fast]))
  prev = p.pos.at[:2].add(jnp.array([-fast * float(params.dt), 0.0]))
  state = state.replace(particles=p.replace(vel=vel, prev_pos=prev))
  assert math.sqrt(hand_aspect(0.85)) * 3.8 > 5.0 > 3.8
  out = stamp_jit(config, params, state)
  assert int(out.windows.num_spill) == spilled
  ref_h, ref_ids, best = reference.height_and_ids(config, params, state)
  rel = stamp_rounding(config) * 2
  np.testing.assert_allclose(np.asarray(out.height), ref_h, rtol=rel, atol=2e-4)
  ids = np.asarray(out.ids)
  for i in range(6):  # every drop owns its cells, the far ends of its stretch too
    assert np.all(ids[(ref_ids == i) & (best > 1e-3)] == i)


@pytest.mark.parametrize("delta", [(3.0, 2.6), (-2.9, 2.9), (2.99, -0.2)])
def test_a_stretched_trail_still_has_no_gaps(delta, params):
  """A stretch narrows the cap across the motion; the trail head is widened so that
  every cell the segment passes through still gets water (§5.4). (STRETCH: the
  pane of the tests above, whose stamping program is compiled already; its
  max_radius of 12 cells does not bound a drop of 1e-8 kg.)"""
  config = dropsim.SimConfig(**STRETCH)
  start = np.array([20.3, 15.6])
  end = start + np.array(delta)
  state = dropsim.add_drops(config, dry_state(config, params), [end], [1e-8])
  p = state.particles
  vel = jnp.asarray(delta, jnp.float32) / params.dt  # ~0.8 m/s: aspect ~2.2
  state = state.replace(particles=p.replace(
      prev_pos=p.prev_pos.at[0].set(jnp.asarray(start, jnp.float32)), vel=p.vel.at[0].set(vel)))
  assert float(footprint.stretch_factor(config, params, vel[None])[0]) ** 2 > 2.0
  h = np.asarray(stamp_jit(config, params, state).height)
  t = np.linspace(0, 1, 2001)[:, None]
  cells = {tuple(c) for c in np.round(start + t * (end - start)).astype(int)}
  for x, y in cells:
    assert h[y, x] > 0, f"gap at cell {(x, y)}"


def test_merging_sees_the_stretched_footprint(params):
  """Merging reads the ID map of the same stamps: a fast drop whose round cap stops
  short of a resting drop ahead, but whose stretched cap reaches it, merges with it
  with the stretch on and not with it off."""
  def merged(stretch):
    config = dropsim.SimConfig(height=48, width=32, capacity=8, stretch=stretch,
                               max_radius=10.0)
    a = float(footprint.drop_radius(config, params, jnp.float32(3e-4)))
    b = float(footprint.drop_radius(config, params, jnp.float32(1e-5)))
    s = math.sqrt(hand_aspect(0.6))
    gap = a + b + 2.5  # round: 2.5 cells of glass between them; stretched: overlap
    assert a * s + b > gap + 1
    state = dropsim.add_drops(config, dry_state(config, params),
                              [[15.0, 12.0], [15.0, 12.0 + gap]], [3e-4, 1e-5])
    p = state.particles
    state = state.replace(particles=p.replace(
        vel=p.vel.at[0].set(jnp.array([0.0, 0.6 / config.cell_size], jnp.float32)),
        n_hemispheres=p.n_hemispheres.at[1].set(1)))
    state = merge_jit(config, params, stamp_jit(config, params, state))
    return int(state.stats.merges)

  assert merged(False) == 0
  assert merged(True) == 1


def test_gradients_through_the_stretch_are_finite(params):
  """d/d stretch_speed of the stamped second moment along the motion is finite and
  negative (a larger stretch_speed stretches less), and matches a central
  difference. (Stamping is where the parameter enters; the later stages' gradients
  are tested in test_gradients.py.)"""
  config = dropsim.SimConfig(**STRETCH)
  ys, xs = np.mgrid[0:config.height, 0:config.width]
  along = jnp.asarray((ys - config.height // 2) ** 2, jnp.float32)

  def moment(stretch_speed):
    p = params.replace(stretch_speed=stretch_speed)
    return jnp.sum(compute_height_map(config, p, one_drop(config, p, 0.3, 0.0)).height * along)

  moment = jax.jit(moment)
  g = float(jax.grad(moment)(jnp.float32(0.3)))
  assert math.isfinite(g) and g < 0
  # A small step: wider ones average over cells entering the footprint's rim.
  fd = (float(moment(jnp.float32(0.303))) - float(moment(jnp.float32(0.297)))) / 0.006
  assert g == pytest.approx(fd, rel=0.02)



def test_a_stretched_drop_does_not_steer_by_its_own_water(params):
  """§4.1 looks for water in three regions just beyond the drop's rim; a stretched
  drop's rim lies a s ahead, and the regions move out with it. On dry glass of even
  affinity a fast drop then picks among them at random (the paper's tie-break), as
  an unstretched one does; had it counted its own stretched cap ahead, it would run
  dead straight."""
  config = dropsim.SimConfig(height=128, width=48, capacity=8, stretch=True)
  p = params.replace(spawn_rate=jnp.float32(0.0), residual_min=jnp.float32(0.0),
                     residual_max=jnp.float32(0.0), tau_max=jnp.float32(100.0))
  state = dropsim.add_drops(config, dry_state(config, p), [[24.0, 6.0]], [2.4e-4],
                            [[0.0, 0.45 / config.cell_size]])
  state = state.replace(affinity=jnp.full_like(state.affinity, 0.5))
  _, vel = dropsim.rollout(config, p, state, 30, lambda s: s.particles.vel[0])
  vel = np.asarray(vel)
  assert np.all(vel[:, 1] > 0.3 / config.cell_size)  # fast all along: stretched
  sideways = np.mean(np.abs(vel[:, 0]) > 1e-3 * np.abs(vel[:, 1]))
  assert sideways > 0.35  # about 2/3 of the picks are a side region
