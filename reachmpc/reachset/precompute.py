"""``reachmpc precompute``: the offline half of the reach-set MPC (seed sec. 2.4, eqs. 2.7-2.8).

One batch job builds a table folder (:mod:`reachmpc.reachset.tables`) holding

1. the value function ``V`` of the slot-frame problem (:mod:`reachmpc.reachset.problems`), solved with the
   HJB solver (:mod:`reachmpc.hjb`) by marching the discounted equation ``lam V = H(e, grad V)``
   backward from ``V = 0`` in **chunks** of a fixed solver time until the chunk residual
   ``max |V_end - V_start| / chunk_time`` falls below ``converge_tol``; plus its central-difference
   gradient and the pointwise optimal control ``argmin_w [grad V . f + l]`` on the grid;
2. the one-step reach sets of the full model (2.1) on a grid of initial velocities
   (:mod:`reachmpc.reachset.reach_sets`), as candidate endpoints and convex polytopes;
3. level-set reach sets (HJB forward mode) for a few velocity cells, compared with the polytopes.

Checkpoints hold ``V`` after a whole number of chunks; each chunk is one solver call over the same
time interval with the same (CFL) step count, so a resumed run repeats exactly the computation of
an uninterrupted one and gives bit-identical arrays. The table is written to a temporary folder
next to the target and renamed into place.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import resource
import sys
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Optional

import numpy as np

from reachmpc import __version__ as _version
from reachmpc.mission.config import ConfigError, as_dict, build, check, read_toml

Range = tuple[float, float, int]


def _check_range(r, name, periodic=False):
    if r is None:
        return
    lo, hi, n = r
    check(hi > lo, name, f"needs hi > lo, got [{lo}, {hi}]")
    check(n >= 3, name, f"needs at least 3 nodes, got {n}")


@dataclass(frozen=True)
class GridSection:
    """Slot-frame grid: ``[lo, hi, n]`` per axis; ``e_psi`` is periodic on ``[-pi, pi)`` (n nodes)."""

    e_along: Range = (-20.0, 20.0, 81)
    e_cross: Range = (-20.0, 20.0, 81)
    e_psi: int = 48
    u: Optional[Range] = None  # full6 only
    v: Optional[Range] = None
    r: Optional[Range] = None  # full6 and yaw4

    def __post_init__(self):
        for name in ("e_along", "e_cross", "u", "v", "r"):
            _check_range(getattr(self, name), name)
        check(self.e_psi >= 4, "e_psi", f"needs at least 4 nodes, got {self.e_psi}")


@dataclass(frozen=True)
class SolverSection:
    """HJB solver settings and the stopping rule (seed eq. 2.8, discounted, stationary)."""

    scheme: str = "eno2"
    rk_order: int = 2
    cfl: float = 0.75
    dtype: str = "float32"
    discount: Optional[float] = None  # 1/s; default 1 / (N_p T) of the scenario
    omega_max: Optional[float] = None  # rad/s; default: the scenario's largest slot turn rate
    chunk_time: float = 2.0  # s of solver time per chunk (the checkpoint granularity)
    converge_tol: float = 1e-3  # relative residual, see relative_residual()
    max_time: float = 400.0  # s: stop (unconverged) after this much solver time

    def __post_init__(self):
        check(self.scheme in ("upwind1", "eno2", "eno3", "weno5"), "scheme", "one of upwind1, eno2, eno3, weno5")
        check(self.rk_order in (1, 2, 3), "rk_order", "must be 1, 2 or 3")
        check(0 < self.cfl <= 1, "cfl", "must be in (0, 1]")
        check(self.dtype in ("float32", "float64"), "dtype", "must be 'float32' or 'float64'")
        check(self.discount is None or self.discount > 0, "discount", "must be > 0 1/s")
        check(self.omega_max is None or self.omega_max >= 0, "omega_max", "must be >= 0 rad/s")
        check(self.chunk_time > 0, "chunk_time", "must be > 0 s")
        check(self.converge_tol > 0, "converge_tol", "must be > 0")
        check(self.max_time >= self.chunk_time, "max_time", "must be >= chunk_time")


@dataclass(frozen=True)
class ReachSection:
    """Velocity grid of the one-step reach sets and the candidate control sequences (eq. 2.7)."""

    u0: Range = (0.2, 1.8, 9)
    v0: Range = (-0.3, 0.3, 5)
    r0: Range = (-0.5, 0.5, 9)
    segments: int = 2
    levels: int = 5
    # constant candidates at trim + (fine_tau_u x fine_tau_r) offsets (N, N m); see reachset.py
    fine_tau_u: tuple[float, ...] = tuple(round(0.3 * k, 1) for k in range(-10, 11))
    fine_tau_r: tuple[float, ...] = (-1.2, -0.6, -0.3, -0.1, 0.0, 0.1, 0.3, 0.6, 1.2)
    substeps: int = 0  # RK4 steps per segment; 0: segment length / scenario dt
    levelset_cells: tuple[tuple[float, float, float], ...] = ((1.0, 0.0, 0.0), (1.0, 0.0, 0.3))
    levelset_shape: tuple[int, int, int] = (41, 41, 41)

    def __post_init__(self):
        for name in ("u0", "v0", "r0"):
            _check_range(getattr(self, name), name)
        check(1 <= self.segments <= 4, "segments", "must be in 1..4 (levels^(2 segments) candidates)")
        check(2 <= self.levels <= 9, "levels", "must be in 2..9 (includes the box corners)")
        check(self.substeps >= 0, "substeps", "must be >= 0 (0 = from the scenario's dt)")
        check(all(n >= 9 for n in self.levelset_shape), "levelset_shape", "needs >= 9 nodes per axis")


@dataclass(frozen=True)
class JobSection:
    checkpoint_chunks: int = 25  # checkpoint after this many chunks ...
    checkpoint_seconds: float = 30.0  # ... or this many wall-clock seconds, whichever first

    def __post_init__(self):
        check(self.checkpoint_chunks >= 1, "checkpoint_chunks", "must be >= 1")
        check(self.checkpoint_seconds > 0, "checkpoint_seconds", "must be > 0 s")


@dataclass(frozen=True)
class PrecomputeConfig:
    """A precompute TOML (``precompute/*.toml``); see ``tables/README.md``."""

    name: str = "nauv3"
    scenario: str = "side_by_side"  # embedded scenario name or TOML path (relative to this file)
    problem: str = "kinematic3"
    grid: GridSection = field(default_factory=GridSection)
    solver: SolverSection = field(default_factory=SolverSection)
    reach: ReachSection = field(default_factory=ReachSection)
    job: JobSection = field(default_factory=JobSection)
    base_dir: str = ""  # set by the loader (folder of the TOML), for relative scenario paths

    def __post_init__(self):
        from reachmpc.reachset.problems import PROBLEMS

        check(self.problem in PROBLEMS, "problem", f"must be one of {list(PROBLEMS)}")
        if self.problem == "full6":
            for n in ("u", "v", "r"):
                check(getattr(self.grid, n) is not None, f"grid.{n}", "required for problem = 'full6'")
        if self.problem == "yaw4":
            check(self.grid.r is not None, "grid.r", "required for problem = 'yaw4'")

    def axis_ranges(self):
        g = self.grid
        from reachmpc.reachset.problems import AXIS_NAMES

        names = list(AXIS_NAMES[self.problem])
        out = []
        for n in names:
            out.append((n, (-math.pi, math.pi, g.e_psi), True) if n == "e_psi" else (n, getattr(g, n), False))
        return out

    def load_scenario(self):
        from reachmpc.mission.scenario import load_scenario, scenario_path

        p = Path(self.scenario)
        if p.suffix == ".toml":
            if not p.is_absolute() and self.base_dir:
                p = Path(self.base_dir) / p
            return load_scenario(p)
        return load_scenario(scenario_path(self.scenario))


def _set_dotted(data: dict, key: str, value):
    parts = key.split(".")
    d = data
    for k in parts[:-1]:
        d = d.setdefault(k, {})
        if not isinstance(d, dict):
            raise ConfigError(f"--set {key}: '{k}' is not a section")
    d[parts[-1]] = value


def parse_override(text: str):
    """``KEY=VALUE`` with a TOML value, e.g. ``grid.e_psi=24`` or ``grid.e_along=[-10,10,21]``."""
    import tomllib

    key, sep, val = text.partition("=")
    if not sep or not key.strip():
        raise ConfigError(f"--set {text!r}: use KEY=VALUE, e.g. grid.e_psi=24")
    try:
        value = tomllib.loads(f"v = {val.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = val.strip()  # a bare string
    return key.strip(), value


def load_config(path=None, overrides=None) -> PrecomputeConfig:
    """Read a precompute TOML (``None``: the built-in defaults) with dotted ``overrides``."""
    data = {} if path is None else read_toml(path)
    for key, value in (overrides.items() if isinstance(overrides, dict) else (overrides or [])):
        _set_dotted(data, key, value)
    if "base_dir" in data:
        raise ConfigError("base_dir: set by reachmpc, not a config key")
    data["base_dir"] = str(Path(path).resolve().parent) if path is not None else ""
    return build(PrecomputeConfig, data)


# ------------------------------------------------------------------------------ the job
@dataclass
class Setup:
    """Derived objects of one job (scenario, problem, grid, dynamics, digest)."""

    cfg: PrecomputeConfig
    scenario: object
    problem: object
    grid: object
    dynamics: object
    settings: object
    discount: float
    digest: str


def make_setup(cfg: PrecomputeConfig) -> Setup:
    from reachmpc import hjb
    from reachmpc.reachset.problems import make_problem, scenario_turn_rate

    sc = cfg.load_scenario()
    if any(c != 0 for c in sc.current):
        raise ConfigError("scenario.current: the slot-frame tables assume no water current (set current = [0, 0])")
    omega = cfg.solver.omega_max if cfg.solver.omega_max is not None else scenario_turn_rate(sc)
    try:
        problem = make_problem(cfg.problem, sc, omega)
    except ValueError as exc:
        raise ConfigError(f"problem: {exc}") from None
    ranges = cfg.axis_ranges()
    lo = [r[1][0] for r in ranges]
    hi = [r[1][1] for r in ranges]
    shape = [r[1][2] for r in ranges]
    grid = hjb.Grid.from_bounds(lo, hi, shape, periodic=[i for i, r in enumerate(ranges) if r[2]])
    s = cfg.solver
    settings = hjb.SolverSettings(scheme=s.scheme, rk_order=s.rk_order, cfl=s.cfl, dtype=s.dtype)
    discount = s.discount if s.discount is not None else 1.0 / (sc.mpc.horizon * sc.mpc.T)
    blob = json.dumps({"cfg": as_dict(replace(cfg, base_dir="", job=JobSection())), "scenario": as_dict(sc)},
                      sort_keys=True, default=str)
    digest = hashlib.sha256(blob.encode()).hexdigest()
    return Setup(cfg, sc, problem, grid, problem.hjb_dynamics(), settings, float(discount), digest)


def checkpoint_path(out) -> Path:
    out = Path(out)
    return out.parent / f"{out.name}.checkpoint.npz"


def _save_checkpoint(path: Path, V, chunks: int, steps: int, residuals, digest: str):
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "wb") as fh:
        np.savez(fh, V=np.asarray(V), chunks=chunks, steps=steps, residuals=np.asarray(residuals, float),
                 digest=np.array(digest))
    os.replace(tmp, path)


def _load_checkpoint(path: Path, digest: str, shape):
    try:
        with np.load(path) as z:
            data = {k: z[k] for k in z.files}
    except Exception as exc:  # truncated / not an npz
        raise ConfigError(f"{path}: unreadable checkpoint ({exc.__class__.__name__}); delete it and "
                          "run without --resume") from None
    if str(data["digest"]) != digest:
        raise ConfigError(f"{path}: checkpoint was made with a different config or scenario; "
                          "run without --resume to start over")
    if tuple(data["V"].shape) != tuple(shape):
        raise ConfigError(f"{path}: checkpoint grid {data['V'].shape} differs from {tuple(shape)}; "
                          "run without --resume")
    return data["V"], int(data["chunks"]), int(data["steps"]), list(data["residuals"])


def relative_residual(V_old, V_new, chunk_time: float, discount: float) -> float:
    """``max |V_new - V_old| / (chunk_time * discount * max |V_new|)``.

    The largest ``|dV/dt|`` over a chunk (the stationary equation's residual ``|H - lam V|``)
    relative to ``lam max V``, the size of the terms it balances; dimensionless.
    """
    d = float(np.max(np.abs(np.asarray(V_new, np.float64) - np.asarray(V_old, np.float64))))
    scale = chunk_time * discount * max(float(np.max(np.abs(V_new))), 1e-12)
    return d / scale


class Interrupted(Exception):
    """Raised by the ``max_chunks`` hook after checkpointing (simulates a kill, for tests)."""


def solve_value(setup: Setup, out, resume=False, max_chunks=None, progress=True, log=print):
    """March (2.8) in chunks with checkpoints; returns ``(V, info)``.

    ``max_chunks``: stop with :class:`Interrupted` after that many chunks of *this* call,
    right after a checkpoint (a deterministic stand-in for a kill in tests).
    """
    from tqdm import tqdm

    from reachmpc import hjb

    s = setup.cfg.solver
    ck = checkpoint_path(out)
    V = np.zeros(setup.grid.shape, dtype=setup.settings.dtype)
    chunks = steps = 0
    residuals: list = []
    if resume and ck.is_file():
        V, chunks, steps, residuals = _load_checkpoint(ck, setup.digest, setup.grid.shape)
        log(f"resuming from {ck}: {chunks} chunks done, t = {chunks * s.chunk_time:g} s")
    elif resume:
        log(f"no checkpoint at {ck}: starting from V = 0")
    max_total = int(math.ceil(s.max_time / s.chunk_time - 1e-9))
    converged = bool(residuals) and residuals[-1] < s.converge_tol
    bar = tqdm(total=max_total, initial=chunks, disable=not progress, unit="chunk", desc="HJB solve",
               file=sys.stderr, dynamic_ncols=True)
    t_wall = last_ck = time.perf_counter()
    since_ck, this_call, dt = 0, 0, float("nan")
    try:
        while not converged and chunks < max_total:
            sol = hjb.solve(setup.grid, setup.dynamics, V, [0.0, -s.chunk_time], settings=setup.settings,
                            discount=setup.discount)
            Vn = np.asarray(sol.final)
            res = relative_residual(V, Vn, s.chunk_time, setup.discount)
            if not np.all(np.isfinite(Vn)):
                raise RuntimeError("HJB solve produced NaN/inf: reduce solver.cfl or refine the grid")
            V, chunks, steps, dt = Vn, chunks + 1, steps + sol.steps, sol.dt
            residuals.append(res)
            converged = res < s.converge_tol
            this_call, since_ck = this_call + 1, since_ck + 1
            if len(residuals) >= 3 and residuals[-1] > 0 and residuals[-3] > residuals[-1]:
                rate = math.log(residuals[-3] / residuals[-1]) / 2.0  # per chunk
                est = chunks + math.ceil(math.log(max(res / s.converge_tol, 1.0)) / rate)
                bar.total = max(chunks, min(max_total, est))
            bar.set_postfix(residual=f"{res:.3g}", refresh=False)
            bar.update(1)
            now = time.perf_counter()
            stop = max_chunks is not None and this_call >= max_chunks
            if (since_ck >= setup.cfg.job.checkpoint_chunks or now - last_ck >= setup.cfg.job.checkpoint_seconds
                    or stop) and not converged:
                _save_checkpoint(ck, V, chunks, steps, residuals, setup.digest)
                since_ck, last_ck = 0, now
            if stop and not converged:
                raise Interrupted(f"stopped after {this_call} chunks (checkpoint {ck})")
    finally:
        bar.close()
    info = {"chunks": chunks, "steps": steps, "solver_time_s": chunks * s.chunk_time, "dt": dt,
            "residual": residuals[-1] if residuals else float("nan"), "residuals": residuals,
            "converged": converged, "wall_s_this_run": time.perf_counter() - t_wall}
    return V, info


def control_tables(setup: Setup, V):
    """Central-difference ``grad V`` and the pointwise optimal control on the grid."""
    from reachmpc import hjb

    V64 = np.asarray(V, dtype=np.float64)
    grad = setup.grid.gradient(V64, xp=np)
    states = setup.grid.states(np)
    u, _ = hjb.optimal_control(setup.grid, setup.dynamics, V64, states, grad=grad)
    return grad.astype(V.dtype), np.asarray(u, dtype=np.float64)


def reach_tables(setup: Setup, progress=True):
    from tqdm import tqdm

    from reachmpc.reachset.reach_sets import compute_reach_sets

    r, sc = setup.cfg.reach, setup.scenario
    Delta = sc.mpc.T
    sub = r.substeps or max(1, int(round(Delta / r.segments / sc.dt)))
    axes = tuple(np.linspace(*getattr(r, n)) for n in ("u0", "v0", "r0"))
    n = int(np.prod([len(a) for a in axes]))
    with tqdm(total=n, disable=not progress, desc="reach hulls", unit="cell", file=sys.stderr) as bar:
        rs = compute_reach_sets(sc.params, axes, setup.problem.tau_trim, sc.cost.R, Delta, sub,
                                r.segments, r.levels, progress=bar.update,
                                fine_u=r.fine_tau_u, fine_r=r.fine_tau_r)
    return rs, {"Delta": Delta, "segments": r.segments, "levels": r.levels, "substeps_per_segment": sub,
                "fine_tau_u": list(r.fine_tau_u), "fine_tau_r": list(r.fine_tau_r),
                "candidates": int(rs.controls.shape[0]), "cells": n}


def levelset_tables(setup: Setup, rs):
    """Forward level-set reach sets for ``reach.levelset_cells``, compared with the polytopes."""
    from reachmpc.reachset.reach_sets import compare_levelset, levelset_reach

    r = setup.cfg.reach
    arrays, axes, report = {}, {}, []
    for k, vel in enumerate(r.levelset_cells):
        cell = tuple(int(np.argmin(np.abs(a - v))) for a, v in zip(rs.axes, vel))
        ends = rs.endpoints[cell][:, :3]
        lo = np.minimum(ends.min(0), 0.0)
        hi = np.maximum(ends.max(0), 0.0)
        pad = 0.25 * (hi - lo) + np.array([0.02, 0.02, 0.02])
        grid, phi, rad = levelset_reach(rs.vel_lo[cell], rs.vel_hi[cell], lo - pad, hi + pad,
                                        r.levelset_shape, setup.scenario.mpc.T)
        cmp = compare_levelset(rs.hull(cell), rs.endpoints[cell], grid, phi)
        names = (f"ls{k}_x", f"ls{k}_y", f"ls{k}_psi")
        for n, c, u in zip(names, grid.coordinate_vectors, ("m", "m", "rad")):
            axes[n] = c, u
        arrays[f"levelset/phi{k}"] = (phi, names)
        report.append({"cell_index": list(cell), "velocity": [float(a[i]) for a, i in zip(rs.axes, cell)],
                       "initial_set_semi_axes": rad.tolist(), **cmp})
    return arrays, axes, report


def run_precompute(cfg: PrecomputeConfig, out, *, resume=False, max_chunks=None, progress=True,
                   command=None, log=print) -> dict:
    """The whole batch job; returns the summary dict (also stored in the manifest)."""
    from reachmpc.reachset.problems import AXIS_NAMES, AXIS_UNITS, CONTROL_NAMES, CONTROL_UNITS
    from reachmpc.reachset.tables import Axis, Labeled, save_table

    t0 = time.perf_counter()
    out = Path(out)
    setup = make_setup(cfg)
    pr, g = setup.problem, setup.grid
    log(f"precompute '{cfg.name}': {cfg.problem}, grid {'x'.join(map(str, g.shape))} = {g.size:,} points, "
        f"discount {setup.discount:g} 1/s, omega_max {pr.omega_max:.4f} rad/s")
    rs, reach_info = reach_tables(setup, progress)
    t_reach = time.perf_counter() - t0
    V, info = solve_value(setup, out, resume=resume, max_chunks=max_chunks, progress=progress, log=log)
    t1 = time.perf_counter()
    grad, u_opt = control_tables(setup, V)
    ls_arrays, ls_axes, ls_report = levelset_tables(setup, rs) if cfg.reach.levelset_cells else ({}, {}, [])
    t_ls = time.perf_counter() - t1

    names, units = AXIS_NAMES[cfg.problem], AXIS_UNITS[cfg.problem]
    axes = {n: Axis(n, u, c, per, 2 * math.pi if per else 0.0)
            for n, u, c, per in zip(names, units, g.coordinate_vectors, g.periodic)}
    for n, u, c in zip(("u0", "v0", "r0"), ("m/s", "m/s", "rad/s"), rs.axes):
        axes[n] = Axis(n, u, c)
    for n, (c, u) in ls_axes.items():
        axes[n] = Axis(n, u, c)
    cell = ("u0", "v0", "r0")
    arrays = {
        "value/V": Labeled(V, names, "cost", "discounted cost-to-go V(e) of (2.8), slot frame"),
        "value/grad_V": Labeled(grad, names + ("component",), "cost per axis unit",
                                "central-difference gradient of V; last axis follows the grid axes"),
        "value/u_opt": Labeled(u_opt, names + ("control",), ",".join(CONTROL_UNITS[cfg.problem]),
                               "pointwise argmin_w [grad V . f + l]: " + ", ".join(CONTROL_NAMES[cfg.problem])),
        "reach/endpoints": Labeled(rs.endpoints, cell + ("candidate", "state"), "m,m,rad,m/s,m/s,rad/s",
                                   "state at Delta of each candidate from pose (0,0,0), body frame at t"),
        "reach/controls": Labeled(rs.controls, ("candidate", "segment", "input"), "N,N m",
                                  "piecewise-constant tau of each candidate, equal segments over Delta"),
        "reach/effort": Labeled(rs.effort, ("candidate",), "cost",
                                "int (tau - tau_trim)' R (tau - tau_trim) dt over Delta (same for all cells)"),
        "reach/vel_lo": Labeled(rs.vel_lo, cell + ("velocity",), "m/s,m/s,rad/s", "min (u,v,r) along candidates"),
        "reach/vel_hi": Labeled(rs.vel_hi, cell + ("velocity",), "m/s,m/s,rad/s", "max (u,v,r) along candidates"),
        "reach/hull_A": Labeled(rs.hull_A, cell + ("facet", "xyz"), "1",
                                "unit facet normals in (x, y, psi); padding rows are 0"),
        "reach/hull_b": Labeled(rs.hull_b, cell + ("facet",), "m or rad", "A z <= b; padding 0"),
        "reach/hull_nfacets": Labeled(rs.hull_nfacets, cell, "1", "valid facet rows per cell"),
        "reach/hull_vertices": Labeled(rs.hull_vertices, cell + ("vertex",), "1",
                                       "candidate indices of hull vertices; padding -1"),
        "reach/hull_nvertices": Labeled(rs.hull_nvertices, cell, "1", "valid vertex entries per cell"),
    }
    for key, (phi, dims) in ls_arrays.items():
        arrays[key] = Labeled(phi, dims, "m (approx.)", "level set: {phi <= 0} is the reach set at Delta")
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    summary = {
        "grid_shape": list(g.shape), "grid_points": g.size, "chunks": info["chunks"], "steps": info["steps"],
        "residual": info["residual"], "converged": info["converged"],
        "solver_time_s": info["solver_time_s"], "dt": info["dt"],
        "wall_s": {"reach": t_reach, "value_this_run": info["wall_s_this_run"], "tables_and_levelset": t_ls,
                   "total_this_run": time.perf_counter() - t0},
        "peak_rss_mb": peak_mb,
        "point_updates_per_s": (g.size * (info["steps"]) / info["wall_s_this_run"]) if not resume and
        info["wall_s_this_run"] > 0 else None,
    }
    sc = setup.scenario
    manifest = {
        "reachmpc_version": _version,
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "command": command or f"reachmpc precompute CONFIG.toml --out {out}",
        "config": as_dict(replace(cfg, base_dir="")),
        "config_digest": setup.digest,
        "scenario": {"name": sc.name, "Q": list(sc.cost.Q), "R": list(sc.cost.R), "T": sc.mpc.T,
                     "horizon": sc.mpc.horizon, "U_s": pr.U_s, "vehicle": sc.vehicle.name},
        "model_params": sc.params.as_dict(),
        "problem": {"kind": cfg.problem, "axes": list(names), "units": list(units),
                    "controls": list(CONTROL_NAMES[cfg.problem]), "control_units": list(CONTROL_UNITS[cfg.problem]),
                    "control_lb": list(pr.u_lb), "control_ub": list(pr.u_ub), "control_weights": list(pr.R),
                    "Q": list(pr.Q), "heading_cost": "Q_psi * 2 (1 - cos e_psi)", "omega_max": pr.omega_max,
                    "discount": setup.discount, "tau_trim": list(pr.tau_trim),
                    "value_definition": "V(e) = min_w max_omega int_0^inf exp(-discount t) l dt"},
        "scheme": {"spatial": cfg.solver.scheme, "rk_order": cfg.solver.rk_order, "cfl": cfg.solver.cfl,
                   "hamiltonian": "local_lf", "dtype": cfg.solver.dtype, "chunk_time_s": cfg.solver.chunk_time,
                   "converge_tol": cfg.solver.converge_tol, "residual": info["residual"],
                   "residual_definition": "max |V(chunk end) - V(chunk start)| / (chunk_time * discount * max |V|)",
                   "converged": info["converged"]},
        "reach": {**reach_info, "levelset_comparison": ls_report},
        "summary": summary,
    }
    save_table(out, manifest, arrays, axes)
    ck = checkpoint_path(out)
    if ck.exists():
        ck.unlink()
    return summary


def format_summary(s: dict, out) -> str:
    w = s["wall_s"]
    return "\n".join([
        f"wrote {out}",
        f"  grid        {'x'.join(map(str, s['grid_shape']))} = {s['grid_points']:,} points",
        f"  solve       {s['chunks']} chunks, {s['steps']} steps (dt {s['dt']:.4g} s), "
        f"residual {s['residual']:.3g} ({'converged' if s['converged'] else 'NOT converged'})",
        f"  time        reach {w['reach']:.1f} s, value {w['value_this_run']:.1f} s, "
        f"tables+levelset {w['tables_and_levelset']:.1f} s, total {w['total_this_run']:.1f} s",
        f"  peak memory {s['peak_rss_mb']:.0f} MB (ru_maxrss)",
    ])


def cmd_precompute(args) -> int:
    """CLI entry (``reachmpc precompute``)."""
    overrides = [parse_override(t) for t in (args.set or [])]
    cfg = load_config(args.config, overrides)
    cmd = f"reachmpc precompute {args.config} --out {args.out}" + "".join(f" --set {t}" for t in (args.set or []))
    try:
        summary = run_precompute(cfg, args.out, resume=args.resume, max_chunks=args.max_chunks,
                                 progress=not args.quiet, command=cmd)
    except Interrupted as exc:
        print(f"reachmpc: {exc}; continue with --resume", file=sys.stderr)
        return 3
    print(format_summary(summary, args.out))
    return 0


def add_parser(sub):
    """Register ``precompute`` on the CLI's subparsers."""
    p = sub.add_parser(
        "precompute",
        help="offline tables for the reach-set MPC: value function (HJB) and one-step reach sets",
        description="Solve the slot-frame HJB value function and the one-step reach sets of the NAUV "
                    "(seed sec. 2.4) and write a verified table folder (tables/README.md).",
    )
    p.add_argument("config", help="precompute TOML, e.g. precompute/default.toml")
    p.add_argument("--out", required=True, help="table folder to write, e.g. tables/default (replaced atomically)")
    p.add_argument("--resume", action="store_true",
                   help="continue from OUT.checkpoint.npz of an interrupted run (bit-identical result)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a config value (TOML syntax), e.g. --set grid.e_psi=24 "
                        "--set 'grid.e_along=[-10,10,21]'; repeatable")
    p.add_argument("--max-chunks", type=int, default=None, metavar="N",
                   help="stop after N solver chunks of this run, right after a checkpoint (exit 3; for testing --resume)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_precompute)
    return p


def ensure_table(cfg: PrecomputeConfig, out, *, progress=True, log=print) -> tuple[Path, bool]:
    """Reuse the table at ``out`` if it verifies and was built from ``cfg``; else precompute it.

    Returns ``(folder, reused)``. A corrupted, truncated or stale table (other config digest or
    schema) is rebuilt, never silently used.
    """
    from reachmpc.reachset.tables import TableError, verify_table

    out = Path(out)
    digest = make_setup(cfg).digest
    if out.exists():
        try:
            m = verify_table(out)
            if m.get("config_digest") == digest:
                return out, True
            log(f"{out}: built from another config; recomputing")
        except TableError as exc:
            log(f"{exc}; recomputing")
    run_precompute(cfg, out, progress=progress, log=log)
    return out, False
