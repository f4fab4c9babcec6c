"""The robust visual-motor BiRRT (RRT-Connect): one compiled device call per round, host trees.

Each round draws ``batch`` samples and asks one compiled kernel (``_round_kernel``) for
everything the host needs to grow both trees:

1. a random configuration (uniform in the sampling box, or the other tree's root with
   probability ``goal_bias``) matched to its nearest memory sample (a data point);
2. the nearest node of the slot's tree in the metric ``|dq|^2 + (w |ds|)^2`` and the
   extension end ``q_near + step * unit(q_rand - q_near)``, matched to its nearest memory
   sample within ``match_radius``; that sample's own reading is labelled by the robust fit of
   its neighbours, an outlier is replaced by its nearest inlier neighbour, or dropped. Only
   matched ends need a fit (most land where no data is yet): the first ``fit_slots`` are
   fitted, further ones are deferred to the next round;
3. the edge check from the nearest node to the new data point (readings predicted by both
   ends' Jacobians, validity with reasons at ``grow_L`` points; the connected path is
   re-checked at ``L`` before it is returned);
4. for the first ``connect_slots`` extensions that passed, the connect chain of the other
   tree: up to ``connect_steps`` steps from its nearest node towards the new data point, each
   step a labelled data point (``connect_fit_slots`` fits for all chains; a step left without
   one ends its chain) and a checked edge, and the direct edge between the two.

The host adds the valid nodes (RRT-Connect: extend one tree, connect the other; slots
alternate the roles, so both trees grow every round), and where an extension end has no data
nearby but is predicted free, makes exploratory orthogonal motions there through the
observer; the next round retries those extensions on the new data.

References:
  S. M. LaValle, J. J. Kuffner, Randomized kinodynamic planning, IJRR 2001 (RRT-Connect);
  A. Shademan, M. Jägersand, Robust sampling-based planning for vision-based control.
"""

from __future__ import annotations

import collections
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from vmrrt.model_free.estimate import estimate_jacobians, estimate_one
from vmrrt.model_free.memory import Memory, knn
from vmrrt.model_free.compile_clock import TRACES, compile_seconds
from vmrrt.model_free.planner.consistency import consistent_jacobians
from vmrrt.model_free.planner.device_state import DeviceState, ResultLayout, apply_updates
from vmrrt.model_free.planner.plan import Plan
from vmrrt.model_free.planner.problem import measure_motions
from vmrrt.model_free.teach import consensus
from vmrrt.model_free.planner.settings import PlannerSettings
from vmrrt.model_free.planner.shortcut import edge_checks, shortcut
from vmrrt.model_free.planner.smooth import smooth
from vmrrt.model_free.planner.tree import GOAL_ROW, START_ROW, Tree, TreeFull
from vmrrt.types import Reason, Spec
from vmrrt.model_free import validity
from vmrrt.model_free.validity import check_edge, check_point, check_points

OK, REPLACED, DROPPED, NODATA, DEFERRED = 0, 1, 2, 3, 4  # status of a data point match (DEFERRED: no fit slot left)


PARAMS = ("step", "connect_radius", "keep_target_bias", "goal_bias", "other_tree_bias", "local_bias", "local_sigma",
          "image_bias", "image_spread", "sample_radius", "match_radius", "image_weight", "fit_radius", "replace_radius",
          "outlier_threshold", "outlier_min_px", "max_cond", "margin_px", "margin_rad", "min_singular")


def _params(st: PlannerSettings) -> np.ndarray:
    """The traced numbers of the round kernel in ``PARAMS`` order, one vector (changing them never recompiles)."""
    return np.array([getattr(st, n) for n in PARAMS], np.float32)


def _statics(st: PlannerSettings) -> tuple:
    M = min(st.connect_slots, st.batch)
    return (st.batch, st.connect_steps, min(st.fit_slots, st.batch), M, min(st.connect_fit_slots, M * st.connect_steps),
            st.explore_per_round, st.k, st.estimator, st.n_subsets, st.n_iter, st.grow_L)


