"""Where a jitted call's time goes, by PIPELINE stage: compiled HLO text parsed
for each op's stage, and a ``jax.profiler`` trace summed by stage."""

from __future__ import annotations

import json
import os
from typing import Any, Callable

import jax

from dropsim.stages import PIPELINE
from harness import _fresh_args


# Profiles ------------------------------------------------------------------------

_CONTAINERS = {"while", "conditional", "call", "async-start", "async-done"}


def _hlo_stage_of_op(hlo_text: str) -> dict[str, tuple[str, str]]:
  """Instruction name -> (opcode, PIPELINE stage or "(outside the stages)"), from
  the compiled HLO's op_name metadata (the ``jax.named_scope`` of each stage).
  Instructions XLA added without metadata (loop-carry copies, mostly) take the
  stage of the loop or conditional whose body holds them."""
  import re
  stages = {name for name, _ in PIPELINE}
  outside = "(outside the stages)"
  inst = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+) = .*?\s([a-z][\w\-]*)\(")
  head = re.compile(r"^\s*(?:ENTRY\s+)?%?([\w.\-]+) .*\{\s*$")
  callee = re.compile(r"(?:body|condition|calls|to_apply|true_computation|"
                      r"false_computation)=%?([\w.\-]+)")
  computation = None
  ops: dict[str, list] = {}          # name -> [opcode, stage or None, computation]
  callers: dict[str, str] = {}       # computation -> calling instruction
  for line in hlo_text.splitlines():
    m = inst.match(line)
    if not m:
      h = head.match(line)
      if h and " = " not in line:
        computation = h.group(1)
      continue
    name, opcode = m.groups()
    op_name = re.search(r'op_name="([^"]*)"', line)
    parts = op_name.group(1).split("/") if op_name else []
    stage = next((p for p in parts if p in stages), None)
    if op_name and stage is None:
      stage = outside
    ops[name] = [opcode, stage, computation]
    for c in callee.findall(line):
      callers.setdefault(c, name)
    br = re.search(r"branch_computations=\{([^}]*)\}", line)
    if br:
      for c in re.findall(r"%?([\w.\-]+)", br.group(1)):
        callers.setdefault(c, name)

  def stage_of(name, depth=0):
    opcode, stage, comp = ops[name]
    if stage is None and depth < 50:
      caller = callers.get(comp)
      stage = stage_of(caller, depth + 1) if caller in ops else outside
      ops[name][1] = stage
    return stage or outside

  return {name: (v[0], stage_of(name)) for name, v in ops.items()}


def trace_events(run: Callable[[], Any], logdir: str) -> tuple[str | None, list[dict]]:
  """``run()`` under ``jax.profiler.trace(logdir)``: (the trace file, its events),
  or (None, []) if no trace was written."""
  import glob
  import gzip
  with jax.profiler.trace(logdir):
    run()
  traces = sorted(glob.glob(os.path.join(logdir, "plugins", "profile", "*", "*.trace.json.gz")))
  if not traces:
    return None, []
  with gzip.open(traces[-1]) as f:
    events = json.load(f)
  return traces[-1], events["traceEvents"] if isinstance(events, dict) else events


def profile_stages(jitted: Callable, args: tuple, *, calls: int = 3, donated=(),
                   steps_per_call: int = 1, logdir: str | None = None) -> dict[str, Any]:
  """Where the time of ``jitted(*args)`` goes, by PIPELINE stage, from a
  ``jax.profiler`` trace of ``calls`` calls.

  Each XLA operation (thunk) in the trace is attributed to the stage whose
  ``jax.named_scope`` its HLO metadata names; loops and conditionals are not
  counted themselves (their bodies are). Returns per stage the op time per step,
  ms (``calls * steps_per_call`` steps), and its share of all op time. Ops of one
  step can run concurrently on the CPU's threads, so the shares are of op time,
  not of wall time.
  """
  import tempfile
  logdir = logdir or tempfile.mkdtemp(prefix="dropsim-profile-")
  hlo = jitted.lower(*args).compile().as_text()
  ops = _hlo_stage_of_op(hlo)
  donated = set(donated)
  jax.block_until_ready(jitted(*_fresh_args(args, donated)))
  inputs = [_fresh_args(args, donated) for _ in range(calls)]
  trace, events = trace_events(lambda: [jax.block_until_ready(jitted(*a)) for a in inputs],
                               logdir)
  if trace is None:
    return dict(error=f"no trace written under {logdir}")
  per_stage: dict[str, float] = {}
  matched = 0
  for e in events:
    if e.get("ph") != "X" or e.get("name") not in ops:
      continue
    opcode, stage = ops[e["name"]]
    if opcode in _CONTAINERS:
      continue
    matched += 1
    per_stage[stage] = per_stage.get(stage, 0.0) + float(e.get("dur", 0.0))
  total = sum(per_stage.values()) or 1.0
  steps = calls * steps_per_call
  order = [n for n, _ in PIPELINE] + ["(outside the stages)"]
  return dict(logdir=logdir, trace=trace, ops_matched=matched,
              op_ms_per_step={s: per_stage.get(s, 0.0) / 1e3 / steps for s in order},
              share={s: per_stage.get(s, 0.0) / total for s in order})
