"""One-step forward reach sets of the full NAUV model (seed eq. 2.7, section 2.4).

Over one MPC step ``Delta`` (the scenario's ``T``) the vehicle starts at the body-frame origin,
pose ``(0, 0, 0)``, with velocities ``(u0, v0, r0)`` from a grid of velocity cells. A fixed set
of ``K`` candidate control sequences (piecewise constant, ``S`` segments, each input from a
``levels x levels`` grid of the actuator box, corners included) is simulated through the full
model (2.1) with :func:`reachmpc.vehicle.model.rk4_step`, vectorised over cells and candidates. Each
endpoint is a point of the reach set ``R(t + Delta, (t, x(t)))`` of the extended system of (2.7):
its state (6) and the effort part of the running cost, ``int (tau - tau_trim)' R (tau - tau_trim)
dt`` (exact for piecewise-constant inputs); the tracking part of ``l`` depends on the slot and is
added online.

Polytopes (the seed's "polyhedral approximations to the Reach sets"): the convex hull of the
endpoints in ``(x, y, psi)``, both as H-rep ``A z <= b`` (rows of ``A`` unit normals in
``(m, m, rad)``) and V-rep (vertex indices into the candidates, so each vertex carries its control
sequence and cost). The online argmin evaluates the value function at *all* candidates; the hull is
for containment checks and compact communication.

Level sets: :func:`levelset_reach` computes the same one-step set with the HJB solver's forward
mode for the kinematic body-frame system ``(x, y, psi)' = (u cos psi - v sin psi, u sin psi + v cos
psi, r)`` with ``(u, v, r)`` in the cell's range (the box spanned along the simulated
trajectories), and :func:`compare_levelset` reports containment and overlap with the polytope.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from reachmpc.vehicle.model import VehicleParams, rk4_step


def candidate_controls(p: VehicleParams, segments: int = 2, levels: int = 5, fine_u=(), fine_r=(),
                       tau_trim=(0.0, 0.0)) -> np.ndarray:
    """Candidate sequences, shape ``(K, segments, 2)``.

    First all ``(levels^2)^segments`` piecewise-constant sequences whose segment inputs are nodes
    of the ``levels x levels`` grid of the actuator box ``[tau_u_min, tau_u_max] x
    [-tau_r_max, tau_r_max]`` (corners included: they span the reach polytope). Then, if
    ``fine_u`` / ``fine_r`` are given, the constant inputs ``tau_trim + (du, dr)`` for the offset
    grid ``fine_u x fine_r`` (clipped to the box, duplicates dropped): the small corrections near
    trim that a coarse box grid lacks and that fine regulation needs (without them the closed loop
    limit-cycles between neighbouring levels).
    """
    if segments < 1 or levels < 2:
        raise ValueError("reach: need segments >= 1 and levels >= 2 (levels includes the box corners)")
    tu = np.linspace(p.tau_u_min, p.tau_u_max, levels)
    tr = np.linspace(-p.tau_r_max, p.tau_r_max, levels)
    box = np.stack(np.meshgrid(tu, tr, indexing="ij"), -1).reshape(-1, 2)
    combos = itertools.product(range(len(box)), repeat=segments)
    seqs = np.array([[box[i] for i in c] for c in combos], dtype=np.float64)
    if len(fine_u) and len(fine_r):
        fine = np.stack(np.meshgrid(np.asarray(fine_u, float), np.asarray(fine_r, float), indexing="ij"), -1)
        fine = np.clip(fine.reshape(-1, 2) + np.asarray(tau_trim, float), p.tau_lb, p.tau_ub)
        fine = np.unique(fine, axis=0)
        fine = fine[~np.any(np.all(np.isclose(fine[:, None, :], box[None, :, :]), -1), -1)]
        seqs = np.concatenate([seqs, np.repeat(fine[:, None, :], segments, axis=1)])
    return np.ascontiguousarray(seqs)


def simulate_sequences(p: VehicleParams, x0, controls, Delta: float, substeps: int, track_range=False):
    """Integrate (2.1) over ``[0, Delta]`` with piecewise-constant ``controls`` (RK4).

    ``x0`` has shape ``batch + (6,)``, ``controls`` shape ``batch' + (S, 2)`` broadcasting with the
    batch. ``substeps`` RK4 steps per segment. Returns the endpoints (``batch + (6,)``) and, with
    ``track_range``, also the min and max of ``(u, v, r)`` seen along the way.
    """
    controls = np.asarray(controls, dtype=np.float64)
    S = controls.shape[-2]
    dt = Delta / (S * substeps)
    x = np.asarray(x0, dtype=np.float64)
    x = np.broadcast_to(x, np.broadcast_shapes(x.shape[:-1], controls.shape[:-2]) + (6,)).copy()
    lo = hi = x[..., 3:]
    for s in range(S):
        tau = controls[..., s, :]
        for _ in range(substeps):
            x = rk4_step(x, tau, dt, p)
            if track_range:
                lo, hi = np.minimum(lo, x[..., 3:]), np.maximum(hi, x[..., 3:])
    return (x, lo, hi) if track_range else x


def effort_cost(controls, tau_trim, R, Delta: float) -> np.ndarray:
    """``int_0^Delta (tau - tau_trim)' R (tau - tau_trim) dt`` for each sequence, shape ``(K,)``."""
    dev = np.asarray(controls) - np.asarray(tau_trim)
    S = dev.shape[-2]
    return (dev**2 @ np.asarray(R, dtype=float)).sum(-1) * (Delta / S)


