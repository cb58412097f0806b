"""The LQ MPC's QP in condensed form, solved by a dual active-set method (DAQP).

:class:`reachmpc.lqmpc.qp.SparseQP` hands the sparse QP of (2.3)-(2.6) (states, inputs and slacks
as variables, the dynamics as equality rows) to OSQP. The dynamics rows determine the states
from the inputs, ``dx_{k+1} = Phi_k dx_k + Psi_k dtau_k`` with ``dx_0 = 0`` (2.4), so the same QP
can be written over the inputs alone, the textbook "condensed" form of linear MPC (e.g.
Maciejowski, *Predictive Control with Constraints*, 2002, sec. 3.2; Rawlings, Mayne and Diehl,
*Model Predictive Control*, 2nd ed., 2017, sec. 8.8):

    dx = Gamma dtau,   Gamma[b, k, j] = Phi_k ... Phi_{j+1} Psi_j   (j <= k, block b),
    min 0.5 dtau' H dtau + f' dtau,  H = Gamma' P_X Gamma + P_U,  f = Gamma' q_X + q_U,

subject to the input box (simple bounds) and the velocity box and obstacle half-planes as *soft*
rows of ``Gamma``: the sparse QP's slacks with quadratic weights ``w_slack``, ``w_obs``, added
lazily as explicit slack variables where a solution violates them (:class:`CondensedQP`; DAQP's
own soft constraints weigh a row's violation after normalising it, so they are not the same
penalty). For a pair with ``N_p = 20`` that is 80 variables
and 120 soft rows against the sparse form's 440 variables and rows. ``H`` and ``f`` are built by
the backward recursion over the joint state of the blocks (the formation term couples them):

    S_{N-1} = W,  S_j = W + Phi_{j+1}' S_{j+1} Phi_{j+1},
    H_jj = Psi_j' S_j Psi_j + P_U,  H_ij = Psi_i' Phi_{i+1}' ... Phi_j' S_j Psi_j  (i < j),
    lam_{N-1} = q_{X,N-1},  lam_j = q_{X,j} + Phi_{j+1}' lam_{j+1},  f_j = Psi_j' lam_j + q_{U,j},

``W`` the (time-invariant) state block of the sparse QP's ``P``: ``O(N^2)`` small products, no
``N^3`` term (:func:`condense`). DAQP (Arnstrom, Bemporad and Axehill, "A dual active-set solver
for embedded quadratic programming using recursive LDL' updates", IEEE TAC 67(8), 2022) solves
the dense QP exactly on its active set; its workspace is set up once and updated per step, and
the working set of the previous step is where it starts.

:class:`CondensedQP` keeps :class:`~reachmpc.lqmpc.qp.SparseQP`'s interface where the controller
uses it (``update``, ``write_A``, ``solve``, ``data``, the variable layout), so ``z`` comes back in
the sparse layout: the inputs solved, the states ``Gamma dtau``, the slacks the violations.
"""

from __future__ import annotations

import time
from collections import Counter

import numba as nb
import numpy as np
import osqp

from reachmpc.vehicle.model import NU, NX

#: DAQP's bound for "no bound" (its interface reads larger magnitudes as infinite)
DAQP_INF = 1e30
#: DAQP exit flags that mean solved (1 optimal, 2 soft constraints violated at the optimum)
DAQP_SOLVED = (1, 2)
#: DAQP iterations per solve (each adds or drops one constraint of the working set; the LQ MPC's
#: QPs need 1-30, up to about 140 at five blocks with an obstacle)
ITER_LIMIT = 2000
#: the status value the controller reads as solved (OSQP's, so both QPs report alike)
OSQP_SOLVED = osqp.SolverStatus.OSQP_SOLVED
#: DAQP's exit flags by name (its documentation, "Exit flags")
DAQP_STATUS = {1: "solved", 2: "solved_soft_violated", -1: "infeasible", -2: "cycling", -3: "unbounded",
               -4: "iteration_limit", -5: "nonconvex", -6: "initial_working_set_overdetermined"}


