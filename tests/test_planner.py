"""The robust visual-motor BiRRT: model-free contract, input checks, determinism, compilations,
path order across the two trees, save/load, and a pinhole observer without MuJoCo.

The statistical tests over seeded problems (success rates, dense ground-truth re-checks,
outlier levels, least squares) live in test_planner_stats.py.
"""

import dataclasses
import os
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import vmrrt
from vmrrt.model_free.compile_clock import TRACES, compile_count
from vmrrt.model_free.memory import Memory
from vmrrt.model_free.planner import Plan, PlannerSettings, define, loop, plan_with
from vmrrt.model_free.planner.path import path_nodes
from vmrrt.model_free.planner.proposals import argmin_filled
from vmrrt.model_free.planner.state import CUT_Q, PlannerState, Stat, Status
from vmrrt.model_free.teach import teach_consensus
from vmrrt.model_free.planner.finish import WINDOW, edge_slots, finish_paths, shortcut_one, usable_edges
from vmrrt.model_free.planner.smooth import path_length
from vmrrt.model_free.validity import Thresholds, check_edge
from vmrrt.types import Spec

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FLAGSHIP = os.path.join(ROOT, "scenes", "wam_occlusion.xml")
BLOCKED = os.path.join(ROOT, "scenes", "wam_blocked.xml")
SHORT = PlannerSettings(max_rounds=12)  # a round budget: reproducible, cheap


@pytest.fixture(scope="module")
def flagship():
    scene = vmrrt.load_scene(FLAGSHIP)
    world = vmrrt.World(scene, noise_px=0.5, outlier_ratio=0.2)
    problem = define(jax.random.key(1), world.observer(), scene.spec, scene.start_q, scene.goal_q, SHORT)
    return scene, world, problem


def _plan(problem, settings=SHORT, seed=0, observer=None):
    return plan_with(observer or problem.observer, problem.spec, problem.start_y, problem.goal_s, problem.memory,
                     start_q=problem.start_q, goal_q=problem.goal_q, settings=settings, seed=seed)


def _same(a: Plan, b: Plan):
    for name in ("start", "goal"):
        for k, v in a.trees[name].items():
            np.testing.assert_array_equal(v, b.trees[name][k], err_msg=f"{name}.{k}")
    np.testing.assert_array_equal(a.q, b.q)
    assert a.measurements == b.measurements and a.rounds == b.rounds


def test_same_seed_same_plan_and_grading_fields_do_not_matter(flagship):
    scene, world, problem = flagship
    a = _plan(problem)
    # randomise every grading face of the world: the planner must never look at them
    rng = np.random.default_rng(1)
    saved = {n: getattr(world, n) for n in ("features", "jacobian", "occlusion", "contacts")}
    try:
        world.features = lambda q: jnp.asarray(rng.normal(size=(len(q), scene.spec.ny)))
        world.jacobian = lambda q: jnp.asarray(rng.normal(size=(len(q), scene.spec.ny, scene.spec.nq)))
        world.occlusion = lambda q: (rng.random((len(q), scene.spec.npts)) < 0.5,) * 2
        world.contacts = lambda q: rng.random(len(q)) < 0.5
        b = _plan(problem)
    finally:
        for n, f in saved.items():
            setattr(world, n, f)
    _same(a, b)
    assert a.tree_sizes.sum() > 2, "the trees should grow in 12 rounds"
    c = _plan(problem, seed=1)
    assert not all(np.array_equal(a.trees["start"]["q"], c.trees["start"]["q"]) for _ in [0]) or a.rounds == 0


def test_compilations_flat_across_rounds_and_plans(flagship):
    _, _, problem = flagship
    # a solved plan traces every kernel; which seeds solve in 40 rounds depends on the CPU's arithmetic (XLA
    # compiles for the host's instruction set), so the first solved one of a few
    warm = next((p for p in (_plan(problem, settings=SHORT.replace(max_rounds=40), seed=s) for s in (3, 6, 7, 8, 9))
                 if p.solved), None)
    assert warm is not None, "none of seeds 3, 6-9 solved the flagship in 40 rounds"
    traces = dict(TRACES)
    _plan(problem, settings=SHORT.replace(max_rounds=40), seed=5)  # may compile its path-length bucket (finishing)
    assert {k: v for k, v in TRACES.items() if k != "finish"} == {k: v for k, v in traces.items() if k != "finish"}
    traces = dict(TRACES)  # the round kernel and the checks: once per scene and settings shape
    n_compiled = compile_count()
    _plan(problem, settings=SHORT.replace(max_rounds=40), seed=5)
    _plan(problem, settings=SHORT.replace(max_rounds=5, margin_px=12.0, step=0.1), seed=4)  # traced values change
    assert dict(TRACES) == traces
    assert compile_count() == n_compiled  # nothing at all compiles again


