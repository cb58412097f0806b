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
next to the target and renamed into place. The TOML schema is :mod:`reachmpc.reachset.job_config`,
the command line :mod:`reachmpc.reachset.precompute_cli`; the table contract the job fills is
:class:`reachmpc.reachset.spec.TableSpec` (manifest key ``"spec"``).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import resource
import sys
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from reachmpc import __version__ as _version
from reachmpc.mission.config import ConfigError, as_dict
from reachmpc.reachset.job_config import JobSection, PrecomputeConfig, load_config  # noqa: F401 (older callers)
from reachmpc.reachset.spec import AxisSpec, SchemeSpec, TableSpec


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
    spec: TableSpec
    #: the grid the value is solved on: ``grid`` (the table's, ``spec.grid()``) with the ghost cells of
    #: ``[solver] boundary`` (:func:`solver_grid`); None: ``grid`` itself
    solve_grid: object = None

    @property
    def hjb_grid(self):
        return self.grid if self.solve_grid is None else self.solve_grid


def make_spec(cfg: PrecomputeConfig, sc, problem, settings, discount: float, digest: str) -> TableSpec:
    """The :class:`TableSpec` of the job ``cfg`` on scenario ``sc`` (the table contract)."""
    axes = tuple(AxisSpec(name, a.units, float(r[0]), float(r[1]), int(r[2]), bool(per), float(a.period))
                 for name, r, per, a in cfg.axis_ranges())
    return TableSpec(
        problem_name=problem.name, axes=axes, state_columns=tuple(problem.state_columns), U_s=float(problem.U_s),
        discount=float(discount), Delta=float(sc.mpc.T), T=float(sc.mpc.T), N_p=int(sc.mpc.horizon),
        vehicle=sc.params.name, vehicle_params=sc.params.as_dict(),
        Q=tuple(float(q) for q in sc.cost.Q), R=tuple(float(r) for r in sc.cost.R),
        control_names=tuple(problem.control_names), control_units=tuple(problem.control_units),
        control_lb=tuple(float(v) for v in problem.u_lb), control_ub=tuple(float(v) for v in problem.u_ub),
        control_weights=tuple(float(v) for v in problem.R), tau_trim=tuple(float(v) for v in problem.tau_trim),
        omega_max=float(problem.omega_max), current=tuple(float(c) for c in sc.current),
        scheme=SchemeSpec.from_settings(settings), velocity_consistency=bool(problem.velocity_consistency),
        config_digest=digest, scenario=sc.name, horizon=cfg.solver.horizon)