@nb.njit(cache=True, nogil=True)
def condense(Phi, Psi, W, PU, qX, qU, H, f, G):
    """``H`` ``(nw, nw)``, ``f`` ``(nw,)`` and the input-to-state map ``G`` ``(nV, N, N, 6, 2)``
    of the condensed QP (module docstring), overwritten; ``nw = nV N 2``, variable
    ``(b, j, c)`` at ``(b N + j) 2 + c``. ``Phi``, ``Psi`` ``(nV, N, 6, 6 | 2)`` (``Phi[:, 0]``
    unused: ``dx_0 = 0``), ``W`` ``(nV 6, nV 6)`` the per-step state Hessian, ``PU`` ``(2,)`` the
    input Hessian's diagonal, ``qX`` ``(nV, N, 6)``, ``qU`` ``(nV, N, 2)`` the linear terms."""
    nV, N = Psi.shape[0], Psi.shape[1]
    n = NX * nV
    # Gamma: G[b, k, j] = Phi_k G[b, k - 1, j], G[b, j, j] = Psi_j
    for b in range(nV):
        for j in range(N):
            for r in range(NX):
                for c in range(NU):
                    G[b, j, j, r, c] = Psi[b, j, r, c]
            for k in range(j + 1, N):
                for r in range(NX):
                    for c in range(NU):
                        s = 0.0
                        for m in range(NX):
                            s += Phi[b, k, r, m] * G[b, k - 1, j, m, c]
                        G[b, k, j, r, c] = s
    S = W.copy()  # S_{N-1}
    lam = np.empty(n)
    for b in range(nV):
        for r in range(NX):
            lam[b * NX + r] = qX[b, N - 1, r]
    T = np.empty((n, n))
    Gj = np.empty((n, NU * nV))
    for j in range(N - 1, -1, -1):
        if j < N - 1:
            # S_j = W + Phi_{j+1}' S_{j+1} Phi_{j+1} (Phi block diagonal); lam likewise
            for a in range(nV):
                for bb in range(nV):
                    for r in range(NX):
                        for c in range(NX):
                            s = 0.0
                            for m in range(NX):
                                s += S[a * NX + r, bb * NX + m] * Phi[bb, j + 1, m, c]
                            T[a * NX + r, bb * NX + c] = s
            for a in range(nV):
                for bb in range(nV):
                    for r in range(NX):
                        for c in range(NX):
                            s = W[a * NX + r, bb * NX + c]
                            for m in range(NX):
                                s += Phi[a, j + 1, m, r] * T[a * NX + m, bb * NX + c]
                            S[a * NX + r, bb * NX + c] = s
            lam_new = np.empty(n)
            for a in range(nV):
                for r in range(NX):
                    s = qX[a, j, r]
                    for m in range(NX):
                        s += Phi[a, j + 1, m, r] * lam[a * NX + m]
                    lam_new[a * NX + r] = s
            lam = lam_new
        # f_j = Psi_j' lam_j + q_U,j
        for a in range(nV):
            for c in range(NU):
                s = qU[a, j, c]
                for m in range(NX):
                    s += Psi[a, j, m, c] * lam[a * NX + m]
                f[(a * N + j) * NU + c] = s
        # G_j = S_j Psi_j (joint n x 2 nV, Psi block diagonal)
        for r in range(n):
            for bb in range(nV):
                for c in range(NU):
                    s = 0.0
                    for m in range(NX):
                        s += S[r, bb * NX + m] * Psi[bb, j, m, c]
                    Gj[r, bb * NU + c] = s
        # H_ij = Psi_i' Phi_{i+1}' ... Phi_j' G_j = Gamma[j, i]' G_j (block a's rows), i <= j
        for i in range(j + 1):
            for a in range(nV):
                for ca in range(NU):
                    row = (a * N + i) * NU + ca
                    for bb in range(nV):
                        for cb in range(NU):
                            s = 0.0
                            for m in range(NX):
                                s += G[a, j, i, m, ca] * Gj[a * NX + m, bb * NU + cb]
                            col = (bb * N + j) * NU + cb
                            H[row, col] = s
                            H[col, row] = s
        for a in range(nV):
            for c in range(NU):
                ix = (a * N + j) * NU + c
                H[ix, ix] += PU[c]


@nb.njit(cache=True, nogil=True)
def soft_rows(G, nrm, A):
    """The soft rows of the condensed QP over ``dtau``, overwritten in ``A``: first the velocity
    box, row ``(b N + k) 3 + c`` = ``dx_{b,k+1}[3 + c]``, then the obstacle half-planes, row
    ``nV N 3 + (b N + k) nO + o`` = ``nrm[b, k, o] . dp_{b,k+1}`` (``nrm`` ``(nV, N, nO, 2)``)."""
    nV, N = G.shape[0], G.shape[1]
    nO = nrm.shape[2]
    A[:, :] = 0.0
    off = nV * N * 3
    for b in range(nV):
        for k in range(N):
            for j in range(k + 1):
                for cc in range(NU):
                    col = (b * N + j) * NU + cc
                    for c in range(3):
                        A[(b * N + k) * 3 + c, col] = G[b, k, j, 3 + c, cc]
                    for o in range(nO):
                        A[off + (b * N + k) * nO + o, col] = (nrm[b, k, o, 0] * G[b, k, j, 0, cc]
                                                             + nrm[b, k, o, 1] * G[b, k, j, 1, cc])


