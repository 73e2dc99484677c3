"""Beyond §7.1: gravity at any in-plane angle, inclined panes, wind (issue 12)."""

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dropsim
from dropsim import drive
from dropsim.stages import forces, shapes

# 20 cm of travel on a 40 cm pane of 2 mm cells.
TRAVEL = dropsim.SimConfig(height=200, width=200, capacity=16, cell_size=2e-3)


def release(params, start, mass=2e-4, steps=160, config=TRAVEL, seed=0):
  """Positions (steps, 2) of one drop released at rest at ``start`` on dry glass."""
  state = dropsim.init(config, params, jax.random.key(seed))
  state = dropsim.add_drops(config, state, np.asarray([start], np.float32), np.asarray([mass]))
  _, (pos, alive) = dropsim.rollout(config, params, state, steps,
                                    observe=lambda s: (s.particles.pos[0], s.particles.alive[0]))
  return np.asarray(pos, np.float64) - np.asarray(start), np.asarray(alive)


def test_defaults_and_explicit_zeros_give_the_same_run_bit_for_bit():
  """The paper's case: gravity_angle 0 and inclination 0 (and no wind, wiper or
  schedule) change nothing, every leaf of the state after a rain rollout."""
  config = dropsim.SimConfig(height=48, width=40, capacity=64)
  default = dropsim.Params(spawn_rate=600.0)
  zeros = dropsim.Params(spawn_rate=600.0, gravity_angle=0.0, inclination=0.0, wind_x=0.0,
                         wind_y=0.0, gust_strength=0.0, rain_schedule=None)
  runs = []
  for p in (default, zeros):
    s = dropsim.init(config, p, jax.random.key(7))
    runs.append(dropsim.rollout(config, p, s, 150)[0])
  assert int(runs[0].stats.merges) > 0 and int(dropsim.live_count(runs[0])) > 0
  chex.assert_trees_all_equal(runs[0], runs[1])
  # ...and turning gravity by a hair does change it (the test can fail).
  tilted = default.replace(gravity_angle=jnp.float32(0.3))
  s = dropsim.rollout(config, tilted, dropsim.init(config, tilted, jax.random.key(7)), 150)[0]
  assert not np.array_equal(np.asarray(s.height), np.asarray(runs[0].height))


@pytest.mark.parametrize("degrees", [30.0, -45.0])
def test_a_heavy_drop_runs_along_the_gravity_angle(degrees):
  """Issue 12's target: 20 cm in a mean direction within 8 degrees of the angle
  (the paper's independent affinity map; residuals off)."""
  a = math.radians(degrees)
  params = dropsim.Params(spawn_rate=0.0, beta=0.0, gravity_angle=a, affinity_correlation=0.0)
  start = (100 - 45 * math.sin(a), 100 - 45 * math.cos(a))
  # The first 160 steps of a 200-step release: the inclined pane's rollout program
  # (below), one compile fewer.
  d, alive = (x[:160] for x in release(params, start, steps=200))
  dist_cm = np.hypot(d[:, 0], d[:, 1]) * 0.2
  assert dist_cm.max() >= 20.0 and alive[np.argmax(dist_cm >= 20.0)]
  i = np.argmax(dist_cm >= 20.0)
  heading = math.degrees(math.atan2(d[i, 0], d[i, 1]))  # from +y towards +x
  assert abs(heading - degrees) < 8.0, heading


def test_an_inclined_pane_slows_a_drop():
  """inclination 60 degrees: in-plane gravity halves, the pinning stays, so a drop
  covers less than 0.8 x the distance in 1 s that it covers on a vertical pane."""
  start = (100.0, 10.0)
  base = dropsim.Params(spawn_rate=0.0, beta=0.0, affinity_correlation=0.0)
  vertical, _ = release(base, start, steps=200)
  inclined, _ = release(base.replace(inclination=jnp.float32(math.radians(60))), start,
                        steps=200)
  # The vertical drop leaves the pane after ~38 cm: its farthest position on the
  # pane is a lower bound of its distance in 1 s.
  far_v = np.hypot(vertical[:, 0], vertical[:, 1]).max()
  far_i = np.hypot(*inclined[-1])
  assert far_i > 0 and far_i < 0.8 * far_v, (far_i, far_v)


