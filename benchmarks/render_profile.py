"""Where a 500x500 frame's time goes, op by op: a ``jax.profiler`` trace of repeated
calls of one version of ``dropsim/render.py``, summed per XLA op.

    PYTHONPATH=. python benchmarks/render_profile.py dropsim/render.py cli_frame
    git show main:dropsim/render.py > /tmp/render_main.py
    PYTHONPATH=. python benchmarks/render_profile.py /tmp/render_main.py frame_shading

Cases as in ``render_ab.py``: ``frame_shading`` (float32, the table passed) and
``cli_frame`` (blur 3, ``render_uint8``, the blurred background and table made
once, copied to the host). Prints ms per call and calls per call of the ops
that took longest (an op inside the tile loop runs once per pass). Ops of a
loop body are also counted inside the loop's own line (``while``), so the lines
overlap; compare an op with the same op of another version.
"""

from __future__ import annotations

import argparse
import collections
import os
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax  # noqa: E402
import numpy as np  # noqa: E402

import common  # noqa: E402
from render_ab import load  # noqa: E402


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("render", help="a render.py")
  ap.add_argument("case", choices=("frame_shading", "cli_frame"))
  ap.add_argument("--calls", type=int, default=30)
  ap.add_argument("--top", type=int, default=25)
  args = ap.parse_args(argv)
  m = load(args.render, "render_profiled")
  scene = common.steady_scene(500, 250)
  config, height = scene.config, jax.device_put(scene.state.height)
  bg = jax.device_put(m.builtin_background("city", 500, 500))
  env = m.builtin_envmap("sky")
  if args.case == "cli_frame":
    d = jax.device_put(m.blur_background(bg, 3.0))
    fn = jax.jit(lambda h, b, d, t: m.render_uint8(config, h, b, defocused=d, shading=t,
                                                    blur=3.0))
    fargs = (height, bg, d, m.shading_table(env, blur=3.0))
  else:
    fn = jax.jit(lambda h, b, t: m.render(config, h, b, shading=t))
    fargs = (height, bg, m.shading_table(env))
  for _ in range(5):
    np.asarray(fn(*fargs))
  with tempfile.TemporaryDirectory() as logdir:
    _, events = common.trace_events(
        lambda: [np.asarray(fn(*fargs)) for _ in range(args.calls)], logdir)
  total, count = collections.Counter(), collections.Counter()
  for e in events:
    if e.get("ph") == "X" and "dur" in e:
      total[e["name"]] += e["dur"]
      count[e["name"]] += 1
  print(f"{args.render} {args.case}, {args.calls} calls, load {os.getloadavg()[0]:.1f}")
  shown = 0
  for name, us in total.most_common():
    if "profiler" in name or "contextlib" in name or "render_profile.py" in name:
      continue
    print(f"  {us / args.calls / 1e3:7.3f} ms  {count[name] / args.calls:5.1f}x  {name[:80]}")
    shown += 1
    if shown == args.top:
      break


if __name__ == "__main__":
  main()