def _round_kernel(spec: Spec, batch, C, FE, M, FC, E, k, estimator, n_subsets, n_iter, L):
    """The per-round device function for one spec and static settings (see module docstring)."""
    ns = spec.ns
    est_kw = dict(estimator=estimator, n_subsets=n_subsets, n_iter=n_iter)

    def delivered_view(y):
        """Readings as a camera would deliver them: points outside the image missing; (N, ny)."""
        w_img, h_img = spec.image_size
        pp = y.reshape(y.shape[0], spec.npts, 2)
        inside = (pp[..., 0] >= 0) & (pp[..., 0] <= w_img) & (pp[..., 1] >= 0) & (pp[..., 1] <= h_img)
        return jnp.where(inside[..., None], pp, jnp.nan).reshape(y.shape)

    def predicted(d, q_from, y_from, J_from):
        """Where a data point has no data, its readings and Jacobian predicted from the tree node it grows from.

        The local model ``y = y_from + J_from (q - q_from)`` of the node is the best knowledge of the
        unexplored configuration: the edge check then predicts with that node's model alone, and a
        predicted-free end is where the host explores next.
        """
        nodata = d["status"] == NODATA
        y = delivered_view(y_from + jnp.einsum("bij,bj->bi", J_from, d["q"] - q_from))
        d = dict(d, y=jnp.where(nodata[:, None], y, d["y"]), J=jnp.where(nodata[:, None, None], J_from, d["J"]))
        d["pred_known"] = jnp.where(nodata, jnp.all(jnp.isfinite(y[:, :ns]), axis=1), d["pred_known"])
        return d

    def datapoint(key, memory, q, p, fits):
        """Nearest memory sample within match_radius, labelled by the robust fit of its neighbours; (N, nq) queries.

        Only matched queries need a fit: the first ``fits`` of them (in query order) are fitted and
        labelled, any further matched ones are DEFERRED (the host retries them next round), so the
        round fits ``fits`` neighbourhoods however many of the N queries find data.

        A reading is an outlier when some point lies farther from the fit than
        ``max(outlier_threshold * scale, outlier_min_px)``: the pixel floor keeps the label from
        flagging the model's own curvature in neighbourhoods of nearly noise-free data.
        """
        N, npts = q.shape[0], spec.npts
        m1 = knn(memory, q, 1, p["match_radius"])
        r0, matched = m1.idx[:, 0], m1.mask[:, 0]
        sel = jnp.nonzero(matched, size=fits, fill_value=N)[0]  # (F,) the fitted queries; N: an idle fit slot
        live = sel < N
        r0f = jnp.where(live, r0[jnp.minimum(sel, N - 1)], -1)
        q0, y0 = memory.q[jnp.maximum(r0f, 0)], memory.y[jnp.maximum(r0f, 0)]
        nb = knn(memory, q0, k, p["fit_radius"], r0f)  # the sample's neighbours, not itself
        fitmask = nb.mask & live[:, None]
        keys = jax.random.split(key, fits)
        est = jax.vmap(
            lambda kk, qq, yy, ii, mm: estimate_one(kk, memory, qq, yy, ii, mm, p["outlier_threshold"], p["max_cond"],
                                                    **est_kw)
        )(keys, q0, y0, nb.idx, fitmask)
        tol = jnp.maximum(p["outlier_threshold"] * est["scale"], p["outlier_min_px"])  # (F, npts)
        ok_pt = est["point_ok"]
        d_own = jnp.linalg.norm((y0 - est["y_pred"]).reshape(-1, npts, 2), axis=-1)
        readable = ok_pt & jnp.isfinite(d_own)
        labelled = live & jnp.any(readable, axis=1)
        outlier = labelled & jnp.any(readable & (d_own > tol), axis=1)
        rows = jnp.maximum(nb.idx, 0)
        pred_k = est["y_pred"][:, None, :] + jnp.einsum("bij,bkj->bki", est["J"], memory.q[rows] - q0[:, None, :])
        d_k = jnp.linalg.norm((memory.y[rows] - pred_k).reshape(fits, k, npts, 2), axis=-1)  # (F, k, npts)
        read_k = ok_pt[:, None, :] & jnp.isfinite(d_k)
        inlier_k = fitmask & jnp.any(read_k, axis=2) & jnp.all(~read_k | (d_k <= tol[:, None, :]), axis=2)
        cand = inlier_k & (nb.dist <= p["replace_radius"])
        has_rep = jnp.any(cand, axis=1)
        rep = jnp.take_along_axis(nb.idx, jnp.argmax(cand, axis=1)[:, None], axis=1)[:, 0]
        # back to the N queries (idle fit slots write nowhere)
        put = lambda fill, v: jnp.full((N,) + v.shape[1:], fill, v.dtype).at[sel].set(v, mode="drop")  # noqa: E731
        fitted = put(False, live)
        row = put(-1, jnp.where(outlier, jnp.where(has_rep, rep, -1), r0f))
        status = put(OK, jnp.where(outlier, jnp.where(has_rep, REPLACED, DROPPED), OK))
        status = jnp.where(~matched, NODATA, jnp.where(fitted, status, DEFERRED))
        rr = jnp.maximum(row, 0)
        use = row >= 0
        node_q = jnp.where(use[:, None], memory.q[rr], q)
        node_y = jnp.where(use[:, None], memory.y[rr], put(jnp.nan, delivered_view(est["y_pred"])))  # dropped: the fit
        return dict(row=row, orig=jnp.where(matched, r0, -1), q=node_q, y=node_y, J=put(0.0, est["J"]),
                    status=status.astype(jnp.int32), pred_known=put(False, jnp.all(ok_pt[:, : spec.ntarget], axis=1)),
                    labelled=put(False, labelled))

    def nearest(tq, ty, tn, q, s, p):
        """Nearest filled node of one tree to each query in |dq|^2 + (w |ds|)^2 (NaN image terms skipped)."""
        def d2(tq, ty):
            ds = s[:, None, :] - ty[None, :, :ns]
            ds2 = jnp.sum(jnp.where(jnp.isfinite(ds), ds, 0.0) ** 2, axis=-1)
            return jnp.sum((q[:, None, :] - tq[None]) ** 2, axis=-1) + (p["image_weight"] ** 2) * ds2

        return argmin_filled(d2, tn, tq, ty)

    def image_chart(y):
        """Image coordinates of readings (..., ny): target centroid (u, v) and target minus obstacle centroid
        (NaN where no obstacle point is delivered): (..., 4), px."""
        pts = y.reshape(y.shape[:-1] + (spec.npts, 2))
        c = jnp.mean(pts[..., : spec.ntarget, :], axis=-2)
        o = pts[..., spec.ntarget:, :]
        seen = jnp.all(jnp.isfinite(o), axis=-1, keepdims=True)
        oc = jnp.sum(jnp.where(seen, o, 0.0), axis=-2) / jnp.maximum(jnp.sum(seen, axis=-2), 1)
        rel = jnp.where(jnp.any(seen, axis=-2), c - oc, jnp.nan)
        return jnp.concatenate([c, rel], axis=-1)

    def nearest_image(ty, tn, img):
        """Nearest filled node of one tree to each image-chart sample (B, 4)."""
        def d2(ty):
            d = image_chart(ty)[None] - img[:, None]  # (B, chunk, 4)
            return jnp.sum(jnp.where(jnp.isfinite(d), d, 1e4) ** 2, axis=-1)

        return argmin_filled(d2, tn, ty)

    def image_step(y, J, img):
        """Joint direction that moves the node's image chart towards ``img``: the damped least-squares
        solution of ``[J_c; J_c - J_o] dq = img - chart(y)`` (J_c, J_o: mean target / delivered obstacle rows)."""
        Jp = J.reshape(spec.npts, 2, spec.nq)
        Jc = jnp.mean(Jp[: spec.ntarget], axis=0)
        seen = jnp.all(jnp.isfinite(y.reshape(spec.npts, 2)[spec.ntarget:]), axis=-1)[:, None, None]
        Jo = jnp.sum(jnp.where(seen, Jp[spec.ntarget:], 0.0), axis=0) / jnp.maximum(jnp.sum(seen), 1)
        A = jnp.concatenate([Jc, Jc - Jo])  # (4, nq)
        e = img - image_chart(y)
        has_rel = jnp.isfinite(e[2])
        A = jnp.where(has_rel, A, A.at[2:].set(0.0))
        e = jnp.where(jnp.isfinite(e), e, 0.0)
        lam = 1e-3 * jnp.trace(A @ A.T) + 1e-9
        return A.T @ jnp.linalg.solve(A @ A.T + lam * jnp.eye(4), e)

    def thresholds(p):
        return validity.Thresholds(p["margin_px"], p["margin_rad"], p["min_singular"], jnp.int32(3))

    def edges(qa, ya, Ja, qb, yb, Jb, p):
        th = thresholds(p)
        f = lambda *a: check_edge(spec, *a, th, L, True)  # noqa: E731
        return jax.vmap(f)(qa, ya, Ja, qb, yb, Jb)

    def run(state, upd, tn, count, key, box_lo, box_hi, roots, slot_q, slot_forced, slot_which, pvec):
        TRACES["round"] += 1
        B = batch
        p = dict(zip(PARAMS, pvec))
        # 0. the device state takes the host's news: the rows measured since the last round (its
        # exploration, at most E centres' motions) and the nodes added to either tree
        state = apply_updates(state, upd)
        memory = Memory(q=state["mq"], y=state["my"], valid=state["mv"], count=count, capacity=state["mq"].shape[0],
                        nq=spec.nq, ny=spec.ny)
        tq, ty, tJ = state["tq"], state["ty"], state["tJ"]
        # ... and the point check of the new rows: free rows are where the sampling heads
        th = thresholds(p)
        rows_new = upd["rows_lo"] + jnp.arange(E * (2 * spec.nq + 1), dtype=jnp.int32)
        rn = jnp.minimum(rows_new, memory.capacity - 1)
        pv = jax.vmap(lambda q, y: check_point(spec, q, y, None, th))(memory.q[rn], memory.y[rn])
        free_rows = state["free"].at[jnp.where(rows_new < count, rn, memory.capacity)].set(pv.valid, mode="drop")
        k_rand, k_bias, k_new, k_keep, k_img = jax.random.split(key, 5)
        other = 1 - slot_which
        k_u, k_pick, k_local = jax.random.split(k_rand, 3)
        q_rand = jax.random.uniform(k_u, (B, spec.nq), minval=box_lo, maxval=box_hi)
        u = jax.random.uniform(k_bias, (B,))
        pick = jax.random.uniform(k_pick, (B,))
        own_node = tq[slot_which, jnp.minimum((pick * tn[slot_which]).astype(jnp.int32), tn[slot_which] - 1)]
        other_node = tq[other, jnp.minimum((pick * tn[other]).astype(jnp.int32), tn[other] - 1)]
        local = own_node + p["local_sigma"] * jax.random.normal(k_local, (B, spec.nq))
        c1 = p["goal_bias"]
        c2 = c1 + p["other_tree_bias"]
        c3 = c2 + p["local_bias"]
        q_rand = jnp.where((u < c3)[:, None], jnp.clip(local, box_lo, box_hi), q_rand)
        q_rand = jnp.where((u < c2)[:, None], other_node, q_rand)
        q_rand = jnp.where((u < c1)[:, None], roots[other], q_rand)
        q_rand = jnp.where(slot_forced[:, None], slot_q, q_rand)
        c4 = c3 + p["image_bias"]
        image = (u >= c3) & (u < c4) & ~slot_forced  # image-space samples (steered through the Jacobian)
        # 1. the random configuration's data point (direction only; no fit needed): the nearest memory
        # sample whose own reading looks free, so that growth heads for where the camera saw free space
        nb = knn(memory.replace(valid=memory.valid & free_rows), q_rand, 1, p["sample_radius"])
        has = nb.mask[:, 0]
        r = jnp.maximum(nb.idx[:, 0], 0)
        q_dir = jnp.where((has & ~slot_forced)[:, None], memory.q[r], q_rand)
        s_dir = jnp.where(has[:, None], memory.y[r, :ns], jnp.nan)
        # 2. nearest node of the slot's tree, steer
        near = jnp.where(slot_which == 0, nearest(tq[0], ty[0], tn[0], q_dir, s_dir, p),
                         nearest(tq[1], ty[1], tn[1], q_dir, s_dir, p))
        qa, ya, Ja = tq[slot_which, near], ty[slot_which, near], tJ[slot_which, near]
        d = q_dir - qa
        # visual-motor steering: with probability keep_target_bias the step is projected onto the
        # null space of the near node's target-centroid Jacobian (to first order the target stays
        # where it is in the image), so growth follows the thin sheet where the camera sees it
        Jc = Ja[:, :ns].reshape(B, spec.ntarget, 2, spec.nq).mean(axis=1)  # (B, 2, nq)
        proj = d - jnp.einsum("bij,bj->bi", jnp.linalg.pinv(Jc), jnp.einsum("bjk,bk->bj", Jc, d))
        keep = jax.random.uniform(k_keep, (B,)) < p["keep_target_bias"]
        d_len = jnp.linalg.norm(d, axis=1, keepdims=True)
        proj = proj * d_len / jnp.maximum(jnp.linalg.norm(proj, axis=1, keepdims=True), 1e-9)
        d = jnp.where((keep & ~slot_forced)[:, None], proj, d)
        # image-space samples: a random image of the target (centroid anywhere in the image, the
        # obstacle anywhere around it) from the tree node nearest to it in that image chart
        k_img_c, k_img_r = jax.random.split(k_img)
        w_img, h_img = spec.image_size
        size = jnp.array([w_img, h_img], jnp.float32)
        img = jnp.concatenate([jax.random.uniform(k_img_c, (B, 2)) * size,
                               (jax.random.uniform(k_img_r, (B, 2)) - 0.5) * size * p["image_spread"]], axis=1)
        inear = jnp.where(slot_which == 0, nearest_image(ty[0], tn[0], img), nearest_image(ty[1], tn[1], img))
        near = jnp.where(image, inear, near)
        qa, ya, Ja = tq[slot_which, near], ty[slot_which, near], tJ[slot_which, near]
        d = jnp.where(image[:, None], jax.vmap(image_step)(ya, Ja, img), d)
        dist = jnp.linalg.norm(d, axis=1)
        q_new = qa + d * jnp.minimum(1.0, p["step"] / jnp.maximum(dist, 1e-9))[:, None]
        # 3. the extension's data point and its edge check
        k_ext, k_chain = jax.random.split(k_new)
        new = predicted(datapoint(k_ext, memory, q_new, p, FE), qa, ya, Ja)
        ext = edges(qa, ya, Ja, new["q"], new["y"], new["J"], p)
        grown = ext.valid & ((new["status"] == OK) | (new["status"] == REPLACED))
        # 4. the connect chain of the other tree towards the first M grown extensions (RRT-Connect)
        cs = jnp.nonzero(grown, size=M, fill_value=B)[0]  # (M,) slots that connect; B: an idle connect slot
        clive, ci = cs < B, jnp.minimum(cs, B - 1)
        oth, qn, nw = other[ci], q_new[ci], {n: v[ci] for n, v in new.items()}
        bnear = jnp.where(oth == 0, nearest(tq[0], ty[0], tn[0], qn, s_dir[ci], p),
                          nearest(tq[1], ty[1], tn[1], qn, s_dir[ci], p))
        qb, yb, Jb = tq[oth, bnear], ty[oth, bnear], tJ[oth, bnear]
        D = qn - qb
        Dn = jnp.linalg.norm(D, axis=1)
        i = jnp.arange(1, C + 1, dtype=qb.dtype)
        reached = i[None] * p["step"] >= Dn[:, None]  # (M, C): this step ends at the extension end
        frac = jnp.minimum(1.0, i[None] * p["step"] / jnp.maximum(Dn, 1e-9)[:, None])
        qc = qb[:, None] + frac[..., None] * D[:, None]
        # step-major order: when fit slots run short (most steps find no data), first steps go first
        dp = datapoint(k_chain, memory, qc.transpose(1, 0, 2).reshape(C * M, spec.nq), p, FC)
        ch = {n: jnp.swapaxes(v.reshape((C, M) + v.shape[1:]), 0, 1) for n, v in dp.items()}
        for n in ch:  # a step that reaches the extension end is that very data point
            ch[n] = jnp.where(reached.reshape((M, C) + (1,) * (ch[n].ndim - 2)), nw[n][:, None], ch[n])
        prev_q = jnp.concatenate([qb[:, None], ch["q"][:, :-1]], axis=1)
        prev_y = jnp.concatenate([yb[:, None], ch["y"][:, :-1]], axis=1)
        prev_J = jnp.concatenate([Jb[:, None], ch["J"][:, :-1]], axis=1)
        flat = lambda a: a.reshape((M * C,) + a.shape[2:])  # noqa: E731
        unflat = lambda a: a.reshape((M, C) + a.shape[1:])  # noqa: E731
        ch = {n: unflat(v) for n, v in predicted({n: flat(v) for n, v in ch.items()}, flat(prev_q), flat(prev_y),
                                                  flat(prev_J)).items()}
        cat = lambda a, b: jnp.concatenate([flat(a), b])  # noqa: E731
        # ... and the direct edge from the new data point to the other tree's nearest node
        ev = edges(cat(prev_q, nw["q"]), cat(prev_y, nw["y"]), cat(prev_J, nw["J"]),
                   cat(ch["q"], qb), cat(ch["y"], yb), cat(ch["J"], Jb), p)
        ce = jax.tree.map(lambda a: unflat(a[: M * C]), ev)
        direct = ev.valid[M * C:] & (Dn <= p["connect_radius"])
        # back to the B slots (idle connect slots write nowhere; slots without a chain are not connected)
        put = lambda fill, v: jnp.full((B,) + v.shape[1:], fill, v.dtype).at[cs].set(v, mode="drop")  # noqa: E731
        chain = {n: put(0, v) for n, v in ch.items()}
        out = dict(
            q_rand=q_rand, near=near, q_new=q_new, new=new, ext_valid=ext.valid, ext_reasons=ext.first_reasons,
            connects=put(False, clive), bnear=put(0, bnear), direct=put(False, direct & clive), chain=chain,
            chain_q=put(0.0, qc), reached=put(False, reached), chain_valid=put(False, ce.valid),
            chain_reasons=put(0, ce.first_reasons),
        )
        return dict(state, free=free_rows), layout.pack(out)

    layout = ResultLayout()
    return run, layout


