"""Slow, obviously correct float64 NumPy reference of the UVS rollout law (vmrrt.model_free.servo).

Plain loops over steps and points, same law, same Kalman tracks, same noise estimate and scaled
gates, same Broyden secant. The readings are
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


def noise_scale(window, min_samples):
    """MAD scale of |second differences| (any shape, NaN: none): median / (0.6745 sqrt 6), 0 below min_samples."""
    a = np.asarray(window, np.float64).ravel()
    a = a[np.isfinite(a)]
    if len(a) < min_samples:
        return 0.0
    return float(np.median(a)) / (0.6744897501960817 * np.sqrt(6.0))


def rollout(readings, spec, st, q0, plan_s, plan_J, n_wp, plan_q=None):
    """Runs the law on given target readings (T, ns): dict(q (T+1, nq), trusted (T, nt), wp (T,), noise (T,), error (T,), stop, steps).

    Each target point is a scalar-variance Kalman track predicted by J; a reading is trusted when its
    innovation is within max(gate_px, gate_sigmas sigma) + growth * age; sigma is the MAD
    scale of the J-corrected second differences of the last noise_window steps. With joint waypoints
    ``plan_q`` (K, nq) the step minimises |J dq + gain e|^2_W + beta |dq - gain (q_k - q)|^2, beta = joint_weight^2.
    """
    nt, nq = spec.ntarget, spec.nq
    lo = np.asarray(spec.q_low) + st.joint_margin
    hi = np.asarray(spec.q_high) - st.joint_margin
    plan_s, plan_J = np.asarray(plan_s, np.float64), np.asarray(plan_J, np.float64)
    q = np.asarray(q0, np.float64)
    J = plan_J[0].copy()
    wp = min(1, n_wp - 1)
    x = plan_s[0].reshape(nt, 2).copy()  # tracks at their last update
    xq = np.tile(q, (nt, 1))
    P = np.full(nt, st.prior_px**2)
    age = np.zeros(nt, int)
    streak = np.zeros(nt, int)
    y1, y2 = x.copy(), x.copy()  # last two readings per point
    q1, q2 = q.copy(), q.copy()
    window = np.full((st.noise_window, nt, 2), np.nan)
    sigma = 0.0
    q_ref, s_ref = q.copy(), plan_s[0].copy()
    short = settled = steps = stall = 0
    best = np.inf
    stop = 0
    qs, trs, wps, noises, errs = [q.copy()], [], [], [], []
    for t in range(len(readings)):
        y = np.asarray(readings[t], np.float64)
        if stop:
            qs.append(q.copy()); trs.append(np.zeros(nt, bool)); wps.append(wp); noises.append(sigma); errs.append(np.nan)
            continue
        s = y[: 2 * nt].reshape(nt, 2)
        trusted = np.zeros(nt, bool)
        xf = np.zeros((nt, 2))
        Pn = np.zeros(nt)
        for i in range(nt):
            Ji = J[2 * i:2 * i + 2]
            move = Ji @ (q - xq[i])
            pred, Pp = x[i] + move, P[i] + st.model_error**2 * float(move @ move)
            gate = max(st.gate_px, st.gate_sigmas * sigma) + st.gate_growth_px * age[i]
            trusted[i] = bool(np.all(np.isfinite(s[i])) and np.hypot(*(s[i] - pred)) <= gate)
            if trusted[i]:
                K = Pp / (Pp + sigma**2) if Pp + sigma**2 > 0 else 1.0
                xf[i], Pn[i] = pred + K * (s[i] - pred), max((1 - K) * Pp, sigma**2 / st.track_memory)
            else:
                xf[i], Pn[i] = pred, Pp
        slot = np.full((nt, 2), np.nan)
        for i in range(nt):
            if trusted[i] and streak[i] >= 2:
                Ji = J[2 * i:2 * i + 2]
                slot[i] = np.abs(s[i] - 2 * y1[i] + y2[i] - Ji @ (q - 2 * q1 + q2))
        window[t % st.noise_window] = slot
        sigma = noise_scale(window, st.noise_min_samples)
        for i in range(nt):
            y2[i] = y1[i]
            if trusted[i]:
                y1[i] = s[i]
            streak[i] = streak[i] + 1 if trusted[i] else 0
        q2, q1 = q1.copy(), q.copy()
        rows = np.repeat(trusted, 2)
        sf = xf.reshape(-1)
        s_t = np.where(rows, sf, np.nan)
        if np.linalg.norm(q - q_ref) >= st.secant_step:
            J = broyden_update(J, q - q_ref, s_t - s_ref, st.alpha, st.max_innovation)
            q_ref, s_ref = q.copy(), s_t.copy()
        for i in range(nt):
            if trusted[i]:
                x[i], xq[i], P[i], age[i] = xf[i], q, Pn[i], 0
            else:
                age[i] += 1
        enough = trusted.sum() >= st.min_points

        def err(k):
            d = [np.hypot(*(xf[i] - plan_s[k][2 * i:2 * i + 2])) for i in range(nt) if trusted[i]]
            return max(d) if d else 0.0

        if enough:  # progress towards the current waypoint
            if err(wp) < best - st.stall_px:
                best, stall = err(wp), 0
            else:
                stall += 1
        reached = err(wp) <= max(st.waypoint_tol_px, st.waypoint_sigmas * sigma)
        if wp < n_wp - 1 and enough and (reached or stall >= st.stall_steps):
            J = plan_J[wp].copy()
            wp += 1
            best, stall = np.inf, 0
        e_max = err(wp)
        within = all(np.hypot(*(xf[i] - plan_s[wp][2 * i:2 * i + 2])) <= max(st.goal_tol_px, st.goal_sigmas * np.sqrt(P[i]))
                     for i in range(nt) if trusted[i])
        if wp >= n_wp - 1 and within:
            settled += int(trusted.all())
        else:
            settled = 0
        goal = settled >= max(st.settle_steps, min(st.track_memory, (st.goal_sigmas * sigma / st.goal_tol_px) ** 2))
        short = 0 if enough else short + 1
        lost = short >= st.lost_steps
        trs.append(trusted); wps.append(wp); noises.append(sigma); errs.append(e_max)
        if goal or lost:
            stop = 1 if goal else 2
        elif enough:
            W = np.diag(rows.astype(float))
            G = J.T @ W @ J
            mu = st.damping * np.trace(G) / nq + 1e-12
            e = np.where(rows, sf - plan_s[wp], 0.0)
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
    return dict(q=np.array(qs), trusted=np.array(trs), wp=np.array(wps), noise=np.array(noises), error=np.array(errs), stop=stop, steps=steps)
