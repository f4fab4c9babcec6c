"""Sweep files: a TOML description of an experiment, checked whole before any trial, and its trials.

A sweep file (read with ``tomllib``)::

    name = "outliers"                       # the database is results/<name>.db by default
    scenes = ["scenes/wam_occlusion.xml"]   # paths (from the working directory, else the file's folder)
    generated = 20                          # and/or scenegen variants of seeds 0..19
    seeds = 30                              # seeds 0..29, or a list of distinct integers
    run = "plan+execute"                    # "plan" | "plan+execute" | "direct"
    planners = ["vmrrt", "ompl-rrtconnect"] # default ["vmrrt"]; "direct" is the unplanned UVS baseline
    rollouts = 1                            # servo rollouts per executed trial
    group = 8                               # trials per batched call (one cell, one planner)
    time_limit = 30.0                       # seconds per OMPL run (OMPL's timelimit)
    [grid]                                  # every combination is a cell; each cell runs every seed
    outlier_ratio = [0.0, 0.2]              # outlier_ratio, noise_px, or any PlannerSettings field
    estimator = ["ls", "huber", "tukey"]
    [settings]                              # PlannerSettings overrides
    max_rounds = 1000

A trial is (scene, cell, planner, seed); its ``id`` is a hash of everything that decides its result
(scene file content, parameters, planner, seed, run mode, settings, rollouts, time limit), so a trial
already stored is recognised on any machine. Planners that do not estimate Jacobians
(``ompl-oracle``, ``direct``) run once per cell whatever the estimator axis says. Groups are fixed by
the file alone: every executor hands out the same groups, so the rows are the same on each.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import os
import re
import tomllib

from vmrrt.model_free.planner.settings import PlannerSettings

PLANNERS = ("vmrrt", "ompl-rrtconnect", "ompl-oracle", "direct")
ESTIMATING = ("vmrrt", "ompl-rrtconnect")  # planners whose validity depends on the Jacobian estimator
RUNS = ("plan", "plan+execute", "direct")
WORLD_PARAMETERS = ("outlier_ratio", "noise_px")  # grid axes of the simulated camera
SETTINGS_FIELDS = tuple(f.name for f in dataclasses.fields(PlannerSettings))
NO_ESTIMATOR = "-"
KEYS = ("name", "scenes", "generated", "seeds", "run", "planners", "rollouts", "group", "time_limit", "grid", "settings")
DEFAULT_GROUP = 8
DEFAULT_TIME_LIMIT = 30.0


class SweepError(ValueError):
    """A malformed sweep file; the message names the problem in one line."""


@dataclasses.dataclass(frozen=True)
class Trial:
    """One trial: a planner on one scene, one grid cell and one seed.

    Attributes:
      id:         stable id (hex digest of what decides the result)
      scene:      scene file path (absolute)
      scene_name: the scene's name (the experiment's ``name``)
      planner:    one of ``PLANNERS``
      estimator:  the Jacobian estimator, ``NO_ESTIMATOR`` for planners without one
      params:     the cell's grid values except the estimator, in file order ((name, value), ...)
      seed:       the trial's seed
      run:        one of ``RUNS``
      settings:   PlannerSettings overrides of the file ((name, value), ...)
      rollouts:   servo rollouts when executed
      time_limit: seconds per OMPL run
    """

    id: str
    scene: str
    scene_name: str
    planner: str
    estimator: str
    params: tuple
    seed: int
    run: str
    settings: tuple
    rollouts: int
    time_limit: float

    @property
    def cell(self) -> tuple:
        """(scene_name, params): what makes an OMPL experiment row."""
        return self.scene_name, self.params

    def planner_settings(self) -> PlannerSettings:
        """The trial's ``PlannerSettings``: file overrides, then the grid cell, then the estimator."""
        kw = dict(self.settings)
        kw.update((k, v) for k, v in self.params if k in SETTINGS_FIELDS)
        if self.estimator != NO_ESTIMATOR:
            kw["estimator"] = self.estimator
        return PlannerSettings(**kw)

    def world_parameters(self) -> dict:
        p = dict(self.params)
        return {k: float(p.get(k, 0.0)) for k in WORLD_PARAMETERS}