NODE_CHUNK = 256  # tree nodes per step of the nearest-node search


def argmin_filled(d2, n, *nodes):
    """Index of the nearest of the first ``n`` rows of ``nodes`` per query, visiting only filled chunks.

    ``d2(*node_chunk) -> (B, chunk)`` gives the query-row distances of one chunk of rows; the
    search runs ``ceil(n / NODE_CHUNK)`` steps (a tree of a few hundred nodes in a buffer of
    thousands costs a few hundred), keeps the first of equal minima (as ``argmin``); (B,) int32.
    """
    cap = nodes[0].shape[0]
    ch = min(NODE_CHUNK, cap)
    pad = -cap % ch
    nodes = [jnp.pad(a, [(0, pad)] + [(0, 0)] * (a.ndim - 1)) for a in nodes] if pad else list(nodes)

    def body(carry):
        c, best, arg = carry
        start = c * ch
        d = d2(*(jax.lax.dynamic_slice_in_dim(a, start, ch) for a in nodes))
        rows = start + jnp.arange(ch, dtype=jnp.int32)
        d = jnp.where(rows[None] < n, d, jnp.inf)
        j = jnp.argmin(d, axis=1)
        dj = jnp.take_along_axis(d, j[:, None], axis=1)[:, 0]
        better = dj < best
        return c + 1, jnp.where(better, dj, best), jnp.where(better, start + j.astype(jnp.int32), arg)

    B = d2(*(a[:1] for a in nodes)).shape[0]
    init = (jnp.int32(0), jnp.full((B,), jnp.inf, jnp.float32), jnp.zeros((B,), jnp.int32))
    return jax.lax.while_loop(lambda c: c[0] * ch < n, body, init)[2]


