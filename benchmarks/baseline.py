"""An earlier commit's estimators, importable beside this checkout's, for before/after figures in one run.

``load(commit)`` writes that commit's ``vmrrt/model_free/{jacobian,estimate,memory,linalg}.py`` (from
``git show``) into a temporary package ``vmrrt_base`` with its ``vmrrt.model_free.`` imports renamed,
and returns ``(estimate module, memory module)``. Its ``estimate_jacobians`` needs its own ``Memory``
(``memory.Memory.from_samples``): build one for each side from the same samples.
"""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_FILES = ("jacobian", "estimate", "memory", "linalg")


def load(commit: str):
    """(estimate, memory) modules of ``vmrrt.model_free`` at ``commit``, as package ``vmrrt_base``."""
    if "vmrrt_base" in sys.modules:
        raise RuntimeError("a baseline is already loaded in this process")
    folder = tempfile.mkdtemp(prefix="vmrrt-base-")
    pkg = os.path.join(folder, "vmrrt_base")
    os.makedirs(pkg)
    open(os.path.join(pkg, "__init__.py"), "w").write(f'"""vmrrt.model_free at {commit}."""\n')
    for name in _FILES:
        src = subprocess.run(["git", "show", f"{commit}:vmrrt/model_free/{name}.py"], cwd=ROOT, capture_output=True,
                             text=True, check=True).stdout
        with open(os.path.join(pkg, f"{name}.py"), "w") as fh:
            fh.write(src.replace("vmrrt.model_free.", "vmrrt_base."))
    sys.path.insert(0, folder)
    return importlib.import_module("vmrrt_base.estimate"), importlib.import_module("vmrrt_base.memory")


__all__ = ["load"]
