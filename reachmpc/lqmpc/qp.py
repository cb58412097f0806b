"""The sparse (non-condensed) QP of the LQ MPC (:mod:`reachmpc.lqmpc.controller`) and its OSQP solver.

Variables, per block ``b`` of the vehicles ``V = {i} u G(i)``, for ``k = 0..N-1``: the state
deviations ``dx_{k+1}`` (``X``), the input deviations ``dtau_k`` (``U``), the slacks of the soft
bounds on ``(u, v, r)`` (``Sb``) and one slack per obstacle slot (``So``). The constraint rows
mirror the variable layout: dynamics ``Phi_k dx_k + Psi_k dtau_k - dx_{k+1} = 0`` on ``X``'s
indices, the input box on ``U``'s, ``dx - s`` within the state box on ``Sb``'s and
``n . dp + s >= b`` on ``So``'s. The sparsity pattern and the cost Hessian ``P`` are fixed at
setup; every step writes the values ``Ax`` of the pattern and ``q, l, u`` and warm-starts.

Equilibration. OSQP rescales a problem by a modified Ruiz equilibration (diagonal ``D`` on the
variables, ``E`` on the rows, ``c`` on the cost; Stellato et al., "OSQP: an operator splitting
solver for quadratic programs", Math. Prog. Comp. 12, 2020, sec. 5.1, Algorithm 2) and recomputes
it on every matrix update. Here ``A`` changes at every step only by the re-linearisation, so by
default (``prescale=True``) :func:`ruiz_equilibration` computes ``D, E, c`` once at setup, OSQP
gets the scaled problem with its own scaling off, and each step multiplies the new values by the
fixed factors: the same passes, the same iterates to within the drift of ``A`` over a mission,
and a matrix update about half as long (docs/lqmpc.md, "Solver settings"). The solution and
duals are returned unscaled; OSQP's residuals (``info.prim_res`` etc., and the termination test)
are then those of the scaled problem.

OSQP's C code prints its errors (e.g. ``new KKT matrix is not quasidefinite`` when a matrix
update cannot be factorised) through ``PySys_WriteStdout``, i.e. to Python's ``sys.stdout``;
with ``verbose=False`` nothing else is printed. :func:`quiet_osqp` points ``sys.stdout`` at a sink
around setup, every matrix update and every solve (two attribute assignments each), so no
such line reaches the user; a failed update is counted instead (:attr:`SparseQP.statuses`, key
``"kkt_not_quasidefinite"``) and the step falls back. Every solve's OSQP status is counted there too.
"""

from __future__ import annotations

import sys
from collections import Counter

import numpy as np
import osqp
import scipy.sparse as sp

from reachmpc.vehicle.model import NU, NX
from reachmpc.lqmpc.assembly import write_matrix

NB = 3  # bounded states per step: u, v, r

#: OSQP settings of the LQ MPC (justified in docs/lqmpc.md, "Solver settings").
OSQP_SETTINGS = dict(eps_abs=1e-4, eps_rel=1e-4, max_iter=4000, polishing=False, warm_starting=True,
                     verbose=False, adaptive_rho=True, check_termination=5, adaptive_rho_interval=25, scaling=3)
#: The polished solve (docs/lqmpc.md, "The obstacle QP"): stages tried in turn on the same
#: iterates, each ADMM to a loose tolerance, then OSQP's polishing (the active set read off the
#: ADMM iterate, the reduced KKT system solved exactly and refined). A stage is accepted when the
#: polish succeeds and its residuals meet :data:`OSQP_SETTINGS`' tolerance as an absolute bound
#: (primal, dual residual and duality gap <= ``eps_abs``); otherwise the next stage continues
#: the ADMM iterates, and the last resort is the plain ADMM solve of :data:`OSQP_SETTINGS`.
#: ``check_dualgap`` is off in the loose stages: the gap test only delays the polish, whose
#: result is checked against the full criterion anyway.
POLISH_STAGES = tuple(dict(eps_abs=e, eps_rel=e, polishing=True, check_dualgap=False)
                      for e in (1e-2, 1e-3, 1e-4, 1e-5))
