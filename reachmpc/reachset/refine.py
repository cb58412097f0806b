"""Continuous refinement of the reach-set step's chosen input (issue 9 item 3).

The reach set of (2.7) is a finite set of candidate input sequences (``controls`` (K, S, 2)). To
show whether that finiteness costs anything, :func:`refine` starts from the best candidate and
takes a fixed number of projected coordinate-Newton steps on the S x 2 inputs inside the actuator
box, every cost evaluated exactly as the step's own (2.7) cost (stage terms, formation term,
discounted value with its velocity term, obstacle rejection), the endpoint of each input sequence
integrated from the vehicle's state with the model (2.1) (:func:`rollout_body`, the compiled RK4
twin of :func:`reachmpc.vehicle.model.rk4_step`). A fixed iteration count: the step stays one
step, its cost does not grow with the problem.

The best candidate is re-evaluated by the same rollout, and the refined input is kept only if its
cost is lower, so the refinement is never worse than the best candidate under the model.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from reachmpc.vehicle.model import dynamics_into


# not cached: numba's cache would not see a change of dynamics_into (reachmpc/vehicle/model.py)
@numba.njit(cache=False, nogil=True)
def rollout_body(x0, plans, h, nsub, prm, cx, cy, out):
    """Endpoints of the input sequences ``plans`` (B, S, 2) from the full state ``x0`` (6,): each
    segment held for ``nsub`` RK4 substeps of ``h`` (the model (2.1), current ``(cx, cy)``),
    written to ``out`` (B, 6) in the body frame of ``x0`` (position rotated by ``-psi0`` about
    ``(x0, y0)``, heading relative to ``psi0``, body velocities as they are): the form of the reach
    table's endpoints."""
    k1 = np.empty(6)
    k2 = np.empty(6)
    k3 = np.empty(6)
    k4 = np.empty(6)
    z = np.empty(6)
    x = np.empty(6)
    c0, s0 = np.cos(x0[2]), np.sin(x0[2])
    h2, h6 = 0.5 * h, h / 6.0
    for b in range(plans.shape[0]):
        for j in range(6):
            x[j] = x0[j]
        for sg in range(plans.shape[1]):
            tau = plans[b, sg]
            for _ in range(nsub):
                dynamics_into(x, tau, prm, cx, cy, k1)
                for j in range(6):
                    z[j] = x[j] + h2 * k1[j]
                dynamics_into(z, tau, prm, cx, cy, k2)
                for j in range(6):
                    z[j] = x[j] + h2 * k2[j]
                dynamics_into(z, tau, prm, cx, cy, k3)
                for j in range(6):
                    z[j] = x[j] + h * k3[j]
                dynamics_into(z, tau, prm, cx, cy, k4)
                for j in range(6):
                    x[j] = x[j] + h6 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
        dx, dy = x[0] - x0[0], x[1] - x0[1]
        out[b, 0] = c0 * dx + s0 * dy
        out[b, 1] = -s0 * dx + c0 * dy
        out[b, 2] = x[2] - x0[2]
        out[b, 3] = x[3]
        out[b, 4] = x[4]
        out[b, 5] = x[5]
    return out


