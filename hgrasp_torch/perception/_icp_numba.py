"""Compiled (Numba) CPU kernels of :func:`hgrasp_torch.perception.icp.icp` and of
Algorithm 1's point-to-plane score and finger regions.

The torch core of :mod:`hgrasp_torch.perception.icp` runs every pair of a batch in lock
step with vectorised tensor operations. On a CPU, with batches of thousands of small pairs
(Algorithm 1 screens 16-point patches), its time goes into the few hundred tensor
operations per iteration, not into arithmetic. These kernels run the same algorithm on
the same :class:`~hgrasp_torch.perception.icp_index.TargetIndex` one pair at a time in
compiled loops: the warm-started matching (local-grid lookup, greedy steps on the k-NN graph, the
bisector-plane margins of settled pairs), Kabsch by the Newton polar iteration (with
Horn's quaternion method where the torch core falls back to an SVD) or the linearised
point-to-plane step, the over-relaxation and Open3D's stopping rule, step for step as in
the torch core. They work in float64 throughout (the torch core
works in float32 by default), so iterates agree with the torch core's to rounding and a
near-tie may resolve the other way; the tests compare the two backends.

Numba compiles the kernels on first use (about 15 s; :func:`hgrasp_torch.perception.warm_up`
does it up front) and caches them next to this file.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# the torch core's constants (hgrasp_torch.perception.icp, icp_index and icp_fit),
# repeated here because compiled code reads module globals as constants; they must stay
# equal (the tests check)
_G = 5
_G0 = 12
_ACCEL_COS = 0.9
_SETTLE = 0.05
_REFINE_STEPS = 8
_MARGIN_EPS = 2e-3
_POLAR_DET = 1e-6
_POLAR_MAX_IT = 20
_POLAR_TOL = 1e-8
_NN_STEPS = 32  # greedy steps of nearest_neighbors (4 x _REFINE_STEPS)

_OPTS = dict(cache=True, nogil=True, fastmath=False, error_model="numpy")


@njit(**_OPTS)
def _d2(flat, j, q0, q1, q2):
    a = flat[j, 0] - q0
    b = flat[j, 1] - q1
    c = flat[j, 2] - q2
    return a * a + b * b + c * c


@njit(**_OPTS)
def _greedy_step(flat, nbr, k1, c, q0, q1, q2):
    """One greedy step from ``c``: the nearest of row ``c``'s first ``k1`` graph entries
    (column 0 is ``c`` itself); returns (new point, column of the minimum)."""
    best = _d2(flat, nbr[c, 0], q0, q1, q2)
    arg = 0
    for j in range(1, k1):
        d = _d2(flat, nbr[c, j], q0, q1, q2)
        if d < best:
            best = d
            arg = j
    return nbr[c, arg], arg


@njit(**_OPTS)
def _greedy_margin(flat, nbr, inv_sep, k1, c, q0, q1, q2):
    """One greedy step with the bisector-plane margin of the kept match (0 if it moved)."""
    d0 = _d2(flat, nbr[c, 0], q0, q1, q2)
    best = d0
    arg = 0
    gap = np.inf
    for j in range(1, k1):
        d = _d2(flat, nbr[c, j], q0, q1, q2)
        if d < best:
            best = d
            arg = j
        g = (d - d0) * inv_sep[c, j]
        if g < gap:
            gap = g
    if arg != 0:
        gap = 0.0
    return nbr[c, arg], gap


@njit(**_OPTS)
def _greedy_until(flat, nbr, k1, c, q0, q1, q2, steps):
    for _ in range(steps):
        n, _a = _greedy_step(flat, nbr, k1, c, q0, q1, q2)
        if n == c:
            break
        c = n
    return c


@njit(**_OPTS)
def _coarse(coarse_lo, coarse_inv, coarse_table, t, q0, q1, q2):
    c0 = math.floor((q0 - coarse_lo[t, 0]) * coarse_inv[t, 0])
    c1 = math.floor((q1 - coarse_lo[t, 1]) * coarse_inv[t, 1])
    c2 = math.floor((q2 - coarse_lo[t, 2]) * coarse_inv[t, 2])
    c0 = min(max(c0, 0.0), _G0 - 1.0)
    c1 = min(max(c1, 0.0), _G0 - 1.0)
    c2 = min(max(c2, 0.0), _G0 - 1.0)
    lin = (int(c0) * _G0 + int(c1)) * _G0 + int(c2) + t * _G0 * _G0 * _G0
    return coarse_table[lin]


@njit(**_OPTS)
def _cofactors(x, cof):
    """Cofactor matrix of a row-major 3 x 3 ``x`` (9) into ``cof``; returns det."""
    cof[0] = x[4] * x[8] - x[5] * x[7]
    cof[1] = x[5] * x[6] - x[3] * x[8]
    cof[2] = x[3] * x[7] - x[4] * x[6]
    cof[3] = x[2] * x[7] - x[1] * x[8]
    cof[4] = x[0] * x[8] - x[2] * x[6]
    cof[5] = x[1] * x[6] - x[0] * x[7]
    cof[6] = x[1] * x[5] - x[2] * x[4]
    cof[7] = x[2] * x[3] - x[0] * x[5]
    cof[8] = x[0] * x[4] - x[1] * x[3]
    return x[0] * cof[0] + x[1] * cof[1] + x[2] * cof[2]


@njit(**_OPTS)
def _kabsch_rotation(s, out, x, cof, nxt, work_a, work_v):
    """``R`` maximising ``trace(R S)`` (``s``: 3 x 3), into ``out`` (3 x 3): the polar
    factor of ``S^T`` by scaled Newton where ``det S`` is clearly positive (as the torch
    core), else Horn's quaternion method (:func:`_horn`)."""
    nrm = 0.0
    for i in range(3):
        for j in range(3):
            v = s[j, i]  # x = S^T, row-major
            x[3 * i + j] = v
            nrm += v * v
    nrm = max(math.sqrt(nrm), 1e-300)
    for a in range(9):
        x[a] /= nrm
    det = _cofactors(x, cof)
    if det > _POLAR_DET:
        change = np.inf
        for _ in range(_POLAR_MAX_IT):
            g = det ** (-1.0 / 3.0)
            h = 0.5 / (g * det)
            change = 0.0
            for a in range(9):
                v = x[a] * (0.5 * g) + cof[a] * h
                change += (v - x[a]) ** 2
                nxt[a] = v
            for a in range(9):
                x[a] = nxt[a]
            if change <= _POLAR_TOL * _POLAR_TOL:
                break
            det = _cofactors(x, cof)
        if change <= _POLAR_TOL * _POLAR_TOL:
            for i in range(3):
                for j in range(3):
                    out[i, j] = x[3 * i + j]
            return
    _horn(s, nrm, out, work_a, work_v)


