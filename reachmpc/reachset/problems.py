"""The NAUV value-function problem in the slot frame (seed eqs. 2.2, 2.8; docs/design.md sec. 7-8).

Error state relative to the vehicle's formation slot (pose ``p_s, psi_s``, speed ``U_s``, turn
rate ``omega_s``)::

    e_p = R(psi_s)^T (p - p_s),  e_psi = psi - psi_s
    de_p/dt   = R(e_psi) [u, v] - [U_s, 0] - omega_s S e_p,   S e = (-e_2, e_1)
    de_psi/dt = r - omega_s

``omega_s`` is a bounded disturbance, ``|omega_s| <= omega_max`` (the maximising player), so the
value is valid for every slot motion of the scenario. Two problems:

* ``kinematic3``: state ``(e_along, e_cross, e_psi)``, controls the kinematic commands
  ``w = (u - U_s, r)`` with ``v = 0``; control-affine with a state-dependent ``G``::

      f0 = [U_s (cos e_psi - 1), U_s sin e_psi, 0],  G = [[cos e_psi, 0], [sin e_psi, 0], [0, 1]]

  running cost ``q(e) + R_kin,u w_u^2 + R_kin,r w_r^2`` with ``R_kin = diag(R_u k_u^2, R_r k_r^2)``,
  ``k_u = -(X_u + 2 X_uu U_s)``, ``k_r = -N_r`` (the steady damping slopes, sec. 7).
* ``full6``: state ``(e_along, e_cross, e_psi, u, v, r)``, control ``w = tau - tau_trim(U_s)``,
  dynamics :func:`reachmpc.vehicle.model.control_affine` (the one definition, eq. 2.1) evaluated at pose
  ``(0, 0, e_psi)``, with ``[U_s, 0]`` subtracted from the position rows; running cost
  ``q(e) + w' R w`` with the scenario's ``R``.
* ``yaw4``: state ``(e_along, e_cross, e_psi, r)``, controls ``w = (u - U_s, tau_r)`` (kinematic
  surge command, yaw moment in N m), ``v = 0``; the position/heading rows are kinematic3's with
  ``r`` a state, the yaw row is (2.1)'s at ``v = 0`` (``m33 rdot = tau_r + N_r r + N_rr |r| r``),
  both taken from :func:`reachmpc.vehicle.model.control_affine` at ``(0, 0, e_psi, U_s, 0, r)``::

      f0 = [U_s (cos e_psi - 1), U_s sin e_psi, r, (N_r r + N_rr |r| r) / m33]
      G  = [[cos e_psi, 0], [sin e_psi, 0], [0, 0], [0, 1 / m33]]

  running cost ``q(e) + R_kin,u w_u^2 + R_r tau_r^2`` (``R_r`` the scenario's yaw-moment weight).

Each problem is one class (a :class:`SlotFrameProblem` subclass registered in :data:`PROBLEMS`
with :func:`register`); it declares its axes, controls, bounds and weights, dynamics pieces and
what the online step needs, so the precompute job, the table contract
(:mod:`reachmpc.reachset.spec`) and the controller never branch on a problem name.

Heading cost: ``Q_psi * 2 (1 - cos e_psi)`` (equal to ``Q_psi e_psi^2`` to fourth order and
periodic, so the periodic heading axis carries a smooth cost).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from reachmpc.vehicle.model import VehicleParams, control_affine

#: every registered slot-frame problem, by name (see :func:`register`)
PROBLEMS: dict[str, type] = {}


def register(cls):
    """Class decorator: add a :class:`SlotFrameProblem` subclass to :data:`PROBLEMS` under ``cls.name``."""
    if not (isinstance(cls, type) and issubclass(cls, SlotFrameProblem)):
        raise TypeError(f"register: expected a SlotFrameProblem subclass, got {cls!r}")
    old = PROBLEMS.get(cls.name)
    if old is not None and (old.__module__, old.__qualname__) != (cls.__module__, cls.__qualname__):
        raise ValueError(f"problem {cls.name!r} is already registered ({old.__module__}.{old.__qualname__})")
    PROBLEMS[cls.name] = cls
    return cls


def problem_class(name: str) -> type:
    """The registered problem class ``name``; ``ValueError`` naming the choices otherwise."""
    if name not in PROBLEMS:
        raise ValueError(f"problem: must be one of {tuple(PROBLEMS)}, got {name!r}")
    return PROBLEMS[name]


def steady_speed(p: VehicleParams, thrust: float) -> float:
    """Steady surge speed at constant ``thrust`` (``X_u u + X_uu u^2 + thrust = 0``, ``u >= 0``)."""
    a, b = -p.X_uu, -p.X_u
    if a == 0:
        return thrust / b if b > 0 else math.inf
    return (-b + math.sqrt(b * b + 4 * a * thrust)) / (2 * a)


def steady_yaw_rate(p: VehicleParams) -> float:
    """Steady yaw rate the fins hold: ``N_r r + N_rr r |r| + tau_r_max = 0`` (design sec. 7)."""
    a, b = -p.N_rr, -p.N_r
    r = p.tau_r_max / b if a == 0 else (-b + math.sqrt(b * b + 4 * a * p.tau_r_max)) / (2 * a)
    return min(r, p.r_max)


def kinematic_weights(p: VehicleParams, R, U_s: float) -> tuple[float, float]:
    """``R_kin = (R_u k_u^2, R_r k_r^2)``: effort weights mapped to ``(u - U_s, r)`` (sec. 7)."""
    k_u = -(p.X_u + 2.0 * p.X_uu * U_s)
    k_r = -p.N_r if p.N_r != 0 else 2.0 * -p.N_rr * 0.1  # REMUS has no linear yaw damping
    return float(R[0] * k_u**2), float(R[1] * k_r**2)


@dataclass(frozen=True)
class GridAxis:
    """One value-table axis a problem declares.

    ``column``: which column of the 6-state slot-frame error ``(e_along, e_cross, e_psi, u, v, r)``
    the axis is. A periodic axis spans ``[-period / 2, period / 2)`` and the precompute TOML gives
    its node count; the others take ``[lo, hi, n]``. ``default``: the TOML value when the key is
    absent (``None``: required).
    """

    name: str
    units: str
    column: int
    periodic: bool = False
    period: float = 0.0
    default: object = None


E_ALONG = GridAxis("e_along", "m", 0, default=(-20.0, 20.0, 81))
E_CROSS = GridAxis("e_cross", "m", 1, default=(-20.0, 20.0, 81))
E_PSI = GridAxis("e_psi", "rad", 2, periodic=True, period=2 * math.pi, default=48)
U_AXIS = GridAxis("u", "m/s", 3)
V_AXIS = GridAxis("v", "m/s", 4)
R_AXIS = GridAxis("r", "rad/s", 5)


@dataclass(frozen=True)
class SlotFrameProblem:
    """Everything (2.8) needs in the slot frame: dynamics pieces, bounds and the running cost.

    Subclasses set the class attributes ``name``, ``grid_axes`` (:class:`GridAxis` per table axis),
    ``control_names``/``control_units``, ``velocity_consistency`` (whether the table's ``u_opt``
    feeds the online step's velocity-consistency term, design sec. 7) and ``constant_G``, and
    implement :meth:`control_box` (weights and bounds of ``w``), :meth:`f0` and :meth:`G`.
    ``axis_names``, ``axis_units``, ``state_columns`` and ``periodic_axes`` follow from
    ``grid_axes``.
    """

    name: ClassVar[str] = ""
    grid_axes: ClassVar[tuple] = ()
    control_names: ClassVar[tuple] = ()
    control_units: ClassVar[tuple] = ()
    velocity_consistency: ClassVar[bool] = False
    constant_G: ClassVar[bool] = False
    heading_cost: ClassVar[str] = "Q_psi * 2 (1 - cos e_psi)"
    axis_names: ClassVar[tuple] = ()
    axis_units: ClassVar[tuple] = ()
    state_columns: ClassVar[tuple] = ()
    periodic_axes: ClassVar[tuple] = ()

    params: VehicleParams
    U_s: float
    Q: tuple[float, float, float]
    R: tuple[float, float]  # weights on the controls w (see control_box)
    u_lb: tuple[float, ...]
    u_ub: tuple[float, ...]
    omega_max: float
    tau_trim: tuple[float, float]

    def __init_subclass__(cls, **kw):
        super().__init_subclass__(**kw)
        ax = cls.grid_axes
        cls.axis_names = tuple(a.name for a in ax)
        cls.axis_units = tuple(a.units for a in ax)
        cls.state_columns = tuple(a.column for a in ax)
        cls.periodic_axes = tuple(i for i, a in enumerate(ax) if a.periodic)

    # -- construction ------------------------------------------------------------------------
    @classmethod
    def control_box(cls, p: VehicleParams, cost_R, U: float, trim) -> tuple[tuple, tuple, tuple]:
        """``(R, lb, ub)``: weights and bounds of the controls ``w`` for scenario weights ``cost_R``."""
        raise NotImplementedError

    @classmethod
    def build(cls, params: VehicleParams, U_s: float, Q, cost_R, omega_max: float) -> "SlotFrameProblem":
        """The problem for vehicle ``params`` at slot speed ``U_s`` with the scenario weights ``Q``, ``cost_R``."""
        p = params
        U = float(U_s)
        trim = (p.trim_thrust(U), 0.0)
        if not (p.tau_u_min <= trim[0] <= p.tau_u_max):
            raise ValueError(f"reference speed {U} m/s needs thrust {trim[0]:.2f} N, outside the actuator box")
        R, lb, ub = cls.control_box(p, cost_R, U, trim)
        return cls(p, U, tuple(float(q) for q in Q), R, lb, ub, float(omega_max), trim)

    @classmethod
    def from_scenario(cls, scenario, omega_max: float, U_s: float | None = None) -> "SlotFrameProblem":
        """Build the problem from a scenario (vehicle, ``cost.Q``, ``cost.R``, speed)."""
        U = float(scenario.reference.speed if U_s is None else U_s)
        return cls.build(scenario.params, U, scenario.cost.Q, scenario.cost.R, omega_max)

    @property
    def kind(self) -> str:
        return self.name

    @property
    def ndim(self) -> int:
        return len(self.grid_axes)

    # -- pieces, array-namespace generic (NumPy for rollouts, jax.numpy in the solver) ---------
    def f0(self, x, xp=np):
        raise NotImplementedError

    def G(self, x, xp=np):
        raise NotImplementedError

    def G_d(self, x, xp=np):
        """Disturbance column for ``omega_s``: ``(e_cross, -e_along, -1, 0...)``."""
        cols = [x[..., 1], -x[..., 0], -xp.ones_like(x[..., 0])]
        cols += [xp.zeros_like(x[..., 0])] * (self.ndim - 3)
        return xp.stack(cols, axis=-1)[..., None]

    def state_cost(self, x, xp=np):
        qa, qc, qp = self.Q
        return qa * x[..., 0] ** 2 + qc * x[..., 1] ** 2 + 2.0 * qp * (1.0 - xp.cos(x[..., 2]))

    def running_cost(self, x, w, xp=np):
        """``l(e, w)`` of (2.2) in the slot frame."""
        return self.state_cost(x, xp) + self.R[0] * w[..., 0] ** 2 + self.R[1] * w[..., 1] ** 2

    def rhs(self, x, w, omega=0.0, xp=np):
        """``de/dt`` for controls ``w`` and slot turn rate ``omega`` (NumPy rollouts)."""
        G = self.G(x, xp)
        Gw = w @ G.T if G.ndim == 2 else (G @ w[..., None])[..., 0]
        return self.f0(x, xp) + Gw + omega * self.G_d(x, xp)[..., 0]

    def hjb_dynamics(self):
        """The :class:`reachmpc.hjb.ControlAffineDynamics` of (2.8) for this problem."""
        from reachmpc import hjb

        G = self.G(np.zeros(self.ndim)) if self.constant_G else (lambda x: self.G(x, _ns(x)))
        kw = {}
        if self.omega_max > 0:
            kw = dict(d_G=lambda x: self.G_d(x, _ns(x)), d_lb=[-self.omega_max], d_ub=[self.omega_max])
        return hjb.ControlAffineDynamics(
            f0=lambda x: self.f0(x, _ns(x)),
            G=G,
            u_lb=list(self.u_lb),
            u_ub=list(self.u_ub),
            R=list(self.R),
            running_cost=lambda x: self.state_cost(x, _ns(x)),
            control_mode="min",
            **kw,
        )


def _kinematic_speed_box(p: VehicleParams, U: float):
    return steady_speed(p, max(p.tau_u_min, 0.0)), steady_speed(p, p.tau_u_max)


@register
@dataclass(frozen=True)
class Kinematic3(SlotFrameProblem):
    """``(e_along, e_cross, e_psi)``, kinematic commands ``w = (u - U_s, r)``, ``v = 0``."""

    name: ClassVar[str] = "kinematic3"
    grid_axes: ClassVar[tuple] = (E_ALONG, E_CROSS, E_PSI)
    control_names: ClassVar[tuple] = ("u - U_s", "r")
    control_units: ClassVar[tuple] = ("m/s", "rad/s")
    velocity_consistency: ClassVar[bool] = True

    @classmethod
    def control_box(cls, p, cost_R, U, trim):
        u_min, u_max = _kinematic_speed_box(p, U)
        r_ss = steady_yaw_rate(p)
        R = kinematic_weights(p, cost_R, U)
        return R, (u_min - U, -r_ss), (u_max - U, r_ss)

    def f0(self, x, xp=np):
        U = self.U_s
        c, s = xp.cos(x[..., 2]), xp.sin(x[..., 2])
        z = xp.zeros_like(c)
        return xp.stack([U * (c - 1.0), U * s, z], axis=-1)

    def G(self, x, xp=np):
        c, s = xp.cos(x[..., 2]), xp.sin(x[..., 2])
        z, o = xp.zeros_like(c), xp.ones_like(c)
        return xp.stack([xp.stack([c, z], -1), xp.stack([s, z], -1), xp.stack([z, o], -1)], -2)


@register
@dataclass(frozen=True)
class Full6(SlotFrameProblem):
    """``(e_along, e_cross, e_psi, u, v, r)``, ``w = tau - tau_trim(U_s)``, dynamics of (2.1)."""

    name: ClassVar[str] = "full6"
    grid_axes: ClassVar[tuple] = (E_ALONG, E_CROSS, E_PSI, U_AXIS, V_AXIS, R_AXIS)
    control_names: ClassVar[tuple] = ("tau_u - tau_trim", "tau_r")
    control_units: ClassVar[tuple] = ("N", "N m")
    constant_G: ClassVar[bool] = True

    @classmethod
    def control_box(cls, p, cost_R, U, trim):
        R = tuple(float(r) for r in cost_R)
        return R, (p.tau_u_min - trim[0], -p.tau_r_max), (p.tau_u_max - trim[0], p.tau_r_max)

    def f0(self, x, xp=np):
        U = self.U_s
        f0m, _ = control_affine(self.params, xp=xp)
        _, Gm = control_affine(self.params)  # constant 6 x 2, NumPy
        trim = xp.asarray(Gm @ np.asarray(self.tau_trim), dtype=x.dtype)
        f = f0m(x) + trim  # model kinematics at pose (0, 0, e_psi); w = tau - tau_trim
        shift = np.zeros(6)
        shift[0] = U
        return f - xp.asarray(shift, dtype=x.dtype)

    def G(self, x, xp=np):
        _, Gm = control_affine(self.params)
        return np.asarray(Gm)


@register
@dataclass(frozen=True)
class Yaw4(SlotFrameProblem):
    """``(e_along, e_cross, e_psi, r)``, ``w = (u - U_s, tau_r)``, ``v = 0``."""

    name: ClassVar[str] = "yaw4"
    grid_axes: ClassVar[tuple] = (E_ALONG, E_CROSS, E_PSI, R_AXIS)
    control_names: ClassVar[tuple] = ("u - U_s", "tau_r")
    control_units: ClassVar[tuple] = ("m/s", "N m")

    @classmethod
    def control_box(cls, p, cost_R, U, trim):
        u_min, u_max = _kinematic_speed_box(p, U)
        R = (kinematic_weights(p, cost_R, U)[0], float(cost_R[1]))
        return R, (u_min - U, -p.tau_r_max), (u_max - U, p.tau_r_max)

    def f0(self, x, xp=np):
        U = self.U_s
        f0m, _ = control_affine(self.params, xp=xp)
        z = xp.zeros_like(x[..., 0])
        x6 = xp.stack([z, z, x[..., 2], z + U, z, x[..., 3]], axis=-1)  # pose (0,0,e_psi), v = 0
        f = f0m(x6)
        return xp.stack([f[..., 0] - U, f[..., 1], f[..., 2], f[..., 5]], axis=-1)

    def G(self, x, xp=np):
        _, Gm = control_affine(self.params)  # yaw row: d rdot / d tau_r = 1 / m33
        c, s = xp.cos(x[..., 2]), xp.sin(x[..., 2])
        z = xp.zeros_like(c)
        b = z + float(Gm[5, 1])
        return xp.stack([xp.stack([c, z], -1), xp.stack([s, z], -1), xp.stack([z, z], -1),
                         xp.stack([z, b], -1)], -2)


def _ns(x):
    """``numpy`` for NumPy input (control extraction), ``jax.numpy`` inside the solver."""
    if isinstance(x, np.ndarray):
        return np
    import jax.numpy as jnp

    return jnp


def make_problem(kind: str, scenario, omega_max: float, U_s: float | None = None) -> SlotFrameProblem:
    """Build the registered slot-frame problem ``kind`` from a scenario (vehicle, ``cost.Q``, ``cost.R``, speed)."""
    return problem_class(kind).from_scenario(scenario, omega_max, U_s)


def scenario_turn_rate(scenario, samples: int = 2001) -> float:
    """Largest slot turn rate ``|omega_s|`` over the scenario (all slots), rad/s."""
    t = np.linspace(0.0, scenario.duration, samples)
    xs, _ = scenario.reference_states(t)
    return float(np.max(np.abs(xs[..., 5])))
