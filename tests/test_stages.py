"""Stages 1-5, 7 and 9 alone, against hand-worked cases or NumPy references."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dropsim
from dropsim.stages import (apply_external_force, assign_drop_shapes, choose_direction,
                            leave_residual_droplets, rain, remove_departed,
                            smooth_and_erode)
from dropsim.stages.direction import _sum_regions, region_cells
from dropsim.stages.forces import relaxation_time, terminal_speed
from dropsim.stages.residual import residual_probability
from dropsim.stages.smoothing import boundary_cells, drain, smoothing_weight

import reference
from conftest import dry_state, with_drops_anywhere

CONFIG = dropsim.SimConfig(height=48, width=40, capacity=64)
jit = lambda f: jax.jit(f, static_argnums=0)
force, direction, residual, shapes = map(jit, (apply_external_force, choose_direction,
                                               leave_residual_droplets, assign_drop_shapes))
smoothing, leave, rain_j = map(jit, (smooth_and_erode, remove_departed, rain))


def with_drops(pos, mass, vel=None, config=CONFIG, params=None, seed=0):
  params = params or dropsim.Params()
  return dropsim.add_drops(config, dry_state(config, params, seed), pos, mass, vel)


# --- §4 rain -------------------------------------------------------------------

def test_rain_rate_mass_distribution_and_ledger():
  params = dropsim.Params(spawn_rate=800.0)  # 4 per step on average
  config = dropsim.SimConfig(height=64, width=64, capacity=4096, max_new_drops=16)
  state = dry_state(config, params)
  run = jax.jit(lambda s: jax.lax.fori_loop(0, 200, lambda i, s: rain(config, params, s).replace(step=s.step + 1), s))
  state = run(state)
  p = state.particles
  n = int(jnp.sum(p.alive))
  assert abs(n - 800) < 4 * math.sqrt(800)  # Binomial(16 * 200, 1/4): mean 800
  m = np.asarray(p.mass)[np.asarray(p.alive)]
  assert m.min() >= 1e-6 and m.max() <= 2.4e-4
  # §4: about 80% of new drops are lighter than m_static.
  assert 0.75 < np.mean(m < float(params.m_static)) < 0.85
  pos = np.asarray(p.pos)[np.asarray(p.alive)]
  assert pos.min() >= -0.5 and pos[:, 0].max() < 63.5 and pos[:, 1].max() < 63.5
  assert float(state.ledger.added) == pytest.approx(m.sum(), rel=1e-5)


def test_rain_refused_when_full():
  params = dropsim.Params(spawn_rate=1e5)
  config = dropsim.SimConfig(height=32, width=32, capacity=4, max_new_drops=8)
  state = rain_j(config, params, dry_state(config, params))
  assert int(jnp.sum(state.particles.alive)) == 4
  stored = float(dropsim.total_mass(state))
  assert float(state.ledger.refused) > 0
  assert float(state.ledger.added) == pytest.approx(stored + float(state.ledger.refused), rel=1e-6)


# --- §4.1 external force ---------------------------------------------------------

def contact_radius_m(params, mass):
  """a of a spherical cap of volume m / rho and contact angle theta, by hand:
  V = pi/3 R^3 (2 + cos)(1 - cos)^2, a = R sin."""
  th = float(params.contact_angle)
  R = (mass / float(params.rho) / (math.pi / 3 * (2 + math.cos(th)) * (1 - math.cos(th)) ** 2)) ** (1 / 3)
  return R * math.sin(th)


def drag_solution(params, mass, v0, t):
  """Speed (m/s) at time t of ds/dt = g (1 - m_s / m) - s / T, T = m / (c eta a),
  from s(0) = v0: s_T + (v0 - s_T) exp(-t / T)."""
  T = mass / (float(params.drag) * float(params.viscosity) * contact_radius_m(params, mass))
  s_T = float(params.gravity) * (1 - float(params.m_static) / mass) * T
  return s_T + (v0 - s_T) * math.exp(-t / T), s_T, T


def test_light_drop_rests_heavy_drop_accelerates(params):
  ms = float(params.m_static)
  state = with_drops([[10.0, 10.0], [20.0, 10.0]], [0.9 * ms, 2.0 * ms])
  v = np.asarray(force(CONFIG, params, state).particles.vel)
  assert np.all(v[0] == 0.0)
  # From rest, one step of the exact drag solution, straight down the pane.
  want, _, _ = drag_solution(params, 2.0 * ms, 0.0, float(params.dt))
  assert v[1, 0] == 0.0
  assert v[1, 1] * CONFIG.cell_size == pytest.approx(want, rel=1e-5)
  # Without drag it is the paper's v = a~ dt with a~ = g (1 - m_static / m).
  free = force(CONFIG, params.replace(drag=jnp.float32(0.0)), state).particles.vel
  assert float(free[1, 1]) * CONFIG.cell_size == pytest.approx(
      float(params.gravity) * 0.5 * float(params.dt), rel=1e-6)


@pytest.mark.parametrize("mass", [8e-5, 1.2e-4, 2.4e-4])
def test_speed_follows_the_drag_law_in_physical_time(params, mass):
  """Exact integration: after 0.2 s the speed is the closed-form solution, for dt = 5
  and 2.5 ms alike, and it is not set by the max_step guard."""
  config = dropsim.SimConfig(height=48, width=40, capacity=8, max_step=64)
  want, s_T, T = drag_solution(params, mass, 0.0, 0.2)
  assert 0 < want < s_T  # approaching the terminal speed
  got = []
  for dt in (0.005, 0.0025):
    pr = params.replace(dt=jnp.float32(dt))
    state = with_drops([[10.0, 10.0]], [mass], config=config, params=pr)
    for _ in range(int(round(0.2 / dt))):
      state = force(config, pr, state)
    got.append(float(state.particles.vel[0, 1]) * config.cell_size)
    assert int(state.stats.speed_limited) == 0
  assert got[0] == pytest.approx(want, rel=1e-4)
  assert got[1] == pytest.approx(want, rel=1e-4)


def test_heavier_drops_run_faster(params):
  speeds = [drag_solution(params, m, 0.0, 10.0)[1] for m in (8e-5, 2.4e-4)]
  config = dropsim.SimConfig(height=48, width=40, capacity=8, max_step=64)
  got = []
  for m in (8e-5, 2.4e-4):
    state = with_drops([[10.0, 10.0]], [m], config=config, params=params)
    for _ in range(400):  # 2 s: many relaxation times
      state = force(config, params, state)
    got.append(float(state.particles.vel[0, 1]) * config.cell_size)
  np.testing.assert_allclose(got, speeds, rtol=1e-4)
  assert got[1] > 1.5 * got[0]


def test_friction_brakes_light_moving_drop_to_rest(params):
  """A light moving drop slows down at the drag law's rate, step by step, and stops
  at the time the solution reaches 0: it brakes, it does not stop at once."""
  ms, dt = float(params.m_static), float(params.dt)
  m, v0 = 0.9 * ms, 0.3  # m/s
  state = with_drops([[10.0, 10.0]], [m], vel=[[0.0, v0 / CONFIG.cell_size]])
  _, s_T, T = drag_solution(params, m, v0, 0.0)
  t_stop = T * math.log(1 - v0 / s_T)  # s_T < 0: s(t) = 0 there
  n_stop = t_stop / dt
  assert n_stop > 3
  speeds = []
  for k in range(1, int(n_stop) + 3):
    state = force(CONFIG, params, state)
    speeds.append(float(state.particles.vel[0, 1]) * CONFIG.cell_size)
    if k < n_stop:
      assert speeds[-1] == pytest.approx(drag_solution(params, m, v0, k * dt)[0], rel=1e-4)
      assert 0 < speeds[-1] < v0
  assert np.all(np.asarray(state.particles.vel)[0] == 0.0)  # stopped, not pushed uphill


def test_relaxation_time_and_terminal_speed_by_hand(params):
  """T = m / (c eta a) and the terminal speed g (1 - m_static / m) T (forces
  docstring), for a light and two heavy drops, with the default drag, a weak one
  (T of tens of seconds) and none (T = inf)."""
  masses = np.array([0.5 * float(params.m_static), 8e-5, 2.4e-4], np.float32)
  for drag in (600.0, 1.0):
    pr = params.replace(drag=jnp.float32(drag))
    T = [m / (drag * float(params.viscosity) * contact_radius_m(params, m)) for m in masses]
    want = [float(params.gravity) * (1 - float(params.m_static) / m) * t
            for m, t in zip(masses, T)]
    np.testing.assert_allclose(np.asarray(relaxation_time(CONFIG, pr, jnp.asarray(masses))),
                               T, rtol=1e-5)
    got = np.asarray(terminal_speed(CONFIG, pr, jnp.asarray(masses)))
    np.testing.assert_allclose(got, want, rtol=1e-5)
    assert got[0] < 0 < got[1] < got[2]  # a light drop rests (<= 0)
  assert min(T) > 1.0  # the weak drag: relaxation slower than a second
  off = params.replace(drag=jnp.float32(0.0))
  assert np.all(np.isinf(np.asarray(relaxation_time(CONFIG, off, jnp.asarray(masses)))))


def test_weak_drag_step_matches_the_exact_solution(params):
  """dt / T of 5e-5 (the series branch of (1 - e^-x) / x): one step from rest is
  g (1 - m_static / m) T (1 - e^-dt/T), computed in float64."""
  m = 2.0 * float(params.m_static)
  a = contact_radius_m(params, m)
  T = 100.0  # s: dt / T = 5e-5
  drag = m / (T * float(params.viscosity) * a)
  pr = params.replace(drag=jnp.float32(drag))
  state = with_drops([[10.0, 10.0]], [m], params=pr)
  v = float(force(CONFIG, pr, state).particles.vel[0, 1]) * CONFIG.cell_size
  dt = float(params.dt)
  want = float(params.gravity) * (1 - float(params.m_static) / m) * T * -math.expm1(-dt / T)
  assert v == pytest.approx(want, rel=2e-6)


def test_speed_guard_caps_at_max_step_and_is_counted(params):
  state = with_drops([[10.0, 10.0], [20.0, 10.0]], [1e-3, 1e-3], vel=[[0.0, 1e5], [0.0, 10.0]])
  out = force(CONFIG, params, state)
  v = np.asarray(out.particles.vel)
  vmax = CONFIG.max_step / float(params.dt)
  assert v[0, 1] == pytest.approx(vmax, rel=1e-6)  # never more than max_step per step
  assert 10.0 < v[1, 1] < vmax
  assert int(out.stats.speed_limited) == 1
  assert int(force(CONFIG, params, out).stats.speed_limited) == 2


# --- §4.1 direction of movement ----------------------------------------------------

def moving_drop(params, x=20.0, y=10.0, mass=1e-4, speed=100.0, seed=0):
  return with_drops([[x, y]], [mass], vel=[[0.0, speed]], params=params, seed=seed)


# §4.1, Fig. 5: three 3x3 regions side by side in front of the drop, ahead-left,
# ahead and ahead-right: their centres 3 cells apart. How far ahead is dropsim's
# choice (direction docstring): d = ceil(r) + 2 cells, r the drop's contact radius.
SIDEWAYS = (-3, 0, 3)


def region_centre(params, state, k):
  """(x, y) of region k's centre cell, from the stated geometry."""
  p = state.particles
  r = reference.drop_radius(CONFIG, params, float(p.mass[0]))
  cx, cy = np.round(np.asarray(p.pos)[0]).astype(int)
  return cx + SIDEWAYS[k], cy + math.ceil(r) + 2


