# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Ensembles: many panes at once
#
# A simulation is a pure function of `(config, params, state)`, so a batch of panes
# is a `jax.vmap`: over PRNG keys (different rain on each pane), over `Params`
# (a parameter sweep), or both. Past one device, the batch axis is laid out over a
# device mesh with `jax.sharding`.
#
# Every cell checks its result with `assert`; `tests/test_notebooks.py` runs this
# notebook with `DROPSIM_NOTEBOOK_SMALL=1`.

# %%
import os
import pathlib

import chex
import jax
import jax.numpy as jnp
import numpy as np

import dropsim
from dropsim import media

SMALL = os.environ.get("DROPSIM_NOTEBOOK_SMALL") == "1"
OUT = pathlib.Path(os.environ.get("DROPSIM_NOTEBOOK_OUT", "dropsim-out/notebooks")) / "ensembles"
OUT.mkdir(parents=True, exist_ok=True)


size = 48 if SMALL else 128
config = dropsim.SimConfig(height=size, width=size, capacity=64 if SMALL else 256)
num_steps = 100 if SMALL else 600
batch = 4

# %% [markdown]
# ## `vmap` over seeds
#
# `jax.vmap(dropsim.init)` over a batch of keys makes a batch of panes: every array
# of the state gains a leading axis. One function runs the whole batch: a vmapped
# `rollout` whose parameters are batched too (each field of shape `(batch,)`), so
# the same compiled function serves a seed ensemble and a parameter sweep.
#
# The last key repeats the first: the same key gives the same run, bit for bit.
#
# (`dropsim.ensemble_rollout` wraps this; its `method="map"` runs the members one
# after another with `lax.map` instead, often faster on CPUs, where a batched
# `lax.cond` has to run both branches.)

# %%
params = dropsim.Params(spawn_rate=300.0)
keys = jax.random.split(jax.random.key(0), batch - 1)
keys = jnp.concatenate([keys, keys[:1]])  # member 3 repeats member 0's key


@jax.jit
def run_batch(batched_params, states):
  def one(p, s):
    return dropsim.rollout(config, p, s, num_steps, dropsim.live_count)
  return jax.vmap(one)(batched_params, states)


states = jax.vmap(dropsim.init, in_axes=(None, None, 0))(config, params, keys)
print("a batch of height maps:", states.height.shape)
final, live = run_batch(dropsim.broadcast_params(params, batch), states)
print("live drops at the end of each run:", np.asarray(live[:, -1]))

member = lambda tree, i: jax.tree.map(lambda x: x[i], tree)
chex.assert_trees_all_equal(member(final, 0), member(final, 3))  # same key, same run
assert not np.array_equal(final.height[0], final.height[1])  # other keys, other rain
assert live.shape == (batch, num_steps)

# %% [markdown]
# ## `vmap` over parameters
#
# `stack_params` stacks several `Params` into one whose fields have shape
# `(batch,)`. Here the rain rate goes from none to heavy; the ledger shows how much
# water fell on each pane.

# %%
rates = [0.0, 100.0, 300.0, 900.0]
sweep = dropsim.stack_params([dropsim.Params(spawn_rate=r) for r in rates])
same_rain = jnp.stack([keys[0]] * batch)
final_sweep, live_sweep = run_batch(sweep, jax.vmap(dropsim.init, in_axes=(None, None, 0))(
    config, params, same_rain))
added = np.asarray(final_sweep.ledger.added)
for r, a, n in zip(rates, added, np.asarray(live_sweep.mean(axis=1))):
  print(f"spawn_rate {r:5.0f}/s: {a * 1e3:6.3f} g of rain, {n:5.1f} live drops on average")
assert added[0] == 0.0 and np.all(np.diff(added) > 0)

# %% [markdown]
# One field at a time works too: `vmap` over gravity with `params.replace`. Gravity
# along a pane tilted by an angle theta from the horizontal is g sin(theta); how far
# does one heavy drop run on panes tilted by 0.5 to 4 degrees?

