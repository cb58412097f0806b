"""Reference preview in the linear-regime value (issue 9 item 4; docs/design.md sec. 7.4).

The value tables and the core ``x' P6 x`` of :mod:`reachmpc.reachset.lqr_core` assume the slot
keeps the motion it has at ``t + Delta`` for the rest of the horizon. A slot whose motion changes
inside the horizon (a lawnmower's leg end: speed and turn rate jump within one period) is then met
only when it happens, where the LQ MPC, whose QP holds the reference over its whole horizon, starts
to turn and change speed before it. In the linear regime the change enters the slot-frame error
dynamics as an affine term,

    x_{j+1} = Phi x_j + Psi w_j + g_j,

``g_j`` the **defect** of the reference under its own feed-forward: the error at ``t_{j+1}`` of a
vehicle that starts exactly on its slot at ``t_j`` and applies ``tau_ref(t_j)`` over the period
(:func:`reference_defects`; zero on a straight line or a steady circle whose feed-forward holds
it). The finite-horizon LQ value with the forcing is ``x' P x + 2 q' x + const`` with the same ``P``
and the linear term of the backward recursion (``S_m = T Q_x + P_(m-1)``, ``K_m`` the gain,
``A_m = Phi - Psi K_m``)

    q_m = A_m' (S_m g_first + q_(m-1)),   q_0 = 0,

so for ``M = H / T`` steps to go ``q = sum_j N_j g_(k+1+j)`` with ``N_j = A_M' ... A_(M-j)'
S_(M-j)`` (:func:`preview_gains`, cached per linearisation like the core). The online step adds
``2 q' x`` to each candidate's value (per formation mode, with the mode's projection of the
members' defects, :meth:`ReachSetController._preview_q`).

The sway row is left out of the defect, as the feed-forward leaves it (``slot_states`` inverts the
surge and yaw rows of (2.1) with ``v = 0`` and leaves the sway to feedback): in a turn the
reference's ``v = 0`` is not the vehicle's trim, and its sway "defect" is the reference's own
inconsistency, which no input can follow (measured in sec. 7.4: keeping it costs 15 % on the
lawnmower).
"""

from __future__ import annotations

import numpy as np

from reachmpc.reachset.lqr_core import discrete_recursion, slot_model, slot_motion, state_weight
from reachmpc.vehicle.discretize import zoh
from reachmpc.vehicle.frames import to_slot
from reachmpc.vehicle.model import NX, packed_params, rk4_into

#: the defect's components that enter the preview: (e_along, e_cross, e_psi, u, v, r) without v
DEFECT_ROWS = np.array([1.0, 1.0, 1.0, 1.0, 0.0, 1.0])

_GAINS: dict = {}


def reference_defects(x_ref, tau_ref, T: float, dt: float, params) -> np.ndarray:
    """``g (K, n, 6)``: for every sample ``j < K - 1`` and slot, the slot-frame error at ``t_(j+1)``
    (``e_along, e_cross, e_psi, u - U, v, r - omega`` about the slot there) of the vehicle started
    on its reference state at ``t_j`` under the feed-forward ``tau_ref(t_j)``, clipped to the
    actuator box, held for ``T`` (RK4 of (2.1) at ``dt``, all samples at once); the sway component
    is zeroed (:data:`DEFECT_ROWS`), the last row is zero."""
    x = np.array(x_ref[:-1], dtype=float)
    # the feed-forward as far as the actuators hold it: a reference whose feed-forward leaves the box
    # (a waypoint corner's fillet asks for 53 N m of yaw moment on a 4.4 N m fin) is previewed as
    # the vehicle can follow it, not as the unbounded linear model would
    tau = np.clip(np.asarray(tau_ref[:-1], dtype=float), params.tau_lb, params.tau_ub)
    sub = max(1, int(round(T / dt)))
    # every sample and slot as one row of the compiled RK4 (elementwise: the bits of rk4_step on
    # the whole array, tests/test_model_compiled.py): 8.6 -> 2 ms per reset on a 200 s pair (2-core dev box)
    shape = x.shape
    rows, tau_rows = np.ascontiguousarray(x.reshape(-1, NX)), np.ascontiguousarray(tau.reshape(-1, 2))
    out, acc = np.empty_like(rows), np.zeros_like(rows)
    prm = packed_params(params)
    for _ in range(sub):
        rk4_into(rows, tau_rows, T / sub, prm, 0.0, 0.0, acc, out)
        rows, out = out, rows
    x = rows.reshape(shape)
    g = np.zeros(np.shape(x_ref), dtype=float)
    g[:-1] = to_slot(x, x_ref[1:])
    g[:-1, :, 3:] -= x_ref[1:, :, 3:]
    g *= DEFECT_ROWS
    return g


