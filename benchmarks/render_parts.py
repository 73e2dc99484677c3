"""The pieces of the tiled shader (``dropsim.render._shade_tiles``), timed apart on
the listed tiles of a steady 500x500 rain scene, and other ways to write them.

    PYTHONPATH=. python benchmarks/render_parts.py            # blur 0 and 3
    PYTHONPATH=. python benchmarks/render_parts.py --rounds 80

Every piece is its own jitted call on all the scene's listed tiles at once (a
multiple of ``TILES_PER_PASS``), the calls interleaved round after round; medians.
The pieces: the per-pixel terms (``_pixel_terms``), the blend (``_colour``: 4
one-texel gathers per bilinear lookup), the scatter of the shaded tiles into a
frame, the clipped (and uint8) dry frame, the ring maximum, the listing. The
alternatives (benchmarks/README.md, "Render, third round"): the blend with a
bilinear lookup as two gathers of 2 adjacent texels (``pair``) or one gather of
a 2x2 block (``quad``), and with the sharp and defocused backgrounds side by side
in one (rows, cols, 6) image made once (``packed6``). Each alternative's frame
is checked against ``_colour``'s (max |difference| printed).
"""

from __future__ import annotations

import argparse
import functools
import importlib
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import common  # noqa: E402

R = importlib.import_module("dropsim.render")
GATHER = jax.lax.GatherScatterMode.PROMISE_IN_BOUNDS


def _block(image, index, stride, channels, rows):
  """(index.shape + (rows, 2, channels)): ``rows`` rows of 2 adjacent texels from
  the (n, C) image, one gather (rows 2: a 2x2 block of a 2-D image)."""
  n = index.ndim
  if rows == 1:
    dims = jax.lax.GatherDimensionNumbers(offset_dims=(n, n + 1), collapsed_slice_dims=(),
                                          start_index_map=(0,))
    return jax.lax.gather(image, index[..., None], dims, (2, channels), mode=GATHER)[..., None, :, :]
  image2 = image.reshape(-1, stride, image.shape[-1])
  y = index // stride
  at = jnp.stack([y, index - y * stride], -1)
  dims = jax.lax.GatherDimensionNumbers(offset_dims=(n, n + 1, n + 2), collapsed_slice_dims=(),
                                        start_index_map=(0, 1))
  return jax.lax.gather(image2, at, dims, (2, 2, channels), mode=GATHER)


def lerp(how, image, index, fx, fy, stride, channels):
  """``_lerp`` written as ``how``: "pair" (two gathers of 2 texels) or "quad" (one
  gather of 2x2); the same products and sums, so the same floats."""
  if how == "pair":
    top, bottom = (_block(image, i, stride, channels, 1)[..., 0, :, :]
                   for i in (index, index + stride))
  else:
    g = _block(image, index, stride, channels, 2)
    top, bottom = g[..., 0, :, :], g[..., 1, :, :]
  fx, fy = fx[..., None], fy[..., None]
  top = top[..., 0, :] * (1.0 - fx) + top[..., 1, :] * fx
  bottom = bottom[..., 0, :] * (1.0 - fx) + bottom[..., 1, :] * fx
  return top * (1.0 - fy) + bottom * fy


def colour(opts, how, terms, background, defocused, shading, packed=None):
  """``_colour`` with its lookups written as ``how``; ``packed``: background and
  defocused side by side, (rows, cols, 6)."""
  cols, texels = background.shape[1], shading.shape[0]
  background_at, fx, fy, table_at, fu, fv, wet, water = terms[:8]
  if packed is not None:
    both = lerp(how, packed.reshape(-1, 6), background_at, fx, fy, cols, 6)
    seen, blurred = both[..., :3], both[..., 3:]
  else:
    seen = lerp(how, background.reshape(-1, 3), background_at, fx, fy, cols, 3)
    if opts.blur > 0:
      blurred = lerp(how, defocused.reshape(-1, 3), background_at, fx, fy, cols, 3)
  if opts.blur > 0:
    seen = blurred + terms[8][..., None] * (seen - blurred)
  reflected = lerp(how, shading.reshape(-1, 4), table_at, fu, fv, texels, 3)
  wet = wet[..., None]
  tint = 1.0 + wet * (jnp.asarray(opts.tint, jnp.float32) - 1.0)
  return jnp.clip(seen * water[..., None] * tint + wet * reflected, 0.0, 1.0)