@dataclass(frozen=True)
class Hull:
    """Convex hull in ``(x, y, psi)``: ``A z <= b`` (unit rows) and vertex candidate indices."""

    A: np.ndarray  # (F, 3)
    b: np.ndarray  # (F,)
    vertices: np.ndarray  # (nv,) int, indices into the candidates

    def violation(self, z) -> np.ndarray:
        """``max_f (A_f z - b_f)``: <= 0 inside, the distance beyond the nearest facet plane."""
        return np.max(np.asarray(z) @ self.A.T - self.b, axis=-1)


def convex_hull(points) -> Hull:
    """Hull of ``points (K, 3)`` in ``(x, y, psi)``.

    Qhull runs on coordinates scaled to unit spread per axis (the sets are thin: centimetres in
    ``y``, decimetres in ``x``) and the facets are mapped back and normalised in the original
    units. Near-flat sets fall back to Qhull's joggle (``QJ``).
    """
    pts = np.asarray(points, dtype=np.float64)
    c = pts.mean(0)
    scale = np.maximum(pts.std(0), 1e-12)
    zs = (pts - c) / scale
    try:
        h = ConvexHull(zs)
    except QhullError:
        h = ConvexHull(zs, qhull_options="QJ")
    n_s, off = h.equations[:, :3], h.equations[:, 3]  # n_s . zs + off <= 0
    A = n_s / scale  # n_s . (z - c)/scale + off <= 0  ->  A z <= A c - off
    b = A @ c - off
    norm = np.linalg.norm(A, axis=1)
    A, b = A / norm[:, None], b / norm
    A, idx = np.unique(np.round(np.column_stack([A, b]), 12), axis=0, return_index=True)
    A, b = A[:, :3], A[:, 3]
    return Hull(np.ascontiguousarray(A), np.ascontiguousarray(b), np.sort(h.vertices).astype(np.int32))


@dataclass(frozen=True)
class ReachSets:
    """Candidates' endpoints and hulls on the velocity grid (arrays in the table's ``reach.h5``)."""

    axes: tuple  # (u0, v0, r0) coordinate vectors
    controls: np.ndarray  # (K, S, 2)
    endpoints: np.ndarray  # (nu, nv, nr, K, 6)
    effort: np.ndarray  # (K,): the same for every velocity cell
    vel_lo: np.ndarray  # (nu, nv, nr, 3): min of (u, v, r) along the candidates
    vel_hi: np.ndarray  # (nu, nv, nr, 3)
    hull_A: np.ndarray  # (nu, nv, nr, Fmax, 3), padded with zero rows (always satisfied)
    hull_b: np.ndarray  # (nu, nv, nr, Fmax), padded with 0
    hull_nfacets: np.ndarray  # (nu, nv, nr)
    hull_vertices: np.ndarray  # (nu, nv, nr, Vmax), candidate indices, padded with -1
    hull_nvertices: np.ndarray  # (nu, nv, nr)

    def hull(self, cell) -> Hull:
        f, v = int(self.hull_nfacets[cell]), int(self.hull_nvertices[cell])
        return Hull(self.hull_A[cell][:f], self.hull_b[cell][:f], self.hull_vertices[cell][:v])

    def as_arrays(self) -> dict:
        """The arrays (axes excluded: they are the ``u0, v0, r0`` dimension scales)."""
        return {k: getattr(self, k) for k in ("controls", "endpoints", "effort", "vel_lo", "vel_hi", "hull_A",
                                              "hull_b", "hull_nfacets", "hull_vertices", "hull_nvertices")}