#: ADMM iterations of the plain solve tried before the polished stages when the nominal is
#: clear of every half-plane (:meth:`SparseQP.solve` ``first_plain``): such a QP converges in
#: 5-55 iterations unless its solution reaches a half-plane (p99 572 of them without the cap).
PLAIN_FIRST_ITERS = 50
#: The settings before issue 10 (termination checked every 25 iterations, rho adapted on a
#: wall-clock rule): the reference path of the tests.
OSQP_SETTINGS_BEFORE = dict(eps_abs=1e-4, eps_rel=1e-4, max_iter=4000, polishing=False,
                            warm_starting=True, verbose=False, adaptive_rho=True)


class _Sink:
    """A ``sys.stdout`` stand-in that keeps the last 1,000 characters written (OSQP's C messages)."""

    def __init__(self):
        self.text = ""

    def write(self, text):
        self.text = (self.text + text)[-1000:]
        return len(text)

    def flush(self):
        pass


class quiet_osqp:
    """Context manager: OSQP's C-level messages (written to ``sys.stdout``) go to a sink, kept in
    :attr:`text` instead of reaching the terminal."""

    __slots__ = ("sink", "saved")

    def __init__(self):
        self.sink = _Sink()

    def __enter__(self):
        self.saved = sys.stdout
        sys.stdout = self.sink
        return self.sink

    def __exit__(self, *exc):
        sys.stdout = self.saved
        return False


#: the count key of a matrix update OSQP could not factorise
KKT_FAILED = "kkt_not_quasidefinite"


def layout(N: int, nV: int, nO: int) -> tuple:
    """``(nz, X, U, Sb, So)``: the number of variables and the index arrays ``(nV, N, width)`` of
    the states ``dx_{k+1}``, inputs ``dtau_k``, velocity-bound slacks and obstacle slacks (module
    docstring); the rows mirror the variables."""
    nb = N * (NX + NU + NB + nO)  # variables (and rows) per block
    base = np.arange(nV)[:, None, None] * nb
    X = base + np.arange(N * NX).reshape(N, NX)
    U = base + N * NX + np.arange(N * NU).reshape(N, NU)
    Sb = base + N * (NX + NU) + np.arange(N * NB).reshape(N, NB)
    So = base + N * (NX + NU + NB) + np.arange(N * nO).reshape(N, nO)
    return nb * nV, X, U, Sb, So


def state_hessian(nV: int, edges, Q, L) -> np.ndarray:
    """The cost Hessian of one prediction step's states ``(nV 6, nV 6)`` (``0.5 dx' W dx``): ``2 Q``
    on each block's ``(x, y, psi)`` and the formation term ``2 L`` of every edge on the positions
    (the state block of :class:`SparseQP`'s ``P``, the same at every step)."""
    Q, L = np.asarray(Q, float), np.asarray(L, float)
    W = np.zeros((nV * NX, nV * NX))
    for b in range(nV):
        W[b * NX + np.arange(3), b * NX + np.arange(3)] += 2 * Q
    for a, b in edges:
        for d in range(2):
            ia, ib = a * NX + d, b * NX + d
            W[ia, ia] += 2 * L[d]
            W[ib, ib] += 2 * L[d]
            W[ia, ib] -= 2 * L[d]
            W[ib, ia] -= 2 * L[d]
    return W


