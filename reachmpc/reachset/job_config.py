"""The precompute TOML schema (``precompute/*.toml``; ``tables/README.md``): strict, typed sections.

``[grid]`` takes the axes the chosen slot-frame problem declares
(:attr:`reachmpc.reachset.problems.SlotFrameProblem.grid_axes`): ``[lo, hi, n]`` for an ordinary
axis, the node count for a periodic one (``e_psi`` on ``[-pi, pi)``); which keys are required and
their defaults come from the problem class. ``[solver]`` builds :class:`reachmpc.hjb.SolverSettings`
directly (its scheme names are the solver's own, :class:`reachmpc.hjb.Scheme`) plus the stopping
rule of the discounted stationary solve of (2.8).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from reachmpc.mission.config import ConfigError, build, check, read_toml

Range = tuple[float, float, int]
#: values of ``[solver] boundary``
BOUNDARIES = ("linear", "riccati")


def _check_range(r, name):
    if r is None:
        return
    lo, hi, n = r
    check(hi > lo, name, f"needs hi > lo, got [{lo}, {hi}]")
    check(n >= 3, name, f"needs at least 3 nodes, got {n}")


def _coerce_axis(value, axis, where: str):
    """A ``[grid]`` entry as ``(lo, hi, n)`` (floats, int) or, for a periodic axis, the node count."""
    if axis.periodic:
        check(isinstance(value, int) and not isinstance(value, bool), where, f"expected an integer, got {value!r}")
        check(value >= 4, where, f"needs at least 4 nodes, got {value}")
        return value
    ok = isinstance(value, (list, tuple)) and len(value) == 3
    check(ok, where, f"expected [lo, hi, n], got {value!r}")
    lo, hi, n = value
    for v, k in ((lo, "lo"), (hi, "hi")):
        check(isinstance(v, (int, float)) and not isinstance(v, bool), where, f"{k}: expected a number, got {v!r}")
    check(isinstance(n, int) and not isinstance(n, bool), where, f"n: expected an integer, got {n!r}")
    r = (float(lo), float(hi), n)
    _check_range(r, where)
    return r


def _solver_settings(s):
    from reachmpc.hjb.settings import SolverSettings  # without JAX: a config check stays cheap

    try:
        kw = {} if s.hamiltonian is None else {"hamiltonian": s.hamiltonian}
        return SolverSettings(scheme=s.scheme, rk_order=s.rk_order, cfl=s.cfl, dtype=s.dtype, **kw)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


class GridSection(dict):
    """The ``[grid]`` table: axis name -> ``(lo, hi, n)`` or a periodic axis' node count; items are
    also attributes (``cfg.grid.e_along``)."""

    def __getattr__(self, name):
        try:
            return self[name]
        except KeyError:
            raise AttributeError(name) from None


@dataclass(frozen=True)
class SolverSection:
    """HJB solver settings and the stopping rule (seed eq. 2.8: discounted and stationary, or with
    ``horizon`` the finite time-to-go value)."""

    scheme: str = "eno2"
    rk_order: int = 2
    cfl: float = 0.75
    dtype: str = "float32"
    # numerical Hamiltonian (hjb.Dissipation): None = "local_lf" (kept out of the config digest, so
    # tables built before the key existed stay valid); "local_local_lf" for the full6 table (design 8.7)
    hamiltonian: Optional[str] = None
    # ghost cells at the non-periodic ends (docs/design.md 8.7): None = "linear" (linear extrapolation
    # of V; kept out of the config digest, so older tables stay valid); "riccati": V continued with the
    # shape of the problem's discounted-Riccati quadratic x'Px (hjb BoundaryCondition.QUADRATIC)
    boundary: Optional[str] = None
    discount: Optional[float] = None  # 1/s; default 1 / (N_p T) of the scenario (0 with horizon)
    # s: finite time-to-go of the value (docs/design.md 7.3): march (2.8) from V = 0 for exactly this
    # long and stop (no convergence test), V(e) = min int_0^horizon exp(-discount t) l dt; None: the
    # infinite-horizon discounted stationary value (kept out of the config digest when None)
    horizon: Optional[float] = None
    omega_max: Optional[float] = None  # rad/s; default: the scenario's largest slot turn rate
    speed: Optional[float] = None  # m/s: the slot speed U_s of the table; default the scenario's reference.speed
    chunk_time: float = 2.0  # s of solver time per chunk (the checkpoint granularity)
    converge_tol: float = 1e-3  # relative residual, see precompute.relative_residual()
    max_time: float = 400.0  # s: stop (unconverged) after this much solver time

    def __post_init__(self):
        _solver_settings(self)  # scheme, rk_order, cfl, dtype: the solver's own checks and names
        check(self.boundary in (None,) + BOUNDARIES, "boundary",
              f"unknown ghost-cell treatment {self.boundary!r}; use 'linear' (extrapolate V) or 'riccati' "
              "(continue V with the linearised problem's x'Px)")
        for k, v in (("discount", self.discount), ("horizon", self.horizon)):
            check(v is None or (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)),
                  k, f"expected a number, got {v!r}")
        check(self.horizon is None or self.horizon > 0, "horizon",
              "must be > 0 s (the table's time-to-go, e.g. N_p T - Delta = 9.5 s), or left out for the stationary value")
        check(self.discount is None or self.discount > 0 or (self.discount == 0 and self.horizon is not None),
              "discount", "must be > 0 1/s (0 only with solver.horizon: an undiscounted value needs a finite horizon)")
        check(self.omega_max is None or self.omega_max >= 0, "omega_max", "must be >= 0 rad/s")
        check(self.speed is None or (isinstance(self.speed, (int, float)) and not isinstance(self.speed, bool)
                                     and 0 < self.speed < 1e3), "speed", "must be a slot speed > 0 m/s")
        check(self.chunk_time > 0, "chunk_time", "must be > 0 s")
        check(self.converge_tol > 0, "converge_tol", "must be > 0")
        check(self.max_time >= self.chunk_time, "max_time", "must be >= chunk_time")

    def settings(self):
        """The :class:`reachmpc.hjb.SolverSettings` of this section."""
        return _solver_settings(self)


@dataclass(frozen=True)
class ReachSection:
    """Velocity grid of the one-step reach sets and the candidate control sequences (eq. 2.7)."""

    u0: Range = (0.2, 1.8, 9)
    v0: Range = (-0.3, 0.3, 5)
    r0: Range = (-0.5, 0.5, 9)
    segments: int = 2
    levels: int = 5
    # constant candidates at trim + (fine_tau_u x fine_tau_r) offsets (N, N m); see reach_sets.py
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
    devices: int = 1  # JAX devices the solve is split over (hjb.SolverSettings.devices; same table)

    def __post_init__(self):
        check(self.checkpoint_chunks >= 1, "checkpoint_chunks", "must be >= 1")
        check(self.checkpoint_seconds > 0, "checkpoint_seconds", "must be > 0 s")
        check(isinstance(self.devices, int) and not isinstance(self.devices, bool) and self.devices >= 1,
              "devices", "must be an integer >= 1 (JAX devices to split the solve over)")


@dataclass(frozen=True)
class PrecomputeConfig:
    """A precompute TOML (``precompute/*.toml``); see ``tables/README.md``.

    ``grid`` maps the problem's axis names to ``[lo, hi, n]`` (periodic axes: ``n``); after
    construction it holds every axis of the problem (defaults filled in), in the problem's order.
    """

    name: str = "nauv3"
    scenario: str = "side_by_side"  # embedded scenario name or TOML path (relative to this file)
    problem: str = "kinematic3"
    grid: dict = field(default_factory=dict)
    solver: SolverSection = field(default_factory=SolverSection)
    reach: ReachSection = field(default_factory=ReachSection)
    job: JobSection = field(default_factory=JobSection)
    base_dir: str = ""  # set by the loader (folder of the TOML), for relative scenario paths

    def __post_init__(self):
        from reachmpc.reachset.problems import PROBLEMS

        check(self.problem in PROBLEMS, "problem", f"must be one of {list(PROBLEMS)}")
        axes = PROBLEMS[self.problem].grid_axes
        allowed = [a.name for a in axes]
        unknown = sorted(set(self.grid) - set(allowed))
        if unknown:
            raise ConfigError(f"grid.{unknown[0]}: unknown key for problem = {self.problem!r}; "
                              f"allowed keys here are {allowed}")
        grid = GridSection()
        for a in axes:
            value = self.grid.get(a.name, a.default)
            check(value is not None, f"grid.{a.name}", f"required for problem = {self.problem!r}")
            grid[a.name] = _coerce_axis(value, a, f"grid.{a.name}")
        object.__setattr__(self, "grid", grid)

    def problem_class(self) -> type:
        from reachmpc.reachset.problems import PROBLEMS

        return PROBLEMS[self.problem]

    def axis_ranges(self):
        """``(name, (lo, hi, n), periodic, axis)`` of each value axis, in the problem's order."""
        out = []
        for a in self.problem_class().grid_axes:
            g = self.grid[a.name]
            out.append((a.name, (-0.5 * a.period, 0.5 * a.period, g) if a.periodic else g, a.periodic, a))
        return out

    def settings(self):
        from dataclasses import replace

        if self.job.devices > 1:
            import jax

            have = len(jax.devices())
            check(self.job.devices <= have, "job.devices",
                  f"{self.job.devices} requested but JAX sees {have}; use <= {have} (CPU: set "
                  "XLA_FLAGS=--xla_force_host_platform_device_count=N before starting)")
        return replace(self.solver.settings(), devices=self.job.devices)

    def scenario_path(self) -> Path | None:
        """The scenario TOML (relative paths resolved against the config's folder), or ``None``
        for an embedded scenario name."""
        p = Path(self.scenario)
        if p.suffix != ".toml":
            return None
        if not p.is_absolute() and self.base_dir:
            p = Path(self.base_dir) / p
        return p

    def load_scenario(self):
        from reachmpc.mission.scenario import load_scenario, scenario_path

        p = self.scenario_path()
        return load_scenario(p if p is not None else scenario_path(self.scenario))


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


def shipped_configs() -> dict:
    """``{name: path}`` of the precompute configs shipped as package data
    (``reachmpc/precompute_configs/*.toml``; the top-level ``precompute/`` of a clone is a link to
    that folder), so ``reachmpc precompute default`` works from a pip install."""
    from importlib import resources

    folder = Path(str(resources.files("reachmpc").joinpath("precompute_configs")))
    return {p.stem: p for p in sorted(folder.glob("*.toml"))}


def resolve_config(arg) -> Path:
    """A precompute config argument: an existing path, a ``.toml`` path, or the name of a shipped
    config (``default``, ``full6``, ...; :func:`shipped_configs`)."""
    p = Path(arg)
    if p.exists() or p.suffix == ".toml" or len(p.parts) > 1:
        return p
    shipped = shipped_configs()
    if str(arg) in shipped:
        return shipped[str(arg)]
    raise ConfigError(f"config '{arg}': no such file and not a shipped config name; pass a TOML path or "
                      f"one of {sorted(shipped)}")


def load_config(path=None, overrides=None) -> PrecomputeConfig:
    """Read a precompute TOML (``None``: the shipped ``default`` config, ``precompute/default.toml``,
    the finite-horizon value of docs/design.md 7.3, the table ``reachmpc run`` and the benchmarks
    build; a bare name: a shipped config, :func:`resolve_config`) with dotted ``overrides``. The
    dataclass defaults of the sections are the stationary discounted job (what a config that leaves
    ``solver.horizon`` out gets)."""
    path = resolve_config("default" if path is None else path)
    data = read_toml(path)
    for key, value in (overrides.items() if isinstance(overrides, dict) else (overrides or [])):
        _set_dotted(data, key, value)
    if "base_dir" in data:
        raise ConfigError("base_dir: set by reachmpc, not a config key")
    data["base_dir"] = str(Path(path).resolve().parent) if path is not None else ""
    return build(PrecomputeConfig, data)
