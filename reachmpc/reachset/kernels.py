"""Hot-path kernels of the online reach-set step (numba, no JAX dispatch).

* :func:`interp_table`: multilinear interpolation of a value table at many points, periodic axes
  wrapped, other axes clamped to the grid box; returns the values and, per point, the squared
  distance by which it lay outside the box (so the caller can add a penalty and report it).
* :func:`cell_weights` / :func:`blend_cells`: multilinear blend over the initial-velocity grid ``(u0, v0, r0)`` of the
  reach-set endpoints (and costs) of the same candidate controls.
"""

from __future__ import annotations

import math

import numba
import numpy as np



@numba.njit(cache=True)
def _interp(Vflat, shape, lo, dx, periodic, pts, out, excess):
    P, d = pts.shape
    strides = np.empty(d, np.int64)
    s = 1
    for a in range(d - 1, -1, -1):
        strides[a] = s
        s *= shape[a]
    i0 = np.empty(d, np.int64)
    i1 = np.empty(d, np.int64)
    w = np.empty(d)
    for p in range(P):
        ex = 0.0
        for a in range(d):
            n = shape[a]
            x = (pts[p, a] - lo[a]) / dx[a]
            if periodic[a]:
                x = x - n * np.floor(x / n)
                k = int(np.floor(x))
                if k >= n:
                    k = n - 1
                w[a] = x - k
                i0[a] = k
                i1[a] = 0 if k + 1 >= n else k + 1
            else:
                if x < 0.0:
                    ex += (x * dx[a]) ** 2
                    x = 0.0
                elif x > n - 1:
                    ex += ((x - (n - 1)) * dx[a]) ** 2
                    x = n - 1.0
                k = int(np.floor(x))
                if k > n - 2:
                    k = n - 2
                w[a] = x - k
                i0[a] = k
                i1[a] = k + 1
        acc = 0.0
        for c in range(1 << d):
            wt = 1.0
            idx = 0
            for a in range(d):
                if (c >> a) & 1:
                    wt *= w[a]
                    idx += i1[a] * strides[a]
                else:
                    wt *= 1.0 - w[a]
                    idx += i0[a] * strides[a]
            acc += wt * Vflat[idx]
        out[p] = acc
        excess[p] = ex
    return out


@numba.njit(cache=True)
def _axis(x, lo, dx, n, per):
    """One axis of :func:`_interp`: ``(k0, k1, weight, squared excess)`` of coordinate ``x``."""
    x = (x - lo) / dx
    if per:
        x = x - n * np.floor(x / n)
        k = int(np.floor(x))
        if k >= n:
            k = n - 1
        return k, (0 if k + 1 >= n else k + 1), x - k, 0.0
    ex = 0.0
    if x < 0.0:
        ex = (x * dx) ** 2
        x = 0.0
    elif x > n - 1:
        ex = ((x - (n - 1)) * dx) ** 2
        x = n - 1.0
    k = int(np.floor(x))
    if k > n - 2:
        k = n - 2
    return k, k + 1, x - k, ex


@numba.njit(cache=True)
def _interp3_multi(VU, shape, lo, dx, periodic, pts, out, tmp, excess, acc_u, acc_r, vel):
    """:func:`_interp` of the interleaved three-axis ``(N, 3)`` table ``VU`` at ``pts``, without
    allocation: column 0 to ``out`` and, when ``vel``, columns 1 and 2 *added* to ``acc_u`` /
    ``acc_r`` (the same arithmetic in the same order as three :func:`_interp` calls, so the same
    values bit for bit); ``tmp`` unused scratch kept for the signature."""
    n0, n1, n2 = shape[0], shape[1], shape[2]
    st0, st1 = n1 * n2, n2
    for p in range(pts.shape[0]):
        a0, b0, w0, e0 = _axis(pts[p, 0], lo[0], dx[0], n0, periodic[0])
        a1, b1, w1, e1 = _axis(pts[p, 1], lo[1], dx[1], n1, periodic[1])
        a2, b2, w2, e2 = _axis(pts[p, 2], lo[2], dx[2], n2, periodic[2])
        s0 = s1 = s2 = 0.0
        for c in range(8):
            wt = 1.0
            idx = 0
            if c & 1:
                wt *= w0
                idx += b0 * st0
            else:
                wt *= 1.0 - w0
                idx += a0 * st0
            if (c >> 1) & 1:
                wt *= w1
                idx += b1 * st1
            else:
                wt *= 1.0 - w1
                idx += a1 * st1
            if (c >> 2) & 1:
                wt *= w2
                idx += b2
            else:
                wt *= 1.0 - w2
                idx += a2
            s0 += wt * VU[idx, 0]
            if vel:
                s1 += wt * VU[idx, 1]
                s2 += wt * VU[idx, 2]
        out[p] = s0
        excess[p] = (0.0 + e0) + e1 + e2
        if vel:
            acc_u[p] += s1
            acc_r[p] += s2
    return out


@numba.njit(cache=True)
def _axis_pass(pts, a, lo, dx, n, per, stride, ia, ib, w, e):
    """:func:`_axis` of column ``a`` of every point, structure of arrays: the corner offsets
    ``ia`` / ``ib`` (times ``stride``), the weight ``w`` and the squared excess ``e`` (branch-free
    selects, so the loop vectorises; the same arithmetic, so the same values)."""
    P = pts.shape[0]
    if per:
        for p in range(P):
            x = (pts[p, a] - lo) / dx
            x = x - n * np.floor(x / n)
            k = np.int64(np.floor(x))
            k = n - 1 if k >= n else k
            w[p] = x - k
            ia[p] = k * stride
            ib[p] = (0 if k + 1 >= n else k + 1) * stride
            e[p] = 0.0
    else:
        for p in range(P):
            x = (pts[p, a] - lo) / dx
            lo_ = x < 0.0
            hi_ = x > n - 1
            ex = (x * dx) ** 2 if lo_ else (((x - (n - 1)) * dx) ** 2 if hi_ else 0.0)
            x = 0.0 if lo_ else (n - 1.0 if hi_ else x)
            k = np.int64(np.floor(x))
            k = n - 2 if k > n - 2 else k
            w[p] = x - k
            ia[p] = k * stride
            ib[p] = (k + 1) * stride
            e[p] = ex


@numba.njit(cache=True)
def _interp3_v(V, shape, lo, dx, periodic, pts, out, excess, I, W):
    """:func:`_interp` of the flat three-axis table ``V`` at ``pts`` in two passes (issue 10): the
    per-axis set-up of every point first (:func:`_axis_pass`, vectorised), then the eight corner
    gathers; the products and sums in :func:`_interp`'s order, so the values are bit for bit its
    own (tested). ``I`` (6, P) int64 and ``W`` (6, P): scratch."""
    n0, n1, n2 = shape[0], shape[1], shape[2]
    P = pts.shape[0]
    _axis_pass(pts, 0, lo[0], dx[0], n0, periodic[0], n1 * n2, I[0], I[1], W[0], W[3])
    _axis_pass(pts, 1, lo[1], dx[1], n1, periodic[1], n2, I[2], I[3], W[1], W[4])
    _axis_pass(pts, 2, lo[2], dx[2], n2, periodic[2], 1, I[4], I[5], W[2], W[5])
    a0, b0, a1, b1, a2, b2 = I[0], I[1], I[2], I[3], I[4], I[5]
    w0, w1, w2, e0, e1, e2 = W[0], W[1], W[2], W[3], W[4], W[5]
    for p in range(P):
        u0, v0 = 1.0 - w0[p], w0[p]
        u1, v1 = 1.0 - w1[p], w1[p]
        u2, v2 = 1.0 - w2[p], w2[p]
        A0, B0, A1, B1, A2, B2 = a0[p], b0[p], a1[p], b1[p], a2[p], b2[p]
        s = 0.0
        s += ((1.0 * u0) * u1) * u2 * V[A0 + A1 + A2]
        s += ((1.0 * v0) * u1) * u2 * V[B0 + A1 + A2]
        s += ((1.0 * u0) * v1) * u2 * V[A0 + B1 + A2]
        s += ((1.0 * v0) * v1) * u2 * V[B0 + B1 + A2]
        s += ((1.0 * u0) * u1) * v2 * V[A0 + A1 + B2]
        s += ((1.0 * v0) * u1) * v2 * V[B0 + A1 + B2]
        s += ((1.0 * u0) * v1) * v2 * V[A0 + B1 + B2]
        s += ((1.0 * v0) * v1) * v2 * V[B0 + B1 + B2]
        out[p] = s
        excess[p] = (0.0 + e0[p]) + e1[p] + e2[p]


