"""Writes each notebook's ``.ipynb`` from its ``py:percent`` script (stdlib only).

The ``.py`` files are the source: edit them, then run

    python notebooks/sync.py            # rewrite every .ipynb
    python notebooks/sync.py --check    # exit 1 if an .ipynb is out of date

The format is jupytext's ``py:percent`` (so ``jupytext --sync`` works on these files
too): an optional ``# ---`` header, then cells that start with ``# %%`` (code) or
``# %% [markdown]`` (markdown, every line commented with ``# ``). Notebooks are
written with outputs stripped; ``tests/test_notebooks.py`` checks that they match.
"""

from __future__ import annotations

import json
import pathlib
import re
import sys

HERE = pathlib.Path(__file__).resolve().parent
_CELL = re.compile(r"^# %%(?:\s*\[(?P<kind>\w+)\])?\s*$")

METADATA = {
    "jupytext": {"formats": "ipynb,py:percent"},
    "kernelspec": {"display_name": "Python 3", "language": "python", "name": "python3"},
    "language_info": {"name": "python"},
}


def notebook_scripts(folder: pathlib.Path = HERE) -> list[pathlib.Path]:
  """The paired scripts in ``folder``: every ``*.py`` that starts with a cell or a
  jupytext header (this file and helper modules do not)."""
  out = []
  for path in sorted(folder.glob("*.py")):
    first = path.read_text().lstrip().splitlines()[:1]
    if first and (first[0] == "# ---" or _CELL.match(first[0])):
      out.append(path)
  return out


def parse_percent(text: str) -> list[tuple[str, str]]:
  """(cell_type, source) pairs of a py:percent script."""
  lines = text.splitlines()
  if lines and lines[0] == "# ---":  # the jupytext header: metadata, not a cell
    end = lines.index("# ---", 1)
    lines = lines[end + 1:]
  cells: list[tuple[str, list[str]]] = []
  for line in lines:
    match = _CELL.match(line)
    if match:
      kind = match.group("kind") or "code"
      if kind not in ("code", "markdown"):
        raise ValueError(f"unknown cell type [{kind}] in {line!r}")
      cells.append((kind, []))
    elif cells:
      cells[-1][1].append(line)
    elif line.strip():
      raise ValueError(f"text before the first '# %%' cell: {line!r}")
  out = []
  for kind, body in cells:
    while body and not body[0].strip():
      body.pop(0)
    while body and not body[-1].strip():
      body.pop()
    if kind == "markdown":
      for line in body:
        if line and not (line == "#" or line.startswith("# ")):
          raise ValueError(f"markdown line not commented with '# ': {line!r}")
      body = [line[2:] for line in body]
    out.append((kind, "\n".join(body)))
  return out


def to_notebook(cells: list[tuple[str, str]]) -> dict:
  """An nbformat 4 notebook with outputs stripped."""
  nb_cells = []
  for kind, source in cells:
    lines = source.splitlines(keepends=True)
    cell = {"cell_type": kind, "metadata": {}, "source": lines}
    if kind == "code":
      cell.update(execution_count=None, outputs=[])
    nb_cells.append(cell)
  return {"cells": nb_cells, "metadata": METADATA, "nbformat": 4, "nbformat_minor": 4}


def render_notebook(script: pathlib.Path) -> str:
  """The text of the ``.ipynb`` paired with ``script``."""
  notebook = to_notebook(parse_percent(script.read_text()))
  return json.dumps(notebook, indent=1, ensure_ascii=False) + "\n"


def main(argv: list[str]) -> int:
  check = "--check" in argv
  stale = []
  for script in notebook_scripts():
    target = script.with_suffix(".ipynb")
    text = render_notebook(script)
    if target.exists() and target.read_text() == text:
      continue
    if check:
      stale.append(target.name)
    else:
      target.write_text(text)
      print(f"wrote {target.relative_to(HERE.parent)}")
  if stale:
    print("out of date (run python notebooks/sync.py): " + ", ".join(stale))
    return 1
  return 0


if __name__ == "__main__":
  sys.exit(main(sys.argv[1:]))
