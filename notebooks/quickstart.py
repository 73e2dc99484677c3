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
# # dropsim quickstart
#
# Water drops and flows on a glass pane (Chen, Chen & Wong 2013), simulated and
# rendered in JAX. This notebook makes a pane, places drops by hand, advances it one
# step and a thousand steps, writes a video and renders the last frame.
#
# Every cell checks what it shows with `assert`, so running the notebook is also a
# test (`tests/test_notebooks.py` runs it with `DROPSIM_NOTEBOOK_SMALL=1`, on a
# smaller pane). Images go to `DROPSIM_NOTEBOOK_OUT` (default
# `dropsim-out/notebooks/`).

# %%
import os
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

import dropsim
from dropsim import media

SMALL = os.environ.get("DROPSIM_NOTEBOOK_SMALL") == "1"
OUT = pathlib.Path(os.environ.get("DROPSIM_NOTEBOOK_OUT", "dropsim-out/notebooks")) / "quickstart"
OUT.mkdir(parents=True, exist_ok=True)

# %% [markdown]
# ## Three kinds of data
#
# * `SimConfig` is **static**: it fixes every array shape (grid size, particle
#   capacity) and every Python branch, so a jitted step compiles once per config.
# * `Params` holds the **physical constants** as float32 arrays, in SI units: you can
#   `vmap` over them and differentiate with respect to them.
# * `State` is the evolving pytree: fixed-capacity particle arrays with an `alive`
#   mask, the height map H, the ID map, the affinity map, the PRNG key.
#
# On the pane, lengths are in **cells** of `config.cell_size` metres (1 mm by
# default); `pos[:, 1]` points down the pane, along gravity.

# %%
size = 64 if SMALL else 192
config = dropsim.SimConfig(height=size, width=size, capacity=128 if SMALL else 512)
params = dropsim.Params(spawn_rate=300.0)  # about 300 new drops per second on the pane
state = dropsim.init(config, params, jax.random.key(0))

print("height map", state.height.shape, state.height.dtype, "(cells)")
print("particles ", state.particles.pos.shape, "positions (cells),", config.capacity, "slots")
print("m_static  ", float(params.m_static) * 1e6, "mg: heavier drops run, lighter ones rest")
assert int(dropsim.live_count(state)) == 0 and float(jnp.max(state.height)) == 0.0

# %% [markdown]
# ## Place drops and take one step
#
# `add_drops` writes drops into free slots (masses in kg). A drop heavier than
# `m_static` accelerates down the pane; a lighter one rests.

# %%
heavy, light = 2.5e-4, 3e-5  # kg
state = dropsim.add_drops(config, state, positions=[[size / 2, 8.0], [size / 5, size / 2]],
                          masses=[heavy, light])
step = jax.jit(dropsim.step, static_argnums=0)
after = step(config, params, state)

p0, p1 = state.particles, after.particles
print("heavy drop:", np.asarray(p0.pos[0]), "->", np.asarray(p1.pos[0]), "cells")
print("speed after one step:", float(jnp.linalg.norm(p1.vel[0])), "cells/s")
assert float(p1.pos[0, 1]) > float(p0.pos[0, 1])  # it moved down the pane
assert float(jnp.max(after.height)) > 0  # and both drops are in the height map
assert int(after.ids[int(p0.pos[1, 1]), int(p0.pos[1, 0])]) == 1  # slot 1 owns its cell

# %% [markdown]
# ## A rollout, written as a video
#
# `rollout` is a `lax.scan` over steps. `observe` picks what to keep from each step
# (here the number of live drops and the water on the pane); `config`, `num_steps`
# and `observe` are static. Random streams depend only on the step counter, so
# `rollout(n)` then `rollout(m)` is exactly `rollout(n + m)`: a video is a loop of
# short rollouts, each followed by a rendered frame, streamed to a GIF (MP4 needs
# the `video` extra, `pip install "dropsim[video]"`).
#
# `render` shades the height map: normals from central differences (§7), the
# background refracted through the drops, an environment map reflected with a
# Fresnel term.

# %%
def observe(s):
  return dropsim.live_count(s), dropsim.total_mass(s)


run = jax.jit(dropsim.rollout, static_argnums=(0, 3, 4))
scale = 2
render_frame = jax.jit(lambda height: dropsim.render(config, height, scale=scale))

steps_per_frame = 5
num_frames = 40 if SMALL else 200
state, live = after, []
video_path = OUT / "rain.gif"
with media.open_video(video_path, "gif", fps=25) as video:
  for _ in range(num_frames):
    state, (live_now, water) = run(config, params, state, steps_per_frame, observe)
    live.append(live_now)
    video.append(np.asarray(render_frame(state.height)))
live = np.concatenate(live)
media.show(video_path)

num_steps = steps_per_frame * num_frames
ledger, stats = state.ledger, state.stats
print(f"{num_steps} steps = {num_steps * float(params.dt):.1f} s of rain")
print("live drops at the end:", int(live[-1]), " merges:", int(stats.merges),
      " residual droplets:", int(stats.residuals))
print(f"mass added {float(ledger.added) * 1e3:.3f} g = on the pane "
      f"{float(dropsim.total_mass(state)) * 1e3:.3f} g + ran off "
      f"{float(ledger.left) * 1e3:.3f} g + refused {float(ledger.refused) * 1e3:.3f} g")
balance = float(dropsim.total_mass(state) + ledger.left + ledger.refused)
assert abs(balance - float(ledger.added)) <= 1e-4 * float(ledger.added)  # mass is conserved
assert int(stats.merges) > 0 and int(live[-1]) > 0
assert live.shape == (num_steps,) and int(state.step) == 1 + num_steps
assert media.count_frames(video_path) == num_frames

# %% [markdown]
# ## The last frame, its normal map, and a dry pane
#
# Where the pane is dry the frame is the background exactly (the built-in `"city"`
# unless you pass `background=`).

# %%
frame = render_frame(state.height)
media.show(media.write_png(OUT / "final.png", frame))
normals = dropsim.normal_map(config, state.height)  # (H, W, 3) unit vectors
media.show(media.write_png(OUT / "normals.png", (normals + 1.0) / 2.0))

assert frame.shape == (size * scale, size * scale, 3)
assert 0.0 <= float(frame.min()) and float(frame.max()) <= 1.0
assert np.allclose(np.linalg.norm(np.asarray(normals), axis=-1), 1.0, atol=1e-5)
dry = render_frame(jnp.zeros((size, size), jnp.float32))
background = media.load_image("city", (size * scale, size * scale))
np.testing.assert_array_equal(np.asarray(dry), background)