@njit(**_OPTS)
def _horn(s, nrm, out, a, v):
    """The same rotation by Horn's quaternion method (the unit eigenvector of the largest
    eigenvalue of a symmetric 4 x 4 matrix, by cyclic Jacobi rotations): always a proper
    rotation, so reflections and planar or collinear point sets need no special case. The
    fallback of :func:`_kabsch_rotation` (the torch core takes an SVD there). ``a``, ``v``:
    4 x 4 work arrays."""
    sxx, sxy, sxz = s[0, 0] / nrm, s[0, 1] / nrm, s[0, 2] / nrm
    syx, syy, syz = s[1, 0] / nrm, s[1, 1] / nrm, s[1, 2] / nrm
    szx, szy, szz = s[2, 0] / nrm, s[2, 1] / nrm, s[2, 2] / nrm
    a[0, 0] = sxx + syy + szz
    a[0, 1] = a[1, 0] = syz - szy
    a[0, 2] = a[2, 0] = szx - sxz
    a[0, 3] = a[3, 0] = sxy - syx
    a[1, 1] = sxx - syy - szz
    a[1, 2] = a[2, 1] = sxy + syx
    a[1, 3] = a[3, 1] = szx + sxz
    a[2, 2] = -sxx + syy - szz
    a[2, 3] = a[3, 2] = syz + szy
    a[3, 3] = -sxx - syy + szz
    for i in range(4):
        for j in range(4):
            v[i, j] = 1.0 if i == j else 0.0
    for _sweep in range(50):
        off = 0.0
        for i in range(3):
            for j in range(i + 1, 4):
                off += a[i, j] * a[i, j]
        if off < 1e-30:
            break
        for i in range(3):
            for j in range(i + 1, 4):
                if a[i, j] == 0.0:
                    continue
                theta = (a[j, j] - a[i, i]) / (2.0 * a[i, j])
                tt = (1.0 if theta >= 0 else -1.0) / (abs(theta) + math.sqrt(theta * theta + 1.0))
                c = 1.0 / math.sqrt(tt * tt + 1.0)
                sn = tt * c
                for k in range(4):  # A <- A J (columns i, j)
                    aki, akj = a[k, i], a[k, j]
                    a[k, i] = c * aki - sn * akj
                    a[k, j] = sn * aki + c * akj
                for k in range(4):  # A <- J^T A (rows i, j)
                    aik, ajk = a[i, k], a[j, k]
                    a[i, k] = c * aik - sn * ajk
                    a[j, k] = sn * aik + c * ajk
                for k in range(4):
                    vki, vkj = v[k, i], v[k, j]
                    v[k, i] = c * vki - sn * vkj
                    v[k, j] = sn * vki + c * vkj
    best = 0
    for i in range(1, 4):
        if a[i, i] > a[best, best]:
            best = i
    q0, q1, q2, q3 = v[0, best], v[1, best], v[2, best], v[3, best]
    qn = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
    q0, q1, q2, q3 = q0 / qn, q1 / qn, q2 / qn, q3 / qn
    out[0, 0] = q0 * q0 + q1 * q1 - q2 * q2 - q3 * q3
    out[0, 1] = 2.0 * (q1 * q2 - q0 * q3)
    out[0, 2] = 2.0 * (q1 * q3 + q0 * q2)
    out[1, 0] = 2.0 * (q1 * q2 + q0 * q3)
    out[1, 1] = q0 * q0 - q1 * q1 + q2 * q2 - q3 * q3
    out[1, 2] = 2.0 * (q2 * q3 - q0 * q1)
    out[2, 0] = 2.0 * (q1 * q3 - q0 * q2)
    out[2, 1] = 2.0 * (q2 * q3 + q0 * q1)
    out[2, 2] = q0 * q0 - q1 * q1 - q2 * q2 + q3 * q3