def test_invalid_inputs_refused(flagship):
    scene, _, problem = flagship
    spec = problem.spec
    bad_start = problem.start_y.copy()
    bad_start[: spec.ns : 2] += 600.0  # the target leaves the image
    with pytest.raises(ValueError, match="start is invalid.*FOV"):
        plan_with(problem.observer, spec, bad_start, problem.goal_s, problem.memory, start_q=problem.start_q,
                  goal_q=problem.goal_q, settings=SHORT)
    nan_start = problem.start_y.copy()
    nan_start[0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        plan_with(problem.observer, spec, nan_start, problem.goal_s, problem.memory, start_q=problem.start_q,
                  goal_q=problem.goal_q, settings=SHORT)
    with pytest.raises(ValueError, match="goal_s must have shape"):
        plan_with(problem.observer, spec, problem.start_y, problem.goal_s[:4], problem.memory,
                  start_q=problem.start_q, goal_q=problem.goal_q, settings=SHORT)
    with pytest.raises(ValueError, match="start_q"):
        plan_with(problem.observer, spec, problem.start_y, problem.goal_s, problem.memory,
                  start_q=np.full(spec.nq, np.nan), goal_q=problem.goal_q, settings=SHORT)
    with pytest.raises(ValueError, match="unknown estimator"):
        PlannerSettings(estimator="median")
    with pytest.raises(ValueError, match="grow_L must be in"):
        PlannerSettings(grow_L=17)  # coarser than the path check
    # a goal image that the obstacle covers is refused before planning, with its reason
    occluded = problem.goal_s.copy()
    o = np.asarray(problem.memory.y[5:10, spec.ns:]).reshape(5, -1, 2)  # the goal's teaching readings
    with warnings.catch_warnings():  # obstacle corners hidden in all five readings have no median
        warnings.simplefilter("ignore", RuntimeWarning)
        centre = np.nanmedian(np.nanmedian(o, axis=0), axis=0)
    occluded = (occluded.reshape(-1, 2) - occluded.reshape(-1, 2).mean(0) + centre).reshape(-1)
    with pytest.raises(ValueError, match="goal is invalid"):
        plan_with(problem.observer, spec, problem.start_y, occluded, problem.memory, start_q=problem.start_q,
                  goal_q=problem.goal_q, settings=SHORT)


def _solved_path(problem, st):
    """The final state of a solved plan (the first of seeds 0-3), its raw path checked for order over tree
    edges and the connection; (state, seed)."""
    for seed in range(4):
        s0 = loop.initial_state(problem.spec, problem.start_y, problem.goal_s, problem.memory, start_q=problem.start_q,
                                goal_q=problem.goal_q, settings=st, key=jax.random.key(seed))
        s, _ = loop.run(problem.observer, problem.spec, s0, st, "device")
        s = jax.device_get(s)
        if int(s.status) == Status.SOLVED:
            break
    assert int(s.status) == Status.SOLVED, Status(int(s.status)).describe(st)
    tree, node, K, fits = jax.device_get(path_nodes(jax.device_put(s), s.path_q.shape[0]))
    assert fits and K == s.path_n
    tree, node = tree[:K], node[:K]
    rows = s.row[tree, node].tolist()
    assert rows[0] == -1 and rows[-1] == -2, "start first, goal last"
    assert len(set(rows)) == len(rows), "no data point twice"
    w, n_x, n_y, shared = s.solution.tolist()
    for (ta, a), (tb, b) in zip(zip(tree[:-1], node[:-1]), zip(tree[1:], node[1:])):
        if ta == tb:
            assert s.parent[ta, b] == a or s.parent[ta, a] == b, f"{ta}:{a}-{b} is no tree edge"
        else:
            # the connection joins the trees; when its two nodes hold one data point (shared), the path
            # keeps tree w's and goes on to the other node's parent
            other = int(s.parent[1 - w, n_y]) if shared else n_y
            assert {(ta, a), (tb, b)} == {(w, n_x), (1 - w, other)}, "only the connection joins the trees"
    if shared:
        assert s.row[w, n_x] == s.row[1 - w, n_y], "a shared connection is one data point in both trees"
    assert s.alive[tree, node].all()
    # the assembled path (path-consistent Jacobians) passes the fine check at L points, although the
    # trees grew with the coarse one at grow_L
    q, y, J = s.path_q[:K], s.path_y[:K], s.path_J[:K]
    np.testing.assert_array_equal(q, s.tq[tree, node])
    np.testing.assert_array_equal(y, s.ty[tree, node])
    assert st.grow_L < st.L
    e = vmrrt.check_edges(problem.spec, q[:-1], y[:-1], J[:-1], q[1:], y[1:], J[1:], L=st.L, margin_px=st.margin_px,
                          margin_rad=st.margin_rad, min_singular=st.min_singular, singular=True)
    assert bool(np.all(np.asarray(e.valid)))
    np.testing.assert_allclose(q[0], problem.start_q)
    np.testing.assert_allclose(q[-1], problem.goal_q)
    return s, seed


def test_few_fit_and_connect_slots_defer_and_still_connect(pinhole):
    """With 2 fit slots and 1 connect slot per round, matched extension ends wait for a later round and
    grown extensions go without a connect attempt; the path is still in order over checked edges."""
    problem, st = pinhole
    s, _ = _solved_path(problem, st.replace(fit_slots=2, connect_slots=1, max_rounds=600))
    assert s.stats[Stat.DEFERRED] > 0 and s.stats[Stat.UNCONNECTED] > 0, s.stats


def test_path_order_across_trees_and_save_load(pinhole, tmp_path):
    problem, st = pinhole
    _, seed = _solved_path(problem, st)
    # save / load round trip of a solved plan
    p = _plan(problem, settings=st, seed=seed)
    assert p.solved, p.failure_reason
    path = tmp_path / "plan.npz"
    p.save(path)
    p2 = Plan.load(path)
    for f in ("q", "s", "o", "J", "edge_fov_margin", "edge_occlusion_margin", "tree_sizes", "outlier_q"):
        np.testing.assert_array_equal(getattr(p, f), getattr(p2, f))
    assert p.outlier_q.shape == (p.outliers_detected, p.q.shape[1])
    for n in ("solved", "failure_reason", "rounds", "samples", "measurements", "outliers_detected", "plan_time_s",
              "settings", "seed", "scene"):
        assert getattr(p, n) == getattr(p2, n), n
    _same(p, p2)
    d = p2.as_dict()
    assert set(d) == {"scene", "seed", "solved", "plan_time_s", "waypoints", "path_q", "path_s", "min_fov_margin_px",
                      "min_occlusion_margin_px", "measurements", "outliers_detected", "exploratory_motions",
                      "failure_reason", "mode", "rounds", "samples", "batch_time_s"}
    assert d["waypoints"] == len(d["path_q"]) == len(d["path_s"]) and d["min_fov_margin_px"] >= st.margin_px


def test_blocked_scene_terminates_with_reason():
    st = PlannerSettings(max_rounds=60)
    p = vmrrt.plan(BLOCKED, seed=0, noise_px=0.5, settings=st)
    assert not p.solved
    assert p.rounds <= st.max_rounds and "round budget" in p.failure_reason
    assert p.as_dict()["failure_reason"] and p.waypoints == 0


# ---- a pinhole observer without MuJoCo -----------------------------------------------------------

PIN_SPEC = Spec(q_low=(-1.0,) * 4, q_high=(1.0,) * 4, image_size=(640, 480), ntarget=4, nobstacle=0)
PIN_TARGET = jnp.array([[0.12, 0.10, 0.0], [-0.1, 0.11, 0.0], [-0.11, -0.09, 0.0], [0.1, -0.12, 0.0]])


def pinhole_observer(key, q):
    """A 4-DOF camera arm: base yaw and pitch swing a 1.5 m boom, the elbow changes its length, the
    wrist rolls the camera; the camera looks at the target plane z = 0 through a 400 px pinhole."""
    yaw, pitch, ext, roll = (q[:, i] for i in range(4))
    r = 1.5 + 0.2 * ext
    pos = jnp.stack([r * jnp.sin(0.4 * yaw), r * jnp.sin(0.3 * pitch), -r * jnp.cos(0.4 * yaw) * jnp.cos(0.3 * pitch)], -1)
    rel = PIN_TARGET[None] - pos[:, None]  # (B, 4, 3) camera at pos looking along +z (roughly at the target)
    c, s = jnp.cos(0.5 * roll)[:, None], jnp.sin(0.5 * roll)[:, None]
    x, y = c * rel[..., 0] - s * rel[..., 1], s * rel[..., 0] + c * rel[..., 1]
    z = rel[..., 2]
    u, v = 320 + 400 * x / z, 240 - 400 * y / z
    noise = 0.3 * jax.random.normal(key, u.shape + (2,))
    return (jnp.stack([u, v], -1) + noise).reshape(q.shape[0], -1)


@pytest.fixture(scope="module")
def pinhole():
    st = PlannerSettings(max_rounds=150, prefill_centres=24)
    start, goal = np.array([-0.6, -0.3, 0.0, -0.4], np.float32), np.array([0.6, 0.4, 0.3, 0.5], np.float32)
    return define(jax.random.key(0), pinhole_observer, PIN_SPEC, start, goal, st), st


def test_plans_against_a_pinhole_observer_without_mujoco(pinhole):
    problem, st = pinhole
    assert isinstance(problem.memory, Memory)
    p = plan_with(pinhole_observer, PIN_SPEC, problem.start_y, problem.goal_s, problem.memory, start_q=problem.start_q,
                  goal_q=problem.goal_q, settings=st, seed=0)
    assert p.solved, p.failure_reason
    np.testing.assert_allclose(p.q[0], problem.start_q)
    np.testing.assert_allclose(p.q[-1], problem.goal_q)
    truth = np.asarray(pinhole_observer(jax.random.key(9), jnp.asarray(p.q)))
    assert np.all(np.abs(truth[:, 0::2] - 320) < 320) and np.all(np.abs(truth[:, 1::2] - 240) < 240)


def test_smoothing_shortens_and_keeps_every_margin(pinhole):
    problem, st = pinhole
    rough = _plan(problem, settings=st.replace(smooth=False), seed=0)
    smooth_plan = _plan(problem, settings=st, seed=0)
    assert rough.solved and smooth_plan.solved
    np.testing.assert_array_equal(rough.trees["start"]["q"], smooth_plan.trees["start"]["q"])  # same search
    assert path_length(smooth_plan.q) <= path_length(rough.q)
    assert np.all(smooth_plan.edge_fov_margin >= st.margin_px)
    # a zig-zag through free space comes out shorter, its ends fixed, every edge passing the check
    J = np.asarray(jax.vmap(jax.jacfwd(lambda q: pinhole_observer(jax.random.key(0), q[None])[0]))(
        jnp.asarray(rough.q[:1])))[0]
    t = np.linspace(0.0, 1.0, 7)[:, None]
    q = (problem.start_q * (1 - t) + 0.6 * problem.start_q * t).astype(np.float32)
    q[1:-1:2, 1] += 0.04
    y = np.asarray(pinhole_observer(jax.random.key(0), jnp.asarray(q)))
    Js = np.broadcast_to(J, (len(q),) + J.shape).copy()
    out = finish_paths(problem.spec, st.replace(shortcut=False), [(q, y, Js)])[0]
    assert out["smoothed"], "a free zig-zag should smooth"
    qs = out["q"]
    assert len(qs) == len(q)
    np.testing.assert_array_equal(qs[[0, -1]], q[[0, -1]])
    assert path_length(qs) < path_length(q) and np.all(out["fov_margin"] >= st.margin_px)
    assert np.all(np.linalg.norm(qs - q, axis=1) <= st.smooth_radius + 1e-6)
    # the shortcut alone drops the zig-zag's corners
    cut = finish_paths(problem.spec, st.replace(smooth=False), [(q, y, Js)])[0]
    assert len(cut["q"]) < len(q) and not cut["smoothed"]
    # a path whose edges fail the check is never "finished" into one that is claimed valid
    far = y.copy()
    far[:, 0::2] += 700.0  # every target point outside the image
    with pytest.raises(RuntimeError, match="fails its own check"):
        finish_paths(problem.spec, st, [(q, far, Js)])


def _shortest_over_checked_edges(spec, q, y, J, th, shortcut_max, L, pairs=None):
    """Reference shortcut: the pairs (i, j) within WINDOW that are the path's own edges or within shortcut_max
    (or only ``pairs``) all checked (one batched call), the shortest path over those that pass by dynamic
    programming; returns (kept waypoints, the checked pairs' validity {(i, j): bool})."""
    K = len(q)
    cand = [(j - w, j) for j in range(1, K) for w in range(1, WINDOW + 1)
            if j - w >= 0 and (w == 1 or np.linalg.norm(q[j] - q[j - w]) <= shortcut_max)
            and (pairs is None or (j - w, j) in pairs)]
    i, j = (jnp.asarray([e[n] for e in cand]) for n in (0, 1))
    qj, yj, Jj = (jnp.asarray(x) for x in (q, y, J))
    ok = np.asarray(jax.vmap(lambda a, b: check_edge(spec, qj[a], yj[a], Jj[a], qj[b], yj[b], Jj[b], th, L, True).valid)(i, j))
    valid = dict(zip(cand, ok.tolist()))
    cost, prev = [0.0] + [np.inf] * (K - 1), [-1] * K
    for (a, b), good in valid.items():  # in order of b, then of the window
        length = float(np.linalg.norm(q[b] - q[a]))
        if good and cost[a] + length < cost[b]:
            cost[b], prev[b] = cost[a] + length, a
    keep, node = {0}, K - 1
    while node > 0:
        keep.add(node)
        node = prev[node]
    return sorted(keep), valid


def _shortcut(spec, q, y, J, th, st):
    K, Kb = len(q), max(16, 1 << (len(q) - 1).bit_length())
    pad = lambda a: jnp.asarray(np.concatenate([a, np.repeat(a[-1:], Kb - K, 0)]))  # noqa: E731
    keep, n = shortcut_one(spec, pad(q), pad(y), pad(J), jnp.int32(K), th, jnp.float32(st.shortcut_max), st.L, True)
    kept = np.nonzero(np.asarray(keep))[0].tolist()
    assert int(n) == len(kept)
    return kept


def test_the_shortcut_checks_only_its_candidate_edges_and_finds_the_shortest_path(pinhole):
    st = PlannerSettings()
    th = Thresholds(jnp.float32(st.margin_px), jnp.float32(st.margin_rad), jnp.float32(st.min_singular), jnp.int32(3))
    # raw flagship paths (neither shortcut nor smoothed): the shortest path equals the reference's; and at a
    # 40 px margin, where some candidate edges fail, exactly the candidates that pass are usable
    scene = vmrrt.load_scene(FLAGSHIP)
    strict = Thresholds(jnp.float32(40.0), th.margin_rad, th.min_singular, th.min_obstacle)
    for seed in (0, 1):
        raw = vmrrt.plan(scene, seed=seed, outlier_ratio=0.2, noise_px=0.5, settings=st.replace(shortcut=False, smooth=False))
        assert raw.solved
        want, _ = _shortest_over_checked_edges(scene.spec, raw.q, raw.y, raw.J, th, st.shortcut_max, st.L)
        assert _shortcut(scene.spec, raw.q, raw.y, raw.J, th, st) == want
        K = raw.waypoints
        Kb = max(16, 1 << (K - 1).bit_length())
        pad = lambda a: jnp.asarray(np.concatenate([a, np.repeat(a[-1:], Kb - K, 0)]))  # noqa: E731,B023
        usable, _ = usable_edges(scene.spec, pad(raw.q), pad(raw.y), pad(raw.J), jnp.int32(K), strict,
                                 jnp.float32(st.shortcut_max), st.L, WINDOW)
        _, valid = _shortest_over_checked_edges(scene.spec, raw.q, raw.y, raw.J, strict, st.shortcut_max, st.L)
        assert 0 < sum(valid.values()) < len(valid), "some candidates pass the strict check and some fail"
        got = {(i, i + w + 1) for i, w in zip(*np.nonzero(np.asarray(usable)))}
        assert got == {e for e, ok in valid.items() if ok}
    # a dense zig-zag: every pair within the window is a candidate, more than edge_slots; those past the
    # slots (the longest windows) count as failing, so the result is the reference over the checked pairs
    problem, _ = pinhole
    t = np.linspace(0.0, 1.0, 16)[:, None]
    q = (problem.start_q * (1 - t) + (problem.start_q + 0.1) * t).astype(np.float32)
    q[:, 2] += 0.05 * t[:, 0] ** 2  # bent, so that no three waypoints are collinear (no ties between paths)
    q[1::2, 1] += 0.004 * (1 + t[1::2, 0]) ** 2  # and a zig-zag of growing corners
    y = np.asarray(pinhole_observer(jax.random.key(0), jnp.asarray(q)))
    Jq = np.asarray(jax.vmap(jax.jacfwd(lambda a: pinhole_observer(jax.random.key(0), a[None])[0]))(jnp.asarray(q)))
    pairs = sorted(((i, i + w) for w in range(1, WINDOW + 1) for i in range(16 - w)), key=lambda e: (e[1] - e[0], e[0]))
    assert len(pairs) > edge_slots(16, WINDOW)
    want, _ = _shortest_over_checked_edges(problem.spec, q, y, Jq, th, st.shortcut_max, st.L,
                                           pairs=set(pairs[: edge_slots(16, WINDOW)]))
    assert _shortcut(problem.spec, q, y, Jq, th, st) == want and len(want) < 16


def test_teaching_survives_three_corrupted_readings_of_five():
    truth = np.array([100.0, 200.0, 300.0, 250.0, 120.0, 330.0, 310.0, 90.0], np.float32)
    calls = []

    def observer(key, q):  # the first call corrupts point 0 in 3 of the 5 readings (scattered)
        y = np.tile(truth, (q.shape[0], 1)) + 0.2 * np.asarray(jax.random.normal(key, (q.shape[0], 8)))
        if not calls:
            y[:3, :2] = [[10.0, 10.0], [600.0, 50.0], [330.0, 460.0]]
        calls.append(q.shape[0])
        return jnp.asarray(y)

    taught, tq, ty = teach_consensus(jax.random.key(0), observer, np.zeros((1, 4)), n=5)
    np.testing.assert_allclose(taught[0], truth, atol=0.5)
    assert calls == [5, 5] and len(tq) == len(ty) == 10, "disagreeing readings are re-taken, every reading kept"
    # agreeing readings: one round, the median of the five
    calls.append(0)
    taught, tq, _ = teach_consensus(jax.random.key(1), observer, np.zeros((2, 4)), n=5)
    np.testing.assert_allclose(taught, np.tile(truth, (2, 1)), atol=0.5)
    assert len(tq) == 10


def test_compile_seconds_counts_compiles_once():
    from vmrrt.model_free.compile_clock import compile_seconds, merge_span

    c0 = compile_seconds()
    f = jax.jit(lambda x: jnp.sin(x) * 3.0 + 1.0)
    f(jnp.arange(7.0)).block_until_ready()
    c1 = compile_seconds()
    assert c1 > c0  # a fresh trace and compilation
    f(jnp.arange(7.0)).block_until_ready()
    assert compile_seconds() == c1  # cached: nothing compiled
    union = []  # nested and overlapping spans count once
    assert [merge_span(union, *s) for s in ((0, 10), (2, 3), (8, 12), (20, 21), (-1, 25))] == [10, 0, 2, 1, 13]
    assert union == [[-1, 25]]


def test_nearest_node_search_matches_argmin_over_filled_rows():
    """The chunked nearest-node search equals numpy's argmin over the filled rows (ties: the first)."""
    rng = np.random.default_rng(3)
    for cap, n in ((600, 1), (600, 257), (600, 600), (2048, 300)):  # 600: a buffer that is no multiple of a chunk
        tq = rng.integers(0, 5, (cap, 4)).astype(np.float32)  # small integers: many exact ties
        q = rng.integers(0, 5, (33, 4)).astype(np.float32)
        got = jax.jit(lambda tq, n: argmin_filled(lambda a: jnp.sum((q[:, None] - a[None]) ** 2, -1), n, tq))(
            tq, jnp.int32(n))
        want = np.argmin(np.sum((q[:, None] - tq[None, :n]) ** 2, -1), axis=1)
        np.testing.assert_array_equal(np.asarray(got), want)


def _hand_state(nodes, P=8, T=8, cap=16):
    """A PlannerState holding hand-made trees: ``nodes[w]`` lists (row, q, y, J, parent) of tree w."""
    from vmrrt.model_free.planner.state import N_REASONS, PlannerState

    nq, ny = 4, 8
    a = dict(tq=np.zeros((2, T, nq), np.float32), ty=np.zeros((2, T, ny), np.float32), tJ=np.zeros((2, T, ny, nq), np.float32),
             parent=np.full((2, T), -1, np.int32), row=np.full((2, T), -3, np.int32), node_of=np.full((2, cap + 2), -1, np.int32))
    for w, tree in enumerate(nodes):
        for i, (row, q, y, J, parent) in enumerate(tree):
            a["tq"][w, i], a["ty"][w, i], a["tJ"][w, i], a["parent"][w, i], a["row"][w, i] = q, y, J, parent, row
            a["node_of"][w, row % (cap + 2)] = i
    z = lambda *s, d=np.float32: np.zeros(s, d)  # noqa: E731
    return PlannerState(mq=z(cap, nq), my=z(cap, ny), mv=z(cap, d=bool), free=z(cap, d=bool), label=z(cap, d=np.int8),
                        count=np.int32(0), alive=np.ones((2, T), bool), tn=np.array([len(t) for t in nodes], np.int32),
                        seen_lo=z(nq), seen_hi=z(nq), seen=np.bool_(False), pend_q=z(4, nq), pend_w=z(4, d=np.int32),
                        pend_n=np.int32(0), req_q=z(2, nq), req_n=np.int32(0), key=jax.random.key(0),
                        explore_key=jax.random.key(0), rounds=np.int32(0), samples=np.int32(0), stats=z(len(Stat), d=np.int32),
                        reasons=z(N_REASONS, d=np.int32), status=np.int32(0), solution=z(4, d=np.int32), path_q=z(P, nq),
                        path_y=z(P, ny), path_J=z(P, ny, nq), path_swapped=z(P, d=bool), path_n=np.int32(0), **a)


def _resolve(spec, st, state, solution):
    from vmrrt.model_free.planner.path import resolve
    from vmrrt.model_free.validity import Thresholds

    th = Thresholds(np.float32(st.margin_px), np.float32(st.margin_rad), np.float32(st.min_singular), np.int32(3))
    return jax.device_get(resolve(spec, jax.device_put(state.replace(solution=np.asarray(solution, np.int32))), th, st.L))


def test_a_path_edge_that_fails_its_recheck_is_cut_and_its_data_point_stays_out():
    """``path.resolve`` re-checks a connected path; a failing edge's child leaves its tree with its subtree."""
    spec = PIN_SPEC
    J = np.vstack([np.eye(4), np.eye(4)]).astype(np.float32) * 200.0  # full rank, px/rad
    y0 = np.array([300, 220, 340, 220, 340, 260, 300, 260], np.float32)

    def reading(q):
        return y0 + J @ q

    def state_with(y_mid):
        q0, qm, q1 = np.zeros(4, np.float32), np.full(4, 0.05, np.float32), np.full(4, 0.1, np.float32)
        start = [(-1, q0, reading(q0), J, -1), (7, qm, y_mid(qm), J, 0), (8, qm + 0.01, y_mid(qm + 0.01), J, 1)]  # 2: a child of 1
        return _hand_state([start, [(-2, q1, reading(q1), J, -1)]])

    s = _resolve(spec, SHORT, state_with(reading), (0, 1, 0, 0))
    assert s.status == Status.SOLVED and s.path_n == 3
    np.testing.assert_array_equal(s.path_q[:3], np.stack([np.zeros(4), np.full(4, 0.05), np.full(4, 0.1)]).astype(np.float32))
    outside = lambda q: reading(q) + np.float32(400.0)  # noqa: E731  every point right of the image
    s = _resolve(spec, SHORT, state_with(outside), (0, 1, 0, 0))
    assert s.status == Status.RUNNING and s.path_n == 0
    assert s.stats[Stat.PATHS_REJECTED] == 1 and s.stats[Stat.NODES_CUT] == 2
    assert s.alive[0, :3].tolist() == [True, False, False] and s.alive[1, 0]
    tq, ty = s.search_view()
    assert np.all(np.asarray(tq)[0, 1:3] == CUT_Q) and np.all(np.isnan(np.asarray(ty)[0, 1:3]))


def test_lazy_checking_an_edge_the_coarse_check_passes_fails_the_path_recheck_and_is_cut():
    """The trees grow with the ``grow_L``-point check; ``path.resolve`` re-checks the path at ``L``.

    The two ends' models disagree along joint 0 (J = base +- E), so the predicted readings bulge by
    ``2 t (1 - t) E dq`` towards the right image border: 195.9 px at the coarse points nearest the
    middle (t = 3/7), 199.1 px at the fine ones (t = 7/15). Point 1 starts 207.5 px from the border
    (safety margin 10 px): 11.6 px left at 8 points, 8.4 px at 16.
    """
    spec, st = PIN_SPEC, SHORT
    assert (st.grow_L, st.L) == (8, 16)
    base = np.vstack([np.eye(4), np.eye(4)]).astype(np.float32) * 200.0  # px/rad
    E = np.zeros((8, 4), np.float32)
    E[0::2, 0] = 4000.0  # every u row, joint 0
    Ja, Jb = base + E, base - E
    dq = np.array([0.1, 0, 0, 0], np.float32)
    ya = np.array([300, 220, 640 - 207.5, 220, 330, 270, 360, 270], np.float32)
    yb = ya + base @ dq
    e = {L: jax.tree.map(np.asarray, vmrrt.check_edges(spec, np.zeros((1, 4)), ya[None], Ja[None], dq[None], yb[None], Jb[None],
                                                          L=L, margin_px=st.margin_px, margin_rad=st.margin_rad,
                                                          min_singular=st.min_singular, singular=True))
         for L in (st.grow_L, st.L)}
    assert bool(e[st.grow_L].valid[0]) and not bool(e[st.L].valid[0])
    np.testing.assert_allclose(e[st.grow_L].fov_margin[0], 207.5 - 400 * 24 / 49, atol=0.05)
    np.testing.assert_allclose(e[st.L].fov_margin[0], 207.5 - 400 * 112 / 225, atol=0.05)
    dg = np.array([0, 0.05, 0, 0], np.float32)
    start = [(-1, np.zeros(4, np.float32), ya, Ja, -1), (7, dq, yb, Jb, 0)]  # the edge the coarse check passed
    goal = [(-2, dq + dg, yb + Jb @ dg, Jb, -1)]  # a consistent, clean connection
    s = _resolve(spec, st, _hand_state([start, goal]), (0, 1, 0, 0))
    assert s.status == Status.RUNNING
    assert s.stats[Stat.PATHS_REJECTED] == 1 and s.stats[Stat.NODES_CUT] == 1 and not s.alive[0, 1]


def test_device_consistent_jacobians_match_the_numpy_reference():
    from vmrrt.model_free.planner.consistency import consistent_jacobians as reference
    from vmrrt.model_free.planner.path import consistent_jacobians

    rng = np.random.default_rng(0)
    K, P = 7, 10
    q = np.cumsum(rng.normal(0, 0.05, (K, 4)), 0).astype(np.float32)
    Jt = rng.normal(0, 200, (8, 4)).astype(np.float32)
    y = (q @ Jt.T + rng.normal(0, 0.5, (K, 8))).astype(np.float32)
    y[3, :2] = np.nan  # a point not delivered
    J = np.repeat(Jt[None], K, 0) + rng.normal(0, 5, (K, 8, 4)).astype(np.float32)
    J[2] *= -1.0  # gross
    J[5, :, 1] += 3000.0  # gross
    want_J, want = reference(q, y, J, 8)
    pad = lambda a: np.concatenate([a, np.zeros((P - K,) + a.shape[1:], a.dtype)])  # noqa: E731
    got_J, got = jax.device_get(consistent_jacobians(pad(q), pad(y), pad(J), np.int32(K), 8))
    assert want.tolist()[:K] == got.tolist()[:K] and not got[K:].any() and want[[2, 5]].all()
    np.testing.assert_allclose(got_J[:K], want_J, rtol=1e-6)


def test_an_obstacle_reading_no_neighbourhood_fit_holds_leaves_the_node():
    """The outlier label tests only points the fit holds (>= nq + 1 neighbours read them). A corner the
    neighbours did not see passes the label however wrong it is; ``vouched`` removes it from the node's
    data, and leaves every point the fit holds (a corrupted one of those is labelled an outlier)."""
    from vmrrt.model_free.estimate import estimate_one
    from vmrrt.model_free.planner.proposals import vouched

    spec = Spec(q_low=(-1.0,) * 4, q_high=(1.0,) * 4, image_size=(640, 480), ntarget=4, nobstacle=4)
    rng = np.random.default_rng(5)
    J = rng.normal(0.0, 300.0, (16, 4)).astype(np.float32)
    base = rng.uniform(100, 500, 16).astype(np.float32)
    model = lambda q: base + q @ J.T  # noqa: E731  a linear camera, no noise
    qn = rng.normal(0.0, 0.03, (24, 4)).astype(np.float32)
    yn = model(qn)
    yn[2:, 8:10] = np.nan  # obstacle point 4 (the first corner) read by 2 neighbours only: the fit cannot hold it
    memory = Memory.from_samples(qn, yn)
    q0 = np.zeros(4, np.float32)
    st = PlannerSettings()

    def label(y0):
        return jax.tree.map(np.asarray, estimate_one(jax.random.key(0), memory, q0, y0, jnp.arange(24), jnp.ones(24, bool),
                                                     st.outlier_threshold, st.max_cond, estimator="tukey",
                                                     n_subsets=st.n_subsets, n_iter=st.n_iter))

    bad4 = model(q0).copy()
    bad4[8:10] += 300.0  # the unseen corner corrupted by 424 px
    e = label(bad4)
    assert e["point_ok"].tolist() == [True] * 4 + [False] + [True] * 3
    assert bool(e["labelled"]) and not bool(e["outlier"])  # the corruption passes the label unseen
    kept = np.asarray(vouched(spec, jnp.asarray(bad4)[None], jnp.asarray(e["point_ok"])[None]))[0]
    assert np.all(np.isnan(kept[8:10]))
    np.testing.assert_array_equal(np.delete(kept, [8, 9]), np.delete(bad4, [8, 9]))
    bad5 = model(q0).copy()
    bad5[10:12] += 300.0  # a corner the fit holds: the label catches it
    assert bool(label(bad5)["outlier"])
    # a target point the fit cannot hold stays (vouched removes obstacle points only)
    not_ok = np.array([False] + [True] * 7)
    np.testing.assert_array_equal(np.asarray(vouched(spec, jnp.asarray(bad5)[None], jnp.asarray(not_ok)[None]))[0], bad5)


def test_a_measurement_budget_below_the_definition_is_refused_before_the_prefill():
    calls = []

    def counting(key, q):
        calls.append(q.shape[0])
        return pinhole_observer(key, q)

    start, goal = np.array([-0.6, -0.3, 0.0, -0.4], np.float32), np.array([0.6, 0.4, 0.3, 0.5], np.float32)
    st = PlannerSettings(prefill_centres=24, max_measurements=100)
    with pytest.raises(ValueError, match=r"prefill 216\), more than settings.max_measurements=100"):
        define(jax.random.key(0), counting, PIN_SPEC, start, goal, st)
    assert len(calls) == 1, calls  # teaching only: no prefill reading was taken



def test_cond_update_equals_a_full_cond_and_refuses_a_change_outside_its_fields():
    s = PlannerState(**{f.name: jnp.full((3,), i, jnp.int32) for i, f in enumerate(dataclasses.fields(PlannerState))})
    fn = lambda x: x.replace(status=x.status + 1, path_n=x.path_n * 3)  # noqa: E731
    for pred in (True, False):
        got = jax.jit(lambda x: x.cond_update(jnp.bool_(pred), fn, ("status", "path_n")))(s)
        want = jax.lax.cond(pred, fn, lambda x: x, s)
        for f in dataclasses.fields(PlannerState):
            np.testing.assert_array_equal(getattr(got, f.name), getattr(want, f.name), err_msg=f.name)
    with pytest.raises(ValueError, match="path_n"):  # a change the cond would drop
        s.cond_update(jnp.bool_(True), fn, ("status",))