def interp_table(V, lo, dx, periodic, pts):
    """Multilinear interpolation of ``V`` at ``pts`` (P, d): ``(values, squared_excess)``.

    Periodic axes wrap; other axes clamp to the grid box and the squared Euclidean distance from the
    box (in axis units) is returned for each point. Never NaN for finite inputs.
    """
    pts = np.ascontiguousarray(pts, dtype=np.float64)
    out = np.empty(pts.shape[0])
    excess = np.empty(pts.shape[0])
    _interp(V.ravel(), np.asarray(V.shape, np.int64), lo, dx, periodic, pts, out, excess)
    return out, excess


def cell_weights(axes, q):
    """Multilinear weights of query ``q`` on the tensor grid ``axes``: ``(indices, weights, clamped)``.

    Returns the ``2^k`` corner index tuples and weights, and whether ``q`` had to be clamped.
    """
    idx0, ws, clamped = [], [], False
    for ax, x in zip(axes, q):
        n = len(ax)
        if n == 1:
            idx0.append(0)
            ws.append(0.0)
            clamped |= bool(x != ax[0])
            continue
        if x < ax[0] or x > ax[-1]:
            clamped = True
        xc = min(max(x, ax[0]), ax[-1])
        k = int(np.searchsorted(ax, xc, side="right") - 1)
        k = min(max(k, 0), n - 2)
        idx0.append(k)
        ws.append((xc - ax[k]) / (ax[k + 1] - ax[k]))
    corners, weights = [], []
    k = len(axes)
    for c in range(1 << k):
        ix, wt = [], 1.0
        for a in range(k):
            bit = (c >> a) & 1
            if len(axes[a]) == 1:
                if bit:
                    wt = 0.0
                ix.append(0)
                continue
            ix.append(idx0[a] + bit)
            wt *= ws[a] if bit else 1.0 - ws[a]
        if wt > 0.0:
            corners.append(tuple(ix))
            weights.append(wt)
    return corners, np.asarray(weights), clamped


def blend_cells(arr, corners, weights):
    """``sum_c w_c arr[c]`` over corner index tuples (leading axes of ``arr`` are the cells)."""
    out = weights[0] * arr[corners[0]]
    for c, w in zip(corners[1:], weights[1:]):
        out = out + w * arr[c]
    return out


_TWO_PI = 2.0 * np.pi


@numba.njit(cache=True, inline="always")
def _wrap_pi(a):
    """``(a + pi) % (2 pi) - pi`` (Python's floor modulo) without the ``fmod`` call: the same
    value bit for bit wherever ``|a + pi| < 4 pi`` (there ``fmod`` subtracts at most one ``2 pi``,
    exactly as the one subtraction here, Sterbenz), and within rounding beyond; branch-free, so
    the candidate loop it sits in can vectorise."""
    v = a + np.pi
    r = v - _TWO_PI * np.floor(v / _TWO_PI)
    r = r + _TWO_PI if r < 0.0 else r
    r = r - _TWO_PI if r >= _TWO_PI else r
    return r - np.pi


# sin / cos on |r| <= pi / 4 (minimax coefficients of the classical fdlibm kernels, |error| < 1 ulp
# there) with Cody-Waite reduction by pi / 2 in two parts (pi / 2 = _PIO2_1 + _PIO2_1T, the first
# with 33 significant bits, so q _PIO2_1 is exact for |q| < 2^20)
_PIO2_1 = 1.57079632673412561417e+00
_PIO2_1T = 6.07710050650619224932e-11
_INV_PIO2 = 6.36619772367581382433e-01
_S1, _S2, _S3 = -1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04
_S4, _S5, _S6 = 2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10
_C1, _C2, _C3 = 4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05
_C4, _C5, _C6 = -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11


@numba.njit(cache=True)
def sincos_many(x, s_out, c_out):
    """``s_out[k], c_out[k] = sin(x[k]), cos(x[k])`` for ``|x| < 1e5`` in straight-line arithmetic
    (no libm call: the loop vectorises, about 1 ns a value against 7 ns for each libm call here);
    within 2 ulp of ``math.sin`` / ``math.cos`` (tested). Issue 10: the linear-regime core's
    coupling needs both at every candidate's heading error."""
    for k in range(x.shape[0]):
        a = x[k]
        q = np.floor(a * _INV_PIO2 + 0.5)
        r = (a - q * _PIO2_1) - q * _PIO2_1T
        z = r * r
        sn = r + r * z * (_S1 + z * (_S2 + z * (_S3 + z * (_S4 + z * (_S5 + z * _S6)))))
        hz = 0.5 * z
        w = 1.0 - hz
        cs = w + (((1.0 - w) - hz) + z * z * (_C1 + z * (_C2 + z * (_C3 + z * (_C4 + z * (_C5 + z * _C6))))))
        n = np.int64(q) & 3
        sw = sn if (n & 1) == 0 else cs
        cw = cs if (n & 1) == 0 else sn
        s_out[k] = -sw if (n & 2) != 0 else sw
        c_out[k] = -cw if ((n + 1) & 2) != 0 else cw


