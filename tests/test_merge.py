"""§6: merging through the ID map."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dropsim
from dropsim.stages import compute_height_map, merge_drops

import reference
from conftest import dry_state, with_drops_anywhere

CONFIG = dropsim.SimConfig(height=48, width=48, capacity=32)
PARAMS = dropsim.Params(contact_angle=np.pi / 2)  # hemispheres: radii worked out by hand
stamp = jax.jit(compute_height_map, static_argnums=0)
merge = jax.jit(merge_drops, static_argnums=0)
R = 2.0  # radius of a 1.68e-5 kg drop at 1 mm cells: 3 m / (2 pi rho) = 8 mm^3
M = 2 * np.pi * 1000.0 * (R * 1e-3) ** 3 / 3


def scene(pos, mass, vel=None, config=CONFIG):
  state = with_drops_anywhere(config, dry_state(config, PARAMS), pos, mass, vel)
  p = state.particles  # one hemisphere each, so the geometry is exact
  state = state.replace(particles=p.replace(n_hemispheres=jnp.where(p.alive, 1, 0)))
  return stamp(config, PARAMS, state)


def merged(state):
  out = merge(CONFIG, PARAMS, state)
  alive = np.asarray(out.particles.alive)
  return out, np.nonzero(alive)[0]


def test_two_adjacent_drops_merge():
  # Footprints are the cells closer than r to the centre: on row 20, x in [9, 11]
  # for drop 0 (r = 2) and x in [12, 16] for drop 1 (r = 2 cbrt 2): adjacent cells.
  state = scene([[10.0, 20.0], [14.0, 21.0]], [M, 2 * M], vel=[[0.0, 4.0], [0.0, -1.0]])
  ids = np.asarray(state.ids)
  assert list(ids[20, 8:18]) == [-1, 0, 0, 0, 1, 1, 1, 1, 1, -1]
  out, live = merged(state)
  assert list(live) == [1]  # lives in the lowest member's slot
  q = out.particles
  assert float(q.mass[1]) == pytest.approx(3 * M, rel=1e-6)
  np.testing.assert_allclose(np.asarray(q.pos[1]), [14.0, 21.0])  # the lowest position
  mom = M * np.array([0.0, 4.0]) + 2 * M * np.array([0.0, -1.0])
  np.testing.assert_allclose(np.asarray(q.vel[1]), float(PARAMS.mu) * mom / (3 * M), rtol=1e-5)
  assert int(q.id[1]) == 1  # identity of the heavier drop
  assert int(out.stats.merges) == 1
  assert set(np.unique(np.asarray(out.ids))) == {-1, 1}  # ID map follows the merge


def test_two_overlapping_drops_merge():
  state = scene([[20.0, 20.0], [22.0, 20.5]], [2 * M, M])
  out, live = merged(state)
  assert list(live) == [1]
  assert float(out.particles.mass[1]) == pytest.approx(3 * M, rel=1e-6)
  assert int(out.particles.id[1]) == 0  # the heavier (absorbing) drop's serial


def test_chain_of_three_merges_in_one_step():
  pos = [[8.0, 20.0], [11.5, 20.0], [15.0, 21.0]]  # 0-1 touch, 1-2 touch, 0-2 do not
  state = scene(pos, [M, M, M])
  assert list(np.asarray(state.ids)[20, 6:17]) == [-1, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2]
  out, live = merged(state)
  assert list(live) == [2]
  assert float(out.particles.mass[2]) == pytest.approx(3 * M, rel=1e-6)
  np.testing.assert_allclose(np.asarray(out.particles.pos[2]), [15.0, 21.0])
  assert int(out.stats.merges) == 2


def test_merged_drop_takes_the_heaviest_members_identity():
  """§6 and docs/paper.md: the merged drop lives in the lowest member's slot, at its
  position, with the summed mass and mu * sum(m v) / sum(m), and takes the serial,
  tau and parent of the heaviest member; it is no residual droplet and is reshaped.

  The heaviest member (slot 1) is neither the lowest (slot 2, the survivor's slot)
  nor the component's smallest slot (0), so none of them can stand in for another.
  """
  # Rows 13..16 (slot 0, r = 2), 17..23 (slot 1, r = 2 cbrt 4), 24..27 (slot 2):
  # a chain of adjacent footprints in column 20.
  pos = [[20.0, 14.5], [20.0, 20.0], [20.0, 25.5]]
  vel = [[3.0, 1.0], [-2.0, 6.0], [0.5, -4.0]]
  state = scene(pos, [M, 4 * M, M], vel=vel)
  column = np.asarray(state.ids)[12:29, 20]
  assert list(column) == [-1] + [0] * 4 + [1] * 7 + [2] * 4 + [-1]
  p = state.particles
  state = state.replace(particles=p.replace(
      offsets=p.offsets.at[:3, 1].set(0.5),  # shapes of resting drops: gone when merged
      id=p.id.at[:3].set(jnp.array([70, 71, 72], jnp.int32)),
      tau=p.tau.at[:3].set(jnp.array([0.05, 0.25, 0.1], jnp.float32)),
      parent=p.parent.at[:3].set(jnp.array([100, 101, 102], jnp.int32)),
      residual=p.residual.at[:3].set(True)))
  params = dropsim.Params(mu=1.5)
  out = merge(CONFIG, params, state)
  q = out.particles
  assert list(np.nonzero(np.asarray(q.alive))[0]) == [2]
  assert int(q.id[2]) == 71 and int(q.parent[2]) == 101
  assert float(q.tau[2]) == pytest.approx(0.25)
  assert not bool(q.residual[2])
  assert float(q.mass[2]) == pytest.approx(6 * M, rel=1e-6)
  np.testing.assert_array_equal(np.asarray(q.pos[2]), [20.0, 25.5])
  # 1.5 * (M (3, 1) + 4M (-2, 6) + M (0.5, -4)) / 6M = 1.5 * (-4.5, 21) / 6
  np.testing.assert_allclose(np.asarray(q.vel[2]), [-1.125, 5.25], rtol=1e-6)
  assert int(q.n_hemispheres[2]) == 0  # a new drop: shaped again when it rests
  np.testing.assert_array_equal(np.asarray(q.offsets[2]), np.zeros_like(q.offsets[2]))
  np.testing.assert_array_equal(np.asarray(q.mass[:2]), [0.0, 0.0])
  np.testing.assert_array_equal(np.asarray(q.vel[:2]), np.zeros((2, 2)))
  assert int(out.stats.merges) == 2
  # Every cell of the members now belongs to the merged drop.
  np.testing.assert_array_equal(np.asarray(out.ids), np.where(np.asarray(state.ids) >= 0, 2, -1))


def test_merge_counts_add_to_the_running_totals():
  state = scene([[20.0, 20.0], [20.0, 25.5]], [4 * M, M])
  state = state.replace(stats=state.stats.replace(merges=jnp.int32(5),
                                                  contact_overflow=jnp.int32(3)))
  out = merge(CONFIG, PARAMS, state)
  assert int(out.stats.merges) == 6 and int(out.stats.contact_overflow) == 3


# A heavy drop (r = 4) with three light ones (r = 2) touching it on the left, the
# right and below, and not each other: the centre touches three drops.
STAR = [[24.0, 24.0], [29.5, 24.0], [18.5, 24.0], [24.0, 29.5]]
STAR_MASS = [8 * M, M, M, M]


@pytest.mark.parametrize("max_contacts, overflow", [(2, 1), (3, 0)])
def test_contact_overflow_counts_the_steps_where_a_drop_touched_too_many(
    max_contacts, overflow):
  """SimConfig.max_contacts: stats.contact_overflow counts the steps in which some
  particle touched more than max_contacts others (two such particles in one step
  count once); the contacts are symmetrised, so the star still merges at once."""
  config = dropsim.SimConfig(height=48, width=48, capacity=32, max_contacts=max_contacts)
  # A second star, far from the first: two overflowing particles, one step.
  shifted = [[x + 0.0, y - 14.0] for x, y in STAR]
  state = scene(STAR + shifted, STAR_MASS * 2, config=config)
  ids = np.asarray(state.ids)
  assert list(ids[24, 16:33]) == [-1, 2, 2, 2, 2] + [0] * 7 + [1, 1, 1, 1, -1]
  assert list(ids[20:33, 24]) == [-1] + [0] * 7 + [3] * 4 + [-1]
  run = jax.jit(merge_drops, static_argnums=0)
  out = run(config, PARAMS, state)
  assert int(out.stats.contact_overflow) == overflow
  assert int(out.stats.merges) == 6 and int(jnp.sum(out.particles.alive)) == 2
  # The next step: two lone drops, no contact at all, the count stays.
  again = run(config, PARAMS, stamp(config, PARAMS, out))
  assert int(again.stats.contact_overflow) == overflow
  assert int(again.stats.merges) == 6


def test_drops_apart_do_not_merge():
  state = scene([[10.0, 20.0], [14.0, 20.0]], [M, M], vel=[[0.0, 3.0], [1.0, -2.0]])
  assert list(np.asarray(state.ids)[20, 8:17]) == [-1, 0, 0, 0, -1, 1, 1, 1, -1]
  p = state.particles  # a resting drop's shape is kept; a lone drop gets no mu
  state = state.replace(particles=p.replace(
      n_hemispheres=p.n_hemispheres.at[0].set(2),
      offsets=p.offsets.at[0, 1].set(jnp.array([0.5, 0.25], jnp.float32))))
  out, live = merged(state)
  assert list(live) == [0, 1] and int(out.stats.merges) == 0
  chex_same = jax.tree.map(np.array_equal, out.particles, state.particles)
  assert all(jax.tree.leaves(chex_same))


def test_drops_at_opposite_edges_do_not_merge():
  # Slot 0 ran off the right edge this step (x = 47.8 > 47.5; leaving the pane comes
  # after merging): the cell under its centre is off the pane, not the first cell of
  # the next row, which slot 1 owns.
  state = scene([[47.8, 20.0], [0.6, 21.0]], [M, M])
  assert int(state.ids[21, 0]) == 1 and int(state.ids[20, 47]) == 0
  out, live = merged(state)
  assert list(live) == [0, 1] and int(out.stats.merges) == 0


def test_a_full_pane_merges_only_the_drops_that_touch():
  # Every slot live, the last one too (unused contact entries hold the slot index
  # ``capacity``, one past it): 32 drops 3x3 cells each, 5.5 cells apart; slot 9
  # moved next to slot 8, and the last slot next to the first (in slot 1's place).
  pos = [[3.0 + 5.5 * (i % 8), 4.0 + 6.0 * (i // 8)] for i in range(32)]
  pos[9] = [pos[8][0] + 3.0, pos[8][1] + 1.0]
  pos[1], pos[31] = pos[31], [pos[0][0] + 3.0, pos[0][1] + 1.0]
  state = scene(pos, [M] * 32)
  assert bool(jnp.all(state.particles.alive))
  out, live = merged(state)
  assert int(out.stats.merges) == 2 and len(live) == 30
  assert 0 not in live and 8 not in live
  np.testing.assert_allclose(np.asarray(out.particles.mass)[[9, 31]], 2 * M, rtol=1e-6)


@pytest.mark.parametrize("chunk", [None, 3])
def test_busy_windows_beyond_one_pass_all_merge(monkeypatch, chunk):
  """16 touching pairs (32 busy windows): with 3 busy windows per pass of the
  contact loop (11 passes) every pair merges as in one pass, into its lower
  member (the odd slots, a row lower) with both masses."""
  from dropsim.stages import merge as merge_stage
  if chunk is not None:
    monkeypatch.setattr(merge_stage, "BUSY_CHUNK_SMALL", chunk)
    monkeypatch.setattr(merge_stage, "BUSY_CHUNK_BIG", chunk)
  pos = []
  for j in range(16):
    x0, y0 = 3.0 + 11.0 * (j % 4), 4.0 + 11.0 * (j // 4)
    pos += [[x0, y0], [x0 + 3.0, y0 + 1.0]]  # adjacent, as slots 8 and 9 above
  state = scene(pos, [M] * 32)
  # a fresh trace, so that the chunk set above is the one compiled
  out = jax.jit(lambda s: merge_drops(CONFIG, PARAMS, s))(state)
  live = np.nonzero(np.asarray(out.particles.alive))[0]
  assert int(out.stats.merges) == 16 and list(live) == list(range(1, 32, 2))
  np.testing.assert_allclose(np.asarray(out.particles.mass)[live], 2 * M, rtol=1e-6)


def test_small_drop_hidden_under_a_big_one_merges():
  state = scene([[20.0, 20.0], [20.5, 20.5]], [20 * M, M * 0.05])
  assert not np.any(np.asarray(state.ids) == 1)  # owns no cell of the ID map
  out, live = merged(state)
  assert len(live) == 1 and float(out.particles.mass[live[0]]) == pytest.approx(20.05 * M, rel=1e-6)


def test_residual_droplet_is_not_swallowed_by_its_parent():
  state = scene([[20.0, 20.0], [20.0, 23.0]], [M, 5 * M])
  p = state.particles
  state = state.replace(particles=p.replace(parent=p.parent.at[0].set(p.id[1]),
                                            residual=p.residual.at[0].set(True)))
  out, live = merged(state)
  assert list(live) == [0, 1]
  # ...but another drop touching it does merge with it.
  state = scene([[20.0, 20.0], [20.0, 23.0], [20.0, 16.5]], [M, 5 * M, M])
  p = state.particles
  state = state.replace(particles=p.replace(parent=p.parent.at[0].set(p.id[1])))
  out, live = merged(state)
  assert list(live) == [0, 1] and float(out.particles.mass[0]) == pytest.approx(2 * M, rel=1e-6)


@pytest.mark.parametrize("seed, lo, hi", [(0, 3, 61), (1, 3, 61), (2, -1.5, 65.4)])
def test_components_match_union_find_reference(seed, lo, hi):
  # (lo, hi) = (-1.5, 65.4): drops on and over the edges, whose contact windows are
  # clamped into the pane (merge._window_contacts).
  config = dropsim.SimConfig(height=64, width=64, capacity=96)
  rng = np.random.default_rng(seed)
  n = 80
  pos = rng.uniform(lo, hi, (n, 2))
  mass = rng.uniform(0.2, 3, n) * M
  state = with_drops_anywhere(config, dry_state(config, PARAMS), pos, mass)
  p = state.particles
  state = stamp(config, PARAMS, state.replace(particles=p.replace(
      n_hemispheres=jnp.where(p.alive, 1, 0))))
  groups = reference.components(np.asarray(state.ids), np.asarray(state.particles.alive),
                                np.asarray(state.particles.pos))
  out = jax.jit(merge_drops, static_argnums=0)(config, PARAMS, state)
  q = out.particles
  assert int(jnp.sum(q.alive)) == len(groups)
  y = np.asarray(state.particles.pos)[:, 1]
  for g in groups:
    g = sorted(g)
    lowest = max(g, key=lambda i: (y[i], -i))
    assert bool(q.alive[lowest])
    assert float(q.mass[lowest]) == pytest.approx(float(np.sum(np.asarray(mass)[g])), rel=1e-5)
  assert any(len(g) > 2 for g in groups)  # the scene has real clusters


@pytest.mark.parametrize("map_still_read", [False, True])
@pytest.mark.parametrize("count", [0, 1, 8, 9, 40])
def test_relabel_matches_a_table_look_up(count, map_still_read):
  # windows.relabel takes three paths: nothing moved, up to REMAP_UNROLL moved slots
  # (compares), more (a table look-up), each in two arrangements (map_still_read:
  # the compares every step). All must equal new_slot[ids].
  from dropsim.windows import REMAP_UNROLL, relabel
  assert REMAP_UNROLL == 8  # the counts above straddle it
  rng = np.random.default_rng(count)
  n = 64
  ids = rng.integers(-1, n, (20, 24)).astype(np.int32)
  moved = np.zeros(n, bool)
  moved[rng.choice(n, count, replace=False)] = True
  new_slot = np.where(moved, rng.integers(-1, n, n), np.arange(n)).astype(np.int32)
  got = jax.jit(functools.partial(relabel, map_still_read=map_still_read))(
      jnp.asarray(ids), jnp.asarray(moved), jnp.asarray(new_slot))
  want = np.where(ids >= 0, new_slot[np.maximum(ids, 0)], -1)
  np.testing.assert_array_equal(np.asarray(got), want)


@pytest.mark.parametrize("big_windows", [8, 1])
def test_spilled_trails_touching_far_from_their_windows_merge(params, big_windows):
  """Two long trails in a V touch only at their tails, beyond the reach (and rim)
  of the small windows. With one big window (taken by a third runner) both spill:
  merging must read their contacts in the big windows they were stamped in."""
  config = dropsim.SimConfig(height=40, width=48, capacity=8, big_windows=big_windows,
                             small_window=8, max_step=12)
  pos = np.array([[40.0, 34.0], [12.0, 14.0], [34.0, 14.0]])
  prev = np.array([[40.0, 22.0], [21.0, 3.0], [25.0, 3.0]])  # tails 4 cells apart
  state = dropsim.add_drops(config, dry_state(config, params), pos, [2e-5] * 3)
  p = state.particles
  step = jnp.zeros((8, 2)).at[:3].set(jnp.asarray(pos - prev, jnp.float32))
  state = state.replace(particles=p.replace(prev_pos=p.pos - step, vel=step / params.dt,
                                            n_hemispheres=jnp.zeros(8, jnp.int32)))
  stamped = stamp(config, params, state)
  assert int(stamped.windows.num_spill) == (2 if big_windows == 1 else 0)
  ids = np.asarray(stamped.ids)
  # They touch at the top only: rows 0-5 hold both, the rows below keep them apart.
  both = [np.any(r == 1) and np.any(r == 2) and np.min(np.nonzero(r == 2)) -
          np.max(np.nonzero(r == 1)) <= 1 for r in ids]
  assert any(both[:6]) and not any(both[8:])
  out = merge(config, params, stamped)
  assert int(out.stats.merges) == 1
  alive = np.asarray(out.particles.alive)
  assert alive[0] and alive[1] != alive[2]  # the V is one drop, the runner alone
  survivor = 1 if alive[1] else 2
  assert float(out.particles.mass[survivor]) == pytest.approx(4e-5, rel=1e-6)