_COMPILED: dict = {}
# XLA CPU's YNNPACK fusions (its default) make the round kernel, hundreds of small fusions, slower on
# CPU; the kernel alone is compiled without them
CPU_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": ""}


def _compiled(spec: Spec, st: PlannerSettings, args) -> tuple:
    """The AOT-compiled round kernel for (spec, static settings, shapes) and its result layout.

    The device state (the first argument) is donated: each round's kernel updates it in place."""
    shapes = tuple((a.shape, a.dtype) for a in jax.tree.leaves(args))
    key = (spec, _statics(st), shapes)
    if key not in _COMPILED:
        run, layout = _round_kernel(spec, *_statics(st))
        lowered = jax.jit(run, donate_argnums=0).lower(*args)
        _COMPILED[key] = lowered.compile(CPU_OPTIONS if jax.default_backend() == "cpu" else None), layout
    return _COMPILED[key]


class _Budget:
    """Termination condition: any of rounds, samples, time (OMPL ``any_of``)."""

    def __init__(self, st: PlannerSettings):
        self.st, self.t0 = st, time.perf_counter()

    def exhausted(self, rounds: int, samples: int, excluded_s: float) -> str | None:
        st = self.st
        if rounds >= st.max_rounds:
            return f"round budget exhausted ({st.max_rounds} rounds)"
        if st.max_samples is not None and samples >= st.max_samples:
            return f"sample budget exhausted ({st.max_samples} samples)"
        if st.max_time_s is not None and time.perf_counter() - self.t0 - excluded_s >= st.max_time_s:
            return f"time budget exhausted ({st.max_time_s} s)"
        return None


