"""The seed's decentralised LQ MPC (section 2.3, eqs. 2.3-2.6, steps 1-7).

Vehicle ``i`` solves, at every sampling instant ``t = mT``, the LQ problem (LQP^i) over the
prediction horizon ``N_p`` for itself and its formation neighbours ``G(i)``:

    min  sum_{j in V} sum_{k=1}^{N_p} ||y_k^{ref,j} - y_k^j||^2_Q + ||tau_{k-1}^j - tau_ref||^2_R
         + sum_{(a,b) in E(V)} sum_k ||D (y_k^a - y_k^b) - d^ab_k||^2_L            (2.3)
    s.t. x_{k+1}^j = Phi_k^j x_k^j + Psi_k^j tau_k^j + gamma_k^j,  x_0^j = x_t^j      (2.4)
         y_k^j = C x_k^j = (x, y, psi)                                                (2.5)
         x_k^j in [x_LB, x_UB] (soft),  tau_k^j in [tau_LB, tau_UB]                   (2.6)
         obstacle half-planes n . (x, y)_k^j >= b (soft, see :mod:`reachmpc.lqmpc.obstacles`)

with ``V = {i} u G(i)``. As (2.4)-(2.6) hold for every ``j in V``, the neighbours' inputs are
decision variables too; (2.3) as printed lists vehicle ``i``'s terms only, and we add the
neighbours' own trajectory and effort terms (same ``Q``, ``R``) so that their predicted inputs
are well posed (otherwise ``i`` would assume its neighbours do all the formation keeping for
free). ``E(V)`` are the formation edges with both ends in ``V``; for the pair this is exactly
(2.3). With identical data, the two vehicles of the pair solve the same problem.

Linearisation and deviation variables. ``Phi_k, Psi_k, gamma_k`` are the exact ZOH
discretisation (:func:`reachmpc.vehicle.discretize.zoh`) of (2.1) linearised about a *nominal*
trajectory, re-computed at every step: it starts at the current estimates and follows the
previous optimal prediction (shifted by one period; the reference before the first solve) under
the shifted plan plus a fixed LQR correction towards it (:meth:`LQMPC._solve`). The QP is
written in deviations ``dx_k = x_k - xbar_k``, ``dtau_k = tau_k - taubar_k`` (``dx_0 = 0``,
``dx_{k+1} = Phi_k dx_k + Psi_k dtau_k``); heading errors ``psibar - psi_ref`` are wrapped.

Solver (``solver``, docs/lqmpc.md "Solver choice"). Either OSQP on the sparse (non-condensed)
form, set up once in :meth:`LQMPC.reset` and equilibrated there once (``scaling="once"``,
:mod:`reachmpc.lqmpc.qp`; each step updates ``q, l, u`` and the values ``Ax`` of the fixed
sparsity pattern, ``P`` constant, and warm-starts), or the same QP condensed onto the inputs and
solved exactly by DAQP (:mod:`reachmpc.lqmpc.condensed`); ``"auto"``, the default, takes DAQP for
a pair and, with an obstacle in view, up to five blocks (:data:`CONDENSED_MAX_VARIABLES`,
:data:`CONDENSED_MAX_VARIABLES_OBSTACLE`), OSQP otherwise. State bounds and obstacle half-planes
carry free slacks with a large quadratic penalty, so disturbances cannot make the QP infeasible.
A step whose status is not ``solved`` (infeasible, max-iter, ...) falls back to the shifted
previous plan, clipped to the bounds, and is counted: ``Decision.fallback`` names the failed
solve (``"qp_"`` and the solver's status, e.g. ``"qp_maximum_iterations_reached"``,
``"qp_kkt_not_quasidefinite"`` for a matrix update OSQP could not factorise,
``"qp_row_rounds_exceeded"`` for DAQP's lazy soft rows, or ``"qp_non_finite"``),
``Decision.info["n_fallback"]`` counts them and ``Decision.info["osqp_statuses"]`` (also
:attr:`LQMPC.osqp_statuses`) counts every status so far, ``info["qp_solver"]`` names the step's
solver; OSQP's own C-level messages are kept off the terminal (:mod:`reachmpc.lqmpc.qp`).

Neighbour data (steps 2-3). Every step sends the own state and the first ``plan_steps`` planned
inputs (:func:`reachmpc.control.messages.encode_state`, 64 bytes for 8 steps: one EvoLogics instant
message). Neighbour ``j``'s initial state ``x_t^j`` is, in this order:

* channel mode ``none``: no data ever -- ``j`` is assumed to sit at its reference slot, applying
  the feed-forward ``tau_ref`` (source ``"reference"``);
* a new message arrived: with ``predict = true`` its state is propagated through the delay by a
  :class:`reachmpc.control.neighbours.NeighbourModel` running the transmitted plan (``"predicted"``); with
  ``predict = false`` the stale state is used as is (``"stale"``);
* no new message (lost or late), after a first solve: the vehicle's own model of ``j``, i.e.
  the state its previous QP predicted for ``j`` at ``t`` (``"model"``);
* nothing received yet: the reference slot (``"reference"``).

Two layers (section 2.3, "Outline"). :meth:`LQMPC.step` is the upper layer at the sampling period
``T``; with ``control_horizon = c`` it re-solves every ``c`` periods and applies the plan in
between (steps 5-7). :meth:`LQMPC.inner` is the fast low-level loop at the simulation step:
``tau = tau_plan + K (x_plan(t) - x(t))`` clipped to the actuator box, with ``x_plan`` the own
plan over the current period (affine ZOH model at ``dt``) and ``K`` a fixed discrete LQR gain of
the straight-cruise linearisation, applied to the error expressed in the plan's heading frame
(the shared :class:`reachmpc.control.lowlevel.PlanTracker`, so both controllers have the same lower layer).
"""