@numba.njit(cache=True, inline="always")
def _core_add(za, zc, zp, bu, bv, br, sne, cse, P, a, m0, m1, m2, m3, m4, m5, U, V, W, c0, c1, coupling, vsum):
    """``vsum[k] += a x' P x`` of :func:`fused_costs`'s linear-regime core for one mode, over the
    structure-of-arrays rows (slot-frame position and heading errors ``za, zc, zp``, body
    velocities ``bu, bv, br``); ``coupling`` 1 / 2: the position-velocity block takes the
    slot-frame velocity error (``cse, sne``: the heading error's cos / sin, filled by the caller:
    1 :func:`sincos_many`, 2 libm), 0: body-frame deviations.
    Each mode's constants are hoisted out of the loop (the same arithmetic, in the same order)."""
    p00, p01, p02, p03, p04, p05 = P[0, 0], P[0, 1], P[0, 2], P[0, 3], P[0, 4], P[0, 5]
    p11, p12, p13, p14, p15 = P[1, 1], P[1, 2], P[1, 3], P[1, 4], P[1, 5]
    p22, p23, p24, p25 = P[2, 2], P[2, 3], P[2, 4], P[2, 5]
    p33, p34, p35, p44, p45, p55 = P[3, 3], P[3, 4], P[3, 5], P[4, 4], P[4, 5], P[5, 5]
    K = za.shape[0]
    if coupling != 0:  # slot-frame velocity error in the position-velocity coupling
        for k in range(K):
            ce, se = cse[k], sne[k]
            x0 = za[k] - m0
            x1 = zc[k] - m1
            x2 = zp[k] - c0 - m2
            x3 = bu[k] - U - c1 - m3
            x4 = bv[k] - V - m4
            x5 = br[k] - W - m5
            uu, vv = bu[k], bv[k]
            y3 = uu * ce - vv * se - U - c1 - m3
            y4 = uu * se + vv * ce - U * x2 - m4
            q = (p00 * x0 * x0 + p11 * x1 * x1 + p22 * x2 * x2
                 + 2.0 * (x0 * (p01 * x1 + p02 * x2) + x1 * p12 * x2)
                 + 2.0 * (x0 * (p03 * y3 + p04 * y4 + p05 * x5)
                          + x1 * (p13 * y3 + p14 * y4 + p15 * x5)
                          + x2 * (p23 * y3 + p24 * y4 + p25 * x5))
                 + p33 * x3 * x3 + p44 * x4 * x4 + p55 * x5 * x5
                 + 2.0 * (x3 * (p34 * x4 + p35 * x5) + x4 * p45 * x5))
            vsum[k] += a * q
        return
    for k in range(K):
        x0 = za[k] - m0
        x1 = zc[k] - m1
        x2 = zp[k] - c0 - m2
        x3 = bu[k] - U - c1 - m3
        x4 = bv[k] - V - m4
        x5 = br[k] - W - m5
        q = (p00 * x0 * x0 + p11 * x1 * x1 + p22 * x2 * x2 + p33 * x3 * x3
             + p44 * x4 * x4 + p55 * x5 * x5
             + 2.0 * (x0 * (p01 * x1 + p02 * x2 + p03 * x3 + p04 * x4 + p05 * x5)
                      + x1 * (p12 * x2 + p13 * x3 + p14 * x4 + p15 * x5)
                      + x2 * (p23 * x3 + p24 * x4 + p25 * x5)
                      + x3 * (p34 * x4 + p35 * x5) + x4 * p45 * x5))
        vsum[k] += a * q


@numba.njit(cache=True, inline="always")
def _blend(ends_flat, cells, cw, Ef, n):
    """``Ef[i] = sum_c cw[c] ends_flat[cells[c]].flat[i]``, the sum from 0.0 in the cells' order.
    Eight cells (a velocity state inside the grid): one pass over the eight streams (issue 10: the
    sums stay in registers); fewer: cell-major passes. The same sums in the same order, so the same
    values either way."""
    m = cells.shape[0]
    if m == 8:
        s0, s1, s2, s3 = (ends_flat[cells[0]].reshape(-1), ends_flat[cells[1]].reshape(-1),
                          ends_flat[cells[2]].reshape(-1), ends_flat[cells[3]].reshape(-1))
        s4, s5, s6, s7 = (ends_flat[cells[4]].reshape(-1), ends_flat[cells[5]].reshape(-1),
                          ends_flat[cells[6]].reshape(-1), ends_flat[cells[7]].reshape(-1))
        w0, w1, w2, w3, w4, w5, w6, w7 = cw[0], cw[1], cw[2], cw[3], cw[4], cw[5], cw[6], cw[7]
        for i in range(n):
            Ef[i] = ((((((((0.0 + w0 * s0[i]) + w1 * s1[i]) + w2 * s2[i]) + w3 * s3[i]) + w4 * s4[i])
                       + w5 * s5[i]) + w6 * s6[i]) + w7 * s7[i])
        return
    for i in range(n):
        Ef[i] = 0.0
    for c in range(m):  # cell-major: one contiguous stream per cell
        src = ends_flat[cells[c]].reshape(-1)
        wgt = cw[c]
        for i in range(n):
            Ef[i] += wgt * src[i]


@numba.njit(cache=True)
def _endpoint_rows(Es, state, s1, c, s, c1, s1_, drift, Q, q1s, wp_out, soa):
    """The first candidate loop of :func:`fused_costs` on structure-of-arrays rows: the blended
    body-frame endpoints ``Es`` (6, K) rotated and translated by the pose (``c, s``: its heading's
    cos / sin) into the world (``soa[6:8]``, headings ``wp_out``), their slot-frame errors at
    ``s1`` (``soa[0:3]``, ``c1, s1_``) and tracking term ``q1s``, the velocities copied to
    ``soa[3:6]``. A function of its own, not inlined: its arrays arrive as arguments, which LLVM
    may take as not aliasing, so the loop vectorises (the same arithmetic in the same order as
    the row-major loop it replaced; issue 10)."""
    e0, e1, e2, e3, e4, e5 = Es[0], Es[1], Es[2], Es[3], Es[4], Es[5]
    for k in range(Es.shape[1]):
        wx = state[0] + c * e0[k] - s * e1[k] + drift[0]
        wy = state[1] + s * e0[k] + c * e1[k] + drift[1]
        wp = state[2] + e2[k]
        ddx, ddy = wx - s1[0], wy - s1[1]
        ea = c1 * ddx + s1_ * ddy
        ec = -s1_ * ddx + c1 * ddy
        ep = _wrap_pi(wp - s1[2])
        q1s[k] = Q[0] * ea * ea + Q[1] * ec * ec + Q[2] * ep * ep
        wp_out[k] = wp
        soa[0, k] = ea
        soa[1, k] = ec
        soa[2, k] = ep
        soa[6, k] = wx
        soa[7, k] = wy
    # the velocities apart: in the loop above their three more streams kept it from vectorising
    # (LLVM's run-time overlap checks grow with the streams; measured 3.5 against 0.5 us)
    K = Es.shape[1]
    soa[3, :K] = e3
    soa[4, :K] = e4
    soa[5, :K] = e5