@nb.njit(cache=True, nogil=True)
def predicted_states(G, w, dx):
    """``dx[b, k] = sum_j G[b, k, j] w[b, j]`` (``w`` flat, variable ``(b N + j) 2 + c``)."""
    nV, N = G.shape[0], G.shape[1]
    for b in range(nV):
        for k in range(N):
            for r in range(NX):
                s = 0.0
                for j in range(k + 1):
                    for c in range(NU):
                        s += G[b, k, j, r, c] * w[(b * N + j) * NU + c]
                dx[b, k, r] = s


@nb.njit(cache=True, nogil=True)
def gather(q, l, u, X, U, Sb, So, qX, qU, lb, ub, lo, hi):
    """The sparse QP's ``q, l, u`` in the condensed problem's order: the linear terms ``qX``
    ``(nV, N, 6)``, ``qU`` ``(nV, N, 2)``, the input box ``lb, ub`` (variable order) and the soft
    rows' bounds ``lo, hi`` (row order of :func:`soft_rows`), overwritten."""
    nV, N, nO = X.shape[0], X.shape[1], So.shape[2]
    off = nV * N * 3
    for b in range(nV):
        for k in range(N):
            for r in range(NX):
                qX[b, k, r] = q[X[b, k, r]]
            for c in range(NU):
                i = U[b, k, c]
                qU[b, k, c] = q[i]
                lb[(b * N + k) * NU + c] = l[i]
                ub[(b * N + k) * NU + c] = u[i]
            for c in range(3):
                lo[(b * N + k) * 3 + c] = l[Sb[b, k, c]]
                hi[(b * N + k) * 3 + c] = u[Sb[b, k, c]]
            for o in range(nO):
                lo[off + (b * N + k) * nO + o] = l[So[b, k, o]]
                hi[off + (b * N + k) * nO + o] = u[So[b, k, o]]


@nb.njit(cache=True, nogil=True)
def expand(G, w, nrm, lo, hi, X, U, Sb, So, dx, v, z):
    """From the condensed solution ``w``: the predicted states ``dx``, every soft row's value
    ``v`` and the sparse QP's variables ``z`` (inputs, states, and the slacks the violations of
    the soft rows), overwritten."""
    predicted_states(G, w, dx)
    nV, N, nO = X.shape[0], X.shape[1], So.shape[2]
    off = nV * N * 3
    for b in range(nV):
        for k in range(N):
            for r in range(NX):
                z[X[b, k, r]] = dx[b, k, r]
            for c in range(NU):
                z[U[b, k, c]] = w[(b * N + k) * NU + c]
            for c in range(3):
                i = (b * N + k) * 3 + c
                x = dx[b, k, 3 + c]
                v[i] = x
                z[Sb[b, k, c]] = x - min(max(x, lo[i]), hi[i])
            for o in range(nO):
                i = off + (b * N + k) * nO + o
                x = nrm[b, k, o, 0] * dx[b, k, 0] + nrm[b, k, o, 1] * dx[b, k, 1]
                v[i] = x
                z[So[b, k, o]] = max(0.0, lo[i] - x) if np.isfinite(lo[i]) else 0.0


class _Info:
    """What :meth:`CondensedQP.solve` reports (the fields of OSQP's info the controller reads)."""

    __slots__ = ("status", "status_val", "iter", "solve_time", "update_time")

    def __init__(self, status, status_val, iters, solve_time, update_time):
        self.status, self.status_val, self.iter = status, status_val, iters
        self.solve_time, self.update_time = solve_time, update_time