def config_digest(cfg: PrecomputeConfig, sc=None) -> str:
    """The digest a table's manifest records of the config it was built from (and of the scenario
    it names, ``sc``: loaded from ``cfg`` when not given; the ``[job]`` section and the config's
    folder left out). :meth:`Setup.digest`; computed alone, without the problem, grid or JAX, to
    check whether a table can be reused (:func:`ensure_table`)."""
    sc = cfg.load_scenario() if sc is None else sc
    blob = json.dumps({"cfg": as_dict(replace(cfg, base_dir="", job=JobSection())), "scenario": as_dict(sc)},
                      sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()


def make_setup(cfg: PrecomputeConfig) -> Setup:
    from reachmpc.reachset.problems import scenario_turn_rate

    sc = cfg.load_scenario()
    if any(c != 0 for c in sc.current):
        raise ConfigError("scenario.current: the slot-frame tables assume no water current (set current = [0, 0])")
    omega = cfg.solver.omega_max if cfg.solver.omega_max is not None else scenario_turn_rate(sc)
    try:
        problem = cfg.problem_class().from_scenario(sc, omega, U_s=cfg.solver.speed)
    except ValueError as exc:
        raise ConfigError(f"problem: {exc}") from None
    s = cfg.solver
    settings = cfg.settings()
    # the default discount 1 / (N_p T) of the stationary value; a finite-horizon table (solver.horizon,
    # design 7.3) is undiscounted unless told otherwise, like the LQ MPC's cost
    discount = s.discount if s.discount is not None else (0.0 if s.horizon is not None else 1.0 / (sc.mpc.horizon * sc.mpc.T))
    digest = config_digest(cfg, sc)
    spec = make_spec(cfg, sc, problem, settings, float(discount), digest)
    grid = spec.grid()
    return Setup(cfg, sc, problem, grid, problem.hjb_dynamics(), settings, float(discount), digest, spec,
                 solver_grid(grid, problem, float(discount), s.boundary))


def solver_grid(grid, problem, discount: float, boundary):
    """The grid the value is solved on: ``grid`` with the ghost cells of ``[solver] boundary``.

    ``None`` / ``"linear"``: linear extrapolation of V (the tables built before the key existed).
    ``"riccati"``: every non-periodic end continues V with the shape of ``x'Px``, ``P`` the
    discounted Riccati solution of the problem linearised at its equilibrium
    (:func:`reachmpc.reachset.lqr_core.problem_core`), i.e. ``V - x'Px`` is held constant across
    the end (:class:`reachmpc.hjb.BoundaryCondition` ``QUADRATIC``; why: docs/design.md 8.7).
    """
    if boundary in (None, "linear"):
        return grid
    from reachmpc import hjb
    from reachmpc.reachset.lqr_core import _equilibrium, problem_core

    try:
        P = problem_core(problem, discount)
    except ValueError as exc:
        raise ConfigError(f"solver.boundary: 'riccati' needs the linearised problem's Riccati solution ({exc}); "
                          "use boundary = 'linear'") from None
    return hjb.Grid.from_bounds(grid.lo, grid.hi, grid.shape, periodic=[i for i, p in enumerate(grid.periodic) if p],
                                boundary="quadratic", far_field=(P, _equilibrium(problem)))


def checkpoint_path(out) -> Path:
    out = Path(out)
    return out.parent / f"{out.name}.checkpoint.npz"


def _save_checkpoint(path: Path, V, chunks: int, steps: int, residuals, digest: str, wall_s: float = 0.0):
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "wb") as fh:
        np.savez(fh, V=np.asarray(V), chunks=chunks, steps=steps, residuals=np.asarray(residuals, float),
                 digest=np.array(digest), wall_s=float(wall_s))
    os.replace(tmp, path)


def shard_checkpoint_path(out) -> Path:
    """The checkpoint of a solve on several devices (``[job] devices > 1``): a folder with one
    ``.npy`` file per shard of V (its block of axis-0 rows) and ``meta.json`` (issue 15 item 3)."""
    out = Path(out)
    return out.parent / f"{out.name}.checkpoint.shards"