@pytest.mark.parametrize("k", [0, 1, 2])
def test_moves_towards_region_with_most_water(params, k):
  state = moving_drop(params)
  x, y = region_centre(params, state, k)
  state = state.replace(height=state.height.at[y, x].set(0.5))
  out = direction(CONFIG, params, state)
  v = np.asarray(out.particles.vel)[0]
  offset = np.array([SIDEWAYS[k], y - 10.0])
  assert np.allclose(v / np.linalg.norm(v), offset / np.linalg.norm(offset), atol=1e-6)
  assert np.linalg.norm(v) == pytest.approx(100.0, rel=1e-6)  # speed kept, s w
  p0 = np.asarray(state.particles.pos)[0]
  np.testing.assert_allclose(np.asarray(out.particles.pos)[0], p0 + v * float(params.dt), rtol=1e-6)
  np.testing.assert_allclose(np.asarray(out.particles.prev_pos)[0], p0)


@pytest.mark.parametrize("k", [0, 1, 2])
def test_dry_glass_moves_towards_highest_affinity(params, k):
  state = moving_drop(params)
  x, y = region_centre(params, state, k)
  affinity = jnp.zeros_like(state.affinity).at[y - 1:y + 2, x - 1:x + 2].set(1.0)
  out = direction(CONFIG, params, state.replace(affinity=affinity))
  v = np.asarray(out.particles.vel)[0]
  assert np.sign(v[0]) == np.sign(SIDEWAYS[k]) and v[1] > 0


