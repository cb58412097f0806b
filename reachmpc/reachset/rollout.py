"""A rollout of the reach-set step over its own reach sets (docs/design.md 10.23).

The one step (2.7) reads the cost-to-go from the value table; where that read is flat across
candidates whose closed loops differ (the initial transient of the Table 2.1 cells, 10.12), a
rollout asks the closed loop instead (Bertsekas' policy improvement): for each of ``M``
candidates (the step's own choice and the next by cost (2.7) spread over the actuator box,
:meth:`Rollout.candidates`), the vehicle's local formation (itself and its neighbours)
is flown ``H`` periods on the stored reach sets under the reach-set step itself (the *base
policy*, run by shadow controllers with the same tables), the stage costs of (2.3) are summed at
the sampling instants, the last state's best cost (2.7) is added as its value, and the candidate
with the least total is applied. With an exact model the rollout's closed loop is never worse than
the base policy's; here the model is the reach sets' (the same one the step uses).

It is a fixed look-ahead, not an iterative optimiser: ``M (n H + n + 1)`` shadow steps for a local
formation of ``n`` vehicles, run only while a member is more than ``beyond`` metres off its slot.
The neighbours flown are those the vehicle has data of (their messages, predicted to ``t``); one
without data (no communication, or none yet) is held at its slot, as the step itself assumes;
while a neighbour's data is stale (older than ``2 T``) the rollout does not run.
Python-level (the shadows are :class:`reachmpc.reachset.controller.ReachSetController` objects),
so a step with the rollout takes about 50 ms for a pair at ``M = 16, H = 20`` on the 2-core dev
box (48.5 ms p99 in the full benchmark, 82-89 ms in a slower spell of the box; docs/design.md
10.24): inside the 0.5 s period, far above the one step's 0.1 ms. A deadline (``ReachSetController(rollout_budget=0.8)``, a
fraction of the period from the step's start) keeps such a step inside its period on a slower or
loaded computer: the candidates are flown in order, the step's own choice first, and those not
started by then are left out.

Beside the control loop (``rollout_beside``, docs/design.md 10.26): the same rollout one period
ahead, from the state the step plans to reach (:class:`RolloutJob`, :meth:`Rollout.advise`), in
the controller's own thread or, in simulated time, between steps; the next step adds the flown
candidates' corrections to its own one-step costs (:meth:`Rollout.apply`), so it keeps the one
step's time (0.11 ms median, 0.56 ms p99 on the noise-free Table 2.1 mission; jobs of 47 ms, the
2-core dev box of session 26).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np


class Rollout:
    """The rollout of one vehicle's controller ``owner`` (reset with ``setup``): shadows of itself
    and of its neighbours, the local formation's edges and the cost weights of (2.3)."""

    def __init__(self, owner, setup, candidates: int, periods: int, beyond: float, spread: float = 0.0):
        self.M, self.H, self.beyond, self.spread = int(candidates), int(periods), float(beyond), float(spread)
        self.owner, self.setup = owner, setup
        p = setup.params  # the candidates' first inputs over the actuator limits (CM's normalisation, 2.3)
        self._unit = np.ascontiguousarray(owner.table.controls[:, 0, :] / np.array([p.tau_u_max, p.tau_r_max]))
        sc = setup.scenario
        self.sc, self.T = sc, sc.mpc.T
        self.i = setup.index
        self.members = [self.i, *setup.neighbours]
        self.shadows = {j: owner.shadow(j) for j in self.members}
        grp = set(self.members)
        self.edges = [(a, b) for a, b in sc.form.edges if a in grp and b in grp]
        self._Q = tuple(float(q) for q in sc.cost.Q)
        self._R = tuple(float(r) for r in sc.cost.R)
        # an edge's weight as the owner's objective counts it (docs/design.md 10.27): 2 L with
        # "team" (at both ends, as Table 2.1's C), L with "once"
        self._L = tuple(owner.form_factor * float(w) for w in sc.form.weight)
        self.n_runs = 0
        # set while a job runs in the controller's rollout thread (RolloutJob): the shadows' Python
        # holds the GIL, so the thread hands it over after each shadow step
        self.yield_gil = False

    # -- what the rollout needs of the members -------------------------------------------------
    def neighbour_states(self, t):
        """Each neighbour's state at ``t`` and plan, from the owner's neighbour models (their
        last message, predicted to ``t``); the neighbours with no message yet are left out."""
        out = {}
        for j in self.members[1:]:
            m = self.owner.models.get(j)
            if m is None or m.stamp is None or m.stamp > t:
                continue
            out[j] = (m.predict(t), m.plan if m.plan is not None else np.zeros((1, 2)))
        return out

    def stale(self, t, nbr) -> bool:
        """Whether a neighbour's data is older than the step's grace ``2 T`` (a dropout, lost
        messages): its state at ``t`` is then an open-loop prediction, which a rollout would fly
        as if it were the neighbour (on the dropouts mission it chased such a prediction 20 s
        long, docs/design.md 10.24), so the step's own choice stands."""
        return any(self.owner.stale(j, t) for j in nbr)

    def far(self, t, state, nbr) -> bool:
        """Whether a member is more than ``beyond`` metres off its slot at ``t``."""
        xr, _ = self.sc.reference_at(t)
        pts = [(self.i, state)] + [(j, x) for j, (x, _) in nbr.items()]
        return any(math.hypot(x[0] - xr[j][0], x[1] - xr[j][1]) > self.beyond for j, x in pts)

    # -- the stage cost of (2.3) over the local formation, at one sampling instant -------------
    def stage(self, t, xs, taus) -> float:
        """``T`` times the stage cost of (2.3) at the sampling instant ``t``: every member's
        tracking (its reference state's position and heading) and effort (about its slot's
        feed-forward), and the formation term of each edge between members with the owner's
        objective's weight (``2 L`` with ``formation_cost="team"``: counted both ways, as the metrics
        count it; docs/design.md 10.27) (the desired offset ``d^ab(t)`` is the difference of the two slots'
        reference positions). A member not in ``xs`` (a neighbour the vehicle has no data of) is at
        its slot, as the step assumes it (docs/design.md 10.24): its edges weigh the flown member's
        own offset from its slot. Scalar arithmetic: it runs once per member and period of every
        rollout."""
        xr, tr = self.sc.reference_at(t)
        q0, q1, q2 = self._Q
        r0, r1 = self._R
        c = 0.0
        for j, x in xs.items():
            r, u, f = xr[j], taus[j], tr[j]
            ex, ey = float(r[0] - x[0]), float(r[1] - x[1])
            ep = (float(r[2] - x[2]) + math.pi) % (2.0 * math.pi) - math.pi
            du, dr = float(u[0] - f[0]), float(u[1] - f[1])
            c += q0 * ex * ex + q1 * ey * ey + q2 * ep * ep + r0 * du * du + r1 * dr * dr
        l0, l1 = self._L
        for a, b in self.edges:
            if a in xs and b in xs:
                fx = float((xs[a][0] - xs[b][0]) - (xr[a][0] - xr[b][0]))
                fy = float((xs[a][1] - xs[b][1]) - (xr[a][1] - xr[b][1]))
            elif a in xs or b in xs:  # the other at its slot: (x_a - r_b) - (r_a - r_b) = x_a - r_a
                m = a if a in xs else b
                fx, fy = float(xs[m][0] - xr[m][0]), float(xs[m][1] - xr[m][1])
            else:
                continue
            c += l0 * fx * fx + l1 * fy * fy
        return self.T * c

    # -- the shadows -----------------------------------------------------------------------------
    def _shadow(self, j, t, xs, plans):
        """Member ``j``'s shadow steps at ``t`` from ``xs[j]``, told the other members' states and
        plans as messages stamped ``t``: its decision and plan."""
        s = self.shadows[j]
        d = s.step_told(t, xs[j], {a: (xs[a], plans[a]) for a in xs})
        return d, s.plan.copy()

    def cost(self, t, state, nbr, plan_k, end_k) -> float:
        """The rollout's cost of the owner's candidate with plan ``plan_k`` and endpoint ``end_k``."""
        i, T = self.i, self.T
        xs_t = {i: state, **{j: x for j, (x, _) in nbr.items()}}
        plans_t = {i: plan_k, **{j: p for j, (_, p) in nbr.items()}}
        xs, plans, taus = {i: end_k}, {i: plan_k}, {i: plan_k[0]}
        for j in nbr:  # the neighbours' own steps at t, told the candidate
            d, p = self._shadow(j, t, xs_t, plans_t)
            xs[j], plans[j], taus[j] = d.planned_state.copy(), p, d.tau
        total = self.stage(t, xs_t, taus)
        tt = t + T
        for _ in range(self.H):
            new, newp, taus = {}, {}, {}
            for j in xs:
                d, p = self._shadow(j, tt, xs, plans)
                new[j], newp[j], taus[j] = d.planned_state.copy(), p, d.tau
                if self.yield_gil:  # in the rollout thread: a control step waiting for the GIL gets it now
                    time.sleep(0)
            total += self.stage(tt, xs, taus)
            xs, plans = new, newp
            tt += T
        d, _ = self._shadow(i, tt, xs, plans)  # the value at the end: the step's best cost there
        return total + float(d.info["predicted_cost"])

    def candidates(self, J, k0) -> list:
        """The candidates to fly: the step's own choice ``k0`` first, then greedily the next by
        the one-step cost ``J`` (finite only) whose first input lies more than ``spread`` from
        every one taken, in the actuator box normalised by its limits (``tau_u / tau_u_max,
        tau_r / tau_r_max``, Euclidean), ``M`` in all or fewer where the box runs out. In the
        transient the one-step costs are flat across neighbouring candidates (docs/design.md
        10.23), so the ``M`` of least ``J`` are ``k0``'s grid neighbours, whose closed loops hardly
        differ; spread over the box the same ``M`` fly distinct closed loops (10.24). ``spread =
        0``: the ``M`` of least ``J``."""
        finite = np.flatnonzero(np.isfinite(J))
        ranked = finite[np.argsort(J[finite], kind="stable")]
        top = [int(k0)]
        if self.spread <= 0.0:
            return top + [int(q) for q in ranked[:self.M] if q != k0][:self.M - 1]
        u, free = self._unit, np.ones(J.shape[0], dtype=bool)
        while len(top) < self.M:
            d = u - u[top[-1]]
            free &= np.hypot(d[:, 0], d[:, 1]) > self.spread
            rest = ranked[free[ranked]]
            if rest.size == 0:
                break
            top.append(int(rest[0]))
        return top

    def running(self, t, state):
        """The neighbours to fly (:meth:`neighbour_states`) if the rollout runs at ``t`` from
        ``state`` (a member more than ``beyond`` off its slot, no stale data), else None; those
        without data stay at their slots (:meth:`stage`)."""
        nbr = self.neighbour_states(t)
        return nbr if self.far(t, state, nbr) and not self.stale(t, nbr) else None

    def choose(self, t, state, J, world, k0, deadline=math.inf, nbr=None) -> tuple[int, dict]:
        """The candidate to apply: ``k0`` (the step's own choice) unless the rollout runs and finds
        a cheaper closed loop among ``k0`` and the others :meth:`candidates` takes by the one-step
        cost ``J`` (endpoints ``world``); and the step's info about it. With ``M = 1`` the step
        itself.
        Candidates not started by ``deadline`` (a ``time.perf_counter()`` value) are left out
        (``truncated`` in the info); the step's own choice is always flown. ``nbr``: what
        :meth:`running` returned at this ``t`` and ``state`` (None: asked here)."""
        if nbr is None:
            nbr = self.running(t, state)
            if nbr is None:
                return k0, {}
        try:
            top, costs, truncated = self.fly(t, state, J, world, k0, deadline, nbr)
        except (ValueError, FloatingPointError, ArithmeticError) as exc:  # a look-ahead, never the step's failure
            return k0, {"rollout": {"error": f"{type(exc).__name__}: {exc}"}}
        k = int(top[int(np.argmin(costs))]) if costs.min() < math.inf else k0
        return k, {"rollout": {"candidates": int(len(costs)), "chosen": k, "changed": k != k0,
                               "cost": float(costs.min()), "truncated": truncated}}

    def fly(self, t, state, J, world, k0, deadline, nbr) -> tuple:
        """Fly :meth:`candidates` (``k0`` first) in order until ``deadline`` (the first always):
        ``(top, costs, truncated)``, the flown candidates, their rollout costs (``inf`` where a
        rollout diverged: it never wins) and whether the deadline left some out."""
        controls = self.owner.table.controls
        top = self.candidates(J, k0)
        costs, truncated = [], False
        for k in top:
            if costs and time.perf_counter() >= deadline:
                truncated = True
                break
            costs.append(self.cost(t, state, nbr, controls[k], world[k].copy()))
        self.n_runs += 1
        costs = np.array([c if math.isfinite(c) else math.inf for c in costs])
        return np.array(top[:len(costs)], np.int64), costs, truncated

    # -- the rollout beside the control loop (docs/design.md 10.26) -------------------------------
    def advise(self, t1, x1, nbr, budget_s) -> dict | None:
        """The rollout for the step at ``t1``, run one period ahead (beside the control loop,
        :class:`RolloutJob`): from ``x1``, the owner's planned state at ``t1`` (its chosen
        candidate's endpoint), and ``nbr``, the neighbours predicted to ``t1`` from the data the
        owner had at its step, the owner's shadow makes the step at ``t1`` (its one-step costs
        ``J_p`` and its choice), and :meth:`fly` flies the candidates within ``budget_s``
        seconds. Returns the advice the step at ``t1`` applies: the flown candidates ``top`` and
        each one's correction ``corr = rollout cost - J_p``, the closed loop's cost-to-go beyond
        the table's one-step estimate at the planned state, which the step adds to its own
        one-step costs at the state it then has (:meth:`apply`). Raises what the flight raises
        (the job keeps it for the step to report)."""
        t0 = time.perf_counter()
        S = self.shadows[self.i]
        d0 = S.step_told(t1, x1, {j: (x, p) for j, (x, p) in nbr.items()})
        J, _, world, _, _ = S.fused_costs(t1, x1, ())  # the same pass (S keeps the messages just told)
        J, world = J.copy(), world.copy()
        top, costs, truncated = self.fly(t1, x1, J, world, int(d0.info["vertex"]), t0 + budget_s, nbr)
        return {"top": top, "corr": costs - J[top], "candidates": int(len(top)), "truncated": truncated,
                "wall_ms": 1e3 * (time.perf_counter() - t0)}

    @staticmethod
    def apply(advice, J, k) -> int:
        """The candidate the step applies with ``advice`` (:meth:`advise`), given its own one-step
        costs ``J`` and choice ``k``: the least ``J[top] + corr`` over the flown candidates with a
        finite total, ``k`` where none is finite."""
        top = advice["top"]
        if len(top) < 2:  # nothing compared (a deadline left the job's own choice alone)
            return int(k)
        total = J[top] + advice["corr"]
        ok = np.isfinite(total)
        if not ok.any():
            return int(k)
        return int(top[ok][np.argmin(total[ok])])


@dataclass(eq=False)
class RolloutJob:
    """One rollout run beside the control loop (docs/design.md 10.26): made at the step at ``t``
    for the step at ``t_for = t + T`` from the planned state ``x`` and the neighbours ``nbr``
    (:meth:`Rollout.running`); run in the controller's rollout thread (``future``), or, in
    simulated time, by :meth:`reachmpc.reachset.controller.ReachSetController.wait_background`
    before the step at ``t_for``. ``advice``: :meth:`Rollout.advise`'s (its ``wall_ms`` the
    flight's wall time), or None with ``error`` where the flight raised."""

    t_for: float
    x: np.ndarray
    nbr: dict
    future: object = None
    started: bool = False
    advice: dict | None = None
    error: BaseException | None = None

    def run(self, rollout, budget_s, in_thread=False):
        self.started = True
        rollout.yield_gil = in_thread
        try:
            self.advice = rollout.advise(self.t_for, self.x, self.nbr, budget_s)
        except Exception as exc:  # a look-ahead, never the step's failure: reported at the step
            self.error = exc
        finally:
            rollout.yield_gil = False
        return self.advice
