"""The lower, fast layer of the seed's two-layer framework (section 2.3, "Outline").

The upper layer (an MPC step at the sampling period ``T``) hands down a planned input sequence;
this layer predicts the planned state on the simulation grid ``dt`` with the affine ZOH model
(2.4) at ``dt`` about the current state and each planned input, and at every ``dt`` applies

    tau = tau_plan + K e,   e = x_plan(t) - x(t) in the plan's heading frame,

with ``K`` the discrete LQR gain of straight cruise at step ``dt`` (state weights ``Q_inner``,
input weights the scenario's ``R``), clipped to the actuator box. Both controllers use it, so
the comparison of their upper layers is like for like.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np
from scipy.linalg import solve_discrete_are

from reachmpc.vehicle.discretize import discretize_into, linearize, zoh
from reachmpc.vehicle.frames import wrap_angle
from reachmpc.vehicle.model import NX, VehicleParams, packed_params

DEFAULT_Q_INNER = (1.0, 1.0, 10.0, 5.0, 1.0, 1.0)


def plan_frame_error(x_plan, x):
    """``x_plan - x`` with the position error rotated into the plan's heading frame (along,
    cross) and the heading error wrapped: the error a fixed straight-cruise gain acts on."""
    e = np.array(x_plan, float) - x
    c, s = np.cos(x_plan[..., 2]), np.sin(x_plan[..., 2])
    e0, e1 = e[..., 0].copy(), e[..., 1].copy()
    e[..., 0], e[..., 1] = c * e0 + s * e1, -s * e0 + c * e1
    e[..., 2] = wrap_angle(e[..., 2])
    return e


@nb.njit(cache=True, nogil=True)
def _track(x_plan, x, tau_plan, K, lb, ub):
    """Compiled ``clip(tau_plan + K plan_frame_error(x_plan, x))``: the same operations as
    :func:`plan_frame_error`, ``wrap_angle`` and ``np.clip`` (``K @ e`` through the same BLAS
    call), so the result is bit-identical to the NumPy expression (tested)."""
    e = x_plan - x
    c, s = math.cos(x_plan[2]), math.sin(x_plan[2])
    e0, e1 = e[0], e[1]
    e[0], e[1] = c * e0 + s * e1, -s * e0 + c * e1
    e[2] = (e[2] + math.pi) % (2.0 * math.pi) - math.pi
    tau = tau_plan + np.dot(K, e)
    for i in range(tau.shape[0]):
        tau[i] = min(max(tau[i], lb[i]), ub[i])
    return tau


@nb.njit(cache=True, nogil=True)
def track_all(tk, dt, t0, XS, TAUS, K, lb, ub, x_hat, use, out):
    """:meth:`PlanTracker.command` of every vehicle ``i`` with ``use[i]`` at time ``tk`` in one
    compiled call (the simulator's fast layer, :func:`reachmpc.sim.simulate.simulate`): the
    period's planned states ``XS[i]`` (S+1, 6) and inputs ``TAUS[i]`` (S, 2) from ``t0[i]``, gains
    ``K[i]``, estimates ``x_hat[i]``; writes ``out[i]`` through :func:`_track` itself, so each
    command is bit-identical to the tracker's. The plan index is ``round((tk - t0) / dt)``
    clipped like :meth:`PlanTracker.command` (``floor(. + 0.5)``: the quotient lies within
    rounding of an integer, where both roundings agree). Returns the number of vehicles whose
    estimate or command is not finite; their ``use[i]`` is cleared, for the caller's guarded
    per-vehicle path (:meth:`reachmpc.control.interface.Controller.inner`)."""
    S = TAUS.shape[1]
    bad = 0
    for i in range(x_hat.shape[0]):
        if not use[i]:
            continue
        k = min(max(int(math.floor((tk - t0[i]) / dt + 0.5)), 0), S - 1)
        ok = True
        for j in range(x_hat.shape[1]):
            if not math.isfinite(x_hat[i, j]):
                ok = False
        if ok:
            tau = _track(XS[i, k], x_hat[i], TAUS[i, k], K[i], lb, ub)
            for j in range(tau.shape[0]):
                if not math.isfinite(tau[j]):
                    ok = False
                out[i, j] = tau[j]
        if not ok:
            use[i] = False
            bad += 1
    return bad


@nb.njit(cache=True, nogil=True)
def _plan_states(Phi, Psi, gamma, x0, taus, xs):
    """``xs[k + 1] = Phi xs[k] + Psi taus[k] + gamma`` from ``xs[0] = x0`` (the products as
    explicit sums: no BLAS call per planned step)."""
    n, m = Phi.shape[0], Psi.shape[1]
    for i in range(n):
        xs[0, i] = x0[i]
    for k in range(taus.shape[0]):
        for i in range(n):
            s = 0.0
            for j in range(n):
                s += Phi[i, j] * xs[k, j]
            for j in range(m):
                s += Psi[i, j] * taus[k, j]
            xs[k + 1, i] = s + gamma[i]


@nb.njit(cache=True, nogil=True)
def _predict_into(x0, taus, dt, prm, cx, cy, xs):
    """The period's planned states in one compiled call: (2.1) linearised about ``(x0, taus[0])``
    and discretised exactly over ``dt`` (:func:`reachmpc.vehicle.discretize.discretize_into`,
    the LQ MPC's own ZOH, eq. 2.4), then :func:`_plan_states` into ``xs`` (S+1, 6). The whole
    :meth:`PlanTracker._predict` 5.5 us against 127 us with the linearisation, a BLAS-based ZOH
    and the loop as separate calls (2-core AMD EPYC dev box, issue 10 item 4)."""
    Phi = np.empty((NX, NX))
    Psi = np.empty((NX, 2))
    gamma = np.empty(NX)
    discretize_into(x0, taus[0], dt, prm, cx, cy, Phi, Psi, gamma)
    _plan_states(Phi, Psi, gamma, x0, taus, xs)


#: Discount of the fallback LQR design for vehicles whose cruise linearisation has an
#: uncontrollable mode on the unit circle (see :func:`cruise_lqr_gain`).
FALLBACK_DISCOUNT = 0.999


_GAINS: dict = {}  # per-process cache of cruise_lqr_gain: (p, dt, R, Q) -> K (read-only)


def cruise_lqr_gain(p: VehicleParams, dt: float, R, Q=DEFAULT_Q_INNER) -> np.ndarray:
    """:func:`cruise_lqr_gain_uncached` once per process and ``(p, dt, R, Q)`` (a DARE is about
    8 ms, and every controller of every run asked for the same gain); a fresh copy each call."""
    key = (p, float(dt), tuple(float(r) for r in np.ravel(R)), tuple(float(q) for q in np.ravel(Q)))
    K = _GAINS.get(key)
    if K is None:
        if len(_GAINS) > 256:
            _GAINS.clear()
        K = _GAINS[key] = cruise_lqr_gain_uncached(p, dt, R, Q)
    return K.copy()


def cruise_lqr_gain_uncached(p: VehicleParams, dt: float, R, Q=DEFAULT_Q_INNER) -> np.ndarray:
    """Discrete LQR gain ``K`` (2 x 6) of (2.1) linearised about straight cruise at ``u_cruise``.

    A vehicle with quadratic drag only (REMUS 100: ``Y_v = N_r = 0``) linearises about straight
    cruise to a model that conserves ``m22 v + m11 u_cruise psi`` (sway momentum: the quadratic
    drag has zero slope at ``v = r = 0``): an uncontrollable mode at 1, so the discrete Riccati
    equation has no stabilising solution. Then the gain of the discounted problem
    ``min sum_k gamma^k (x' Q x + tau' R tau)`` (``gamma`` = :data:`FALLBACK_DISCOUNT`, the DARE
    of ``(sqrt(gamma) Phi, sqrt(gamma) Psi)``) is used: it stabilises every controllable mode and
    leaves the conserved one to the quadratic drag the linear model lacks.
    """
    x0 = np.array([0.0, 0.0, 0.0, p.u_cruise, 0.0, 0.0])
    t0 = np.array([p.trim_thrust(p.u_cruise), 0.0])
    D = zoh(*linearize(x0, t0, p), dt)
    Rw = np.diag(np.asarray(R, float))
    Qw = np.diag(np.asarray(Q, float))
    try:
        P = solve_discrete_are(D.Phi, D.Psi, Qw, Rw)
    except (np.linalg.LinAlgError, ValueError):
        g = FALLBACK_DISCOUNT
        P = solve_discrete_are(np.sqrt(g) * D.Phi, np.sqrt(g) * D.Psi, Qw, Rw)
        return np.linalg.solve(Rw + g * D.Psi.T @ P @ D.Psi, g * D.Psi.T @ P @ D.Phi)
    return np.linalg.solve(Rw + D.Psi.T @ P @ D.Psi, D.Psi.T @ P @ D.Phi)


class PlanTracker:
    """Tracks a planned input sequence at the simulation rate (see module docstring)."""

    def __init__(self, p: VehicleParams, dt: float, T: float, R, Q_inner=DEFAULT_Q_INNER,
                 current=(0.0, 0.0), enabled: bool = True):
        if len(Q_inner) != NX or any(q < 0 for q in Q_inner):
            raise ValueError("inner_Q: must be 6 non-negative weights on (x, y, psi, u, v, r)")
        self.p, self.dt, self.current, self.enabled = p, float(dt), current, bool(enabled)
        self.n = int(round(T / dt))
        self.K = np.ascontiguousarray(cruise_lqr_gain(p, dt, R, Q_inner) if enabled else np.zeros((2, NX)))
        self._lb, self._ub = p.tau_lb, p.tau_ub
        self._prm = packed_params(p)
        self.t0 = 0.0
        self.taus = np.zeros((self.n, 2))
        self._stale = False
        self._index = {}

    def plan(self, t: float, state, taus):
        """New plan from ``state`` at ``t``: ``taus`` (S, 2) held for ``T / S`` each.

        The planned states are predicted lazily, at the first :meth:`command` of the period: this
        is the lower layer's work, not the upper layer's.
        """
        taus = np.asarray(taus, float)
        idx = self._index.get(len(taus))
        if idx is None:  # which plan entry holds at each dt of the period (cached per plan length)
            per = max(1, self.n // len(taus))
            idx = self._index[len(taus)] = np.minimum(np.arange(self.n) // per, len(taus) - 1)
        self.t0 = t
        self.taus = taus[idx]
        self._state0 = np.asarray(state, float).copy()
        self._stale = self.enabled

    def _predict(self, reference: bool = False):
        # (2.1) is affine in tau, so one linearisation about the period's start state serves
        # every planned input: x+ = Phi x + Psi tau + gamma (exact ZOH at dt, eq. 2.4).
        if reference:  # the NumPy definitions (tests): batched zoh, Python loop
            d = zoh(*linearize(self._state0, self.taus[0], self.p, self.current), self.dt)
            xs = np.empty((self.n + 1, NX))
            xs[0] = x = self._state0
            for k in range(self.n):
                x = d.Phi @ x + d.Psi @ self.taus[k] + d.gamma
                xs[k + 1] = x
            self.xs = xs
        else:  # compiled (tests/test_lowlevel.py: the reference's states to 1e-12)
            xs = np.empty((self.n + 1, NX))
            _predict_into(self._state0, np.ascontiguousarray(self.taus), self.dt, self._prm,
                          float(self.current[0]), float(self.current[1]), xs)
            self.xs = xs
        self._stale = False

    def command(self, t: float, state) -> np.ndarray:
        """The input at ``t`` (within the current period): planned input plus ``K e``, clipped."""
        k = min(max(int(round((t - self.t0) / self.dt)), 0), self.n - 1)
        if not self.enabled:
            return np.clip(self.taus[k], self._lb, self._ub)
        if self._stale:
            self._predict()
        return _track(self.xs[k], np.asarray(state, float), self.taus[k], self.K, self._lb, self._ub)

    def period_plan(self):
        """``(t0, xs (S+1, 6), taus (S, 2))`` of the current plan, its planned states predicted
        now if not yet (the same prediction :meth:`command` makes at its first call): what
        :func:`track_all` needs. Only for an enabled tracker."""
        if self._stale:
            self._predict()
        return self.t0, self.xs, self.taus

    def command_reference(self, t: float, state) -> np.ndarray:
        """:meth:`command` on the NumPy definitions (the reference of the tests)."""
        k = min(max(int(round((t - self.t0) / self.dt)), 0), self.n - 1)
        tau = self.taus[k]
        if self.enabled:
            if self._stale:
                self._predict(reference=True)
            tau = tau + self.K @ plan_frame_error(self.xs[k], state)
        return np.clip(tau, self.p.tau_lb, self.p.tau_ub)
