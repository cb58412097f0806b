"""The linear-regime core of the value function (issue 9 items 1-2; docs/design.md sec. 7.2).

Near ``e = 0`` the slot-frame problem of (2.8) is a discounted linear-quadratic problem: with the
dynamics linearised about the slot's straight cruise, the cost-to-go is ``x' P x`` with ``P`` the
stabilising solution of the discounted algebraic Riccati equation

    (A - lam/2 I)' P + P (A - lam/2 I) - P B R^-1 B' P + Q_x = 0,

``lam`` the table's discount rate (the HJB equation ``lam V = min_w [l + grad V . f]`` with a
quadratic ``V``). Two such cores are used online:

* ``P3`` of the table's own problem (``kinematic3``: state ``(e_along, e_cross, e_psi)``, commands
  ``(u - U_s, r)`` with the kinematic weights ``R_kin``): what the table's ``V`` equals near the
  origin, to second order (checked against the stored table in ``tests/test_lqr_core.py``);
* ``P6`` of the full six-state problem ``(e_along, e_cross, e_psi, u - U_s, v, r)`` with the
  scenario's force and moment weights ``R`` (dynamics (2.1) through
  :mod:`reachmpc.reachset.problems` ``full6``, the one model definition): the exact cost-to-go of
  the linearised vehicle, velocities and their transients included.

Both come from linearising :class:`reachmpc.reachset.problems.SlotFrameProblem` by central
differences at its equilibrium (``e = 0``, trim); no coefficient is re-typed here.

A finite-horizon table (``TableSpec.horizon``, ``[solver] horizon``; docs/design.md sec. 7.3) is
the time-to-go value ``V(e) = min int_0^H exp(-lam t) l dt`` with ``V = 0`` at the horizon; its
cores are the Riccati *differential* equation's solution at time-to-go ``H``
(:func:`finite_riccati`), the same quadratic the (2.8) march from ``V = 0`` produces in the linear
regime.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from reachmpc.reachset.problems import PROBLEMS


def linearise(problem, x0=None, omega: float = 0.0, h: float = 1e-6):
    """``(A, B)`` of ``de/dt = f0(e) + G(e) w + omega G_d(e)`` at ``x0`` (default: the
    equilibrium), ``w = 0``, slot turn rate ``omega``, by central differences of
    :meth:`SlotFrameProblem.rhs`."""
    n = problem.ndim
    x0 = _equilibrium(problem) if x0 is None else np.asarray(x0, float)
    m = len(problem.R)
    A, B = np.zeros((n, n)), np.zeros((n, m))
    w0 = np.zeros(m)
    for a in range(n):
        d = np.zeros(n)
        d[a] = h
        A[:, a] = (problem.rhs(x0 + d, w0, omega) - problem.rhs(x0 - d, w0, omega)) / (2 * h)
    for b in range(m):
        d = np.zeros(m)
        d[b] = h
        B[:, b] = (problem.rhs(x0, d, omega) - problem.rhs(x0, -d, omega)) / (2 * h)
    return A, B


def _equilibrium(problem):
    """Zero error at trim: the velocity axes (if any) at the slot's cruise ``(U_s, 0, 0)``."""
    x = np.zeros(problem.ndim)
    for a, col in enumerate(problem.state_columns):
        if col == 3:
            x[a] = problem.U_s
    return x


def discounted_riccati(A, B, Qx, R, discount: float):
    """``P`` of ``min int exp(-lam t) (x'Qx x + w'R w) dt`` for ``dx/dt = A x + B w``: the CARE
    with ``A - lam/2 I``. Raises ``ValueError`` when no stabilising solution exists."""
    n = A.shape[0]
    As = np.asarray(A, float) - 0.5 * float(discount) * np.eye(n)
    try:
        P = scipy.linalg.solve_continuous_are(As, np.asarray(B, float), np.asarray(Qx, float),
                                              np.diag(np.asarray(R, float)))
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ValueError(f"linear-regime core: the discounted Riccati equation has no stabilising solution ({exc})") from None
    return 0.5 * (P + P.T)


