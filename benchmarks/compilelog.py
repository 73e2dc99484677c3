"""Where the test suite's time goes: every XLA compile, per test (a pytest plugin).

    PYTHONPATH=benchmarks COMPILELOG_DIR=/tmp/clog python -m pytest -p compilelog
    python benchmarks/compilelog.py /tmp/clog            # the summary

As a plugin (``-p compilelog``, loaded by every xdist worker too) it wraps jax's
``compile_or_get_cached`` (private: ``jax._src.compiler``, jax 0.10) and appends one
JSON line per call to ``COMPILELOG_DIR/log-<pid>.jsonl``: the test that was running,
the jitted function's module name (``jit__eager_steps``, ``jit__rollout``, ...), and
the wall and main-thread CPU seconds. A persistent-cache hit is logged too (fast).
Interpreters that the tests start (the notebooks, ``dropsim run``, a wheel install)
are not logged.

As a script it sums the logs: compiles and seconds in all, by size, and the
functions and test files that compiled for more than ``--min-seconds``.
"""

from __future__ import annotations

import argparse
import collections
import glob
import json
import os
import sys
import time

try:
  import pytest
except ImportError:  # the summary needs no pytest
  pytest = None


# --- The plugin -----------------------------------------------------------------------

_current = {"test": "(collection)"}
_out = None


def _install():
  global _out
  from jax._src import compiler  # pxla calls compiler.compile_or_get_cached: one patch
  folder = os.environ.get("COMPILELOG_DIR", "compilelog")
  os.makedirs(folder, exist_ok=True)
  _out = open(os.path.join(folder, f"log-{os.getpid()}.jsonl"), "a")
  original = compiler.compile_or_get_cached

  def logged(backend, computation, *args, **kwargs):
    t, c = time.perf_counter(), time.process_time()
    result = original(backend, computation, *args, **kwargs)
    try:
      name = str(computation.operation.attributes["sym_name"]).strip('"')
    except Exception:  # noqa: BLE001 - a name is only for the log
      name = "?"
    _out.write(json.dumps({"test": _current["test"], "name": name,
                           "wall": time.perf_counter() - t,
                           "cpu": time.process_time() - c}) + "\n")
    _out.flush()
    return result

  compiler.compile_or_get_cached = logged


def pytest_configure(config):
  _install()


if pytest is not None:
  @pytest.hookimpl(hookwrapper=True)
  def pytest_runtest_protocol(item, nextitem):
    _current["test"] = item.nodeid
    yield
    _current["test"] = "(between tests)"


# --- The summary ----------------------------------------------------------------------

def summary(folder: str, min_seconds: float = 2.0, top: int = 25) -> str:
  rows = []
  for path in glob.glob(os.path.join(folder, "*.jsonl")):
    with open(path) as f:
      rows += [json.loads(line) for line in f if line.strip()]
  if not rows:
    return f"no compile logs in {folder}"
  lines = [f"{len(rows)} compiles (and cache loads), {sum(r['wall'] for r in rows):.0f} s "
           f"wall in all"]
  for lo, hi in ((0, 0.5), (0.5, 2), (2, 5), (5, float("inf"))):
    part = [r for r in rows if lo <= r["wall"] < hi]
    lines.append(f"  {lo:>4} to {hi:<4} s: {len(part):5d} compiles, "
                 f"{sum(r['wall'] for r in part):7.0f} s")
  big = [r for r in rows if r["wall"] >= min_seconds]
  for title, key in (("function", lambda r: r["name"]),
                     ("test file", lambda r: r["test"].split("::")[0])):
    totals = collections.defaultdict(lambda: [0, 0.0])
    for r in big:
      totals[key(r)][0] += 1
      totals[key(r)][1] += r["wall"]
    lines.append(f"compiles of {min_seconds:g} s or more, by {title}:")
    for k, (n, s) in sorted(totals.items(), key=lambda kv: -kv[1][1])[:top]:
      lines.append(f"  {s:7.1f} s {n:4d}  {k}")
  return "\n".join(lines)


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("folder", help="COMPILELOG_DIR of a run")
  ap.add_argument("--min-seconds", type=float, default=2.0)
  ap.add_argument("--top", type=int, default=25)
  a = ap.parse_args(argv)
  print(summary(a.folder, a.min_seconds, a.top))


if __name__ == "__main__":
  sys.exit(main())
