"""``vmrrt demo``: the flagship scene end to end, written to ``results/demo/``.

Figures: the rendered camera view at start and goal with the delivered (noisy, outlier-laden)
readings drawn on it, and the image path of direct visual servoing with the true Jacobian
entering the obstacle's outline. When the planner and servo are installed (``vmrrt.run``),
direct and planned UVS run side by side on the noisy camera as well.
"""

from __future__ import annotations

import json
import os

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from vmrrt import plots  # noqa: E402
from vmrrt.render import camera_view  # noqa: E402
from vmrrt.scene import load_scene  # noqa: E402
from vmrrt.scenegen import SCENES, _C, check_flagship, direct_servo  # noqa: E402
from vmrrt.world import World  # noqa: E402

FLAGSHIP = os.path.join(SCENES, "wam_occlusion.xml")


def flagship_figure(scene, out_dir, noise_px=0.5, outlier_ratio=0.2, seed=0) -> dict:
    """Start/goal views with readings, and the direct servo's image path; returns the figures' facts."""
    world = World(scene, noise_px=noise_px, outlier_ratio=outlier_ratio)
    keys = np.stack([scene.start_q, scene.goal_q]).astype(np.float32)
    obs = world.observe(jax.random.key(seed), keys)
    batch = np.repeat(keys[:1], 1000, axis=0)
    stats = world.observe(jax.random.key(seed + 1), batch)
    c = _C(scene)
    goal_s = c.features(scene.goal_q)[: scene.spec.ntarget].ravel()
    path = direct_servo(c, scene.start_q, goal_s)
    hidden = np.array([c.hidden_by_obstacle(q)[: scene.spec.ntarget].any() for q in path])
    true_s = np.array([c.features(q)[: scene.spec.ntarget].ravel() for q in path])
    first = int(np.argmax(hidden)) if hidden.any() else len(path) - 1
    report = check_flagship(scene)
    clear_s = []
    for a, b in zip(report.clear_path[:-1], report.clear_path[1:]):
        clear_s += [c.features((1 - t) * a + t * b)[: scene.spec.ntarget].ravel() for t in np.linspace(0, 1, 30)]

    fig, ax = plt.subplots(1, 4, figsize=(17, 3.6))
    plots.draw_image(ax[0], scene.spec, np.asarray(obs.y[0]), image=camera_view(scene, scene.start_q),
                     title=f"start: delivered readings ({noise_px} px noise, {outlier_ratio:.0%} outliers)")
    plots.draw_image(ax[1], scene.spec, c.features(path[first]).ravel(), image=camera_view(scene, path[first]),
                     title=f"direct UVS, step {first}: target point hidden")
    plots.draw_image(ax[2], scene.spec, np.asarray(obs.y[1]), image=camera_view(scene, scene.goal_q),
                     title="goal: the desired image, taught by showing")
    plots.draw_paths(ax[3], scene.spec, {"direct UVS (true J)": true_s, "a clear path": np.array(clear_s)},
                     c.features(scene.start_q).ravel(), goal_s, obstacle_y=c.features(path[first]).ravel(),
                     title=f"image paths: direct UVS occluded on {hidden.mean():.0%} of its steps")
    plots.save(fig, os.path.join(out_dir, "flagship.png"))
    return {
        "scene": scene.path,
        "observed_batch": int(len(batch)),
        "corrupted_fraction": float(np.asarray(stats.corrupted).mean()),
        "direct_true_jacobian_steps": int(len(path)),
        "direct_occluded_fraction": float(hidden.mean()),
        "clear_path_margin_px": report.clear_path_margin_px,
    }


def main(out_dir="results/demo", seed=0) -> dict:
    os.makedirs(out_dir, exist_ok=True)
    scene = load_scene(FLAGSHIP)
    summary = {"world": flagship_figure(scene, out_dir, seed=seed)}
    with open(os.path.join(out_dir, "summary.json"), "w") as fh:
        json.dump(summary, fh, indent=2)
    return summary
