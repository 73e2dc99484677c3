"""What a generous capacity costs: the step at capacity c and k * c, same drops.

    python benchmarks/capacity.py                        # 500^2, 500 drops, c = 576, 2 c
    python benchmarks/capacity.py --size 256 --drops 200 --factor 4
    python benchmarks/capacity.py --json benchmarks/results/capacity.json

Issue 13 asks that twice the capacity cost at most 20 % more: the per-particle
work should follow the live particles, not the slots a user reserves. Both scenes
are ``common.steady_scene`` (the ``step.py`` scene) with the same drops and seed,
built at each capacity; each is timed as a jitted ``--chunk``-step ``fori_loop``
rollout from its scene state (nothing donated, so every sample starts from the
same state), the two interleaved sample by sample in one process, so that the
machine's drift hits both alike. Prints the median [q25, q75] ms per step of each
and the ratio of the medians and of the q25s.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import common  # noqa: E402  (puts this checkout's dropsim first)
import harness  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402

import dropsim  # noqa: E402


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--size", type=int, default=500, help="grid side, cells")
  ap.add_argument("--drops", type=int, default=500, help="live particles to hold")
  ap.add_argument("--capacity", type=int, default=None,
                  help="the smaller capacity (default: common.capacity_for(drops))")
  ap.add_argument("--factor", type=int, default=2, help="the larger is this x the smaller")
  ap.add_argument("--chunk", type=int, default=20, help="steps per timed rollout")
  ap.add_argument("--rounds", type=int, default=40, help="interleaved samples of each")
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--json", default=None, help="write results to this file")
  args = ap.parse_args(argv)
  if args.factor < 1:
    ap.error(f"--factor must be >= 1, got {args.factor}")

  small = args.capacity or common.capacity_for(args.drops)
  rollouts, live = {}, {}
  for capacity in (small, small * args.factor):
    scene = common.steady_scene(args.size, args.drops, seed=args.seed, capacity=capacity,
                                chunk=args.chunk)
    config, params, state = scene.config, scene.params, scene.state
    fn = jax.jit(lambda p, s, config=config: jax.lax.fori_loop(
        0, args.chunk, lambda i, s: dropsim.step(config, p, s), s))
    compiled = fn.lower(params, state).compile()
    out = compiled(params, state)
    live[capacity] = int(dropsim.live_count(out))
    rollouts[capacity] = (compiled, params, state)
    print(f"capacity {capacity}: compiled; {live[capacity]} live after {args.chunk} steps",
          flush=True)

  samples = {c: [] for c in rollouts}
  for _ in range(args.rounds):
    for c, (compiled, params, state) in rollouts.items():
      t = time.perf_counter()
      jax.block_until_ready(compiled(params, state))
      samples[c].append((time.perf_counter() - t) / args.chunk)
  summary = {c: harness.summarize(s) for c, s in samples.items()}
  for c in rollouts:
    print(f"capacity {c:6d}: step {harness.fmt(summary[c])} ms  (live {live[c]})")
  big = small * args.factor
  ratio = summary[big]["median"] / summary[small]["median"]
  ratio_q25 = float(np.percentile(samples[big], 25) / np.percentile(samples[small], 25))
  print(f"{args.factor} x the capacity costs {ratio:.3f} x (medians), "
        f"{ratio_q25:.3f} x (q25s); load {os.getloadavg()[0]:.1f}")
  harness.write_json(args.json, dict(
      size=args.size, drops=args.drops, capacities=[small, big], chunk=args.chunk,
      rounds=args.rounds, step_ms={str(c): summary[c] for c in rollouts},
      live={str(c): live[c] for c in rollouts}, ratio_median=ratio, ratio_q25=ratio_q25,
      machine=harness.machine_info(), code=harness.code_version()))


if __name__ == "__main__":
  main()
