"""Stamping windows (dropsim.windows): the class layout, the ranking of particles
into classes, and the spill of those that find no window of their size."""

import jax.numpy as jnp
import numpy as np
import pytest

import dropsim
from dropsim import windows


def test_layout_is_big_windows_then_small_ones():
  config = dropsim.SimConfig(capacity=576)
  assert config.window == 18  # max_radius 5 + max_step 6 / 2 = 8 cells each way
  assert config.window_layout == ((18, 72), (12, 504))  # 576 // 8 big windows
  assert dropsim.SimConfig(capacity=100, big_windows=9,
                           small_window=10).window_layout == ((18, 9), (10, 91))
  assert dropsim.SimConfig(capacity=64, small_window=18).window_layout == ((18, 64),)
  assert dropsim.SimConfig(capacity=64, big_windows=64).window_layout == ((18, 64),)


# Sixteen particles in a row: the room each needs (cells), and 13 and 14 dead.
NEED = np.array([0.5, 3.5, 2.5, 4.0, 1.5, 2.8, 0.2, 5.0, 2.1, 3.1, 1.2, 2.2, 0.9,
                 0.1, 0.3, 0.7], np.float32)
CENTRE = np.stack([10.0 + np.arange(16) + 0.5, np.full(16, 20.25)], axis=1)


def sixteen_alive():
  alive = np.ones(16, bool)
  alive[[13, 14]] = False
  return alive


def assign_sixteen(config, alive):
  return windows.assign(config, jnp.asarray(alive), jnp.asarray(NEED),
                        jnp.asarray(CENTRE, jnp.float32))


def test_particles_are_ranked_biggest_need_first_and_the_rest_spill():
  config = dropsim.SimConfig(height=40, width=40, capacity=16, big_windows=3,
                             small_window=8)
  assert config.window_layout == ((18, 3), (8, 13))  # reach 8 and 3 cells
  alive = sixteen_alive()
  w = assign_sixteen(config, alive)
  # Needing more than 3 cells: 1, 3, 7, 9, in slot order; then the other live
  # ones in slot order, then the dead 13 and 14.
  order = [1, 3, 7, 9, 0, 2, 4, 5, 6, 8, 10, 11, 12, 15, 13, 14]
  np.testing.assert_array_equal(np.asarray(w.slots), order)
  # Three big windows: slot 9, at position 3, has a small one, too small for it.
  assert int(w.num_spill) == 1
  np.testing.assert_array_equal(np.asarray(w.spill), [9] + [16] * 15)
  for k, slot in enumerate(order):
    reach = 8 if k < 3 else 3
    assert tuple(np.asarray(w.origin[k])) == (10 + slot - reach, 20 - reach)
  assert tuple(np.asarray(w.spill_origin[0])) == (10 + 9 - 8, 20 - 8)
  # With room for all of them, nobody spills and the order is the same.
  roomy = dropsim.SimConfig(height=40, width=40, capacity=16, big_windows=4,
                            small_window=8)
  w = assign_sixteen(roomy, alive)
  assert int(w.num_spill) == 0
  np.testing.assert_array_equal(np.asarray(w.slots), order)


@pytest.mark.parametrize("count, trips", [(0, 0), (1, 1), (32, 1), (33, 2), (70, 3)])
def test_spill_chunks_visit_each_spilled_particle_once(count, trips):
  config = dropsim.SimConfig(capacity=100)
  assert config.spill_chunk == 32
  n = config.capacity
  spilled = np.full(n, n, np.int32)
  spilled[:count] = np.arange(count)[::-1] * 1 + 5 if count else []
  w = windows.empty(config).replace(spill=jnp.asarray(spilled),
                                    num_spill=jnp.int32(count))

  def body(cls, carry):
    seen, t = carry
    seen = seen.at[jnp.where(cls.valid, cls.slots, n)].add(1, mode="drop")
    return seen, t + 1

  seen, t = windows.for_each_spill_chunk(config, w, body,
                                         (jnp.zeros(n, jnp.int32), jnp.int32(0)))
  assert int(t) == trips
  expect = np.zeros(n, int)
  expect[spilled[:count]] = 1
  np.testing.assert_array_equal(np.asarray(seen), expect)


def test_dead_slots_fill_the_big_class_before_drops_that_fit_small_windows():
  # Six big windows, four particles that need one (1, 3, 7, 9): the dead 13 and
  # 14 take the other two, so every particle that fits 8 cells keeps a small
  # window and the big class lists only the four that need it before its dead.
  config = dropsim.SimConfig(height=40, width=40, capacity=16, big_windows=6,
                             small_window=8)
  alive = sixteen_alive()
  w = assign_sixteen(config, alive)
  np.testing.assert_array_equal(np.asarray(w.slots),
                                [1, 3, 7, 9, 13, 14, 0, 2, 4, 5, 6, 8, 10, 11, 12, 15])
  assert int(w.num_spill) == 0
  # Only one dead slot for two free big windows: a particle that fits a small
  # window takes the last one (the first in slot order).
  alive[13] = True
  w = assign_sixteen(config, alive)
  np.testing.assert_array_equal(np.asarray(w.slots),
                                [1, 3, 7, 9, 14, 0, 2, 4, 5, 6, 8, 10, 11, 12, 13, 15])


@pytest.mark.parametrize("live, trips", [([], 0), ([0], 1), ([43], 1), ([44], 2),
                                         ([3, 71], 2), ([87], 2), ([88], 3), ([129], 3)])
def test_live_chunks_cover_the_rows_up_to_the_last_live_particle(live, trips):
  # 130 rows need ceil(130 / 64) = 3 trips, of ceil(130 / 3) = 44 rows each:
  # rows 0-43, 44-87, and the last clamped to end at the last row, 86-129.
  assert windows.LIVE_CHUNK == 64
  m = 130
  assert windows.live_chunk(m) == 44
  assert windows.live_chunk(72) == 36 and windows.live_chunk(64) == 64
  slots = jnp.asarray(np.arange(m)[::-1].copy(), jnp.int32)  # row r holds slot m-1-r
  alive = np.zeros(m, bool)
  alive[[m - 1 - r for r in live]] = True
  cls = windows.WindowClass(slots, jnp.zeros((m, 2), jnp.int32), 8)

  def body(chunk, start, carry):
    seen, t = carry
    assert chunk.slots.shape == (44,)
    rows = start + jnp.arange(44)
    ok = jnp.all(chunk.slots == m - 1 - rows)  # the chunk is rows start.. of cls
    return seen.at[rows].max(1), t + jnp.where(ok, 1, 1000)

  seen, t = windows.for_each_live_chunk(cls, jnp.asarray(alive), body,
                                        (jnp.zeros(m, jnp.int32), jnp.int32(0)))
  assert int(t) == trips
  last = max(live, default=-1)
  seen = np.asarray(seen)
  assert seen[:last + 1].all()  # every row up to the last live one
  expect_rows = trips * 44 if trips < 3 else m  # whole trips; the third clamped
  assert seen.sum() == expect_rows


def test_a_class_of_one_chunk_is_read_whole_without_a_loop():
  m = windows.LIVE_CHUNK
  cls = windows.WindowClass(jnp.arange(m, dtype=jnp.int32), jnp.zeros((m, 2), jnp.int32), 8)
  calls = []

  def body(chunk, start, carry):
    calls.append(chunk.slots.shape[0])
    return carry + 1 + start

  out = windows.for_each_live_chunk(cls, jnp.zeros(m, bool), body, jnp.int32(0))
  assert calls == [m] and int(out) == 1  # one call on every row, start 0, no loop
