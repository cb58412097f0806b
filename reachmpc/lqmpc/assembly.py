"""The LQ MPC's QP data for one step, compiled (issue 10 item 1: the LQ MPC at its real cost).

Per step :meth:`reachmpc.lqmpc.controller.LQMPC._solve` rewrites the QP's linear cost ``q`` and
bounds ``l, u`` for the nominal trajectory, and the step-dependent values of its constraint
matrix (``Phi_k, Psi_k`` of eq. 2.4 along the horizon). In vectorised NumPy that was about 30
small array operations, 140 us on the 2-core dev box (session 12), for a QP whose OSQP solve takes
180 us; here it is one pass over the horizon.

:func:`qp_vectors` is the arithmetic of the seed's cost (2.3) expanded about the nominal
``(xbar, taubar)`` (docs/lqmpc.md "QP"):

* ``q`` on a block's outputs ``2 Q (xbar_k - x_ref,k)`` (heading wrapped), on its inputs
  ``2 R (taubar_k - tau_ref,k)``, plus for every formation edge ``(a, b)`` ``+- 2 L f_k`` on
  ``a``'s and ``b``'s positions, ``f_k = (p_a - p_b) - d_ab`` (the incidence matrix ``inc``);
* ``l, u`` the input box about ``taubar``, the velocity box about ``xbar``'s velocities, the
  dynamics rows 0 and the obstacle rows unbounded (their lower bounds are written afterwards by
  the caller where an obstacle is in view).

The NumPy statement it replaces is kept as :meth:`LQMPC._vectors_numpy` (tests compare the two;
``tests/test_lqmpc.py`` also compares both with the per-edge loops of the code before issue 10).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

_PI = math.pi
_TWO_PI = 2.0 * math.pi


@nb.njit(cache=True, nogil=True)
def qp_vectors(xbar, tau_nom, xref, tref, dref, inc, m, Q, R, L, lb, ub, xb_lb, xb_ub, X, U, Sb, So, q, l, u):
    """Fill ``q, l, u`` (length ``nz``, overwritten) for step ``m``: ``xbar`` ``(nV, N + 1, 6)``,
    ``tau_nom`` ``(nV, N, 2)``, the references ``xref`` ``(M, nV, 6)``, ``tref`` ``(M, nV, 2)``,
    the formation offsets ``dref`` ``(E, M, 2)`` with incidence ``inc`` ``(nV, E)``, the index
    arrays ``X, U, Sb, So`` of :class:`reachmpc.lqmpc.qp.SparseQP`. The same operations, in the
    same order, as :meth:`reachmpc.lqmpc.controller.LQMPC._vectors_numpy`."""
    nV, N = tau_nom.shape[0], tau_nom.shape[1]
    E = inc.shape[1]
    nO = So.shape[2]
    q[:] = 0.0
    l[:] = 0.0
    u[:] = 0.0
    for b in range(nV):
        for k in range(N):
            xs, xr = xbar[b, k + 1], xref[m + 1 + k, b]
            for j in range(2):
                q[X[b, k, j]] = (2.0 * Q[j]) * (xs[j] - xr[j])
            ep = ((xs[2] - xr[2]) + _PI) % _TWO_PI - _PI
            q[X[b, k, 2]] = (2.0 * Q[2]) * ep
            for j in range(2):
                tn = tau_nom[b, k, j]
                q[U[b, k, j]] = (2.0 * R[j]) * (tn - tref[m + k, b, j])
                l[U[b, k, j]] = lb[j] - tn
                u[U[b, k, j]] = ub[j] - tn
            for j in range(3):
                l[Sb[b, k, j]] = xb_lb[j] - xs[3 + j]
                u[Sb[b, k, j]] = xb_ub[j] - xs[3 + j]
            for o in range(nO):
                l[So[b, k, o]] = -np.inf
                u[So[b, k, o]] = np.inf
    if E:
        for k in range(N):
            for d in range(2):
                g = np.empty(E)
                for e in range(E):
                    f = 0.0
                    for b in range(nV):
                        f += inc[b, e] * xbar[b, k + 1, d]
                    g[e] = 2.0 * L[d] * (f - dref[e, m + 1 + k, d])
                for b in range(nV):
                    s = 0.0
                    for e in range(E):
                        s += inc[b, e] * g[e]
                    q[X[b, k, d]] += s


@nb.njit(cache=True, nogil=True)
def write_matrix(Ax, pos_phi, pos_psi, Phi, Psi):
    """The step-dependent constraint values in place: ``Phi_k`` (``k >= 1``) and ``Psi_k`` of every
    block at their CSC positions (:meth:`reachmpc.lqmpc.qp.SparseQP.write_A` without obstacle
    normals)."""
    nV, N = Phi.shape[0], Phi.shape[1]
    i = 0
    for b in range(nV):
        for k in range(1, N):
            for r in range(Phi.shape[2]):
                for c in range(Phi.shape[3]):
                    Ax[pos_phi[i]] = Phi[b, k, r, c]
                    i += 1
    i = 0
    for b in range(nV):
        for k in range(N):
            for r in range(Psi.shape[2]):
                for c in range(Psi.shape[3]):
                    Ax[pos_psi[i]] = Psi[b, k, r, c]
                    i += 1


def compiled_vectors_args(ctrl) -> tuple:
    """The mission-constant arguments of :func:`qp_vectors` for an :class:`LQMPC` after ``reset``
    (float64 and int64 contiguous arrays, bound once)."""
    sc = ctrl.sc
    f = lambda a: np.ascontiguousarray(np.asarray(a, float))  # noqa: E731
    i = lambda a: np.ascontiguousarray(np.asarray(a, np.int64))  # noqa: E731
    return (f(sc.cost.Q), f(sc.cost.R), f(ctrl.L), f(ctrl._lb), f(ctrl._ub), f(ctrl.xb_lb), f(ctrl.xb_ub),
            i(ctrl.X), i(ctrl.U), i(ctrl.Sb), i(ctrl.So))
