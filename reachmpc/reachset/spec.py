"""The table contract: what a precomputed table *is*, as one typed value (seed sec. 2.4, eq. 2.8).

:class:`TableSpec` names the slot-frame problem (:mod:`reachmpc.reachset.problems`), its grid
axes, which columns of the 6-state slot-frame error ``(e_along, e_cross, e_psi, u, v, r)`` the axes
are, the slot speed ``U_s``, the discount of the value (``V(e) = min_w max_omega int exp(-lam t) l dt``)
and its horizon (infinite, or a finite time-to-go with ``lam >= 0``),
the reach-set step ``Delta`` and the mission's ``T``/``N_p``, the vehicle and its full parameters,
the scenario weights ``Q``/``R``, the controls (names, units, bounds, weights), ``tau_trim``,
``omega_max``, the water current and the solver settings, plus the config digest.

:func:`reachmpc.reachset.precompute.run_precompute` fills it; the manifest stores it under
``"spec"`` (:meth:`TableSpec.to_dict`); :func:`reachmpc.reachset.tables.load_table` returns it as
``Table.spec``. The online side (:class:`reachmpc.reachset.online_table.OnlineTable`, the local
value update, the table/scenario check) reads only this object: :meth:`TableSpec.grid`,
:meth:`TableSpec.problem`, :meth:`TableSpec.settings` rebuild exactly the objects the precompute
job solved with (same floats), without the config or the scenario file.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Optional

SPEC_VERSION = 1


def values_close(a, b, rtol: float = 1e-5, atol: float = 1e-8) -> bool:
    """Whether two recorded settings agree: ``np.allclose(a, b, rtol, atol)`` for numbers and
    arrays of one shape (different shapes: not close), ``==`` for strings and None. Plain floats
    and equal-length lists of them are compared in Python (a reset checks a dozen such settings per
    table, and NumPy's call costs 0.1 ms): the same test, ``|a - b| <= atol + rtol |b|``."""
    if isinstance(a, str) or isinstance(b, str) or a is None or b is None:
        return a == b
    pairs = list(zip(a, b)) if (isinstance(a, (list, tuple)) and isinstance(b, (list, tuple))
                                and len(a) == len(b)) else [(a, b)]
    if all(type(x) in (float, int) and type(y) in (float, int) for x, y in pairs):
        return all(x == y or abs(x - y) <= atol + rtol * abs(y) for x, y in pairs)
    import numpy as np

    a, b = np.asarray(a, float), np.asarray(b, float)
    return a.shape == b.shape and bool(np.allclose(a, b, rtol=rtol, atol=atol))


@dataclass(frozen=True)
class AxisSpec:
    """One value-table axis: ``n`` nodes on ``[lo, hi]`` (periodic: ``hi = lo + period`` excluded)."""

    name: str
    units: str
    lo: float
    hi: float
    n: int
    periodic: bool = False
    period: float = 0.0


@dataclass(frozen=True)
class SchemeSpec:
    """The HJB solver settings the value was computed with (:class:`reachmpc.hjb.SolverSettings`)."""

    spatial: str
    rk_order: int
    cfl: float
    dtype: str
    hamiltonian: str = "local_lf"

    def settings(self):
        from reachmpc import hjb

        return hjb.SolverSettings(scheme=self.spatial, rk_order=self.rk_order, cfl=self.cfl, dtype=self.dtype,
                                  hamiltonian=self.hamiltonian)

    @classmethod
    def from_settings(cls, s) -> "SchemeSpec":
        return cls(s.scheme.value, int(s.rk_order), float(s.cfl), str(s.dtype), s.hamiltonian.value)


@dataclass(frozen=True)
class TableSpec:
    """The typed contract of one table (see module docstring)."""

    problem_name: str  # a key of reachmpc.reachset.problems.PROBLEMS
    axes: tuple  # AxisSpec per value axis, in array order
    state_columns: tuple  # column of (e_along, e_cross, e_psi, u, v, r) of each axis
    U_s: float  # m/s, slot speed the table is built for
    discount: float  # 1/s
    Delta: float  # s, step of the one-step reach sets
    T: float  # s, the mission's sampling period
    N_p: int  # the mission's horizon (steps)
    vehicle: str
    vehicle_params: dict  # reachmpc.vehicle.model.VehicleParams as a dict
    Q: tuple  # scenario state weights
    R: tuple  # scenario input weights
    control_names: tuple
    control_units: tuple
    control_lb: tuple
    control_ub: tuple
    control_weights: tuple
    tau_trim: tuple
    omega_max: float  # rad/s, bound of the slot turn rate (the disturbance)
    current: tuple  # m/s, the water current the table assumes
    scheme: SchemeSpec
    velocity_consistency: bool = False  # the table's u_opt feeds the online velocity term
    config_digest: str = ""
    scenario: str = ""  # name of the scenario it was built from (information only)
    # s: the value's finite time-to-go (``V(e) = min int_0^horizon exp(-discount t) l dt``, solver
    # ``[solver] horizon``, docs/design.md 7.3); None: the infinite-horizon stationary value
    horizon: Optional[float] = None
    version: int = SPEC_VERSION

    # -- derived objects ----------------------------------------------------------------------
    @property
    def axis_names(self) -> tuple:
        return tuple(a.name for a in self.axes)

    @property
    def shape(self) -> tuple:
        return tuple(a.n for a in self.axes)

    def grid(self):
        """The :class:`reachmpc.hjb.Grid` of the value table (the one grid representation)."""
        from reachmpc import hjb

        return hjb.Grid.from_bounds([a.lo for a in self.axes], [a.hi for a in self.axes], [a.n for a in self.axes],
                                    periodic=[i for i, a in enumerate(self.axes) if a.periodic])

    def params(self):
        from reachmpc.vehicle.model import VehicleParams

        return VehicleParams(**self.vehicle_params)

    def problem_class(self) -> type:
        from reachmpc.reachset.problems import problem_class

        return problem_class(self.problem_name)

    def problem(self):
        """The slot-frame problem object, rebuilt from the spec alone."""
        return self.problem_class().build(self.params(), self.U_s, self.Q, self.R, self.omega_max)

    def settings(self):
        return self.scheme.settings()

    # -- JSON -----------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        return _plain(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, d: dict) -> "TableSpec":
        """The spec of a manifest's ``"spec"``; raises ``ValueError`` ``"spec.FIELD: ..."`` (one
        line naming the field) on a missing, unknown, non-finite or inconsistent entry."""
        import math

        if not isinstance(d, dict):
            raise ValueError(f"spec: expected an object, got {type(d).__name__}")
        d = dict(d)
        if d.get("version", SPEC_VERSION) != SPEC_VERSION:
            raise ValueError(f"spec.version: {d.get('version')!r}, this reachmpc reads {SPEC_VERSION}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"spec.{unknown[0]}: unknown key")
        for f in dataclasses.fields(cls):
            if f.name not in d and f.default is dataclasses.MISSING:
                raise ValueError(f"spec.{f.name}: missing")
        try:
            d["axes"] = tuple(AxisSpec(**a) for a in d["axes"])
            d["scheme"] = SchemeSpec(**d["scheme"])
            d["vehicle_params"] = dict(d["vehicle_params"])
        except (TypeError, ValueError) as exc:
            raise ValueError(f"spec: axes, scheme or vehicle_params malformed ({exc})") from None
        for k in [f.name for f in dataclasses.fields(cls) if isinstance(d.get(f.name), list)]:
            d[k] = tuple(d[k])

        def finite(key, v, positive=False):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or (positive and v <= 0):
                raise ValueError(f"spec.{key}: must be a finite number{' > 0' if positive else ''}, got {v!r}")

        for key in ("U_s", "Delta", "T"):
            finite(key, d[key], positive=True)
        if d.get("horizon") is not None:
            finite("horizon", d["horizon"], positive=True)
            finite("discount", d["discount"])
            if d["discount"] < 0:
                raise ValueError(f"spec.discount: must be >= 0, got {d['discount']!r}")
        else:
            finite("discount", d["discount"], positive=True)
        finite("omega_max", d["omega_max"])
        if isinstance(d["N_p"], bool) or not isinstance(d["N_p"], int) or d["N_p"] < 1:
            raise ValueError(f"spec.N_p: must be an integer >= 1, got {d['N_p']!r}")
        for key in ("Q", "R", "control_lb", "control_ub", "control_weights", "tau_trim", "current"):
            for v in d[key]:
                finite(key, v)
        for k, v in d["vehicle_params"].items():
            if k not in ("name", "source"):
                finite(f"vehicle_params.{k}", v)
        for a in d["axes"]:
            finite(f"axes.{a.name}.lo", a.lo)
            finite(f"axes.{a.name}.hi", a.hi)
            if isinstance(a.n, bool) or not isinstance(a.n, int) or a.n < 2:
                raise ValueError(f"spec.axes.{a.name}.n: must be an integer >= 2, got {a.n!r}")
        from reachmpc.reachset.problems import PROBLEMS

        pc = PROBLEMS.get(d["problem_name"])
        if pc is None:
            raise ValueError(f"spec.problem_name: {d['problem_name']!r} is not one of {tuple(PROBLEMS)}")
        axes = tuple(a.name for a in d["axes"])
        if axes != tuple(pc.axis_names) or tuple(d["state_columns"]) != tuple(pc.state_columns):
            raise ValueError(f"spec.problem_name: problem {d['problem_name']!r} has axes {tuple(pc.axis_names)}, "
                             f"the table has {axes}")
        return cls(**d)

    # -- the table/scenario check ---------------------------------------------------------
    def check_scenario(self, scenario, folder=None, value_Q=None, turn_rate: bool = True, speed=None) -> None:
        """Refuse a scenario this table was not built for: one :class:`reachmpc.mission.config.ConfigError`
        line naming the scenario field and the rebuild command.

        Compared: every vehicle parameter (``vehicle.*``), ``mpc.T`` (= the reach step ``Delta``),
        ``mpc.horizon`` (``N_p``, which sets the default discount ``1 / (N_p T)``), ``cost.Q``,
        ``cost.R``, ``reference.speed`` (the slot speed ``U_s``) and the turn-rate
        bound: the scenario's largest slot turn rate must not exceed the table's ``omega_max``
        (the disturbance bound of (2.8)). ``value_Q``: the state weights the value must carry when
        they are not the scenario's ``cost.Q`` (formation-in-value tables carry ``Q + mu L``,
        docs/design.md 7.1); ``turn_rate=False`` skips the turn-rate bound; ``speed``: the slot speed
        the table must have been built for when it is not the scenario's (a member of a speed family,
        :class:`reachmpc.reachset.controller.ReachSetController` ``speed_tables``). A finite-horizon
        table (``horizon`` set, docs/design.md 7.3) must hold the LQ MPC's own time-to-go
        ``N_p T - Delta`` of the scenario (``solver.horizon``; with ``N_p`` and ``T`` compared above,
        this refuses a table marched for any other horizon). A water current that
        differs from the table's is not refused: the online step adds its displacement over the
        step to every endpoint, exactly (docs/design.md sec. 9).
        """
        from reachmpc.mission.config import ConfigError
        from reachmpc.reachset.problems import scenario_turn_rate

        where = f"the table {folder}" if folder is not None else "the table"
        fix = (f"precompute a table for this scenario: reachmpc precompute CONFIG.toml --out "
               f"{folder if folder is not None else 'DIR'} (CONFIG.toml naming scenario '{scenario.name}')")

        def refuse(field, have, want):
            raise ConfigError(f"{field}: {where} was built for {have!r}, the scenario has {want!r}; {fix}")

        def same(a, b):
            return values_close(a, b, rtol=1e-9, atol=1e-12)

        sp = scenario.params.as_dict()
        if not same(self.vehicle, sp.get("name")):
            refuse("vehicle.name", self.vehicle, sp.get("name"))
        for k in sorted(set(self.vehicle_params) | set(sp)):
            if k == "source":
                continue
            if not same(self.vehicle_params.get(k), sp.get(k)):
                refuse(f"vehicle.{k}", self.vehicle_params.get(k), sp.get(k))
        checks = [("mpc.T", self.T, scenario.mpc.T), ("mpc.T", self.Delta, scenario.mpc.T),
                  ("mpc.horizon", self.N_p, scenario.mpc.horizon),
                  ("cost.Q", list(self.Q), list(scenario.cost.Q) if value_Q is None else [float(q) for q in value_Q]),
                  ("cost.R", list(self.R), list(scenario.cost.R)),
                  ("reference.speed", self.U_s, scenario.reference.speed if speed is None else float(speed))]
        for field, have, want in checks:
            if not same(have, want):
                refuse(field, have, want)
        if self.horizon is not None:  # finite-horizon value (docs/design.md 7.3): the LQ MPC's time-to-go
            togo = float(scenario.mpc.horizon) * float(scenario.mpc.T) - float(scenario.mpc.T)
            if not same(float(self.horizon), togo):
                raise ConfigError(
                    f"solver.horizon: {where} holds the value over a {self.horizon:g} s time-to-go, the scenario's "
                    f"N_p T - T is {togo:g} s (mpc.horizon {scenario.mpc.horizon} x mpc.T {scenario.mpc.T:g} s, "
                    f"less the reach step); rebuild it: reachmpc precompute CONFIG.toml --set solver.horizon={togo:g} "
                    f"--out {folder if folder is not None else 'DIR'}")
        omega = scenario_turn_rate(scenario) if turn_rate else 0.0
        if omega > self.omega_max * (1 + 1e-6) + 1e-12:
            raise ConfigError(f"reference: the scenario's largest slot turn rate {omega:.4g} rad/s exceeds the "
                              f"omega_max = {self.omega_max:.4g} rad/s {where} was built for; {fix}")


def _plain(v):
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return v
