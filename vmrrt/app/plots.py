"""Figures: image-space trajectories over the rendered camera view (matplotlib, Agg backend)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Polygon  # noqa: E402
from scipy.spatial import ConvexHull  # noqa: E402

from vmrrt.types import Spec  # noqa: E402

TARGET_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:pink")


def _outline(ax, points, **kw):
    points = points[np.all(np.isfinite(points), axis=1)]
    if len(points) >= 3:
        hull = ConvexHull(points)
        ax.add_patch(Polygon(points[hull.vertices], closed=True, **kw))


def draw_image(ax, spec: Spec, y, *, image=None, title="", label_points=True):
    """One camera image: the rendered view (if given), target points, obstacle outline.

    Args:
      y: readings or true features of one configuration              (ny,)
      image: rendered view (H, W, 3) or None
    """
    width, height = spec.image_size
    if image is not None:
        ax.imshow(image, extent=(0, width, height, 0))
    pts = np.asarray(y, float).reshape(-1, 2)
    s, o = pts[: spec.ntarget], pts[spec.ntarget :]
    if spec.nobstacle:
        _outline(ax, o, facecolor="tab:red", alpha=0.35, edgecolor="tab:red")
    for i, p in enumerate(s):
        ax.plot(*p, "o", ms=6, mfc="none", mec=TARGET_COLORS[i % len(TARGET_COLORS)], mew=2)
        if label_points and np.all(np.isfinite(p)):
            ax.annotate(str(i), p, xytext=(4, -4), textcoords="offset points", color="w", fontsize=8)
    ax.set_xlim(0, width)
    ax.set_ylim(height, 0)
    ax.set_title(title, fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])


def draw_paths(ax, spec: Spec, paths: dict, start_y, goal_s, *, obstacle_y=None, title=""):
    """Target-point trajectories in the image, one line style per path.

    Args:
      paths:   {label: target coordinates per step (T, ns)}
      start_y: readings at the start (ny,); goal_s: desired target features (ns,)
      obstacle_y: readings whose obstacle outline is drawn (ny,), e.g. where occlusion happens
    """
    width, height = spec.image_size
    styles = ("-", "--", ":", "-.")
    if obstacle_y is not None and spec.nobstacle:
        _outline(ax, np.asarray(obstacle_y).reshape(-1, 2)[spec.ntarget :], facecolor="tab:red", alpha=0.3,
                 edgecolor="tab:red", label="obstacle outline")
    for (label, s), style in zip(paths.items(), styles):
        s = np.asarray(s).reshape(len(s), -1, 2)
        for i in range(spec.ntarget):
            ax.plot(s[:, i, 0], s[:, i, 1], style, color=TARGET_COLORS[i % len(TARGET_COLORS)], lw=1.5,
                    label=label if i == 0 else None)
    s0 = np.asarray(start_y).reshape(-1, 2)[: spec.ntarget]
    g = np.asarray(goal_s).reshape(-1, 2)
    ax.plot(s0[:, 0], s0[:, 1], "ko", mfc="none", ms=8, label="initial")
    ax.plot(g[:, 0], g[:, 1], "k*", ms=10, label="desired")
    ax.set_xlim(0, width)
    ax.set_ylim(height, 0)
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="lower right")


def save(fig, path):
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