@njit(**_OPTS)
def _log_so3(r, w):
    cos = (r[0, 0] + r[1, 1] + r[2, 2] - 1.0) / 2.0
    cos = min(max(cos, -1.0), 1.0)
    ang = math.acos(cos)
    if ang > 1e-6:
        scale = ang / (2.0 * max(math.sin(ang), 1e-12))
    else:
        scale = 0.5
    w[0] = (r[2, 1] - r[1, 2]) * scale
    w[1] = (r[0, 2] - r[2, 0]) * scale
    w[2] = (r[1, 0] - r[0, 1]) * scale


@njit(**_OPTS)
def _rodrigues(w0, w1, w2, out):
    ang = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    a = max(ang, 1e-12)
    x, y, z = w0 / a, w1 / a, w2 / a
    s, c = math.sin(ang), math.cos(ang)
    oc = 1.0 - c
    out[0, 0] = x * x * oc + c
    out[0, 1] = x * y * oc - z * s
    out[0, 2] = x * z * oc + y * s
    out[1, 0] = y * x * oc + z * s
    out[1, 1] = y * y * oc + c
    out[1, 2] = y * z * oc - x * s
    out[2, 0] = z * x * oc - y * s
    out[2, 1] = z * y * oc + x * s
    out[2, 2] = z * z * oc + c


@njit(**_OPTS)
def _matmul3(a, b, out):
    for i in range(3):
        for j in range(3):
            out[i, j] = a[i, 0] * b[0, j] + a[i, 1] * b[1, j] + a[i, 2] * b[2, j]


@njit(**_OPTS)
def _solve6(a, b, d):
    """``d = a^-1 b`` for a symmetric positive definite 6 x 6 ``a`` (Cholesky; falls back
    to LU where a pivot is not positive). ``a`` and ``b`` are overwritten."""
    ok = True
    for j in range(6):
        s = a[j, j]
        for k in range(j):
            s -= a[j, k] * a[j, k]
        if not s > 0.0:
            ok = False
            break
        ljj = math.sqrt(s)
        a[j, j] = ljj
        for i in range(j + 1, 6):
            s = a[i, j]
            for k in range(j):
                s -= a[i, k] * a[j, k]
            a[i, j] = s / ljj
    if not ok:
        return False
    for i in range(6):  # L y = b
        s = b[i]
        for k in range(i):
            s -= a[i, k] * d[k]
        d[i] = s / a[i, i]
    for i in range(5, -1, -1):  # L^T x = y
        s = d[i]
        for k in range(i + 1, 6):
            s -= a[k, i] * d[k]
        d[i] = s / a[i, i]
    return True


@njit(**_OPTS)
def _match_all(flat, nbr, k_full, coarse_lo, coarse_inv, coarse_table, t, y, ln, cur, steps):
    for i in range(ln):
        c = _coarse(coarse_lo, coarse_inv, coarse_table, t, y[i, 0], y[i, 1], y[i, 2])
        cur[i] = _greedy_until(flat, nbr, k_full, c, y[i, 0], y[i, 1], y[i, 2], steps)