@dataclasses.dataclass(frozen=True)
class Sweep:
    """A checked sweep file.

    Attributes:
      name:       sweep name
      path:       the file
      text:       its contents (stored with the experiments)
      scenes:     scene paths, absolute, the given ones first
      generated:  scenegen seeds whose variants are swept (built by ``materialise``)
      seeds:      trial seeds
      run:        one of ``RUNS``
      planners:   planner names
      grid:       ((name, (values...)), ...) in file order
      settings:   PlannerSettings overrides ((name, value), ...)
      rollouts, group, time_limit: as in the file
    """

    name: str
    path: str
    text: str
    scenes: tuple
    generated: tuple
    seeds: tuple
    run: str
    planners: tuple
    grid: tuple
    settings: tuple
    rollouts: int
    group: int
    time_limit: float

    def first_seeds(self, n: int) -> "Sweep":
        """The same sweep on its first ``n`` seeds (the same trial ids: the rest can be run later)."""
        return dataclasses.replace(self, seeds=self.seeds[: int(n)])

    def parameter_names(self) -> tuple:
        """The experiments' parameter columns: the grid axes without the estimator."""
        return tuple(k for k, _ in self.grid if k != "estimator")

    def trials(self, scene_paths=None) -> list[Trial]:
        """Every trial, in a fixed order (scene, cell, planner, seed); ``scene_paths`` defaults to ``scenes``."""
        paths = self.scenes if scene_paths is None else tuple(scene_paths)
        names = [k for k, _ in self.grid]
        out, seen = [], set()
        for path in paths:
            digest, scene_name = _scene_identity(path)
            for values in itertools.product(*(v for _, v in self.grid)):
                cell = dict(zip(names, values))
                params = tuple((k, cell[k]) for k in names if k != "estimator")
                estimator = cell.get("estimator", dict(self.settings).get("estimator", PlannerSettings.estimator))
                for planner in self.planners:
                    est = estimator if planner in ESTIMATING else NO_ESTIMATOR
                    for seed in self.seeds:
                        ident = dict(scene=digest, params=params, planner=planner, estimator=est, seed=seed, run=self.run,
                                     settings=self.settings, rollouts=self.rollouts, time_limit=self.time_limit)
                        tid = hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:24]
                        if tid in seen:
                            continue
                        seen.add(tid)
                        out.append(Trial(tid, path, scene_name, planner, est, params, int(seed), self.run, self.settings,
                                         self.rollouts, self.time_limit))
        return out

    def groups(self, trials: list[Trial]) -> list[list[Trial]]:
        """Trials cut into batched calls: consecutive trials of one (scene, cell, planner, estimator), ``group`` at most."""
        out = []
        for _, same in itertools.groupby(trials, key=lambda t: (t.scene, t.params, t.planner, t.estimator)):
            same = list(same)
            out.extend(same[i:i + self.group] for i in range(0, len(same), self.group))
        return out


