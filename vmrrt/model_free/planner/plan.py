"""The planner's result: waypoints ``(q, s, o, J)`` for the servo, statistics, both trees for plotting.

``Plan.save`` / ``Plan.load`` use ``.npz`` without pickle (strings are stored as numpy unicode
scalars, the settings as JSON). ``Plan.as_dict`` is the ``vmrrt plan --json`` object.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np

_ARRAYS = ("q", "s", "o", "J", "edge_fov_margin", "edge_occlusion_margin", "tree_sizes", "outlier_q")
_TREE_FIELDS = ("q", "y", "J", "inlier", "parent", "row", "alive")


@dataclasses.dataclass(frozen=True, eq=False)
class Plan:
    """A planned path in the visual-motor space (empty waypoints when not solved).

    Attributes:
      q:                     waypoint joint angles, rad                         (K, nq)
      s:                     waypoint target readings (the servo's image goals), px (K, ns)
      o:                     waypoint obstacle readings, px (NaN: not delivered)  (K, no)
      J:                     waypoint Jacobian estimates                        (K, ny, nq)
      solved:                the trees connected
      failure_reason:        why not, '' when solved
      scene, seed:           what was planned (scene name, '' when unknown)
      edge_fov_margin:       smallest predicted FOV margin per edge, px          (K-1,)
      edge_occlusion_margin: smallest predicted occlusion margin per edge, px    (K-1,)
      rounds, samples:       rounds run, random samples drawn
      tree_sizes:            nodes of the start and goal trees                   (2,)
      raw_waypoints:         waypoints before shortcutting
      measurements:          readings taken (teaching, prefill, exploration)
      exploratory_motions:   readings taken by exploratory motions
      outliers_detected:     memory samples labelled outlier
      outlier_q:             their joint angles, rad                             (outliers_detected, nq)
      outliers_replaced:     matches replaced by an inlier neighbour
      outliers_dropped:      matches dropped (no inlier neighbour)
      jacobians_replaced:    raw waypoints whose gross Jacobian estimate took a path neighbour's
                             (``vmrrt.model_free.planner.consistency``)
      plan_time_s:           wall time of planning, compilation excluded (in a batch: the batch's over its plans)
      compile_time_s:        compilation while planning, any kernel (round, checks, smoother; 0 when cached)
      device_time_s:         time in the round kernel's calls
      explore_time_s:        time in exploration (observer calls)
      trees:                 both trees: {"start"|"goal": {q, y, J, inlier, parent, row, alive}}
      settings:              the settings used (a dict)
      mode:                  "device" (the whole plan in one compiled loop) or "host" (rounds driven from Python)
      batch_time_s:          planned in a batch: the batch's wall time, compilation excluded (0: alone)
    """

    q: np.ndarray
    s: np.ndarray
    o: np.ndarray
    J: np.ndarray
    solved: bool
    failure_reason: str
    scene: str = ""
    seed: int = 0
    edge_fov_margin: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.float32))
    edge_occlusion_margin: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.float32))
    rounds: int = 0
    samples: int = 0
    tree_sizes: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(2, np.int64))
    raw_waypoints: int = 0
    measurements: int = 0
    exploratory_motions: int = 0
    outliers_detected: int = 0
    outliers_replaced: int = 0
    outliers_dropped: int = 0
    jacobians_replaced: int = 0
    plan_time_s: float = 0.0
    compile_time_s: float = 0.0
    device_time_s: float = 0.0
    explore_time_s: float = 0.0
    trees: dict = dataclasses.field(default_factory=dict)
    settings: dict = dataclasses.field(default_factory=dict)
    mode: str = ""
    batch_time_s: float = 0.0
    outlier_q: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 0), np.float32))

    @property
    def waypoints(self) -> int:
        return int(self.q.shape[0])

    @property
    def y(self) -> np.ndarray:
        """Waypoint readings, target then obstacle points (K, ny)."""
        return np.concatenate([self.s, self.o], axis=1)

    @property
    def min_fov_margin_px(self) -> float:
        return float(np.min(self.edge_fov_margin)) if self.edge_fov_margin.size else math.nan

    @property
    def min_occlusion_margin_px(self) -> float:
        return float(np.min(self.edge_occlusion_margin)) if self.edge_occlusion_margin.size else math.nan

    def as_dict(self) -> dict:
        """The ``vmrrt plan --json`` object (JSON-ready: NaN becomes None)."""
        num = lambda x: None if x is None or not math.isfinite(x) else float(x)  # noqa: E731
        lst = lambda a: [[num(v) for v in row] for row in np.asarray(a, float)]  # noqa: E731
        return dict(
            scene=self.scene, seed=int(self.seed), solved=bool(self.solved), plan_time_s=float(self.plan_time_s),
            waypoints=self.waypoints, path_q=lst(self.q), path_s=lst(self.s),
            min_fov_margin_px=num(self.min_fov_margin_px), min_occlusion_margin_px=num(self.min_occlusion_margin_px),
            measurements=int(self.measurements), outliers_detected=int(self.outliers_detected),
            exploratory_motions=int(self.exploratory_motions),
            failure_reason=None if self.solved else self.failure_reason, mode=self.mode, rounds=int(self.rounds),
            samples=int(self.samples), batch_time_s=float(self.batch_time_s),
        )

    def summary(self) -> str:
        """One human line."""
        if not self.solved:
            return (f"{self.scene or 'plan'} seed {self.seed}: NOT SOLVED ({self.failure_reason}) after {self.rounds} rounds, "
                    f"trees {int(self.tree_sizes[0])}+{int(self.tree_sizes[1])} nodes, {self.measurements} measurements")
        return (f"{self.scene or 'plan'} seed {self.seed}: solved in {self.plan_time_s:.2f} s ({self.rounds} rounds), "
                f"{self.waypoints} waypoints, min FOV margin {self.min_fov_margin_px:.1f} px, min occlusion margin "
                f"{self.min_occlusion_margin_px:.1f} px (predicted), {self.measurements} measurements, "
                f"{self.outliers_detected} outliers detected")

    # ---- storage -------------------------------------------------------------------------------

    def save(self, path) -> None:
        """Writes the plan as ``.npz`` (no pickle)."""
        d = {n: np.asarray(getattr(self, n)) for n in _ARRAYS}
        for f in dataclasses.fields(self):
            if f.name in _ARRAYS or f.name in ("trees", "settings"):
                continue
            v = getattr(self, f.name)
            d["meta_" + f.name] = np.asarray(v)
        for name, t in self.trees.items():
            for k in _TREE_FIELDS:
                d[f"tree_{name}_{k}"] = np.asarray(t[k])
        d["meta_settings_json"] = np.asarray(json.dumps(self.settings))
        d["meta_tree_names"] = np.asarray(json.dumps(list(self.trees)))
        with open(path, "wb") as fh:
            np.savez(fh, **d)

    @classmethod
    def load(cls, path) -> "Plan":
        """Reads a plan written by ``save``."""
        with np.load(path, allow_pickle=False) as z:
            kw = {n: z[n] for n in _ARRAYS if n in z.files}  # outlier_q: plans saved before it have none
            for f in dataclasses.fields(cls):
                key = "meta_" + f.name
                if key in z.files:
                    v = z[key]
                    kw[f.name] = type(f.default)(v.item()) if f.default is not dataclasses.MISSING else v.item()
            kw["solved"] = bool(z["meta_solved"])
            kw["failure_reason"] = str(z["meta_failure_reason"])
            kw["settings"] = json.loads(str(z["meta_settings_json"]))
            kw["trees"] = {n: {k: z[f"tree_{n}_{k}"] for k in _TREE_FIELDS if f"tree_{n}_{k}" in z.files}  # alive: new
                           for n in json.loads(str(z["meta_tree_names"]))}
        return cls(**kw)


__all__ = ["Plan"]