@numba.njit(cache=True)
def fused_costs(ends_flat, cells, cw, state, s0, s1, tau_ref, controls, Q, R, T, beta,
                Vstack, shape, lo, dx, periodic, outside_weight, uopt_u, uopt_r, Pu, Pr,
                nbr_pos, nbr_d, L, Tf, J, excess, world, zcols, mshift, mscale, ws, obstacles, VU3, drift, cshift,
                lookahead, Pq, coupling, effort, eff_key):
    """One pass of the reach-set step's cost (2.7) over all candidates (numba).

    The same arithmetic as :meth:`reachmpc.reachset.controller.ReachSetController.candidate_costs`
    without local obstacle values (tests check the two agree to 1e-9): blend the velocity cells'
    body-frame endpoints (``ends_flat[cell, :, k]``, structure of arrays, with weights ``cw``), rotate and translate
    them by the pose, express them in the slot frame at ``t + Delta``, and add the discounted
    value (with the velocity-consistency term when ``Pu + Pr > 0``), the effort about ``tau_ref``,
    the trapezoidal tracking term and the formation terms. Writes ``J``, ``excess`` (squared
    distance outside the table box) and the world endpoints ``world`` (K, 6). ``zcols``: the
    columns of the 6-state slot-frame error that are the table's axes (first three always
    ``0, 1, 2``; ``3, 4, 5`` full6, ``5`` yaw4). ``Vstack`` / ``uopt_u`` / ``uopt_r`` ``(M, N)``:
    one flattened table per cooperative mode (docs/design.md sec. 7.1), mode ``m`` read at
    ``mscale[m] (z - mshift[m])`` (``mshift`` ``(M, 6)``: the mode centre's position, heading and
    velocity errors, the last three on the velocity axes of a full6 / yaw4 table; scale on the first
    three axes) and
    weighted ``1 / mscale[m]``; one mode with scale 1 and no shift is the plain table; the
    tracking term at ``z``; ``Tf`` weighs the endpoint formation term (``T``, or ``T / 2`` when
    the value carries the formation term: the trapezoid, like the tracking term).

    ``ws``: the workspace of :func:`workspace` (bound once per mission: no allocation per step).
    ``VU3`` ``(M, N, 3)``: ``Vstack``, ``uopt_u`` and ``uopt_r`` interleaved (three-axis tables;
    read with one set of weights, the same values as three reads); ``(M, N, 1)``, ``V`` alone, when
    ``Pu = Pr = 0`` (the core's read: a third of the memory); ``(0, 0, 3)`` to read them apart.
    ``ends_flat``, ``Vstack``, ``uopt_*`` and ``VU3`` may be stored in float32 (the controller's
    ``table_dtype``, issue 10: half the memory); every sum and product is float64.
    With ``VU3`` ``(1, N, 1)`` and ``M > 1`` modes (``residual="vehicle"``, docs/design.md 7.2) the
    one residual is read once at the vehicle's own error ``z`` (scale 1, no mode centre) and the
    modes contribute their cores only.
    ``drift`` (2,): the water current's displacement over the step, ``(c - c_table) Delta``, added
    to every endpoint (exact: the current enters (2.1) only through the kinematics). ``cshift``
    (2,): the current's stationary crab angle and surge change, ``(psi_c, du_c)``: the value is read
    at ``e_psi - psi_c`` and the velocity term's surge reference moved by ``du_c`` (design sec. 9).
    ``Pq`` ``(M, 6, 6)``: the six-state cores of the linear-regime read (docs/design.md 7.2), added
    per mode as ``mscale[m] x' P x`` at ``x = (z - shift, u - U, v, r - omega)``, with the
    position-velocity block taking the slot-frame velocity error ``R(e_psi) (u, v) - (U, 0)`` in
    those coordinates when ``coupling`` is 1 (body-frame deviations when 0; 2: as 1 with libm's
    ``cos`` / ``sin`` instead of :func:`sincos_many`, for the few plans of the refinement, whose
    central differences would amplify the last-bit differences); ``(0, 6, 6)``: none.
    ``obstacles``: the packed grown obstacles of :func:`reachmpc.reachset.step_kernels.pack_obstacles`;
    a candidate whose endpoint or path midpoint lies inside one gets ``J = inf``. Returns the
    number of candidates so rejected.
    """
    K = ends_flat.shape[2]
    S = controls.shape[1]
    d = shape.shape[0]
    c, s = np.cos(state[2]), np.sin(state[2])
    c1, s1_ = np.cos(s1[2]), np.sin(s1[2])
    c0, s0_ = np.cos(s0[2]), np.sin(s0[2])
    dx0, dy0 = state[0] - s0[0], state[1] - s0[1]
    ea0 = c0 * dx0 + s0_ * dy0
    ec0 = -s0_ * dx0 + c0 * dy0
    ep0 = _wrap_pi(state[2] - s0[2])
    q0 = Q[0] * ea0 * ea0 + Q[1] * ec0 * ec0 + Q[2] * ep0 * ep0
    z, q1s, E, vsum, wu, wr, zm, val, ex, tmp = ws[0], ws[1], ws[2], ws[3], ws[4], ws[5], ws[6], ws[7], ws[8], ws[9]
    ang, sne, cse = ws[11][:K], ws[12][:K], ws[13][:K]
    soa = ws[16]
    zm = zm[:K]  # the workspace may hold more rows than this call's K candidates: never read those
    Ef = E[:K].reshape(-1)  # the workspace may hold more rows than this call's K candidates
    _blend(ends_flat, cells, cw, Ef, K * 6)
    # the endpoints as structure of arrays (the table is (cells, 6, K)): contiguous rows in and
    # out, so the first loop vectorises (issue 10; 754 candidates: 1.5 us, and 1.6 us for the
    # row-major outputs below, against 4.0 us for the one row-major loop before)
    Es = Ef.reshape(6, K)
    e3, e4, e5 = Es[3], Es[4], Es[5]
    _endpoint_rows(Es, state, s1, c, s, c1, s1_, drift, Q, q1s, ang, soa)
    # the row-major outputs in a loop of their own: the world points (the rejection, the
    # controller) and the slot-frame errors (the table reads, the local values)
    for k in range(K):
        world[k, 0] = soa[6, k]
        world[k, 1] = soa[7, k]
        world[k, 2] = ang[k]
        world[k, 3] = e3[k]
        world[k, 4] = e4[k]
        world[k, 5] = e5[k]
        z[k, 0] = soa[0, k]
        z[k, 1] = soa[1, k]
        z[k, 2] = soa[2, k]
        for a in range(3, d):
            z[k, a] = Es[zcols[a], k]
    M = Vstack.shape[0]
    vel = Pu + Pr > 0.0
    vsum[:] = 0.0
    wu[:] = 0.0
    wr[:] = 0.0
    excess[:] = 0.0
    # one residual for M > 1 modes (residual="vehicle", docs/design.md 7.2): read once at the
    # vehicle's own slot-frame error (scale 1, no mode centre; the current's crab applies)
    own = d == 3 and VU3.shape[0] == 1 and M > 1
    if own:
        if vel or VU3.shape[2] != 1:
            raise ValueError("fused_costs: one residual at the own error needs V alone (M, N, 1) and no velocity term")
        for k in range(K):
            zm[k, 0] = z[k, 0]
            zm[k, 1] = z[k, 1]
            zm[k, 2] = z[k, 2] - cshift[0]
        _interp3_v(VU3[0].reshape(-1), shape, lo, dx, periodic, zm, val, ex, ws[14], ws[15])
        for k in range(K):
            vsum[k] += val[k] + outside_weight * ex[k]
            excess[k] += ex[k]
    for m in range(M if not own else 0):
        a = mscale[m]
        for k in range(K):
            zm[k, 0] = a * (z[k, 0] - mshift[m, 0])
            zm[k, 1] = a * (z[k, 1] - mshift[m, 1])
            zm[k, 2] = a * (z[k, 2] - (cshift[0] + mshift[m, 2]))
            for b in range(3, d):
                zm[k, b] = z[k, b] - mshift[m, zcols[b]]
        if VU3.shape[0] == M and d == 3:  # V, u*_u, u*_r interleaved: one weight set, one gather
            if vel and VU3.shape[2] < 3:
                raise ValueError("fused_costs: VU3 holds V alone (M, N, 1) but the velocity term is on")
            if VU3.shape[2] == 1:  # V alone: the two-pass read
                _interp3_v(VU3[m].reshape(-1), shape, lo, dx, periodic, zm, val, ex, ws[14], ws[15])
            else:
                _interp3_multi(VU3[m], shape, lo, dx, periodic, zm, val, tmp, ex, wu, wr, vel)
            for k in range(K):
                vsum[k] += (val[k] + outside_weight * ex[k]) / a
                excess[k] += ex[k]
            continue
        _interp(Vstack[m], shape, lo, dx, periodic, zm, val, ex)
        for k in range(K):
            vsum[k] += (val[k] + outside_weight * ex[k]) / a
            excess[k] += ex[k]
        if vel:
            _interp(uopt_u[m], shape, lo, dx, periodic, zm, tmp, ex)
            for k in range(K):
                wu[k] += tmp[k]
            _interp(uopt_r[m], shape, lo, dx, periodic, zm, tmp, ex)
            for k in range(K):
                wr[k] += tmp[k]
    if Pq.shape[0] == M:  # the linear-regime core (lqr_core, design 7.2): + a x' P6 x per mode
        if coupling == 1:  # cos / sin of every heading error at once (vectorised, sincos_many)
            sincos_many(soa[2, :K], sne, cse)
        # structure-of-arrays rows of the first loop (issue 10: contiguous loads, so the loop
        # vectorises); the same values as z[k, 0..2] and world[k, 3..5]
        za, zc, zp, bu, bv, br = soa[0, :K], soa[1, :K], soa[2, :K], soa[3, :K], soa[4, :K], soa[5, :K]
        if coupling == 2:  # the reference trig: libm's cos / sin of the same heading errors
            for k in range(K):
                cse[k], sne[k] = np.cos(zp[k]), np.sin(zp[k])
        for m in range(M):
            _core_add(za, zc, zp, bu, bv, br, sne, cse, Pq[m], mscale[m], mshift[m, 0], mshift[m, 1],
                      mshift[m, 2], mshift[m, 3], mshift[m, 4], mshift[m, 5], s1[3], s1[4], s1[5], cshift[0],
                      cshift[1], coupling, vsum)
    # the effort term depends on the step only through tau_ref: kept per controller (eff_key
    # [valid, tau_ref]; valid < 0: not kept, e.g. the refinement's plans) and reused while tau_ref
    # is unchanged (a straight slot), the same values
    eff_keep = eff_key[0] >= 0.0
    eff_hit = eff_key[0] == 1.0 and eff_key[1] == tau_ref[0] and eff_key[2] == tau_ref[1]
    if not eff_hit:
        for k in range(K):
            eff = 0.0
            for sg in range(S):
                a0 = controls[k, sg, 0] - tau_ref[0]
                a1 = controls[k, sg, 1] - tau_ref[1]
                eff += R[0] * a0 * a0 + R[1] * a1 * a1
            effort[k] = eff * (T / S)
    # the remaining terms in separate contiguous loops (issue 10: they vectorise), each sum in the
    # order of the one-loop form: v = vsum + (P_u du^2 + P_r dr^2), form = sum over j in order,
    # J = beta v + effort + T / 2 (q0 + q1) + Tf form
    if vel:
        for k in range(K):
            du = world[k, 3] - s1[3] - cshift[1] - wu[k]
            dr = world[k, 5] - s1[5] - wr[k]
            vsum[k] += Pu * du * du + Pr * dr * dr
    wxs, wys, form = soa[6, :K], soa[7, :K], tmp[:K]
    form[:] = 0.0
    L0, L1 = L[0], L[1]
    for j in range(nbr_pos.shape[0]):
        p0, p1, d0, d1 = nbr_pos[j, 0], nbr_pos[j, 1], nbr_d[j, 0], nbr_d[j, 1]
        for k in range(K):
            fx = wxs[k] - p0 - d0
            fy = wys[k] - p1 - d1
            form[k] += L0 * fx * fx + L1 * fy * fy
    hT = 0.5 * T
    for k in range(K):
        J[k] = beta * vsum[k] + effort[k] + hT * (q0 + q1s[k]) + Tf * form[k]
    if eff_keep and not eff_hit:
        eff_key[0], eff_key[1], eff_key[2] = 1.0, tau_ref[0], tau_ref[1]
    # ang holds the world headings (the first loop); the core's sin / cos scratch is free again
    return _reject(obstacles, state, world, J, lookahead, ang, sne, cse)


