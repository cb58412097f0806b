"""Local value update when an obstacle emerges (seed sec. 2.4, last paragraph; docs/local_update.md).

The offline value ``V(e)`` (:mod:`reachmpc.reachset.problems`, :mod:`reachmpc.reachset.precompute`) lives in the
frame of the vehicle's formation slot. A world-fixed obstacle therefore *moves* in that frame: at
time ``tau`` the slot-frame point ``e`` sits at ``p_s(tau) + R(psi_s(tau)) e_p`` in the world.
The seed notes that "for the case of obstacle emergence, V has to be updated only in the region
encompassing all the possible paths joining the current pose and the best one for which the
obstacle is overcome". :class:`LocalUpdater` does exactly that:

* the region is a fixed index window of the table grid centred at ``e = 0`` (the rejoin point:
  every optimal path ends there), same spacing, all headings. Fixed shape and bounds, so the HJB
  program is compiled **once** (:meth:`LocalUpdater.warmup`, at controller construction). Two
  *side windows* of the same shape, shifted across the path by ``side_shift`` nodes, take an
  obstacle that passes beside the slot (a wing vehicle of a formation whose neighbour's path the
  obstacle blocks): it does not fit the centred window laterally, and without them the update
  fell back to the whole grid (2.7x the window's nodes, docs/design.md sec. 9);
* the time window is ``[t0, t0 + H]`` with ``H`` the time until the obstacle has left the region
  behind the slot (from the obstacle's extent along the path), capped; at ``t0 + H`` the old ``V``
  is the terminal value (the obstacle no longer matters there);
* the discounted HJB (2.8) ``V_t + H(e, grad V) - lam V = 0`` is marched backward from
  ``t0 + H`` to ``t0`` in chunks of ``chunk`` seconds; in each chunk the obstacle enters as the
  state constraint ``V <- max(V, s c)`` with ``c(e)`` = the largest penetration depth of the
  mapped world point into the grown obstacle over the chunk (conservative: the swept footprint),
  and a boundary layer of the window is held at the old ``V`` (Dirichlet data). Each chunk is one
  :func:`reachmpc.hjb.solve` call whose arrays (values, constraint, mask, scale) are traced:
  nothing recompiles between chunks or between obstacles.

With ``members`` (the slot poses of the other members of the vehicle's local formation problem,
``ReachSetController(formation_obstacles=True)``, docs/design.md sec. 7.1.1) the constraint also
carries the obstacle's *images*, the obstacle in each member's slot frame: in the formation's mean
mode every member has the same slot-frame error ``e``, and the rigid formation is free of the
obstacle only if no member's ``p_j + R(psi_j) e`` is inside it, so ``c(e)`` is the max over the
members of the penetration depth (same array shapes, nothing recompiles).

:class:`LocalValue` holds ``V`` at the chunk boundary times and interpolates it (multilinear in
space with :func:`reachmpc.reachset.kernels.interp_table`, linear in time); outside its time window or its
region the caller uses the table ``V`` (:meth:`LocalValue.evaluate` does the blend).
:meth:`LocalUpdater.full_resolve` runs the same chunked computation on the whole table grid (the
reference the local update is measured against; also the fallback when the obstacle's swept
region does not fit the window).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Callable, Optional, Sequence

import numpy as np
import shapely

from reachmpc import hjb
from reachmpc.reachset.geometry import (check_obstacle, layer_mask, sample_poses, signed_distance, subgrid,
                                       swept_footprint, update_window)
from reachmpc.reachset.kernels import interp_table
from reachmpc.vehicle.frames import angle_difference, points_to_slot, points_to_world

#: start / end of each local value update at INFO (the CLI shows them between progress bars)
_log = logging.getLogger("reachmpc.local_update")

__all__ = ["LocalUpdater", "LocalValue", "RegionError"]

_OVERFLOW = ("full", "report", "raise")


class RegionError(ValueError):
    """The current error or the obstacle's swept region does not fit the update window
    (raised with ``on_overflow="raise"``)."""


# ----------------------------------------------------------------------------- result
@dataclass
class LocalValue:
    """``V(t, e)`` on a (sub-)grid for ``t`` in ``[times[0], times[-1]]``.

    ``times`` (K,) increasing chunk-boundary times (``times[0] = t0``, ``times[-1] = t0 + H`` where
    ``values[-1]`` is the old table ``V``); ``values`` (K, *grid.shape); ``grid`` the
    :class:`reachmpc.hjb.Grid` of the region; ``window`` the index slices of the region in the
    table grid (``None`` slices = whole axis); ``interior`` the slices of the region not held at the
    old ``V``; ``stats`` timings and sizes; ``report`` the fit check.
    """

    times: np.ndarray
    values: np.ndarray
    grid: hjb.Grid
    window: tuple
    layer: int
    stats: dict = field(default_factory=dict)
    report: dict = field(default_factory=dict)

    def __post_init__(self):
        g = self.grid
        self._lo = np.asarray(g.lo, np.float64)
        self._dx = np.asarray(g.spacings, np.float64)
        self._per = np.asarray(g.periodic, bool)
        cv = g.coordinate_vectors
        k = np.where(self._per, 0, self.layer)
        self._ilo = np.array([c[j] if not p else -np.inf for c, j, p in zip(cv, k, self._per)])
        self._ihi = np.array([c[len(c) - 1 - j] if not p else np.inf for c, j, p in zip(cv, k, self._per)])

    @property
    def t0(self) -> float:
        return float(self.times[0])

    @property
    def t_end(self) -> float:
        return float(self.times[-1])

    @property
    def interior(self) -> tuple:
        return tuple(slice(None) if p else slice(self.layer, n - self.layer)
                     for p, n in zip(self._per, self.grid.shape))

    def active(self, t: float) -> bool:
        """Whether ``t`` lies in the update's time window (else use the table V)."""
        return bool(self.times[0] <= t <= self.times[-1])

    def inside(self, z) -> np.ndarray:
        """Which points ``z`` (``(..., d)``) lie in the updated region (the window minus the layer
        held at the old V; periodic axes always)."""
        z = np.asarray(z, np.float64)
        return np.all((z >= self._ilo) & (z <= self._ihi), axis=-1)

    def value(self, t: float, z) -> np.ndarray:
        """``V(t, z)`` for points ``z`` (``(..., d)``): multilinear in space (clamped to the region),
        linear in time (clamped to the window)."""
        z = np.asarray(z, np.float64)
        pts = np.ascontiguousarray(z.reshape(-1, z.shape[-1]))
        tt = min(max(float(t), self.t0), self.t_end)
        k = int(np.clip(np.searchsorted(self.times, tt, side="right") - 1, 0, len(self.times) - 2))
        span = self.times[k + 1] - self.times[k]
        w = (tt - self.times[k]) / span if span > 0 else 0.0
        a, _ = interp_table(self.values[k], self._lo, self._dx, self._per, pts)
        if w > 0:
            b, _ = interp_table(self.values[k + 1], self._lo, self._dx, self._per, pts)
            a = (1.0 - w) * a + w * b
        return a.reshape(z.shape[:-1])

    def evaluate(self, t: float, z, table_value: Callable) -> np.ndarray:
        """``V(t, z)`` where the update applies, ``table_value(z)`` elsewhere (outside the region or
        the time window)."""
        z = np.asarray(z, np.float64)
        out = np.asarray(table_value(z), np.float64).copy()
        if not self.active(t):
            return out
        m = self.inside(z)
        if np.any(m):
            out[m] = self.value(t, z[m])
        return out


