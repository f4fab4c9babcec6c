"""Sweep files: each malformed file fails before any trial, with one line on stderr naming the problem;
a good file gives stable trial ids and fixed groups."""

import os
import textwrap

import pytest

from conftest import FLAGSHIP
from vmrrt.app import cli
from vmrrt.app.sweep import load_sweep

GOOD = f"""
name = "tiny"
scenes = ["{FLAGSHIP}"]
seeds = 3
run = "plan"
planners = ["vmrrt", "ompl-oracle"]
group = 2
[grid]
outlier_ratio = [0.0, 0.2]
estimator = ["ls", "tukey"]
[settings]
max_rounds = 20
"""


def _with(**replace):
    lines = []
    for line in GOOD.strip().splitlines():
        key = line.split("=")[0].strip()
        lines.append(replace.pop(key) if key in replace else line)
    return "\n".join(lines + list(replace.values())) + "\n"


BAD = [
    (_with(colour='colour = "red"'), "unknown key 'colour'"),
    (_with(seeds='seeds = "many"'), "seeds must be an integer >= 1 or a non-empty list of integers, got a string"),
    (_with(seeds="seeds = 0"), "seeds must be >= 1"),
    (_with(seeds="seeds = [1, 1]"), "seeds must be distinct"),
    (_with(name="name = 3"), "name must be a string, got an integer 3"),
    (_with(scenes='scenes = ["scenes/no_such_scene.xml"]'), "scene 'scenes/no_such_scene.xml' does not exist"),
    (_with(scenes='scenes = "scenes/wam_occlusion.xml"'), "scenes must be a list of scene paths, got a string"),
    (_with(scenes="scenes = []"), "no scenes"),
    (_with(run='run = "fly"'), "run must be one of plan, plan+execute, direct, got 'fly'"),
    (_with(planners='planners = ["vmrrt", "prm"]'), "unknown planner 'prm'"),
    (_with(planners="planners = []"), "planners is empty"),
    (_with(run='run = "direct"'), "planners must be [\"direct\"]"),
    (_with(outlier_ratio="outlier_ratio = []"), "grid.outlier_ratio is empty"),
    (_with(outlier_ratio="outlier_ratio = [0.0, 2.0]"), "grid.outlier_ratio must be in [0, 1], got 2.0"),
    (_with(outlier_ratio='outlier_ratio = ["high"]'), "grid.outlier_ratio must be a number, got a string 'high'"),
    (_with(estimator='estimator = ["median"]'), "unknown estimator 'median'"),
    (_with(estimator="lamda = [1.0]"), "unknown key 'lamda' in [grid]"),
    (_with(max_rounds="max_rounds = 2.5"), "settings.max_rounds must be an integer, got a number 2.5"),
    (_with(max_rounds="max_round = 10"), "unknown key 'max_round' in [settings]"),
    (_with(max_rounds="max_rounds = 0"), "settings.max_rounds must be >= 1"),
    (GOOD.replace("[grid]\noutlier_ratio = [0.0, 0.2]\nestimator = [\"ls\", \"tukey\"]\n", "[grid]\n"), "[grid] is empty"),
    (GOOD + "[oops\n", "is not valid TOML"),
    (_with(group="group = 0"), "group must be >= 1"),
]


@pytest.mark.parametrize("text, message", BAD, ids=[m[:40] for _, m in BAD])
def test_malformed_sweep_fails_before_any_trial(tmp_path, capsys, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    db = tmp_path / "out.db"
    code = cli.main(["sweep", str(path), "--db", str(db)])
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith("vmrrt: error:") and message in lines[0], err
    assert "Traceback" not in err
    assert not db.exists()  # nothing ran, nothing was written


def test_missing_file_is_one_line(tmp_path, capsys):
    assert cli.main(["sweep", str(tmp_path / "none.toml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot read sweep file" in err[0]


def test_trials_and_groups(tmp_path):
    path = tmp_path / "good.toml"
    path.write_text(GOOD)
    sw = load_sweep(path)
    trials = sw.trials()
    # vmrrt: 2 outlier ratios x 2 estimators x 3 seeds; the oracle has no estimator: 2 x 3
    assert len(trials) == 12 + 6
    assert len({t.id for t in trials}) == len(trials)
    assert {t.estimator for t in trials if t.planner == "ompl-oracle"} == {"-"}
    assert sw.parameter_names() == ("outlier_ratio",)
    again = load_sweep(path).trials()
    assert [t.id for t in again] == [t.id for t in trials]  # stable ids
    groups = sw.groups(trials)
    assert all(len(g) <= 2 for g in groups) and sum(map(len, groups)) == len(trials)
    for g in groups:  # one scene, cell, planner and estimator per group
        assert len({(t.scene, t.params, t.planner, t.estimator) for t in g}) == 1
    st = next(t for t in trials if t.planner == "vmrrt" and t.estimator == "ls").planner_settings()
    assert st.estimator == "ls" and st.max_rounds == 20
    # an id changes with what decides the result
    path.write_text(GOOD.replace("max_rounds = 20", "max_rounds = 21"))
    assert not {t.id for t in load_sweep(path).trials()} & {t.id for t in trials}


def test_scene_paths_relative_to_the_file(tmp_path, monkeypatch):
    path = tmp_path / "rel.toml"
    rel = os.path.relpath(FLAGSHIP, tmp_path)
    path.write_text(textwrap.dedent(GOOD).replace(FLAGSHIP, rel))
    monkeypatch.chdir("/")
    assert load_sweep(path).scenes == (os.path.abspath(FLAGSHIP),)


def test_experiment_files_are_valid():
    """Every experiments/*.toml loads; each has its figure and database named in the README."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    names = sorted(f[:-5] for f in os.listdir(os.path.join(root, "experiments")) if f.endswith(".toml"))
    assert {"outliers", "noise", "margin", "direct_vs_planned", "ompl"} <= set(names)
    readme = open(os.path.join(root, "README.md")).read()
    for name in names:
        sw = load_sweep(os.path.join(root, "experiments", f"{name}.toml"))
        assert sw.name == name and len(sw.seeds) >= 10  # paper-sized: run with --seeds N for less
        if f"docs/sweep_{name}.png" in readme:
            assert f"experiments/results/{name}.db" in readme and f"experiments/results/{name}.json" in readme
            assert os.path.isfile(os.path.join(root, "docs", f"sweep_{name}.png"))
            assert os.path.isfile(os.path.join(root, "experiments", "results", f"{name}.json"))
