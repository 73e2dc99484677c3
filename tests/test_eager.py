"""Public entry points called eagerly, as in a notebook loop: one compile per static
configuration, jitted speed, a bounded number of memory maps; still composable
under a user's jit, vmap and grad (test_simulation, test_gradients)."""

import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dropsim

CONFIG = dropsim.SimConfig(height=96, width=96, capacity=64)
PARAMS = dropsim.Params(spawn_rate=300.0)


class CountCompiles:
  """Counts executables compiled inside a ``with`` block (jax.monitoring): XLA
  backend compiles, and loads from the suite's persistent compilation cache
  (``conftest.py``), which stand for a compile another process of the run made."""

  EVENT = "/jax/core/compile/backend_compile_duration"
  CACHE_HIT = "/jax/compilation_cache/cache_hits"

  def __enter__(self):
    self.count = 0
    self._on = True

    def on_duration(event, duration, **kwargs):
      if self._on and event == self.EVENT:
        self.count += 1

    def on_event(event, **kwargs):
      if self._on and event == self.CACHE_HIT:
        self.count += 1

    self._listeners = (on_duration, on_event)
    jax.monitoring.register_event_duration_secs_listener(on_duration)
    jax.monitoring.register_event_listener(on_event)
    return self

  def __exit__(self, *exc):
    self._on = False
    on_duration, on_event = self._listeners
    for name, listener in (("unregister_event_duration_listener", on_duration),
                           ("unregister_event_listener", on_event)):
      try:
        getattr(jax.monitoring, name)(listener)
      except (AttributeError, ValueError):
        pass


def map_count() -> int:
  with open("/proc/self/maps") as f:
    return sum(1 for _ in f)


def scaled(factor):
  """An observer closing over ``factor``: each call makes a new function object of
  the same code (as a lambda written in a notebook's loop does)."""
  return lambda s: s.step * factor


def timed(fn, *args):
  t = time.perf_counter()
  out = jax.block_until_ready(fn(*args))
  return out, time.perf_counter() - t


@pytest.mark.skipif(not os.path.exists("/proc/self/maps"), reason="needs Linux /proc")
def test_eager_rollouts_and_steps_compile_once_and_run_at_jitted_speed():
  state = dropsim.init(CONFIG, PARAMS, jax.random.key(0))
  state = dropsim.add_drops(CONFIG, state, [[48.0, 10.0]], [2e-4])
  jax.block_until_ready(state)
  maps = map_count()
  rollout_s, step_s = [], []
  with CountCompiles() as compiles:
    s = state
    for i in range(30):
      # A new function object every call, as a loop in a notebook makes them (a
      # closure: test_observers_compare_by_what_they_compute reuses this program).
      (s, obs), dt = timed(lambda: dropsim.rollout(CONFIG, PARAMS, s, 1,
                                                  observe=scaled(1)))
      rollout_s.append(dt)
      assert np.asarray(obs).tolist() == [i + 1]
      if i == 2:
        assert compiles.count == 1, "eager rollout compiled again"
    for i in range(30):
      s, dt = timed(dropsim.step, CONFIG, PARAMS, s)
      step_s.append(dt)
  growth = map_count() - maps
  assert compiles.count == 2  # one executable for rollout, one for step
  assert growth < 2000, f"{growth} memory maps more after 60 eager calls"
  assert int(np.asarray(s.step)) == 60

  # Jitted speed: the same step and one-step rollout under the user's own jit, timed
  # in turn with the eager calls (the suite runs on every core, so the machine's
  # load changes from one moment to the next; interleaving compares like with like).
  user_step = jax.jit(lambda p, s: dropsim.step(CONFIG, p, s))
  user_rollout = jax.jit(lambda p, s: dropsim.rollout(CONFIG, p, s, 1))
  jax.block_until_ready((user_step(PARAMS, s), user_rollout(PARAMS, s)))
  times = {"ref_step": [], "ref_rollout": [], "step": [], "rollout": []}
  for _ in range(30):
    times["ref_step"].append(timed(user_step, PARAMS, s)[1])
    times["step"].append(timed(dropsim.step, CONFIG, PARAMS, s)[1])
    times["ref_rollout"].append(timed(user_rollout, PARAMS, s)[1])
    times["rollout"].append(timed(lambda: dropsim.rollout(CONFIG, PARAMS, s, 1,
                                                        observe=scaled(1)))[1])
  ref_step, ref_rollout, eager_step, eager_rollout = (
      statistics.median(times[k]) for k in ("ref_step", "ref_rollout", "step", "rollout"))
  print(f"eager step {eager_step * 1e3:.2f} ms (jitted {ref_step * 1e3:.2f} ms), eager "
        f"one-step rollout {eager_rollout * 1e3:.2f} ms (jitted {ref_rollout * 1e3:.2f} "
        f"ms), first rollout call {rollout_s[0]:.1f} s, first step call {step_s[0]:.1f} s, "
        f"memory maps +{growth}")
  # A recompile costs seconds; dispatch of the jitted entry point, well under 1 ms.
  assert eager_step < 2 * ref_step + 2e-3
  assert eager_rollout < 2 * ref_rollout + 2e-3


