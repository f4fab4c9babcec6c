"""Planner settings: one frozen dataclass with documented defaults (VAMP ``rrtc_settings.hh`` style).

Fields marked *static* shape the compiled round kernel (changing them compiles a new one);
every other number is passed to the kernel as a traced value, so sweeping it never recompiles.
"""

from __future__ import annotations

import dataclasses

from vmrrt.model_free.jacobian import ESTIMATORS


@dataclasses.dataclass(frozen=True)
class PlannerSettings:
    """Settings of the robust visual-motor BiRRT.

    Sampling and growth:
      batch:            random samples per round, all at once in the round (static)
      fit_slots:        extension ends fitted per round at most (static; clamped to ``batch``): only ends
                        that match a memory sample need a robust fit (most land where no data is yet);
                        matched ends beyond this many are retried the next round
      connect_slots:    grown extensions per round whose connect chain runs at most (static; clamped to
                        ``batch``): the other tree connects only towards extensions that passed their
                        check, the rest are added without a connect attempt
      step:             largest joint-space length of one extension, rad
      connect_steps:    extensions of the other tree towards each new node per round (static)
      connect_radius:   a new node within this distance of the other tree's nearest node tries the
                        direct edge between the two data points as well, rad
      keep_target_bias: probability that an extension step is projected onto the null space of the
                        near node's target-centroid Jacobian (the target stays put in the image)
      goal_bias:        probability that a sample is the other tree's root
      other_tree_bias:  probability that a sample is a random node of the other tree (connects)
      local_bias:       probability that a sample is a random node of its own tree plus a Gaussian
                        step of std ``local_sigma`` (rad): the free space of an eye-in-hand camera
                        that must keep its target in view is a thin sheet of joint space, so most
                        uniform samples lead out of it
      image_bias:       probability that a sample is an image: the target's centroid uniform in the
                        image, the target-minus-obstacle centroid offset uniform in a box of
                        ``image_spread`` times the image size; the nearest node in that image chart
                        steps towards it through its Jacobian (the occupied space is simple there);
                        the rest are uniform in the sampling box
      sample_margin:    samples are drawn in the box of the memory's target-seeing samples,
                        widened by this much, within the joint limits, rad
      sample_radius:    a random configuration is matched to the nearest memory sample
                        within this joint-space distance, rad
      match_radius:     an extension's end is the nearest memory sample within this distance;
                        where none is, exploratory motions make one, rad
      image_weight:     weight of image distance against joint distance in the nearest-node
                        metric ``|dq|^2 + (w |ds|)^2``, rad/px

    Robust Jacobians (``vmrrt.model_free.estimate``):
      k:                neighbours per estimate (static); 32: with 16 the robust fit of a node whose
                        neighbourhood is one exploratory cross (2 samples per joint) fails on ~10 % of nodes
      estimator:        "tukey", "huber" or "ls" (static)
      fit_radius:       largest neighbour distance, rad
      replace_radius:   an outlier sample is replaced by its nearest inlier neighbour within
                        this distance of the query, else dropped, rad
      outlier_threshold: standardised residual above which a reading is an outlier
      outlier_min_px:   ... and never below this pixel distance from the fit (the local linear
                        model's own curvature error, which a MAD scale of near-noise-free data misses)
      max_cond:         neighbourhood condition number above which a fit is degenerate
      n_subsets, n_iter: robust start subsets and IRLS iterations (static)

    Validity (``vmrrt.model_free.validity``):
      margin_px:        pixel safety margin, field of view and occlusion
      margin_rad:       joint-limit safety margin, rad
      min_singular:     smallest singular value of the target Jacobian, px/rad
      L:                points per edge check of the path, both ends included (static): every edge
                        of a returned path, shortcut and smoothed waypoints included, passed it
      grow_L:           points per edge check while the trees grow (static, 2 <= grow_L <= L): lazy
                        checking (as OMPL's LazyRRT) - a coarse check per round, the fine one at ``L``
                        on the connected path, whose failing edge is cut and the trees grow on

    Exploration and memory:
      explore_per_round: exploration centres measured per round at most (static: observer batch)
      explore_delta:    orthogonal exploratory motion, rad
      prefill_centres:  exploration centres of the prefill (``vmrrt.model_free.planner.problem``) (static)
      prefill_spread:   standard deviation of prefill centres about the start-goal segment, rad
      teach_readings:   readings whose median teaches start and goal
      teach_agree_px:   readings of a point within this distance agree (robust teaching), px
      teach_precision_px: where the noise measured on the teaching readings asks for more than
                        ``teach_readings`` readings to reach this standard error per coordinate (px),
                        start and goal are read that many times more and refined (``teach_refined``)
      teach_max_readings: at most this many refining readings per keyframe
      memory_capacity:  rows of the planner's memory (static)
      tree_capacity:    nodes per tree (static)

    Termination (any of):
      max_rounds:       rounds (the README gives the round counts of the benchmark plans)
      max_samples:      random samples drawn (None: no limit)
      max_time_s:       wall-clock seconds after compilation (None: no limit; not reproducible; host mode only)

    Measurement budget (it ends no plan):
      max_measurements: readings the planner may take through the observer, teaching and the
                        prefill included (``define`` refuses a budget they alone exceed); once it is
                        spent the trees grow on the memory's data without exploring, until a budget
                        above or the tree capacity ends the plan

    Post-processing:
      shortcut:         shortcut the path over checked edges (one batched call)
      shortcut_max:     longest shortcut edge, rad (linear predictions hold over short edges)
      smooth:           optax smoothing of the waypoints (``vmrrt.model_free.planner.smooth``: squared length plus
                        a barrier on the predicted margins; kept only when every edge passes its check)
      smooth_steps:     optimiser (Adam) steps (static); 20: paths 0.5 % longer than after 40, at half the cost
      smooth_lr:        Adam learning rate, rad
      smooth_radius:    largest move of a waypoint, rad (its local linear model must still hold)
      smooth_buffer:    the barrier acts within this many px (and 1 x margin_rad) above the safety margins
      smooth_weight:    weight of the barrier against the squared length, rad^2
    """

    batch: int = 64
    fit_slots: int = 32
    connect_slots: int = 16
    connect_fit_slots: int = 8
    step: float = 0.12
    connect_steps: int = 2
    connect_radius: float = 0.2
    keep_target_bias: float = 0.5
    goal_bias: float = 0.1
    other_tree_bias: float = 0.3
    local_bias: float = 0.2
    local_sigma: float = 0.15
    image_bias: float = 0.3
    image_spread: float = 1.0
    sample_margin: float = 0.15
    sample_radius: float = 0.3
    match_radius: float = 0.06
    image_weight: float = 1.0e-3

    k: int = 32
    estimator: str = "tukey"
    fit_radius: float = 0.15
    replace_radius: float = 0.1
    outlier_threshold: float = 5.0
    outlier_min_px: float = 8.0
    max_cond: float = 1.0e3
    n_subsets: int = 16
    n_iter: int = 8

    margin_px: float = 10.0
    margin_rad: float = 0.05
    min_singular: float = 1.0
    L: int = 16
    grow_L: int = 8

    explore_per_round: int = 16
    explore_delta: float = 0.02
    prefill_centres: int = 96
    prefill_spread: float = 0.3
    teach_readings: int = 5
    teach_agree_px: float = 3.0
    teach_precision_px: float = 0.3
    teach_max_readings: int = 256
    memory_capacity: int = 8192
    tree_capacity: int = 2048

    max_rounds: int = 1000
    max_samples: int | None = None
    max_time_s: float | None = None
    max_measurements: int = 20000

    shortcut: bool = True
    shortcut_max: float = 0.2
    smooth: bool = True
    smooth_steps: int = 20
    smooth_lr: float = 0.005
    smooth_radius: float = 0.05
    smooth_buffer: float = 5.0
    smooth_weight: float = 0.01

    def __post_init__(self):
        if self.estimator not in ESTIMATORS:
            raise ValueError(f"unknown estimator {self.estimator!r}; expected one of {ESTIMATORS}")
        for name in ("batch", "fit_slots", "connect_slots", "connect_fit_slots", "connect_steps", "n_subsets", "explore_per_round", "prefill_centres",
                     "teach_readings", "teach_max_readings", "memory_capacity", "tree_capacity", "max_rounds", "smooth_steps"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"settings.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("step", "sample_radius", "match_radius", "fit_radius", "replace_radius", "explore_delta",
                     "outlier_threshold", "max_cond", "teach_precision_px", "shortcut_max", "smooth_lr", "smooth_buffer"):
            if not float(getattr(self, name)) > 0:
                raise ValueError(f"settings.{name} must be > 0, got {getattr(self, name)}")
        if not 0.0 <= self.goal_bias <= 1.0:
            raise ValueError(f"settings.goal_bias must be in [0, 1], got {self.goal_bias}")
        if self.L < 2:
            raise ValueError(f"settings.L must be >= 2 (points per edge), got {self.L}")
        if not 2 <= self.grow_L <= self.L:
            raise ValueError(f"settings.grow_L must be in [2, L={self.L}] (points per edge while growing), got {self.grow_L}")
        if self.margin_px < 0 or self.margin_rad < 0 or self.min_singular < 0:
            raise ValueError("settings.margin_px, margin_rad and min_singular must be >= 0")
        if self.smooth_radius < 0 or self.smooth_weight < 0:
            raise ValueError("settings.smooth_radius and smooth_weight must be >= 0")
        if self.k < 2:
            raise ValueError(f"settings.k must be >= 2, got {self.k} (a fit needs k >= nq + 1 neighbours; "
                             "the planner checks that against the scene's nq)")

    def replace(self, **kw) -> "PlannerSettings":
        return dataclasses.replace(self, **kw)


__all__ = ["PlannerSettings"]
