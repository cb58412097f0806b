"""The arrays of a precomputed table as the online reach-set step uses them (seed sec. 2.4).

:class:`OnlineTable` holds the value ``V`` of (2.8) on its grid, the optional optimal command
``u_opt`` (velocity-consistency term), and the one-step reach sets of (2.7) (endpoints, effort,
controls) on the velocity grid; :meth:`OnlineTable.from_tables` builds it from a table folder and
its :class:`reachmpc.reachset.spec.TableSpec` alone.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from reachmpc.reachset.kernels import interp_table
from reachmpc.reachset.spec import values_close


@dataclass
class OnlineTable:
    """The arrays the online step needs, in the layout of :mod:`reachmpc.reachset.tables`.

    ``V`` on a regular grid over the slot-frame error state (``grid``, a :class:`reachmpc.hjb.Grid`;
    ``lo``, ``dx``, ``periodic`` its per-axis arrays as the numba kernels take them, ``dx`` the node
    difference of the stored coordinates): the first three axes are ``(e_along, e_cross, e_psi)``,
    ``state_cols`` says which slot-frame error columns the axes are.
    Reach data: velocity axes ``(u0, v0, r0)``, ``endpoints[iu, iv, ir, k] = (x, y, psi, u, v, r)``
    after ``delta`` seconds from the body-frame origin under ``controls[k]`` (``S`` segments of
    ``delta / S``), ``effort[iu, iv, ir, k]`` its accumulated control cost. ``spec`` the table's
    :class:`reachmpc.reachset.spec.TableSpec` (what it was built for; the local value update and the
    table/scenario check read it).
    """

    V: np.ndarray
    lo: np.ndarray
    dx: np.ndarray
    periodic: np.ndarray
    vel_axes: tuple
    endpoints: np.ndarray
    effort: np.ndarray
    controls: np.ndarray
    delta: float
    discount: float = 0.0  # 1/s: V is the discounted cost-to-go, weighted exp(-discount delta)
    u_opt: np.ndarray | None = None  # grid + (2,): optimal kinematic command (u - U_s, r) of V
    U_s: float = 1.0
    source: object = None  # the reachmpc.reachset.tables.Table it came from (for local value updates)
    outside_weight: float = 100.0
    # columns of the 6-state slot-frame error (e_along, e_cross, e_psi, u, v, r) that are the
    # table's axes: (0, 1, 2) kinematic3, (0, ..., 5) full6, (0, 1, 2, 5) yaw4; None: from V.ndim
    state_cols: tuple | None = None
    spec: object = None  # reachmpc.reachset.spec.TableSpec
    grid: object = None  # reachmpc.hjb.Grid of V (from the spec)
    _turn_warned: set = field(default_factory=set, repr=False)  # (turn rate, omega_max) warned about

    def __post_init__(self):
        self.V = np.ascontiguousarray(self.V, dtype=np.float64)
        self.lo = np.asarray(self.lo, np.float64)
        self.dx = np.asarray(self.dx, np.float64)
        self.periodic = np.asarray(self.periodic, bool)
        if self.u_opt is not None:
            self.u_opt = [np.ascontiguousarray(self.u_opt[..., k], dtype=np.float64) for k in range(self.u_opt.shape[-1])]
        if self.state_cols is None:
            self.state_cols = tuple(range(self.V.ndim))
        self.state_cols = tuple(int(c) for c in self.state_cols)
        if len(self.state_cols) != self.V.ndim:
            raise ValueError(f"state_cols {self.state_cols} do not match a {self.V.ndim}-axis table")
        self.hi = self.lo + self.dx * (np.asarray(self.V.shape) - np.where(self.periodic, 0, 1))

    @property
    def ndim(self) -> int:
        return self.V.ndim

    def value(self, z):
        """``V`` at points ``z`` (P, d) with a quadratic penalty beyond the box; and the excess."""
        v, ex = interp_table(self.V, self.lo, self.dx, self.periodic, z)
        return v + self.outside_weight * ex, ex

    def inside(self, z) -> bool:
        ok = True
        for a in range(self.ndim):
            if not self.periodic[a]:
                ok &= self.lo[a] <= z[a] <= self.hi[a]
        return bool(ok)

    @classmethod
    def from_tables(cls, path) -> "OnlineTable":
        """Load a table folder; everything but the arrays comes from its :class:`TableSpec`."""
        from reachmpc.reachset.tables import TableError, load_table, rebuild_command

        t = load_table(path)
        if t.reach is None:
            raise TableError(f"{path}: table has no reach sets; re-run reachmpc precompute with a [reach] section")
        spec = t.spec
        if spec is None:
            raise TableError(f"{path}: manifest has no 'spec' (table made by an older reachmpc); re-run "
                             f"{rebuild_command(path, t.manifest)}")
        grid = spec.grid()
        if grid.shape != t.V.shape:
            raise TableError(f"{path}: spec grid {grid.shape} does not match V {t.V.shape}; re-run reachmpc precompute")
        cv = grid.coordinate_vectors  # the stored coordinates (same floats)
        r = t.reach
        return cls(
            V=t.V,
            lo=list(grid.lo),
            dx=[c[1] - c[0] for c in cv],
            periodic=list(grid.periodic),
            vel_axes=tuple(np.asarray(a, float) for a in r.axes),
            endpoints=r.endpoints,
            effort=r.effort,
            controls=r.controls,
            delta=spec.Delta,
            discount=spec.discount,
            u_opt=t.u_opt if spec.velocity_consistency else None,
            U_s=spec.U_s,
            source=t,
            state_cols=spec.state_columns,
            spec=spec,
            grid=grid,
        )

    def local_updater(self):
        """The :class:`reachmpc.reachset.local_update.LocalUpdater` of this table (built and compiled once,
        shared by every vehicle using the table); problem, grid, dynamics, settings and discount
        from the table's spec."""
        if getattr(self, "_updater", None) is None:
            if self.source is None or self.spec is None:
                raise ValueError("local value updates need a table loaded with OnlineTable.from_tables")
            from reachmpc.reachset.local_update import LocalUpdater

            spec = self.spec
            problem = spec.problem()
            self._updater = LocalUpdater(problem, spec.grid(), self.source.V, discount=spec.discount,
                                         settings=spec.settings(), dynamics=problem.hjb_dynamics(),
                                         on_overflow="full")
            self._updater.warmup(full=True)
        return self._updater

    def check_scenario(self, sc, value_Q=None, what: str = "", rebuild: str = "", speed=None):
        """Refuse a scenario whose vehicle, sampling period, speed or cost weights differ from the
        ones the table was built for (its spec); raises :class:`reachmpc.mission.config.ConfigError`.

        ``value_Q``: the state weights the value must carry when they are not the scenario's own
        ``cost.Q`` (the formation-in-value table of vehicle ``i`` carries ``Q + n_i L`` on the
        position, docs/design.md sec. 7.1); ``what`` says why (in the message), ``rebuild`` the
        command that builds the right table; ``speed``: the slot speed the table must serve when it
        is not the scenario's ``reference.speed`` (a speed family's member).
        """
        from reachmpc.mission.config import ConfigError

        checks = [("mpc.T", self.delta, sc.mpc.T)]
        spec = self.spec
        wantQ = list(sc.cost.Q) if value_Q is None else [float(q) for q in value_Q]
        if spec is not None:
            checks += [("vehicle.name", spec.vehicle, sc.params.name),
                       ("reference.speed", spec.U_s, sc.reference.speed if speed is None else float(speed)),
                       ("cost.Q" + (f" ({what})" if what else ""), list(spec.Q), wantQ),
                       ("cost.R", list(spec.R), list(sc.cost.R))]
        for field, have, want in checks:
            if not values_close(have, want):
                raise ConfigError(
                    f"{field}: the reach-set table was built for {have!r}, the scenario has {want!r}; "
                    f"precompute a table for this scenario ({rebuild or 'reachmpc precompute CONFIG.toml --out DIR'})")
        if spec is not None:  # every vehicle parameter, N_p, current (TableSpec.check_scenario)
            folder = self.source.folder if self.source is not None else None
            spec.check_scenario(sc, folder, value_Q=wantQ, turn_rate=False, speed=speed)
            self.check_turn_rate(sc, folder, rebuild)

    def check_turn_rate(self, sc, folder=None, rebuild: str = ""):
        """Issue 9 item 5: the reference's turn rate against what the table and the vehicle cover.

        A slot that turns faster than the vehicle's steady yaw rate ``r_ss`` (the fins' moment
        against the yaw damping of (2.1)) cannot be followed by any table: refused in one
        :class:`reachmpc.mission.config.ConfigError` line. One that turns faster than the
        table's adversarial bound ``omega_max`` (the disturbance of (2.8)) is served online (the
        step compares endpoints with the slot at ``t + Delta``, the linear-regime core is
        linearised about the slot's turn, docs/design.md 7.2), but the value no longer bounds the
        turn the slot may make: warned once per table and rate, with the rebuild command of a
        table that covers it."""
        import warnings

        from reachmpc.mission.config import ConfigError
        from reachmpc.reachset.problems import scenario_turn_rate, steady_yaw_rate

        omega = scenario_turn_rate(sc)
        r_ss = steady_yaw_rate(sc.params)
        where = f"the table {folder}" if folder is not None else "the table"
        if omega > r_ss:
            raise ConfigError(f"reference: a slot turns at up to {omega:.3g} rad/s, faster than the {sc.params.name}'s "
                              f"steady yaw rate {r_ss:.3g} rad/s (fins against yaw damping, eq. 2.1): no table can follow "
                              f"it; widen the turns or slow the reference")
        om_tab = self.spec.omega_max
        key = (round(omega, 6), om_tab)
        if omega > om_tab * (1 + 1e-6) + 1e-12 and key not in self._turn_warned:
            self._turn_warned.add(key)
            if rebuild:
                cmd = rebuild
            elif self.source is not None:
                from reachmpc.reachset.tables import rebuild_command

                cmd = rebuild_command(self.source.folder, self.source.manifest)
            else:
                cmd = "reachmpc precompute CONFIG.toml --out DIR"
            warnings.warn(f"reference: a slot turns at up to {omega:.3g} rad/s, above the omega_max = {om_tab:.3g} rad/s "
                          f"{where} was built for; the online step serves the turn, the value does not bound it "
                          f"(a covering table: {cmd} --set solver.omega_max={omega:.3g})", stacklevel=3)