def workspace(K: int, d: int) -> tuple:
    """Scratch arrays of :func:`fused_costs` (and :func:`local_increment`) for ``K`` candidates on
    a ``d``-axis table: ``z, q1s, E, vsum, wu, wr, zm, val, ex, tmp, sel, ang, sin, cos`` and the
    two-pass read's corner offsets (6, K) and weights (6, K), and the first loop's
    structure-of-arrays rows (8, K) (slot-frame errors and body velocities, read by the core):
    views (:func:`workspace_views`) of the two flat buffers of :func:`workspace_buffers`."""
    return workspace_views(*workspace_buffers(K, d), K, d)


def workspace_buffers(K: int, d: int) -> tuple:
    """The float64 and int64 buffers behind :func:`workspace` (``K (2 d + 30)`` and ``7 K``
    entries): :func:`fused_step` takes these two and makes the views itself (issue 10: two
    arrays to unbox per call instead of seventeen)."""
    return np.empty(K * (2 * d + 30)), np.empty(7 * K, np.int64)


@numba.njit(cache=True)
def workspace_views(F, I, K, d):
    """The tuple of :func:`workspace` as views of ``F`` / ``I`` (:func:`workspace_buffers`)."""
    o = 0
    z = F[o:o + K * d].reshape((K, d))
    o += K * d
    q1s = F[o:o + K]
    o += K
    E = F[o:o + 6 * K].reshape((K, 6))
    o += 6 * K
    vsum = F[o:o + K]
    wu = F[o + K:o + 2 * K]
    wr = F[o + 2 * K:o + 3 * K]
    o += 3 * K
    zm = F[o:o + K * d].reshape((K, d))
    o += K * d
    val = F[o:o + K]
    ex = F[o + K:o + 2 * K]
    tmp = F[o + 2 * K:o + 3 * K]
    ang = F[o + 3 * K:o + 4 * K]
    sn = F[o + 4 * K:o + 5 * K]
    cs = F[o + 5 * K:o + 6 * K]
    o += 6 * K
    W = F[o:o + 6 * K].reshape((6, K))
    o += 6 * K
    soa = F[o:o + 8 * K].reshape((8, K))
    return (z, q1s, E, vsum, wu, wr, zm, val, ex, tmp, I[:K], ang, sn, cs, I[K:7 * K].reshape((6, K)), W, soa)


@numba.njit(cache=True)
def local_increment(z, Vbase, Va, Vb, wt, shape_t, lo_t, dx_t, per_t, shape, lo, dx, periodic, ilo, ihi,
                    beta, J, ws):
    """``J += beta * max(V_local(z) - V(z), 0)`` at the endpoints ``z`` (K, d) that lie in the local
    update's region ``[ilo, ihi]``: the arithmetic of
    :meth:`reachmpc.reachset.local_update.LocalValue.evaluate` minus the table value in
    :meth:`reachmpc.reachset.controller.ReachSetController.candidate_costs`. ``V_local`` is
    multilinear on the region's grid (``shape, lo, dx, periodic``), linear in time between the chunk
    values ``Va`` and ``Vb`` (weight ``wt``; ``Vb`` unread when ``wt = 0``); ``V`` is the table
    ``Vbase`` on its own grid (``shape_t, lo_t, dx_t, per_t``). ``ws``: :func:`workspace`. Returns
    the number of endpoints in the region."""
    zin, va, vb, v0, ex, sel = ws[6], ws[7], ws[8], ws[9], ws[3], ws[10]
    K, d = z.shape
    m = 0
    for k in range(K):
        ok = True
        for a in range(d):
            if z[k, a] < ilo[a] or z[k, a] > ihi[a]:
                ok = False
                break
        if ok:
            sel[m] = k
            for a in range(d):
                zin[m, a] = z[k, a]
            m += 1
    if m == 0:
        return 0
    pts = zin[:m]
    _interp(Va, shape, lo, dx, periodic, pts, va[:m], ex[:m])
    if wt > 0:
        _interp(Vb, shape, lo, dx, periodic, pts, vb[:m], ex[:m])
        for i in range(m):
            va[i] = (1.0 - wt) * va[i] + wt * vb[i]
    _interp(Vbase, shape_t, lo_t, dx_t, per_t, pts, v0[:m], ex[:m])
    for i in range(m):
        inc = va[i] - v0[i]
        if inc > 0.0:
            J[sel[i]] += beta * inc
    return m