from __future__ import annotations

import math
import numbers
import time
from collections import Counter

import numpy as np
import osqp

from reachmpc.control.neighbours import NeighbourModel
from reachmpc.control.messages import encode_state
from reachmpc.control.interface import Controller, Decision, Setup
from reachmpc.control.objective import formation_factor
from reachmpc.vehicle.discretize import linearize, zoh
from reachmpc.control.lowlevel import PlanTracker, cruise_lqr_gain
from reachmpc.vehicle.frames import wrap_angle
from reachmpc.vehicle.model import NU, NX, packed_params
from reachmpc.lqmpc.obstacles import HalfPlaneObstacle, starboard_normal
from reachmpc.lqmpc.qp import (KKT_FAILED, OSQP_SETTINGS, OSQP_SETTINGS_BEFORE, PLAIN_FIRST_ITERS,  # noqa: F401
                               SparseQP)
from reachmpc.lqmpc.condensed import CondensedQP
from reachmpc.lqmpc.rollout import nominal_rollout, nominal_rollout_reference
from reachmpc.lqmpc.assembly import compiled_vectors_args, qp_vectors
from reachmpc.mission.paths import as_state, sample_index

try:  # np.clip's ufunc without its Python wrapper (7 us a call on the dev box; issue 10)
    from numpy._core.umath import clip as _clip  # NumPy >= 2
except ImportError:  # pragma: no cover - NumPy 1.26
    from numpy.core.umath import clip as _clip


#: The most condensed inputs (``blocks x N_p x 2``) for which ``solver="auto"`` takes DAQP: its
#: refactorisation of the dense Hessian at each step took 0.06 / 0.36 / 1.2 ms at 40 / 80 / 120
#: inputs on the 2-core dev box (session 21), while OSQP's sparse solve grows about linearly in
#: the blocks; the pair (80) is faster with DAQP, three blocks (120) with OSQP (docs/lqmpc.md,
#: "Solver choice").
CONDENSED_MAX_VARIABLES = 80
#: ... and up to which ``"auto"`` takes DAQP while an obstacle is in view (OSQP otherwise): with an
#: obstacle OSQP's ADMM needs tens to hundreds of iterations and a polish, and at 120 inputs (three
#: blocks) DAQP's step had the lower median and a tail 4-10x shorter (p99 17.5 against 100 ms,
#: n = 5 line abreast, session 21); 200 (five blocks: two neighbours each side) since session 22,
#: where the centre vehicle's OSQP steps reached 96-116 ms against DAQP's 11 (docs/lqmpc.md).
CONDENSED_MAX_VARIABLES_OBSTACLE = 200