def finite_riccati(A, B, Qx, R, horizon: float, discount: float = 0.0):
    """``P(H)`` of ``min int_0^H exp(-lam t) (x'Qx x + w'R w) dt``, ``dx/dt = A x + B w``, free end
    (``V = 0`` at ``t = H``): the Riccati differential equation in time-to-go ``s``,

        dP/ds = As' P + P As - P B R^-1 B' P + Qx,   P(0) = 0,   As = A - lam/2 I,

    integrated from ``s = 0`` to ``H`` (scipy ``solve_ivp``, LSODA, rtol 1e-10). For ``H -> inf``
    and ``lam > 0`` it tends to :func:`discounted_riccati`. Raises ``ValueError`` for ``H <= 0`` or a
    non-finite solution."""
    import scipy.integrate

    H = float(horizon)
    if not (np.isfinite(H) and H > 0):
        raise ValueError(f"linear-regime core: the horizon must be a finite time > 0 s, got {horizon!r}")
    n = A.shape[0]
    As = np.asarray(A, float) - 0.5 * float(discount) * np.eye(n)
    B = np.asarray(B, float)
    S = B @ np.diag(1.0 / np.asarray(R, float)) @ B.T
    Qx = np.asarray(Qx, float)

    def rhs(_s, p):
        P = p.reshape(n, n)
        return (As.T @ P + P @ As - P @ S @ P + Qx).ravel()

    sol = scipy.integrate.solve_ivp(rhs, (0.0, H), np.zeros(n * n), method="LSODA", rtol=1e-10, atol=1e-12)
    P = sol.y[:, -1].reshape(n, n)
    if not sol.success or not np.all(np.isfinite(P)):
        raise ValueError(f"linear-regime core: the Riccati differential equation failed ({sol.message})")
    return 0.5 * (P + P.T)


def discrete_recursion(Phi, Psi, Qd, Rd, steps: int):
    """The finite-horizon Riccati recursion of ``min sum_(j=1..m) x_j' Qd x_j + w_(j-1)' Rd w_(j-1)``,
    ``x_(j+1) = Phi x_j + Psi w_j``, for ``m = 1 .. steps`` periods to go: ``(K, S)`` with ``K[m-1]``
    the first input's gain (``w_0 = -K x_0``) and ``S[m-1] = Qd + P_(m-1)`` (``P`` the cost-to-go,
    ``P_0 = 0``), both ``(steps, ...)``."""
    n, k = Psi.shape
    P = np.zeros((n, n))
    K, S = np.empty((int(steps), k, n)), np.empty((int(steps), n, n))
    for m in range(int(steps)):
        S[m] = Qd + P
        K[m] = np.linalg.solve(Rd + Psi.T @ S[m] @ Psi, Psi.T @ S[m] @ Phi)
        P = Phi.T @ S[m] @ Phi - Phi.T @ S[m] @ Psi @ K[m]
        P = 0.5 * (P + P.T)
    return K, S


def spec_riccati(A, B, Qx, R, spec):
    """The core of a table built to ``spec``: :func:`finite_riccati` at ``spec.horizon`` for a
    finite-horizon table, else the stationary :func:`discounted_riccati`."""
    horizon = getattr(spec, "horizon", None)
    if horizon is not None:
        return finite_riccati(A, B, Qx, R, horizon, spec.discount)
    return discounted_riccati(A, B, Qx, R, spec.discount)


def state_weight(problem):
    """``Q_x``: the problem's ``Q`` on ``(e_along, e_cross, e_psi)`` (the heading cost
    ``2 Q_psi (1 - cos e_psi)`` is ``Q_psi e_psi^2`` to second order), zero on velocity axes."""
    Qx = np.zeros((problem.ndim, problem.ndim))
    Qx[0, 0], Qx[1, 1], Qx[2, 2] = problem.Q
    return Qx


def problem_core(problem, discount: float, horizon=None):
    """``P`` of ``problem`` linearised at its equilibrium (see the module docstring); ``horizon``
    (s): the finite time-to-go core (:func:`finite_riccati`), ``None`` the stationary one."""
    A, B = linearise(problem)
    if horizon is not None:
        return finite_riccati(A, B, state_weight(problem), problem.R, horizon, discount)
    return discounted_riccati(A, B, state_weight(problem), problem.R, discount)


def cores(spec):
    """``(P_table, P6)`` for a table built to ``spec`` (a :class:`reachmpc.reachset.spec.TableSpec`:
    vehicle, slot speed, its ``Q`` (a formation mode's ``Q + mu L``), the scenario's ``R``,
    discount, horizon). ``P_table`` is the core of the table's own problem on its axes (deviations from the
    equilibrium), ``P6`` of the six-state problem at the same slot speed, on
    ``(e_along, e_cross, e_psi, u - U_s, v, r)``."""
    params, Q, U = spec.params(), tuple(spec.Q), float(spec.U_s)
    tab = PROBLEMS[spec.problem_name].build(params, U, Q, spec.R, 0.0)
    six = PROBLEMS["full6"].build(params, U, Q, spec.R, 0.0)
    h = getattr(spec, "horizon", None)
    return problem_core(tab, spec.discount, h), problem_core(six, spec.discount, h)


