"""Compiled (Numba) kernels of the CBF-QP filter: the constraint rows of a scene and the exact
feasibility presolve.

``scene_rows`` computes, for every active agent of a scene, the rows ``controllers.cbf.build_problem``
builds (the same formulas, the same order), with plain loops instead of NumPy calls: a scene of 25
agents takes tens of microseconds instead of about a millisecond of NumPy call overhead.
``tests/test_cbf.py`` checks it row for row against ``build_problem``.
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True)
def scene_rows(
    act,  # (A,) int64 active slots, ascending
    active,  # (N,) bool
    is_vehicle,  # (N,) bool
    pos,  # (N, 2)
    heading,  # (N,)
    route_heading,  # (N,)
    steer,  # (N,)
    speed,  # (N,)
    nominal,  # (N, 2)
    offsets,  # (N, Dm) disc offsets along the heading, padded
    n_disc,  # (N,) int64
    radius,  # (N,)
    class_par,  # (2, 5): per class (0 robot, 1 vehicle) mid, half, a_min, a_max, v_max
    par,  # (9,): g1, g2, margin, range_vehicle, range_robot, l_r, steer_max, road_edge, dt
    max_neighbours,
    max_rows,
):
    """Rows of every agent in ``act``: (rows (A, R, 2), rhs (A, R), meta (A, R, 3), count (A,),
    nominal (A, 2), lo (A, 2), hi (A, 2)); agent a's problem is the first count[a] rows."""
    g1, g2, margin = par[0], par[1], par[2]
    l_r, steer_max, road_edge, dt = par[5], par[6], par[7], par[8]
    n_act = act.shape[0]
    n = is_vehicle.shape[0]
    dm = offsets.shape[1]
    r_max = max_rows + 2 * dm
    rows = np.zeros((n_act, r_max, 2))
    rhs = np.zeros((n_act, r_max))
    meta = np.zeros((n_act, r_max, 3), dtype=np.int64)
    count = np.zeros(n_act, dtype=np.int64)
    nom_out = np.zeros((n_act, 2))
    lo_out = np.zeros((n_act, 2))
    hi_out = np.zeros((n_act, 2))
    # Every agent's disc centres (along its heading) and velocity (course direction).
    centre = np.zeros((n, dm, 2))
    vel = np.zeros((n, 2))
    for j in range(n):
        cj, sj = math.cos(heading[j]), math.sin(heading[j])
        for k in range(n_disc[j]):
            centre[j, k, 0] = pos[j, 0] + offsets[j, k] * cj
            centre[j, k, 1] = pos[j, 1] + offsets[j, k] * sj
        if is_vehicle[j]:
            course = heading[j] + math.atan(0.5 * math.tan(steer[j]))
        else:
            course = route_heading[j]
        vel[j, 0] = speed[j] * math.cos(course)
        vel[j, 1] = speed[j] * math.sin(course)
    # Scratch per agent.
    nb = np.zeros(max_neighbours, dtype=np.int64)
    nb_d = np.zeros(max_neighbours)
    ego_c = np.zeros((dm, 2))
    ego_v = np.zeros((dm, 2))
    ego_k = np.zeros((dm, 2))
    n_pairs_max = dm * max_neighbours * dm
    p_row = np.zeros((n_pairs_max, 2))
    p_rhs = np.zeros(n_pairs_max)
    p_h = np.zeros(n_pairs_max)
    p_meta = np.zeros((n_pairs_max, 3), dtype=np.int64)
    for a in range(n_act):
        i = act[a]
        veh = is_vehicle[i]
        cls = 1 if veh else 0
        mid, half = class_par[cls, 0], class_par[cls, 1]
        a_min, a_max, v_max = class_par[cls, 2], class_par[cls, 3], class_par[cls, 4]
        v = speed[i]
        a_lo = max(a_min, -v / dt)
        a_hi = max(min(a_max, (v_max - v) / dt), a_lo)
        lo_out[a, 0] = (a_lo - mid) / half
        hi_out[a, 0] = (a_hi - mid) / half
        lo_out[a, 1] = -1.0 if veh else 0.0
        hi_out[a, 1] = 1.0 if veh else 0.0
        nom_out[a, 0] = nominal[i, 0]
        nom_out[a, 1] = nominal[i, 1] if veh else 0.0
        nd = n_disc[i]
        # c'' = J u + k per ego disc; J's columns (j00, j10) for u_a and (j01, j11) for u_d.
        if veh:
            beta = math.atan(0.5 * math.tan(steer[i]))
            psi = heading[i]
            ecx, ecy = math.cos(psi + beta), math.sin(psi + beta)
            ncx, ncy = -ecy, ecx
            ehx, ehy = math.cos(psi), math.sin(psi)
            nhx, nhy = -ehy, ehx
            yaw = v * math.sin(beta) / l_r
            d_n = nom_out[a, 1] * steer_max
            t = 0.5 * math.tan(d_n)
            g = t / math.sqrt(1.0 + t * t)
            dg = 0.5 / math.cos(d_n) ** 2 * (1.0 + t * t) ** -1.5
            lat = v * v / l_r
            j00, j10 = half * ecx, half * ecy
            j01, j11 = lat * dg * steer_max * ncx, lat * dg * steer_max * ncy
            kbx = mid * ecx + lat * (g - dg * d_n) * ncx
            kby = mid * ecy + lat * (g - dg * d_n) * ncy
            for e in range(nd):
                o = offsets[i, e]
                ego_c[e, 0] = pos[i, 0] + o * ehx
                ego_c[e, 1] = pos[i, 1] + o * ehy
                ego_v[e, 0] = v * ecx + o * yaw * nhx
                ego_v[e, 1] = v * ecy + o * yaw * nhy
                ego_k[e, 0] = kbx - o * yaw * yaw * ehx
                ego_k[e, 1] = kby - o * yaw * yaw * ehy
            rng = par[3]
        else:
            ex, ey = math.cos(route_heading[i]), math.sin(route_heading[i])
            j00, j10, j01, j11 = half * ex, half * ey, 0.0, 0.0
            for e in range(nd):
                o = offsets[i, e]
                ego_c[e, 0] = pos[i, 0] + o * ex
                ego_c[e, 1] = pos[i, 1] + o * ey
                ego_v[e, 0] = v * ex
                ego_v[e, 1] = v * ey
                ego_k[e, 0] = mid * ex
                ego_k[e, 1] = mid * ey
            rng = par[4]
        # Neighbours: other active agents with centres closer than the range, nearest first
        # (ties by slot, as a stable sort), at most max_neighbours (insertion into a sorted list).
        k_nb = 0
        for j in range(n):
            if j == i or not active[j]:
                continue
            d = math.hypot(pos[j, 0] - pos[i, 0], pos[j, 1] - pos[i, 1])
            if not d < rng:
                continue
            if k_nb == max_neighbours and not d < nb_d[k_nb - 1]:
                continue
            q = k_nb if k_nb < max_neighbours else max_neighbours - 1
            while q > 0 and d < nb_d[q - 1]:
                nb[q] = nb[q - 1]
                nb_d[q] = nb_d[q - 1]
                q -= 1
            nb[q] = j
            nb_d[q] = d
            if k_nb < max_neighbours:
                k_nb += 1
        # Pairs, ego disc major, then neighbour-major discs.
        n_p = 0
        for e in range(nd):
            for q in range(k_nb):
                j = nb[q]
                for k in range(n_disc[j]):
                    dpx, dpy = ego_c[e, 0] - centre[j, k, 0], ego_c[e, 1] - centre[j, k, 1]
                    dvx, dvy = ego_v[e, 0] - vel[j, 0], ego_v[e, 1] - vel[j, 1]
                    big_d = radius[i] + radius[j] + margin
                    h = dpx * dpx + dpy * dpy - big_d * big_d
                    h_dot = 2.0 * (dpx * dvx + dpy * dvy)
                    p_row[n_p, 0] = 2.0 * (dpx * j00 + dpy * j10)
                    p_row[n_p, 1] = 2.0 * (dpx * j01 + dpy * j11)
                    p_rhs[n_p] = (
                        -2.0 * (dvx * dvx + dvy * dvy)
                        - 2.0 * (dpx * ego_k[e, 0] + dpy * ego_k[e, 1])
                        - (g1 + g2) * h_dot
                        - g1 * g2 * h
                    )
                    p_h[n_p] = h
                    p_meta[n_p, 0] = j
                    p_meta[n_p, 1] = e
                    p_meta[n_p, 2] = k
                    n_p += 1
        # Keep the max_rows pairs with the smallest h (stable), in their original order.
        if n_p > max_rows:
            order = np.argsort(p_h[:n_p], kind="mergesort")[:max_rows]
            keep = np.sort(order)
        else:
            keep = np.arange(n_p)
        m = 0
        for r in keep:
            rows[a, m, 0] = p_row[r, 0]
            rows[a, m, 1] = p_row[r, 1]
            rhs[a, m] = p_rhs[r]
            meta[a, m, 0] = p_meta[r, 0]
            meta[a, m, 1] = p_meta[r, 1]
            meta[a, m, 2] = p_meta[r, 2]
            m += 1
        if veh:
            # Road edges, per ego disc top then bottom: h = sign * y + edge with sign -1 (top), +1.
            edge = road_edge - radius[i]
            for e in range(nd):
                for side in range(2):
                    sign = -1.0 if side == 0 else 1.0
                    rows[a, m, 0] = sign * j10
                    rows[a, m, 1] = sign * j11
                    rhs[a, m] = (
                        -sign * ego_k[e, 1] - (g1 + g2) * sign * ego_v[e, 1] - g1 * g2 * (edge + sign * ego_c[e, 1])
                    )
                    meta[a, m, 0] = -1 if side == 0 else -2
                    meta[a, m, 1] = e
                    meta[a, m, 2] = 0
                    m += 1
        for r in range(m):
            norm = math.sqrt(rows[a, r, 0] ** 2 + rows[a, r, 1] ** 2)
            if norm >= 1e-9:
                rows[a, r, 0] /= norm
                rows[a, r, 1] /= norm
                rhs[a, r] /= norm
        count[a] = m
    return rows, rhs, meta, count, nom_out, lo_out, hi_out