def _validate_inputs(spec, start_y, goal_s, memory, start_q, goal_q):
    if not isinstance(spec, Spec):
        raise ValueError(f"spec must be a vmrrt Spec, got {type(spec).__name__}")
    if not isinstance(memory, Memory):
        raise ValueError(f"memory must be a vmrrt Memory, got {type(memory).__name__}")
    arrs = {}
    for name, x, shape in (("start_y", start_y, (spec.ny,)), ("goal_s", goal_s, (spec.ns,)),
                           ("start_q", start_q, (spec.nq,)), ("goal_q", goal_q, (spec.nq,))):
        a = np.asarray(x, np.float32)
        if a.shape != shape:
            raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
        arrs[name] = a
    for name in ("start_q", "goal_q"):
        if not np.all(np.isfinite(arrs[name])):
            raise ValueError(f"{name} contains NaN or inf joint angles: {arrs[name].tolist()}")
    if not np.all(np.isfinite(arrs["start_y"][: spec.ns])):
        raise ValueError("start_y has NaN target readings (the target is not seen at the start): "
                         f"{arrs['start_y'][: spec.ns].tolist()}")
    if not np.all(np.isfinite(arrs["goal_s"])):
        raise ValueError(f"goal_s has NaN readings (the goal image must show every target point): {arrs['goal_s'].tolist()}")
    if memory.nq != spec.nq or memory.ny != spec.ny:
        raise ValueError(f"memory holds nq={memory.nq}, ny={memory.ny} but the spec has nq={spec.nq}, ny={spec.ny}")
    return arrs["start_y"], arrs["goal_s"], arrs["start_q"], arrs["goal_q"]


def _invalid_message(which: str, pv, i: int, q) -> str:
    return (f"{which} is invalid ({Reason.describe(int(pv.reasons[i]))}): joint margin {float(pv.joint_margin[i]):.3f} rad, "
            f"FOV margin {float(pv.fov_margin[i]):.1f} px, occlusion margin {float(pv.occlusion_margin[i]):.1f} px, "
            f"sigma_min {float(pv.singular_margin[i]):.2f} at q={np.round(np.asarray(q), 4).tolist()}")