def ruiz_equilibration(P, A, passes: int):
    """``(D, E, c)`` of ``passes`` rounds of the modified Ruiz equilibration of OSQP's paper (see the
    module docstring): each round divides every variable by the square root of the infinity norm
    of its column of the KKT matrix ``[[P, A'], [A, 0]]`` and every row of ``A`` by that of its own
    row, then scales the cost so that the mean column norm of ``P`` is 1. Norms below 1e-4 count as
    1 (an empty row or column is left alone), above 1e4 as 1e4. The scaled problem is
    ``c D P D``, ``c D q``, ``E A D``, ``E l``, ``E u``; its solution ``x~, y~`` is ``x = D x~``,
    ``y = E y~ / c``. ``P`` the full symmetric matrix, both sparse."""
    def norm(v):
        v = np.asarray(v).ravel()
        return np.minimum(np.where(v < 1e-4, 1.0, v), 1e4)

    Ps, As = sp.csc_matrix(P, dtype=float), sp.csc_matrix(A, dtype=float)
    D, E, c = np.ones(Ps.shape[0]), np.ones(As.shape[0]), 1.0
    for _ in range(passes):
        col = np.maximum(abs(Ps).max(axis=0).toarray(), abs(As).max(axis=0).toarray())
        dx = 1.0 / np.sqrt(norm(col))
        dy = 1.0 / np.sqrt(norm(abs(As).max(axis=1).toarray()))
        Ps = sp.diags(dx) @ Ps @ sp.diags(dx)
        As = sp.diags(dy) @ As @ sp.diags(dx)
        D, E = D * dx, E * dy
        g = 1.0 / norm(np.mean(abs(Ps).max(axis=0).toarray()))[0]
        Ps, c = Ps * g, c * g
    return D, E, c