def _scene_identity(path: str) -> tuple[str, str]:
    """(sha256 of the file and of the arm files beside it that it includes, scene name = file stem)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        data = fh.read()
    h.update(data)
    for inc in sorted(set(re.findall(rb'<include\s+file="([^"]+)"', data))):
        inc_path = os.path.join(os.path.dirname(path), inc.decode())
        if os.path.exists(inc_path):
            with open(inc_path, "rb") as fh:
                h.update(fh.read())
    return h.hexdigest(), os.path.splitext(os.path.basename(path))[0]


def _type_name(v) -> str:
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string", list: "a list",
            dict: "a table"}.get(type(v), type(v).__name__)


def _check_value(where: str, name: str, v):
    """A grid or settings value checked against the PlannerSettings field's type (or the world's ranges)."""
    if name in WORLD_PARAMETERS:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise SweepError(f"{where}.{name} must be a number, got {_type_name(v)} {v!r}")
        if name == "outlier_ratio" and not 0.0 <= v <= 1.0:
            raise SweepError(f"{where}.outlier_ratio must be in [0, 1], got {v}")
        if name == "noise_px" and not v >= 0.0:
            raise SweepError(f"{where}.noise_px must be >= 0, got {v}")
        return float(v)
    default = getattr(PlannerSettings, name)
    if isinstance(default, bool):
        ok = isinstance(v, bool)
    elif isinstance(default, int) or (default is None and name.startswith("max_samples")):
        ok = isinstance(v, int) and not isinstance(v, bool)
    elif isinstance(default, float) or default is None:
        ok = isinstance(v, (int, float)) and not isinstance(v, bool)
        v = float(v) if ok else v
    else:
        ok = isinstance(v, str)
    if not ok:
        want = "a number" if isinstance(default, float) or default is None else _type_name(default)
        raise SweepError(f"{where}.{name} must be {want}, got {_type_name(v)} {v!r}")
    return v


def _resolve(path: str, base: str) -> str | None:
    for p in (path, os.path.join(base, path)):
        if os.path.isfile(p):
            return os.path.abspath(p)
    return None


def load_sweep(path) -> Sweep:
    """Reads and checks a sweep file; raises ``SweepError`` naming the first problem."""
    path = os.fspath(path)
    try:
        with open(path, "rb") as fh:
            raw = fh.read()
    except OSError as e:
        raise SweepError(f"cannot read sweep file {path}: {e.strerror}") from None
    try:
        d = tomllib.loads(raw.decode())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise SweepError(f"{path} is not valid TOML: {e}") from None
    unknown = [k for k in d if k not in KEYS]
    if unknown:
        raise SweepError(f"unknown key {unknown[0]!r} in {path}; expected some of {', '.join(KEYS)}")

    def typed(key, kinds, default, what):
        v = d.get(key, default)
        if v is None or isinstance(v, bool) != (bool in kinds) or not isinstance(v, kinds):
            raise SweepError(f"{key} must be {what}, got {_type_name(v)} {v!r}")
        return v

    name = typed("name", (str,), None, "a string")
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
        raise SweepError(f"name must use letters, digits, '_', '-' and '.', got {name!r}")
    base = os.path.dirname(os.path.abspath(path))
    scenes = typed("scenes", (list,), [], "a list of scene paths")
    paths = []
    for s in scenes:
        if not isinstance(s, str):
            raise SweepError(f"scenes must be a list of paths, got {_type_name(s)} {s!r}")
        p = _resolve(s, base)
        if p is None:
            raise SweepError(f"scene {s!r} does not exist (looked in the working directory and in {base})")
        paths.append(p)
    generated = typed("generated", (int,), 0, "an integer")
    if generated < 0:
        raise SweepError(f"generated must be >= 0, got {generated}")
    if not paths and not generated:
        raise SweepError("no scenes: give scenes = [paths] or generated = N")
    seeds = d.get("seeds", None)
    if isinstance(seeds, int) and not isinstance(seeds, bool):
        if seeds < 1:
            raise SweepError(f"seeds must be >= 1, got {seeds}")
        seeds = list(range(seeds))
    elif isinstance(seeds, list) and seeds and all(isinstance(s, int) and not isinstance(s, bool) for s in seeds):
        if len(set(seeds)) != len(seeds):
            raise SweepError(f"seeds must be distinct, got {seeds}")
    else:
        raise SweepError(f"seeds must be an integer >= 1 or a non-empty list of integers, got {_type_name(seeds)} {seeds!r}")
    run = typed("run", (str,), "plan+execute", "a string")
    if run not in RUNS:
        raise SweepError(f"run must be one of {', '.join(RUNS)}, got {run!r}")
    planners = typed("planners", (list,), ["direct"] if run == "direct" else ["vmrrt"], "a list of planner names")
    if not planners:
        raise SweepError("planners is empty")
    for p in planners:
        if p not in PLANNERS:
            raise SweepError(f"unknown planner {p!r}; expected some of {', '.join(PLANNERS)}")
    if len(set(planners)) != len(planners):
        raise SweepError(f"planners must be distinct, got {planners}")
    if run == "direct" and planners != ["direct"]:
        raise SweepError(f"run = \"direct\" servos without a planner: planners must be [\"direct\"], got {planners}")
    if run == "plan" and "direct" in planners:
        raise SweepError("planner \"direct\" plans nothing: use run = \"plan+execute\" or \"direct\"")
    rollouts = typed("rollouts", (int,), 1, "an integer")
    group = typed("group", (int,), DEFAULT_GROUP, "an integer")
    for k, v in (("rollouts", rollouts), ("group", group)):
        if v < 1:
            raise SweepError(f"{k} must be >= 1, got {v}")
    time_limit = float(typed("time_limit", (int, float), DEFAULT_TIME_LIMIT, "a number"))
    if not time_limit > 0:
        raise SweepError(f"time_limit must be > 0 seconds, got {time_limit}")

    settings = typed("settings", (dict,), {}, "a table")
    for k, v in settings.items():
        if k not in SETTINGS_FIELDS:
            raise SweepError(f"unknown key {k!r} in [settings]; expected a PlannerSettings field")
        settings[k] = _check_value("settings", k, v)
    grid = typed("grid", (dict,), {}, "a table")
    if not grid:
        raise SweepError("[grid] is empty: give at least one parameter with a list of values")
    axes = []
    for k, values in grid.items():
        if k not in WORLD_PARAMETERS and k not in SETTINGS_FIELDS:
            raise SweepError(f"unknown key {k!r} in [grid]; expected {', '.join(WORLD_PARAMETERS)} or a PlannerSettings field")
        if k in settings:
            raise SweepError(f"{k!r} is both in [grid] and in [settings]")
        values = values if isinstance(values, list) else [values]
        if not values:
            raise SweepError(f"grid.{k} is empty")
        checked = tuple(_check_value("grid", k, v) for v in values)
        if len(set(checked)) != len(checked):
            raise SweepError(f"grid.{k} repeats a value: {list(values)}")
        axes.append((k, checked))
    for values in itertools.product(*(v for _, v in axes)):  # every cell must make valid settings
        kw = dict(settings)
        kw.update((k, v) for (k, _), v in zip(axes, values) if k in SETTINGS_FIELDS)
        try:
            PlannerSettings(**kw)
        except (ValueError, TypeError) as e:
            raise SweepError(f"invalid planner settings in a grid cell {dict(zip((k for k, _ in axes), values))}: {e}") from None
    return Sweep(name=name, path=os.path.abspath(path), text=raw.decode(), scenes=tuple(paths),
                 generated=tuple(range(generated)), seeds=tuple(int(s) for s in seeds), run=run, planners=tuple(planners),
                 grid=tuple(axes), settings=tuple(sorted(settings.items())), rollouts=rollouts, group=group,
                 time_limit=time_limit)


def materialise(sweep: Sweep, directory: str) -> tuple:
    """The sweep's scene paths: the given ones, then its scenegen variants written under ``directory``
    (``variant_<seed>.xml``; built once, kept for resumed runs)."""
    paths = list(sweep.scenes)
    if sweep.generated:
        from vmrrt.world import scenegen

        for seed in sweep.generated:
            path = os.path.join(directory, f"variant_{seed}.xml")
            if not os.path.exists(path):
                scenegen.generate(seed, directory)
            paths.append(os.path.abspath(path))
    return tuple(paths)


__all__ = ["ESTIMATING", "NO_ESTIMATOR", "PLANNERS", "RUNS", "Sweep", "SweepError", "Trial", "load_sweep", "materialise"]