def unit_towards(dx, dy):
  return np.array([dx, dy], np.float64) / math.hypot(dx, dy)


@pytest.mark.parametrize("mass", [3e-5, 1e-4])  # r = 3.5 cells; 5.2 mm, drawn at 5
def test_each_cell_of_a_region_counts_and_no_other(params, mass):
  """Water in any one of a region's 9 cells sends the drop to that region's centre;
  water in a cell next to the regions is not seen (the drop follows the affinity).
  The cells and centres come from the stated geometry, not from the module."""
  state = moving_drop(params, x=20.3, y=9.8, mass=mass)  # in cell (20, 10)
  d = math.ceil(reference.drop_radius(CONFIG, params, mass)) + 2
  run = jax.jit(lambda st, y, x, affinity: choose_direction(
      CONFIG, params, st.replace(height=st.height.at[y, x].set(0.5), affinity=affinity)))
  favours = []  # affinity 1 over one region's cells, 0 elsewhere
  for dx in SIDEWAYS:
    a = np.zeros((CONFIG.height, CONFIG.width), np.float32)
    a[10 + d - 1:10 + d + 2, 20 + dx - 1:20 + dx + 2] = 1.0
    favours.append(jnp.asarray(a))
  for dy in (d - 2, d - 1, d, d + 1, d + 2):
    for dx in range(-5, 6):
      inside = abs(dy - d) <= 1 and abs(dx) <= 4
      k = (dx + 4) // 3 if inside else None
      favour = 0 if k != 0 else 2  # the affinity points elsewhere
      v = np.asarray(run(state, 10 + dy, 20 + dx, favours[favour]).particles.vel)[0]
      want = unit_towards(SIDEWAYS[k if inside else favour], d)
      np.testing.assert_allclose(v / np.linalg.norm(v), want, atol=1e-6,
                                 err_msg=f"water at ({dx}, {dy})")


MANY = dropsim.SimConfig(height=96, width=96, capacity=256)


