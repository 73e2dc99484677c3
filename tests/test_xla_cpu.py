"""The XLA:CPU workarounds (dropsim.xla_cpu) are exact: a run is bit for bit the
same with each of them off, and each switch really changes the program."""

import collections
import dataclasses
import hashlib

import jax
import jax.extend
import numpy as np
import pytest

import dropsim
from dropsim import xla_cpu

CONFIG = dropsim.SimConfig(height=32, width=32, capacity=32)
PARAMS = dropsim.Params(spawn_rate=400.0)


def run_digest():
  state = dropsim.init(CONFIG, PARAMS, jax.random.key(3))
  state = dropsim.add_drops(CONFIG, state, [[10.0, 5.0], [21.0, 8.0]], [3e-4, 2e-4])
  state, _ = dropsim.rollout(CONFIG, PARAMS, state, 30)
  digest = hashlib.sha256()
  for leaf in jax.tree.leaves(state):
    if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
      leaf = jax.random.key_data(leaf)
    digest.update(np.asarray(leaf).tobytes())
  return digest.hexdigest(), state


def primitives(flags):
  before = xla_cpu.configure(**flags)
  try:
    jaxpr = jax.make_jaxpr(lambda s: dropsim.step(CONFIG, PARAMS, s))(
        dropsim.init(CONFIG, PARAMS, jax.random.key(0)))
  finally:
    xla_cpu.configure(**dataclasses.asdict(before))
  names = collections.Counter()

  def walk(jx):
    for eqn in jx.eqns:
      names[eqn.primitive.name] += 1
      for sub in jax.extend.core.jaxprs_in_params(eqn.params):
        walk(sub)
  walk(jaxpr.jaxpr)
  return names


def test_a_run_is_bit_identical_without_the_workarounds():
  """All off at once (one compile more, not one per switch): every leaf of a rain run
  with merges is the same bytes."""
  reference, state = run_digest()
  assert int(state.stats.merges) > 0 and int(dropsim.live_count(state)) > 5
  before = xla_cpu.configure(unrolled_threefry=False, computed_once=False,
                             one_trip_loops=False, own_kernel=False,
                             blocked_prefix_sums=False, dry_mask_once=False,
                             dynamic_pad=False, dry_tiles=False)
  try:
    assert not any(xla_cpu.settings().values())
    digest, _ = run_digest()
  finally:
    xla_cpu.configure(**dataclasses.asdict(before))
  assert all(xla_cpu.settings().values())
  assert digest == reference


def test_each_switch_changes_the_program():
  on = dict(unrolled_threefry=True, computed_once=True, one_trip_loops=True)
  base = primitives(on)
  jax_prng = {"threefry2x32", "random_bits", "random_fold_in"}
  assert not set(base) & jax_prng and "cond" not in base
  assert set(primitives({**on, "unrolled_threefry": False})) & jax_prng
  on["own_kernel"] = True
  assert "cond" in primitives({**on, "one_trip_loops": False})
  # computed_once is a max-reduction over (words, 0), one per random draw
  assert primitives({**on, "computed_once": False})["reduce_max"] < base["reduce_max"]
  # the particle rankings' cumsums (the float one over a drop's hemispheres stays)
  assert primitives({**on, "blocked_prefix_sums": False})["cumsum"] >= base["cumsum"] + 5
  # erosion's boundary test: the padded dry mask written once (a max over (mask, 0))
  assert primitives({**on, "dry_mask_once": False})["reduce_max"] == base["reduce_max"] - 1
  # smoothing's padded map: a pad instead of an update of a zero grid
  off = primitives({**on, "dynamic_pad": False})
  assert (off["pad"], off["dynamic_update_slice"]) == (base["pad"] + 1,
                                                       base["dynamic_update_slice"] - 1)


@pytest.mark.parametrize("shape", [(1,), (5,), (32,), (33,), (576,), (1025,), (70, 3)])
def test_blocked_prefix_sums_equal_numpy_cumsum_and_nonzero(shape):
  from dropsim import _util
  rng = np.random.default_rng(shape[0])
  x = rng.integers(0, 3, shape).astype(np.int32)
  np.testing.assert_array_equal(np.asarray(_util.prefix_sum(jax.numpy.asarray(x))),
                                np.cumsum(x, axis=0))
  if len(shape) == 1:
    mask = x > 0
    for size in (1, max(1, shape[0] // 3), shape[0]):
      want = np.full(size, -7)
      hits = np.nonzero(mask)[0][:size]
      want[:len(hits)] = hits
      got = _util.first_true(jax.numpy.asarray(mask), size, -7)
      np.testing.assert_array_equal(np.asarray(got), want)


def test_zero_pad1_is_a_zero_pad_and_stays_an_update_under_vmap():
  x = np.random.default_rng(1).random((2, 4, 6)).astype(np.float32)
  got = jax.jit(jax.vmap(xla_cpu.zero_pad1))(jax.numpy.asarray(x))
  np.testing.assert_array_equal(np.asarray(got), np.pad(x, ((0, 0), (1, 1), (1, 1))))
  np.testing.assert_array_equal(np.asarray(xla_cpu.zero_pad1(jax.numpy.asarray(x[0]))),
                                np.pad(x[0], 1))
  # jax's own batching of an update is a scatter over every cell.
  jaxpr = str(jax.make_jaxpr(jax.vmap(xla_cpu.zero_pad1))(jax.numpy.asarray(x)))
  assert "dynamic_update_slice" in jaxpr and "scatter" not in jaxpr
  # Derivatives, also under vmap: those of the pad (d/dx sum(pad(x)^2) = 2 x).
  loss = lambda v: jax.numpy.sum(xla_cpu.zero_pad1(v) ** 2)
  np.testing.assert_allclose(np.asarray(jax.vmap(jax.grad(loss))(jax.numpy.asarray(x))),
                             2 * x, rtol=1e-6)


def test_unknown_or_non_bool_switches_are_refused():
  with pytest.raises(ValueError, match="unknown workaround 'threefry'"):
    xla_cpu.configure(threefry=False)
  with pytest.raises(ValueError, match="computed_once must be True or False"):
    xla_cpu.configure(computed_once=0)


def test_a_frame_is_the_same_without_own_kernel():
  """The render's per-pixel pass in a kernel of its own (a conditional) or inline:
  the same frame to float32 rounding, and the switch does change the program."""
  state = dropsim.init(CONFIG, PARAMS, jax.random.key(1))
  state = dropsim.add_drops(CONFIG, state, [[10.0, 12.0], [20.0, 20.0]], [2e-4, 1e-4])

  def frame_and_conds():
    f = np.asarray(dropsim.render(CONFIG, state))
    jaxpr = jax.make_jaxpr(lambda s: dropsim.render(CONFIG, s))(state)
    return f, str(jaxpr).count("cond[")

  on, conds_on = frame_and_conds()
  before = xla_cpu.configure(own_kernel=False)
  try:
    off, conds_off = frame_and_conds()
  finally:
    xla_cpu.configure(**dataclasses.asdict(before))
  assert conds_on == conds_off + 1
  assert np.ptp(on) > 0.1  # drops are drawn
  np.testing.assert_allclose(on, off, atol=1e-5)