def compute_reach_sets(p: VehicleParams, axes, tau_trim, R, Delta: float, substeps: int,
                       segments: int = 2, levels: int = 5, progress=None, fine_u=(), fine_r=()) -> ReachSets:
    """Endpoints, effort and hulls for every velocity cell of ``axes = (u0, v0, r0)`` (eq. 2.7)."""
    axes = tuple(np.asarray(a, dtype=np.float64) for a in axes)
    controls = candidate_controls(p, segments, levels, fine_u, fine_r, tau_trim)
    shape = tuple(len(a) for a in axes)
    vel = np.stack(np.meshgrid(*axes, indexing="ij"), -1)  # (nu, nv, nr, 3)
    x0 = np.zeros(shape + (6,))
    x0[..., 3:] = vel
    ends, lo, hi = simulate_sequences(p, x0[..., None, :], controls, Delta, substeps, track_range=True)
    hulls = []
    for cell in np.ndindex(*shape):
        hulls.append(convex_hull(ends[cell][:, :3]))
        if progress is not None:
            progress(1)
    F = max(len(h.b) for h in hulls)
    V = max(len(h.vertices) for h in hulls)
    hA = np.zeros(shape + (F, 3))
    hb = np.zeros(shape + (F,))
    hv = np.full(shape + (V,), -1, dtype=np.int32)
    nf = np.zeros(shape, dtype=np.int32)
    nv = np.zeros(shape, dtype=np.int32)
    for cell, h in zip(np.ndindex(*shape), hulls):
        hA[cell][: len(h.b)], hb[cell][: len(h.b)], hv[cell][: len(h.vertices)] = h.A, h.b, h.vertices
        nf[cell], nv[cell] = len(h.b), len(h.vertices)
    return ReachSets(axes, controls, np.ascontiguousarray(ends), effort_cost(controls, tau_trim, R, Delta),
                     lo.min(-2), hi.max(-2), hA, hb, nf, hv, nv)


# ------------------------------------------------------------------------------ level sets
def levelset_reach(vel_lo, vel_hi, box_lo, box_hi, shape, Delta: float, scheme: str = "eno2"):
    """Forward reach set of the kinematic body-frame system over ``Delta`` (HJB forward mode).

    Initial set: the ellipsoid of semi-axes two grid spacings about the origin (the level-set
    method cannot represent a point). Controls ``(u, v, r)`` in ``[vel_lo, vel_hi]``, bang-bang
    (no running cost). Returns ``(grid, phi)`` with ``{phi <= 0}`` the reach set at ``Delta``.
    """
    import jax.numpy as jnp

    from reachmpc import hjb

    grid = hjb.Grid.from_bounds(box_lo, box_hi, shape, boundary="away_from_zero")

    def G(x):
        c, s = jnp.cos(x[..., 2]), jnp.sin(x[..., 2])
        z, o = jnp.zeros_like(c), jnp.ones_like(c)
        return jnp.stack([jnp.stack([c, -s, z], -1), jnp.stack([s, c, z], -1), jnp.stack([z, z, o], -1)], -2)

    dyn = hjb.ControlAffineDynamics(lambda x: jnp.broadcast_to(0.0 * x[..., :1], x.shape[:-1] + (3,)), G, list(vel_lo), list(vel_hi))
    rad = 2.0 * np.asarray(grid.spacings)
    pts = grid.states(np)
    phi0 = np.sqrt(((pts / rad) ** 2).sum(-1)) - 1.0
    phi0 = phi0 * float(rad.min())  # roughly a distance near the initial set
    sol = hjb.solve(grid, dyn, phi0, [0.0, Delta], settings=hjb.SolverSettings(scheme=scheme, rk_order=2))
    return grid, np.asarray(sol.final, dtype=np.float64), rad


def compare_levelset(hull: Hull, endpoints, grid, phi, samples: int = 20000, seed: int = 0) -> dict:
    """Containment and overlap of the polytope ``hull`` and the level set ``{phi <= 0}``.

    ``endpoints_in_levelset``: fraction of the simulated endpoints inside the level set;
    ``hull_in_levelset``: fraction of the polytope's volume inside it; ``iou``: intersection over
    union (Monte Carlo on ``samples`` uniform points in the grid box).
    """
    from reachmpc.hjb import interpolate

    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(grid.lo), np.asarray(grid.hi)
    z = lo + (hi - lo) * rng.random((samples, 3))
    in_h = hull.violation(z) <= 0
    val, out = interpolate(grid, phi, z)
    in_l = (val <= 0) & ~out
    ev, eo = interpolate(grid, phi, np.asarray(endpoints)[:, :3])
    union = np.count_nonzero(in_h | in_l)
    vol = float(np.prod(hi - lo))
    return {
        "endpoints_in_levelset": float(np.mean((ev <= 0) & ~eo)),
        "hull_in_levelset": float(np.count_nonzero(in_h & in_l) / max(np.count_nonzero(in_h), 1)),
        "levelset_in_hull": float(np.count_nonzero(in_h & in_l) / max(np.count_nonzero(in_l), 1)),
        "iou": float(np.count_nonzero(in_h & in_l) / max(union, 1)),
        "hull_volume": vol * np.count_nonzero(in_h) / samples,
        "levelset_volume": vol * np.count_nonzero(in_l) / samples,
    }