# ----------------------------------------------------------------------------- updater
#: The longest automatic chunk, s (``chunk="auto"``; the fixed chunk before session 28).
CHUNK_MAX = 2.0


class LocalUpdater:
    """Obstacle-triggered local re-solve of the slot-frame value ``V`` (docs/local_update.md).

    Parameters
    ----------
    problem : :class:`reachmpc.reachset.problems.SlotFrameProblem` the table was solved for (its dynamics object
        is built once here unless ``dynamics`` is given, e.g. ``precompute.Setup.dynamics``). :meth:`reachmpc.reachset.online_table.OnlineTable.local_updater`
        builds all of these from the table's :class:`reachmpc.reachset.spec.TableSpec`.
    grid, V : the table grid and its value.
    discount : the table's discount ``lam`` (1/s; :mod:`reachmpc.reachset.precompute` default
        ``1 / (N_p T)``). The same discount keeps the old stationary ``V`` a fixed point, so the
        update changes ``V`` only through the obstacle.
    sub_shape / sub_fraction : the window: nodes per axis (``None`` = whole axis; periodic axes are
        always whole) or a fraction of the position axes' nodes (default 0.6), centred at ``e = 0``.
    chunk : seconds per solver call (one constraint array per chunk), or ``"auto"`` (the default):
        ``min(2, dx / U_s)``, the time the obstacle takes to cross one position cell of the grid
        (``dx``, the finer of the two position spacings) in the slot frame at the table's slot
        speed ``U_s``, so the swept footprint a chunk's constraint takes is at most one cell longer
        than the obstacle (docs/design.md 10.28: the 2 s chunks before swept it 2 m long, and the
        detour around it cost a single vehicle 23-32 % more than the LQ MPC's).
    horizon : ``"auto"`` (until the obstacle is ``pass_margin`` metres behind the slot, default:
        behind the region's rear edge) or a fixed number of seconds; capped at ``horizon_max``.
    layer : nodes held at the old ``V`` on each non-periodic side of the window (the stencil width
        of the scheme: 3 for eno3/weno5).
    constraint_scale : penalty slope ``s`` (cost per metre of penetration); default
        ``2 max(V on the window) / min(dx)`` (one cell inside costs twice the largest table value;
        each side window its own, the rear window the centred one's).
    fit_margin : metres of room the swept obstacle must leave to the updated region's lateral
        edges (default: ``layer`` cells).
    side_shift : nodes by which the two side windows (same shape as the centred one) are shifted
        across the path (axis 1), each way; ``None``: a quarter of the window's nodes on that axis;
        ``0``: no side windows. When the centred window does not fit, the first side window that
        does (``e0`` and the swept obstacle, same test) is used (``stats["grid"]``: ``"side-"`` /
        ``"side+"``); each is compiled at :meth:`warmup`.
    rear_shift : nodes by which the *rear window* extends the centred one back along the path
        (axis 0; its front edge is the centred window's); ``None``: a sixth of the window's nodes
        on that axis (8 of 49 on the default grid: 4 m, so 57 x 49 x 48 nodes; measured,
        docs/design.md sec. 10.16-10.17); ``0``: no rear window. It is used first, when ``e0`` and the swept obstacle fit it, for an obstacle the vehicle's own
        slot runs into (the slot point enters the grown obstacle within the horizon): a vehicle
        that detours around an obstacle on its slot's path falls behind its slot, out of a window
        centred at ``e = 0`` (docs/design.md sec. 10.16). Its horizon runs until the obstacle is
        ``pass_margin`` behind the rear window's rear edge instead of the centred one's, and
        ``stats["grid"]`` is ``"rear"``.
    on_overflow : what :meth:`update` does when ``e0`` or the obstacle's swept region fits neither
        the window nor a side window: ``"full"`` (re-solve on the full table grid, compiled at :meth:`warmup`),
        ``"report"`` (update the window anyway, ``report["fits"] = False``), ``"raise"``
        (:class:`RegionError`).
    """

    def __init__(self, problem, grid: hjb.Grid, V, *, discount: float, sub_shape: Optional[Sequence] = None,
                 sub_fraction: float = 0.6, chunk="auto", horizon="auto", horizon_max: float = 120.0,
                 pass_margin: Optional[float] = None, settings: hjb.SolverSettings = hjb.SolverSettings(),
                 constraint_scale: Optional[float] = None, layer: int = 3, fit_margin: Optional[float] = None,
                 on_overflow: str = "full", samples_per_cell: float = 2.0, dynamics=None,
                 side_shift: Optional[int] = None, rear_shift: Optional[int] = None):
        if not isinstance(grid, hjb.Grid):
            raise ValueError("grid: expected a reachmpc.hjb.Grid (the table grid)")
        V = np.asarray(V)
        grid.check_table(V, "V")
        if grid.ndim < 3 or grid.periodic[0] or grid.periodic[1]:
            raise ValueError("grid: expected the slot-frame grid (e_along, e_cross, e_psi, ...) with "
                             "non-periodic position axes")
        if isinstance(chunk, str) and chunk == "auto":
            dx = grid.spacings
            U = float(problem.U_s)
            chunk = min(CHUNK_MAX, min(dx[0], dx[1]) / U) if U > 0 else CHUNK_MAX
        for name, v in (("chunk", chunk), ("horizon_max", horizon_max), ("discount", discount)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and (v > 0 or (name == "discount" and v == 0))):
                extra = " or 'auto'" if name == "chunk" else ""
                raise ValueError(f"{name}: must be a finite number > 0{extra}, got {v!r}")
        if not (horizon == "auto" or (isinstance(horizon, (int, float)) and math.isfinite(horizon) and horizon > 0)):
            raise ValueError(f"horizon: 'auto' or a number of seconds > 0, got {horizon!r}")
        if on_overflow not in _OVERFLOW:
            raise ValueError(f"on_overflow: one of {_OVERFLOW}, got {on_overflow!r}")
        if sub_shape is None and not 0 < sub_fraction <= 1:
            raise ValueError(f"sub_fraction: must be in (0, 1], got {sub_fraction!r}")
        if not (isinstance(layer, int) and layer >= 0):
            raise ValueError(f"layer: must be an integer >= 0, got {layer!r}")
        if not samples_per_cell > 0:
            raise ValueError("samples_per_cell: must be > 0")
        self.problem, self.grid, self.V = problem, grid, V
        self.discount, self.chunk, self.horizon, self.horizon_max = float(discount), float(chunk), horizon, float(horizon_max)
        self.settings, self.layer, self.on_overflow = settings, layer, on_overflow
        self.samples_per_cell = float(samples_per_cell)
        self.dynamics = dynamics if dynamics is not None else problem.hjb_dynamics()
        self.window = update_window(grid, sub_shape, sub_fraction)
        self.sub_grid = subgrid(grid, self.window)
        if any(not p and n < 2 * layer + 3 for n, p in zip(self.sub_grid.shape, self.sub_grid.periodic)):
            raise ValueError(f"sub_shape: {self.sub_grid.shape} leaves fewer than 3 free nodes per axis "
                             f"inside the held layer of {layer} nodes")
        self.V_sub = np.ascontiguousarray(V[self.window])
        self.mask_sub = layer_mask(self.sub_grid.shape, self.sub_grid.periodic, layer)
        self.mask_full = layer_mask(grid.shape, grid.periodic, layer)
        dx = self.grid.spacings
        self.dx_pos = min(dx[0], dx[1])
        scale_given = constraint_scale is not None
        if constraint_scale is None:
            constraint_scale = 2.0 * max(float(np.max(self.V_sub)), 1e-6) / self.dx_pos
        if not (math.isfinite(constraint_scale) and constraint_scale > 0):
            raise ValueError(f"constraint_scale: must be a finite number > 0, got {constraint_scale!r}")
        self.constraint_scale = float(constraint_scale)
        self.fit_margin = layer * self.dx_pos if fit_margin is None else float(fit_margin)
        cv = self.sub_grid.coordinate_vectors
        self._int_lo = np.array([c[0] if p else c[layer] for c, p in zip(cv, self.sub_grid.periodic)])
        self._int_hi = np.array([c[-1] if p else c[-1 - layer] for c, p in zip(cv, self.sub_grid.periodic)])
        self.pass_margin = (-self._int_lo[0]) if pass_margin is None else float(pass_margin)
        if side_shift is not None and not (isinstance(side_shift, (int, np.integer)) and side_shift >= 0):
            raise ValueError(f"side_shift: an integer number of nodes >= 0, got {side_shift!r}")
        # "sub": the centred window; "side-" / "side+": the same shape shifted across the path
        self._windows = {"sub": (self.window, self.sub_grid, self.V_sub, self._int_lo, self._int_hi,
                                 self.constraint_scale)}
        w1, n1 = self.window[1], grid.shape[1]
        m1 = w1.stop - w1.start
        shift = m1 // 4 if side_shift is None else int(side_shift)
        def add_window(name, win, cs=None):
            g = subgrid(grid, win)
            Vw = np.ascontiguousarray(V[win])
            cvw = g.coordinate_vectors
            lo = np.array([c[0] if p else c[layer] for c, p in zip(cvw, g.periodic)])
            hi = np.array([c[-1] if p else c[-1 - layer] for c, p in zip(cvw, g.periodic)])
            # the same exact-penalty rule on this window's own values (unless a slope was given)
            if cs is None:
                cs = self.constraint_scale if scale_given else 2.0 * max(float(np.max(Vw)), 1e-6) / self.dx_pos
            self._windows[name] = (win, g, Vw, lo, hi, cs)

        for name, sgn in (("side-", -1), ("side+", 1)):
            i0 = min(max(w1.start + sgn * shift, 0), n1 - m1)
            if shift == 0 or i0 == w1.start:
                continue
            add_window(name, (self.window[0], slice(i0, i0 + m1)) + tuple(self.window[2:]))
        if rear_shift is not None and not (isinstance(rear_shift, (int, np.integer)) and rear_shift >= 0):
            raise ValueError(f"rear_shift: an integer number of nodes >= 0, got {rear_shift!r}")
        w0 = self.window[0]
        i0 = max(w0.start - ((w0.stop - w0.start) // 6 if rear_shift is None else int(rear_shift)), 0)
        if i0 != w0.start:
            # extended back, not shifted: a shifted window's front edge (held at the table's value,
            # which knows no obstacle) sat 8 m ahead of the slot, and a vehicle ran for it (stress
            # mission 38: C 15,299 shifted, 5,581.5 extended; docs/design.md sec. 10.17). The centred
            # window's penalty slope: the rear window's largest values sit in its far rear corners,
            # not near the obstacle; its own slope made every detour wider (sec. 10.16)
            add_window("rear", (slice(i0, w0.stop),) + tuple(self.window[1:]), self.constraint_scale)
        self._warm = {k: False for k in (*self._windows, "full")}

    # -- sizes ---------------------------------------------------------------------------------
    @property
    def sub_shape(self) -> tuple:
        return self.sub_grid.shape

    @property
    def region_fraction(self) -> float:
        return self.sub_grid.size / self.grid.size

    # -- compilation ---------------------------------------------------------------------------
    def warmup(self, full: Optional[bool] = None) -> dict:
        """Compile the chunk program of the window and of each side window (and the full-grid one if
        ``full``, default: when ``on_overflow == "full"``) and the interpolation kernel; returns the
        wall times."""
        full = (self.on_overflow == "full") if full is None else full
        out = {}
        for which in tuple(self._windows) + (("full",) if full else ()):
            t = time.perf_counter()
            g, V0, mask = self._target(which)
            c = -np.ones(g.shape, V0.dtype)
            hjb.solve(g, self.dynamics, V0, [0.0, -1e-3], settings=self.settings, constraint=c,
                      constraint_scale=self._scale(which), fixed_mask=mask, discount=self.discount)
            out[which + "_s"] = time.perf_counter() - t
            self._warm[which] = True
        lv = LocalValue(np.array([0.0, 1.0]), np.stack([self.V_sub] * 2), self.sub_grid, self.window, self.layer)
        lv.value(0.5, np.zeros((1, self.grid.ndim)))
        return out

    def _target(self, which):
        if which in self._windows:
            _, g, Vw, *_ = self._windows[which]
            if g.shape == self.sub_grid.shape:  # the side windows have the centred one's shape
                return g, Vw, self.mask_sub
            return g, Vw, layer_mask(g.shape, g.periodic, self.layer)
        return self.grid, self.V, self.mask_full

    def _scale(self, which) -> float:
        return self._windows[which][5] if which in self._windows else self.constraint_scale

    # -- the update ----------------------------------------------------------------------------
    def _horizon(self, obstacle, slot_poses, t0, pass_margin=None) -> tuple[float, bool, np.ndarray, list, list]:
        """``H`` (a whole number of chunks), whether it was capped, and the sampled poses of every
        member (``slot_poses[0]`` the vehicle's own slot): the obstacle must have left the region
        behind the slot in every member's slot frame (its images, sec. 7.1.1 of docs/design.md),
        ``pass_margin`` metres behind it (default: the updater's)."""
        pass_margin = self.pass_margin if pass_margin is None else float(pass_margin)
        verts = np.asarray(shapely.get_coordinates(obstacle), np.float64)
        cap = self.horizon_max if self.horizon == "auto" else min(float(self.horizon), self.horizon_max)
        ds = max(self.chunk / 8.0, 0.05)
        taus = t0 + np.arange(0.0, cap + 0.5 * ds, ds)
        ps, psis = zip(*(sample_poses(sp, taus) for sp in slot_poses))
        # frontmost obstacle point per time, over the members' slot frames
        along = np.max([points_to_slot(verts, p, psi)[..., 0].max(axis=1) for p, psi in zip(ps, psis)], axis=0)
        capped = False
        if self.horizon == "auto":
            behind = np.flatnonzero(along < -pass_margin)
            if behind.size:
                H = taus[behind[0]] - t0
            else:
                H, capped = cap, True
        else:
            H, capped = cap, float(self.horizon) > self.horizon_max
        n = max(1, int(math.ceil(H / self.chunk - 1e-9)))
        return n * self.chunk, capped, taus, list(ps), list(psis)

    def _fit(self, obstacle, e0, taus, p, psi, H, t0, which="sub") -> dict:
        """Fit check of ``e0`` and the obstacle's swept region against the updated region of window
        ``which`` (``"sub"`` or a side window); ``p``, ``psi``: lists of the members' sampled slot
        poses (the swept region is the union over them: the obstacle and its formation images)."""
        rep = {"reasons": []}
        _, g, _, lo, hi, _ = self._windows[which]
        if e0 is not None:
            per = np.asarray(g.periodic)
            ok = bool(np.all(per | ((e0 >= lo) & (e0 <= hi))))
            rep["e0_inside"] = ok
            if not ok:
                rep["reasons"].append(f"e0 = {np.round(e0, 3).tolist()} outside the updated region "
                                      f"[{np.round(lo[~per], 2).tolist()}, {np.round(hi[~per], 2).tolist()}]")
        keep = taus <= t0 + H + 1e-9
        sweep = shapely.union_all([swept_footprint(obstacle, pj[keep], sj[keep]) for pj, sj in zip(p, psi)])
        box = shapely.box(lo[0], lo[1], hi[0], hi[1])
        strip = shapely.box(lo[0], -1e9, hi[0], 1e9)
        part = shapely.intersection(sweep, strip)
        cv = g.coordinate_vectors
        whole = shapely.intersection(sweep, shapely.box(cv[0][0], cv[1][0], cv[0][-1], cv[1][-1]))
        rep["touches"] = bool(not whole.is_empty and whole.area > 0)
        rep["swept_area_m2"] = float(sweep.area)
        rep["swept_fraction_in_region"] = float(shapely.intersection(sweep, box).area / sweep.area) if sweep.area else 0.0
        lateral = True
        if rep["touches"]:
            _, c0, _, c1 = part.bounds
            rep["swept_cross_range"] = [float(c0), float(c1)]
            lateral = c0 >= lo[1] + self.fit_margin and c1 <= hi[1] - self.fit_margin
            if not lateral:
                rep["reasons"].append(
                    f"swept obstacle spans e_cross [{c0:.2f}, {c1:.2f}] m, the region leaves room for "
                    f"[{lo[1] + self.fit_margin:.2f}, {hi[1] - self.fit_margin:.2f}] m (fit_margin "
                    f"{self.fit_margin:.2f} m)")
        rep["lateral_fits"] = bool(lateral)
        rep["fits"] = not rep["reasons"]
        return rep

    def _constraints(self, g: hjb.Grid, obstacle, slot_poses, t0, H, n_chunks, dtype,
                     image_weight: float = 1.0, image_margin: float = 0.0) -> np.ndarray:
        """``c_k(e)`` (n_chunks, *g.shape): max over chunk k's samples of the penetration depth.

        With formation members (``slot_poses[1:]``, docs/design.md sec. 7.1.1) the depth is the
        largest over the members of the depth of ``p_j + R(psi_j) e`` (member ``j`` displaced by
        the same slot-frame error: the formation moving as one body), the images' depths weighted
        ``image_weight``; the own obstacle (``slot_poses[0]``) always enters with weight 1. A single
        callable is the own slot alone."""
        if callable(slot_poses):
            slot_poses = (slot_poses,)
        cv = g.coordinate_vectors
        E = np.stack(np.meshgrid(cv[0], cv[1], indexing="ij"), -1).reshape(-1, 2)
        # slot-frame speed of a world point: |v_s| + |omega_s| |e|, bounded from the sampled poses
        tt = t0 + np.linspace(0.0, H, max(3, int(H / 0.25) + 1))
        rE = float(np.max(np.linalg.norm(E, axis=1)))
        speed = 0.0
        dt = np.diff(tt)
        for sp in slot_poses:
            pp, ps = sample_poses(sp, tt)
            v = np.linalg.norm(np.diff(pp, axis=0), axis=1) / dt
            w = np.abs(angle_difference(ps[1:], ps[:-1])) / dt
            speed = max(speed, float(np.max(v + w * rE)) if v.size else 0.0)
        ns = max(2, int(math.ceil(self.chunk * speed * self.samples_per_cell / self.dx_pos)) + 1)
        taus = t0 + (np.arange(n_chunks)[:, None] + np.linspace(0.0, 1.0, ns)[None]) * self.chunk
        depth = None
        for j, sp in enumerate(slot_poses):
            p, psi = sample_poses(sp, taus.ravel())
            W = points_to_world(E, p, psi)  # (n_chunks * ns, N, 2)
            d = (-signed_distance(obstacle, W)).reshape(n_chunks, ns, -1).max(axis=1)
            if j == 0:
                depth = d
            else:
                np.maximum(depth, image_weight * (d - image_margin), out=depth)
        shp2 = g.shape[:2]
        c = depth.reshape((n_chunks,) + shp2 + (1,) * (g.ndim - 2))
        return np.ascontiguousarray(np.broadcast_to(c, (n_chunks,) + g.shape), dtype=dtype), ns

    def _march(self, which, obstacle, slot_poses, t0, H, report, wall0, image_weight=1.0, image_margin=0.0) -> LocalValue:
        g, V0, mask = self._target(which)
        cscale = self._scale(which)
        if not self._warm[which]:
            self.warmup(full=(which == "full"))
        n_chunks = int(round(H / self.chunk))
        tc = time.perf_counter()
        C, ns = self._constraints(g, obstacle, slot_poses, t0, H, n_chunks, V0.dtype, image_weight, image_margin)  # ns: no shared state (threads)
        t_constraint = time.perf_counter() - tc
        values = np.empty((n_chunks + 1,) + g.shape, V0.dtype)
        values[n_chunks] = V0
        Vk, steps = V0, 0
        ts = time.perf_counter()
        for k in range(n_chunks - 1, -1, -1):
            if mask is not None:  # Dirichlet data: the old V with this chunk's obstacle floor applied
                Vk = np.where(mask, np.maximum(V0, cscale * C[k]), Vk)
            sol = hjb.solve(g, self.dynamics, Vk, [0.0, -self.chunk], settings=self.settings, constraint=C[k],
                            constraint_scale=cscale, fixed_mask=mask, discount=self.discount)
            Vk = np.asarray(sol.final)
            values[k] = Vk
            steps += sol.steps
        t_solve = time.perf_counter() - ts
        if not np.all(np.isfinite(values)):
            raise RuntimeError("local update produced NaN/inf: reduce settings.cfl or constraint_scale")
        window = self._windows[which][0] if which in self._windows else tuple(slice(0, n) for n in g.shape)
        stats = {
            "grid": which, "wall_s": time.perf_counter() - wall0, "solve_s": t_solve,
            "constraint_s": t_constraint, "horizon_s": H, "chunks": n_chunks, "steps": steps,
            "samples_per_chunk": ns, "region_shape": list(g.shape),
            "region_nodes": g.size, "region_fraction": g.size / self.grid.size,
            "constraint_scale": cscale, "members": len(slot_poses),
        }
        times = t0 + self.chunk * np.arange(n_chunks + 1)
        return LocalValue(times, values, g, window, self.layer, stats, report)

    def _prepare(self, obstacle, slot_pose, t0, e0, members=(), image_weight=1.0, image_margin=0.0):
        obstacle = check_obstacle(obstacle)
        if not (isinstance(image_weight, (int, float, np.floating)) and not isinstance(image_weight, bool)
                and math.isfinite(image_weight) and 0 < image_weight <= 1):
            raise ValueError(f"image_weight: a number in (0, 1] (1: the images as hard as the own obstacle), "
                             f"got {image_weight!r}")
        if not (isinstance(image_margin, (int, float, np.floating)) and not isinstance(image_margin, bool)
                and math.isfinite(image_margin) and image_margin >= 0):
            raise ValueError(f"image_margin: metres >= 0 (0: the whole image), got {image_margin!r}")
        if not callable(slot_pose):
            raise ValueError("slot_pose: expected a callable tau -> (p_s (2,), psi_s)")
        members = tuple(members or ())
        for j, m in enumerate(members):
            if not callable(m):
                raise ValueError(f"members[{j}]: expected a callable tau -> (p_s (2,), psi_s) (a formation "
                                 f"member's slot pose, e.g. scenario_slot_pose(scenario, j))")
        if not (isinstance(t0, (int, float, np.floating, np.integer)) and math.isfinite(t0)):
            raise ValueError(f"t0: must be a finite time in s, got {t0!r}")
        if e0 is not None:
            e0 = np.asarray(e0, np.float64)
            if e0.shape != (self.grid.ndim,):
                raise ValueError(f"e0: expected the current error state, shape ({self.grid.ndim},), got {e0.shape}")
            if not np.all(np.isfinite(e0)):
                raise ValueError(f"e0: contains NaN or inf ({e0.tolist()})")
        poses = (slot_pose,) + members
        H, capped, taus, p, psi = self._horizon(obstacle, poses, float(t0))
        report = self._fit(obstacle, e0, taus, p, psi, H, float(t0))
        report["horizon_capped"] = capped
        report["members"] = len(poses)
        if capped:
            report["reasons"].append(f"the obstacle is not {self.pass_margin:.1f} m behind the slot within "
                                     f"{self.horizon_max:g} s: horizon capped")
        report["window"] = "sub"
        return obstacle, e0, H, report, (taus, p, psi), poses

    @staticmethod
    def _fits(report, e0) -> bool:
        return bool((report["e0_inside"] if e0 is not None else True) and report["lateral_fits"])

    def _side_window(self, obstacle, e0, H, t0, report, poses):
        """The first side window that ``e0`` and the swept obstacle fit, with its fit report (the
        centred window's reasons kept as ``centre_reasons``); ``(None, report)`` when none does."""
        for which in self._windows:
            if which in ("sub", "rear"):  # the rear window only for a blocked slot (_rear_window)
                continue
            rep = self._fit(obstacle, e0, *poses, H, t0, which)
            if self._fits(rep, e0):
                rep.update(horizon_capped=report["horizon_capped"], window=which, members=report["members"],
                           centre_reasons=list(report["reasons"]))
                if report["horizon_capped"]:
                    rep["reasons"] += [r for r in report["reasons"] if "horizon capped" in r]
                return which, rep
        return None, report

    def blocks_slot(self, obstacle, taus, p, psi, H, t0) -> bool:
        """Whether the vehicle's own slot point enters ``obstacle`` (grown) within ``[t0, t0 + H]``
        (``p[0]``, ``psi[0]``: the own slot's poses sampled at ``taus``)."""
        keep = taus <= t0 + H + 1e-9
        return bool(swept_footprint(obstacle, p[0][keep], psi[0][keep]).intersects(shapely.Point(0.0, 0.0)))

    def _rear_window(self, obstacle, e0, t0, slots, report):
        """The rear window's horizon and fit report if it applies (an obstacle on the own slot's
        path, ``e0`` and the swept obstacle fit it), else ``(None, None)``."""
        if "rear" not in self._windows:
            return None, None
        # the pass margin counted from the rear window's rear edge instead of the centred one's
        margin = self.pass_margin + float(self._int_lo[0] - self._windows["rear"][3][0])
        H, capped, taus, p, psi = self._horizon(obstacle, slots, t0, pass_margin=margin)
        if not self.blocks_slot(obstacle, taus, p, psi, H, t0):
            return None, None
        rep = self._fit(obstacle, e0, taus, p, psi, H, t0, "rear")
        if not self._fits(rep, e0) or capped:
            return None, None
        rep.update(horizon_capped=False, window="rear", members=report["members"], blocks_slot=True,
                   centre_reasons=list(report["reasons"]))
        return H, rep

    def update(self, obstacle, slot_pose: Callable, t0: float, e0=None, members=(), image_weight=1.0,
               image_margin=0.0) -> LocalValue:
        """:meth:`_update`, with a log line (logger ``reachmpc.local_update``, INFO) when it starts and ends."""
        _log.info("local value update at t = %.2f s: started (window %s, %d nodes, %d members)", float(t0),
                  "x".join(map(str, self.sub_shape)), self.sub_grid.size, 1 + len(tuple(members or ())))
        lv = self._update(obstacle, slot_pose, t0, e0, members, image_weight, image_margin)
        _log.info("local value update at t = %.2f s: done in %.2f s (grid %s, %d chunks, horizon %.1f s)",
                  float(t0), lv.stats.get("wall_s", float("nan")), lv.stats.get("grid"), lv.stats.get("chunks", 0),
                  lv.stats.get("horizon_s", float("nan")))
        return lv

    def _update(self, obstacle, slot_pose: Callable, t0: float, e0=None, members=(), image_weight=1.0,
                image_margin=0.0) -> LocalValue:
        """Re-solve ``V`` on the window for ``[t0, t0 + H]`` with ``obstacle`` (world frame, grown
        by the safety radius); ``slot_pose(tau) -> (p_s (2,), psi_s)``; ``e0`` the current error;
        ``members``: the slot poses of the other members of the vehicle's local formation problem,
        whose slot frames carry the obstacle's *images* (docs/design.md sec. 7.1.1; empty: the
        vehicle's own obstacle only); ``image_weight`` in (0, 1]: the images' penetration depth
        enters the constraint times this (1: as hard as the own obstacle, which always has 1);
        ``image_margin`` (m): an image counts only where it is deeper than this (the image of the
        obstacle eroded by the margin: a member may leave the rigid formation by that much).

        ``report["fits"]`` says whether ``e0`` and the swept obstacle (and its images) fit the
        window (``report["window"]``: the centred one or the side window used); if none does,
        ``on_overflow`` decides (``stats["grid"]`` is ``"full"`` after a fallback).
        """
        wall0 = time.perf_counter()
        obstacle, e0, H, report, poses, slots = self._prepare(obstacle, slot_pose, t0, e0, members, image_weight,
                                                              image_margin)
        w = (float(image_weight), float(image_margin))
        H_rear, rear = self._rear_window(obstacle, e0, float(t0), slots, report)
        if rear is not None:  # an obstacle on the slot's own path: the window behind the slot
            return self._march("rear", obstacle, slots, float(t0), H_rear, rear, wall0, *w)
        fits = self._fits(report, e0)
        if not fits:  # an obstacle beside the slot: a side window of the same shape, if one fits
            which, side = self._side_window(obstacle, e0, H, float(t0), report, poses)
            if which is not None:
                return self._march(which, obstacle, slots, float(t0), H, side, wall0, *w)
        if not fits and self.on_overflow == "raise":
            raise RegionError("local update: " + "; ".join(report["reasons"]))
        if not fits and self.on_overflow == "full":
            report["fallback"] = "full"
            return self._march("full", obstacle, slots, float(t0), H, report, wall0, *w)
        if not report["touches"]:  # nothing to update: the old V over the window
            times = float(t0) + np.array([0.0, H])
            stats = {"grid": "none", "wall_s": time.perf_counter() - wall0, "solve_s": 0.0, "constraint_s": 0.0,
                     "horizon_s": H, "chunks": 0, "steps": 0, "region_shape": list(self.sub_shape),
                     "region_nodes": self.sub_grid.size, "region_fraction": self.region_fraction,
                     "constraint_scale": self.constraint_scale, "members": len(slots)}
            return LocalValue(times, np.stack([self.V_sub] * 2), self.sub_grid, self.window, self.layer, stats, report)
        return self._march("sub", obstacle, slots, float(t0), H, report, wall0, *w)

    def full_resolve(self, obstacle, slot_pose: Callable, t0: float, e0=None, members=(), image_weight=1.0,
                     image_margin=0.0) -> LocalValue:
        """The same chunked computation (same horizon as :meth:`update` would use, rear window
        included; chunks, constraint, held layer) on the whole table grid: the reference for the
        windows, and the ``on_overflow="full"`` fallback."""
        wall0 = time.perf_counter()
        obstacle, e0, H, report, _, slots = self._prepare(obstacle, slot_pose, t0, e0, members, image_weight,
                                                          image_margin)
        H_rear, _ = self._rear_window(obstacle, e0, float(t0), slots, report)
        H = H if H_rear is None else H_rear
        return self._march("full", obstacle, slots, float(t0), H, report, wall0, float(image_weight),
                           float(image_margin))

    def window_of(self, lv: LocalValue) -> np.ndarray:
        """``lv.values`` restricted to this updater's window (for comparing a full re-solve)."""
        if lv.grid == self.sub_grid:
            return lv.values
        return lv.values[(slice(None),) + self.window]
