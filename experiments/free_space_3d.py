"""The paper's Fig. 2 in 3-D: free and occupied visual-motor space over three joints, with a plan through it.

Three joints vary over a grid around the plan (the fourth stays at the start's value); each grid
configuration is classified twice, as ``experiments/free_space_slice.py`` does on a 2-D slice: by the
planner's image-space validity on the camera's noise-free readings and the true Jacobian (left), and
by ground truth, 3-D ray casts and true projections (right). Occupied space is drawn by cause
(occlusion, field of view, occlusion undecidable for want of obstacle points, joint limits); free space
is left empty, and of occupied space only its surface is drawn (occupied points with a free neighbour). Over it: the planned path, both trees (start tree blue, goal tree green), and the memory
samples the planner labelled outliers (red crosses), all from one ``vmrrt.plan`` at the given outlier
ratio. The plan moves all four joints: its nodes are drawn at their first three joints (projected).

    python experiments/free_space_3d.py                 # flagship, seed 0, 20 % outliers, 0.5 px
    python experiments/free_space_3d.py --n 28 --joints 0 1 3

Writes ``docs/free_space_3d.png``, ``docs/free_space_3d.html`` (the same points to turn by hand in a
browser: drag to rotate, a button switches planner and ground truth; no network needed) and
``experiments/results/free_space_3d.json`` (class counts and how the two classifications agree).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from free_space_slice import CLASSES, classify, ground_truth  # noqa: E402

import vmrrt  # noqa: E402
from vmrrt.app.provenance import git_commit  # noqa: E402
from vmrrt.model_free.validity import UNDECIDED_PX, check_points  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHOWN = ("occlusion", "field of view", "occlusion undecidable (too few obstacle points)", "joint limit",
         "missing reading", "singular")  # occupied classes drawn; "free" is not


def grid(scene, plan, joints, n, pad):
    """Grid configurations (n^3, nq) over the box of start, goal and the path in ``joints`` (padded, within the
    limits); the other joints at the start's value. Returns q and the three axes."""
    lo, hi = scene.spec.limits
    pts = np.concatenate([p for p in (scene.start_q[None], scene.goal_q[None], plan.q) if len(p)])
    axes = []
    for j in joints:
        a, b = pts[:, j].min() - pad, pts[:, j].max() + pad
        axes.append(np.linspace(max(a, lo[j]), min(b, hi[j]), n))
    G = np.meshgrid(*axes, indexing="ij")
    q = np.tile(scene.start_q, (G[0].size, 1))
    for j, g in zip(joints, G):
        q[:, j] = g.ravel()
    return q.astype(np.float32), axes


def boundary(cls: np.ndarray, n: int) -> np.ndarray:
    """Occupied grid points with a free 6-neighbour (the surface of occupied space), (n^3,) bool."""
    occ = (cls != 0).reshape(n, n, n)
    free = np.pad(~occ, 1, constant_values=False)
    near = np.zeros_like(occ)
    for ax in range(3):
        for d in (-1, 1):
            near |= np.roll(free, d, axis=ax)[1:-1, 1:-1, 1:-1]
    return (occ & near).ravel()


def inside(p, axes) -> bool:
    return all(a[0] <= v <= a[-1] for v, a in zip(p, axes))


def tree_segments(plan, joints, axes):
    """Per tree: segments (S, 2, 3) between alive nodes and their parents in ``joints``, both ends inside the box."""
    out = {}
    for name, t in plan.trees.items():
        q, parent = np.asarray(t["q"]), np.asarray(t["parent"])
        alive = np.asarray(t.get("alive", np.ones(len(q), bool)))
        kids = [k for k in range(len(q)) if parent[k] >= 0 and alive[k] and alive[parent[k]]
                and inside(q[k][joints], axes) and inside(q[parent[k]][joints], axes)]
        out[name] = np.stack([np.stack([q[parent[k]][list(joints)], q[k][list(joints)]]) for k in kids]) if kids \
            else np.zeros((0, 2, 3))
    return out


