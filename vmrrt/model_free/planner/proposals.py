"""The round's proposals: random samples, nearest nodes, extensions, data points, connect chains, edge checks.

``proposals(spec, *statics)`` builds ``propose``, the pure device function of one round that draws
``batch`` samples and computes, for each slot, everything the trees need to grow (see
``vmrrt.model_free.planner.birrt`` for the algorithm):

1. a random configuration (uniform in the sampling box, or the other tree's root with
   probability ``goal_bias``, ...) matched to its nearest free memory sample (a data point);
2. the nearest node of the slot's tree and the extension end, matched to its nearest memory
   sample within ``match_radius`` and labelled by the robust fit of its neighbours (outliers
   replaced or dropped; the first ``fit_slots`` matched ends are fitted, further ones DEFERRED);
3. the extension's edge check at ``grow_L`` points;
4. for the first ``connect_slots`` grown extensions, the other tree's connect chain and the
   direct edge.

Nothing here changes a tree: the caller grows them from the result (a dict of (B, ...) arrays).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from vmrrt.model_free.estimate import estimate_one
from vmrrt.model_free.memory import knn
from vmrrt.model_free.planner.settings import PlannerSettings
from vmrrt.types import Spec
from vmrrt.model_free import validity
from vmrrt.model_free.validity import check_edge

OK, REPLACED, DROPPED, NODATA, DEFERRED = 0, 1, 2, 3, 4  # status of a data point match (DEFERRED: no fit slot left)


PARAMS = ("step", "connect_radius", "keep_target_bias", "goal_bias", "other_tree_bias", "local_bias", "local_sigma",
          "image_bias", "image_spread", "sample_radius", "match_radius", "image_weight", "fit_radius", "replace_radius",
          "outlier_threshold", "outlier_min_px", "max_cond", "margin_px", "margin_rad", "min_singular")


BUDGETS = ("max_rounds", "max_samples", "max_measurements")  # traced too: a budget change never recompiles
NO_LIMIT = 2.0 ** 30  # max_samples None


def param_vector(st: PlannerSettings) -> np.ndarray:
    """The traced numbers of a plan in ``PARAMS + BUDGETS`` order, one vector (changing them never recompiles)."""
    return np.array([getattr(st, n) for n in PARAMS] + [NO_LIMIT if getattr(st, n) is None else getattr(st, n)
                                                        for n in BUDGETS], np.float32)


def statics(st: PlannerSettings) -> tuple:
    """The static settings that shape ``proposals`` (its arguments after ``spec``)."""
    M = min(st.connect_slots, st.batch)
    return (st.batch, st.connect_steps, min(st.fit_slots, st.batch), M, min(st.connect_fit_slots, M * st.connect_steps),
            st.k, st.estimator, st.n_subsets, st.n_iter, st.grow_L)


def vouched(spec: Spec, y: jax.Array, point_ok: jax.Array) -> jax.Array:
    """A node's readings without the obstacle points its neighbourhood's fit cannot vouch for; (N, ny).

    The outlier label tests only points the fit has (``point_ok``: at least nq + 1 neighbours read
    the point). An obstacle corner that the neighbours did not see (it leaves the image nearby) is
    therefore never tested: a corrupted reading of it would pass as data and could clear occlusion
    where the box is. Such points become undelivered (NaN), so occlusion there is decided without
    them or, with fewer than three obstacle points left, stays undecidable. Target points are left
    as read (not examined here).

    Args:
      y:        readings of the nodes, NaN pair = not delivered      (N, ny)
      point_ok: the fit holds the point                            (N, npts)
    """
    obstacle = jnp.arange(spec.npts) >= spec.ntarget
    return jnp.where(jnp.repeat(obstacle & ~point_ok, 2, axis=-1), jnp.nan, y)


def thresholds(p: dict) -> validity.Thresholds:
    """The validity thresholds among the round's traced parameters ``p`` (name -> value)."""
    return validity.Thresholds(p["margin_px"], p["margin_rad"], p["min_singular"], jnp.int32(3))


def proposals(spec: Spec, batch, C, FE, M, FC, k, estimator, n_subsets, n_iter, L):
    """``propose(memory, free, tq, ty, tJ, tn, key, box_lo, box_hi, roots, slot_q, slot_forced, slot_which, p)``.

    Args of ``propose``:
      memory:       the planner's ``Memory``
      free:         memory rows whose own reading is a free point (sampling targets)   (capacity,)
      tq, ty, tJ:   both trees' search views (cut nodes far away and unread)     (2, T, nq), (2, T, ny), (2, T, ny, nq)
      tn:           nodes filled per tree                                                 (2,)
      key:          PRNG key of the round
      box_lo, box_hi: the sampling box, rad                                               (nq,)
      roots:        the trees' root configurations                                        (2, nq)
      slot_q, slot_forced: forced extension targets (retried deferred / explored ends)   (B, nq), (B,)
      slot_which:   the tree each slot extends (0 start, 1 goal)                          (B,)
      p:            traced parameters, name -> value (``PARAMS``)
    """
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
        node_y = vouched(spec, node_y, put(True, ok_pt))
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

    def edges(qa, ya, Ja, qb, yb, Jb, p):
        th = thresholds(p)
        f = lambda *a: check_edge(spec, *a, th, L, True)  # noqa: E731
        return jax.vmap(f)(qa, ya, Ja, qb, yb, Jb)

    def propose(memory, free, tq, ty, tJ, tn, key, box_lo, box_hi, roots, slot_q, slot_forced, slot_which, p):
        B = batch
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
        nb = knn(memory.replace(valid=memory.valid & free), q_rand, 1, p["sample_radius"])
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
        return out

    return propose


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


__all__ = ["proposals", "param_vector", "BUDGETS", "statics", "thresholds", "argmin_filled", "PARAMS", "OK", "REPLACED", "DROPPED", "NODATA", "DEFERRED"]
