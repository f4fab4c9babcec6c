"""The ``vmrrt`` command: ``demo``, ``scene``, ``plan``, ``run``, ``sweep`` and ``report``.

Bad arguments and bad scenes end with a one-line error and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import sys


def _probability(text: str) -> float:
    p = float(text)
    if not 0.0 <= p <= 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {text}")
    return p


def _nonnegative(text: str) -> float:
    v = float(text)
    if not v >= 0.0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
    return v


def _positive_int(text: str) -> int:
    v = int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {text}")
    return v


def _seed_range(text: str) -> list[int]:
    a, sep, b = text.partition("-")
    try:
        lo, hi = int(a), int(b if sep else a)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a seed range A-B (e.g. 0-99), got {text!r}") from None
    if lo < 0 or hi < lo:
        raise argparse.ArgumentTypeError(f"must be a range A-B with 0 <= A <= B, got {text!r}")
    return list(range(lo, hi + 1))


def _common(p):
    p.add_argument("scene", help="MJCF scene file, e.g. scenes/wam_occlusion.xml")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--outliers", type=_probability, default=0.0, help="fraction of corrupted measurements")
    p.add_argument("--noise", type=_nonnegative, default=0.0, help="pixel noise standard deviation")
    p.add_argument("--json", metavar="PATH", help="write one JSON object here")


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (no usage dump): ``vmrrt: error: ...``, exit status 2."""

    def error(self, message):
        self.exit(2, f"vmrrt: error: {message} (see 'vmrrt --help')\n")


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="vmrrt", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    d = sub.add_parser("demo", help="the flagship scene end to end, figures to results/demo/")
    d.add_argument("--out", default="results/demo")
    d.add_argument("--seed", type=int, default=0)
    s = sub.add_parser("scene", help="check a scene file and print its model-free spec")
    s.add_argument("scene")
    p = sub.add_parser("plan", help="plan a path in the visual-motor space")
    _common(p)
    _camera(p)
    p.add_argument("--estimator", choices=("huber", "tukey", "ls"), default="tukey")
    p.add_argument("--margin", type=_nonnegative, default=None, help="safety margin in pixels")
    p.add_argument("--out", metavar="PLAN.npz", help="save the plan")
    p.add_argument("--seeds", type=_seed_range, default=None, metavar="A-B",
                   help="plan seeds A..B (inclusive) in one batch; --json writes a JSON array of the plans")
    r = sub.add_parser("run", help="plan (or load, or skip) and execute with uncalibrated visual servoing")
    _common(r)
    _camera(r)
    r.add_argument("--rollouts", type=_positive_int, default=1)
    r.add_argument("--direct", action="store_true", help="servo straight to the goal image, no plan")
    r.add_argument("--plan", metavar="PLAN.npz", help="execute a saved plan")
    w = sub.add_parser("sweep", help="run (or resume) a sweep file into an OMPL benchmark database")
    w.add_argument("file", help="the sweep's TOML file, e.g. experiments/outliers.toml")
    w.add_argument("--db", metavar="PATH", help="SQLite database (default results/<name>.db)")
    w.add_argument("--executor", choices=("local", "process", "ray"), default="local")
    w.add_argument("--address", metavar="ADDR", help="a Ray cluster's address (default: start a local Ray)")
    w.add_argument("--workers", type=_positive_int, default=None, help="processes or Ray CPUs (default: all cores)")
    w.add_argument("--seeds", type=_positive_int, default=None, metavar="N",
                   help="run only the file's first N seeds (a reduced sweep; rerun without it to complete it)")
    t = sub.add_parser("report", help="Markdown and CSV tables and PNG figures from a sweep database")
    t.add_argument("db")
    t.add_argument("--out", metavar="DIR", help="default: <db>-report/ beside the database")
    return parser


def _camera(p) -> None:
    p.add_argument("--camera", choices=("simulated", "rendered"), default="simulated",
                   help="simulated readings (projection, noise, outliers) or rendered images with a marker tracker")