def test_pinning_follows_furmidge_on_an_inclined_pane():
  """A drop slides when m cos(inclination) > m_static: at 60 degrees a drop of
  1.5 m_static rests (1.5 x 0.5 < 1), one of 2.5 m_static slides; on a vertical pane
  both slide. Terminal speed g (cos i - m_static / m) T, by hand."""
  p = dropsim.Params()
  config = dropsim.SimConfig()
  masses = jnp.asarray([1.5, 2.5], jnp.float32) * p.m_static
  v = np.asarray(forces.terminal_speed(config, p, masses))
  assert (v > 0).all()
  tilted = p.replace(inclination=jnp.float32(math.radians(60)))
  vt = np.asarray(forces.terminal_speed(config, tilted, masses))
  assert vt[0] <= 0 < vt[1]
  m = float(masses[1])
  T = float(forces.relaxation_time(config, p, masses[1:])[0])
  assert vt[1] == pytest.approx(9.81 * (0.5 - float(p.m_static) / m) * T, rel=1e-4)


def test_resting_shapes_turn_with_gravity():
  """§5.3's steps go sideways and upwards relative to gravity: with gravity along
  +x (angle 90 degrees) "up" is -x, so every offset has x <= 0 and the steps keep
  their lengths 1 and sqrt(2)."""
  config = dropsim.SimConfig(height=32, width=32, capacity=32)
  params = dropsim.Params(spawn_rate=0.0, gravity_angle=jnp.float32(math.pi / 2))
  state = dropsim.init(config, params, jax.random.key(1))
  pos = np.stack([np.linspace(4, 28, 32), np.full(32, 16.0)], axis=1)
  state = dropsim.add_drops(config, state, pos, np.full(32, 1e-5))
  off = np.asarray(shapes.assign_drop_shapes(config, params, state).particles.offsets)
  assert (off[..., 0] <= 1e-6).all()
  steps = np.linalg.norm(np.diff(off, axis=1), axis=-1)
  n = np.asarray(shapes.assign_drop_shapes(config, params, state).particles.n_hemispheres)
  used = np.arange(off.shape[1] - 1)[None] < (n - 1)[:, None]
  assert used.any()
  np.testing.assert_allclose(np.where(used, np.minimum(abs(steps - 1), abs(steps - 2**0.5)),
                                      0), 0, atol=1e-6)
  # The paper's case: the table itself.
  plain = dropsim.Params(spawn_rate=0.0)
  off0 = np.asarray(shapes.assign_drop_shapes(config, plain, state).particles.offsets)
  assert (off0[..., 1] <= 0).all()


def test_gradients_through_gravity_angle_and_inclination_are_finite():
  config = dropsim.SimConfig(height=32, width=32, capacity=8)

  def loss(angle, incl):
    p = dropsim.Params(spawn_rate=0.0, beta=0.0, gravity_angle=angle, inclination=incl)
    s = dropsim.init(config, p, jax.random.key(0))
    s = dropsim.add_drops(config, s, jnp.asarray([[16.0, 4.0]]), jnp.asarray([2e-4]))
    s, _ = dropsim.rollout(config, p, s, 20)
    return s.particles.pos[0, 0] + s.particles.pos[0, 1]

  g = jax.grad(loss, argnums=(0, 1))(jnp.float32(0.3), jnp.float32(0.4))
  chex.assert_tree_all_finite(g)
  assert float(g[0]) != 0.0 and float(g[1]) != 0.0