class CondensedQP:
    """The LQ MPC's QP condensed onto its inputs and solved by DAQP (module docstring), behind
    the calls :class:`reachmpc.lqmpc.controller.LQMPC` makes of
    :class:`~reachmpc.lqmpc.qp.SparseQP` (``write_A``, ``update``, ``solve`` and the layout
    ``X, U, Sb, So``).

    The soft rows (velocity box, obstacle half-planes) enter lazily and exactly: the QP is solved
    with the input box and the rows that bound at the previous step (each with its explicit slack
    and quadratic weight, as in the sparse QP); if the solution violates any other soft row, those
    rows join and it is solved again. A soft row left out and satisfied at the solution changes
    neither the objective nor the optimum (its slack is zero there), so the result is the sparse
    QP's optimum (to DAQP's tolerance) whatever the rows tried first. ``max_rounds`` bounds the
    re-solves (each adds at least one row); beyond it the status is ``"row_rounds_exceeded"`` and
    the controller falls back as for an unsolved QP."""

    def __init__(self, N, nV, nO, edges, Q, R, L, w_slack, w_obs, max_rounds=8, tol=1e-6):
        try:
            import daqp
        except ImportError:  # pragma: no cover - daqp is a dependency
            raise ImportError("LQMPC(solver='daqp') needs the daqp package: pip install daqp") from None
        from reachmpc.lqmpc.qp import layout, state_hessian

        self._daqp = daqp
        self.N, self.nV, self.nO = N, nV, nO
        self.nz, self.X, self.U, self.Sb, self.So = layout(N, nV, nO)
        self.W = state_hessian(nV, edges, Q, L)
        self.PU = 2.0 * np.asarray(R, float)
        self.nw = nV * N * NU
        self.nsoft = nV * N * (3 + nO)
        self.w_row = np.concatenate([np.full(nV * N * 3, float(w_slack)), np.full(nV * N * nO, float(w_obs))])
        self.H, self.f = np.zeros((self.nw, self.nw)), np.zeros(self.nw)
        self.G = np.zeros((nV, N, N, NX, NU))
        self._dx = np.zeros((nV, N, NX))
        self._v = np.zeros(self.nsoft)
        self._qX, self._qU = np.zeros((nV, N, NX)), np.zeros((nV, N, NU))
        self._lb, self._ub = np.zeros(self.nw), np.zeros(self.nw)
        self._lo, self._hi = np.zeros(self.nsoft), np.zeros(self.nsoft)
        self._rows = np.zeros((self.nsoft, self.nw))
        self.max_rounds, self.tol = int(max_rounds), float(tol)
        self._box = None  # DAQP workspace of the box-only problem, set up at the first solve
        self._active = np.zeros(0, np.int64)  # soft rows that bound at the last step
        # the soft rows' prediction step (rows (b N + k) 3 + c, then (b N + k) nO + o), to carry
        # the binding ones one step on
        kb = np.repeat(np.arange(nV * N) % N, 3)
        ko = np.repeat(np.arange(nV * N) % N, nO)
        self._row_step = np.concatenate([kb, ko])
        self._row_width = np.concatenate([np.full(kb.size, 3), np.full(ko.size, max(nO, 1))])
        # load (or compile) the kernels now, at reset, not inside the first step that needs them
        Phi0, Psi0 = np.zeros((nV, N, NX, NX)), np.zeros((nV, N, NX, NU))
        condense(Phi0, Psi0, self.W, self.PU, np.zeros((nV, N, NX)), np.zeros((nV, N, NU)), self.H, self.f, self.G)
        soft_rows(self.G, np.zeros((nV, N, nO, 2)), self._rows)
        self._rows_stale = True
        z = np.zeros(self.nz)
        gather(z, z, z, self.X, self.U, self.Sb, self.So, self._qX, self._qU, self._lb, self._ub, self._lo, self._hi)
        expand(self.G, self.f, np.zeros((nV, N, nO, 2)), self._lo, self._hi, self.X, self.U, self.Sb, self.So,
               self._dx, self._v, z)
        self.statuses = Counter()
        self.update_ok = True
        self.last_iters, self.last_time, self.last_stage, self.last_polished = 0, 0.0, 0, False
        self.last_rows = 0

    def write_A(self, Phi, Psi, nrm):
        """The step's dynamics and obstacle normals (kept; condensed in :meth:`update`)."""
        self._Phi, self._Psi, self._nrm = Phi, Psi, nrm
        return None

    def update(self, q, l, u, _Ax=None, finite: bool = False):
        """The step's linear cost and bounds (the sparse QP's ``q, l, u``): condensed here."""
        t0 = time.perf_counter()
        gather(q, l, u, self.X, self.U, self.Sb, self.So, self._qX, self._qU, self._lb, self._ub, self._lo, self._hi)
        condense(self._Phi, self._Psi, self.W, self.PU, self._qX, self._qU, self.H, self.f, self.G)
        self._rows_stale = True  # the soft rows over the inputs: built when a solve first needs them
        self._update_time = time.perf_counter() - t0

    def _solve_rows(self, rows):
        """DAQP on the box plus the soft ``rows`` (explicit slacks): ``(w, iterations, flag)``."""
        dq = self._daqp
        if rows.size == 0:
            if self._box is None:
                self._box = dq.Model()
                self._box.setup(self.H, self.f, np.zeros((0, self.nw)), self._ub, self._lb)
                self._box.settings = {"iter_limit": ITER_LIMIT}
            else:
                self._box.update(H=self.H, f=self.f, bupper=self._ub, blower=self._lb)
            x, _, flag, info = self._box.solve()
            return x, info["iterations"], flag
        k = rows.size
        if self._rows_stale:
            soft_rows(self.G, self._nrm, self._rows)
            self._rows_stale = False
        n = self.nw + k
        H = np.zeros((n, n))
        H[: self.nw, : self.nw] = self.H
        H[np.arange(self.nw, n), np.arange(self.nw, n)] = 2.0 * self.w_row[rows]
        f = np.concatenate([self.f, np.zeros(k)])
        A = np.concatenate([self._rows[rows], -np.eye(k)], axis=1)  # row value - slack in [lo, hi]
        big = DAQP_INF
        ub = np.concatenate([self._ub, np.full(k, big), np.minimum(self._hi[rows], big)])
        lb = np.concatenate([self._lb, np.full(k, -big), np.maximum(self._lo[rows], -big)])
        x, _, flag, info = dq.solve(H, f, A, ub, lb, iter_limit=ITER_LIMIT)
        return x[: self.nw], info["iterations"], flag

    def solve(self, x0=None, y0=None, polish=False, first_plain=0):
        """The QP's optimum in the sparse layout ``(z, y, info)``; ``y`` is zero (DAQP's duals
        of the condensed problem are not the sparse QP's), the warm start and polish arguments
        are unused (DAQP starts from the working set it ended with, module docstring)."""
        t0 = time.perf_counter()
        rows = self._active
        iters, rounds, exceeded = 0, 0, False
        while True:
            w, it, flag = self._solve_rows(rows)
            iters += it
            rounds += 1
            if flag not in DAQP_SOLVED:
                break
            z = np.empty(self.nz)
            expand(self.G, w, self._nrm, self._lo, self._hi, self.X, self.U, self.Sb, self.So, self._dx, self._v, z)
            v = self._v
            bad = (v < self._lo - self.tol) | (v > self._hi + self.tol)
            bad[rows] = False  # the rows in the problem hold by construction (soft, with their slack)
            new = np.flatnonzero(bad)
            if new.size == 0:
                break
            if rounds >= self.max_rounds:
                exceeded = True
                break
            rows = np.sort(np.concatenate([rows, new]))
        solved = flag in DAQP_SOLVED and not exceeded
        if solved:
            status = "solved"
            # the rows that bind now, one prediction step earlier: where the next step's start
            act = np.flatnonzero((v < self._lo + self.tol) | (v > self._hi - self.tol))
            act = act[self._row_step[act] > 0]
            self._active = act - self._row_width[act]
        else:
            status = "row_rounds_exceeded" if exceeded else DAQP_STATUS.get(int(flag), f"daqp_exitflag_{int(flag)}")
            self._active = np.zeros(0, np.int64)
        self.last_rows = int(rows.size)
        if not solved:
            z = np.zeros(self.nz)
        self.last_iters, self.last_time = int(iters), time.perf_counter() - t0
        self.last_stage, self.last_polished = 0, False
        self.statuses[status] += 1
        return z, np.zeros(self.nz), _Info(status, OSQP_SOLVED if solved else -1, int(iters), self.last_time,
                                           self._update_time)

    def condensed(self) -> dict:
        """The last step's condensed problem: ``H, f``, the input box ``lb, ub``, the soft rows
        over the inputs with their bounds ``lo, hi`` and weights, and the input-to-state map."""
        soft_rows(self.G, self._nrm, self._rows)
        return {"H": self.H.copy(), "f": self.f.copy(), "lb": self._lb.copy(), "ub": self._ub.copy(),
                "rows": self._rows.copy(), "lo": self._lo.copy(), "hi": self._hi.copy(),
                "weights": self.w_row.copy(), "G": self.G.copy()}