def test_observers_compare_by_what_they_compute():
  """The same lambda written again is the same static argument; a different
  closure value, default or code is another one (else a rollout would return
  another observer's observations)."""
  from dropsim._util import StaticCallable as S
  again = [S(lambda s: s.step) for _ in range(3)]
  assert again[0] == again[1] == again[2] and len({hash(f) for f in again}) == 1
  assert S(dropsim.live_count) == S(dropsim.live_count)

  assert S(scaled(2)) == S(scaled(2)) and S(scaled(2)) != S(scaled(3))
  assert S(scaled(1)) != S(scaled(1.0)) != S(scaled(True))  # compared with their types
  assert S(lambda s, k=1: s.step * k) != S(lambda s, k=2: s.step * k)
  assert S(lambda s: s.step) != S(lambda s: s.next_id)
  offset = np.arange(3)  # unhashable closure values: compared by identity
  first = lambda s: s.step + offset
  assert S(first) == S(first) and S(first) != S(lambda s: s.step + offset)

  def nested(n):
    inner = lambda s: s.step + n
    return lambda s: inner(s) * 2
  assert S(nested(1)) == S(nested(1)) and S(nested(1)) != S(nested(2))
  # End to end: two closures over different values, each its own observations
  # (scaled(1) is the first test's observer: its program is compiled already when the
  # file runs in order, one compile fewer; run alone, the test compiles both).
  state = dropsim.init(CONFIG, PARAMS, jax.random.key(1))
  assert np.asarray(dropsim.rollout(CONFIG, PARAMS, state, 1, scaled(1))[1]).tolist() == [1]
  assert np.asarray(dropsim.rollout(CONFIG, PARAMS, state, 1, scaled(7))[1]).tolist() == [7]