def _emit(obj: dict | list, path: str | None) -> None:
    if path:
        with open(path, "w") as fh:
            json.dump(obj, fh, indent=2)


def _cmd_scene(args) -> None:
    from vmrrt.world.scene import load_scene

    scene = load_scene(args.scene)
    print(f"{scene.name}: {scene.spec}")


def _cmd_demo(args) -> None:
    from vmrrt.app import demo

    demo.main(args.out, seed=args.seed)
    print(f"figures, plan.npz and summary.json in {args.out}/")


def _cmd_plan(args) -> None:
    import vmrrt

    kw = {} if args.margin is None else {"margin_px": args.margin}
    if args.seeds is not None:
        if args.out:
            raise ValueError("--out saves one plan: give --seed, not --seeds")
        plans = vmrrt.plan_batch(args.scene, seeds=args.seeds, outlier_ratio=args.outliers, noise_px=args.noise,
                                 estimator=args.estimator, **kw)
        solved = sum(p.solved for p in plans)
        print(f"{solved}/{len(plans)} solved in {plans[0].batch_time_s:.2f} s ({plans[0].plan_time_s:.3f} s per plan)")
        _emit([p.as_dict() for p in plans], args.json)
        return
    plan = vmrrt.plan(args.scene, seed=args.seed, outlier_ratio=args.outliers, noise_px=args.noise,
                      estimator=args.estimator, camera=args.camera, **kw)
    d = plan.as_dict()
    status = "solved" if d["solved"] else f"not solved ({d['failure_reason']})"
    print(f"{status} in {d['plan_time_s']:.2f} s: {d['waypoints']} waypoints, {d['measurements']} measurements, "
          f"{d['outliers_detected']} outliers detected, {d['exploratory_motions']} exploratory motions")
    if args.out:
        plan.save(args.out)
    _emit(d, args.json)


def _cmd_run(args) -> None:
    import vmrrt

    if args.direct and args.plan:
        raise ValueError("--direct servos without a plan: do not give --plan with it")
    plan = vmrrt.Plan.load(args.plan) if args.plan else None
    result = vmrrt.run(args.scene, seed=args.seed, outlier_ratio=args.outliers, noise_px=args.noise,
                       rollouts=args.rollouts, direct=args.direct, plan=plan, camera=args.camera)
    d = result.as_dict()
    if not d["executed"]:
        print(f"nothing executed: the plan is not solved ({d['failure_reason']})")
    else:
        error = "n/a" if d["final_error_px"] is None else f"{d['final_error_px']:.2f} px"
        print(f"{'direct' if args.direct else 'planned'} UVS: success {d['success_rate']:.0%} of {d['executed']}, "
              f"median final error {error}, failures {d['failure_reasons'] or 'none'}")
    _emit(d, args.json)


def _cmd_sweep(args) -> None:
    from vmrrt.app.driver import sweep
    from vmrrt.app.sweep import load_sweep

    spec = load_sweep(args.file)  # the whole file is checked before anything runs
    if args.seeds is not None:
        spec = spec.first_seeds(args.seeds)
    s = sweep(spec, args.db, executor=args.executor, workers=args.workers, address=args.address)
    print(f"{s.db}: {s.ran} trials run ({s.failed} failed), {s.skipped} already stored, {s.trials} in the sweep, "
          f"{s.seconds:.0f} s")


def _cmd_report(args) -> None:
    from vmrrt.app.report import report

    r = report(args.db, args.out)
    print("\n".join(r["files"]))


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    from vmrrt.world.scene import SceneError

    try:
        {"demo": _cmd_demo, "scene": _cmd_scene, "plan": _cmd_plan, "run": _cmd_run, "sweep": _cmd_sweep,
         "report": _cmd_report}[args.command](args)
    except (SceneError, ValueError, FileNotFoundError, OSError) as e:
        print(f"vmrrt: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