def draw(path_png, scene, joints, q, n, axes, classes, titles, plan, segs):
    names = [n for n, _ in CLASSES]
    colour = dict(CLASSES)
    colour["occlusion"], colour["field of view"] = "#e67e22", "#5dade2"
    fig = plt.figure(figsize=(15, 6.6))
    for i, (cls, title) in enumerate(zip(classes, titles)):
        ax = fig.add_subplot(1, 2, i + 1, projection="3d")
        edge = boundary(cls, n)
        for name in SHOWN:
            sel = (cls == names.index(name)) & edge
            if sel.any():
                ax.scatter(*(q[sel][:, j] for j in joints), s=4, alpha=0.12 if name != "occlusion" else 0.35,
                           color=colour[name], depthshade=False, label=name)
        for tname, c in (("start", "tab:blue"), ("goal", "tab:green")):
            for a, b in segs.get(tname, []):
                ax.plot(*zip(a, b), color=c, lw=0.6, alpha=0.7)
        if plan.solved:
            ax.plot(*(plan.q[:, j] for j in joints), color="k", lw=2.5, label="planned path")
        out_q = np.array([p for p in plan.outlier_q if inside(p[joints], axes)]).reshape(-1, scene.spec.nq)
        if len(out_q):
            ax.scatter(*(out_q[:, j] for j in joints), marker="x", s=10, alpha=0.7, color="red",
                       label="outlier-labelled samples")
        for qk, m, lab in ((scene.start_q, "o", "start"), (scene.goal_q, "*", "goal")):
            ax.scatter(*([qk[j]] for j in joints), marker=m, s=90, color="w", edgecolor="k", depthshade=False, label=lab)
        ax.set(xlabel=f"J{joints[0] + 1} (rad)", ylabel=f"J{joints[1] + 1} (rad)", zlabel=f"J{joints[2] + 1} (rad)",
               title=title)
        ax.view_init(elev=22, azim=-58)
    handles = [Line2D([], [], ls="", marker="o", color=colour[n], label=n) for n in SHOWN if any((c == names.index(n)).any() for c in classes)]
    handles += [Line2D([], [], color="tab:blue", label="start tree"), Line2D([], [], color="tab:green", label="goal tree"),
                Line2D([], [], color="k", lw=2.5, label="planned path (projected)"),
                Line2D([], [], ls="", marker="x", color="red", label="outlier-labelled samples")]
    fixed = ", ".join(f"J{k + 1} = {scene.start_q[k]:.2f}" for k in range(scene.spec.nq) if k not in joints)
    fig.suptitle(f"{scene.name}: the surface of occupied visual-motor space over three joints ({fixed}); plan seed {plan.seed}")
    fig.legend(handles=handles, loc="lower center", ncol=4, fontsize=8)
    fig.tight_layout(rect=(0, 0.08, 1, 0.95))
    fig.savefig(path_png, dpi=120)
    plt.close(fig)