def test_other_entry_points_compile_once_when_called_eagerly():
  state = dropsim.init(CONFIG, PARAMS, jax.random.key(2))
  height = jnp.zeros((CONFIG.height, CONFIG.width), jnp.float32).at[40:50, 40:50].set(1.0)
  keys = jax.random.split(jax.random.key(3), 2)
  members = dropsim.init_ensemble(CONFIG, PARAMS, keys)
  calls = [
      # recompiled on every eager call before (a scan traced anew each time):
      lambda i: dropsim.ensemble_rollout(CONFIG, PARAMS, members, 1, lambda s: s.step),
      lambda i: dropsim.init(CONFIG, PARAMS, jax.random.key(i)),
      # 1, 2, 3 and 4 drops: one bucket of counts (padded to 8), one executable.
      lambda i: dropsim.add_drops(CONFIG, state, [[10.0 + j, 20.0] for j in range(i + 1)],
                                  [1e-5] * (i + 1)),
      lambda i: dropsim.render(CONFIG, height * (1 + i)),
      lambda i: sys.modules["dropsim.render"].render_uint8(CONFIG, height * (1 + i)),
      lambda i: dropsim.normal_map(CONFIG, height * (1 + i)),
      lambda i: dropsim.live_count(state),
      lambda i: dropsim.init_ensemble(CONFIG, PARAMS, keys),
  ]
  for call in calls:
    jax.block_until_ready(call(0))
    with CountCompiles() as compiles:
      for i in range(1, 4):
        jax.block_until_ready(call(i))
    assert compiles.count == 0, f"call {calls.index(call)} compiled again"
  # (The others ran op by op before: slow, but each primitive compiled once.)
  # add_drops on a pane of another size and the same capacity: the same executable
  # (the pane's size is an argument). x = 100 is off the 96-cell pane, on the wider.
  wide = dropsim.SimConfig(height=40, width=120, capacity=CONFIG.capacity)
  pane = jax.block_until_ready(dropsim.init(wide, PARAMS, jax.random.key(4)))
  with pytest.raises(ValueError, match="drop 0 has x = 100.0"):
    dropsim.add_drops(CONFIG, state, [[100.0, 20.0]], [1e-5])
  with CountCompiles() as compiles:
    added = jax.block_until_ready(dropsim.add_drops(wide, pane, [[100.0, 20.0]], [1e-5]))
  assert compiles.count == 0, f"{compiles.count} compiles for add_drops on another pane"
  assert int(dropsim.live_count(added)) == 1
  # Under jit the pane's size still decides: off the 96-cell pane, refused.
  refused = jax.jit(lambda s, x, m: dropsim.add_drops(CONFIG, s, x, m))(
      state, jnp.array([[100.0, 20.0]]), jnp.array([1e-5]))
  assert int(dropsim.live_count(refused)) == int(dropsim.live_count(state))
  assert int(refused.stats.drops_rejected) == int(state.stats.drops_rejected) + 1


def _leaves_equal(a, b) -> bool:
  def raw(x):
    return np.asarray(jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key)
                      else x)
  la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
  return len(la) == len(lb) and all(np.array_equal(raw(x), raw(y)) for x, y in zip(la, lb))


def test_eager_rollouts_of_any_length_share_one_executable_with_the_scans_bits():
  """Without an observer, an eager rollout's step count is a loop bound: counts of
  1, 2, 3 and 0 (a session's chunks and remainder, a notebook's "a few more") run
  one executable, and the states are the bits of the user's jitted scan of the same
  count (the loop body is the same step)."""
  state = dropsim.init(CONFIG, PARAMS, jax.random.key(5))
  state = dropsim.add_drops(CONFIG, state, [[48.0, 10.0], [20.0, 30.0]], [2e-4, 4e-5])
  jax.block_until_ready(dropsim.rollout(CONFIG, PARAMS, state, 1))  # compiled here or before
  with CountCompiles() as compiles:
    two, obs = dropsim.rollout(CONFIG, PARAMS, state, 2)
    five, _ = dropsim.rollout(CONFIG, PARAMS, two, 3)
    same, _ = dropsim.rollout(CONFIG, PARAMS, five, 0)
    jax.block_until_ready((two, five, same))
  assert compiles.count == 0, f"{compiles.count} compiles for counts 2, 3 and 0"
  assert obs is None
  assert int(np.asarray(five.step)) == int(np.asarray(state.step)) + 5
  assert _leaves_equal(same, five)
  # The user's jit of the same 1-step rollout as the first test's (a persistent-cache
  # hit when the file runs in order): a scan, inlined.
  user_rollout = jax.jit(lambda p, s: dropsim.rollout(CONFIG, p, s, 1))
  scanned = state
  for _ in range(5):
    scanned = user_rollout(PARAMS, scanned)[0]
  assert _leaves_equal(scanned, five)
  assert int(np.asarray(dropsim.live_count(five))) >= 2

  # An ensemble too (its members' bits against the scan's: checked once by a script,
  # not here, where it would cost another compile of the vmapped step).
  keys = jax.random.split(jax.random.key(6), 2)
  members = dropsim.init_ensemble(CONFIG, PARAMS, keys)
  eager = dropsim.ensemble_rollout(CONFIG, PARAMS, members, 2, method="vmap")[0]
  with CountCompiles() as compiles:
    eager = dropsim.ensemble_rollout(CONFIG, PARAMS, eager, 1, method="vmap")[0]
    jax.block_until_ready(eager)
  assert compiles.count == 0
  assert np.asarray(eager.step).tolist() == [3, 3]
