"""The table contract: what a precomputed table *is*, as one typed value (seed sec. 2.4, eq. 2.8).

:class:`TableSpec` names the slot-frame problem (:mod:`reachmpc.reachset.problems`), its grid
axes, which columns of the 6-state slot-frame error ``(e_along, e_cross, e_psi, u, v, r)`` the axes
are, the slot speed ``U_s``, the discount of the value (``V(e) = min_w max_omega int exp(-lam t) l dt``),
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

SPEC_VERSION = 1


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
        d = dict(d)
        if d.get("version", SPEC_VERSION) != SPEC_VERSION:
            raise ValueError(f"spec version {d.get('version')!r}, this reachmpc reads {SPEC_VERSION}")
        d["axes"] = tuple(AxisSpec(**a) for a in d["axes"])
        d["scheme"] = SchemeSpec(**d["scheme"])
        d["vehicle_params"] = dict(d["vehicle_params"])
        tuples = [f.name for f in dataclasses.fields(cls) if f.name not in ("axes", "scheme", "vehicle_params")
                  and isinstance(d.get(f.name), list)]
        for k in tuples:
            d[k] = tuple(d[k])
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"spec: unknown key {unknown[0]!r}")
        return cls(**d)


def _plain(v):
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return v