def solve(observer, spec: Spec, start_y, goal_s, memory: Memory, *, start_q, goal_q, settings: PlannerSettings,
          key: jax.Array, measurements: int = 0, exploratory_motions: int = 0) -> dict:
    """Grows the two trees until they connect or a budget ends; returns the raw result (see ``plan_with``)."""
    st = settings
    t_start = time.perf_counter()
    start_y, goal_s, start_q, goal_q = _validate_inputs(spec, start_y, goal_s, memory, start_q, goal_q)
    count = int(memory.count)
    cap = st.memory_capacity
    if count > cap:
        raise ValueError(f"memory holds {count} samples, more than settings.memory_capacity={cap}")
    if st.k < spec.nq + 1:
        raise ValueError(f"settings.k = {st.k} neighbours cannot fit a Jacobian of {spec.nq} joints: k must be >= nq + 1 = {spec.nq + 1}")
    if count < st.k:
        raise ValueError(f"memory holds {count} samples; the planner needs at least k={st.k} (prefill it by exploration)")
    mq = np.zeros((cap, spec.nq), np.float32)
    my = np.full((cap, spec.ny), np.nan, np.float32)
    mv = np.zeros(cap, bool)
    mq[:count], my[:count], mv[:count] = np.asarray(memory.q[:count]), np.asarray(memory.y[:count]), np.asarray(memory.valid[:count])
    lo, hi = spec.limits

    dmem = Memory(q=jnp.asarray(mq), y=jnp.asarray(my), valid=jnp.asarray(mv), count=jnp.int32(count), capacity=cap,
                  nq=spec.nq, ny=spec.ny)
    free = np.zeros(cap, bool)  # memory rows whose own reading is a free point (sampling targets)
    _mark_free(spec, st, mq, my, free, 0, count)  # rows added later are marked by the round kernel
    key, k_init = jax.random.split(key)
    # roots: start (taught reading) and goal (taught target, obstacle predicted by the robust fit)
    ends_q = np.stack([start_q, goal_q])
    goal_y0 = np.concatenate([goal_s, np.full(spec.no, np.nan, np.float32)])
    # the roots' neighbourhoods hold every teaching reading at the keyframe itself (5 or more at one
    # configuration): twice k neighbours keep the exploration around it in the fit
    est = estimate_jacobians(dmem, ends_q, np.stack([start_y, goal_y0]), k=2 * st.k, estimator=st.estimator,
                             radius=st.fit_radius, key=k_init, n_subsets=st.n_subsets, n_iter=st.n_iter)
    J_ends = np.asarray(est.J)
    y_pred = np.asarray(est.y_pred)
    # obstacle readings at the goal: the consensus of the readings taken there (teaching), else the fit
    at_goal = mv[:count] & (np.linalg.norm(mq[:count] - goal_q, axis=1) < 1e-6)
    goal_o = y_pred[1, spec.ns:]
    if at_goal.sum() >= 3 and spec.nobstacle > 0:
        goal_o = consensus(my[:count][at_goal, spec.ns:], int(at_goal.sum()), st.teach_agree_px)[0]
    goal_y = np.concatenate([goal_s, goal_o]).astype(np.float32)
    ends_y = np.stack([start_y, goal_y])
    pv = check_points(spec, ends_q, ends_y, J=J_ends, margin_px=st.margin_px, margin_rad=st.margin_rad,
                      min_singular=st.min_singular)
    for i, name in enumerate(("start", "goal")):
        if not bool(pv.valid[i]):
            raise ValueError(_invalid_message(name, pv, i, ends_q[i]))

    trees = [Tree(st.tree_capacity, spec.nq, spec.ny, spec.ns) for _ in range(2)]
    trees[0].add(START_ROW, start_q, start_y, J_ends[0], True, -1)
    trees[1].add(GOAL_ROW, goal_q, goal_y, J_ends[1], True, -1)
    checked = set()  # (row_a, row_b) of every edge that passed its check
    label = np.zeros(cap, np.int8)  # memory row: 0 unknown, 1 inlier, 2 outlier
    stats = collections.Counter(measurements=measurements, exploratory_motions=exploratory_motions)
    reasons = collections.Counter()
    budget = _Budget(st)
    c_start = compile_seconds()  # compilation (any kernel) is excluded from the time budget
    pvec = jnp.asarray(_params(st))
    roots = jnp.asarray(ends_q)
    B, E = st.batch, st.explore_per_round
    R = E * (2 * spec.nq + 1)  # memory rows one exploration adds at most
    M = min(st.connect_slots, B)
    dev = DeviceState(mq, my, mv, free, trees, count, rows=R, nodes=B + M * st.connect_steps)
    good = mv[:count] & np.all(np.isfinite(my[:count, : spec.ns]), axis=1)  # the sampling box: rows that see the target
    seen_lo = mq[:count][good].min(0) if good.any() else None
    seen_hi = mq[:count][good].max(0) if good.any() else None
    pending: list[tuple[int, np.ndarray]] = []
    compile_s, device_s, explore_s = 0.0, 0.0, 0.0
    rounds = samples = 0
    solution, failure, path = None, None, None
    while solution is None:
        failure = budget.exhausted(rounds, samples, compile_s)
        if failure is not None:
            break
        key, k_round, k_explore = jax.random.split(key, 3)
        slot_q = np.zeros((B, spec.nq), np.float32)
        slot_forced = np.zeros(B, bool)
        slot_which = ((np.arange(B) + rounds) % 2).astype(np.int32)
        for j, (w, q) in enumerate(pending[:B]):
            slot_q[j], slot_forced[j], slot_which[j] = q, True, w
        pending = []
        if seen_lo is not None:
            box_lo = np.maximum(seen_lo - st.sample_margin, lo)
            box_hi = np.minimum(seen_hi + st.sample_margin, hi)
        else:
            box_lo, box_hi = lo, hi
        tn = np.array([t.n for t in trees], np.int32)
        args = (dev.state, dev.updates(), tn, np.int32(count), k_round, box_lo.astype(np.float32), box_hi.astype(np.float32),
                roots, slot_q, slot_forced, slot_which, pvec)
        fn, layout = _compiled(spec, st, args)
        compile_s = compile_seconds() - c_start
        t = time.perf_counter()
        dev.state, packed = fn(*args)
        out = layout.unpack(jax.device_get(packed))
        device_s += time.perf_counter() - t
        rounds += 1
        samples += int(B - slot_forced.sum())
        requests: list[tuple[int, np.ndarray]] = []
        new, ch = out["new"], out["chain"]
        for i in range(B):
            w, o = int(slot_which[i]), 1 - int(slot_which[i])
            X, Y = trees[w], trees[o]
            status = int(new["status"][i])
            _count_label(label, stats, new, i, None)
            if status == NODATA:
                _request(requests, w, out["q_new"][i], new["pred_known"][i], out["ext_valid"][i])
                reasons[_nodata_reason(new["pred_known"][i], out["ext_valid"][i], out["ext_reasons"][i])] += 1
                continue
            if status == DEFERRED:  # matched data but no fit slot left this round: retried next round
                stats["deferred"] += 1
                pending.append((w, np.asarray(out["q_new"][i], np.float32)))
                continue
            if status == DROPPED:
                reasons[Reason.describe(Reason.OUTLIER)] += 1
                continue
            if not out["ext_valid"][i]:
                reasons[Reason.describe(int(out["ext_reasons"][i]))] += 1
                continue
            near = int(out["near"][i])
            row = int(new["row"][i])
            try:
                n_new = X.add(row, new["q"][i], new["y"][i], new["J"][i], True, near)
            except TreeFull:
                failure = f"tree capacity {st.tree_capacity} reached"
                break
            if n_new < 0:  # the data point of a cut node
                continue
            checked.add((int(X.row[near]), row))
            if not out["connects"][i]:  # more grown extensions than connect slots this round
                stats["unconnected"] += 1
                continue
            prev = int(out["bnear"][i])
            if out["direct"][i]:  # the new data point sees the other tree directly
                checked.add((row, int(Y.row[prev])))
                solution = (w, n_new, prev, False)
                break
            for c_ in range(st.connect_steps):
                cstat = int(ch["status"][i, c_])
                _count_label(label, stats, ch, i, c_)
                if cstat == NODATA:
                    _request(requests, o, out["chain_q"][i, c_], ch["pred_known"][i, c_], out["chain_valid"][i, c_])
                    break
                if cstat in (DROPPED, DEFERRED) or not out["chain_valid"][i, c_]:
                    break
                crow = int(ch["row"][i, c_])
                try:
                    nxt = Y.add(crow, ch["q"][i, c_], ch["y"][i, c_], ch["J"][i, c_], True, prev)
                except TreeFull:
                    failure = f"tree capacity {st.tree_capacity} reached"
                    break
                if nxt < 0:
                    break
                checked.add((int(Y.row[prev]), crow))
                prev = nxt
                if out["reached"][i, c_]:
                    solution = (w, n_new, prev, True)  # both trees hold the new data point
                    break
            if solution is not None or failure is not None:
                break
        if failure is not None:
            break
        if solution is not None:
            path = path_holds(spec, st, trees, solution, stats)
            if path is None:
                solution = None  # an edge failed the re-check with path-consistent Jacobians: it was cut, grow on
                dev.resend_trees()
        if solution is None and requests:
            t = time.perf_counter()
            chosen = _choose_requests(requests, E, st.match_radius)
            room = min(st.max_measurements - stats["measurements"], cap - count) // (2 * spec.nq + 1)
            chosen = chosen[: max(room, 0)]
            if chosen:
                centres = np.zeros((E, spec.nq), np.float32)
                centres[: len(chosen)] = [q for _, q in chosen]
                centres[len(chosen):] = centres[0]
                eq, ey = measure_motions(k_explore, observer, centres, st.explore_delta, (lo, hi))
                n = len(chosen) * (2 * spec.nq + 1)
                eq, ey = eq[:n], ey[:n]
                if ey.shape[1] != spec.ny:
                    raise ValueError(f"observer returned readings of width {ey.shape[1]}, the spec says ny={spec.ny}")
                mq[count:count + n], my[count:count + n], mv[count:count + n] = eq, ey, np.all(np.isfinite(eq), 1)
                dev.rows_added(count, n)  # the next round's kernel writes them in and marks them free or not
                good = mv[count:count + n] & np.all(np.isfinite(ey[:, : spec.ns]), axis=1)
                if good.any():
                    g_lo, g_hi = eq[good].min(0), eq[good].max(0)
                    seen_lo = g_lo if seen_lo is None else np.minimum(seen_lo, g_lo)
                    seen_hi = g_hi if seen_hi is None else np.maximum(seen_hi, g_hi)
                count += n
                stats["measurements"] += n
                stats["exploratory_motions"] += n
                pending = [(w, np.asarray(q, np.float32)) for w, q in chosen] + pending  # explored first
            explore_s += time.perf_counter() - t
    total_s = time.perf_counter() - t_start
    path_nodes = None
    if solution is not None:
        path_nodes = _path_nodes(trees, solution)
    elif failure is None:
        failure = "no solution"
    return dict(
        trees=trees, path_nodes=path_nodes, path=path, checked=checked, failure=failure, reasons=reasons,
        stats=stats, rounds=rounds, samples=samples, compile_s=compile_s, device_s=device_s, explore_s=explore_s, total_s=total_s,
        label=label[:count].copy(),
    )