def test_many_moving_drops_each_steer_by_their_own_regions(params):
  """More moving drops than one trip of the hard choice reads (direction's
  ``DIRECTION_CHUNK`` = 64), between resting drops and dead slots: each moving drop
  turns to the region the rule of §4.1 picks from its own 27 cells (NumPy sums of
  the stated geometry: most water, else highest affinity), keeping its speed, and
  the others stay put."""
  rng = np.random.default_rng(11)
  n_drops, mass = 200, 1e-4
  cells = rng.choice(MANY.height * MANY.width, n_drops, replace=False)
  pos = np.stack([cells % MANY.width, cells // MANY.width], -1).astype(np.float32)
  pos += rng.uniform(-0.3, 0.3, pos.shape).astype(np.float32)  # rounds to its cell
  kind = rng.choice(3, n_drops, p=[0.75, 0.15, 0.10])  # moving, resting, dead
  vel = np.where((kind == 0)[:, None], [[0.0, 100.0]], 0.0).astype(np.float32)
  state = dropsim.add_drops(MANY, dry_state(MANY, params), pos, [mass] * n_drops, vel)
  p = state.particles
  slot = {int(i): k for k, i in enumerate(np.asarray(p.id)) if np.asarray(p.alive)[k]}
  slots = np.array([slot[i] for i in range(n_drops)])  # serial i -> its slot
  dead = np.zeros(MANY.capacity, bool)
  dead[slots[kind == 2]] = True
  p = p.replace(alive=p.alive & ~jnp.asarray(dead), mass=jnp.where(dead, 0.0, p.mass))
  height = np.where(rng.uniform(size=(MANY.height, MANY.width)) < 0.02,
                    rng.uniform(0.1, 1.0, (MANY.height, MANY.width)), 0.0).astype(np.float32)
  affinity = rng.uniform(size=(MANY.height, MANY.width)).astype(np.float32)
  state = state.replace(particles=p, height=jnp.asarray(height), affinity=jnp.asarray(affinity))
  assert np.sum(kind == 0) > 2 * 64  # three trips

  out = direction(MANY, params, state)
  d = math.ceil(reference.drop_radius(MANY, params, mass)) + 2
  got_vel, got_pos = np.asarray(out.particles.vel), np.asarray(out.particles.pos)
  steered = set()
  for i in range(n_drops):
    k, cx, cy = slots[i], *np.round(pos[i]).astype(int)
    if kind[i] != 0:
      assert np.all(got_vel[k] == 0.0) and np.all(got_pos[k] == pos[i]), f"drop {i}"
      continue
    def region_sum(grid, dx):
      ys, xs = np.mgrid[cy + d - 1:cy + d + 2, cx + dx - 1:cx + dx + 2]
      inside = (xs >= 0) & (xs < MANY.width) & (ys >= 0) & (ys < MANY.height)
      return np.where(inside, grid[np.clip(ys, 0, MANY.height - 1),
                                   np.clip(xs, 0, MANY.width - 1)], 0.0).astype(np.float64).sum()
    water = [region_sum(height, dx) for dx in SIDEWAYS]
    liking = [region_sum(affinity, dx) for dx in SIDEWAYS]
    if max(water) > 0 or max(liking) > min(liking):
      picks = [int(np.argmax(water if max(water) > 0 else liking))]
      steered.add(picks[0])
    else:  # all three regions off the pane: a random one
      picks = [0, 1, 2]
    assert any(np.allclose(got_vel[k] / 100.0, unit_towards(SIDEWAYS[j], d), atol=1e-6)
               for j in picks), f"moving drop {i} (slot {k}): {got_vel[k]}, wanted {picks}"
  assert steered == {0, 1, 2}


def test_random_choice_is_uniform_over_the_three_regions(params):
  """No water, no difference in affinity: each region a third of the time (§4.1)."""
  n = 900
  config = dropsim.SimConfig(height=48, width=40, capacity=n)
  state = with_drops(np.tile([[20.0, 10.0]], (n, 1)), np.full(n, 1e-4),
                     vel=np.tile([[0.0, 100.0]], (n, 1)), config=config, params=params)
  state = state.replace(affinity=jnp.zeros_like(state.affinity))
  v = np.asarray(direction(config, params, state).particles.vel)
  counts = [np.sum(np.sign(v[:, 0]) == s) for s in (-1, 0, 1)]
  assert sum(counts) == n and np.all(v[:, 1] > 0)
  sigma = math.sqrt(n * (1 / 3) * (2 / 3))
  assert all(abs(c - n / 3) < 4 * sigma for c in counts), counts


RELAXED = dropsim.SimConfig(height=48, width=40, capacity=64, relaxed_direction=True)


@pytest.mark.parametrize("scene", ["water", "affinity", "nothing"])
def test_relaxed_direction_is_a_softmax_of_normalised_scores(params, scene):
  """Relaxed mode (direction docstring): weights softmax(score / max|score| / T) over
  the three regions, the water's sums if any region has water, else the affinity's;
  w the normalised weighted mean of the unit vectors to the centres, by hand."""
  temperature = 0.25
  pr = params.replace(direction_temperature=jnp.float32(temperature))
  state = with_drops([[20.0, 10.0]], [1e-4], vel=[[0.0, 100.0]], config=RELAXED, params=pr)
  d = math.ceil(reference.drop_radius(RELAXED, pr, 1e-4)) + 2
  h = np.zeros((48, 40), np.float32)
  a = np.zeros((48, 40), np.float32)
  if scene == "water":  # 2 in the ahead-left region, 1 in the ahead-right one
    h[10 + d, 20 - 3], h[10 + d + 1, 20 + 4] = 2.0, 1.0
    a[10 + d, 20] = 5.0  # ignored while there is water
    score = np.array([2.0, 0.0, 1.0]) / 2.0
  elif scene == "affinity":
    a[10 + d - 1:10 + d + 2, 20 - 1:20 + 2] = 0.25
    a[10 + d, 20 + 3] = 0.75
    score = np.array([0.0, 2.25, 0.75]) / 2.25
  else:  # nothing to choose by: an even split, straight down
    score = np.zeros(3)
  state = state.replace(height=jnp.asarray(h), affinity=jnp.asarray(a))
  weights = np.exp(score / temperature) / np.exp(score / temperature).sum()
  w = sum(wk * unit_towards(dx, d) for wk, dx in zip(weights, SIDEWAYS))
  w /= np.linalg.norm(w)
  v = np.asarray(jit(choose_direction)(RELAXED, pr, state).particles.vel)[0]
  np.testing.assert_allclose(v, 100.0 * w, rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("shape", [(30, 26), (12, 7)])
def test_region_sums_match_per_cell_sums_up_to_and_over_the_edges(shape):
  # direction._sum_regions reads row segments clamped into the pane; every cell
  # of a region must still count once, and cells beyond the pane as 0.
  rng = np.random.default_rng(5)
  h, w = shape
  grid = rng.uniform(0, 1, shape).astype(np.float32)
  pos = rng.uniform(-6, max(h, w) + 6, (200, 2)).astype(np.float32)
  radius = rng.uniform(0, 5, 200).astype(np.float32)
  xs, ys, _ = (np.asarray(a) for a in region_cells(jnp.asarray(pos), jnp.asarray(radius)))
  inside = (xs >= 0) & (xs < w) & (ys >= 0) & (ys < h)
  want = np.where(inside, grid[np.clip(ys, 0, h - 1), np.clip(xs, 0, w - 1)], 0).sum(-1)
  got = jax.jit(_sum_regions)(jnp.asarray(grid), jnp.asarray(xs), jnp.asarray(ys))
  np.testing.assert_allclose(np.asarray(got), want, rtol=1e-6, atol=1e-6)
  assert np.any(inside.any(-1) & ~inside.all(-1))  # some regions straddle an edge


def test_equal_affinity_gives_random_downward_direction(params):
  seen = set()
  for seed in range(12):
    state = moving_drop(params, seed=seed)
    state = state.replace(affinity=jnp.full_like(state.affinity, 0.5))
    v = np.asarray(direction(CONFIG, params, state).particles.vel)[0]
    assert v[1] > 0
    seen.add(int(np.sign(v[0])))
  assert seen == {-1, 0, 1}


def test_resting_drop_does_not_move(params):
  """A drop lighter than m_static stays put through whole steps, next to one that runs."""
  ms = float(params.m_static)
  state = with_drops([[12.0, 10.0], [30.0, 10.0]], [0.9 * ms, 3 * ms],
                     params=params.replace(spawn_rate=jnp.float32(0.0)))
  step = jax.jit(dropsim.step, static_argnums=0)
  pr = params.replace(spawn_rate=jnp.float32(0.0))
  for _ in range(20):
    state = step(CONFIG, pr, state)
  pos = np.asarray(state.particles.pos)
  assert tuple(pos[0]) == (12.0, 10.0)
  assert np.all(np.asarray(state.particles.vel)[0] == 0.0)
  assert pos[1, 1] > 12.0  # the heavy one ran


# --- §4.2 residual droplets -------------------------------------------------------

def test_equation_1(params):
  tau = jnp.array([0.0, 0.1, 0.4, 2.0])
  pr = np.asarray(residual_probability(params, tau))
  expected = np.minimum(1, 3 * 0.005 / 0.4 * np.minimum(1, np.asarray(tau) / 0.4))
  np.testing.assert_allclose(pr, expected, rtol=1e-6)


@pytest.mark.parametrize("k", [1.0, 3.0])  # the paper's mass fraction, dropsim's size ratio
def test_algorithm_1_emission(params, k):
  # beta large enough that pr = 1 at tau >= tau_max.
  params = params.replace(beta=jnp.float32(1e4), residual_exponent=jnp.float32(k))
  ms = float(params.m_static)
  masses = [10 * ms, 2 * ms]
  state = with_drops([[10.0, 20.0], [30.0, 20.0]], masses, vel=[[0.0, 50.0], [0.0, 50.0]],
                     params=params)
  p = state.particles
  state = state.replace(particles=p.replace(
      tau=p.tau.at[:2].set(0.5), prev_pos=p.prev_pos.at[:2].add(jnp.array([0.0, -0.25]))),
      stats=state.stats.replace(residuals=jnp.int32(5), residuals_blocked=jnp.int32(2)))
  p = state.particles
  out = residual(CONFIG, params, state)
  q = out.particles
  alive = np.asarray(q.alive)
  # Running totals: 2 droplets more, none blocked.
  assert alive.sum() == 4 and int(out.stats.residuals) == 7
  assert int(out.stats.residuals_blocked) == 2
  kids = np.nonzero(alive & np.asarray(q.residual))[0]
  for parent, kid in zip([0, 1], kids):
    mk, mp = float(q.mass[kid]), float(q.mass[parent])
    assert mk <= ms + 1e-12
    assert mk + mp == pytest.approx(masses[parent], rel=1e-6)
    alpha = (mk / masses[parent]) ** (1 / k)  # m' = min(m_static, alpha^k m)
    assert 0.1 - 1e-6 <= alpha <= 0.3 + 1e-6 or mk == pytest.approx(ms)
    assert np.all(np.asarray(q.vel[kid]) == 0) and float(q.tau[kid]) == 0.0
    assert float(q.tau[parent]) == 0.0
    np.testing.assert_allclose(np.asarray(q.pos[kid]), np.asarray(p.prev_pos[parent]))
    assert int(q.parent[kid]) == int(q.id[parent])
  if k == 1:  # 10% of the heavy flow is more than m_static: capped there
    assert float(q.mass[kids[0]]) == pytest.approx(ms, rel=1e-6)
  else:  # 0.1-2.7% of the flow: droplets well below m_static
    assert float(q.mass[kids[0]]) < 0.3 * ms
  assert float(out.ledger.added) == pytest.approx(float(dropsim.total_mass(out)), rel=1e-6)


def test_resting_and_dead_particles_leave_no_droplet(params):
  """Algorithm 1 runs over moving particles only: a resting drop and a dead slot
  (with a stale velocity) leave nothing, even at pr = 1; the resting drop's tau is
  kept, the moving one's is reset by its droplet."""
  params = params.replace(beta=jnp.float32(1e4))
  ms = float(params.m_static)
  state = with_drops([[10.0, 20.0], [20.0, 20.0], [30.0, 20.0]], [2 * ms, 2 * ms, 2 * ms],
                     vel=[[0.0, 0.0], [0.0, 50.0], [0.0, 50.0]], params=params)
  p = state.particles
  state = state.replace(particles=p.replace(tau=p.tau.at[:3].set(0.5),
                                            alive=p.alive.at[2].set(False)))
  out = residual(CONFIG, params, state)
  q = out.particles
  assert int(out.stats.residuals) == 1 and int(np.sum(np.asarray(q.alive))) == 3
  kid = int(np.nonzero(np.asarray(q.alive & q.residual))[0][0])
  assert int(q.parent[kid]) == int(q.id[1])  # the moving drop's
  assert float(q.mass[0]) == pytest.approx(2 * ms) and float(q.tau[0]) == pytest.approx(0.5)
  assert float(q.tau[1]) == 0.0


def test_droplet_sizes_are_uniform_and_independent_of_emission(params):
  """alpha ~ U(residual_min, residual_max) = U(0.1, 0.3), drawn apart from the
  emission test: at pr = 1/2 the emitted droplets' alpha still covers the whole
  range with mean 0.2 (k = 1: alpha = m' / m, below the m_static cap)."""
  n = 1000
  # pr = beta dt / tau_max = 1/2 at tau >= tau_max: beta = 0.5 * 0.4 / 0.005.
  params = params.replace(beta=jnp.float32(40.0), residual_exponent=jnp.float32(1.0))
  config = dropsim.SimConfig(height=48, width=40, capacity=2 * n)
  m = 1e-4  # 0.3 m < m_static
  state = with_drops(np.tile([[20.0, 20.0]], (n, 1)), np.full(n, m),
                     vel=np.tile([[0.0, 50.0]], (n, 1)), config=config, params=params)
  state = state.replace(particles=state.particles.replace(
      tau=jnp.where(state.particles.alive, 0.5, 0.0)))
  q = jit(leave_residual_droplets)(config, params, state).particles
  kids = np.asarray(q.alive & q.residual)
  emitted = int(kids.sum())
  assert abs(emitted - n / 2) < 4 * math.sqrt(n / 4)
  alpha = np.asarray(q.mass)[kids] / m
  assert alpha.min() >= 0.1 - 1e-6 and alpha.max() <= 0.3 + 1e-6
  assert np.mean(alpha) == pytest.approx(0.2, abs=4 * 0.2 / math.sqrt(12 * emitted))
  assert alpha.min() < 0.12 and alpha.max() > 0.28
  assert abs(np.mean(alpha > 0.2) - 0.5) < 4 * math.sqrt(0.25 / emitted)


def test_no_free_slot_keeps_water_in_the_flow(params):
  params = params.replace(beta=jnp.float32(1e4))
  config = dropsim.SimConfig(height=48, width=40, capacity=1)
  state = with_drops([[10.0, 20.0]], [1e-3], vel=[[0.0, 50.0]], config=config, params=params)
  state = state.replace(particles=state.particles.replace(tau=jnp.array([0.5])))
  out = residual(config, params, state)
  assert float(out.particles.mass[0]) == pytest.approx(1e-3)
  assert int(out.stats.residuals) == 0 and int(out.stats.residuals_blocked) == 1
  assert float(out.particles.tau[0]) == pytest.approx(0.5 + float(params.dt))


def test_residual_hazard_statistics(params):
  """Intervals between droplets follow the discrete hazard of eq. (1)."""
  config = dropsim.SimConfig(height=48, width=40, capacity=4096)
  n = 1000
  state = with_drops(np.tile([[10.0, 10.0]], (n, 1)), np.full(n, 1.0),
                     vel=np.tile([[0.0, 1.0]], (n, 1)), config=config, params=params)
  steps = 160  # 0.8 s = 2 tau_max

  def body(s, _):
    out = leave_residual_droplets(config, params, s)
    # Keep the experiment to the n flows: kill the emitted droplets.
    keep = out.particles.alive & ~out.particles.residual
    emitted = out.particles.tau[:n] == 0.0
    return out.replace(particles=out.particles.replace(alive=keep), step=s.step + 1), emitted

  _, emitted = jax.jit(lambda s: jax.lax.scan(body, s, None, length=steps))(state)
  emitted = np.asarray(emitted)  # (steps, n)
  # Step index of each flow's first droplet (inf if none within the run).
  first_all = np.where(emitted.any(axis=0), np.argmax(emitted, axis=0), np.inf)
  first = first_all[np.isfinite(first_all)]
  # Exact discrete law: at step k the flow has tau = k dt before the update.
  dt, tmax, beta = 0.005, 0.4, 3.0
  pr = np.minimum(1, beta * dt / tmax * np.minimum(1, np.arange(steps) * dt / tmax))
  survive = np.concatenate([[1.0], np.cumprod(1 - pr)])
  p_first = survive[:-1] * pr
  k = int(tmax / dt)  # P(first droplet within one tau_max) ~ 1 - e^-1.5 ~ 0.78 (NOTES.md)
  expected_within = p_first[:k].sum()
  assert expected_within == pytest.approx(1 - math.exp(-1.5), abs=0.02)
  observed = np.mean(first_all < k)
  assert observed == pytest.approx(expected_within, abs=4 * math.sqrt(0.25 / n))
  mean_expected = (np.arange(steps) * p_first).sum() / p_first.sum()
  assert first.mean() == pytest.approx(mean_expected, rel=0.05)


# --- §5.3 shapes of resting drops -----------------------------------------------

def test_resting_drops_get_kept_hemisphere_shapes(params):
  n = 40
  rng = np.random.default_rng(0)
  config = dropsim.SimConfig(height=64, width=64, capacity=64)
  state = with_drops(rng.uniform(10, 50, (n, 2)), np.full(n, 1e-5), config=config,
                     params=params)
  out = shapes(config, params, state)
  q = out.particles
  counts = np.asarray(q.n_hemispheres)[:n]
  assert set(counts) == {1, 2, 3, 4, 5}
  assert np.all(np.asarray(q.n_hemispheres)[n:] == 0)  # a dead slot is no drop: no shape
  off = np.asarray(q.offsets)[:n]
  # §5.3: u = (cos theta, sin theta), theta in {0, pi, 5pi/4, 3pi/2, 7pi/4}, and
  # d = l or sqrt(2) l so that each step lands on a neighbouring cell; read in
  # dropsim's coordinates (y down): sideways and upwards.
  steps = set()
  for theta in (0.0, math.pi, 5 * math.pi / 4, 3 * math.pi / 2, 7 * math.pi / 4):
    d = 1.0 if abs(math.sin(2 * theta)) < 1e-9 else math.sqrt(2.0)
    steps.add((round(d * math.cos(theta)), round(d * math.sin(theta))))
  assert steps == {(1, 0), (-1, 0), (-1, -1), (0, -1), (1, -1)}
  seen = set()
  for i in range(n):
    assert np.all(off[i, 0] == 0)
    for j in range(1, counts[i]):
      step = tuple(off[i, j] - off[i, j - 1])
      assert step in steps  # sideways or upwards
      seen.add(step)
  assert seen == steps  # every direction is drawn
  assert np.all(off[..., 1] <= 0)  # the particle is the lowest point
  again = shapes(config, params, out.replace(step=out.step + 1))
  chex_equal = jax.tree.map(np.array_equal, again.particles, out.particles)
  assert all(jax.tree.leaves(chex_equal))  # kept while resting
  moving = out.replace(particles=q.replace(vel=q.vel.at[0].set(jnp.array([0.0, 5.0]))))
  cleared = shapes(config, params, moving).particles
  assert int(cleared.n_hemispheres[0]) == 0 and np.all(np.asarray(cleared.offsets[0]) == 0)


# --- §5.2 smoothing and erosion -----------------------------------------------------

@pytest.mark.parametrize("pinned", [True, False])
@pytest.mark.parametrize("diffusivity", [1e-3 ** 2 / (3 * 0.005), 2e-5])  # w = 1, 0.6
def test_smoothing_and_erosion_match_numpy_reference(params, pinned, diffusivity):
  config = dropsim.SimConfig(height=48, width=40, capacity=64, pinned_smoothing=pinned)
  params = params.replace(smoothing=jnp.float32(diffusivity), erosion_speed=jnp.float32(0.02))
  rng = np.random.default_rng(1)
  state = with_drops([[10.0, 10.0], [25.0, 30.0]], [1e-5, 2e-5], params=params, config=config)
  p = state.particles
  state = state.replace(particles=p.replace(residual=p.residual.at[1].set(True)))
  h = rng.uniform(0, 2, (48, 40)) * (rng.uniform(size=(48, 40)) < 0.5)
  h[20:40, 28:] = rng.uniform(0.5, 2, (20, 12))
  ids = np.full((48, 40), -1)
  ids[28:33, 35:40] = 1  # a residual droplet's footprint, at the pane's (dry) edge
  ids[8:12, 8:12] = 0
  exempt = ids == 1
  state = state.replace(height=jnp.asarray(h, jnp.float32), ids=jnp.asarray(ids, jnp.int32),
                        residual_cells=jnp.asarray(exempt))
  out = np.asarray(smoothing(config, params, state).height)
  ref = reference.smooth_and_erode(config, params, h, exempt, ids)
  np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-6)
  # The exemption is exercised: without it the reference differs there.
  unexempt = reference.smooth_and_erode(config, params, h, np.zeros_like(exempt), ids)
  assert np.any(np.abs(unexempt - ref)[exempt] > 1e-3)
  if pinned:
    assert np.all(out[h == 0] == 0)  # dry glass stays dry
  else:
    assert np.sum((out > 0) & (h == 0)) > 100  # the paper's average wets dry cells


def test_fused_pinned_smoothing_is_the_composition_bit_for_bit(params):
  """The stage's one-pass pinned smoothing equals drain then smooth, exactly:
  film cells at exactly 0 (-0.0 in the signed map), drop cells at 0, the pane's
  edges, and thick film that drainage thins."""
  from dropsim.stages import smoothing as sm
  rng = np.random.default_rng(7)
  h = rng.uniform(0, 3, (48, 40)) * (rng.uniform(size=(48, 40)) < 0.6)
  ids = np.where(rng.uniform(size=(48, 40)) < 0.4, rng.integers(0, 5, (48, 40)), -1)
  ids[0, :] = 0  # a drop along the top edge, some of it dry
  h[0, ::2] = 0.0
  h, ids = jnp.asarray(h, jnp.float32), jnp.asarray(ids, jnp.int32)
  composed = sm.smooth(CONFIG, params, sm.drain(CONFIG, params, h, ids < 0), ids)
  fused = sm.drain_and_smooth_pinned(CONFIG, params, h, ids)
  np.testing.assert_array_equal(np.asarray(fused), np.asarray(composed))
  # Drainage acted on the film (else the test would not see the fused drain).
  assert not np.array_equal(np.asarray(sm.drain(CONFIG, params, h, ids < 0)), np.asarray(h))


def test_boundary_cells_by_hand():
  """§5.2 (NOTES.md): a boundary cell is a wet cell with a dry 4-neighbour, and
  beyond the pane is dry; dry cells are never boundary cells."""
  wet = np.array([[1, 1, 1, 0, 0, 0],
                  [1, 1, 1, 1, 0, 0],
                  [1, 1, 1, 1, 1, 0],
                  [0, 1, 1, 1, 1, 0],
                  [0, 0, 1, 0, 0, 0]], bool)
  want = np.array([[1, 1, 1, 0, 0, 0],  # row 0 and column 0 touch the pane's edge
                   [1, 0, 0, 1, 0, 0],
                   [1, 0, 0, 0, 1, 0],  # (2, 1)-(2, 3): all four neighbours wet
                   [0, 1, 0, 1, 1, 0],
                   [0, 0, 1, 0, 0, 0]], bool)
  got = np.asarray(jax.jit(boundary_cells)(jnp.asarray(np.where(wet, 0.5, 0.0), jnp.float32)))
  np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("once", [True, False])
@pytest.mark.parametrize("wrap_x, wrap_y", [(False, False), (True, False), (False, True),
                                            (True, True)])
def test_boundary_cells_read_across_a_seam_with_either_switch(wrap_x, wrap_y, once):
  """A wrapped axis has no edge: its neighbour beyond is the cell across the seam;
  an unwrapped one's is dry. The same cells with ``xla_cpu``'s ``dry_mask_once``
  on or off. The expectation: ``reference.boundary_cells``, cell by cell."""
  from dropsim import xla_cpu
  import dataclasses
  rng = np.random.default_rng(3)
  h = np.where(rng.uniform(size=(9, 7)) < 0.7, rng.uniform(0.1, 1, (9, 7)), 0.0)
  h[:, 0] = h[:, -1] = 0.5  # wet along both x edges: the seam decides them
  h[0, :] = h[-1, :] = 0.7  # and along both y edges
  h[-2, 1:-1] = 0.0
  h[4, 3] = np.nan  # neither wet nor dry
  want = reference.boundary_cells(h, wrap_x, wrap_y)
  config = dropsim.SimConfig(height=9, width=7, capacity=4, wrap_x=wrap_x, wrap_y=wrap_y)
  before = xla_cpu.configure(dry_mask_once=once)
  try:
    got = np.asarray(jax.jit(boundary_cells, static_argnums=1)(jnp.asarray(h, jnp.float32),
                                                               config))
  finally:
    xla_cpu.configure(**dataclasses.asdict(before))
  np.testing.assert_array_equal(got, want)
  # The seam decides: unwrapped, every wet cell of an edge is a boundary cell;
  # wrapped, some are not.
  assert np.all(want[:, 0]) != wrap_x and np.all(want[0, :]) != wrap_y


@pytest.mark.parametrize("diffusivity, weight", [(1.5e-5, 0.225), (1e-6 / 0.015, 1.0),
                                                 (1e-5 / 0.015, 1.0)])
def test_smoothing_weight_is_3_D_dt_over_l2_at_most_1(params, diffusivity, weight):
  """w = min(1, 3 D dt / l^2) (smoothing docstring): l = 1 mm, dt = 5 ms."""
  pr = params.replace(smoothing=jnp.float32(diffusivity))
  assert float(smoothing_weight(CONFIG, pr)) == pytest.approx(weight, rel=1e-5)


def test_film_drainage_by_hand(params):
  """Jeffreys drainage (smoothing.drain): 1 / h^2 grows by 2 rho g dt / (eta x) per
  step on film cells, h in metres, exact in time (two steps of dt are one of 2 dt);
  cells under drops are left alone, and drainage_length = 0 turns it off."""
  config = dropsim.SimConfig(height=4, width=5, capacity=4)
  h = jnp.asarray(np.linspace(0.01, 500.0, 20, dtype=np.float32).reshape(4, 5))  # cells
  film = jnp.asarray(np.arange(20).reshape(4, 5) % 3 != 0)
  x, dt = 0.01, float(params.dt)
  k = 2 * 1000.0 * float(params.gravity) * dt / (float(params.viscosity) * x)  # 1/m^2
  hm = np.asarray(h, np.float64) * 1e-3
  want = np.where(np.asarray(film), 1 / np.sqrt(1 / hm ** 2 + k), hm) / 1e-3
  drain_j = jax.jit(drain, static_argnums=0)
  pr = params.replace(drainage_length=jnp.float32(x))
  np.testing.assert_allclose(np.asarray(drain_j(config, pr, h, film)), want, rtol=1e-5)
  twice = drain_j(config, pr, drain_j(config, pr, h, film), film)
  once = drain_j(config, pr.replace(dt=jnp.float32(2 * dt)), h, film)
  np.testing.assert_allclose(np.asarray(twice), np.asarray(once), rtol=1e-5)
  off = params.replace(drainage_length=jnp.float32(0.0))
  np.testing.assert_array_equal(np.asarray(drain_j(config, off, h, film)), np.asarray(h))


def test_drops_do_not_feed_the_film_around_them(params):
  """Pinned smoothing: a film cell next to a restamped drop gets nothing from it."""
  h = np.zeros((48, 40), np.float32)
  h[10:15, 10:15] = 2.0  # a drop's footprint
  h[10:15, 15:18] = 0.5  # a film beside it
  ids = np.full((48, 40), -1, np.int32)
  ids[10:15, 10:15] = 0
  state = dry_state(CONFIG, params).replace(height=jnp.asarray(h), ids=jnp.asarray(ids))
  pr = params.replace(erosion_speed=jnp.float32(0.0))
  out = np.asarray(smoothing(CONFIG, pr, state).height)
  assert np.all(out[10:15, 15:18] <= 0.5 + 1e-6)  # averaged with film and zeros only
  assert out[12, 15] < 0.5


def line_of_water(config, params, width_m, height_m, length=30):
  """A trail: a straight line of water width_m wide and height_m high, nothing
  restamping it, on a pane of the config's cell size."""
  l = config.cell_size
  w, hgt = int(round(width_m / l)), height_m / l
  x0 = config.width // 2 - w // 2
  h = jnp.zeros((config.height, config.width), jnp.float32)
  h = h.at[5:5 + int(length * 1e-3 / l), x0:x0 + w].set(hgt)
  return dry_state(config, params).replace(height=h)


def dry_out(config, params, state, seconds=8.0):
  """(time the line is gone, s; widths of its middle row each 0.1 s, metres)."""
  steps = int(round(seconds / float(params.dt)))
  every = int(round(0.1 / float(params.dt)))
  mid = 5 + int(15e-3 / config.cell_size)
  widths, gone = [], None
  for k in range(1, steps + 1):
    state = smoothing(config, params, state)
    if k % every == 0:
      hh = np.asarray(state.height)
      widths.append((hh[mid] > 0).sum() * config.cell_size)
      if gone is None and not hh.any():
        gone = k * float(params.dt)
  return gone, widths


def test_trail_thins_and_vanishes_in_physical_time(params):
  """A trail 6 mm wide and 1 mm high, with nothing restamping it, narrows (never
  widens), dries within 5 s, and takes the same physical time (within 25%: measured
  1.3, 1.2 and 1.1 s, the explicit scheme's error) at dt 5 and 2.5 ms and at 1 and
  0.5 mm cells (§5.2, §5.5; beyond §7.1's grid dependence)."""
  times = []
  for cell, dt in ((1e-3, 0.005), (1e-3, 0.0025), (5e-4, 0.005)):
    scale = round(1e-3 / cell)
    config = dropsim.SimConfig(height=40 * scale, width=24 * scale, capacity=8, cell_size=cell)
    pr = params.replace(dt=jnp.float32(dt))
    gone, widths = dry_out(config, pr, line_of_water(config, pr, 6e-3, 1e-3))
    assert gone is not None and gone < 5.0
    assert max(widths) <= 6e-3 + 1e-9  # never wider than it was
    assert widths[-1] < widths[0] or widths[-1] == 0
    times.append(gone)
  assert max(times) / min(times) < 1.25, times
  # The paper's operator spreads the same line sideways: it widens.
  paper = dropsim.SimConfig(height=40, width=24, capacity=8, pinned_smoothing=False)
  _, widths = dry_out(paper, params, line_of_water(paper, params, 6e-3, 1e-3), seconds=1.0)
  assert max(widths) > 6e-3


# --- leaving the pane ---------------------------------------------------------------

def test_departed_particles_are_booked_in_ledger(params):
  state = with_drops_anywhere(CONFIG, dry_state(CONFIG, params),
                              [[10.0, 47.6], [20.0, 20.0], [-0.6, 10.0]], [1e-4, 2e-5, 3e-5])
  state = state.replace(ids=state.ids.at[47, 10].set(0).at[20, 20].set(1))
  out = leave(CONFIG, params, state)
  assert list(np.asarray(out.particles.alive)[:3]) == [False, True, False]
  assert float(out.ledger.left) == pytest.approx(1.3e-4, rel=1e-6)
  assert int(out.ids[47, 10]) == -1 and int(out.ids[20, 20]) == 1
  assert float(out.ledger.added) == pytest.approx(
      float(dropsim.total_mass(out)) + float(out.ledger.left), rel=1e-6)