def refine(cost, u0, lo, hi, iters: int = 2, rel_step: float = 1e-3):
    """Projected coordinate-Newton refinement of the input sequence ``u0`` (S, 2) in the box
    ``[lo, hi]`` (2,) per segment.

    ``cost(plans (B, S, 2)) -> (J (B,), aux)`` evaluates a batch. Each iteration evaluates the
    central differences along every coordinate (one batch of ``1 + 2 S 2``), takes the Newton step
    per coordinate where the curvature is positive (a gradient step of one box width x 0.1
    otherwise), projects it onto the box and tries it at full, half and quarter length (one batch
    of 3). Returns ``(u, J(u), aux of u, J(u0), evaluations)``; ``J(u) <= J(u0)`` always.
    """
    u = np.clip(np.asarray(u0, float), lo, hi)
    S = u.shape[0]
    width = np.broadcast_to(np.asarray(hi, float) - np.asarray(lo, float), (S, 2))
    hstep = rel_step * width
    n = S * 2
    J0, aux0 = cost(u[None])
    J_best, aux_best, J_start = float(J0[0]), _row(aux0, 0), float(J0[0])
    evals = 1
    for _ in range(iters):
        batch = np.repeat(u[None], 1 + 2 * n, axis=0)
        for i in range(n):
            s, c = divmod(i, 2)
            batch[1 + 2 * i, s, c] = min(u[s, c] + hstep[s, c], hi[c])
            batch[2 + 2 * i, s, c] = max(u[s, c] - hstep[s, c], lo[c])
        Jb, _ = cost(batch)
        evals += len(batch)
        if not np.isfinite(Jb[0]):
            break
        d = np.zeros_like(u)
        for i in range(n):
            s, c = divmod(i, 2)
            jp, jm, j0 = Jb[1 + 2 * i], Jb[2 + 2 * i], Jb[0]
            up, um = batch[1 + 2 * i, s, c], batch[2 + 2 * i, s, c]
            if not (np.isfinite(jp) and np.isfinite(jm)) or up <= um:
                continue
            g = (jp - jm) / (up - um)
            hh = 0.5 * (up - um)
            curv = (jp - 2.0 * j0 + jm) / (hh * hh) if up - u[s, c] == u[s, c] - um else 0.0
            d[s, c] = -g / curv if curv > 0 else -np.sign(g) * 0.1 * width[s, c]
        if not np.any(d):
            break
        trial = np.stack([np.clip(u + a * d, lo, hi) for a in (1.0, 0.5, 0.25)])
        Jt, auxt = cost(trial)
        evals += len(trial)
        k = int(np.argmin(Jt))
        if not Jt[k] < J_best:
            break
        u, J_best, aux_best = trial[k], float(Jt[k]), _row(auxt, k)
    return u, J_best, aux_best, J_start, evals


def _row(aux, k):
    return None if aux is None else aux[k].copy()


# --- the argmin interpolated on the input grid (ReachSetController(interpolate=True), design 10.9)

_GRID_NBRS: dict = {}


def input_grid_neighbours(controls):
    """For constant candidates ``controls`` (K, 1, 2): per candidate the nearest candidate below and
    above in surge at the same yaw moment, and in yaw moment at the same surge (``-1``: none),
    ``(K, 4)`` as ``[u-, u+, r-, r+]``; cached per array (tables are loaded once per process)."""
    hit = _GRID_NBRS.get(id(controls))
    if hit is not None and hit[0] is controls:
        return hit[1]
    out = _GRID_NBRS[id(controls)] = (controls, _grid_neighbours(controls))
    return out[1]


def _grid_neighbours(controls):
    c = np.asarray(controls, float)[:, 0]
    K = len(c)
    out = np.full((K, 4), -1, np.int64)
    for axis, other in ((0, 1), (1, 0)):
        same = np.abs(c[:, None, other] - c[None, :, other]) < 1e-9
        d = c[None, :, axis] - c[:, None, axis]  # [k, j]: j's input minus k's along the axis
        below = np.where(same & (d < -1e-9), d, -np.inf)
        above = np.where(same & (d > 1e-9), d, np.inf)
        jb, ja = np.argmax(below, axis=1), np.argmin(above, axis=1)
        ok_b, ok_a = np.isfinite(below[np.arange(K), jb]), np.isfinite(above[np.arange(K), ja])
        out[ok_b, 2 * axis] = jb[ok_b]
        out[ok_a, 2 * axis + 1] = ja[ok_a]
    return out


def grid_vertex(nb, c, J, world, k):
    """The argmin ``k`` moved, axis by axis, to the vertex of the parabola through its two grid
    neighbours' costs and its own (``nb`` of :func:`input_grid_neighbours`, ``c`` the inputs
    (K, 2)), and its endpoint moved to first order along the same neighbours. ``None`` when a
    neighbour is missing, its cost not finite, or the parabola not convex."""
    tau = c[k].copy()
    end = world[k].copy()
    for axis in (0, 1):
        lo, hi = nb[2 * axis], nb[2 * axis + 1]
        if lo < 0 or hi < 0:
            continue
        j0, jl, jh = J[k], J[lo], J[hi]
        if not (math.isfinite(jl) and math.isfinite(jh)):
            return None
        x0, xl, xh = c[k, axis], c[lo, axis], c[hi, axis]
        # J(x) through (xl, jl), (x0, j0), (xh, jh): vertex of the interpolating parabola
        dl, dh = xl - x0, xh - x0
        a = ((jl - j0) / dl - (jh - j0) / dh) / (dl - dh)
        b = (jl - j0) / dl - a * dl
        if not a > 0.0:
            continue
        x = min(max(-b / (2.0 * a), dl), dh)
        tau[axis] = x0 + x
        j = lo if x < 0 else hi
        end += (world[j] - world[k]) * (x / (dl if x < 0 else dh))
    return tau[None, :], end
