"""Throughput and memory of vmapped ensembles of panes.

    python benchmarks/ensemble.py --json benchmarks/results/ensemble.json
    python benchmarks/ensemble.py --devices 2      # sharded over 2 forced CPU devices
    python benchmarks/ensemble.py --methods map    # lax.map only
    python benchmarks/ensemble.py --quick          # smoke test

For each batch size B (default 1, 4, 16, 64) a fresh subprocess builds B panes of
``--size``^2 cells (default 256), each with its own key, its own ``--drops`` scattered
drops and its own Params (rain rate and merge speed-up spread over the members),
settles them, and times a jitted ``dropsim.ensemble_rollout`` of ``--chunk`` steps
(``dropsim.sharded_rollout`` over the devices with ``--devices N``, N forced CPU
devices), for each of ``--methods`` (``vmap``: one batched program; ``map``:
``lax.map``, the members one after another). Reported: pane-steps per second (B x chunk / median rollout time), ms per
step of the whole ensemble, compile time, the ensemble state's size and the
subprocess's peak resident memory (``ru_maxrss``: jax runtime and XLA compiler
included, so it is mostly compile memory at small B; the peak after compiling and
the baseline of a process that has only started jax are given apart).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

BATCHES = (1, 4, 16, 64)


def peak_rss_mib() -> float:
  return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def current_rss_mib() -> float:
  with open("/proc/self/status") as f:
    for line in f:
      if line.startswith("VmRSS:"):
        return int(line.split()[1]) / 1024.0
  return float("nan")


def worker(args) -> dict:
  import jax
  if args.devices > 1:
    jax.config.update("jax_num_cpu_devices", args.devices)
  import jax.numpy as jnp
  import numpy as np

  import common
  import dropsim

  base_rss = peak_rss_mib()
  b = args.batch
  config = common.bench_config(args.size, args.drops)
  params = dropsim.stack_params([
      dropsim.Params(spawn_rate=float(r), mu=float(m))
      for r, m in zip(np.linspace(50.0, 200.0, b), np.linspace(1.1, 1.5, b))])
  keys = jax.random.split(jax.random.key(args.seed), b)
  rng = np.random.default_rng(args.seed)
  pos = np.stack([common.scattered_positions(config, rng, args.drops) for _ in range(b)])
  mass = np.stack([common.rain_masses(dropsim.Params(), rng, args.drops) for _ in range(b)])
  states = dropsim.init_ensemble(config, params, keys)
  states = jax.jit(jax.vmap(lambda s, p, m: dropsim.add_drops(config, s, p, m)))(
      states, pos, mass)

  if args.devices > 1:
    mesh = dropsim.ensemble_mesh()
    states = dropsim.shard_ensemble(states, mesh)
    params = dropsim.shard_ensemble(dropsim.broadcast_params(params, b), mesh)
    run = lambda params, states: dropsim.sharded_rollout(config, params, states, args.chunk,
                                                         mesh=mesh, method=args.method)[0]
    t0 = time.perf_counter()
    jax.block_until_ready(run(params, states))
    ctime = dict(total_s=time.perf_counter() - t0, note="first call: compile + one rollout")
  else:
    roll = lambda params, states: dropsim.ensemble_rollout(config, params, states,
                                                           args.chunk, method=args.method)[0]
    run, ctime = common.compile_timed(roll, params, states, donate_argnums=1)
  rss_compiled = peak_rss_mib()
  for _ in range(args.settle):
    states = run(params, states)
  states = jax.block_until_ready(states)
  live = np.asarray(jax.vmap(dropsim.live_count)(states))
  times = common.time_calls(run, params, states, repeats=args.repeats, warmup=1,
                            donated=() if args.devices > 1 else (1,),
                            min_seconds=args.seconds)
  ms = common.summarize(times)
  state_mib = sum(x.nbytes for x in jax.tree.leaves(states)) / 2**20
  mem_stats = jax.devices()[0].memory_stats()
  return dict(batch=b, method=args.method, size=args.size, drops=args.drops, capacity=config.capacity,
              chunk=args.chunk, devices=jax.device_count(), rollout_ms=ms,
              ensemble_step_ms=ms["median"] / args.chunk,
              pane_steps_per_s=b * args.chunk / (ms["median"] / 1e3),
              pane_steps_per_s_iqr=[b * args.chunk / (ms["q75"] / 1e3),
                                    b * args.chunk / (ms["q25"] / 1e3)],
              compile=ctime, live_per_pane=dict(min=int(live.min()), mean=float(live.mean()),
                                                max=int(live.max())),
              state_mib=state_mib, baseline_rss_mib=base_rss, peak_rss_mib=peak_rss_mib(),
              rss_after_compile_mib=rss_compiled, rss_end_mib=current_rss_mib(),
              device_memory_stats=mem_stats)


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__,
                               formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--batches", type=int, nargs="+", default=list(BATCHES))
  ap.add_argument("--size", type=int, default=256)
  ap.add_argument("--drops", type=int, default=100, help="drops per pane")
  ap.add_argument("--chunk", type=int, default=10, help="steps per timed rollout")
  ap.add_argument("--settle", type=int, default=2, help="untimed rollouts first")
  ap.add_argument("--repeats", type=int, default=5)
  ap.add_argument("--seconds", type=float, default=3.0)
  ap.add_argument("--devices", type=int, default=1,
                  help="force this many CPU devices and shard the batch over them")
  ap.add_argument("--methods", nargs="+", default=["vmap", "map"], choices=["vmap", "map"],
                  help="ensemble_rollout methods to time (vmap: one batched program; "
                       "map: lax.map, members one after another)")
  ap.add_argument("--method", default="vmap", help=argparse.SUPPRESS)
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--quick", action="store_true")
  ap.add_argument("--json", default=None)
  ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
  ap.add_argument("--batch", type=int, default=1, help=argparse.SUPPRESS)
  args = ap.parse_args(argv)
  if args.worker:
    print("RESULT " + json.dumps(worker(args)), flush=True)
    return
  if args.quick:
    args.batches, args.size, args.drops = [1, 4], 48, 10
    args.chunk, args.settle, args.repeats, args.seconds = 3, 1, 3, 0.0

  import common
  results = []
  print(f"{args.size}^2 panes, {args.drops} drops each, {args.chunk}-step rollouts, "
        f"{args.devices} device(s):")
  for method in args.methods:
    for b in args.batches:
      if b % args.devices:
        print(f"  B={b}: skipped, not a multiple of {args.devices} devices")
        continue
      cmd = [sys.executable, os.path.abspath(__file__), "--worker", "--batch", str(b),
             "--method", method, "--size", str(args.size), "--drops", str(args.drops),
             "--chunk", str(args.chunk), "--settle", str(args.settle),
             "--repeats", str(args.repeats), "--seconds", str(args.seconds),
             "--devices", str(args.devices), "--seed", str(args.seed)]
      env = dict(os.environ)
      env.pop("XLA_FLAGS", None)
      proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
      line = [l for l in proc.stdout.splitlines() if l.startswith("RESULT ")]
      if proc.returncode or not line:
        raise SystemExit(f"worker B={b} failed:\n{proc.stdout}\n{proc.stderr[-3000:]}")
      r = json.loads(line[0][len("RESULT "):])
      results.append(r)
      print(f"  {method:4s} B={b:3d}: {r['pane_steps_per_s']:9.1f} pane-steps/s "
            f"[{r['pane_steps_per_s_iqr'][0]:.1f}, {r['pane_steps_per_s_iqr'][1]:.1f}], "
            f"ensemble step {r['ensemble_step_ms']:.2f} ms, compile "
            f"{r['compile']['total_s']:.1f} s, state {r['state_mib']:.1f} MiB, peak RSS "
            f"{r['peak_rss_mib']:.0f} MiB (jax started {r['baseline_rss_mib']:.0f}, compiled "
            f"{r['rss_after_compile_mib']:.0f}, end {r['rss_end_mib']:.0f})",
            flush=True)

  print("\n| method | B | pane-steps/s (median [IQR]) | ms per ensemble step | compile s | "
        "state MiB | peak RSS MiB (after compile) |")
  print("|---|---|---|---|---|---|---|")
  for r in results:
    lo, hi = r["pane_steps_per_s_iqr"]
    print(f"| {r['method']} | {r['batch']} | {r['pane_steps_per_s']:.0f} [{lo:.0f}-{hi:.0f}] | "
          f"{r['ensemble_step_ms']:.2f} | {r['compile']['total_s']:.1f} | "
          f"{r['state_mib']:.1f} | {r['peak_rss_mib']:.0f} ({r['rss_after_compile_mib']:.0f}) |")
  common.write_json(args.json, dict(benchmark="ensemble", results=results,
                                    devices=args.devices))


if __name__ == "__main__":
  main()