# %%
tilts = jnp.array([0.5, 1.0, 2.0, 4.0])  # degrees
drop = dropsim.add_drops(config, dropsim.init(config, params, keys[0]),
                         positions=[[size / 2, 2.0]], masses=[1.5e-4])
quiet = params.replace(spawn_rate=0.0)
per_tilt = jax.vmap(lambda t: quiet.replace(gravity=9.81 * jnp.sin(jnp.deg2rad(t))))(tilts)
drops = jax.tree.map(lambda x: jnp.stack([x] * batch), drop)
final_tilt, _ = run_batch(per_tilt, drops)
on_pane = np.asarray(final_tilt.particles.alive[:, 0])
ran = np.where(on_pane, np.asarray(final_tilt.particles.pos[:, 0, 1]) - 2.0, np.inf)
for t, d in zip(np.asarray(tilts), ran):
  print(f"tilt {t:3.1f} deg: " + (f"ran {d:5.1f} cells" if np.isfinite(d) else "ran off the pane"))
assert np.isfinite(ran[0]) and ran[1] > ran[0] and np.all(ran[1:] >= ran[:-1])

# %% [markdown]
# ## Sharding over devices
#
# The batch axis is laid out over a one-dimensional device mesh
# (`jax.make_mesh((n,), ("batch",))`) with a `jax.sharding.NamedSharding`: each
# device holds `batch / n` whole panes, and the members never talk to each other.
# `dropsim.shard_ensemble` places a batch that way and `dropsim.sharded_rollout`
# runs it (a `shard_map` of the vmapped rollout under `jit`). On this machine
# there may be a single device; the code is the same for eight GPUs. (On CPU, try
# `XLA_FLAGS=--xla_force_host_platform_device_count=4` before importing jax.)

# %%
devices = jax.devices()
# Auto axes: XLA propagates the sharding (dropsim.ensemble_mesh() builds the same mesh).
mesh = jax.make_mesh((len(devices),), ("batch",), axis_types=(jax.sharding.AxisType.Auto,))
print("mesh:", dict(mesh.shape), "over", [d.platform for d in devices])
copies = -(-batch // len(devices)) * len(devices) // batch  # a multiple of the devices
sharded_keys = jnp.concatenate([keys] * copies)
sharded = dropsim.shard_ensemble(
    jax.vmap(dropsim.init, in_axes=(None, None, 0))(config, params, sharded_keys), mesh)
print("height maps:", sharded.height.shape, sharded.height.sharding)
assert sharded.height.sharding.is_equivalent_to(
    jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch")), 3)

final_sharded, live_sharded = dropsim.sharded_rollout(config, params, sharded, num_steps,
                                                      dropsim.live_count, mesh=mesh)
for shard in final_sharded.height.addressable_shards:
  print("device", shard.device, "holds panes", shard.index[0])
# The same panes as the vmapped run above: the same keys, the same rain. On one
# device it is the same batched program, so the runs agree exactly; on several, each
# device runs a smaller batch that XLA may compile differently, and float32 rounding
# can flip a discrete choice late in a long run: compare the statistics there.
if len(devices) == 1:
  np.testing.assert_array_equal(np.asarray(live_sharded), np.asarray(live))
  np.testing.assert_allclose(np.asarray(final_sharded.height), np.asarray(final.height),
                             atol=1e-5)
else:
  mean_live = lambda x: float(np.mean(np.asarray(x)))
  assert abs(mean_live(live_sharded[:batch]) - mean_live(live)) <= 0.1 * mean_live(live)

# %% [markdown]
# The four seeds side by side:

# %%
frames = jax.jit(jax.vmap(lambda h: dropsim.render(config, h)))(final.height)
strip = np.concatenate(list(np.asarray(frames)), axis=1)
media.show(media.write_png(OUT / "seeds.png", strip))
assert strip.shape == (size, batch * size, 3)
