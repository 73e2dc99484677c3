"""Render time of one frame (§7: "approximately 3 ms for rendering", GTX 670, 500x500).

    python benchmarks/render.py                       # 500x500, steady rain scene
    python benchmarks/render.py --json benchmarks/results/render.json
    python benchmarks/render.py --synthetic --quick   # smoke test: no simulation

The height map is a steady scene of ``--drops`` live drops with trails and
residual droplets (``common.steady_scene``), or with ``--synthetic`` a pane of
random hemispheres. Timed, each as one jitted call on that height map, compile
time apart (``common.compile_timed``), median and quartiles of many repeats:

* ``frame``: ``dropsim.render`` at scale 1 with the default options (the paper's
  case: normal map, envmap + Fresnel, refraction), float32 RGB, the envmap passed
  (its shading table built in the call);
* ``frame_shading``: the same with the shading table made once and passed
  (``shading=``), as a video's frames share it;
* ``frame_blur``: the same with the out-of-focus background (``blur``), the
  blurred background computed once and passed as ``defocused`` (as the CLI does);
* ``frame_blur_inline``: ``blur`` with the blur recomputed inside the call;
* ``cli_frame``: what ``dropsim run`` does per frame: ``blur`` 3, the blurred
  background and the shading table made once, uint8 (``render_uint8``), copied
  to the host.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import common  # noqa: E402
import dropsim  # noqa: E402

R = importlib.import_module("dropsim.render")  # the module (dropsim.render is the function)
PAPER_MS = 3.0


def synthetic_height(size: int, num_drops: int, seed: int = 0) -> jax.Array:
  rng = np.random.default_rng(seed)
  y, x = np.mgrid[0:size, 0:size].astype(np.float32)
  h = np.zeros((size, size), np.float32)
  for cx, cy, r in zip(rng.uniform(0, size, num_drops), rng.uniform(0, size, num_drops),
                       rng.uniform(1.5, 5.0, num_drops)):
    lo, hi = int(max(cy - r - 1, 0)), int(min(cy + r + 2, size))
    le, ri = int(max(cx - r - 1, 0)), int(min(cx + r + 2, size))
    q = r * r - (x[lo:hi, le:ri] - cx) ** 2 - (y[lo:hi, le:ri] - cy) ** 2
    h[lo:hi, le:ri] = np.maximum(h[lo:hi, le:ri], np.sqrt(np.maximum(q, 0)))
  return jnp.asarray(h)


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("--size", type=int, default=500, help="grid and frame side (cells = px)")
  ap.add_argument("--drops", type=int, default=250, help="live drops in the scene")
  ap.add_argument("--synthetic", action="store_true", help="random hemispheres, no sim")
  ap.add_argument("--repeats", type=int, default=50)
  ap.add_argument("--min-seconds", type=float, default=2.0,
                  help="repeat each case until its timed calls add up to this")
  ap.add_argument("--quick", action="store_true", help="few repeats (smoke test)")
  ap.add_argument("--json", help="write the results here")
  args = ap.parse_args(argv)
  if args.quick:
    args.repeats, args.min_seconds = 5, 0.0

  size = args.size
  config = dropsim.SimConfig(height=size, width=size, capacity=common.capacity_for(args.drops))
  if args.synthetic:
    height, scene = synthetic_height(size, args.drops), "synthetic hemispheres"
  else:
    s = common.steady_scene(size, args.drops)
    config, height = s.config, s.state.height
    scene = f"steady rain scene, {args.drops} drops"
  height = jax.device_put(height)
  bg = jax.device_put(R.builtin_background("city", size, size))
  env = jax.device_put(R.builtin_envmap("sky"))
  defocused = jax.device_put(R.blur_background(bg, 3.0))
  shading = R.shading_table(env)
  shading_blur = R.shading_table(env, blur=3.0)

  cases = {
      "frame": (lambda h, b, e: dropsim.render(config, h, b, e), (height, bg, env)),
      "frame_shading": (lambda h, b, t: dropsim.render(config, h, b, shading=t),
                        (height, bg, shading)),
      "frame_blur": (lambda h, b, e, d: dropsim.render(config, h, b, e, defocused=d, blur=3.0),
                     (height, bg, env, defocused)),
      "frame_blur_inline": (lambda h, b, e: dropsim.render(config, h, b, e, blur=3.0),
                            (height, bg, env)),
  }
  results = {}
  for name, (fn, fargs) in cases.items():
    jitted, ctime = common.compile_timed(fn, *fargs)
    times = common.time_calls(jitted, *fargs, repeats=args.repeats,
                              min_seconds=args.min_seconds)
    results[name] = dict(ms=common.summarize(times), compile=ctime)

  cli_frame = jax.jit(lambda h, b, d, t: R.render_uint8(config, h, b, defocused=d, shading=t,
                                                       blur=3.0))
  jax.block_until_ready(cli_frame(height, bg, defocused, shading_blur))
  times = common.time_calls(lambda *a: np.asarray(cli_frame(*a)), height, bg, defocused,
                            shading_blur, repeats=args.repeats, min_seconds=args.min_seconds)
  results["cli_frame"] = dict(ms=common.summarize(times))

  print(f"render, {size}x{size} frame, {scene}, on {common.cpu_model()}")
  for name, r in results.items():
    extra = f"  (compile {r['compile']['total_s']:.1f} s)" if "compile" in r else ""
    print(f"  {name:18s} {common.fmt(r['ms'], 2)} ms{extra}")
  print(f"  paper: ~{PAPER_MS:g} ms on a GTX 670 GPU (GLSL)")
  common.write_json(args.json, dict(benchmark="render", size=size, scene=scene,
                                    drops=args.drops, paper_ms=PAPER_MS, results=results,
                                    jax_version=jax.__version__,
                                    device=jax.devices()[0].device_kind,
                                    code=common.code_version()))


if __name__ == "__main__":
  main()