def _path_nodes(trees, solution) -> list[tuple[int, int]]:
    """(tree, node) from the start root to the goal root across the connection."""
    w, n_x, n_y, shared = solution
    px = [(w, j) for j in trees[w].path(n_x)]
    py = [(1 - w, j) for j in trees[1 - w].path(n_y)][::-1][int(shared):]  # the shared data point once
    return px + py if w == 0 else (px + py)[::-1]


def path_holds(spec: Spec, st: PlannerSettings, trees, solution, stats) -> tuple | None:
    """Re-checks a connected path's edges with path-consistent Jacobians; cuts the first failing edge.

    Each tree edge passed its check with the Jacobians its ends had; ``consistent_jacobians`` may
    replace a gross estimate by a path neighbour's (as ``plan_with`` does before shortcutting), and
    an edge that fails with the replaced one is cut from its tree (the child and its subtree), so
    that the trees grow on without it. Returns the path ``(q, y, J, swapped)`` with the consistent
    Jacobians when every edge passes (``plan_with`` shortcuts it), else None.
    """
    nodes = _path_nodes(trees, solution)
    q, y, J = (np.stack([getattr(trees[w], f)[i] for w, i in nodes]) for f in ("q", "y", "J"))
    J, swapped = consistent_jacobians(q, y, J, spec.ns)
    valid = edge_checks(spec, q, y, J, [(i, i + 1) for i in range(len(q) - 1)], st)["valid"]
    if np.all(valid):
        return q, y, J, swapped
    k = int(np.argmin(valid))
    (wa, a), (wb, b) = nodes[k], nodes[k + 1]
    if wa == wb:  # an edge of one tree: cut its child
        child = (wa, b) if trees[wa].parent[b] == a else (wa, a)
    else:  # the connection: cut the node the round added (the shared data point's copy in the other tree)
        w, n_x, n_y, shared = solution
        child = (1 - w, n_y) if shared else (w, n_x)
    stats["paths_rejected"] += 1
    stats["nodes_cut"] += trees[child[0]].cut(child[1])
    return None


FREE_CHUNK = 256  # memory rows per check_points call (fixed: one compilation)


def _mark_free(spec: Spec, st: PlannerSettings, mq, my, free, lo: int, hi: int):
    """Sets ``free[lo:hi]``: the memory rows whose own reading passes the point check (no Jacobian)."""
    for c in range(lo, hi, FREE_CHUNK):
        n = min(FREE_CHUNK, hi - c)
        rows = np.concatenate([np.arange(c, c + n), np.full(FREE_CHUNK - n, c)])
        pv = check_points(spec, mq[rows], my[rows], margin_px=st.margin_px, margin_rad=st.margin_rad,
                          min_singular=st.min_singular)
        free[c:c + n] = np.asarray(pv.valid)[:n]