@njit(**_OPTS)
def _grid_kbest(flat, order, gstart, g, lo0, lo1, lo2, h, q0, q1, q2, skip, k, bd, bi):
    """The ``k`` nearest points to ``q`` in one target's uniform grid (exact): cells in
    rings of growing Chebyshev radius around ``q``'s cell until the ``k``-th best distance
    lies within the searched block (faces on the grid's border do not count: nothing lies
    beyond them). ``order[gstart[c]:gstart[c + 1]]`` are cell ``c``'s flat rows; row
    ``skip`` is left out. Writes the sorted squared distances and rows into ``bd``, ``bi``;
    returns how many were found."""
    a0 = min(max(int(math.floor((q0 - lo0) / h)), 0), g - 1)
    b0 = min(max(int(math.floor((q1 - lo1) / h)), 0), g - 1)
    c0 = min(max(int(math.floor((q2 - lo2) / h)), 0), g - 1)
    filled = 0
    r = 0
    while True:
        for a in range(max(a0 - r, 0), min(a0 + r, g - 1) + 1):
            for b in range(max(b0 - r, 0), min(b0 + r, g - 1) + 1):
                for c in range(max(c0 - r, 0), min(c0 + r, g - 1) + 1):
                    if max(abs(a - a0), abs(b - b0), abs(c - c0)) != r:
                        continue
                    cell = (a * g + b) * g + c
                    for p in range(gstart[cell], gstart[cell + 1]):
                        i = order[p]
                        if i == skip:
                            continue
                        d = _d2(flat, i, q0, q1, q2)
                        if filled == k and d >= bd[k - 1]:
                            continue
                        pos = filled if filled < k else k - 1
                        while pos > 0 and bd[pos - 1] > d:  # insertion into the k best
                            bd[pos] = bd[pos - 1]
                            bi[pos] = bi[pos - 1]
                            pos -= 1
                        bd[pos] = d
                        bi[pos] = i
                        if filled < k:
                            filled += 1
        gap = np.inf  # distance from q to the nearest inner face of the searched block
        if a0 - r > 0:
            gap = min(gap, q0 - (lo0 + (a0 - r) * h))
        if a0 + r + 1 < g:
            gap = min(gap, lo0 + (a0 + r + 1) * h - q0)
        if b0 - r > 0:
            gap = min(gap, q1 - (lo1 + (b0 - r) * h))
        if b0 + r + 1 < g:
            gap = min(gap, lo1 + (b0 + r + 1) * h - q1)
        if c0 - r > 0:
            gap = min(gap, q2 - (lo2 + (c0 - r) * h))
        if c0 + r + 1 < g:
            gap = min(gap, lo2 + (c0 + r + 1) * h - q2)
        if gap == np.inf or (filled == k and bd[k - 1] <= gap * gap):
            return filled
        r += 1


