"""The NAUV horizontal-plane model, seed eq. (2.1), written once.

State ``x = [x, y, psi, u, v, r]`` (NED position in m, yaw in rad, surge and sway in m/s, yaw
rate in rad/s), input ``tau = [tau_u, tau_r]`` (surge thrust in N, yaw moment in N m). Arrays carry
the state on their **last** axis, so one call evaluates a single vehicle, a batch of vehicles or a
whole HJB grid.

Sign convention
---------------
The seed prints (2.1) with its three Coriolis signs flipped relative to its own kinematics
(``psi_dot = r``). We use the standard 3-DOF manoeuvring form (Fossen, *Handbook of Marine Craft
Hydrodynamics and Motion Control*, 2011, ch. 6), all added-mass and drag coefficients negative::

    m11 = m - X_udot,  m22 = m - Y_vdot,  m33 = I_zz - N_rdot
    m11 udot = tau_u + m22 v r + X_u u + X_uu |u| u
    m22 vdot =       - m11 u r + Y_v v + Y_vv |v| v
    m33 rdot = tau_r - (m22 - m11) u v + N_r r + N_rr |r| r
    xdot = u cos(psi) - v sin(psi) + c_x,  ydot = u sin(psi) + v cos(psi) + c_y,  psidot = r

with an optional constant, irrotational water current ``(c_x, c_y)`` (NED, m/s): then ``u, v``
are velocities relative to the water and the kinetics are unchanged (Fossen 2011, sec. 10.3).
Physical check: with ``u > 0, r > 0`` the hull slips outward, ``vdot < 0``.

One definition, two array libraries
-----------------------------------
:func:`dynamics` takes the array namespace ``xp`` (``numpy`` or ``jax.numpy``) so the simulator,
the linearisation and the JAX HJB solver all evaluate the same expressions. The input enters
affinely; :func:`control_affine` splits ``f(x, tau) = f0(x) + G tau`` from this same function.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

STATE_NAMES = ("x", "y", "psi", "u", "v", "r")
STATE_UNITS = ("m", "m", "rad", "m/s", "m/s", "rad/s")
INPUT_NAMES = ("tau_u", "tau_r")
INPUT_UNITS = ("N", "N m")
NX, NU = 6, 2


@dataclass(frozen=True)
class VehicleParams:
    """Coefficients and actuator bounds of one vehicle (SI units, Fossen's sign convention).

    Added-mass (``*_dot``) and drag (``X_u``, ``X_uu``, ...) coefficients are negative. The
    actuator box ``[tau_u_min, tau_u_max] x [-tau_r_max, tau_r_max]`` is part of the parameter set
    because both controllers and the HJB Hamiltonian use it.
    """

    name: str
    m: float
    I_zz: float
    X_udot: float
    Y_vdot: float
    N_rdot: float
    X_u: float
    Y_v: float
    N_r: float
    X_uu: float
    Y_vv: float
    N_rr: float
    tau_u_min: float
    tau_u_max: float
    tau_r_max: float
    r_max: float
    u_cruise: float
    source: str = field(default="", compare=False)

    def __post_init__(self):
        for f in dataclasses.fields(self):
            if f.name in ("name", "source"):
                continue
            val = getattr(self, f.name)
            if not isinstance(val, (int, float)) or isinstance(val, bool) or not math.isfinite(val):
                raise ValueError(
                    f"vehicle parameter '{f.name}' must be a finite number, got {val!r}"
                )
        for pos in ("m", "I_zz", "tau_u_max", "tau_r_max", "r_max", "u_cruise"):
            if getattr(self, pos) <= 0:
                raise ValueError(
                    f"vehicle parameter '{pos}' must be > 0, got {getattr(self, pos)!r}"
                )
        for neg in ("X_udot", "Y_vdot", "N_rdot", "X_u", "Y_v", "N_r", "X_uu", "Y_vv", "N_rr"):
            if getattr(self, neg) > 0:
                raise ValueError(
                    f"vehicle parameter '{neg}' must be <= 0 in Fossen's convention "
                    f"(added mass and drag are negative), got {getattr(self, neg)!r}"
                )
        if self.tau_u_min >= self.tau_u_max:
            raise ValueError("vehicle parameter 'tau_u_min' must be below 'tau_u_max'")

    @property
    def m11(self) -> float:
        return self.m - self.X_udot

    @property
    def m22(self) -> float:
        return self.m - self.Y_vdot

    @property
    def m33(self) -> float:
        return self.I_zz - self.N_rdot

    @property
    def tau_lb(self) -> np.ndarray:
        return np.array([self.tau_u_min, -self.tau_r_max])

    @property
    def tau_ub(self) -> np.ndarray:
        return np.array([self.tau_u_max, self.tau_r_max])

    def trim_thrust(self, u: float) -> float:
        """Surge thrust that holds straight cruise at speed ``u`` (v = r = 0)."""
        return -(self.X_u * u + self.X_uu * abs(u) * u)

    def steady_sway(self, u, r):
        """Sway speed at which the sway row of (2.1) is in equilibrium for surge ``u`` and yaw rate
        ``r`` (arrays broadcast): ``-m11 u r + Y_v v + Y_vv |v| v = 0``. A vehicle that holds a turn
        slides sideways at this speed; the reference of :mod:`reachmpc.mission.reference` carries
        ``v = 0`` (the sway is unactuated). With ``Y_v, Y_vv <= 0`` the left side falls strictly
        with ``v``: the root is ``v = -sign(a) w``, ``|Y_vv| w^2 + |Y_v| w = |a|``, ``a = m11 u r``."""
        a = self.m11 * np.asarray(u, float) * np.asarray(r, float)
        yv, yvv = abs(self.Y_v), abs(self.Y_vv)
        if yvv > 0.0:
            w = (np.sqrt(yv * yv + 4.0 * yvv * np.abs(a)) - yv) / (2.0 * yvv)
        else:
            w = np.abs(a) / yv
        return -np.sign(a) * w

    def replace(self, **changes) -> "VehicleParams":
        return dataclasses.replace(self, **changes)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


#: LSTS LAUV, the NAUV's family. LSTS/dune ``etc/common/vsim-models.ini`` section
#: ``[VSIM/Model/lauv]`` (inertia diagonal 19/34/34 = m - X_udot etc. with m = 18 kg; linear and
#: quadratic drag), max thrust 12 N (``etc/auv/simulator.ini``), fin yaw moment about 4.4 u^2 N m
#: (2 fins, arm 0.455 m, lift coefficient 9.64, 25 deg; evaluated at the 1 m/s cruise), heading
#: rate cap 30 deg/s (DUNE autopilot, ``etc/auv/control.ini``). Collected in
#: shared/reference/vehicle_and_channel.md. Forward-only thrust is our conservative choice.
LAUV = VehicleParams(
    name="LAUV",
    m=18.0,
    I_zz=2.1,
    X_udot=-1.0,
    Y_vdot=-16.0,
    N_rdot=0.0,
    X_u=-2.4,
    Y_v=-23.0,
    N_r=-9.7,
    X_uu=-2.4,
    Y_vv=-80.0,
    N_rr=-9.1,
    tau_u_min=0.0,
    tau_u_max=12.0,
    tau_r_max=4.4,
    r_max=math.radians(30.0),
    u_cruise=1.0,
    source="LSTS/dune etc/common/vsim-models.ini [VSIM/Model/lauv]; etc/auv/simulator.ini",
)

#: REMUS 100, Prestero, "Verification of a six-degree of freedom simulation model for the REMUS
#: AUV", MIT MS thesis, 2001 (quadratic drag only; no linear terms given, so they are 0 here).
#: Max thrust 3.86 N at 1500 rpm; fin yaw moment about 1.46 u^2 N m, evaluated at 1 m/s.
REMUS100 = VehicleParams(
    name="REMUS100",
    m=30.48,
    I_zz=3.45,
    X_udot=-0.93,
    Y_vdot=-35.5,
    N_rdot=-4.88,
    X_u=0.0,
    Y_v=0.0,
    N_r=0.0,
    X_uu=-1.62,
    Y_vv=-131.0,
    N_rr=-94.0,
    tau_u_min=0.0,
    tau_u_max=3.86,
    tau_r_max=1.46,
    r_max=math.radians(30.0),
    u_cruise=1.0,
    source="Prestero 2001, MIT MS thesis, tables of hydrodynamic coefficients",
)

PARAMETER_SETS = {"LAUV": LAUV, "REMUS100": REMUS100}


def get_params(name: str) -> VehicleParams:
    """Look up a named parameter set (``LAUV`` or ``REMUS100``)."""
    try:
        return PARAMETER_SETS[name]
    except KeyError:
        raise ValueError(
            f"unknown vehicle '{name}': choose one of {sorted(PARAMETER_SETS)}"
        ) from None


def dynamics(x, tau, p: VehicleParams, current=(0.0, 0.0), xp=np):
    """Seed eq. (2.1) in the standard sign convention: ``xdot = f(x, tau)``.

    ``x[..., 6]`` and ``tau[..., 2]`` broadcast against each other; ``xp`` is the array namespace
    (``numpy`` or ``jax.numpy``). ``current`` is the constant NED water current in m/s.
    """
    psi, u, v, r = x[..., 2], x[..., 3], x[..., 4], x[..., 5]
    tau_u, tau_r = tau[..., 0], tau[..., 1]
    c, s = xp.cos(psi), xp.sin(psi)
    m11, m22, m33 = p.m11, p.m22, p.m33
    xdot = u * c - v * s + current[0]
    ydot = u * s + v * c + current[1]
    udot = (tau_u + m22 * v * r + p.X_u * u + p.X_uu * xp.abs(u) * u) / m11
    vdot = (-m11 * u * r + p.Y_v * v + p.Y_vv * xp.abs(v) * v) / m22
    rdot = (tau_r - (m22 - m11) * u * v + p.N_r * r + p.N_rr * xp.abs(r) * r) / m33
    return xp.stack(xp.broadcast_arrays(xdot, ydot, r, udot, vdot, rdot), axis=-1)


def control_affine(p: VehicleParams, current=(0.0, 0.0), xp=np):
    """Split :func:`dynamics` as ``f(x, tau) = f0(x) + G tau`` (``G`` is constant, ``6 x 2``).

    Both parts are derived from :func:`dynamics` itself (the input enters affinely), so the HJB
    solver's Hamiltonian uses the same equations as the simulator.
    """
    zero = np.zeros(NU)
    origin = np.zeros(NX)
    G = np.stack(
        [dynamics(origin, e, p) - dynamics(origin, zero, p) for e in np.eye(NU)], axis=-1
    )

    def f0(x):
        return dynamics(x, xp.zeros(x.shape[:-1] + (NU,), dtype=x.dtype), p, current, xp)

    return f0, xp.asarray(G)


def kinetic_energy(x, p: VehicleParams):
    """``0.5 (m11 u^2 + m22 v^2 + m33 r^2)`` in J: non-increasing along (2.1) with tau = 0."""
    u, v, r = x[..., 3], x[..., 4], x[..., 5]
    return 0.5 * (p.m11 * u**2 + p.m22 * v**2 + p.m33 * r**2)


def rk4_step(x, tau, dt: float, p: VehicleParams, current=(0.0, 0.0), accel=None):
    """One classical Runge-Kutta 4 step of :func:`dynamics` (NumPy), input held constant.

    ``accel`` (same shape as ``x``) is an additive, constant-over-the-step disturbance on
    ``xdot`` (used by the simulator for the process noise on the body velocities).
    """

    def f(z):
        d = dynamics(z, tau, p, current)
        return d if accel is None else d + accel

    k1 = f(x)
    k2 = f(x + 0.5 * dt * k1)
    k3 = f(x + 0.5 * dt * k2)
    k4 = f(x + dt * k3)
    return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def jacobians(x, tau, p: VehicleParams):
    """Analytic Jacobians ``A = df/dx`` (``...x6x6``) and ``B = df/dtau`` (``...x6x2``) of (2.1).

    Hand-derived from :func:`dynamics`; tests check them against JAX autodiff of :func:`dynamics`
    and finite differences. ``d(|a| a)/da = 2 |a|``. Batched over leading axes.
    """
    x = np.asarray(x, dtype=float)
    psi, u, v, r = x[..., 2], x[..., 3], x[..., 4], x[..., 5]
    c, s = np.cos(psi), np.sin(psi)
    m11, m22, m33 = p.m11, p.m22, p.m33
    A = np.zeros(x.shape[:-1] + (NX, NX))
    A[..., 0, 2] = -u * s - v * c
    A[..., 0, 3] = c
    A[..., 0, 4] = -s
    A[..., 1, 2] = u * c - v * s
    A[..., 1, 3] = s
    A[..., 1, 4] = c
    A[..., 2, 5] = 1.0
    A[..., 3, 3] = (p.X_u + 2.0 * p.X_uu * np.abs(u)) / m11
    A[..., 3, 4] = m22 * r / m11
    A[..., 3, 5] = m22 * v / m11
    A[..., 4, 3] = -m11 * r / m22
    A[..., 4, 4] = (p.Y_v + 2.0 * p.Y_vv * np.abs(v)) / m22
    A[..., 4, 5] = -m11 * u / m22
    A[..., 5, 3] = -(m22 - m11) * v / m33
    A[..., 5, 4] = -(m22 - m11) * u / m33
    A[..., 5, 5] = (p.N_r + 2.0 * p.N_rr * np.abs(r)) / m33
    B = np.zeros(x.shape[:-1] + (NX, NU))
    B[..., 3, 0] = 1.0 / m11
    B[..., 5, 1] = 1.0 / m33
    return A, B


# ---------------------------------------------------------------------------------------------
# Compiled twin of (2.1) for the simulator and the LQ MPC's rollout (numba, scalar loops).
#
# The expressions below are those of :func:`dynamics`, :func:`rk4_step` and :func:`jacobians`
# with the same operation order (left-to-right products, the same sums), so the results agree
# bit for bit with the NumPy definition on the same machine (tests/test_model_compiled.py checks
# this over random states); :func:`dynamics` stays the one definition, these are its twin.
# ---------------------------------------------------------------------------------------------

import numba as _nb  # noqa: E402


def packed_params(p: VehicleParams) -> np.ndarray:
    """The coefficients the compiled twin reads, in the order
    ``[m11, m22, m33, X_u, X_uu, Y_v, Y_vv, N_r, N_rr]`` (float64)."""
    return np.array([p.m11, p.m22, p.m33, p.X_u, p.X_uu, p.Y_v, p.Y_vv, p.N_r, p.N_rr], float)


@_nb.njit(cache=True, nogil=True)
def dynamics_into(x, tau, prm, cx, cy, out):
    """Compiled :func:`dynamics` of one vehicle: ``out[:] = f(x, tau)`` (``x`` (6,), ``tau``
    (2,), ``prm`` from :func:`packed_params`, current ``(cx, cy)``)."""
    m11, m22, m33 = prm[0], prm[1], prm[2]
    psi, u, v, r = x[2], x[3], x[4], x[5]
    c, s = math.cos(psi), math.sin(psi)
    out[0] = u * c - v * s + cx
    out[1] = u * s + v * c + cy
    out[2] = r
    out[3] = (tau[0] + m22 * v * r + prm[3] * u + prm[4] * abs(u) * u) / m11
    out[4] = (-m11 * u * r + prm[5] * v + prm[6] * abs(v) * v) / m22
    out[5] = (tau[1] - (m22 - m11) * u * v + prm[7] * r + prm[8] * abs(r) * r) / m33


@_nb.njit(cache=True, nogil=True)
def rk4_into(x, tau, dt, prm, cx, cy, accel, out):
    """Compiled :func:`rk4_step` for ``n`` vehicles: ``x`` (n, 6), ``tau`` (n, 2), ``accel``
    (n, 6) constant additive disturbance on ``xdot``; writes ``out`` (n, 6)."""
    h2, h6 = 0.5 * dt, dt / 6.0
    k1 = np.empty(6)
    k2 = np.empty(6)
    k3 = np.empty(6)
    k4 = np.empty(6)
    z = np.empty(6)
    for i in range(x.shape[0]):
        xi, ti, ai = x[i], tau[i], accel[i]
        dynamics_into(xi, ti, prm, cx, cy, k1)
        for j in range(6):
            k1[j] = k1[j] + ai[j]
            z[j] = xi[j] + h2 * k1[j]
        dynamics_into(z, ti, prm, cx, cy, k2)
        for j in range(6):
            k2[j] = k2[j] + ai[j]
            z[j] = xi[j] + h2 * k2[j]
        dynamics_into(z, ti, prm, cx, cy, k3)
        for j in range(6):
            k3[j] = k3[j] + ai[j]
            z[j] = xi[j] + dt * k3[j]
        dynamics_into(z, ti, prm, cx, cy, k4)
        for j in range(6):
            k4[j] = k4[j] + ai[j]
            out[i, j] = xi[j] + h6 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])


@_nb.njit(cache=True, nogil=True)
def jacobians_into(x, prm, A, B):
    """Compiled :func:`jacobians` of one vehicle: fills ``A`` (6, 6) and ``B`` (6, 2)."""
    m11, m22, m33 = prm[0], prm[1], prm[2]
    psi, u, v, r = x[2], x[3], x[4], x[5]
    c, s = math.cos(psi), math.sin(psi)
    A[:, :] = 0.0
    B[:, :] = 0.0
    A[0, 2] = -u * s - v * c
    A[0, 3] = c
    A[0, 4] = -s
    A[1, 2] = u * c - v * s
    A[1, 3] = s
    A[1, 4] = c
    A[2, 5] = 1.0
    A[3, 3] = (prm[3] + 2.0 * prm[4] * abs(u)) / m11
    A[3, 4] = m22 * r / m11
    A[3, 5] = m22 * v / m11
    A[4, 3] = -m11 * r / m22
    A[4, 4] = (prm[5] + 2.0 * prm[6] * abs(v)) / m22
    A[4, 5] = -m11 * u / m22
    A[5, 3] = -(m22 - m11) * v / m33
    A[5, 4] = -(m22 - m11) * u / m33
    A[5, 5] = (prm[7] + 2.0 * prm[8] * abs(r)) / m33
    B[3, 0] = 1.0 / m11
    B[5, 1] = 1.0 / m33


_NO_ACCEL = np.zeros((1, NX))


def rk4_step_compiled(x, tau, dt: float, p: VehicleParams, current=(0.0, 0.0), accel=None):
    """:func:`rk4_step` of one vehicle (``x`` (6,), ``tau`` (2,)) through :func:`rk4_into`:
    same signature and bit-identical result, without NumPy's per-call dispatch (for callers that
    integrate one vehicle in a Python loop, e.g. a neighbour model)."""
    out = np.empty((1, NX))
    acc = _NO_ACCEL if accel is None else np.asarray(accel, float).reshape(1, NX)
    rk4_into(np.asarray(x, float).reshape(1, NX), np.asarray(tau, float).reshape(1, NU), float(dt),
             packed_params(p), float(current[0]), float(current[1]), acc, out)
    return out[0]
