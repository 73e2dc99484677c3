"""dropsim's unrolled threefry (dropsim._util) against jax.random, bit for bit.

The random stages draw through ``_util.stage_key`` and ``_util.random_words``,
written out in jnp ops so XLA fuses them (jax's CPU lowering is a rolled loop).
They must stay exactly ``jax.random.fold_in`` and ``jax.random.bits``: a seeded run
is defined by them.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dropsim import _util


@pytest.mark.parametrize("seed", [0, 1, 2**31 + 7, 2**32 - 1])
def test_stage_key_is_two_fold_ins(seed):
  key = jax.random.key_data(jax.random.key(seed))
  for step in (0, 1, 77, 2**31 - 1):
    for stream in (_util.RAIN, _util.DIRECTION, _util.RESIDUAL, _util.SHAPES):
      want = jax.random.fold_in(jax.random.fold_in(key, step), stream)
      got = _util.stage_key(key, jnp.int32(step), stream)
      np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("shape", [(1,), (7,), (5, 8), (3, 577), (2, 3, 4)])
def test_random_words_are_jax_random_bits(shape):
  key = jax.random.key_data(jax.random.key(123))
  want = jax.random.bits(key, shape, jnp.uint32)
  np.testing.assert_array_equal(_util.random_words(key, shape), want)
  jitted = jax.jit(_util.random_words, static_argnums=1)
  np.testing.assert_array_equal(jitted(key, shape), want)


@pytest.mark.parametrize("shape", [(1,), (5, 8), (3, 64), (48, 40)])
def test_uniform_and_normal_are_jax_randoms(shape):
  """init's affinity draws (``_util.uniform``, ``_util.normal``) are jax.random's,
  bit for bit, over many keys: a seeded pane's affinity map is defined by them."""
  view = lambda x: np.asarray(x).view(np.uint32)
  for seed in range(8):
    key = jax.random.key_data(jax.random.key(seed))
    np.testing.assert_array_equal(view(_util.uniform(key, shape)),
                                  view(jax.random.uniform(key, shape, jnp.float32)))
    np.testing.assert_array_equal(view(_util.normal(key, shape)),
                                  view(jax.random.normal(key, shape, jnp.float32)))
  got = jax.jit(_util.uniform, static_argnums=(1, 2, 3))(key, shape, -2.0, 3.0)
  np.testing.assert_array_equal(view(got), view(jax.random.uniform(key, shape, jnp.float32,
                                                                   -2.0, 3.0)))


def test_batched_keys_under_vmap():
  keys = jax.random.key_data(jax.random.split(jax.random.key(3), 4))
  got = jax.vmap(lambda k: _util.random_words(_util.stage_key(k, 5, 1), (9,)))(keys)
  want = jax.vmap(lambda k: jax.random.bits(
      jax.random.fold_in(jax.random.fold_in(k, 5), 1), (9,), jnp.uint32))(keys)
  np.testing.assert_array_equal(got, want)


def test_words_are_uniform():
  # A broken round (a wrong rotation) would still be deterministic; check the bits.
  words = np.asarray(_util.random_words(jax.random.key_data(jax.random.key(9)), (20000,)))
  bits = (words[:, None] >> np.arange(32, dtype=np.uint32)) & 1
  assert np.all(np.abs(bits.mean(axis=0) - 0.5) < 0.02)