@njit(**_OPTS)
def pair_index_kernel(pts, lens, k, goff, gdim, flat, nbr, inv_sep, spacing, centroid,
                      order, gstart, glo, gh):
    """The graph part of a target index (``icp_index.build_target_index``'s ``centroid``,
    ``flat``, ``neighbors``, ``inv_sep`` and ``spacing``), target by target, for targets that
    serve one or a few pairs each: the local and coarse grids cost more to build than such
    a target's pairs save with them. In their place each target gets a uniform grid
    (``gdim[t]`` cells an axis over its bounding box, ``glo``/``gh`` its corner and cell
    edge, cell ``c``'s rows ``order[gstart[goff[t] + c] : gstart[goff[t] + c + 1]]``), which
    finds the graph's neighbours here and ICP's first matches exactly.

    ``pts``: ``T x m x 3`` padded targets with ``lens`` valid points. Each valid point's
    ``k`` nearest other points (ties to the first found), self first, padded with self;
    ``spacing`` is the lower median of the nearest-neighbour distances (``nanmedian``'s),
    1 where that is not positive.
    """
    t_count, m, _ = pts.shape
    best_d = np.empty(k)
    best_i = np.empty(k, dtype=np.int64)
    nn1 = np.empty(m)
    cell_of = np.empty(m, dtype=np.int64)
    for t in range(t_count):
        ln = lens[t]
        base = t * m
        g = gdim[t]
        gs = goff[t]
        c0 = c1 = c2 = 0.0
        for j in range(ln):
            c0 += pts[t, j, 0]
            c1 += pts[t, j, 1]
            c2 += pts[t, j, 2]
        c0, c1, c2 = c0 / ln, c1 / ln, c2 / ln
        centroid[t, 0], centroid[t, 1], centroid[t, 2] = c0, c1, c2
        lo0 = lo1 = lo2 = np.inf
        hi0 = hi1 = hi2 = -np.inf
        for j in range(m):
            if j < ln:
                flat[base + j, 0] = pts[t, j, 0] - c0
                flat[base + j, 1] = pts[t, j, 1] - c1
                flat[base + j, 2] = pts[t, j, 2] - c2
                lo0, hi0 = min(lo0, flat[base + j, 0]), max(hi0, flat[base + j, 0])
                lo1, hi1 = min(lo1, flat[base + j, 1]), max(hi1, flat[base + j, 1])
                lo2, hi2 = min(lo2, flat[base + j, 2]), max(hi2, flat[base + j, 2])
            else:
                flat[base + j, 0] = flat[base + j, 1] = flat[base + j, 2] = 0.0
            order[base + j] = base + j
            for c in range(k + 1):
                nbr[base + j, c] = base + j
                inv_sep[base + j, c] = 0.0
        h = max(hi0 - lo0, hi1 - lo1, hi2 - lo2, 1e-12) * (1.0 + 1e-9) / g
        glo[t, 0], glo[t, 1], glo[t, 2] = lo0, lo1, lo2
        gh[t] = h
        # counting sort of the points into the cells
        for c in range(g * g * g + 1):
            gstart[gs + c] = 0
        for j in range(ln):
            a = min(int((flat[base + j, 0] - lo0) / h), g - 1)
            b = min(int((flat[base + j, 1] - lo1) / h), g - 1)
            c = min(int((flat[base + j, 2] - lo2) / h), g - 1)
            cell_of[j] = (a * g + b) * g + c
            gstart[gs + cell_of[j] + 1] += 1
        for c in range(g * g * g):
            gstart[gs + c + 1] += gstart[gs + c]
        for c in range(g * g * g + 1):
            gstart[gs + c] += base  # rows of order are flat rows from the target's base
        for j in range(ln):
            cell = gs + cell_of[j]
            order[gstart[cell]] = base + j
            gstart[cell] += 1
        for c in range(g * g * g, 0, -1):  # (the fill moved each start to the next cell's)
            gstart[gs + c] = gstart[gs + c - 1]
        gstart[gs] = base
        for j in range(ln):
            filled = _grid_kbest(flat, order, gstart[gs:], g, lo0, lo1, lo2, h,
                                 flat[base + j, 0], flat[base + j, 1], flat[base + j, 2],
                                 base + j, k, best_d, best_i)
            for c in range(filled):
                nbr[base + j, 1 + c] = best_i[c]
                sep = math.sqrt(best_d[c])
                inv_sep[base + j, 1 + c] = 0.5 / sep if sep > 0.0 else 0.0
            nn1[j] = math.sqrt(best_d[0]) if filled > 0 else np.inf
        srt = np.sort(nn1[:ln])
        med = srt[(ln - 1) // 2]
        spacing[t] = med if (med > 0.0 and math.isfinite(med)) else 1.0


@njit(**_OPTS)
def _match_grid(flat, order, gstart, g, glo, h, y, ln, cur, bd, bi):
    """Exact nearest neighbours of ``y[:ln]`` in one target's grid (``pair_index_kernel``)."""
    for i in range(ln):
        _grid_kbest(flat, order, gstart, g, glo[0], glo[1], glo[2], h, y[i, 0], y[i, 1],
                    y[i, 2], -1, 1, bd, bi)
        cur[i] = bi[0]


@njit(**_OPTS)
def _metrics(flat, y, cur, ln, gate2, w):
    cnt = 0
    sse = 0.0
    for i in range(ln):
        d = _d2(flat, cur[i], y[i, 0], y[i, 1], y[i, 2])
        if d <= gate2:
            w[i] = 1.0
            cnt += 1
            sse += d
        else:
            w[i] = 0.0
    rmse = math.sqrt(sse / max(cnt, 1))
    return cnt, rmse, cnt / ln


@njit(**_OPTS)
def _transform(x, r, t, ln, y):
    for i in range(ln):
        for a in range(3):
            y[i, a] = r[a, 0] * x[i, 0] + r[a, 1] * x[i, 1] + r[a, 2] * x[i, 2] + t[a]


@njit(**_OPTS)
def _plane_fit(x_moved, cur, w, ln, flat, normals, r, t, rn, tn, am, bv, a_keep, b_keep, dv,
               jac, dr):
    """One linearised point-to-plane step from ``(r, t)`` into ``(rn, tn)`` (the torch
    core's ``point_to_plane_step``): the 6 x 6 normal equations of the inliers, ridge 1e-9 trace."""
    for i in range(6):
        bv[i] = 0.0
        for j in range(6):
            am[i, j] = 0.0
    for i in range(ln):
        if w[i] == 0.0:
            continue
        c = cur[i]
        n0, n1, n2 = normals[c, 0], normals[c, 1], normals[c, 2]
        y0, y1, y2 = x_moved[i, 0], x_moved[i, 1], x_moved[i, 2]
        res = (y0 - flat[c, 0]) * n0 + (y1 - flat[c, 1]) * n1 + (y2 - flat[c, 2]) * n2
        jac[0] = y1 * n2 - y2 * n1
        jac[1] = y2 * n0 - y0 * n2
        jac[2] = y0 * n1 - y1 * n0
        jac[3] = n0
        jac[4] = n1
        jac[5] = n2
        for a in range(6):
            bv[a] += jac[a] * res
            for e in range(a + 1):
                am[a, e] += jac[a] * jac[e]
    tr = 0.0
    for a in range(6):
        tr += am[a, a]
        for e in range(a + 1, 6):
            am[a, e] = am[e, a]
    lam = 1e-9 * max(tr, 1e-18)
    for a in range(6):
        am[a, a] += lam
    a_keep[:, :] = am
    b_keep[:] = bv
    if not _solve6(am, bv, dv):
        dv[:] = np.linalg.solve(a_keep, b_keep)
    _rodrigues(-dv[0], -dv[1], -dv[2], dr)
    _matmul3(dr, r, rn)
    for a in range(3):
        tn[a] = (dr[a, 0] * t[0] + dr[a, 1] * t[1] + dr[a, 2] * t[2]) - dv[3 + a]


@njit(**_OPTS)
def _kabsch_fit(x, cur, w, ln, flat, rn, tn, s, xk, cof, nxt, a4, v4):
    """The rigid fit of the inlier matches into ``(rn, tn)`` (the torch core's ``kabsch_fit``)."""
    ws = 0.0
    mx0 = mx1 = mx2 = 0.0
    mp0 = mp1 = mp2 = 0.0
    for a in range(3):
        for e in range(3):
            s[a, e] = 0.0
    for i in range(ln):
        if w[i] == 0.0:
            continue
        c = cur[i]
        ws += 1.0
        mx0 += x[i, 0]
        mx1 += x[i, 1]
        mx2 += x[i, 2]
        mp0 += flat[c, 0]
        mp1 += flat[c, 1]
        mp2 += flat[c, 2]
        for a in range(3):
            for e in range(3):
                s[a, e] += x[i, a] * flat[c, e]
    ws = max(ws, 1e-12)
    mx0, mx1, mx2 = mx0 / ws, mx1 / ws, mx2 / ws
    mp0, mp1, mp2 = mp0 / ws, mp1 / ws, mp2 / ws
    for a in range(3):
        ma = mx0 if a == 0 else (mx1 if a == 1 else mx2)
        s[a, 0] -= ws * ma * mp0
        s[a, 1] -= ws * ma * mp1
        s[a, 2] -= ws * ma * mp2
    _kabsch_rotation(s, rn, xk, cof, nxt, a4, v4)
    tn[0] = mp0 - (rn[0, 0] * mx0 + rn[0, 1] * mx1 + rn[0, 2] * mx2)
    tn[1] = mp1 - (rn[1, 0] * mx0 + rn[1, 1] * mx1 + rn[1, 2] * mx2)
    tn[2] = mp2 - (rn[2, 0] * mx0 + rn[2, 1] * mx1 + rn[2, 2] * mx2)


@njit(**_OPTS)
def _relax(r, t, rn, tn, radius, accel, accel_ok, prev, delta, tmp, winc, dr):
    """Over-relaxation: when the update ``(r, t) -> (rn, tn)`` points the way of the last one
    (cosine above 0.9 in (rotation vector x radius, translation)) and ``accel_ok``, scale it
    by ``accel`` in place; ``prev`` becomes this update."""
    for a in range(3):
        for e in range(3):  # rn @ r^T
            tmp[a, e] = rn[a, 0] * r[e, 0] + rn[a, 1] * r[e, 1] + rn[a, 2] * r[e, 2]
    _log_so3(tmp, winc)
    for a in range(3):
        delta[a] = winc[a] * radius
        delta[3 + a] = tn[a] - t[a]
    dot = n_d = n_p = 0.0
    for a in range(6):
        dot += delta[a] * prev[a]
        n_d += delta[a] * delta[a]
        n_p += prev[a] * prev[a]
    cosang = dot / max(math.sqrt(n_d) * math.sqrt(n_p), 1e-30)
    if cosang > _ACCEL_COS and accel_ok:
        _rodrigues(winc[0] * accel, winc[1] * accel, winc[2] * accel, dr)
        _matmul3(dr, r, rn)
        for a in range(3):
            tn[a] = t[a] + accel * delta[3 + a]
    for a in range(6):
        prev[a] = delta[a]


@njit(**_OPTS)
def _rematch_local(y, cur, ln, flat, nbr, k_near, local_table, inv_cell):
    """Unsettled pairs: each match from the local grid of the previous one (the nearer of
    the cell's two points); a query beyond that grid takes one greedy step on the near
    graph."""
    g3 = _G * _G * _G
    for i in range(ln):
        c = cur[i]
        q0, q1, q2 = y[i, 0], y[i, 1], y[i, 2]
        f0 = math.floor((q0 - flat[c, 0]) * inv_cell + _G / 2.0)
        f1 = math.floor((q1 - flat[c, 1]) * inv_cell + _G / 2.0)
        f2 = math.floor((q2 - flat[c, 2]) * inv_cell + _G / 2.0)
        far = (min(f0, f1, f2) < 0.0) or (max(f0, f1, f2) > _G - 1.0)
        f0 = min(max(f0, 0.0), _G - 1.0)
        f1 = min(max(f1, 0.0), _G - 1.0)
        f2 = min(max(f2, 0.0), _G - 1.0)
        lin = c * g3 + int(f0) * _G * _G + int(f1) * _G + int(f2)
        a0 = local_table[lin, 0]
        a1 = local_table[lin, 1]
        c = a1 if _d2(flat, a1, q0, q1, q2) < _d2(flat, a0, q0, q1, q2) else a0
        if far:
            c, _a = _greedy_step(flat, nbr, k_near, c, q0, q1, q2)
        cur[i] = c


@njit(**_OPTS)
def _rematch_settled(y, y_prev, cur, slack, ln, flat, nbr, inv_sep, k_step, eps):
    """Settled pairs: a match is checked (one greedy step, with its margin) only once its
    point has moved, since the last check, by more than that check's margin."""
    for i in range(ln):
        dx = y[i, 0] - y_prev[i, 0]
        dy = y[i, 1] - y_prev[i, 1]
        dz = y[i, 2] - y_prev[i, 2]
        slack[i] -= math.sqrt(dx * dx + dy * dy + dz * dz)
        if slack[i] < 0.0:
            c, gap = _greedy_margin(flat, nbr, inv_sep, k_step, cur[i], y[i, 0], y[i, 1],
                                    y[i, 2])
            cur[i] = c
            slack[i] = gap - eps


@njit(**_OPTS)
def icp_kernel(xc, lens, tid, r0, t0, caps, flat, normals, nbr, k_near, inv_sep, local_table,
               local_inv_cell, coarse_lo, coarse_inv, coarse_table, spacing, max_iter, tol,
               gate2, accel, plane, near, out_r, out_t, out_rmse, out_fit, out_conv, out_it,
               light, goff, gdim, order, gstart, glo, gh):
    """The torch core's loop, one pair at a time (see the module docstring).

    ``xc``: ``B x n x 3`` centred sources (``lens``), ``r0``/``t0``: the internal initial
    transform (centred source -> centred target), ``flat`` etc.: the index's arrays in
    float64 / int64. Writes the internal transform, rmse, fitness, converged and iterations
    of every pair.

    ``light``: the index is a :func:`pair_index_kernel` one (graph, spacing and a uniform
    grid per target; ``goff`` .. ``gh`` its grid arrays): the first matches are exact (by
    the grid) and unsettled pairs re-match by greedy descent on the graph from the previous
    match (at most ``_REFINE_STEPS`` steps); settled pairs are checked as with the full
    index.
    """
    b, n, _ = xc.shape
    k_full = nbr.shape[1]
    k_step = k_near if near else k_full
    # work arrays, allocated once for all pairs
    y, y_prev = np.empty((n, 3)), np.empty((n, 3))
    cur, w, slack = np.empty(n, dtype=np.int64), np.empty(n), np.empty(n)
    r, rn, tmp, dr, s = (np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3)),
                         np.empty((3, 3)), np.empty((3, 3)))
    t, tn, winc = np.empty(3), np.empty(3), np.empty(3)
    delta, prev, bv, b_keep, dv, jac = (np.empty(6), np.empty(6), np.empty(6), np.empty(6),
                                        np.empty(6), np.empty(6))
    xk, cof, nxt = np.empty(9), np.empty(9), np.empty(9)
    am, a_keep = np.empty((6, 6)), np.empty((6, 6))
    a4, v4 = np.empty((4, 4)), np.empty((4, 4))
    bd1, bi1 = np.empty(1), np.empty(1, dtype=np.int64)
    for p in range(b):
        ln = lens[p]
        x = xc[p]
        tt = tid[p]
        for i in range(3):
            t[i] = t0[p, i]
            for j in range(3):
                r[i, j] = r0[p, i, j]
        _transform(x, r, t, ln, y)
        if light:
            _match_grid(flat, order, gstart[goff[tt]:], gdim[tt], glo[tt], gh[tt], y, ln, cur,
                        bd1, bi1)
        else:
            _match_all(flat, nbr, k_full, coarse_lo, coarse_inv, coarse_table, tt, y, ln, cur,
                       _REFINE_STEPS)
        cnt, rmse, fit = _metrics(flat, y, cur, ln, gate2, w)
        settled = False
        accel_ok = True
        prev[:] = 0.0
        slack[:] = -np.inf
        radius = 0.0
        for i in range(ln):
            radius = max(radius, math.sqrt(x[i, 0] ** 2 + x[i, 1] ** 2 + x[i, 2] ** 2))
        sp = spacing[tt]
        cap = min(max(caps[p], 1), max_iter)
        it = 0
        done_conv = False
        for _ in range(max_iter):
            failed = cnt < 3
            if not failed:
                if plane:
                    _plane_fit(y, cur, w, ln, flat, normals, r, t, rn, tn, am, bv, a_keep,
                               b_keep, dv, jac, dr)
                else:
                    _kabsch_fit(x, cur, w, ln, flat, rn, tn, s, xk, cof, nxt, a4, v4)
                if accel > 1.0:
                    _relax(r, t, rn, tn, radius, accel, accel_ok, prev, delta, tmp, winc, dr)
                r[:, :] = rn
                t[:] = tn
                it += 1
            y_prev[:ln] = y[:ln]
            _transform(x, r, t, ln, y)
            if not settled and light:
                for i in range(ln):
                    cur[i] = _greedy_until(flat, nbr, k_full, cur[i], y[i, 0], y[i, 1], y[i, 2],
                                           _REFINE_STEPS)
            elif not settled:
                _rematch_local(y, cur, ln, flat, nbr, k_near, local_table, local_inv_cell[tt])
            else:
                _rematch_settled(y, y_prev, cur, slack, ln, flat, nbr, inv_sep, k_step,
                                 _MARGIN_EPS * sp)
            prev_rmse, prev_fit = rmse, fit
            cnt, rmse, fit = _metrics(flat, y, cur, ln, gate2, w)
            crit = abs(rmse - prev_rmse) < tol and abs(fit - prev_fit) < tol and settled
            if accel > 1.0 and rmse > prev_rmse:
                accel_ok = False
            if abs(rmse - prev_rmse) < _SETTLE * sp:
                settled = True
            done_conv = crit and not failed
            if done_conv or failed or it >= cap:
                break
        out_t[p, :] = t
        out_r[p, :, :] = r
        out_rmse[p] = rmse
        out_fit[p] = fit
        out_conv[p] = done_conv
        out_it[p] = it