def _count_label(label, stats, d, i, c):
    """Records the label of a matched memory row (1 inlier, 2 outlier) and counts replaced / dropped."""
    get = (lambda n: d[n][i]) if c is None else (lambda n: d[n][i, c])
    status = int(get("status"))
    if status in (NODATA, DEFERRED):
        return
    orig = int(get("orig"))
    if status in (REPLACED, DROPPED):
        stats["outliers_replaced" if status == REPLACED else "outliers_dropped"] += 1
        if orig >= 0:
            label[orig] = 2
    elif bool(get("labelled")) and orig >= 0 and label[orig] == 0:
        label[orig] = 1


def _nodata_reason(pred_known, pred_valid, pred_reasons) -> str:
    """Why an extension end without data was (not) explored, for the failure statistics."""
    if not bool(pred_known):
        return "NODATA (no prediction)"
    if bool(pred_valid):
        return "NODATA (explored)"
    return f"predicted {Reason.describe(int(pred_reasons))}"


def _request(requests, tree, q, pred_known, pred_valid):
    """Queues exploration at q where the prediction there is known and free."""
    if bool(pred_known) and bool(pred_valid):
        requests.append((tree, np.asarray(q, np.float32)))


def _choose_requests(requests, E, radius):
    """Up to E exploration centres in the order requested, none within ``radius`` of another."""
    chosen: list[tuple[int, np.ndarray]] = []
    for w, q in requests:
        if len(chosen) >= E:
            break
        if all(np.linalg.norm(q - c) > radius for _, c in chosen):
            chosen.append((w, np.asarray(q, np.float32)))
    return chosen


def plan_with(observer, spec: Spec, start_y, goal_s, memory: Memory, *, start_q, goal_q,
              settings: PlannerSettings | None = None, seed: int = 0, scene: str = "",
              measurements: int = 0, exploratory_motions: int = 0) -> Plan:
    """Plans from the start ``(start_q, start_y)`` to the goal image ``goal_s`` on raw data, model-free.

    Args:
      observer:    ``(key, q (B, nq)) -> y (B, ny)``: the camera (simulated or real)
      spec:        joint limits, image size and point counts
      start_y:     taught reading at the start, px                        (ny,)
      goal_s:      taught target reading at the goal (s*), px             (ns,)
      memory:      raw samples, e.g. from ``vmrrt.model_free.planner.problem.define`` (copied, never changed)
      start_q:     start joint angles, rad                                (nq,)
      goal_q:      goal joint angles (where s* was taught), rad           (nq,)
      settings:    ``PlannerSettings`` (None: defaults)
      seed:        seeds every random choice (same seed and round/sample budgets: same plan)
      scene:       a name recorded in the plan
      measurements, exploratory_motions: readings already taken (teaching, prefill), for the totals

    Returns:
      ``Plan``; unsolved plans carry ``failure_reason``.

    Raises:
      ValueError: shapes that do not match the spec, NaN readings or joint angles, a memory too
        small, or a start or goal that is itself invalid (the message names its reasons).

    References:
      LaValle & Kuffner (RRT-Connect); Shademan & Jägersand (robust visual-motor planning).
    """
    st = settings or PlannerSettings()
    if not isinstance(st, PlannerSettings):
        raise ValueError(f"settings must be PlannerSettings, got {type(st).__name__}")
    t0 = time.perf_counter()
    c0 = compile_seconds()
    r = solve(observer, spec, start_y, goal_s, memory, start_q=start_q, goal_q=goal_q, settings=st,
              key=jax.random.fold_in(jax.random.key(int(seed)), 1), measurements=measurements, exploratory_motions=exploratory_motions)
    trees = r["trees"]
    q = np.zeros((0, spec.nq), np.float32)
    y = np.zeros((0, spec.ny), np.float32)
    J = np.zeros((0, spec.ny, spec.nq), np.float32)
    fov = occ = np.zeros(0, np.float32)
    raw = 0
    swapped = np.zeros(0, bool)
    if r["path"] is not None:
        q, y, J, swapped = r["path"]  # path-consistent Jacobians, every edge re-checked by solve
        raw = len(q)
        keep, chk = shortcut(spec, q, y, J, st)
        q, y, J = q[keep], y[keep], J[keep]
        smoothed = smooth(spec, q, y, J, st) if st.smooth else None
        if smoothed is not None:
            q, y, chk = smoothed
        fov, occ = chk["fov_margin"].astype(np.float32), chk["occlusion_margin"].astype(np.float32)
    label = r["label"]
    stats = r["stats"]
    total = time.perf_counter() - t0
    # every kernel compiled while planning (round, checks, smoother); JAX times spans by the wall clock
    compile_s = min(compile_seconds() - c0, total)
    return Plan(
        q=q, s=y[:, : spec.ns], o=y[:, spec.ns:], J=J, solved=r["path_nodes"] is not None,
        failure_reason="" if r["path_nodes"] is not None else _failure(r), scene=scene, seed=int(seed),
        edge_fov_margin=fov, edge_occlusion_margin=occ, rounds=r["rounds"], samples=r["samples"],
        tree_sizes=np.array([t.n for t in trees], np.int64), raw_waypoints=raw,
        measurements=int(stats["measurements"]), exploratory_motions=int(stats["exploratory_motions"]),
        outliers_detected=int(np.sum(label == 2)), outliers_replaced=int(stats["outliers_replaced"]),
        outliers_dropped=int(stats["outliers_dropped"]), jacobians_replaced=int(swapped.sum()), plan_time_s=total - compile_s,
        compile_time_s=compile_s, device_time_s=r["device_s"], explore_time_s=r["explore_s"],
        trees={"start": trees[0].export(), "goal": trees[1].export()}, settings=dataclasses.asdict(st),
    )


def _failure(r) -> str:
    top = ", ".join(f"{k} {v}" for k, v in r["reasons"].most_common(3))
    sizes = "+".join(str(t.n) for t in r["trees"])
    return f"{r['failure']}: the trees ({sizes} nodes) did not connect; most frequent rejections: {top or 'none'}"


__all__ = ["solve", "plan_with", "path_holds", "argmin_filled", "OK", "REPLACED", "DROPPED", "NODATA"]
