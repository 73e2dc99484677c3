"""Interleaved A/B of two versions of ``dropsim/render.py`` on one height map.

    git show main:dropsim/render.py > /tmp/render_main.py
    PYTHONPATH=. python benchmarks/render_ab.py /tmp/render_main.py dropsim/render.py

Each file is loaded as its own module (they share the rest of the checkout on
``PYTHONPATH``: ``types``, ``ranges``, ``scenery``). The cases, jitted, on a steady
500x500 rain scene (``common.steady_scene``, 250 drops), are called in turn, round
after round, so that the load of a shared machine falls on both versions alike;
wall-clock and CPU time (``time.process_time``, both threads) are reported as
medians. Per version:

* ``frame``: ``render(config, h, background, envmap)``, float32 (a version with
  ``shading_table`` builds the table in the call);
* ``frame_shading``: the same with the table made once and passed (``shading=``);
  a version without tables repeats ``frame``;
* ``cli_frame``: what ``dropsim run`` does per frame: ``blur`` 3, the blurred
  background (and table) made once, uint8 (``render_uint8`` where the version has
  it, else ``to_uint8(render(...))``), copied to the host.

It also prints the mean absolute difference of the two uint8 frames, in levels.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax  # noqa: E402
import numpy as np  # noqa: E402

import common  # noqa: E402


def load(path: str, name: str):
  spec = importlib.util.spec_from_file_location(name, path)
  module = importlib.util.module_from_spec(spec)
  sys.modules[name] = module  # dataclasses look their module up
  spec.loader.exec_module(module)
  return module


def cases(m, config, height, bg, env):
  d = jax.device_put(m.blur_background(bg, 3.0))
  table = getattr(m, "shading_table", None)
  frame = jax.jit(lambda h, b, e: m.render(config, h, b, e))
  if table is None:
    cli = jax.jit(lambda h, b, e, d: m.to_uint8(m.render(config, h, b, e, defocused=d, blur=3.0)))
    return {"frame": (frame, (height, bg, env)), "frame_shading": (frame, (height, bg, env)),
            "cli_frame": (cli, (height, bg, env, d))}
  shaded = jax.jit(lambda h, b, t: m.render(config, h, b, shading=t))
  if hasattr(m, "render_uint8"):  # what dropsim run calls
    cli = jax.jit(lambda h, b, d, t: m.render_uint8(config, h, b, defocused=d, shading=t,
                                                    blur=3.0))
  else:
    cli = jax.jit(lambda h, b, d, t: m.to_uint8(m.render(config, h, b, defocused=d, shading=t,
                                                         blur=3.0)))
  return {"frame": (frame, (height, bg, env)),
          "frame_shading": (shaded, (height, bg, table(env))),
          "cli_frame": (cli, (height, bg, d, table(env, blur=3.0)))}


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("a", help="render.py of version A")
  ap.add_argument("b", help="render.py of version B")
  ap.add_argument("--size", type=int, default=500)
  ap.add_argument("--drops", type=int, default=250)
  ap.add_argument("--rounds", type=int, default=40)
  args = ap.parse_args(argv)
  a, b = load(args.a, "render_a"), load(args.b, "render_b")
  scene = common.steady_scene(args.size, args.drops)
  config, height = scene.config, jax.device_put(scene.state.height)
  bg = jax.device_put(a.builtin_background("city", args.size, args.size))
  env = jax.device_put(a.builtin_envmap("sky"))
  runs = {}
  for tag, m in (("A", a), ("B", b)):
    for name, (fn, fargs) in cases(m, config, height, bg, env).items():
      runs[f"{tag} {name}"] = (fn, fargs)
  for fn, fargs in runs.values():
    for _ in range(3):
      np.asarray(fn(*fargs))
  wall = {k: [] for k in runs}
  cpu = {k: [] for k in runs}
  for _ in range(args.rounds):
    for k, (fn, fargs) in runs.items():
      c0, t0 = time.process_time(), time.perf_counter()
      np.asarray(fn(*fargs)) if k.endswith("cli_frame") else jax.block_until_ready(fn(*fargs))
      wall[k].append(time.perf_counter() - t0)
      cpu[k].append(time.process_time() - c0)
  frames = [np.asarray(runs[f"{t} cli_frame"][0](*runs[f"{t} cli_frame"][1])).astype(int)
            for t in "AB"]
  diff = np.abs(frames[0] - frames[1])
  print(f"render A/B, {args.size}x{args.size}, steady scene of {args.drops} drops, "
        f"{args.rounds} rounds, on {common.cpu_model()}, load {os.getloadavg()[0]:.1f}")
  print(f"  A: {args.a}\n  B: {args.b}")
  for k in runs:
    print(f"  {k:16s} median {statistics.median(wall[k]) * 1e3:7.2f} ms (min "
          f"{min(wall[k]) * 1e3:6.2f}), CPU {statistics.median(cpu[k]) * 1e3:7.2f} ms")
  print(f"  cli_frame uint8 A vs B: mean |diff| {diff.mean():.4f} levels, max {diff.max()}")


if __name__ == "__main__":
  main()