def pieces(blur, height, bg, env):
  opts = R.RenderOptions(blur=blur)
  table = R.shading_table(env, blur=blur)
  defocused = jax.device_put(R.blur_background(bg, blur)) if blur else bg
  rows, cols = height.shape
  busy = ~(jnp.maximum(R._ring_max(height, 4, 4), 0.0) == 0)
  listed = np.flatnonzero(np.asarray(busy))
  listed = jnp.asarray(listed[:len(listed) - len(listed) % R.TILES_PER_PASS].astype(np.int32))
  r0, c0 = (listed // (cols // 4)) * 4, (listed % (cols // 4)) * 4
  ring = jnp.arange(-1, 5)
  r = jnp.clip(r0[:, None, None] + ring[None, :, None], 0, rows - 1)
  c = jnp.clip(c0[:, None, None] + ring[None, None, :], 0, cols - 1)
  patch = jnp.maximum(height[r, c], 0.0)

  terms = functools.partial(R._tile_terms, opts, (rows, cols))

  t = jax.block_until_ready(jax.jit(terms)(patch, r0, c0, table))
  at = jnp.stack([r0, c0], -1)
  shaded = R._colour(opts, t, bg, defocused, table)
  out = {
      "terms": (jax.jit(terms), (patch, r0, c0, table)),
      "blend": (jax.jit(lambda t, b, d, s: R._colour(opts, t, b, d, s)), (t, bg, defocused, table)),
      "blend pair": (jax.jit(lambda t, b, d, s: colour(opts, "pair", t, b, d, s)),
                     (t, bg, defocused, table)),
      "blend quad": (jax.jit(lambda t, b, d, s: colour(opts, "quad", t, b, d, s)),
                     (t, bg, defocused, table)),
      "scatter": (jax.jit(R._write_tiles), (jnp.zeros_like(bg), at, shaded)),
      "dry frame": (jax.jit(lambda d: jnp.clip(d, 0.0, 1.0)), (defocused,)),
      "dry frame uint8": (jax.jit(R.to_uint8), (defocused,)),
      "ring max": (jax.jit(lambda h: ~(jnp.maximum(R._ring_max(h, 4, 4), 0.0) == 0)), (height,)),
      "listing": (jax.jit(lambda b: R._listed(b, b.size + R.TILES_PER_PASS)), (busy,)),
  }
  if blur:
    packed = jax.device_put(jnp.concatenate([bg, defocused], -1))
    for how in ("pair", "quad"):
      out[f"blend {how} packed6"] = (
          jax.jit(lambda t, b, d, s, p, how=how: colour(opts, how, t, b, d, s, p)),
          (t, bg, defocused, table, packed))
  return out, len(listed), shaded


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("--size", type=int, default=500)
  ap.add_argument("--drops", type=int, default=250)
  ap.add_argument("--rounds", type=int, default=40)
  args = ap.parse_args(argv)
  scene = common.steady_scene(args.size, args.drops)
  height = jax.device_put(scene.state.height)
  bg = jax.device_put(R.builtin_background("city", args.size, args.size))
  env = jax.device_put(R.builtin_envmap("sky"))
  print(f"render's pieces, {args.size}x{args.size}, steady scene of {args.drops} drops, "
        f"{args.rounds} rounds, on {common.cpu_model()}, load {os.getloadavg()[0]:.1f}")
  for blur in (0.0, 3.0):
    cases, n, shaded = pieces(blur, height, bg, env)
    for fn, a in cases.values():
      jax.block_until_ready(fn(*a))
    wall = {k: [] for k in cases}
    for _ in range(args.rounds):
      for k, (fn, a) in cases.items():
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*a))
        wall[k].append(time.perf_counter() - t0)
    print(f"blur {blur:g}: {n} listed tiles ({n * 16} pixels)")
    for k, (fn, a) in cases.items():
      same = ""
      if k.startswith("blend "):
        same = f"  max |diff| vs blend {float(jnp.max(jnp.abs(fn(*a) - shaded))):.1e}"
      print(f"  {k:22s} median {statistics.median(wall[k]) * 1e3:6.3f} ms (min "
            f"{min(wall[k]) * 1e3:6.3f}){same}")


if __name__ == "__main__":
  main()