@numba.njit(cache=True)
def cell3(ax0, ax1, ax2, q0, q1, q2, idx, w):
    """Corners (flat indices on the ``(n0, n1, n2)`` velocity grid) and multilinear weights of
    ``(q0, q1, q2)``, zero-weight corners dropped, as :func:`reachmpc.reachset.kernels.cell_weights`.
    Writes ``idx`` / ``w`` (8,); returns ``(count, clamped)``."""
    n1, n2 = ax1.shape[0], ax2.shape[0]
    k = np.empty(3, np.int64)
    ws = np.empty(3)
    clamped = False
    for a in range(3):
        ax = ax0 if a == 0 else (ax1 if a == 1 else ax2)
        x = q0 if a == 0 else (q1 if a == 1 else q2)
        n = ax.shape[0]
        if n == 1:
            k[a] = 0
            ws[a] = 0.0
            clamped |= x != ax[0]
            continue
        if x < ax[0] or x > ax[n - 1]:
            clamped = True
        xc = min(max(x, ax[0]), ax[n - 1])
        j = np.searchsorted(ax, xc, side="right") - 1
        j = min(max(j, 0), n - 2)
        k[a] = j
        ws[a] = (xc - ax[j]) / (ax[j + 1] - ax[j])
    cnt = 0
    lens = (ax0.shape[0], n1, n2)
    for c in range(8):
        wt = 1.0
        i0 = i1 = i2 = 0
        for a in range(3):
            bit = (c >> a) & 1
            if lens[a] == 1:
                if bit:
                    wt = 0.0
                ix = 0
            else:
                ix = k[a] + bit
                wt *= ws[a] if bit else 1.0 - ws[a]
            if a == 0:
                i0 = ix
            elif a == 1:
                i1 = ix
            else:
                i2 = ix
        if wt > 0.0:
            idx[cnt] = (i0 * n1 + i1) * n2 + i2
            w[cnt] = wt
            cnt += 1
    return cnt, clamped


@numba.njit(cache=True)
def flow_steps(ends_flat, ax0, ax1, ax2, x, k_first, k_then, n, drift, out):
    """``n`` steps ``Delta`` of the reach-table flow map from the full state ``x`` (6,): candidate
    ``k_first`` first, then ``k_then``. ``ends_flat[cell, :, k]``: body-frame endpoints; ``drift``
    (2,): the current's displacement per step. Writes the final state to ``out`` (6,) (``x``
    itself when ``n = 0``)."""
    idx = np.empty(8, np.int64)
    w = np.empty(8)
    for m in range(6):
        out[m] = x[m]
    for step in range(n):
        kk = k_first if step == 0 else k_then
        cnt, _ = cell3(ax0, ax1, ax2, out[3], out[4], out[5], idx, w)
        b0 = b1 = b2 = b3 = b4 = b5 = 0.0
        for c in range(cnt):
            e = ends_flat[idx[c]]
            wc = w[c]
            b0 += wc * e[0, kk]
            b1 += wc * e[1, kk]
            b2 += wc * e[2, kk]
            b3 += wc * e[3, kk]
            b4 += wc * e[4, kk]
            b5 += wc * e[5, kk]
        cs, sn = np.cos(out[2]), np.sin(out[2])
        px, py, pp = out[0], out[1], out[2]
        out[0] = px + cs * b0 - sn * b1 + drift[0]
        out[1] = py + sn * b0 + cs * b1 + drift[1]
        out[2] = pp + b2
        out[3] = b3
        out[4] = b4
        out[5] = b5
    return out


@numba.njit(cache=True)
def neighbour_data(ends_flat, ax0, ax1, ax2, nb_int, nb_flt, nb_par, drift, slots, pos, err, buf):
    """Every neighbour's predicted position at ``t_target`` in one call (issue 10: the arithmetic of
    :meth:`reachmpc.reachset.controller.ReachSetController._neighbour_position`, tested equal).
    Neighbour ``a``: ``nb_int[:, a] = (kind, k0, id)``, ``nb_flt[a] = (state (6), stamp)``;
    ``nb_par = (t_target, T, grace, lam, relax, full, k_then)``. By kind: 0, no data: its slot
    ``slots[id, :2]`` (``slots``: every vehicle's slot at ``t_target``; errors 0); 1, the flow map
    (:func:`flow_steps`) from the message's state over ``round((t_target - stamp) / T)`` steps,
    candidate ``k0`` first, then ``k_then``; 2, no prediction: the message's state as it is (never
    relaxed); 3, the state already predicted to ``t_target`` (another plan period). Kinds 1 and 3
    are relaxed toward the slot by ``exp(-lam (age - grace))`` when ``relax`` and the data are older
    than ``grace`` (:meth:`_relax_factor`). Writes ``pos`` (A, 2) and, when ``full``, the predicted
    heading and velocity errors about the slot ``err`` (A, 4); ``buf`` (6,): scratch."""
    t_target, T, grace, lam = nb_par[0], nb_par[1], nb_par[2], nb_par[3]
    relax, full, k_then = nb_par[4] != 0.0, nb_par[5] != 0.0, np.int64(nb_par[6])
    for a in range(nb_int.shape[1]):
        kd, j = nb_int[0, a], nb_int[2, a]
        if kd == 0:
            if full:
                for c in range(4):
                    err[a, c] = 0.0
            pos[a, 0] = slots[j, 0]
            pos[a, 1] = slots[j, 1]
            continue
        age = 0.0
        stamp = nb_flt[a, 6]
        if kd == 1:
            n = int(np.rint((t_target - stamp) / T))
            flow_steps(ends_flat, ax0, ax1, ax2, nb_flt[a, :6], nb_int[1, a], k_then, n, drift, buf)
            age = t_target - stamp
        else:
            for c in range(6):
                buf[c] = nb_flt[a, c]
            if kd == 3:
                age = t_target - stamp
        f = 1.0
        if kd != 2 and relax and not age <= grace + 1e-9:
            f = math.exp(-lam * (age - grace))
        if full:
            err[a, 0] = f * (((buf[2] - slots[j, 2]) + np.pi) % (2.0 * np.pi) - np.pi)
            err[a, 1] = f * (buf[3] - slots[j, 3])
            err[a, 2] = f * (buf[4] - slots[j, 4])
            err[a, 3] = f * (buf[5] - slots[j, 5])
        if f == 1.0:
            pos[a, 0] = buf[0]
            pos[a, 1] = buf[1]
        else:
            pos[a, 0] = slots[j, 0] + (buf[0] - slots[j, 0]) * f
            pos[a, 1] = slots[j, 1] + (buf[1] - slots[j, 1]) * f


# numba's cache does not follow calls into other modules: the kernels fused_costs calls live here,
# so editing one recompiles its callers. Packed obstacles: reachmpc.reachset.step_kernels.pack_obstacles.
@numba.njit(cache=True, inline="always")
def _inside(xy, ptr, owner, p, x, y):
    """Even-odd test of ``(x, y)`` against every ring of packed polygon ``p``."""
    inside = False
    for r in range(owner.shape[0]):
        if owner[r] != p:
            continue
        for i in range(ptr[r], ptr[r + 1] - 1):
            x0, y0, x1, y1 = xy[i, 0], xy[i, 1], xy[i + 1, 0], xy[i + 1, 1]
            if (y0 > y) != (y1 > y):
                if x < x0 + (y - y0) * (x1 - x0) / (y1 - y0):
                    inside = not inside
    return inside


@numba.njit(cache=True)
def _point_segment(px, py, ax, ay, bx, by):
    """Distance from ``(px, py)`` to the segment ``A B``: GEOS's ``Distance::pointToSegment``
    formula (projection factor ``r``; the end points' distances outside ``[0, 1]``)."""
    if ax == bx and ay == by:
        return math.sqrt((px - ax) * (px - ax) + (py - ay) * (py - ay))
    len2 = (bx - ax) * (bx - ax) + (by - ay) * (by - ay)
    r = ((px - ax) * (bx - ax) + (py - ay) * (by - ay)) / len2
    if r <= 0.0:
        return math.sqrt((px - ax) * (px - ax) + (py - ay) * (py - ay))
    if r >= 1.0:
        return math.sqrt((px - bx) * (px - bx) + (py - by) * (py - by))
    s = ((ay - py) * (bx - ax) - (ax - px) * (by - ay)) / len2
    return abs(s) * math.sqrt(len2)