class LQMPC(Controller):
    """Decentralised LQ MPC of seed section 2.3 (see the module docstring).

    Parameters
    ----------
    u_bounds : (float, float)
        Soft surge-speed bounds of (2.6), m/s.
    v_max : float
        Soft sway-speed bound ``|v| <= v_max``, m/s.
    r_max : float or None
        Soft yaw-rate bound, rad/s (None: the vehicle's ``r_max``, the DUNE 30 deg/s cap).
    slack_weight, obstacle_weight : float
        Quadratic penalties on the state-bound and obstacle slacks.
    obstacle_margin : float
        Extra growth of each obstacle beyond its ``safety_radius`` in the constraints, m.
    plan_steps : int
        Planned inputs sent with the state (8 fit a 64-byte message).
    inner_gain : bool
        Use the fast low-level loop (False: zero-order hold of the MPC input).
    inner_Q : 6 floats
        LQR state weights of the low-level gain on (along, cross, psi, u, v, r) errors.
    osqp_settings : dict
        Overrides of :data:`OSQP_SETTINGS` (tolerances, ``max_iter``, ...).
    rollout : {"compiled", "reference"}
        Nominal rollout and ZOH along the horizon: the compiled routine
        (:func:`reachmpc.lqmpc.rollout.nominal_rollout`) or its NumPy reference.
    warm_start : {"shifted", "zero"}
        OSQP's starting point: the previous solution shifted by the periods since it (primal
        and dual), or the nominal (``dz = 0``) with the last dual iterate (the path before
        issue 10).
    polish : {"obstacles", "always", "never"}
        When OSQP's solve is the polished one (:data:`reachmpc.lqmpc.qp.POLISH_STAGES`: loose
        ADMM, then the exact solve on the active set, the plain ADMM solve if that is not
        accepted): with an obstacle in view (default; at once when the nominal trajectory lies
        inside a half-plane, where the plain solve needs hundreds of iterations, else only if
        the plain solve has not converged in :data:`reachmpc.lqmpc.qp.PLAIN_FIRST_ITERS`
        iterations), at every step, or never (the path before: plain ADMM to
        ``osqp_settings``' tolerance). docs/lqmpc.md, "The obstacle QP".
    scaling : {"once", "osqp"}
        The QP's equilibration: OSQP's Ruiz passes computed once at setup on the reference
        linearisation and kept (default; :mod:`reachmpc.lqmpc.qp`, "Equilibration"), or OSQP's
        own, recomputed at every matrix update (the path before).
    solver : {"auto", "osqp", "daqp"}
        The QP's solver: OSQP on the sparse QP (:class:`reachmpc.lqmpc.qp.SparseQP`, with the
        settings, equilibration, warm start and polish above), or the same QP condensed onto the
        inputs and solved exactly by DAQP's dual active-set method, the soft rows added lazily
        (:class:`reachmpc.lqmpc.condensed.CondensedQP`; ``osqp_settings``, ``warm_start``,
        ``polish`` and ``scaling`` do not apply). ``"auto"`` (default): DAQP while the condensed
        QP has at most :data:`CONDENSED_MAX_VARIABLES` inputs (a pair at ``N_p = 20``), OSQP
        above, where DAQP's dense factorisation grows with their cube, except while an obstacle
        is in view and the QP has at most :data:`CONDENSED_MAX_VARIABLES_OBSTACLE` inputs (then
        DAQP again); the solver of the last step is :attr:`qp_solver`. docs/lqmpc.md, "Solver
        choice".
    sqp_iterations : int
        Linearise-solve passes per step (steps 4-6). 1 (default): the seed's one linearisation
        along the nominal per step (sec. 2.3). ``n > 1``: each further pass re-linearises (2.4)
        about the plan the previous pass returned and solves again (sequential QP), which
        converges to the optimum of the nonlinear MPC problem over the same horizon: the
        yardstick of how much the single linearisation costs (docs/design.md sec. 10.10).
    formation_cost : {"team", "once"}
        How the QP counts a formation edge between two planned vehicles
        (:mod:`reachmpc.control.objective`): ``"team"`` (default) with weight ``2 L``, the sum of
        the planned vehicles' costs (2.3) as Table 2.1's C counts it (measured: lower C in all ten
        cells, docs/design.md 10.27); ``"once"``: ``L`` (the reading before session 27).
    """

    name = "lqmpc"
    SIDE_TIE = 0.5  # m: closer than this to the obstacle's centre line counts as head-on

    def __init__(self, u_bounds=(0.0, 1.6), v_max=0.5, r_max=None, slack_weight=1e3,
                 obstacle_weight=1e3, obstacle_margin=1.0, plan_steps=8, inner_gain=True,
                 inner_Q=(1.0, 1.0, 10.0, 5.0, 1.0, 1.0), osqp_settings=None, rollout="compiled",
                 warm_start="shifted", polish="obstacles", sqp_iterations=1, scaling="once", solver="auto",
                 formation_cost="team"):
        self.formation_cost = formation_cost
        self.form_factor = formation_factor(formation_cost)
        if isinstance(sqp_iterations, bool) or not isinstance(sqp_iterations, numbers.Integral) or sqp_iterations < 1:
            raise ValueError(f"sqp_iterations must be an integer >= 1, got {sqp_iterations!r}")
        self.sqp_iterations = int(sqp_iterations)
        if not (len(u_bounds) == 2 and u_bounds[0] < u_bounds[1]):
            raise ValueError(f"u_bounds must be (low, high) with low < high, got {u_bounds!r}")
        for nm, val in (("v_max", v_max), ("slack_weight", slack_weight),
                        ("obstacle_weight", obstacle_weight)):
            if not val > 0:
                raise ValueError(f"{nm} must be > 0, got {val!r}")
        if r_max is not None and not r_max > 0:
            raise ValueError(f"r_max must be > 0 or None, got {r_max!r}")
        if not obstacle_margin >= 0:
            raise ValueError(f"obstacle_margin must be >= 0 m, got {obstacle_margin!r}")
        if int(plan_steps) != plan_steps or plan_steps < 0:
            raise ValueError(f"plan_steps must be a non-negative integer, got {plan_steps!r}")
        if len(inner_Q) != NX or any(q < 0 for q in inner_Q):
            raise ValueError("inner_Q must be 6 non-negative weights")
        self.u_bounds, self.v_max, self.r_max_opt = tuple(map(float, u_bounds)), float(v_max), r_max
        self.w_slack, self.w_obs = float(slack_weight), float(obstacle_weight)
        self.obstacle_margin, self.plan_steps = float(obstacle_margin), int(plan_steps)
        self.inner_gain, self.inner_Q = bool(inner_gain), np.asarray(inner_Q, float)
        if rollout not in ("compiled", "reference"):
            raise ValueError(f"rollout must be 'compiled' or 'reference', got {rollout!r}")
        if warm_start not in ("shifted", "zero"):
            raise ValueError(f"warm_start must be 'shifted' or 'zero', got {warm_start!r}")
        if polish not in ("obstacles", "always", "never"):
            raise ValueError(f"polish must be 'obstacles', 'always' or 'never', got {polish!r}")
        if scaling not in ("once", "osqp"):
            raise ValueError(f"scaling must be 'once' or 'osqp', got {scaling!r}")
        if solver not in ("auto", "osqp", "daqp"):
            raise ValueError(f"solver must be 'auto', 'osqp' or 'daqp', got {solver!r}")
        self.solver = solver
        self.scaling = scaling
        self.rollout, self.warm_start, self.polish = rollout, warm_start, polish
        self.osqp_settings = dict(OSQP_SETTINGS)
        self.osqp_settings.update(osqp_settings or {})

    # ---------------------------------------------------------------------------------------
    # Setup (step 1: initialisation)
    # ---------------------------------------------------------------------------------------

    def reset(self, setup: Setup) -> None:
        super().reset(setup)
        sc, p = setup.scenario, setup.params
        self.sc, self.p, self.i = sc, p, setup.index
        #: the QP's formation weight: the scenario's L times the objective's edge count
        self.L = self.form_factor * np.asarray(sc.form.weight, float)
        self.N, self.T, self.dt = sc.mpc.horizon, sc.mpc.T, sc.dt
        self.c_h, self.S = sc.mpc.control_horizon, sc.substeps
        self.V = [self.i] + list(setup.neighbours)
        self.nV = len(self.V)
        blk = {j: b for b, j in enumerate(self.V)}
        self.edges = [(blk[a], blk[b]) for a, b in sc.form.edges if a in blk and b in blk]
        r_max = p.r_max if self.r_max_opt is None else float(self.r_max_opt)
        self.xb_lb = np.array([self.u_bounds[0], -self.v_max, -r_max])
        self.xb_ub = np.array([self.u_bounds[1], self.v_max, r_max])
        # one slot of half-plane rows per obstacle the area may hold, filled when one is seen
        self.nO = setup.max_obstacles
        self.obstacles: list = [None] * self.nO
        self._seen: dict = {}  # id(obstacle) -> slot
        # reference on the MPC grid t = mT for the whole mission plus one horizon (extended on
        # demand past it: the path has no fixed end)
        # formation terms of q for all edges at once: incidence (blocks x edges), offsets (E, M, 2)
        self._inc = np.zeros((self.nV, len(self.edges)))
        for e, (a, b) in enumerate(self.edges):
            self._inc[a, e], self._inc[b, e] = 1.0, -1.0
        self.xref = None
        self._cover_reference(int(round(sc.duration / self.T)))
        self.prm, self._lb, self._ub = packed_params(p), p.tau_lb, p.tau_ub
        self.models = {j: NeighbourModel(p, self.dt, sc.current) for j in self.V[1:]}
        self.communicate, self.predict = setup.communicate, setup.predict
        self._build_qp()
        self._qv_args = compiled_vectors_args(self)  # the mission constants of qp_vectors
        self.tracker = PlanTracker(p, self.dt, self.T, sc.cost.R, self.inner_Q, sc.current,
                                   enabled=self.inner_gain)  # the lower layer
        self.K = self.tracker.K
        self.K_T = cruise_lqr_gain(p, self.T, sc.cost.R, self.inner_Q)  # stabilises the nominal
        self.plan_tau = None  # (nV, N, 2) absolute inputs of the last solve
        self.plan_x = None  # (nV, N+1, 6) predicted states of the last solve
        self.t_solve = None
        self.n_fallback = self.n_solves = 0
        self._z = self._y = None  # last QP solution (deviations) for the shifted warm start
        self._sides = np.zeros((self.nV, self.nO), int)  # passing sides, 0 = not chosen yet
        self._plan_shift = {}  # since -> flat indices of the shifted plan (_shifted_plan)
        self._Xf, self._Uf = self.X.ravel(), self.U.ravel()  # flat indices of the states, inputs
        self._XUf = np.concatenate([self._Xf, self._Uf])
        self._no_normals = np.zeros((self.nV, self.N, 0, 2))
        self._no_normals.flags.writeable = False
        # without obstacle slots every bound of the QP is finite when the boxes are (the obstacle
        # rows' are +-inf until an obstacle is seen): OSQP's clip to its infinity can be skipped
        self._finite_bounds = not self.nO and bool(np.isfinite(np.concatenate(
            [self.xb_lb, self.xb_ub, np.ravel(p.tau_lb), np.ravel(p.tau_ub)])).all())

    def _current_changed(self, current):
        """:meth:`Controller.set_current`: the nominal rollout and its linearisation (each step),
        the neighbours' prediction models and the lower layer carry the new current."""
        for m in self.models.values():
            m.current = current
        self.tracker.current = current

    @property
    def osqp_statuses(self):
        """QP status -> solves so far, over the vehicle's QP solvers (OSQP's status strings, DAQP's
        ``"solved"`` and its failures, ``"kkt_not_quasidefinite"`` -> matrix updates OSQP refused)."""
        if len(self._qps) == 1:
            return self.qp.statuses
        return sum((qp.statuses for qp in self._qps.values()), Counter())

    def _cover_reference(self, m):
        """Make ``xref, tref, dref`` cover grid steps ``0 .. m + N + 1`` (issue 14 item 8)."""
        need = m + self.N + 2
        if self.xref is not None and need <= len(self.xref):
            return
        M = need if self.xref is None else max(need, 2 * len(self.xref))
        tg = np.arange(M) * self.T
        xr, tr = self.sc.reference_states(tg)
        self.xref, self.tref = xr[:, self.V], tr[:, self.V]  # (M, nV, 6), (M, nV, 2)
        self.dref = {(a, b): self.sc.form.desired_offset(self.sc.ref, self.V[a], self.V[b], tg)
                     for a, b in self.edges}
        self._dref = (np.stack([self.dref[ab] for ab in self.edges]) if self.edges
                      else np.zeros((0, M, 2)))

    def _build_qp(self):
        """The QP solver(s) of this vehicle's QP (``solver``, module docstring): the sparse QP
        (:class:`reachmpc.lqmpc.qp.SparseQP`, set up on the reference linearisation) and/or its
        condensed form (:class:`reachmpc.lqmpc.condensed.CondensedQP`); the index arrays ``X, U,
        Sb, So`` locate the variables of the sparse layout either way."""
        sc = self.sc
        nw = self.nV * self.N * NU
        if self.solver == "auto":
            kinds = ("daqp",) if nw <= CONDENSED_MAX_VARIABLES else \
                ("osqp", "daqp") if self.nO and nw <= CONDENSED_MAX_VARIABLES_OBSTACLE else ("osqp",)
        else:
            kinds = (self.solver,)
        self._qps = {}
        for kind in kinds:
            if kind == "daqp":
                self._qps[kind] = CondensedQP(self.N, self.nV, self.nO, self.edges, sc.cost.Q, sc.cost.R,
                                              self.L, self.w_slack, self.w_obs)
            else:
                Phi, Psi = self._linearise_reference(0)
                self._qps[kind] = SparseQP(self.N, self.nV, self.nO, self.edges, sc.cost.Q, sc.cost.R, self.L,
                                           self.w_slack, self.w_obs, Phi, Psi, self.osqp_settings,
                                           prescale=self.scaling == "once")
        #: the QP solver of the last step (before the first: of a step without an obstacle in view)
        self.qp_solver = kinds[0]
        self.qp = self._qps[kinds[0]]
        self.nz, self.X, self.U, self.Sb, self.So = self.qp.nz, self.qp.X, self.qp.U, self.qp.Sb, self.qp.So

    def _linearise_reference(self, m):
        xr, tr = self.xref[m : m + self.N], self.tref[m : m + self.N]  # (N, nV, ...)
        Phi, Psi, _ = zoh(*linearize(xr, tr, self.p, self.sc.current), self.T)
        return np.swapaxes(Phi, 0, 1), np.swapaxes(Psi, 0, 1)

    # ---------------------------------------------------------------------------------------
    # Upper layer (steps 2-7)
    # ---------------------------------------------------------------------------------------

    def step(self, t, state, inbox, obstacles=()):
        state = as_state(state)  # issue 14 item 8: array-likes, one-line error otherwise
        m = sample_index(t, self.T)  # same grid tolerance as the reach-set MPC
        t = m * self.T
        self._cover_reference(m)
        self._see(obstacles)
        since = None if self.t_solve is None else int(round((t - self.t_solve) / self.T))
        x0, tau_nom, src = self._initial_states(t, m, state, inbox, since)
        info = {"neighbour_estimates": {j: x0[b].copy() for b, j in enumerate(self.V) if b},
                "neighbour_source": src}
        fallback = None
        if since is None or since >= self.c_h:
            fallback, solve_info = self._solve(t, m, x0, tau_nom)
            for _ in range(self.sqp_iterations - 1):  # sequential QP: about the plan just solved
                if fallback is not None:
                    break
                fallback, solve_info = self._solve(t, m, x0, self.plan_tau.copy())
            info.update(solve_info)
            since = 0
        else:
            info.update(status="held")
        tau = _clip(self.plan_tau[0, since], self._lb, self._ub)
        info["n_fallback"], info["n_solves"] = self.n_fallback, self.n_solves
        self.tracker.plan(t, state, tau[None])
        plan = self.plan_tau[0, since : since + self.plan_steps] if self.plan_steps else None
        msg, size = encode_state(t, state, plan, self.T) if self.communicate else (None, 0)
        return Decision(tau=tau, message=msg, size_bytes=size, fallback=fallback, info=info,
                        planned_state=self.plan_x[0, min(since + 1, self.N)].copy())

    def _see(self, obstacles):
        """Give each newly visible obstacle its slot of half-plane rows (grown by the safety radius
        plus ``obstacle_margin``, convex hull)."""
        for ob in obstacles:
            if id(ob) in self._seen:
                continue
            if len(self._seen) >= self.nO:
                raise ValueError(f"more obstacles visible than the mission declared ({self.nO}); "
                                 "list every obstacle of the area in the scenario")
            slot = self._seen[id(ob)] = len(self._seen)
            self.obstacles[slot] = HalfPlaneObstacle.from_polygon(
                ob.polygon, ob.safety_radius + self.obstacle_margin, ob.appear_time)

    def _initial_states(self, t, m, state, inbox, since):
        """Step 3: own state and neighbour estimates, with nominal input sequences."""
        N, nV = self.N, self.nV
        x0 = np.empty((nV, NX))
        x0[0] = state
        tau_nom = self._shifted_plan(m, since)
        src = {}
        fresh = set()
        for msg in sorted(inbox, key=lambda mm: mm.send_time):
            if msg.sender in self.models and self.models[msg.sender].reset_from_message(msg):
                fresh.add(msg.sender)
        for b, j in enumerate(self.V[1:], start=1):
            mdl = self.models[j]
            if j in fresh:
                plan = mdl.plan
                if self.predict:
                    x0[b] = mdl.predict(t)
                    skip = int(math.floor((t - mdl.stamp) / self.T + 1e-9))
                    src[j] = "predicted"
                else:
                    x0[b] = mdl.state
                    skip = 0
                    src[j] = "stale"
                if plan is not None and len(plan) > skip:
                    seg = plan[skip : skip + N]
                    tau_nom[b, : len(seg)] = seg
            elif self.communicate and since is not None:
                x0[b] = self.plan_x[b, min(since, N)]
                src[j] = "model"
            else:
                x0[b] = self.xref[m, b]
                tau_nom[b] = self.tref[m : m + N, b]
                src[j] = "reference"
        return x0, _clip(tau_nom, self._lb, self._ub, out=tau_nom), src

    def _shifted_plan(self, m, since):
        """Previous plan shifted to ``t`` (last input repeated); ``tau_ref`` before the first."""
        if since is None:
            return self.tref[m : m + self.N].transpose(1, 0, 2).copy()
        s = min(since, self.N - 1)
        ix = self._plan_shift.get(s)
        if ix is None:  # flat positions of plan_tau[b, min(k + s, N - 1), c], once per s
            k = np.minimum(np.arange(self.N) + s, self.N - 1)
            ix = self._plan_shift[s] = ((np.arange(self.nV)[:, None, None] * self.N + k[None, :, None]) * NU
                                        + np.arange(NU)).ravel()
        return self.plan_tau.ravel()[ix].reshape(self.nV, self.N, NU)

    def _nominal(self, m, since):
        """Linearisation trajectory ``xbar_0..N-1`` (nV, N, 6): the previous predicted
        trajectory shifted to ``t`` (the reference trajectory before the first solve)."""
        if since is None:
            return self.xref[m : m + self.N].transpose(1, 0, 2).copy()
        xb = self.plan_x[:, min(since, self.N) :]
        pad = self.N - xb.shape[1]
        if pad > 0:  # control horizon > 1: hold the last predicted state
            xb = np.concatenate([xb, np.repeat(xb[:, -1:], pad, axis=1)], axis=1)
        return xb.copy()

    def _solve(self, t, m, x0, tau_shift):
        """Steps 4-6: linearise along the nominal, update the QP in place, solve, check.

        The nominal starts at the current estimates ``x0`` and follows the previous optimal
        prediction (shifted to ``t``; the reference before the first solve) under the shifted
        plan plus a fixed LQR correction towards it, ``taubar_k = tau_shift_k + K_T e_k``; (2.4)
        is linearised about every ``(xbar_k, taubar_k)`` on the way, so ``dx_0 = 0`` and the
        affine models are exact at the nominal. Rolling the open-loop shifted plan forward would
        follow the unstable sway-yaw mode (|eig Phi| > 1); linearising about the old prediction
        without the correction leaves the model far from the vehicle after a disturbance.

        Returns ``(fallback, info)``: ``fallback`` is None when the QP solved, else the reason
        (``"qp_<OSQP status>"`` or ``"qp_non_finite"``), and the shifted plan is kept.
        """
        N, nV, p = self.N, self.nV, self.p
        t0 = time.perf_counter()
        since = None if self.t_solve is None else int(round((t - self.t_solve) / self.T))
        target = self._nominal(m, since)
        roll = nominal_rollout if self.rollout == "compiled" else nominal_rollout_reference
        extra = {"prm": self.prm} if self.rollout == "compiled" else {}
        xbar, tau_nom, Phi, Psi = roll(x0, target, tau_shift, self.K_T, p, self.current, self.T, **extra)
        t1 = time.perf_counter()
        q, l, u, nrm = self._vectors(t, m, xbar, tau_nom)
        live = any(ob is not None for ob in self.obstacles)
        # "auto" with two solvers: DAQP while an obstacle is in view, OSQP otherwise (docs/lqmpc.md)
        self.qp_solver = "daqp" if (live and "daqp" in self._qps) or "osqp" not in self._qps else "osqp"
        self.qp = self._qps[self.qp_solver]
        self.qp.update(q, l, u, self.qp.write_A(Phi, Psi, nrm), finite=self._finite_bounds)
        z0 = y0 = None
        if self.warm_start == "shifted" and self._z is not None and self.qp_solver == "osqp":
            # the previous solution shifted by `since` periods: duals and slacks shifted, the
            # primal states and inputs at the nominal (dz = 0), which is the shifted plan rolled
            # from the current state (docs/lqmpc.md, "Solver settings")
            z0, y0 = self.qp.shifted(self._z, since), self.qp.shifted(self._y, since)
            z0[self._XUf] = 0.0
        # with an obstacle in view: polished at once when the nominal is inside a half-plane (the
        # plain solve then takes hundreds of iterations), else after PLAIN_FIRST_ITERS plain ones
        # (docs/lqmpc.md, "The obstacle QP")
        cuts = live and bool(np.any(l[self.So] > 0.0))
        polish = self.polish == "always" or (self.polish == "obstacles" and live)
        first = 0 if (cuts or self.polish == "always") else PLAIN_FIRST_ITERS
        t2 = time.perf_counter()
        z, y, inf = self.qp.solve(z0, y0, polish=polish, first_plain=first)
        t3 = time.perf_counter()
        self.n_solves += 1
        solved = inf.status_val == osqp.SolverStatus.OSQP_SOLVED
        # all finite: a finite sum says so in one reduction; only a non-finite one is looked into
        ok = solved and self.qp.update_ok and (math.isfinite(z.sum()) or bool(np.isfinite(z).all()))
        if ok:
            self.plan_tau = _clip(tau_nom + z[self._Uf].reshape(tau_nom.shape), self._lb, self._ub)
            self.plan_x = xbar.copy()
            self.plan_x[:, 1:] += z[self._Xf].reshape(nV, N, NX)
            self._z, self._y = z, y
        else:  # fall back to the shifted previous plan (already clipped)
            self.n_fallback += 1
            self.plan_tau, self.plan_x = tau_shift, xbar
            self._z = self._y = None
        self.t_solve = t
        fallback = None if ok else "qp_" + (KKT_FAILED if not self.qp.update_ok else "non_finite" if solved
                                            else str(inf.status)).replace(" ", "_")
        kkt_ok = self.qp.update_ok
        return fallback, {"status": inf.status if kkt_ok else KKT_FAILED, "iters": self.qp.last_iters,
                          "qp_solver": self.qp_solver,
                          "t_osqp_ms": 1e3 * self.qp.last_time, "polished": self.qp.last_polished,
                          "osqp_stage": self.qp.last_stage,
                          "t_osqp_update_ms": 1e3 * inf.update_time,
                          "t_linearise_ms": 1e3 * (t1 - t0), "t_update_ms": 1e3 * (t2 - t1),
                          "t_solve_ms": 1e3 * (t3 - t2), "osqp_statuses": dict(self.qp.statuses)}

    def _vectors(self, t, m, xbar, tau_nom):
        """``q, l, u`` of the QP and the obstacle normals for the nominal trajectory: the cost and
        box rows in one compiled pass (:func:`reachmpc.lqmpc.assembly.qp_vectors`, issue 10), the
        obstacle rows of the obstacles in view as in :meth:`_vectors_numpy`."""
        nz = self.nz
        q, l, u = np.empty(nz), np.empty(nz), np.empty(nz)
        qp_vectors(xbar, tau_nom, self.xref, self.tref, self._dref, self._inc, m, *self._qv_args, q, l, u)
        if not self.nO:  # no obstacle rows: no normals (an empty array, read only)
            return q, l, u, self._no_normals
        nrm = np.zeros((self.nV, self.N, self.nO, 2))
        if any(ob is not None for ob in self.obstacles):
            self._obstacle_rows(m, xbar, l, nrm)
        return q, l, u, nrm

    def _obstacle_rows(self, m, xbar, l, nrm):
        """The lower bounds ``l`` of the obstacle rows and their normals ``nrm`` for the obstacles
        in view (blocks and steps at once; each block's passing side, :meth:`_passing_sides`)."""
        N, nV = self.N, self.nV
        xr = self.xref[m + 1 : m + N + 1].transpose(1, 0, 2)
        xb = xbar[:, 1:]
        nus = starboard_normal(xr[..., 2]).reshape(nV * N, 2)
        pts = xb[..., :2].reshape(nV * N, 2)
        nu0 = starboard_normal(self.xref[m, :, 2])  # (nV, 2)
        for o, ob in enumerate(self.obstacles):  # obstacles (at most the mission's few)
            if ob is None:
                continue
            sigma = self._passing_sides(o, ob, xbar[:, 0, :2], nu0)
            n_k, b_k = ob.halfplanes(pts, nus, np.repeat(sigma, N)[:, None])
            nrm[:, :, o] = n_k.reshape(nV, N, 2)
            l[self.So[:, :, o].ravel()] = b_k - np.einsum("ij,ij->i", n_k, pts)

    def _vectors_numpy(self, t, m, xbar, tau_nom):
        """:meth:`_vectors` in vectorised NumPy (the code before the compiled pass; the reference
        the tests compare it with)."""
        N, nV, sc = self.N, self.nV, self.sc
        Q, R, L = np.asarray(sc.cost.Q), np.asarray(sc.cost.R), self.L
        xr = self.xref[m + 1 : m + N + 1].transpose(1, 0, 2)  # (nV, N, 6) at k = 1..N
        tr = self.tref[m : m + N].transpose(1, 0, 2)  # (nV, N, 2) at k = 0..N-1
        xb = xbar[:, 1:]
        q = np.zeros(self.nz)
        e = xb[..., :3] - xr[..., :3]
        e[..., 2] = wrap_angle(e[..., 2])
        q[self.X[:, :, :3]] = 2 * Q * e
        q[self.U] = 2 * R * (tau_nom - tr)
        if self.edges:  # sum over edges (a, b) of +-2 L (D(y_a - y_b) - d_ab) on a's and b's x, y
            f = np.einsum("be,bkd->ekd", self._inc, xb[..., :2]) - self._dref[:, m + 1 : m + N + 1]
            q[self.X[:, :, :2]] += np.einsum("be,ekd->bkd", self._inc, 2 * L * f)
        l, u = np.zeros(self.nz), np.zeros(self.nz)  # dynamics rows: equality 0
        l[self.U], u[self.U] = self._lb - tau_nom, self._ub - tau_nom
        l[self.Sb], u[self.Sb] = self.xb_lb - xb[..., 3:], self.xb_ub - xb[..., 3:]
        nrm = np.zeros((nV, N, self.nO, 2))
        l[self.So], u[self.So] = -np.inf, np.inf
        live = [(o, ob) for o, ob in enumerate(self.obstacles) if ob is not None]
        if live:
            nus = starboard_normal(xr[..., 2]).reshape(nV * N, 2)
            pts = xb[..., :2].reshape(nV * N, 2)
            nu0 = starboard_normal(self.xref[m, :, 2])  # (nV, 2)
            for o, ob in live:  # obstacles (at most the mission's few), blocks and steps at once
                sigma = self._passing_sides(o, ob, xbar[:, 0, :2], nu0)
                n_k, b_k = ob.halfplanes(pts, nus, np.repeat(sigma, N)[:, None])
                nrm[:, :, o] = n_k.reshape(nV, N, 2)
                l[self.So[:, :, o].ravel()] = b_k - np.einsum("ij,ij->i", n_k, pts)
        return q, l, u, nrm

    def _passing_sides(self, o, ob, pos, nu):
        """Side (+1 / -1, one per block) on which each vehicle passes obstacle ``o``: its side at
        first sight (starboard on a tie, as COLREG rule 14), flipped only once it is clearly
        beyond the other side. ``pos`` (nV, 2) nominal start positions, ``nu`` (nV, 2) starboard
        normals of the reference."""
        cross = np.einsum("bi,bi->b", pos - ob.centroid, nu)
        side = self._sides[:, o]
        new = side == 0
        side[new] = np.where(cross[new] < -self.SIDE_TIE, -1, 1)
        hw = np.max(np.abs((ob.vertices - ob.centroid) @ nu.T), axis=0)  # half width per block
        flip = ~new & (side * cross < -hw)
        side[flip] = -side[flip]
        return side

    # ---------------------------------------------------------------------------------------
    # Lower layer
    # ---------------------------------------------------------------------------------------

    def inner(self, t, state, tau):
        """Fast loop (:class:`reachmpc.control.lowlevel.PlanTracker`): ``tau_plan + K e``, clipped."""
        return self.tracker.command(t, state)

    def plan_tracker(self):
        """:meth:`Controller.plan_tracker`: ``self.tracker`` while :meth:`inner` is this class's own."""
        ok = type(self).inner is LQMPC.inner and self.tracker.enabled and self._safe_hold is None
        return self.tracker if ok else None

    # ---------------------------------------------------------------------------------------
    # Introspection (tests)
    # ---------------------------------------------------------------------------------------

    def _sparse_only(self, what):
        if self.qp_solver != "osqp":
            raise ValueError(f"{what}: the sparse QP is OSQP's (solver='osqp'); this vehicle's QP is solved by "
                             "DAQP (solver='daqp' or 'auto' on a small QP): see LQMPC.qp.condensed()")

    def qp_dual(self):
        """OSQP's dual solution ``y`` of the last QP (rows of :meth:`qp_data`'s ``A``; ``y > 0``
        at an active upper bound, ``y < 0`` at an active lower bound)."""
        self._sparse_only("qp_dual")
        return self.qp._y.copy()

    def qp_data(self):
        """The last QP ``min 0.5 z'Pz + q'z, l <= Az <= u`` (dense arrays, P symmetric) and
        OSQP's solution ``z``. Index arrays ``X, U, Sb, So`` locate the variables in ``z``."""
        self._sparse_only("qp_data")
        return self.qp.data()