def _save_shard_checkpoint(path: Path, V, chunks: int, steps: int, residuals, digest: str, wall_s: float = 0.0,
                           rows=None):
    """Write each device's block of the sharded ``V`` (a ``jax.Array``) to its own file, from that
    device's buffer (``addressable_shards``): no process assembles the whole V for a checkpoint. The
    folder is written beside the old one and swapped in (the old one kept until the new is complete)."""
    shape = tuple(int(n) for n in V.shape[1:])
    shape = (int(rows if rows is not None else V.shape[0]),) + shape  # the grid's rows (blocks may be padded)
    tmp = path.with_name(f".{path.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    shards = []
    for sh in V.addressable_shards:
        if sh.replica_id != 0:  # a replicated block is written once
            continue
        index = [[0 if sl.start is None else int(sl.start), n if sl.stop is None else int(sl.stop)]
                 for sl, n in zip(sh.index, V.shape)]
        a, b = index[0][0], min(index[0][1], shape[0])  # padding rows past the grid are not stored
        if b <= a:
            continue
        index[0] = [a, b]
        name = f"shard_{len(shards)}.npy"
        np.save(tmp / name, np.asarray(sh.data)[: b - a])
        shards.append({"file": name, "index": index})
    meta = {"shape": list(shape), "dtype": str(V.dtype), "shards": shards, "chunks": int(chunks),
            "steps": int(steps), "residuals": [float(r) for r in residuals], "digest": digest, "wall_s": float(wall_s)}
    (tmp / "meta.json").write_text(json.dumps(meta))
    old = path.with_name(f".{path.name}.old")
    shutil.rmtree(old, ignore_errors=True)
    if path.exists():
        os.replace(path, old)
    os.replace(tmp, path)
    shutil.rmtree(old, ignore_errors=True)


def _load_shard_checkpoint(path: Path, digest: str, shape):
    """The V of a shard checkpoint as one array (the blocks placed at their rows), with the same
    checks and return value as :func:`_load_checkpoint`."""
    try:
        meta = json.loads((path / "meta.json").read_text())
        V = np.empty(meta["shape"], dtype=meta["dtype"])
        covered = np.zeros(meta["shape"][0], bool)
        for sh in meta["shards"]:
            sl = tuple(slice(a, b) for a, b in sh["index"])
            V[sl] = np.load(path / sh["file"])
            covered[sl[0]] = True
    except Exception as exc:  # missing or truncated files
        raise ConfigError(f"{path}: unreadable checkpoint ({exc.__class__.__name__}); delete it and "
                          "run without --resume") from None
    if meta["digest"] != digest:
        raise ConfigError(f"{path}: checkpoint was made with a different config or scenario; "
                          "run without --resume to start over")
    if tuple(V.shape) != tuple(shape) or not covered.all():
        raise ConfigError(f"{path}: checkpoint grid {V.shape} (rows covered: {int(covered.sum())}) differs from "
                          f"{tuple(shape)}; run without --resume")
    return V, int(meta["chunks"]), int(meta["steps"]), list(meta["residuals"]), float(meta["wall_s"])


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
    # wall_s: value-solve seconds of the runs before (absent in checkpoints of older versions)
    return (data["V"], int(data["chunks"]), int(data["steps"]), list(data["residuals"]),
            float(data["wall_s"]) if "wall_s" in data else 0.0)


def _device_residual(V_old, V_new, chunk_time: float, discount: float):
    """:func:`relative_residual` and the finiteness check of a sharded ``V_new``, reduced on the
    devices (only scalars reach the host)."""
    import jax.numpy as jnp

    d = float(jnp.max(jnp.abs(V_new - V_old)))
    scale = chunk_time * discount * max(float(jnp.max(jnp.abs(V_new))), 1e-12)
    return d / scale, bool(jnp.all(jnp.isfinite(V_new)))


def relative_residual(V_old, V_new, chunk_time: float, discount: float) -> float:
    """``max |V_new - V_old| / (chunk_time * discount * max |V_new|)``.

    The largest ``|dV/dt|`` over a chunk (the stationary equation's residual ``|H - lam V|``)
    relative to ``lam max V``, the size of the terms it balances; dimensionless.
    """
    d = float(np.max(np.abs(np.asarray(V_new, np.float64) - np.asarray(V_old, np.float64))))
    scale = chunk_time * discount * max(float(np.max(np.abs(V_new))), 1e-12)
    return d / scale


#: grid-point updates per second of one RK2 + ENO2 step by number of axes, measured with
#: benchmarks/precompute_scaling.py on the 2-core dev box (docs/design.md sec. 8.5), rounded down
UPDATES_PER_S = {1: 2e7, 2: 2e7, 3: 1.5e7, 4: 5e6, 5: 5e6, 6: 5e6}  # 5-6 axes: since issue 15 item 1
#: a job whose worst case (solver.max_time reached) exceeds either limit needs ``force=True``
MAX_STEPS = 200_000
MAX_WALL_S = 6 * 3600.0


def estimate_cost(setup: Setup) -> dict:
    """The CFL step, step count and wall time of the value solve, before it starts.

    The step is the solver's own ``dt = cfl / (max_x sum_i alpha_i(x) / dx_i + discount)``
    (:func:`reachmpc.hjb.solver.tabulate`), each chunk ``ceil(chunk_time / dt)`` steps; the worst
    case runs ``ceil(max_time / chunk_time)`` chunks. Wall time from :data:`UPDATES_PER_S`.
    """
    import jax.numpy as jnp

    from reachmpc.hjb.solver import tabulate

    s = setup.cfg.solver
    _, _, bound = tabulate(setup.hjb_grid, setup.dynamics, setup.settings, jnp.float64 if setup.settings.dtype ==
                           "float64" else jnp.float32)
    rate = float(bound) + setup.discount
    dt = setup.settings.cfl / rate if rate > 0 and math.isfinite(rate) else (0.0 if rate > 0 else math.inf)
    chunks = int(math.ceil(_stop_time(s) / s.chunk_time - 1e-9))
    per_chunk = max(1, math.ceil(s.chunk_time / dt)) if dt > 0 and math.isfinite(dt) else (1 if dt else math.inf)
    steps = chunks * per_chunk
    upd = UPDATES_PER_S.get(setup.grid.ndim, 1e6)
    return {"dt": dt, "steps_per_chunk": per_chunk, "max_chunks": chunks, "max_steps": steps,
            "max_wall_s": steps * setup.grid.size / upd, "points": int(setup.grid.size)}


def _fmt_s(x: float) -> str:
    if not math.isfinite(x):
        return "forever"
    return f"{x:.0f} s" if x < 3600 else f"{x / 3600:.1f} h"


def check_cost(est: dict, force: bool):
    """Refuse a job whose worst case exceeds :data:`MAX_STEPS` or :data:`MAX_WALL_S` unless forced."""
    if force or (est["max_steps"] <= MAX_STEPS and est["max_wall_s"] <= MAX_WALL_S):
        return
    raise ConfigError(
        f"solver: CFL step {est['dt']:.3g} s gives up to {est['max_steps']:,.0f} steps on {est['points']:,} points "
        f"(about {_fmt_s(est['max_wall_s'])} on 2 cores), beyond the limit of {MAX_STEPS:,} steps / "
        f"{_fmt_s(MAX_WALL_S)}; lower solver.omega_max, coarsen the grid or shorten solver.max_time, "
        "or pass --force")


def _stop_time(s) -> float:
    """Solver time of the march: the finite ``horizon`` exactly, else at most ``max_time``."""
    return float(s.horizon) if s.horizon is not None else float(s.max_time)


class Interrupted(Exception):
    """Raised by the ``max_chunks`` hook after checkpointing (simulates a kill, for tests)."""


def solve_value(setup: Setup, out, resume=False, max_chunks=None, progress=True, log=print, estimate=None):
    """March (2.8) in chunks with checkpoints; returns ``(V, info)``.

    ``max_chunks``: stop with :class:`Interrupted` after that many chunks of *this* call,
    right after a checkpoint (a deterministic stand-in for a kill in tests).
    """
    from tqdm import tqdm

    from reachmpc import hjb

    s = setup.cfg.solver
    # several devices: V stays a sharded jax.Array between chunks, the residual is reduced on the
    # devices and each checkpoint is written shard by shard (issue 15 item 3); one gather at the end
    # for the table
    sharded = setup.settings.devices > 1
    ck = shard_checkpoint_path(out) if sharded else checkpoint_path(out)
    V = np.zeros(setup.grid.shape, dtype=setup.settings.dtype)
    chunks = steps = 0
    residuals: list = []
    wall_before = 0.0  # value-solve wall seconds of earlier (interrupted) runs, from the checkpoint
    if resume and ck.exists():
        load = _load_shard_checkpoint if sharded else _load_checkpoint
        V, chunks, steps, residuals, wall_before = load(ck, setup.digest, setup.grid.shape)
        log(f"resuming from {ck}: {chunks} chunks done, t = {chunks * s.chunk_time:g} s")
    elif resume:
        log(f"no checkpoint at {ck}: starting from V = 0")
    stop_t = _stop_time(s)
    max_total = int(math.ceil(stop_t / s.chunk_time - 1e-9))
    # a finite-horizon table (solver.horizon) is done when the march reaches the horizon (the last
    # chunk is cut to end there); its residual is reported relative to 1 / horizon, not tested
    finite = s.horizon is not None
    rate_ref = setup.discount if setup.discount > 0 else 1.0 / stop_t
    converged = (chunks >= max_total) if finite else (bool(residuals) and residuals[-1] < s.converge_tol)
    est = estimate or estimate_cost(setup)
    bar = tqdm(total=max_total, initial=chunks, disable=not progress, unit="chunk",
               desc=f"value function: HJB solve (<= {est['max_steps']:,} steps, est. <= {_fmt_s(est['max_wall_s'])})",
               file=sys.stderr, dynamic_ncols=True)
    t_wall = last_ck = time.perf_counter()
    since_ck, this_call, dt = 0, 0, float("nan")
    try:
        while not converged and chunks < max_total:
            span = min(s.chunk_time, stop_t - chunks * s.chunk_time) if finite else s.chunk_time
            sol = hjb.solve(setup.hjb_grid, setup.dynamics, V, [0.0, -span], settings=setup.settings,
                            discount=setup.discount)
            if sharded:  # the solver's block layout (axis 0 padded to equal blocks), kept on the devices
                Vn = sol.blocks
                res, finite_ok = _device_residual(V, Vn if V.shape == Vn.shape else sol.final, span, rate_ref)
            else:
                Vn = np.asarray(sol.final)
                res, finite_ok = relative_residual(V, Vn, span, rate_ref), bool(np.all(np.isfinite(Vn)))
            if not finite_ok:
                raise RuntimeError("HJB solve produced NaN/inf: reduce solver.cfl or refine the grid")
            V, chunks, steps, dt = Vn, chunks + 1, steps + sol.steps, sol.dt
            residuals.append(res)
            converged = (chunks >= max_total) if finite else res < s.converge_tol
            this_call, since_ck = this_call + 1, since_ck + 1
            post = {"residual": f"{res:.3g}"}
            if len(residuals) >= 3 and residuals[-1] > 0 and residuals[-3] > residuals[-1]:
                rate = math.log(residuals[-3] / residuals[-1]) / 2.0  # per chunk
                est_chunks = chunks + math.ceil(math.log(max(res / s.converge_tol, 1.0)) / rate)
                post["converged at"] = f"~{min(max_total, est_chunks)}"
            # the total stays max_total (a stable bar, issue 14 item 6); the convergence estimate is shown
            bar.set_postfix(post, refresh=False)
            bar.update(1)
            if converged:  # finished early: the bar ends full at the chunk count reached
                bar.total = chunks
                bar.refresh()
            now = time.perf_counter()
            stop = max_chunks is not None and this_call >= max_chunks
            if (since_ck >= setup.cfg.job.checkpoint_chunks or now - last_ck >= setup.cfg.job.checkpoint_seconds
                    or stop) and not converged:
                if sharded:
                    _save_shard_checkpoint(ck, V, chunks, steps, residuals, setup.digest,
                                           wall_before + time.perf_counter() - t_wall, rows=setup.grid.shape[0])
                else:
                    _save_checkpoint(ck, V, chunks, steps, residuals, setup.digest,
                                     wall_before + time.perf_counter() - t_wall)
                since_ck, last_ck = 0, now
            if stop and not converged:
                raise Interrupted(f"stopped after {this_call} chunks (checkpoint {ck})")
    finally:
        bar.close()
    wall = time.perf_counter() - t_wall
    V = np.asarray(V)[: setup.grid.shape[0]]  # the table is one array (value.h5); the blocks' padding dropped
    info = {"chunks": chunks, "steps": steps, "solver_time_s": min(chunks * s.chunk_time, stop_t), "dt": dt,
            "residual": residuals[-1] if residuals else float("nan"), "residuals": residuals,
            "converged": converged, "wall_s_this_run": wall, "wall_s_all_runs": wall_before + wall}
    return V, info


def control_tables(setup: Setup, V):
    """Central-difference ``grad V`` and the pointwise optimal control on the grid."""
    from reachmpc import hjb

    V64 = np.asarray(V, dtype=np.float64)
    grad = setup.grid.gradient(V64, xp=np)
    states = setup.grid.states(np)
    u, _ = hjb.optimal_control(setup.grid, setup.dynamics, V64, states, grad=grad)
    return grad.astype(V.dtype), np.asarray(u, dtype=np.float64)


#: Reach sets computed in this process, by a digest of every input of ``compute_reach_sets``
#: (the value tables of one family share the vehicle, ``Delta`` and the ``[reach]`` section: the
#: formation tables' reach sets are the default table's; 6 s of the 9 s build of each on the
#: 2-core box). Entries are read-only; at most :data:`_REACH_MEMO_MAX` are kept.
_REACH_MEMO: dict = {}
_REACH_MEMO_MAX = 4


def reach_tables(setup: Setup, progress=True):
    from tqdm import tqdm

    from reachmpc.reachset.reach_sets import compute_reach_sets

    r, sc = setup.cfg.reach, setup.scenario
    Delta = sc.mpc.T
    sub = r.substeps or max(1, int(round(Delta / r.segments / sc.dt)))
    axes = tuple(np.linspace(*getattr(r, n)) for n in ("u0", "v0", "r0"))
    n = int(np.prod([len(a) for a in axes]))
    tau_trim = np.asarray(setup.problem.tau_trim, np.float64)
    key = hashlib.sha256(repr((repr(sc.params), [a.tobytes() for a in axes], tau_trim.tobytes(),
                               np.asarray(sc.cost.R, np.float64).tobytes(), float(Delta), int(sub),
                               int(r.segments), int(r.levels), [float(x) for x in r.fine_tau_u],
                               [float(x) for x in r.fine_tau_r])).encode()).hexdigest()
    with tqdm(total=n, disable=not progress, desc="reach sets: hulls", unit="cell", file=sys.stderr) as bar:
        rs = _REACH_MEMO.get(key)
        if rs is None:
            rs = compute_reach_sets(sc.params, axes, tau_trim, sc.cost.R, Delta, sub,
                                    r.segments, r.levels, progress=bar.update,
                                    fine_u=r.fine_tau_u, fine_r=r.fine_tau_r)
            for a in rs.as_arrays().values():
                a.flags.writeable = False
            while len(_REACH_MEMO) >= _REACH_MEMO_MAX:
                _REACH_MEMO.pop(next(iter(_REACH_MEMO)))
            _REACH_MEMO[key] = rs
        else:
            bar.update(n)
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


def check_out(out) -> Path:
    """The output folder of a job: an existing regular file is refused (never replaced), missing
    parents are created, and temp files a killed earlier run left next to it are removed."""
    from reachmpc.reachset.tables import clean_stale

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: an existing file, not a table folder; choose another path "
                          "(the file is left untouched)")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out {out}: cannot create its folder ({exc.strerror or exc})") from None
    clean_stale(out)
    return out