class SparseQP:
    """Layout, fixed pattern and OSQP solver of the LQ MPC's QP (see the module docstring).

    Parameters
    ----------
    N, nV, nO : int
        Horizon, number of vehicle blocks, obstacle slots.
    edges : list of (int, int)
        Formation edges between blocks.
    Q, R, L : array_like
        Output, input and formation weights of (2.3).
    w_slack, w_obs : float
        Quadratic penalties on the state-bound and obstacle slacks.
    Phi, Psi : numpy.ndarray
        ``(nV, N, 6, 6)``, ``(nV, N, 6, 2)``: the matrix values OSQP is set up with.
    settings : dict
        OSQP settings.
    prescale : bool
        Equilibrate once at setup (:func:`ruiz_equilibration` with ``settings["scaling"]`` passes,
        OSQP's default 10 if absent) and hand OSQP the scaled problem with its scaling off; False:
        OSQP's own equilibration, recomputed at every update (the path before).
    """

    def __init__(self, N, nV, nO, edges, Q, R, L, w_slack, w_obs, Phi, Psi, settings, prescale=True):
        self.N, self.nV, self.nO = N, nV, nO
        n, X, U, Sb, So = layout(N, nV, nO)
        self.nz, self.X, self.U, self.Sb, self.So = n, X, U, Sb, So
        # rows: dynamics on X's indices, input box on U's, state box on Sb's, obstacles on So's
        Rd, Ru, Rs, Ro = X, U, Sb, So
        rows, cols = [], []

        def add(r, c):
            r, c = np.broadcast_arrays(r, c)
            rows.append(r.ravel())
            cols.append(c.ravel())

        add(Rd, X)  # -dx_{k+1}
        add(Rd[:, 1:, :, None], X[:, :-1, None, :])  # Phi_k dx_k, k >= 1
        add(Rd[:, :, :, None], U[:, :, None, :])  # Psi_k dtau_k
        add(Ru, U)  # input box
        add(Rs, X[:, :, 3:])  # state box: dx - s
        add(Rs, Sb)
        add(Ro, X[:, :, None, 0])  # obstacles: n . dp + s
        add(Ro, X[:, :, None, 1])
        add(Ro, So)
        rows, cols = np.concatenate(rows), np.concatenate(cols)
        nnz = rows.size
        A = sp.csc_matrix((np.arange(1, nnz + 1, dtype=float), (rows, cols)), shape=(n, n))
        if A.nnz != nnz:
            raise AssertionError("duplicate entries in the QP constraint pattern")
        self._perm = A.data.astype(np.int64) - 1  # CSC position -> entry of our value order
        self._A = A
        # constant cost Hessian (0.5 z'Pz): every step's state block W (2Q on outputs, 2L on
        # formation: state_hessian), 2R on inputs, 2w on slacks
        R = np.asarray(R)
        pr, pc, pv = [], [], []

        def addp(r, c, v):
            r, c, v = np.broadcast_arrays(r, c, v)
            pr.append(r.ravel()), pc.append(c.ravel()), pv.append(v.ravel().astype(float))

        W = state_hessian(nV, edges, Q, L)
        wr, wc = np.nonzero(W)
        Xk = X.transpose(1, 0, 2).reshape(N, nV * NX)  # step k's states, in W's order (b 6 + r)
        addp(Xk[:, wr], Xk[:, wc], W[wr, wc])
        addp(U, U, 2 * R)
        addp(Sb, Sb, 2 * w_slack)
        addp(So, So, 2 * w_obs)
        P = sp.csc_matrix((np.concatenate(pv), (np.concatenate(pr), np.concatenate(pc))), shape=(n, n))
        self._P = sp.triu(P, format="csc")
        self._Pfull = P
        # CSC positions of the step-dependent values (Phi_k, k >= 1; Psi_k; obstacle normals),
        # so an update writes them in place: no concatenation, no permutation per step
        inv = np.empty(nnz, np.int64)
        inv[self._perm] = np.arange(nnz)
        sizes = [nV * N * NX, nV * (N - 1) * NX * NX, nV * N * NX * NU, nV * N * NU, nV * N * NB,
                 nV * N * NB, nV * N * nO, nV * N * nO, nV * N * nO]
        starts = np.concatenate([[0], np.cumsum(sizes)])
        self._pos_phi = inv[starts[1] : starts[2]]
        self._pos_psi = inv[starts[2] : starts[3]]
        self._pos_n0 = inv[starts[6] : starts[7]]
        self._pos_n1 = inv[starts[7] : starts[8]]
        # values of the constant entries, written once
        self._l = np.zeros(n)
        self._u = np.zeros(n)
        self._q = np.zeros(n)
        self._z = np.zeros(n)
        self._y = np.zeros(n)
        # warm start: entry j of a block's step k comes from step min(k + s, N - 1) when the
        # previous solution is shifted by s periods (rows mirror the variables, so the same map
        # shifts the duals)
        self._step_of = np.empty(n, np.int64)
        self._shift_base = np.empty(n, np.int64)
        for idx, w in ((X, NX), (U, NU), (Sb, NB), (So, nO)):
            if w == 0:
                continue
            k = np.broadcast_to(np.arange(N)[None, :, None], idx.shape)
            self._step_of[idx.ravel()] = k.ravel()
            self._shift_base[idx.ravel()] = (idx - k * w).ravel()
        self._shift_ix = {}  # s -> source indices (shifted)
        self._shift_width = np.empty(n, np.int64)
        for idx, w in ((X, NX), (U, NU), (Sb, NB), (So, nO)):
            if w:
                self._shift_width[idx.ravel()] = w
        # initial matrix values (the caller's linearisation, no obstacle normals yet)
        self._Ax = self.A_values(Phi, Psi, np.zeros((nV, N, max(self.nO, 0), 2)))
        self.prescale = bool(prescale)
        P_osqp, A_osqp = self._P, sp.csc_matrix((self._Ax, A.indices, A.indptr), shape=(n, n))
        if self.prescale:  # module docstring, "Equilibration"
            passes = int(settings.get("scaling", 10))
            self._D, self._E, self._c = ruiz_equilibration(P, A_osqp, passes)
            col = np.repeat(np.arange(n), np.diff(A.indptr))  # the column of every stored entry
            self._fac = self._E[A.indices] * self._D[col]  # A~x = Ax * fac
            self._cD = self._c * self._D
            self._cE = self._c / self._E  # y~ = y * cE; y = y~ / cE
            P_osqp = sp.triu(sp.diags(self._cD) @ P @ sp.diags(self._D), format="csc")
            A_osqp = sp.csc_matrix((self._Ax * self._fac, A.indices, A.indptr), shape=(n, n))
            settings = {**settings, "scaling": 0}
        self.solver = osqp.OSQP()
        with quiet_osqp():
            self.solver.setup(P_osqp, np.zeros(n), A_osqp, -np.inf * np.ones(n), np.inf * np.ones(n), **settings)
        self._ext = self.solver._solver  # the compiled solver: skips the wrapper's per-call checks
        self._infty = float(self.solver.constant("OSQP_INFTY"))
        #: OSQP status of every solve (its status string) and failed matrix updates
        #: (:data:`KKT_FAILED`), counted over the QP's life
        self.statuses = Counter()
        #: False after a matrix update OSQP refused (the next solve is not trusted)
        self.update_ok = True
        self._quiet = quiet_osqp()
        # the settings object of the compiled solver, and the values the polished stages change
        self._settings = self.solver.settings
        keys = sorted({k for st in POLISH_STAGES for k in st} | {"max_iter"})
        self._base = {k: getattr(self._settings, k) for k in keys}
        self._eps = float(self._settings.eps_abs)
        #: of the last :meth:`solve`: OSQP iterations and solve + polish time summed over its
        #: stages (s), the stage that gave the solution (index into :data:`POLISH_STAGES`; -1
        #: the capped plain solve, ``len(POLISH_STAGES)`` the plain solve after the stages, 0 for
        #: a plain call) and whether a polish was accepted
        self.last_iters, self.last_time, self.last_stage, self.last_polished = 0, 0.0, 0, False

    def A_values(self, Phi, Psi, nrm):
        """Constraint values in the order of the pattern's construction, permuted to CSC order."""
        nV, N, nO = self.nV, self.N, self.nO
        v = [
            -np.ones(nV * N * NX),
            Phi[:, 1:].ravel(),
            Psi.ravel(),
            np.ones(nV * N * NU),
            np.ones(nV * N * NB),
            -np.ones(nV * N * NB),
            nrm[..., 0].ravel(),
            nrm[..., 1].ravel(),
            np.ones(nV * N * nO),
        ]
        return np.concatenate(v)[self._perm]

    def write_A(self, Phi, Psi, nrm):
        """Write the step-dependent matrix values in place (same result as :meth:`A_values`)."""
        Ax = self._Ax
        write_matrix(Ax, self._pos_phi, self._pos_psi, Phi, Psi)  # compiled scatter (issue 10)
        if self.nO:
            Ax[self._pos_n0] = nrm[..., 0].ravel()
            Ax[self._pos_n1] = nrm[..., 1].ravel()
        return Ax

    def update(self, q, l, u, Ax, finite: bool = False):
        """New vectors and matrix values (same pattern). ``l, u`` are clipped to OSQP's
        infinity, as its Python wrapper does, unless the caller knows them finite (``finite``)."""
        if not finite:
            inf = self._infty
            l = np.maximum(l, -inf)
            u = np.minimum(u, inf)
        if self.prescale:  # the fixed equilibration (module docstring); the scaled bounds clipped
            # again, so an infinite bound stays OSQP's infinity whatever E
            qs, ls, us, Axs = self._cD * q, self._E * l, self._E * u, Ax * self._fac
            if not finite:
                ls, us = np.maximum(ls, -inf), np.minimum(us, inf)
        else:
            qs, ls, us, Axs = q, l, u, Ax
        self._ext.update_data_vec(q=qs, l=ls, u=us)
        saved, sys.stdout = sys.stdout, self._quiet.sink  # OSQP's C errors print here (module doc)
        try:
            flag = self._ext.update_data_mat(P_x=None, P_i=None, A_x=Axs, A_i=None)
        finally:
            sys.stdout = saved
        self.update_ok = not flag
        if flag:
            self.statuses[KKT_FAILED] += 1
            self._quiet.sink.text = ""
        self._Ax, self._q, self._l, self._u = Ax, q, l, u

    def shifted(self, v, s: int):
        """``v`` (a primal or dual vector) shifted by ``s`` steps, the last step repeated."""
        ix = self._shift_ix.get(s)
        if ix is None:  # the source index of every entry, once per shift
            k = np.minimum(self._step_of + s, self.N - 1)
            ix = self._shift_ix[s] = self._shift_base + k * self._shift_width
        return v[ix]

    def _apply(self, values):
        for k, v in values.items():
            setattr(self._settings, k, v)
        self._ext.update_settings(self._settings)

    def _run(self):
        saved, sys.stdout = sys.stdout, self._quiet.sink
        try:
            self._ext.solve()
        finally:
            sys.stdout = saved
        return self._ext.info

    def _accepted(self, info):
        """A polished solution that meets the plain tolerance as an absolute bound."""
        eps = self._eps
        return (info.status_val == osqp.SolverStatus.OSQP_SOLVED and info.status_polish == 1
                and info.prim_res <= eps and info.dual_res <= eps and abs(info.duality_gap) <= eps)

    def solve(self, x0=None, y0=None, polish=False, first_plain=0):
        """Warm-start and solve: primal at ``x0`` (zeros if None: the nominal), dual at ``y0``
        (None: OSQP keeps its last dual iterate). ``polish``: the stages of
        :data:`POLISH_STAGES`, after at most ``first_plain`` iterations of the plain solve
        (0: none; a plain solve that converges within them is the answer), and the plain solve
        to its end only if no polish is accepted; else the plain solve alone. Every stage
        continues the iterates of the one before. Returns ``(x, y, info)``, OSQP's solution and
        info object read from the compiled solver (iterations and times of all stages in
        :attr:`last_iters`, :attr:`last_time`); after a refused matrix update (``update_ok``
        False) no solve runs and ``x, y`` are None."""
        self.last_iters, self.last_time, self.last_stage, self.last_polished = 0, 0.0, 0, False
        if not self.update_ok:  # OSQP refused the matrix (counted in update): nothing to solve;
            # the next solve starts from zero duals, not from this data's iterates
            self._ext.warm_start(np.zeros(self.nz), np.zeros(self.nz))
            return None, None, self._ext.info
        if x0 is None:
            x0 = np.zeros(self.nz)
        elif self.prescale:  # into the scaled problem's variables (module docstring)
            x0 = x0 / self._D
        if self.prescale and y0 is not None:
            y0 = y0 * self._cE
        self._ext.warm_start(x0, y0)
        info, done = None, False
        if polish and first_plain > 0:
            self._apply({"max_iter": int(first_plain)})
            info = self._run()
            self.last_iters += info.iter
            self.last_time += info.solve_time
            done = info.status_val == osqp.SolverStatus.OSQP_SOLVED
            self.last_stage = -1
            self._apply(self._base)
        if polish and not done:
            for j, stage in enumerate(POLISH_STAGES):
                self._apply(stage)
                info = self._run()
                self.last_iters += info.iter
                self.last_time += info.solve_time + info.polish_time
                if self._accepted(info):
                    self.last_stage, self.last_polished, done = j, True, True
                    break
            self._apply(self._base)  # the plain settings again (the next step's default)
        if not done:  # plain ADMM to OSQP_SETTINGS' tolerance, from the same iterates
            info = self._run()
            self.last_iters += info.iter
            self.last_time += info.solve_time
            self.last_stage = len(POLISH_STAGES) if polish else 0
        sol = self._ext.solution
        if self.prescale:
            self._z, self._y = self._D * sol.x, sol.y / self._cE
        else:
            self._z, self._y = np.array(sol.x), np.array(sol.y)
        self.statuses[info.status] += 1
        return self._z, self._y, info

    def data(self):
        """The last QP ``min 0.5 z'Pz + q'z, l <= Az <= u`` (dense arrays, P symmetric) and
        OSQP's solution ``z``."""
        A = sp.csc_matrix((self._Ax, self._A.indices, self._A.indptr), shape=self._A.shape)
        return self._Pfull.toarray(), self._q.copy(), A.toarray(), self._l.copy(), self._u.copy(), self._z.copy()
