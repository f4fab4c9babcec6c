"""One pure planner round, ``round(state, pvec) -> state``, and the exploration that follows it.

A round (RRT-Connect, ``batch`` slots at once; the proposals are
``vmrrt.model_free.planner.proposals``) grows both trees as the host loop of earlier versions did,
slot after slot, but without a loop over slots: the candidates of all slots (each slot's extension
end, then its connect-chain steps) are classified at once, the round stops at the first slot that
connects, and new nodes are appended at ``tn + cumsum(new) - 1`` by scatters with
``mode="drop"`` (no atomics: runs are deterministic). A data point already in a tree is that
node again (a cut one ends its slot); one that two candidates of a round bring in enters once.
Extension ends without data that are predicted free become exploration requests: the first
``explore_per_round`` of them at least ``match_radius`` apart are the round's ``req_q``, which
the observer measures (``absorb`` writes the readings in), and are retried first next round.

Shapes: ``B`` slots, ``C`` connect steps, ``E`` exploration centres, ``R = E (2 nq + 1)`` rows.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from vmrrt.model_free.explore import motions
from vmrrt.model_free.memory import Memory
from vmrrt.model_free.planner import path as path_mod
from vmrrt.model_free.planner.proposals import (BUDGETS, DEFERRED, DROPPED, NODATA, OK, PARAMS, REPLACED, proposals,
                                                 statics, thresholds)
from vmrrt.model_free.planner.settings import PlannerSettings
from vmrrt.model_free.planner.state import (BITS, NODATA_EXPLORED, NODATA_UNKNOWN, PREDICTED, PlannerState, Stat,
                                            Status)
from vmrrt.model_free.validity import check_point
from vmrrt.types import Reason, Spec


def make_round(spec: Spec, st: PlannerSettings):
    """``round(state, pvec) -> state`` for one spec and the static settings of ``st``.

    The traced numbers, budgets included, come in ``pvec`` (``param_vector``)."""
    B, C = st.batch, st.connect_steps
    E = st.explore_per_round
    propose = proposals(spec, *statics(st))
    nq = spec.nq

    def round_(s: PlannerState, pvec) -> PlannerState:
        p = dict(zip(PARAMS + BUDGETS, pvec))
        cap, T = s.mq.shape[0], s.tq.shape[1]
        key, k_round, k_explore = jax.random.split(s.key, 3)
        lo, hi = (jnp.asarray(a, jnp.float32) for a in spec.limits)
        box_lo = jnp.where(s.seen, jnp.maximum(s.seen_lo - st.sample_margin, lo), lo)
        box_hi = jnp.where(s.seen, jnp.minimum(s.seen_hi + st.sample_margin, hi), hi)
        j = jnp.arange(B, dtype=jnp.int32)
        forced = j < s.pend_n
        which = jnp.where(forced, s.pend_w, (j + s.rounds) % 2).astype(jnp.int32)
        slot_q = jnp.where(forced[:, None], s.pend_q, 0.0)
        memory = Memory(q=s.mq, y=s.my, valid=s.mv, count=s.count, capacity=cap, nq=nq, ny=spec.ny)
        tq, ty = s.search_view()
        out = propose(memory, s.free, tq, ty, s.tJ, s.tn, k_round, box_lo, box_hi, s.tq[:, 0], slot_q, forced, which, p)
        new, ch = out["new"], out["chain"]
        other = 1 - which
        # -- each slot's extension end
        est = new["status"]
        grown = ((est == OK) | (est == REPLACED)) & out["ext_valid"]
        def existing(t, row):  # noqa: E306
            e = s.node_of[t, jnp.mod(row, cap + 2)]
            return e, (e >= 0) & ~s.alive[t, jnp.maximum(e, 0)]
        ex_e, cut_e = existing(which, new["row"])
        add_e = grown & ~cut_e
        conn = add_e & out["connects"]
        direct = conn & out["direct"]
        # -- each slot's connect chain: step c runs while the steps before it were added and did not reach
        cst = ch["status"]  # (B, C)
        ex_c, cut_c = existing(other[:, None], ch["row"])
        c_ok = ((cst == OK) | (cst == REPLACED)) & out["chain_valid"] & ~cut_c
        runs = [conn & ~direct]
        for c in range(C - 1):
            runs.append(runs[-1] & c_ok[:, c] & ~out["reached"][:, c])
        run_c = jnp.stack(runs, axis=1)  # (B, C) the step is looked at
        add_c = run_c & c_ok
        reach_c = add_c & out["reached"]
        solves = direct | jnp.any(reach_c, axis=1)
        sol_slot = jnp.argmax(solves)  # the first slot that connects (0 when none: then every slot is active)
        found = jnp.any(solves)
        active = (j <= sol_slot) | ~found
        add_e, add_c, run_c = add_e & active, add_c & active[:, None], run_c & active[:, None]
        # -- appends: candidates slot-major, the extension then its chain steps
        N = B * (1 + C)
        cand_t = jnp.concatenate([which[:, None], jnp.broadcast_to(other[:, None], (B, C))], 1).reshape(N)
        cand_row = jnp.concatenate([new["row"][:, None], ch["row"]], 1).reshape(N)
        cand_ex = jnp.concatenate([ex_e[:, None], ex_c], 1).reshape(N)
        cand_add = jnp.concatenate([add_e[:, None], add_c], 1).reshape(N)
        fresh = cand_add & (cand_ex < 0)
        same = (cand_t[:, None] == cand_t[None]) & (cand_row[:, None] == cand_row[None]) & fresh[None] & fresh[:, None]
        first = jnp.argmax(same, axis=1)  # the first fresh candidate of the same data point (itself if none earlier)
        is_first = fresh & (first == jnp.arange(N))
        order = jnp.cumsum(jnp.stack([is_first & (cand_t == 0), is_first & (cand_t == 1)]), axis=1) - 1  # (2, N)
        idx_first = s.tn[cand_t] + order[cand_t, jnp.arange(N)]
        idx = jnp.where(cand_ex >= 0, cand_ex, idx_first[first])
        node_e, node_c = idx.reshape(B, 1 + C)[:, 0], idx.reshape(B, 1 + C)[:, 1:]
        par_c = jnp.concatenate([out["bnear"][:, None], node_c[:, :-1]], 1)
        cand_par = jnp.concatenate([out["near"][:, None], par_c], 1).reshape(N)
        cand_q = jnp.concatenate([new["q"][:, None], ch["q"]], 1).reshape(N, nq)
        cand_y = jnp.concatenate([new["y"][:, None], ch["y"]], 1).reshape(N, spec.ny)
        cand_J = jnp.concatenate([new["J"][:, None], ch["J"]], 1).reshape(N, spec.ny, nq)
        overflow = jnp.any(is_first & (idx_first >= T))
        write = is_first & (idx_first < T)
        flat = jnp.where(write, cand_t * T + idx_first, 2 * T)
        put = lambda buf, v: buf.reshape((2 * T,) + buf.shape[2:]).at[flat].set(v, mode="drop").reshape(buf.shape)  # noqa: E731
        node_of = s.node_of.reshape(-1).at[jnp.where(write, cand_t * (cap + 2) + jnp.mod(cand_row, cap + 2), 2 * (cap + 2))].set(
            idx_first, mode="drop").reshape(s.node_of.shape)
        tn = s.tn + jnp.stack([jnp.sum(write & (cand_t == 0)), jnp.sum(write & (cand_t == 1))]).astype(jnp.int32)
        s2 = s.replace(tq=put(s.tq, cand_q), ty=put(s.ty, cand_y), tJ=put(s.tJ, cand_J), parent=put(s.parent, cand_par),
                       row=put(s.row, cand_row), alive=put(s.alive, jnp.ones(N, bool)), tn=tn, node_of=node_of)
        # -- the connection
        ss = sol_slot
        reach_at = jnp.argmax(reach_c[ss])
        sol = jnp.stack([which[ss], node_e[ss], jnp.where(direct[ss], out["bnear"][ss], node_c[ss, reach_at]),
                         (~direct[ss]).astype(jnp.int32)]).astype(jnp.int32)
        # -- labels and statistics (as the slots were looked at)
        def labels(label, d, looked):  # noqa: E306
            st_, orig = d["status"], d["orig"]
            bad = looked & ((st_ == REPLACED) | (st_ == DROPPED)) & (orig >= 0)
            good = looked & (st_ == OK) & d["labelled"] & (orig >= 0)
            label = label.at[jnp.where(bad, orig, cap)].max(jnp.int8(2), mode="drop")
            return label.at[jnp.where(good, orig, cap)].max(jnp.int8(1), mode="drop")
        label = labels(labels(s.label, new, active), jax.tree.map(lambda a: a.reshape((B * C,) + a.shape[2:]), ch),
                       run_c.reshape(-1))
        n_rep = jnp.sum(active & (est == REPLACED)) + jnp.sum(run_c & (cst == REPLACED))
        n_drop = jnp.sum(active & (est == DROPPED)) + jnp.sum(run_c & (cst == DROPPED))
        deferred = active & (est == DEFERRED)
        unconnected = add_e & ~out["connects"]
        stats = s.stats.at[Stat.OUTLIERS_REPLACED].add(n_rep).at[Stat.OUTLIERS_DROPPED].add(n_drop)
        stats = stats.at[Stat.DEFERRED].add(jnp.sum(deferred)).at[Stat.UNCONNECTED].add(jnp.sum(unconnected))
        nodata = active & (est == NODATA)
        pk, pv_ = new["pred_known"], out["ext_valid"]
        bits = jnp.clip(out["ext_reasons"], 0, BITS - 1)
        bin_ = jnp.where(~pk, NODATA_UNKNOWN, jnp.where(pv_, NODATA_EXPLORED, PREDICTED + bits))
        bin_ = jnp.where(nodata, bin_, jnp.where(est == DROPPED, int(Reason.OUTLIER), bits))
        rejected = nodata | (active & (est == DROPPED)) | (active & ((est == OK) | (est == REPLACED)) & ~out["ext_valid"])
        reasons = s.reasons.at[jnp.where(rejected, bin_, s.reasons.shape[0])].add(1, mode="drop")
        # -- exploration requests (slot order): an end without data predicted free
        req_e = nodata & pk & pv_
        ask_c = run_c & (cst == NODATA) & ch["pred_known"] & out["chain_valid"]
        c_at = jnp.argmax(ask_c, axis=1)
        req_c = jnp.any(ask_c, axis=1)
        rq = jnp.where(req_e[:, None], out["q_new"], out["chain_q"][j, c_at])
        rw = jnp.where(req_e, which, other)
        asked = req_e | req_c
        count_rows = 2 * nq + 1
        room = jnp.minimum(p["max_measurements"].astype(jnp.int32) - s.stats[Stat.MEASUREMENTS], cap - s.count) // count_rows

        def choose(i, c):
            cq, cw, n = c
            far = jnp.all((jnp.linalg.norm(cq - rq[i], axis=1) > p["match_radius"]) | (jnp.arange(E) >= n))
            take = asked[i] & far & (n < E)
            return cq.at[n].set(jnp.where(take, rq[i], cq[jnp.minimum(n, E - 1)]), mode="drop"), \
                cw.at[n].set(jnp.where(take, rw[i], 0), mode="drop"), n + take.astype(jnp.int32)

        cq, cw, n_ch = jax.lax.fori_loop(0, B, choose, (jnp.zeros((E, nq), jnp.float32), jnp.zeros(E, jnp.int32),
                                                        jnp.int32(0)))
        n_ch = jnp.where(overflow, 0, jnp.clip(jnp.minimum(n_ch, room), 0, E)).astype(jnp.int32)
        # -- pending for the next round: the explored ends first, then the deferred ones
        pos = jnp.cumsum(deferred) - 1 + n_ch
        pend_q = jnp.zeros((B, nq), jnp.float32).at[jnp.arange(E)].set(cq, mode="drop")
        pend_w = jnp.zeros(B, jnp.int32).at[jnp.arange(E)].set(cw, mode="drop")
        at = jnp.where(deferred & (pos < B), pos, B)
        pend_q = jnp.where((jnp.arange(B) < n_ch)[:, None], pend_q, 0.0).at[at].set(out["q_new"], mode="drop")
        pend_w = jnp.where(jnp.arange(B) < n_ch, pend_w, 0).at[at].set(which, mode="drop")
        pend_n = jnp.minimum(n_ch + jnp.sum(deferred), B).astype(jnp.int32)
        req_q = jnp.where((jnp.arange(E) < n_ch)[:, None], cq, cq[0])  # idle centres repeat the first
        rounds = s.rounds + 1
        samples = s.samples + B - jnp.sum(forced)
        status = jnp.where(overflow, Status.TREE_FULL, s.status).astype(jnp.int32)
        s3 = s2.replace(label=label, stats=stats, reasons=reasons, key=key, explore_key=k_explore, rounds=rounds,
                        samples=samples.astype(jnp.int32), status=status, solution=jnp.where(found, sol, s.solution),
                        pend_q=pend_q, pend_w=pend_w, pend_n=pend_n, req_q=req_q, req_n=n_ch)
        s3 = s3.cond_update(found & ~overflow, lambda x: path_mod.resolve(spec, x, thresholds(p), st.L), path_mod.RESOLVED)
        # -- budgets; an accepted path needs no exploration (a rejected one does: the trees grow on)
        running = s3.status == Status.RUNNING
        s3 = s3.replace(req_n=jnp.where(running, s3.req_n, 0).astype(jnp.int32))
        status = jnp.where(running & (rounds >= p["max_rounds"]), Status.ROUNDS, s3.status)
        status = jnp.where((status == Status.RUNNING) & (s3.samples >= p["max_samples"]), Status.SAMPLES, status)
        return s3.replace(status=status.astype(jnp.int32))

    return round_


def make_absorb(spec: Spec, st: PlannerSettings):
    """``absorb(state, y, pvec) -> state``: the readings ``y`` (R, ny) of ``explore_rows(state)`` written in."""
    R = st.explore_per_round * (2 * spec.nq + 1)

    def absorb(s: PlannerState, y, pvec) -> PlannerState:
        if y.shape != (R, spec.ny):
            raise ValueError(f"observer returned readings of shape {y.shape}, expected ({R}, {spec.ny}) (the spec says ny={spec.ny})")
        p = dict(zip(PARAMS, pvec))
        cap = s.mq.shape[0]
        q = explore_rows(spec, st, s)
        y = y.astype(jnp.float32)
        n = s.req_n * (2 * spec.nq + 1)
        i = jnp.arange(R, dtype=jnp.int32)
        live = i < n
        rows = jnp.where(live, s.count + i, cap)
        mv_new = jnp.all(jnp.isfinite(q), axis=1)
        th = thresholds(p)
        pv = jax.vmap(lambda qq, yy: check_point(spec, qq, yy, None, th))(q, y)
        good = live & mv_new & jnp.all(jnp.isfinite(y[:, : spec.ns]), axis=1)
        g_lo = jnp.min(jnp.where(good[:, None], q, jnp.inf), axis=0)
        g_hi = jnp.max(jnp.where(good[:, None], q, -jnp.inf), axis=0)
        any_good = jnp.any(good)
        seen_lo = jnp.where(any_good, jnp.where(s.seen, jnp.minimum(s.seen_lo, g_lo), g_lo), s.seen_lo)
        seen_hi = jnp.where(any_good, jnp.where(s.seen, jnp.maximum(s.seen_hi, g_hi), g_hi), s.seen_hi)
        stats = s.stats.at[Stat.MEASUREMENTS].add(n).at[Stat.EXPLORATORY_MOTIONS].add(n)
        return s.replace(mq=s.mq.at[rows].set(q, mode="drop"), my=s.my.at[rows].set(y, mode="drop"),
                         mv=s.mv.at[rows].set(mv_new, mode="drop"), free=s.free.at[rows].set(pv.valid, mode="drop"),
                         count=(s.count + n).astype(jnp.int32), seen_lo=seen_lo, seen_hi=seen_hi, seen=s.seen | any_good,
                         stats=stats, req_n=jnp.int32(0))

    return absorb


def explore_rows(spec: Spec, st: PlannerSettings, s: PlannerState):
    """The configurations the round's exploration measures: each centre, then ``± explore_delta`` per joint (R, nq)."""
    return motions(s.req_q, st.explore_delta, spec.limits).reshape(-1, spec.nq)


__all__ = ["make_round", "make_absorb", "explore_rows"]
