"""Shared test set-up: strict dtype promotion, small configs, keys."""

import jax
import pytest

import dropsim

jax.config.update("jax_numpy_dtype_promotion", "strict")


@pytest.fixture
def key():
  return jax.random.key(0)


@pytest.fixture
def small_config():
  return dropsim.SimConfig(height=48, width=40, capacity=64)


@pytest.fixture
def params():
  return dropsim.Params()


def dry_state(config, params=None, seed=0):
  """An empty pane (rain off unless params say otherwise)."""
  return dropsim.init(config, params or dropsim.Params(), jax.random.key(seed))