@njit(**_OPTS)
def plane_score_kernel(src, lens, rot, trans, centroid, tid, flat, nbr, coarse_lo,
                       coarse_inv, coarse_table, target, target_normals, base, gate2, out):
    """Truncated point-to-plane RMSE of each moved source (``candidates._plane_score``).

    Each valid point of ``src[b]`` (original coordinates), moved by ``rot[b]``,
    ``trans[b]``, is matched as :func:`~hgrasp_torch.perception.icp_index.nearest_neighbors`
    does: from the coarse grid, by greedy descent (at most 32 steps on the full graph);
    ``target``/``target_normals`` are the target's original points and normals, whose row
    of flat index ``f`` is ``f - base[b]``.
    """
    b = src.shape[0]
    k_full = nbr.shape[1]
    for p in range(b):
        ln = lens[p]
        tt = tid[p]
        sse = 0.0
        for i in range(ln):
            x0, x1, x2 = src[p, i, 0], src[p, i, 1], src[p, i, 2]
            m0 = rot[p, 0, 0] * x0 + rot[p, 0, 1] * x1 + rot[p, 0, 2] * x2 + trans[p, 0]
            m1 = rot[p, 1, 0] * x0 + rot[p, 1, 1] * x1 + rot[p, 1, 2] * x2 + trans[p, 1]
            m2 = rot[p, 2, 0] * x0 + rot[p, 2, 1] * x1 + rot[p, 2, 2] * x2 + trans[p, 2]
            q0 = m0 - centroid[tt, 0]
            q1 = m1 - centroid[tt, 1]
            q2 = m2 - centroid[tt, 2]
            c = _coarse(coarse_lo, coarse_inv, coarse_table, tt, q0, q1, q2)
            c = _greedy_until(flat, nbr, k_full, c, q0, q1, q2, _NN_STEPS)
            if _d2(flat, c, q0, q1, q2) <= gate2:
                j = c - base[p]
                d = ((m0 - target[j, 0]) * target_normals[j, 0]
                     + (m1 - target[j, 1]) * target_normals[j, 1]
                     + (m2 - target[j, 2]) * target_normals[j, 2])
                sse += d * d
            else:
                sse += gate2
        out[p] = math.sqrt(sse / ln)