def grid_quadratic(P, grid_axes, periodic, x0=None):
    """``(z - x0)' P (z - x0)`` on the tensor grid of ``grid_axes`` (1-D node arrays); periodic
    axes (heading) use the wrapped coordinate in ``[-pi, pi)``."""
    mesh = np.meshgrid(*[np.asarray(a, float) for a in grid_axes], indexing="ij")
    z = np.stack(mesh, -1)
    if x0 is not None:
        z = z - np.asarray(x0, float)
    for a, per in enumerate(periodic):
        if per:
            z[..., a] = (z[..., a] + np.pi) % (2 * np.pi) - np.pi
    return np.einsum("...i,ij,...j->...", z, P, z)


_RESIDUALS: dict = {}


def residual_table(table):
    """``(V - q_table, P6)`` of an :class:`reachmpc.reachset.online_table.OnlineTable`: the table
    less its own linear-regime value on its grid (the smooth remainder the online step
    interpolates) and the six-state core it adds back exactly (docs/design.md 7.2). Cached per
    table object (tables are loaded once per process)."""
    key = id(table)
    hit = _RESIDUALS.get(key)
    if hit is not None and hit[0] is table:
        return hit[1], hit[2]
    spec = table.spec
    if spec is None:
        raise ValueError("lqr_core: the table has no spec (what it was built for); load it with OnlineTable.from_tables")
    P_tab, P6 = cores(spec)
    prob = spec.problem()
    q = grid_quadratic(P_tab, table.grid.coordinate_vectors, table.periodic, _equilibrium(prob))
    D = np.ascontiguousarray(table.V - q)
    _RESIDUALS[key] = (table, D, P6)
    return D, P6


#: resolution of the slot motion at which :func:`core_at` linearises (m/s, rad/s)
SPEED_STEP, TURN_STEP = 0.05, 0.01
_CORES: dict = {}


def core_at(spec, U: float, omega: float):
    """``P6`` of the six-state problem of ``spec`` linearised about a slot moving at speed ``U``
    and turn rate ``omega`` (rounded to :data:`SPEED_STEP` / :data:`TURN_STEP`; cached): the
    vehicle on its slot at ``(u, v, r) = (U, 0, omega)``, the rotating slot frame's coupling
    ``-omega S e_p`` included. A reference whose speed varies (the sine's slots, 0.9-1.2 m/s) or
    that turns (the survey's 0.2 rad/s) is linearised where it is, not at the table's nominal
    ``U_s`` on a straight line; ``(U_s, 0)`` gives the second element of :func:`cores`."""
    U, omega = slot_motion(spec, U, omega)
    key = (spec.config_digest, tuple(spec.Q), spec.U_s, spec.discount, getattr(spec, "horizon", None), tuple(spec.R),
           spec.vehicle, U, omega)
    P = _CORES.get(key)
    if P is None:
        six, A, B = slot_model(spec, U, omega)
        P = _CORES[key] = spec_riccati(A, B, state_weight(six), six.R, spec)
    return P


def slot_motion(spec, U: float, omega: float) -> tuple:
    """The slot motion ``(U, omega)`` rounded as the cores are linearised (:data:`SPEED_STEP`,
    :data:`TURN_STEP`; the speed kept inside ``(0, u_full)``)."""
    from reachmpc.reachset.problems import steady_speed

    p = spec.params()
    U = min(max(SPEED_STEP, round(float(U) / SPEED_STEP) * SPEED_STEP), steady_speed(p, p.tau_u_max) - SPEED_STEP)
    return U, round(float(omega) / TURN_STEP) * TURN_STEP


def slot_model(spec, U: float, omega: float) -> tuple:
    """``(problem, A, B)``: the six-state problem of ``spec`` and its linearisation about a slot
    moving at the (already rounded) speed ``U`` and turn rate ``omega``."""
    six = PROBLEMS["full6"].build(spec.params(), U, tuple(spec.Q), spec.R, 0.0)
    A, B = linearise(six, np.array([0.0, 0.0, 0.0, U, 0.0, omega]), omega)
    return six, A, B