def test_speed_and_heading_match_central_differences():
  """Smooth pieces: the terminal speed in the inclination, the drive direction in
  the angle, against central differences in float64-free arithmetic (h = 1e-2)."""
  config = dropsim.SimConfig()
  mass = jnp.asarray([2e-4], jnp.float32)

  def speed(incl):
    return forces.terminal_speed(config, dropsim.Params().replace(inclination=incl), mass)[0]

  x, h = 0.5, 1e-2
  fd = (float(speed(jnp.float32(x + h))) - float(speed(jnp.float32(x - h)))) / (2 * h)
  assert float(jax.grad(speed)(jnp.float32(x))) == pytest.approx(fd, rel=1e-3)

  def heading_x(angle):
    return drive.gravity_direction(dropsim.Params().replace(gravity_angle=angle))[0]

  fd = (float(heading_x(jnp.float32(x + h))) - float(heading_x(jnp.float32(x - h)))) / (2 * h)
  assert float(jax.grad(heading_x)(jnp.float32(x))) == pytest.approx(fd, rel=1e-3)
  assert fd == pytest.approx(math.cos(x), rel=1e-3)  # d sin / d angle, by hand


# --- wind --------------------------------------------------------------------------

WINDY = dropsim.SimConfig(height=100, width=100, capacity=8, cell_size=2e-3, wind=True)


def test_frontal_area_of_a_hemisphere_is_a_half_disc():
  p = dropsim.Params(contact_angle=math.pi / 2)
  m = 3e-5
  r = (3 * m / (2 * math.pi * 1000.0)) ** (1 / 3)  # §5.1's hemisphere radius
  area = float(drive.frontal_area(p, jnp.asarray([m], jnp.float32))[0])
  assert area == pytest.approx(math.pi * r * r / 2, rel=1e-4)


@pytest.mark.parametrize("wind, expect", [((15.0, 0.0), "right"), ((0.0, -30.0), "up")])
def test_strong_wind_moves_a_drop_that_gravity_leaves_resting(wind, expect):
  """30 mg < m_static rests in still air; a 15 m/s side wind drives it sideways
  (drive ~3.5 g across, 1 g down: heading ~75 degrees), a 30 m/s updraft upwards."""
  params = dropsim.Params(spawn_rate=0.0, beta=0.0, affinity_correlation=0.0)
  still, _ = release(params, (50.0, 50.0), mass=3e-5, steps=100, config=WINDY)
  assert np.abs(still).max() == 0.0
  blown, _ = release(params.replace(wind_x=jnp.float32(wind[0]), wind_y=jnp.float32(wind[1])),
                     (50.0, 50.0), mass=3e-5, steps=100, config=WINDY)
  last = blown[np.argmax(np.hypot(blown[:, 0], blown[:, 1]) > 20) - 1]
  if expect == "right":
    assert last[0] > 10 and last[0] > 2 * abs(last[1]), last
  else:
    assert last[1] < -10 and abs(last[0]) < abs(last[1]), last


def test_wind_is_ignored_without_simconfig_wind_and_differentiable_with_it():
  params = dropsim.Params(spawn_rate=0.0, beta=0.0, wind_x=15.0)
  off = dataclasses_replace(WINDY, wind=False)
  with pytest.raises(ValueError, match=r"Params.wind_x = 15.0 has no effect with "
                                       r"SimConfig.wind = False"):
    release(params, (50.0, 50.0), mass=3e-5, steps=40, config=off)
  # Under jit nothing can be raised: the step has no wind then.
  s = dropsim.init(off, params, jax.random.key(0))
  s = dropsim.add_drops(off, s, jnp.asarray([[50.0, 50.0]]), jnp.asarray([3e-5]))
  s = jax.jit(lambda p, s: dropsim.step(off, p, s))(params, s)
  assert float(jnp.abs(s.particles.vel).max()) == 0.0

  def x_after(wind_x):
    p = params.replace(wind_x=wind_x)
    s = dropsim.init(WINDY, p, jax.random.key(0))
    s = dropsim.add_drops(WINDY, s, jnp.asarray([[50.0, 50.0]]), jnp.asarray([3e-5]))
    return dropsim.rollout(WINDY, p, s, 30)[0].particles.pos[0, 0]

  g = jax.grad(x_after)(jnp.float32(15.0))
  assert np.isfinite(float(g)) and float(g) > 0