def run_precompute(cfg: PrecomputeConfig, out, *, resume=False, max_chunks=None, progress=True,
                   command=None, log=print, force=False) -> dict:
    """The whole batch job; returns the summary dict (also stored in the manifest).

    Refuses (:class:`ConfigError`) an ``out`` that is an existing file, ``max_chunks < 1`` and a
    job whose estimated cost (:func:`estimate_cost`) is beyond the limits unless ``force``.
    """
    from reachmpc.reachset.tables import Axis, Labeled, save_table

    t0 = time.perf_counter()
    if max_chunks is not None and (isinstance(max_chunks, bool) or not isinstance(max_chunks, int)
                                   or max_chunks < 1):
        raise ConfigError(f"--max-chunks: must be an integer >= 1, got {max_chunks!r}")
    out = check_out(out)
    setup = make_setup(cfg)
    est = estimate_cost(setup)
    check_cost(est, force)
    pr, g = setup.problem, setup.grid
    log(f"precompute '{cfg.name}': {cfg.problem}, grid {'x'.join(map(str, g.shape))} = {g.size:,} points, "
        f"discount {setup.discount:g} 1/s, omega_max {pr.omega_max:.4f} rad/s; CFL step {est['dt']:.3g} s, "
        f"<= {est['max_steps']:,} steps, est. <= {_fmt_s(est['max_wall_s'])} (2-core box)")
    rs, reach_info = reach_tables(setup, progress)
    t_reach = time.perf_counter() - t0
    V, info = solve_value(setup, out, resume=resume, max_chunks=max_chunks, progress=progress, log=log,
                          estimate=est)
    t1 = time.perf_counter()
    grad, u_opt = control_tables(setup, V)
    ls_arrays, ls_axes, ls_report = levelset_tables(setup, rs) if cfg.reach.levelset_cells else ({}, {}, [])
    t_ls = time.perf_counter() - t1

    names, units = tuple(pr.axis_names), tuple(pr.axis_units)
    axes = {n: Axis(n, u, c, per, 2 * math.pi if per else 0.0)
            for n, u, c, per in zip(names, units, g.coordinate_vectors, g.periodic)}
    for n, u, c in zip(("u0", "v0", "r0"), ("m/s", "m/s", "rad/s"), rs.axes):
        axes[n] = Axis(n, u, c)
    for n, (c, u) in ls_axes.items():
        axes[n] = Axis(n, u, c)
    cell = ("u0", "v0", "r0")
    # CF units (issue 14 item 3): V is a weighted cost, dimensionless ("1"); mixed-unit components
    # get one unit each (tables.Labeled)
    inv = tuple(f"1/({u})" if "/" in u else f"1/{u}" for u in units)
    ctl = tuple(pr.control_names)
    arrays = {
        "value/V": Labeled(V, names, "1", "discounted cost-to-go V(e) of (2.8), slot frame (weighted cost)"),
        "value/grad_V": Labeled(grad, names + ("component",), inv,
                                "central-difference gradient of V along each grid axis", names),
        "value/u_opt": Labeled(u_opt, names + ("control",), tuple(pr.control_units),
                               "pointwise argmin_w [grad V . f + l]", ctl),
        "reach/endpoints": Labeled(rs.endpoints, cell + ("candidate", "state"), ("m", "m", "rad", "m/s", "m/s", "rad/s"),
                                   "state at Delta of each candidate from pose (0,0,0), body frame at t",
                                   ("x", "y", "psi", "u", "v", "r")),
        "reach/controls": Labeled(rs.controls, ("candidate", "segment", "input"), ("N", "N m"),
                                  "piecewise-constant tau of each candidate, equal segments over Delta",
                                  ("tau_u", "tau_r")),
        "reach/effort": Labeled(rs.effort, ("candidate",), "1",
                                "int (tau - tau_trim)' R (tau - tau_trim) dt over Delta (weighted cost, same for all cells)"),
        "reach/vel_lo": Labeled(rs.vel_lo, cell + ("velocity",), ("m/s", "m/s", "rad/s"),
                                "min (u,v,r) along candidates", ("u", "v", "r")),
        "reach/vel_hi": Labeled(rs.vel_hi, cell + ("velocity",), ("m/s", "m/s", "rad/s"),
                                "max (u,v,r) along candidates", ("u", "v", "r")),
        "reach/hull_A": Labeled(rs.hull_A, cell + ("facet", "xyz"), "1",
                                "unit facet normals in (x, y, psi); padding rows are 0", ("x", "y", "psi")),
        "reach/hull_b": Labeled(rs.hull_b, cell + ("facet",), "1",
                                "offsets of A z <= b, z = (x [m], y [m], psi [rad]) as plain numbers; padding 0"),
        "reach/hull_nfacets": Labeled(rs.hull_nfacets, cell, "1", "valid facet rows per cell"),
        "reach/hull_vertices": Labeled(rs.hull_vertices, cell + ("vertex",), "1",
                                       "candidate indices of hull vertices; padding -1"),
        "reach/hull_nvertices": Labeled(rs.hull_nvertices, cell, "1", "valid vertex entries per cell"),
    }
    for key, (phi, dims) in ls_arrays.items():
        arrays[key] = Labeled(phi, dims, "m", "level set (approx. signed distance): {phi <= 0} is the reach set at Delta")
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    summary = {
        "grid_shape": list(g.shape), "grid_points": g.size, "chunks": info["chunks"], "steps": info["steps"],
        "residual": info["residual"], "converged": info["converged"],
        "solver_time_s": info["solver_time_s"], "dt": info["dt"],
        "wall_s": {"reach": t_reach, "value_this_run": info["wall_s_this_run"],
                   "value_all_runs": info["wall_s_all_runs"], "tables_and_levelset": t_ls,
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
        "spec": setup.spec.to_dict(),
        "scenario": {"name": sc.name, "Q": list(sc.cost.Q), "R": list(sc.cost.R), "T": sc.mpc.T,
                     "horizon": sc.mpc.horizon, "U_s": pr.U_s, "vehicle": sc.vehicle.name},
        "model_params": sc.params.as_dict(),
        "problem": {"kind": cfg.problem, "axes": list(names), "units": list(units),
                    "controls": list(pr.control_names), "control_units": list(pr.control_units),
                    "control_lb": list(pr.u_lb), "control_ub": list(pr.u_ub), "control_weights": list(pr.R),
                    "Q": list(pr.Q), "heading_cost": pr.heading_cost, "omega_max": pr.omega_max,
                    "discount": setup.discount, "tau_trim": list(pr.tau_trim),
                    "horizon": cfg.solver.horizon,
                    "value_definition": ("V(e) = min_w max_omega int_0^inf exp(-discount t) l dt"
                                         if cfg.solver.horizon is None else
                                         "V(e) = min_w max_omega int_0^horizon exp(-discount t) l dt, V = 0 at the horizon")},
        "scheme": {"spatial": cfg.solver.scheme, "rk_order": cfg.solver.rk_order, "cfl": cfg.solver.cfl,
                   "hamiltonian": setup.settings.hamiltonian.value, "boundary": cfg.solver.boundary or "linear",
                   "dtype": cfg.solver.dtype, "chunk_time_s": cfg.solver.chunk_time,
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
    shutil.rmtree(shard_checkpoint_path(out), ignore_errors=True)
    return summary


RUN_COMMAND = "reachmpc run --table"


@contextmanager
def table_lock(out: Path, log=print):
    """One process at a time reuses or builds the table at ``out`` (:func:`ensure_table`): two
    jobs that need the same table at once (two ``reachmpc run`` in one folder, a benchmark beside
    the main job, a sweep's workers) would otherwise both build it into the same folder, each
    reading the other's half-written files. The second waits for the first and then reuses its
    table. An advisory ``flock`` on a file in the temporary folder named by the folder's absolute
    path (nothing is written beside the table); released when the holder ends, also when it dies.
    Without ``fcntl`` (not POSIX) there is no lock."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    key = hashlib.sha256(str(Path(out).resolve()).encode()).hexdigest()[:16]
    with open(Path(tempfile.gettempdir()) / f"reachmpc-table-{key}.lock", "a") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            log(f"{out}: another process is building or checking this table; waiting for it")
            fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _built_by_run(out: Path) -> bool:
    """Whether the table at ``out`` was written by :func:`ensure_table` (``reachmpc run``): its
    manifest's ``command`` (also readable when the table no longer verifies) says so."""
    try:
        cmd = json.loads((out / "manifest.json").read_text()).get("command", "")
    except (OSError, ValueError, AttributeError):
        return False
    legacy = f"reachmpc precompute CONFIG.toml --out {out}"  # what run wrote before it named itself
    return isinstance(cmd, str) and (cmd.startswith(RUN_COMMAND) or cmd == legacy)


def ensure_table(cfg: PrecomputeConfig, out, *, progress=True, log=print, rebuild=False,
                 scenario=None) -> tuple[Path, bool]:
    """Reuse the table at ``out`` if it loads and verifies (manifest digest, every checksum, no
    NaN, a valid spec), was built from ``cfg`` and fits ``scenario`` (if given:
    :meth:`TableSpec.check_scenario`); else precompute it.

    Returns ``(folder, reused)``. A folder that is not a table ``reachmpc run`` built (another
    config, made by ``reachmpc precompute``, or not a table at all) is never replaced unless
    ``rebuild``: :class:`reachmpc.reachset.tables.TableError` says so instead.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--table {out}: an existing file, not a table folder; choose another path")
    with table_lock(out, log):
        return _ensure_table(cfg, out, progress, log, rebuild, scenario)


def _ensure_table(cfg, out, progress, log, rebuild, scenario):
    from reachmpc.reachset.tables import TableError, load_table

    digest = config_digest(cfg)
    if out.is_dir() and any(out.iterdir()):
        why = None
        try:
            t = load_table(out)
            if t.manifest.get("config_digest") == digest and t.spec is not None:
                if scenario is not None:
                    t.spec.check_scenario(scenario, out)
                return out, True
            why = "built from another config"
        except TableError as exc:
            why = str(exc)
        if not (rebuild or _built_by_run(out)):
            make_setup(cfg)  # a config that cannot be built says so (ConfigError) before the folder's verdict
            raise TableError(f"{out}: not a table reachmpc run built ({why.split(';')[0]}); it is left as it is: "
                             f"pass --rebuild to replace it, or --table another folder")
        log(f"{out}: {why.split(';')[0]}; recomputing")
    run_precompute(cfg, out, progress=progress, log=log, command=f"{RUN_COMMAND} {out}")
    return out, False
