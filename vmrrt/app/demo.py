"""``vmrrt demo``: the flagship scene end to end, written to ``results/demo/``.

The paper's experiment on the flagship scene with 20 % outliers and 0.5 px noise: direct UVS
and planned UVS side by side. Figures: ``flagship.png`` (start and goal views with the delivered
readings, the true-Jacobian direct servo's image path entering the obstacle's outline) and
``direct_vs_planned.png`` (image trajectories of both, the camera view at the start, when the
direct servo loses the target, and at both ends); ``summary.json`` and a one-screen table.
"""

from __future__ import annotations

import json
import os

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from vmrrt.app import plots  # noqa: E402
from vmrrt.world.render import camera_view  # noqa: E402
from vmrrt.world.scene import load_scene  # noqa: E402
from vmrrt.world.scenegen import SCENES, check_flagship, direct_servo  # noqa: E402
from vmrrt.world.truth import Truth  # noqa: E402
from vmrrt.world.camera import World  # noqa: E402

FLAGSHIP = os.path.join(SCENES, "wam_occlusion.xml")


def flagship_figure(scene, out_dir, noise_px=0.5, outlier_ratio=0.2, seed=0) -> dict:
    """Start/goal views with readings, and the direct servo's image path; returns the figures' facts."""
    world = World(scene, noise_px=noise_px, outlier_ratio=outlier_ratio)
    keys = np.stack([scene.start_q, scene.goal_q]).astype(np.float32)
    obs = world.observe(jax.random.key(seed), keys)
    batch = np.repeat(keys[:1], 1000, axis=0)
    stats = world.observe(jax.random.key(seed + 1), batch)
    c = Truth(scene)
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


def paper_experiment(scene, out_dir, *, noise_px=0.5, outlier_ratio=0.2, seed=0) -> dict:
    """Direct and planned UVS side by side on the noisy, outlier-laden camera (one rollout each)."""
    import vmrrt
    from vmrrt.app.run import run as run_uvs

    plan = vmrrt.plan(scene, seed=seed, outlier_ratio=outlier_ratio, noise_px=noise_px)
    plan.save(os.path.join(out_dir, "plan.npz"))
    kw = dict(seed=seed, outlier_ratio=outlier_ratio, noise_px=noise_px, rollouts=1)
    direct = run_uvs(scene, direct=True, **kw)
    planned = run_uvs(scene, plan=plan, **kw) if plan.as_dict()["solved"] else None
    c = Truth(scene)
    nt = scene.spec.ntarget
    goal_s = c.features(scene.goal_q)[:nt].ravel()
    start_y = c.features(scene.start_q).ravel()
    dt = direct.trajectories
    lost = int(dt.first_occluded[0]) if dt.first_occluded[0] >= 0 else int(dt.first_lost[0])
    lost = max(lost, 0)
    d_end = int(direct.grades.steps[0])

    fig, ax = plt.subplots(2, 3, figsize=(15, 8.4))
    plots.draw_paths(ax[0, 0], scene.spec, {"direct UVS, executed": dt.s_true[0, : d_end + 1]}, start_y, goal_s,
                     obstacle_y=c.features(dt.q[0, lost]).ravel(),
                     title=f"direct UVS: {direct.as_dict()['failure_reasons'] or 'success'}")
    if planned is not None:
        pt = planned.trajectories
        p_end = int(planned.grades.steps[0])
        plots.draw_paths(ax[0, 1], scene.spec, {"planned (image waypoints)": np.asarray(plan.s),
                                                "planned UVS, executed": pt.s_true[0, : p_end + 1]},
                         start_y, goal_s, title=f"planned UVS: {planned.as_dict()['failure_reasons'] or 'success'}")
        end_q = pt.q[0, p_end]
    else:
        ax[0, 1].set_title(f"no plan: {plan.as_dict()['failure_reason']}", fontsize=8)
        end_q = scene.start_q
    plots.draw_image(ax[0, 2], scene.spec, start_y, image=camera_view(scene, scene.start_q), title="camera at the start")
    plots.draw_image(ax[1, 0], scene.spec, c.features(dt.q[0, lost]).ravel(), image=camera_view(scene, dt.q[0, lost]),
                     title=f"direct UVS loses the target (step {lost})")
    plots.draw_image(ax[1, 1], scene.spec, c.features(dt.q[0, d_end]).ravel(), image=camera_view(scene, dt.q[0, d_end]),
                     title=f"direct UVS at its end (step {d_end})")
    plots.draw_image(ax[1, 2], scene.spec, c.features(end_q).ravel(), image=camera_view(scene, end_q),
                     title="planned UVS at its end")
    plots.save(fig, os.path.join(out_dir, "direct_vs_planned.png"))
    rows = {"direct": direct.as_dict(), "planned": planned.as_dict() if planned is not None else plan.as_dict()}
    return rows


def _table(rows: dict) -> str:
    keys = ("solved", "plan_time_s", "waypoints", "measurements", "outliers_detected", "success_rate",
            "final_error_px", "min_true_occlusion_margin_px", "min_true_fov_margin_px", "failure_reasons")
    fmt = lambda v: f"{v:.2f}" if isinstance(v, float) else str(v)
    lines = [f"{'':32s}" + "".join(f"{name:>16s}" for name in rows)]
    lines += [f"{k:32s}" + "".join(f"{fmt(r.get(k)):>16s}" for r in rows.values()) for k in keys]
    return "\n".join(lines)


def main(out_dir="results/demo", seed=0) -> dict:
    os.makedirs(out_dir, exist_ok=True)
    scene = load_scene(FLAGSHIP)
    summary = {"world": flagship_figure(scene, out_dir, seed=seed)}
    summary["uvs"] = paper_experiment(scene, out_dir, seed=seed)
    with open(os.path.join(out_dir, "summary.json"), "w") as fh:
        json.dump(summary, fh, indent=2)
    print(_table(summary["uvs"]))
    return summary
