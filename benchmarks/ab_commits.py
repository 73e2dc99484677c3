"""Steps of two or more commits timed in ONE process, interleaved sample by sample.

    python benchmarks/ab_commits.py 6ef15f1 HEAD                  # ~2 min
    python benchmarks/ab_commits.py 6ef15f1 HEAD . --rounds 60 --json out.json

Each revision (a git revision, or ``.`` for the working tree) is exported with
``git archive`` into a temporary folder, and its ``dropsim`` package and
``benchmarks/*.py`` modules are renamed (``dropsim`` -> ``dropsim_r0`` and so on,
imports rewritten), so that all of them load side by side. Each builds its own
``steady_scene`` (the ``step.py`` scene) with its own code, compiles a jitted
``fori_loop`` of 20 steps from it, and the rounds call every revision once in
turn, each round starting at the next one (so each takes every place alike): all
see the same phases of this machine, which drifts by up to 2x within minutes
(separate processes disagreed by up to 15 % at the same code). Prints the median,
q25 and min ms per step of each and its ratio to the first.
"""

from __future__ import annotations

import argparse
import importlib
import os
import re
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
sys.path.insert(0, HERE)

import harness  # noqa: E402  (this checkout's: machine info, summaries, JSON)


def export(rev: str, label: str, into: str) -> str:
  """The revision's dropsim and benchmark modules under ``into``/``label``, renamed."""
  root = os.path.join(into, label)
  os.makedirs(root)
  if rev == ".":
    subprocess.run(["cp", "-r", os.path.join(REPO, "dropsim"), root], check=True)
    subprocess.run(["cp", "-r", HERE, os.path.join(root, "benchmarks")], check=True)
  else:
    tar = subprocess.run(["git", "-C", REPO, "archive", rev, "dropsim", "benchmarks"],
                         check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", root], input=tar, check=True)
  bench = os.path.join(root, "benchmarks")
  modules = sorted(f[:-3] for f in os.listdir(bench) if f.endswith(".py"))
  package = f"dropsim_{label}"
  os.rename(os.path.join(root, "dropsim"), os.path.join(root, package))
  rules = [(r"\bfrom dropsim\b", f"from {package}"),
           (r"\bimport dropsim\b(?!_)", f"import {package} as dropsim")]
  for m in modules:
    rules += [(rf"^(\s*)import {m}\b", rf"\1import {m}_{label} as {m}"),
              (rf"^(\s*)from {m} import", rf"\1from {m}_{label} import")]
  files = [os.path.join(dp, f) for dp, _, fs in os.walk(root) for f in fs if f.endswith(".py")]
  for path in files:
    with open(path) as fh:
      text = fh.read()
    for pattern, repl in rules:
      text = re.sub(pattern, repl, text, flags=re.MULTILINE)
    name = os.path.basename(path)[:-3]
    if os.path.dirname(path) == bench:
      path = os.path.join(bench, f"{name}_{label}.py")
      os.remove(os.path.join(bench, name + ".py"))
    with open(path, "w") as fh:
      fh.write(text)
  return root


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("revs", nargs="+", help="git revisions; '.' is the working tree")
  ap.add_argument("--rounds", type=int, default=40)
  ap.add_argument("--size", type=int, default=500)
  ap.add_argument("--drops", type=int, default=500)
  ap.add_argument("--capacity", type=int, default=None)
  ap.add_argument("--steps", type=int, default=20, help="steps per sample")
  ap.add_argument("--json", default=None)
  a = ap.parse_args(argv)
  if a.rounds < 1 or a.steps < 1:
    ap.error("--rounds and --steps must be >= 1")
  tmp = tempfile.mkdtemp(prefix="ab_commits.")
  import jax
  runs = {}
  for i, rev in enumerate(a.revs):
    label = f"r{i}"
    root = export(rev, label, tmp)
    sys.path.insert(0, root)
    sys.path.insert(0, os.path.join(root, "benchmarks"))
    mod = importlib.import_module(f"dropsim_{label}")
    common = importlib.import_module(f"common_{label}")
    scene = common.steady_scene(a.size, a.drops, seed=0, capacity=a.capacity)
    cfg, p, s0 = scene.config, scene.params, scene.state
    n = a.steps
    t = time.perf_counter()
    f = jax.jit(lambda p, s, mod=mod, cfg=cfg: jax.lax.fori_loop(
        0, n, lambda _, s: mod.step(cfg, p, s), s)).lower(p, s0).compile()
    jax.block_until_ready(f(p, s0))
    print(f"{rev} ({label}): compiled in {time.perf_counter() - t:.1f} s, "
          f"{int(mod.live_count(s0))} drops, capacity {cfg.capacity}", flush=True)
    runs[rev] = (f, p, s0)
  times = {rev: [] for rev in runs}
  order = list(runs)
  for r in range(a.rounds):
    # Each round starts at the next revision, so every one takes every place in the
    # round equally often: in a fixed order the last of three identical revisions
    # measured ~5 % slower (a89ddfe 2b851c4 HEAD, the same step: 1.000 / 0.992 / 1.050 x).
    k = r % len(order)
    for rev in order[k:] + order[:k]:
      f, p, s0 = runs[rev]
      t = time.perf_counter()
      jax.block_until_ready(f(p, s0))
      times[rev].append((time.perf_counter() - t) / a.steps * 1e3)
  summary = {rev: harness.summarize(ts, scale=1.0) for rev, ts in times.items()}
  first = summary[a.revs[0]]["median"]
  print(f"{a.size}^2, {a.drops} drops, {a.rounds} interleaved rounds of {a.steps} steps, "
        f"load {os.getloadavg()[0]:.1f}")
  for rev, s in summary.items():
    s["ratio"] = s["median"] / first
    print(f"  {rev:12s} median {s['median']:.3f}  q25 {s['q25']:.3f}  "
          f"min {s['min']:.3f} ms   {s['ratio']:.3f} x")
  harness.write_json(a.json, dict(
      size=a.size, drops=a.drops, capacity=a.capacity, rounds=a.rounds, steps=a.steps,
      step_ms=summary, machine=harness.machine_info(), code=harness.code_version()))


if __name__ == "__main__":
  main()