@numba.njit(cache=True)
def feasible(a, b, lo, hi, tol):
    """Whether some u with lo <= u <= hi meets a u >= b - tol, for (m, 2) rows a.

    Components with lo == hi are constants. With one free component the rows cut an interval;
    with two, a non-empty polygon has a vertex where two of its lines (rows or box edges) meet,
    so every pairwise intersection is tried until one meets every constraint."""
    m = a.shape[0]
    free0, free1 = hi[0] > lo[0], hi[1] > lo[1]
    # Rows on the free components only (constants moved right), flat rows checked at once.
    gx = np.empty(m + 4)
    gy = np.empty(m + 4)
    hh = np.empty(m + 4)
    n = 0
    for k in range(m):
        ax = a[k, 0] if free0 else 0.0
        ay = a[k, 1] if free1 else 0.0
        rhs = b[k] - (0.0 if free0 else a[k, 0] * lo[0]) - (0.0 if free1 else a[k, 1] * lo[1])
        if abs(ax) < 1e-12 and abs(ay) < 1e-12:
            if rhs > tol:
                return False  # a row no action changes, and it fails
            continue
        gx[n], gy[n], hh[n] = ax, ay, rhs
        n += 1
    if n == 0:
        return True
    if not (free0 and free1):
        # One free component c: rows c_k u >= h_k bound u from one side each.
        c = 0 if free0 else 1
        low, high = lo[c], hi[c]
        for k in range(n):
            ck = gx[k] if c == 0 else gy[k]
            if ck > 0:
                low = max(low, hh[k] / ck)
            else:
                high = min(high, hh[k] / ck)
        return low <= high + tol
    gx[n], gy[n], hh[n] = 1.0, 0.0, lo[0]
    gx[n + 1], gy[n + 1], hh[n + 1] = 0.0, 1.0, lo[1]
    gx[n + 2], gy[n + 2], hh[n + 2] = -1.0, 0.0, -hi[0]
    gx[n + 3], gy[n + 3], hh[n + 3] = 0.0, -1.0, -hi[1]
    n_lines = n + 4
    for p in range(n_lines):
        for q in range(p + 1, n_lines):
            det = gx[p] * gy[q] - gy[p] * gx[q]
            if abs(det) <= 1e-12:
                continue
            x = (hh[p] * gy[q] - gy[p] * hh[q]) / det
            y = (gx[p] * hh[q] - hh[p] * gx[q]) / det
            ok = True
            for k in range(n_lines):
                if gx[k] * x + gy[k] * y < hh[k] - tol:
                    ok = False
                    break
            if ok:
                return True
    return False
