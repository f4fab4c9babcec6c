"""How far can an obstacle corner that leaves the image be carried by a linear model? (issue 20)

World side, ground truth only (true projections and true Jacobians by ``jax.jacfwd``): for
configurations near the start-goal region with the whole target in view, every obstacle corner
that is inside the image at ``q`` and outside it at ``q + dq`` (``|dq|`` one of ``STEPS``, random
directions) is predicted as ``o(q) + J(q) dq`` with the *exact* Jacobian. The table gives the
corners' travel and the prediction error relative to it: the best any Jacobian-based carry of a
corner beyond the border can do (a fitted Jacobian adds its own error on top).

A second table bounds every rule of that kind from above: each corner at its *true* position, those
beyond the border taken as discs of radius ``g`` times their distance beyond it (``GROWTHS``), and the
share of truly clear configurations (no target point hidden by ray casts, true hull distance >= 5 px)
that the 10 px occlusion test then calls free, against today's rule (fewer than three corners in the
image: undecidable), with the truly hidden ones called free (missed).

    python experiments/obstacle_carry.py [--variants 2] [--n 2048]

Writes ``experiments/results/obstacle_carry.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time

import jax
import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from vmrrt.app.provenance import device, git_commit  # noqa: E402
from vmrrt.world.grade import target_in_view  # noqa: E402

STEPS = (0.03, 0.06, 0.12, 0.24)  # rad; the planner's extension step is 0.12
GROWTHS = (0.25, 0.5, 1.0, 1.5)  # disc radius per px beyond the image border
AXES = 720  # separating directions of the disc-hull distance
BATCH = 1024


def scenes(n_variants: int):
    import vmrrt
    from vmrrt.world.scenegen import generate

    out = [vmrrt.load_scene(os.path.join(ROOT, "scenes", "wam_occlusion.xml"))]
    directory = tempfile.mkdtemp(prefix="vmrrt_variants_")
    out += [generate(seed, directory)[0] for seed in range(n_variants)]
    return out


def sample(scene, world, rng, n):
    """n configurations about the start-goal segment (0.3 rad spread) with every target point in view."""
    spec, lo, hi = scene.spec, *scene.spec.limits
    out = []
    while sum(len(x) for x in out) < n:
        t = rng.uniform(-0.2, 1.2, (BATCH, 1))
        q = np.clip(scene.start_q + t * (scene.goal_q - scene.start_q) + rng.normal(0, 0.3, (BATCH, spec.nq)), lo, hi)
        q = q.astype(np.float32)
        out.append(q[target_in_view(np.asarray(world.features(q)), spec)])
    return np.concatenate(out)[:n]


def carry_table(scene, world, q0, rng) -> list[dict]:
    spec = scene.spec
    W, H = spec.image_size
    nob = spec.nobstacle
    f0 = np.asarray(world.features(q0))[:, spec.ns:].reshape(-1, nob, 2)
    J0 = np.asarray(world.jacobian(q0))[:, spec.ns:].reshape(-1, nob, 2, spec.nq)
    inside = lambda f: (f[..., 0] >= 0) & (f[..., 0] <= W) & (f[..., 1] >= 0) & (f[..., 1] <= H)  # noqa: E731
    rows = []
    for step in STEPS:
        d = rng.normal(size=q0.shape)
        d = step * d / np.linalg.norm(d, axis=1, keepdims=True)
        f1 = np.asarray(world.features((q0 + d).astype(np.float32)))[:, spec.ns:].reshape(-1, nob, 2)
        lin = f0 + np.einsum("nipj,nj->nip", J0, d)
        travel = np.linalg.norm(lin - f0, axis=-1)
        err = np.linalg.norm(lin - f1, axis=-1)
        m = inside(f0) & ~inside(f1) & np.isfinite(err) & (travel > 1.0)
        r = err[m] / travel[m]
        rows.append(dict(step_rad=step, corners=int(m.sum()), travel_px_median=float(np.median(travel[m])),
                         error_over_travel_median=float(np.median(r)), error_over_travel_p99=float(np.quantile(r, 0.99)),
                         error_over_travel_max=float(r.max())))
    return rows


def hull_gap(t, o, r) -> np.ndarray:
    """Signed distance between conv(t) and conv of the discs (o, r), by separating axes: (N,) px.

    t (N, nt, 2), o (N, nob, 2), r (N, nob); both sets convex, so the largest gap over the unit axes is
    the distance when they are apart and minus the penetration depth when they overlap (AXES directions:
    slightly below the exact value)."""
    a = np.linspace(0.0, 2 * np.pi, AXES, endpoint=False)
    n = np.stack([np.cos(a), np.sin(a)], 1)  # (A, 2)
    lo_t = np.min(np.einsum("nkd,ad->nak", t, n), axis=2)
    hi_o = np.max(np.einsum("nkd,ad->nak", o, n) + r[:, None, :], axis=2)
    return np.max(lo_t - hi_o, axis=1)


def disc_bound(scene, world, q) -> dict:
    spec = scene.spec
    W, H = spec.image_size
    f = np.asarray(world.features(q)).reshape(len(q), -1, 2).astype(np.float64)
    t, o = f[:, : spec.ntarget], f[:, spec.ntarget:]
    hidden = np.asarray(world.occlusion(q)[1])[:, : spec.ntarget].any(1)
    beyond = np.maximum(np.maximum(-o[..., 0], o[..., 0] - W), np.maximum(-o[..., 1], o[..., 1] - H))
    beyond = np.maximum(beyond, 0.0)
    sd = hull_gap(t, o, np.zeros_like(beyond))
    clear = ~hidden & (sd >= 5.0)
    today = ((beyond == 0).sum(1) >= 3) & (sd >= 10.0)
    out = dict(configurations=len(q), clear=int(clear.sum()), hidden=int(hidden.sum()),
               recall_today=float(np.mean(today[clear])), missed_today=int(np.sum(today & hidden)), disc_rules=[])
    for g in GROWTHS:
        free = hull_gap(t, o, g * beyond) >= 10.0
        out["disc_rules"].append(dict(growth=g, recall=float(np.mean(free[clear])), missed=int(np.sum(free & hidden))))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", type=int, default=2)
    ap.add_argument("--n", type=int, default=2048, help="configurations per scene")
    ap.add_argument("--out", default=os.path.join(ROOT, "experiments", "results", "obstacle_carry.json"))
    a = ap.parse_args(argv)
    from vmrrt.world.camera import World

    t0 = time.time()
    result = dict(commit=git_commit(), device=device(), host=platform.node(), jax=jax.__version__,
                  settings=dict(steps=STEPS, n=a.n, variants=a.variants), scenes=[])
    for i, scene in enumerate(scenes(a.variants)):
        world = World(scene)
        rng = np.random.default_rng(i)
        q = sample(scene, world, rng, a.n)
        row = dict(scene=scene.name, carry=carry_table(scene, world, q, rng), disc_bound=disc_bound(scene, world, q))
        result["scenes"].append(row)
        print(f"{scene.name}: {len(q)} configurations")
        print("  step rad | corners leaving | travel px (median) | error / travel: median  p99  max")
        for c in row["carry"]:
            print(f"  {c['step_rad']:8.2f} | {c['corners']:15d} | {c['travel_px_median']:18.0f} | "
                  f"{c['error_over_travel_median']:.3f}  {c['error_over_travel_p99']:.3f}  {c['error_over_travel_max']:.3f}")
        b = row["disc_bound"]
        print(f"  truly clear {b['clear']}, hidden {b['hidden']}; today's rule: recall {b['recall_today']:.3f} "
              f"(missed {b['missed_today']}); exact corners, discs of g x their distance beyond the border:")
        print("  " + "; ".join(f"g {d['growth']}: recall {d['recall']:.3f} (missed {d['missed']})" for d in b["disc_rules"]))
    result["wall_s"] = time.time() - t0
    os.makedirs(os.path.dirname(a.out), exist_ok=True)
    with open(a.out, "w") as fh:
        json.dump(result, fh, indent=1)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
