"""The README's Python example runs as written and does what it says."""

import pathlib
import re

import numpy as np

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_example_runs():
  code = re.search(r"```python\n(.*?)```", README.read_text(), re.S).group(1)
  scope = {}
  exec(compile(code, str(README), "exec"), scope)
  state, live = scope["state"], np.asarray(scope["live"])
  assert live.shape == (1000,) and live.max() > 10
  assert int(state.stats.merges) > 0
  assert scope["height"].shape == (256, 256) and float(scope["height"].max()) > 0