@numba.njit(cache=True)
def neg_polygon_distance(packed, world, out):
    """``out[k] = -shapely.distance(polygon, Point(world[k, :2]))`` for the first polygon of
    ``packed`` (:func:`pack_obstacles`): 0 inside it (even-odd over its rings, boundary included),
    else the least distance to an edge of any ring. The boxed-in rule of the reach-set step
    (the candidate that ends farthest out), without creating a shapely point per candidate
    (issue 10: 812 points and the collections they triggered were the slow steps with an
    obstacle in view)."""
    xy, ptr, owner = packed[0], packed[1], packed[2]
    for k in range(world.shape[0]):
        x, y = world[k, 0], world[k, 1]
        inside = _inside(xy, ptr, owner, 0, x, y)
        d = np.inf
        for r in range(owner.shape[0]):
            if owner[r] != 0:
                continue
            for i in range(ptr[r], ptr[r + 1] - 1):
                q = _point_segment(x, y, xy[i, 0], xy[i, 1], xy[i + 1, 0], xy[i + 1, 1])
                if q < d:
                    d = q
        out[k] = -0.0 if inside or d == 0.0 else -d
    return out


@numba.njit(cache=True)
def reject_inside(obstacles, state, world, J, lookahead=0.0):
    """``J[k] = inf`` for every candidate whose endpoint ``world[k, :2]`` or path midpoint (halfway
    from ``state``) lies inside a packed obstacle (even-odd rule over every ring: what
    ``shapely.contains_xy`` decides, boundary points aside); returns how many. Bounding boxes
    first, then each obstacle's classification raster (:func:`reachmpc.reachset.step_kernels.pack_obstacles`):
    a point in a cell wholly outside or inside is decided there, one in a cell the boundary
    crosses by the even-odd test (the same decisions; issue 10: the test over every edge for each
    point in a box was most of a pass's extra time with an obstacle in view). The raster look-up
    is written out here, not called: numba's calls, even inlined ones, pass the arrays with
    reference counting, which cost more than the look-up itself (measured: 60 against 3 us for
    812 points). The coasting points' headings' sines and cosines are computed for all candidates
    at once (:func:`sincos_many`, vectorised: libm's pair per candidate near a box was most of the
    rejection's time, measured 120 of 215 us in a second reach step with an obstacle in view)."""
    K = world.shape[0]
    return _reject(obstacles, state, world, J, lookahead, np.ascontiguousarray(world[:, 2]), np.empty(K),
                   np.empty(K))


@numba.njit(cache=True)
def _reject(obstacles, state, world, J, lookahead, heading, sn, cs):
    """:func:`reject_inside` with the world points' headings ``heading`` (K,) as a contiguous row
    (:func:`fused_costs` has them from its first loop) and the scratch ``sn``, ``cs`` (K,) (the
    workspace's in the step: no allocation)."""
    xy, ptr, owner, box, grid, cptr, cells, bref, eptr, bedge = obstacles
    n = 0
    P = box.shape[0]
    if P == 0:
        return 0
    trig_all = False  # the headings' sin / cos, for every candidate at once when one first needs them
    for k in range(world.shape[0]):
        ex, ey = world[k, 0], world[k, 1]
        mx, my = 0.5 * (state[0] + ex), 0.5 * (state[1] + ey)
        # where the endpoint coasts in `lookahead` seconds (its world velocity held): within
        # `rad` of the endpoint (margin for rounding), so it is computed only for a candidate
        # whose endpoint comes that near a box (the same decisions, issue 10)
        u, v = world[k, 3], world[k, 4]
        rad = lookahead * math.sqrt(u * u + v * v) * (1.0 + 1e-9) + 1e-9
        trig = False
        lx = ly = 0.0
        hit = False
        for p in range(P):
            b0, b1, b2, b3 = box[p, 0], box[p, 1], box[p, 2], box[p, 3]
            if not ((b0 - rad <= ex <= b2 + rad and b1 - rad <= ey <= b3 + rad)
                    or (b0 <= mx <= b2 and b1 <= my <= b3)):
                continue  # no point of the three in the box (the coasting one is within rad of the end)
            for q in range(3):  # the endpoint, the midpoint, the coasting point, in that order
                if q == 0:
                    x, y = ex, ey
                elif q == 1:
                    x, y = mx, my
                else:
                    if not (lookahead > 0.0 and b0 - rad <= ex <= b2 + rad and b1 - rad <= ey <= b3 + rad):
                        break
                    if not trig_all:
                        sincos_many(heading[:world.shape[0]], sn, cs)
                        trig_all = True
                    if not trig:
                        cp, sp = cs[k], sn[k]
                        lx = ex + lookahead * (cp * u - sp * v)
                        ly = ey + lookahead * (sp * u + cp * v)
                        trig = True
                    x, y = lx, ly
                if not (b0 <= x <= b2 and b1 <= y <= b3):
                    continue
                gnx, gny = grid[p, 4], grid[p, 5]
                fx = (x - grid[p, 0]) * grid[p, 2]
                fy = (y - grid[p, 1]) * grid[p, 3]
                b = -3  # the even-odd test: no raster, or a point on the box's far edges
                if gnx > 0.0 and 0.0 <= fx < gnx and 0.0 <= fy < gny:
                    b = cells[cptr[p] + int(fy) * int(gnx) + int(fx)]
                if b == -3:  # also a cell too crowded with edges for a reference point
                    hit = _inside(xy, ptr, owner, p, x, y)
                elif b < 0:  # -1 outside, -2 inside
                    hit = b == -2
                else:
                    # a boundary cell: its reference point's status, flipped per edge crossed
                    ax, ay = bref[b, 0], bref[b, 1]
                    hit = bref[b, 2] != 0.0
                    ux, uy = x - ax, y - ay
                    for e in range(eptr[b], eptr[b + 1]):
                        c0, c1, d0, d1 = bedge[e, 0], bedge[e, 1], bedge[e, 2], bedge[e, 3]
                        if (ux * (c1 - ay) - uy * (c0 - ax) >= 0.0) != (ux * (d1 - ay) - uy * (d0 - ax) >= 0.0):
                            vx, vy = d0 - c0, d1 - c1
                            if (vx * (ay - c1) - vy * (ax - c0) > 0.0) != (vx * (y - c1) - vy * (x - c0) > 0.0):
                                hit = not hit
                if hit:
                    break
            if hit:
                J[k] = np.inf
                n += 1
                break
    return n


@numba.njit(cache=True, inline="always")
def mode_centres(s1, pos, d, err, negcoef, et, out, state):
    """The formation modes' centres ``out`` (M, 6) of
    :meth:`reachmpc.reachset.controller.ReachSetController._mode_shifts`: each neighbour's
    predicted position plus ``d^ij`` in the slot frame at ``s1`` into ``et`` (A, 2), then ``out[:, :2]
    = negcoef @ et`` and, with ``state``, ``out[:, 2:] = negcoef @ err`` (the same arithmetic, the
    sums in the neighbours' order)."""
    c, s = math.cos(s1[2]), math.sin(s1[2])
    sx, sy = s1[0], s1[1]
    A = pos.shape[0]
    for a in range(A):
        qx = pos[a, 0] + d[a, 0] - sx
        qy = pos[a, 1] + d[a, 1] - sy
        et[a, 0] = c * qx + s * qy
        et[a, 1] = -s * qx + c * qy
    for m in range(out.shape[0]):
        for col in range(2):
            acc = 0.0
            for a in range(A):
                acc += negcoef[m, a] * et[a, col]
            out[m, col] = acc
        if state:
            for col in range(4):
                acc = 0.0
                for a in range(A):
                    acc += negcoef[m, a] * err[a, col]
                out[m, 2 + col] = acc