def test_gusts_have_the_set_strength_and_follow_the_key():
  p = dropsim.Params(gust_strength=2.0, gust_time=0.5)
  key = jax.random.key_data(jax.random.key(3))
  steps = jnp.arange(0, 200_000, 7)
  u = np.asarray(jax.vmap(lambda n: drive.gust(p, key, n))(steps))
  assert np.mean(u**2) == pytest.approx(4.0, rel=0.25)  # sigma^2 per component
  assert abs(np.mean(u)) < 0.5
  again = np.asarray(jax.vmap(lambda n: drive.gust(p, key, n))(steps))
  np.testing.assert_array_equal(again, u)
  other = np.asarray(jax.vmap(lambda n: drive.gust(p, key + 1, n))(steps[:50]))
  assert not np.array_equal(other, u[:50])
  assert np.all(np.asarray(drive.gust(p.replace(gust_strength=jnp.float32(0.0)), key,
                                      jnp.int32(5))) == 0.0)


def dataclasses_replace(obj, **kw):
  import dataclasses
  return dataclasses.replace(obj, **kw)


# --- rain schedule -----------------------------------------------------------------

def test_a_rain_schedule_starts_peaks_and_stops():
  """Rate 0 -> 2000 -> 0 drops/s over 0.5 s, 1 s: drops arrive only in the middle;
  the count there matches the schedule's integral (binomial, 4 sigma)."""
  config = dropsim.SimConfig(height=64, width=64, capacity=512, max_new_drops=32)
  sched = dropsim.RainSchedule.of([0.2, 0.5, 0.8], [0.0, 2000.0, 0.0], 3e-5, 1e-5)
  p = dropsim.Params(rain_schedule=sched)
  s = dropsim.init(config, p, jax.random.key(0))
  _, added = dropsim.rollout(config, p, s, 200, observe=lambda st: st.next_id)
  per_step = np.diff(np.concatenate([[0], np.asarray(added)]))
  t = (np.arange(200)) * 0.005
  assert per_step[t < 0.2].sum() == 0 and per_step[t > 0.8].sum() == 0
  expected = 0.5 * 2000 * 0.6  # the triangle's area
  assert abs(per_step.sum() - expected) < 4 * math.sqrt(expected)


def test_schedule_masses_follow_their_knots_and_are_differentiable():
  config = dropsim.SimConfig(height=32, width=32, capacity=256, max_new_drops=16)

  def mean_mass(level):
    sched = dropsim.RainSchedule(times=jnp.asarray([0.0, 1.0]),
                                 spawn_rate=jnp.asarray([3000.0, 3000.0]),
                                 rain_mass_mean=jnp.stack([level, level]),
                                 rain_mass_std=jnp.asarray([0.0, 0.0]))
    p = dropsim.Params(rain_schedule=sched)
    s = dropsim.init(config, p, jax.random.key(0))
    s = dropsim.stages.rain(config, p, s)
    return jnp.sum(s.particles.mass) / jnp.maximum(jnp.sum(s.particles.alive, dtype=jnp.float32), 1.0)

  assert float(mean_mass(jnp.float32(5e-6))) == pytest.approx(5e-6, rel=1e-5)
  assert float(jax.grad(mean_mass)(jnp.float32(5e-6))) == pytest.approx(1.0, rel=1e-4)


def test_bad_schedules_are_refused_naming_the_field():
  with pytest.raises(ValueError, match=r"RainSchedule.times\[2\]: 1.0 does not follow 2.0"):
    dropsim.RainSchedule.of([0, 2, 1], [1, 1, 1], 3e-5, 1e-5)
  with pytest.raises(ValueError, match=r"RainSchedule.spawn_rate: 2 values for 3 times"):
    dropsim.RainSchedule.of([0, 1, 2], [1, 1], 3e-5, 1e-5)
  with pytest.raises(ValueError, match=r"Params.rain_schedule: expected None or a RainSch"):
    dropsim.Params(rain_schedule=[0, 1])