HTML = """<!doctype html><meta charset="utf-8"><title>TITLE</title>
<style>body{font:13px sans-serif;margin:8px}canvas{border:1px solid #ccc;cursor:grab}</style>
<p><b>TITLE</b><br>drag to rotate, wheel to zoom. <button id="sw">show ground truth</button> <span id="what"></span></p>
<canvas id="c" width="900" height="680"></canvas><p id="leg"></p>
<script>
const D = DATA;
let view = 0, yaw = -0.9, pitch = 0.45, zoom = 1, drag = null;
const c = document.getElementById("c"), g = c.getContext("2d");
const lo = D.lo, hi = D.hi, mid = lo.map((v, i) => (v + hi[i]) / 2), span = Math.max(...hi.map((v, i) => v - lo[i]));
function P(p) {  // world -> screen
  let x = (p[0] - mid[0]) / span, y = (p[1] - mid[1]) / span, z = (p[2] - mid[2]) / span;
  let X = Math.cos(yaw) * x - Math.sin(yaw) * y, Y = Math.sin(yaw) * x + Math.cos(yaw) * y;
  let Z = Math.cos(pitch) * z - Math.sin(pitch) * Y;
  return [c.width / 2 + X * 520 * zoom, c.height / 2 - Z * 520 * zoom];
}
function draw() {
  g.clearRect(0, 0, c.width, c.height);
  const pts = D.points[view];
  for (const k in pts) { g.fillStyle = D.colours[k]; g.globalAlpha = k == "occlusion" ? 0.35 : 0.18;
    for (const p of pts[k]) { const s = P(p); g.fillRect(s[0] - 1.5, s[1] - 1.5, 3, 3); } }
  g.globalAlpha = 0.8;
  for (const [t, col] of [["start", "#1f77b4"], ["goal", "#2ca02c"]]) { g.strokeStyle = col; g.lineWidth = 1;
    for (const [a, b] of D.trees[t] || []) { const A = P(a), B = P(b); g.beginPath(); g.moveTo(...A); g.lineTo(...B); g.stroke(); } }
  g.globalAlpha = 1; g.strokeStyle = "#000"; g.lineWidth = 3; g.beginPath();
  D.path.forEach((p, i) => { const s = P(p); i ? g.lineTo(...s) : g.moveTo(...s); }); g.stroke();
  g.strokeStyle = "red"; g.lineWidth = 1.5;
  for (const p of D.outliers) { const s = P(p); g.beginPath(); g.moveTo(s[0] - 3, s[1] - 3); g.lineTo(s[0] + 3, s[1] + 3);
    g.moveTo(s[0] + 3, s[1] - 3); g.lineTo(s[0] - 3, s[1] + 3); g.stroke(); }
  for (const [p, lab] of [[D.start, "start"], [D.goal, "goal"]]) { const s = P(p); g.fillStyle = "#fff"; g.strokeStyle = "#000";
    g.beginPath(); g.arc(s[0], s[1], 6, 0, 7); g.fill(); g.stroke(); g.fillStyle = "#000"; g.fillText(lab, s[0] + 8, s[1] - 8); }
  for (let i = 0; i < 3; i++) { const a = lo.slice(), b = lo.slice(); b[i] = hi[i]; const A = P(a), B = P(b);
    g.strokeStyle = "#888"; g.lineWidth = 1; g.beginPath(); g.moveTo(...A); g.lineTo(...B); g.stroke();
    g.fillStyle = "#444"; g.fillText(D.axes[i], B[0] + 4, B[1]); }
  document.getElementById("what").textContent = D.titles[view];
}
c.onmousedown = e => drag = [e.clientX, e.clientY]; window.onmouseup = () => drag = null;
window.onmousemove = e => { if (!drag) return; yaw += (e.clientX - drag[0]) * 0.01; pitch += (e.clientY - drag[1]) * 0.01;
  drag = [e.clientX, e.clientY]; draw(); };
c.onwheel = e => { e.preventDefault(); zoom *= e.deltaY < 0 ? 1.1 : 0.9; draw(); };
document.getElementById("sw").onclick = () => { view = 1 - view;
  document.getElementById("sw").textContent = view ? "show planner" : "show ground truth"; draw(); };
document.getElementById("leg").innerHTML = Object.keys(D.colours).map(k =>
  `<span style="color:${D.colours[k]}">&#9632;</span> ${k}`).join(" &nbsp; ") +
  " &nbsp; <span style='color:#1f77b4'>&#9472;</span> start tree &nbsp; <span style='color:#2ca02c'>&#9472;</span> goal tree" +
  " &nbsp; <b>&#9472;</b> planned path &nbsp; <span style='color:red'>&#215;</span> outlier-labelled samples";
draw();
</script>
"""


