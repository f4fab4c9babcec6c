"""Slow, obviously correct float64 NumPy reference of the UVS rollout law (vmrrt.model_free.servo).

Plain loops over steps and points, same law, same gates, same Broyden secant. The readings are
given (the kernel's recorded ones), so the comparison isolates the law from the camera.
"""

from __future__ import annotations

import numpy as np


def broyden_update(J, dq, dy, alpha, max_innovation):
    """J + alpha (dy - J dq) dq^T / |dq|^2 per point; points with NaN or a large innovation keep their rows."""
    J = J.copy()
    step2 = float(dq @ dq)
    if step2 == 0.0:
        return J
    for p in range(J.shape[0] // 2):
        r = dy[2 * p:2 * p + 2] - J[2 * p:2 * p + 2] @ dq
        if np.all(np.isfinite(r)) and np.hypot(*r) <= max_innovation:
            J[2 * p:2 * p + 2] += alpha * np.outer(r, dq) / step2
    return J


def rollout(readings, spec, st, q0, plan_s, plan_J, n_wp, plan_q=None):
    """Runs the law on given target readings (T, ns): dict(q (T+1, nq), trusted (T, nt), wp (T,), stop, steps).

    With joint waypoints ``plan_q`` (K, nq) the step minimises |J dq + gain e|^2_W + beta |dq - gain (q_k - q)|^2,
    beta = joint_weight^2.
    """
    nt, nq = spec.ntarget, spec.nq
    lo = np.asarray(spec.q_low) + st.joint_margin
    hi = np.asarray(spec.q_high) - st.joint_margin
    plan_s, plan_J = np.asarray(plan_s, np.float64), np.asarray(plan_J, np.float64)
    q = np.asarray(q0, np.float64)
    J = plan_J[0].copy()
    wp = min(1, n_wp - 1)
    anchor = plan_s[0].reshape(nt, 2).copy()
    anchor_q = np.tile(q, (nt, 1))
    age = np.zeros(nt, int)
    q_ref, s_ref = q.copy(), plan_s[0].copy()
    short = settled = steps = 0
    stop = 0
    qs, trs, wps = [q.copy()], [], []
    for t in range(len(readings)):
        y = np.asarray(readings[t], np.float64)
        if stop:
            qs.append(q.copy()); trs.append(np.zeros(nt, bool)); wps.append(wp)
            continue
        s = y[: 2 * nt]
        trusted = np.zeros(nt, bool)
        for i in range(nt):
            pred = anchor[i] + J[2 * i:2 * i + 2] @ (q - anchor_q[i])
            si = s[2 * i:2 * i + 2]
            gate = max(st.gate_px, 6 * st.noise_px) + st.gate_growth_px * age[i]
            trusted[i] = bool(np.all(np.isfinite(si)) and np.hypot(*(si - pred)) <= gate)
        rows = np.repeat(trusted, 2)
        s_t = np.where(rows, s, np.nan)
        if np.linalg.norm(q - q_ref) >= st.secant_step:
            J = broyden_update(J, q - q_ref, s_t - s_ref, st.alpha, st.max_innovation)
            q_ref, s_ref = q.copy(), s_t.copy()
        for i in range(nt):
            if trusted[i]:
                anchor[i], anchor_q[i], age[i] = s[2 * i:2 * i + 2], q, 0
            else:
                age[i] += 1
        enough = trusted.sum() >= st.min_points

        def err(k):
            d = [np.hypot(*(s[2 * i:2 * i + 2] - plan_s[k][2 * i:2 * i + 2])) for i in range(nt) if trusted[i]]
            return max(d) if d else 0.0

        if wp < n_wp - 1 and enough and err(wp) <= st.waypoint_tol_px:
            J = plan_J[wp].copy()
            wp += 1
        e_max = err(wp)
        if wp >= n_wp - 1 and e_max <= st.goal_tol_px:
            settled += int(trusted.all())
        else:
            settled = 0
        goal = settled >= st.settle_steps
        short = 0 if enough else short + 1
        lost = short >= st.lost_steps
        trs.append(trusted); wps.append(wp)
        if goal or lost:
            stop = 1 if goal else 2
        elif enough:
            W = np.diag(rows.astype(float))
            G = J.T @ W @ J
            mu = st.damping * np.trace(G) / nq + 1e-12
            e = np.where(rows, s - plan_s[wp], 0.0)
            b = J.T @ W @ e
            if plan_q is not None:
                beta = st.joint_weight**2
                mu += beta
                b = b - beta * (np.asarray(plan_q[wp], np.float64) - q)
            dq = -st.gain * np.linalg.solve(G + mu * np.eye(nq), b)
            big = np.max(np.abs(dq))
            if big > st.max_step:
                dq *= st.max_step / big
            q = np.clip(q + dq, lo, hi)
            steps += 1
        qs.append(q.copy())
    return dict(q=np.array(qs), trusted=np.array(trs), wp=np.array(wps), stop=stop, steps=steps)