def _recursion(spec, U: float, omega: float, T: float, steps: int) -> tuple:
    """``(Phi, Psi, K, S, R_d)`` of :func:`discrete_recursion` for the six-state problem of
    ``spec`` linearised about a slot at the (rounded) ``U``, ``omega``, exact ZOH over ``T``; cached
    (the linearisation is most of the 9 ms a gain set takes), shared by :func:`preview_gains` and
    :func:`effort_gains`."""
    key = ("recursion", spec.config_digest, tuple(spec.Q), tuple(spec.R), spec.vehicle, U, omega, float(T), int(steps))
    hit = _GAINS.get(key)
    if hit is None:
        six, A, B = slot_model(spec, U, omega)
        Phi, Psi, _ = zoh(A, B, np.zeros(A.shape[0]), T)
        Rd = T * np.diag(six.R)
        K, S_of = discrete_recursion(Phi, Psi, T * state_weight(six), Rd, steps)  # m = 1 .. steps to go
        hit = _GAINS[key] = (Phi, Psi, K, S_of, Rd)
    return hit


def preview_gains(spec, U: float, omega: float, T: float, steps: int) -> np.ndarray:
    """``N (steps, 6, 6)`` of the module docstring for the six-state problem of ``spec`` (its
    ``Q``, ``R``) linearised about a slot at speed ``U`` and turn rate ``omega`` (rounded as
    :func:`reachmpc.reachset.lqr_core.core_at`), exact ZOH over ``T``, ``steps`` periods to go;
    cached."""
    U, omega = slot_motion(spec, U, omega)
    key = (spec.config_digest, tuple(spec.Q), tuple(spec.R), spec.vehicle, U, omega, float(T), int(steps))
    N = _GAINS.get(key)
    if N is not None:
        return N
    Phi, Psi, K, S_of, _ = _recursion(spec, U, omega, T, steps)
    n = Phi.shape[0]
    N = np.empty((int(steps), n, n))
    pre = np.eye(n)
    for j in range(int(steps)):
        m_idx = int(steps) - 1 - j
        pre = pre @ (Phi - Psi @ K[m_idx]).T
        N[j] = pre @ S_of[m_idx]
    N.setflags(write=False)
    _GAINS[key] = N
    return N


def effort_gains(spec, U: float, omega: float, T: float, steps: int) -> np.ndarray:
    """``G (6, 2)``: the linear term ``q = G Delta`` of the ``steps``-period value when every
    period's effort is weighed about an input ``Delta`` off the linearisation's trim,
    ``(w_j + Delta)' R_d (w_j + Delta)`` (docs/design.md 7.4, "The effort offset": a known water
    current moves the thrust that holds the slot away from the reference's feed-forward). From the
    backward recursion of :func:`discrete_recursion` (``S_m``, ``K_m``, ``A_m = Phi - Psi K_m``):

        q_m = A_m' q_(m-1) - K_m' R_d Delta,   q_0 = 0

    (the input's own offset terms cancel, ``A_m' S_m Psi = K_m' R_d``). Same linearisation and
    cache key as :func:`preview_gains`."""
    U, omega = slot_motion(spec, U, omega)
    key = ("effort", spec.config_digest, tuple(spec.Q), tuple(spec.R), spec.vehicle, U, omega, float(T), int(steps))
    G = _GAINS.get(key)
    if G is not None:
        return G
    Phi, Psi, K, _, Rd = _recursion(spec, U, omega, T, steps)
    G = np.zeros((Phi.shape[0], Psi.shape[1]))
    for m in range(int(steps)):  # m + 1 periods to go
        G = (Phi - Psi @ K[m]).T @ G - K[m].T @ Rd
    G.setflags(write=False)
    _GAINS[key] = G
    return G


def linear_term(N, defects) -> np.ndarray:
    """``q = sum_j N_j g_j`` over the defects ``(J, 6)`` of the periods after ``t + Delta`` (at
    most ``len(N)``)."""
    J = min(len(N), len(defects))
    return np.einsum("jab,jb->a", N[:J], defects[:J])