def write_html(path, title, scene, joints, axes, q, n, classes, titles, plan, segs):
    names = [k for k, _ in CLASSES]
    colour = dict(CLASSES)
    colour["occlusion"], colour["field of view"] = "#e67e22", "#5dade2"
    r = lambda a: np.round(np.asarray(a, float), 3).tolist()  # noqa: E731
    data = dict(
        points=[{k: r(q[(cls == names.index(k)) & boundary(cls, n)][:, joints]) for k in SHOWN
                 if ((cls == names.index(k)) & boundary(cls, n)).any()} for cls in classes],
        colours={n: colour[n] for n in SHOWN}, titles=titles, path=r(plan.q[:, joints]) if plan.solved else [],
        trees={k: r(v) for k, v in segs.items()},
        outliers=[r(p[joints]) for p in plan.outlier_q if inside(p[joints], axes)],
        start=r(scene.start_q[joints]), goal=r(scene.goal_q[joints]), lo=[float(a[0]) for a in axes],
        hi=[float(a[-1]) for a in axes], axes=[f"J{j + 1}" for j in joints])
    with open(path, "w") as fh:
        fh.write(HTML.replace("TITLE", title).replace("DATA", json.dumps(data)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default=os.path.join(ROOT, "scenes", "wam_occlusion.xml"))
    ap.add_argument("--joints", type=int, nargs=3, default=(0, 1, 2), help="the three joints that vary (0-based)")
    ap.add_argument("--n", type=int, default=24, help="grid points per joint")
    ap.add_argument("--pad", type=float, default=0.2, help="rad around the plan's box")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--outliers", type=float, default=0.2)
    ap.add_argument("--noise", type=float, default=0.5)
    ap.add_argument("--margin-rad", type=float, default=0.05)
    ap.add_argument("--png", default=os.path.join(ROOT, "docs", "free_space_3d.png"))
    ap.add_argument("--html", default=os.path.join(ROOT, "docs", "free_space_3d.html"))
    ap.add_argument("--json", default=os.path.join(ROOT, "experiments", "results", "free_space_3d.json"))
    a = ap.parse_args(argv)
    joints = [int(j) for j in a.joints]
    scene = vmrrt.load_scene(a.scene)
    spec = scene.spec
    if len(set(joints)) != 3 or not all(0 <= j < spec.nq for j in joints):
        ap.error(f"--joints needs three distinct joints in 0..{spec.nq - 1}, got {joints}")
    plan = vmrrt.plan(scene, seed=a.seed, outlier_ratio=a.outliers, noise_px=a.noise)
    margin_px = float(plan.settings["margin_px"])
    q, axes = grid(scene, plan, joints, a.n, a.pad)
    world = vmrrt.World(scene)  # noise-free: the planner's rule on clean readings, and ground truth
    res = check_points(spec, q, world.observe(jax.random.key(a.seed), q).y, J=world.jacobian(q), margin_px=margin_px,
                       margin_rad=a.margin_rad)
    planner = np.asarray(res.reasons)
    truth = ground_truth(world, q, a.margin_rad)
    classes = (classify(planner, np.asarray(res.occlusion_margin) == UNDECIDED_PX), classify(truth))
    titles = (f"planner: image-space validity ({margin_px:g} px margin, noise-free readings)",
              "ground truth (3-D ray casts, true projections)")
    segs = tree_segments(plan, joints, axes)
    draw(a.png, scene, joints, q, a.n, axes, classes, titles, plan, segs)
    write_html(a.html, f"{scene.name}: occupied visual-motor space over J{joints[0] + 1}, J{joints[1] + 1}, J{joints[2] + 1}",
               scene, joints, axes, q, a.n, classes, titles, plan, segs)
    names = [n for n, _ in CLASSES]
    free_p, free_t = classes[0] == 0, classes[1] == 0
    occ_t = (truth & int(vmrrt.Reason.OCCLUSION)) != 0
    summary = dict(
        scene=scene.name, joints=joints, n=a.n, seed=a.seed, outlier_ratio=a.outliers, noise_px=a.noise,
        margin_px=margin_px, commit=git_commit(), device=str(jax.devices()[0]), solved=bool(plan.solved),
        waypoints=int(plan.waypoints), tree_sizes=[int(v) for v in plan.tree_sizes],
        outliers_detected=int(plan.outliers_detected), ranges=[[float(x[0]), float(x[-1])] for x in axes],
        planner_counts={n: int(np.sum(classes[0] == k)) for k, n in enumerate(names)},
        truth_counts={n: int(np.sum(classes[1] == k)) for k, n in enumerate(names)},
        truly_free=int(free_t.sum()), truly_free_called_free=int(np.sum(free_t & free_p)),
        truly_occluded=int(occ_t.sum()), truly_occluded_called_free=int(np.sum(occ_t & free_p)))
    os.makedirs(os.path.dirname(a.json), exist_ok=True)
    with open(a.json, "w") as fh:
        json.dump(summary, fh, indent=1)
    print(json.dumps(summary, indent=1))
    print(f"wrote {a.png}, {a.html}, {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