@numba.njit(cache=True)
def _predict(ends_flat, ax0, ax1, ax2, s1, nbr_pos, nbr_d, mshift, drift, nb_on, nb_int, nb_flt, nb_par, slots,
             nbr_err, nb_buf, sh_mode, negcoef, et):
    """The neighbours' part of a pass (:func:`fused_step`): with ``nb_on`` their predictions into
    ``nbr_pos`` (:func:`neighbour_data`), with ``sh_mode`` 1 / 2 the formation modes' centres
    ``mshift`` from them (:func:`mode_centres`; 2 with the heading and velocity columns)."""
    if nb_on:
        neighbour_data(ends_flat, ax0, ax1, ax2, nb_int, nb_flt, nb_par, drift, slots, nbr_pos, nbr_err, nb_buf)
    if sh_mode > 0:
        mode_centres(s1, nbr_pos, nbr_d, nbr_err, negcoef, et, mshift, sh_mode == 2)


@numba.njit(cache=True)
def _cost_pass(ax0, ax1, ax2, cidx, cwt, ends_flat, state, s0, s1, tau_ref, controls, Q, R, T, beta,
               Vstack, shape, lo, dx, periodic, outside_weight, uopt_u, uopt_r, Pu, Pr,
               nbr_pos, nbr_d, L, Tf, J, excess, world, zcols, mshift, mscale, ws, obstacles, VU3, drift, cshift,
               lookahead, Pq, coupling, effort, eff_key, pvq):
    """The candidates' costs ``J`` from ``state`` (:func:`fused_step` without the neighbours and
    the argmin): the velocity cells (:func:`cell3`), :func:`fused_costs` and the reference preview
    ``pvq``. Returns ``(n_rejected, velocity_clamped)``."""
    cnt, clamped = cell3(ax0, ax1, ax2, state[3], state[4], state[5], cidx, cwt)
    nrej = fused_costs(ends_flat, cidx[:cnt], cwt[:cnt], state, s0, s1, tau_ref, controls, Q, R, T, beta,
                       Vstack, shape, lo, dx, periodic, outside_weight, uopt_u, uopt_r, Pu, Pr,
                       nbr_pos, nbr_d, L, Tf, J, excess, world, zcols, mshift, mscale, ws, obstacles, VU3, drift,
                       cshift, lookahead, Pq, coupling, effort, eff_key)
    if pvq[0] != 0.0:
        soa = ws[16]
        q0, q1, q2, q3, q4, q5, qc = pvq[1], pvq[2], pvq[3], pvq[4], pvq[5], pvq[6], pvq[7]
        for k in range(J.shape[0]):
            J[k] += (q0 * soa[0, k] + q1 * soa[1, k] + q2 * soa[2, k] + q3 * soa[3, k] + q4 * soa[4, k]
                     + q5 * soa[5, k]) - qc
    return nrej, clamped


@numba.njit(cache=True)
def fused_step(state, t, msg, rows, starts, jmin, ax0, ax1, ax2, cidx, cwt, ends_flat, s0, s1, tau_ref, controls, Q, R,
               T, beta, Vstack, shape, lo, dx, periodic, outside_weight, uopt_u, uopt_r, Pu, Pr,
               nbr_pos, nbr_d, L, Tf, J, excess, world, zcols, mshift, mscale, wsF, wsI, obstacles, VU3, drift, cshift,
               lookahead, Pq, coupling, effort, eff_key, nb_on, nb_int, nb_flt, nb_par, slots, nbr_err, nb_buf,
               plan16, pvq, sh_mode, negcoef, et):
    """The online step's compiled part in one call (issue 10: one dispatch instead of four):
    with ``nb_on``, first the neighbours' predictions into ``nbr_pos`` (:func:`neighbour_data` with
    ``nb_int, nb_flt, nb_par, slots, nbr_err, nb_buf``; only where the mode shifts ``mshift`` do
    not depend on them, i.e. without the formation in the value), then
    the velocity cells of ``state`` (:func:`cell3` on the axes ``ax0..2``, into ``cidx`` /
    ``cwt``), :func:`fused_costs` over them (the remaining arguments are its own) and the argmin
    of ``J`` (``np.argmin``'s: the first minimum), and, where ``msg`` is not empty, the message of
    candidate ``k`` at ``t`` into ``msg`` (:func:`reachmpc.control.messages.encode_state`'s values:
    the stamp rounded to ms, ``msg[1]`` the plan period as preset, the state rounded to float32,
    the plan ``plan16[k]``, pre-rounded to float16). ``pvq`` (8,): the reference preview of
    docs/design.md 7.4 where ``pvq[0] != 0``: ``J += pvq[1:7] . x - pvq[7]`` over the candidates'
    core coordinates ``x`` (the structure-of-arrays rows: slot-frame errors, body velocities), i.e.
    ``2 beta q' (x - (0, 0, 0, U, V, W))``, before the argmin. ``sh_mode`` 1 / 2: the formation
    modes' centres ``mshift`` from the predictions just made (:func:`mode_centres`; 2 with the
    heading and velocity columns, ``mode_shift="state"``), 0: ``mshift`` as given. Returns ``(n_rejected,
    velocity_clamped, k, J[k], excess[k] > 0)``.

    With ``rows`` not empty, the second reach step's passes instead (docs/design.md 10.13, 10.19):
    ``jmin[r] = min J`` of the pass from ``starts[rows[r]]``, in the rows' order (the neighbours'
    predictions and mode centres, which depend on the sample alone, made once), the same values as
    one call per row; ``state`` unread, no argmin, no message; returns ``(0, False, -1, inf,
    False)``. One kernel for both, so one compilation."""
    ws = workspace_views(wsF, wsI, wsI.shape[0] // 7, shape.shape[0])  # the workspace (workspace_buffers)
    _predict(ends_flat, ax0, ax1, ax2, s1, nbr_pos, nbr_d, mshift, drift, nb_on, nb_int, nb_flt, nb_par, slots,
             nbr_err, nb_buf, sh_mode, negcoef, et)
    if rows.shape[0] > 0:
        for r in range(rows.shape[0]):
            _cost_pass(ax0, ax1, ax2, cidx, cwt, ends_flat, starts[rows[r]], s0, s1, tau_ref, controls, Q, R, T, beta,
                       Vstack, shape, lo, dx, periodic, outside_weight, uopt_u, uopt_r, Pu, Pr,
                       nbr_pos, nbr_d, L, Tf, J, excess, world, zcols, mshift, mscale, ws, obstacles, VU3,
                       drift, cshift, lookahead, Pq, coupling, effort, eff_key, pvq)
            jmin[r] = np.min(J)
        return 0, False, -1, np.inf, False
    nrej, clamped = _cost_pass(ax0, ax1, ax2, cidx, cwt, ends_flat, state, s0, s1, tau_ref, controls, Q, R, T, beta,
                               Vstack, shape, lo, dx, periodic, outside_weight, uopt_u, uopt_r, Pu, Pr,
                               nbr_pos, nbr_d, L, Tf, J, excess, world, zcols, mshift, mscale, ws, obstacles, VU3,
                               drift, cshift, lookahead, Pq, coupling, effort, eff_key, pvq)
    k = np.argmin(J)
    if msg.shape[0] > 0:  # encode_state's payload of candidate k: stamp, period (preset), float32 state, plan
        msg[0] = np.rint(t * 1000.0) / 1000.0
        for c in range(6):
            msg[2 + c] = np.float64(np.float32(state[c]))
        for c in range(plan16.shape[1]):
            msg[8 + c] = plan16[k, c]
    return nrej, clamped, k, J[k], excess[k] > 0.0
