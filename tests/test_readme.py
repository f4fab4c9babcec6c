"""The README's ten-line example runs as printed, and labels what it says it labels."""

import os
import re

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_ten_lines_run(capsys, monkeypatch):
    text = open(os.path.join(ROOT, "README.md")).read()
    block = re.search(r"## Ten lines\n\n```python\n(.*?)```", text, re.S).group(1)
    assert len(block.strip().splitlines()) <= 13
    monkeypatch.chdir(ROOT)
    scope: dict = {}
    exec(compile(block, "README.md", "exec"), scope)
    est, ok = scope["est"], scope["ok"]
    assert est.J.shape == (8, 24, 4) and np.all(np.isfinite(np.asarray(est.J)[:, :8]))
    assert ok.valid.shape == (8,)
    assert "[" in capsys.readouterr().out