@njit(**_OPTS)
def region_masks_kernel(pc, moved, usable, labels, r2, masks):
    """Algorithm 1's finger regions: ``masks[c, f, i]`` is set where the nearest usable
    moved patch point of candidate ``c`` to cloud point ``i`` lies within ``sqrt(r2)`` and
    belongs to finger ``f`` (``labels``). ``pc``: ``n x 3``, ``moved``: ``C x P x 3``, both
    centred on the cloud. Cloud points outside a candidate's box of moved points, grown by
    the radius, cannot be within it and are skipped."""
    c_all, p_max, _ = moved.shape
    n = pc.shape[0]
    r = math.sqrt(r2)
    for c in range(c_all):
        lo0 = lo1 = lo2 = np.inf
        hi0 = hi1 = hi2 = -np.inf
        for j in range(p_max):
            if usable[c, j]:
                lo0 = min(lo0, moved[c, j, 0])
                lo1 = min(lo1, moved[c, j, 1])
                lo2 = min(lo2, moved[c, j, 2])
                hi0 = max(hi0, moved[c, j, 0])
                hi1 = max(hi1, moved[c, j, 1])
                hi2 = max(hi2, moved[c, j, 2])
        for i in range(n):
            x0, x1, x2 = pc[i, 0], pc[i, 1], pc[i, 2]
            if (x0 < lo0 - r or x0 > hi0 + r or x1 < lo1 - r or x1 > hi1 + r
                    or x2 < lo2 - r or x2 > hi2 + r):
                continue
            best = np.inf
            arg = -1
            for j in range(p_max):
                if not usable[c, j]:
                    continue
                a = moved[c, j, 0] - x0
                b = moved[c, j, 1] - x1
                e = moved[c, j, 2] - x2
                d = a * a + b * b + e * e
                if d < best:
                    best = d
                    arg = j
            if arg >= 0 and best <= r2:
                masks[c, labels[c, arg], i] = True
