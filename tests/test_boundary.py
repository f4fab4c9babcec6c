"""The project's central invariant, checked on the source: the model-free side imports no model.

Every module under ``vmrrt/model_free/`` is parsed (all its imports, at any depth, lazy ones too);
none may import MuJoCo, MJX or anything of ``vmrrt.world`` or ``vmrrt.app``. And the public API
keeps its names.
"""

import ast
import pathlib

import pytest

import vmrrt

ROOT = pathlib.Path(__file__).resolve().parents[1]
MODEL_FREE = ROOT / "vmrrt" / "model_free"
FORBIDDEN = ("mujoco", "vmrrt.world", "vmrrt.app")
ALLOWED_TOP = {"jax", "numpy", "optax", "vmrrt", "__future__", "bisect", "collections", "dataclasses", "enum",
               "functools", "itertools", "json", "math", "os", "threading", "time", "typing", "warnings"}
# Every name the public API had before the two sides became folders; new names may be added.
API = {"Observation", "Reason", "Spec", "Scene", "SceneError", "load_scene", "World", "Memory", "Estimate",
       "estimate_jacobians", "broyden", "explore", "check_points", "check_edges", "Plan", "PlannerSettings", "plan",
       "plan_with", "ServoSettings", "Stop", "Outcome", "RunResult", "run"}


def imports(path: pathlib.Path) -> list[str]:
    """Every module a file imports, resolving relative imports against its package."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = ".".join(path.relative_to(ROOT).with_suffix("").parts[:-1])
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(parts + ([base] if base else []))
            out += [base] + [f"{base}.{a.name}" for a in node.names]
    return out


def model_free_modules() -> list[pathlib.Path]:
    return sorted(MODEL_FREE.rglob("*.py"))


def test_the_model_free_folder_holds_the_planning_side():
    names = {p.relative_to(MODEL_FREE).as_posix() for p in model_free_modules()}
    for must in ("memory.py", "jacobian.py", "estimate.py", "validity.py", "servo.py", "teach.py",
                 "planner/birrt.py", "planner/state.py", "planner/rounds.py",
                 "planner/loop.py", "planner/batch.py"):
        assert must in names, must


@pytest.mark.parametrize("path", model_free_modules(), ids=lambda p: p.relative_to(MODEL_FREE).as_posix())
def test_model_free_module_imports_no_model(path):
    for mod in imports(path):
        assert not any(mod == f or mod.startswith(f + ".") for f in FORBIDDEN), f"{path.name} imports {mod}"
        assert mod.split(".")[0] in ALLOWED_TOP, f"{path.name} imports {mod} (model-free code uses jax, numpy, optax)"


def test_the_boundary_check_catches_a_forbidden_import(tmp_path):
    """The parser sees lazy and relative imports (a check that cannot fail would be no check)."""
    pkg = tmp_path / "vmrrt" / "model_free"
    pkg.mkdir(parents=True)
    bad = pkg / "bad.py"
    bad.write_text("def f():\n    from ..world import camera\n    import mujoco.mjx\n")
    global ROOT
    old, ROOT = ROOT, tmp_path
    try:
        mods = imports(bad)
    finally:
        ROOT = old
    assert "vmrrt.world.camera" in mods and "mujoco.mjx" in mods


def test_public_api_keeps_its_names():
    assert API <= set(vmrrt.__all__), API - set(vmrrt.__all__)
    for name in vmrrt.__all__:
        assert getattr(vmrrt, name) is not None, name


def test_no_library_module_imports_a_private_name():
    for path in sorted((ROOT / "vmrrt").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("vmrrt"):
                private = [a.name for a in node.names if a.name.startswith("_")]
                assert not private, f"{path.relative_to(ROOT)} imports private {private} from {node.module}"
