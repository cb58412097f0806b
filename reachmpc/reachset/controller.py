"""The reach-set MPC of the seed's section 2.4, online half: one step of (2.7), no iteration.

At ``t = kT`` vehicle ``i``

1. looks up the one-step reach set for its current body velocities ``(u, v, r)`` (multilinear
   blend of the precomputed cells: endpoints of the *full* model (2.1) over ``Delta = T`` from
   the body-frame origin, one per candidate control sequence, with their effort cost);
2. rotates and translates the endpoints by its pose (section 2.4, "rotations and translations of
   the Reach set to take into account the pose of the vehicle");
3. expresses each endpoint in the frame of its formation slot at ``t + Delta`` (docs/design.md,
   section 7) and evaluates the cost of (2.7): stage cost over the step (trapezoid of the tracking
   term, the stored effort, the formation term with its neighbours' predicted positions) plus the
   value function ``V`` at the endpoint; where the vehicle is more than ``second_step_beyond``
   (1 m) off its slot, the ``second_step`` (4) best candidates are instead costed by their stage
   plus the best cost of the same step taken again from their endpoints (a fixed look-ahead over
   the stored reach sets, docs/design.md 10.13);
4. applies the control sequence of the argmin (``inner`` switches segments at the simulation rate)
   and broadcasts its state and chosen sequence to its neighbours (32 + 4 S bytes).

Candidates whose path ends or passes inside an obstacle grown by its safety radius are rejected;
with the formation in the value, a vehicle that has slowed below ``stall_guard`` (half) its slot's
speed while a local obstacle value is active takes the plain read's step until it is back at its
slot's speed or that value ends (docs/design.md 10.14, 10.28). If the current error lies outside the value table, ``V`` is continued beyond the box by its
boundary value plus a quadratic penalty on the distance to the box (so the step still steers
back and still rejects obstacle-crossing candidates); the diagnostics say so.
"""

from __future__ import annotations

import concurrent.futures
import math
import threading
import time
from dataclasses import replace

import numpy as np
import shapely

from reachmpc.control.neighbours import NeighbourModel
from reachmpc.control.messages import Message, encode_state
from reachmpc.control.interface import Controller, Decision
from reachmpc.control.objective import formation_factor
from reachmpc.control.lowlevel import PlanTracker
from reachmpc.reachset.background import UPDATE_NICE, BackgroundUpdate
from reachmpc.reachset.kernels import (blend_cells, cell_weights, fused_costs, fused_step, interp_table,
                                       local_increment, neighbour_data, workspace, workspace_buffers, workspace_views)
from reachmpc.reachset.step_kernels import (flow_steps, nearest_control, neg_polygon_distance, no_obstacles,
                                            pack_obstacles)
from reachmpc.reachset.online_table import OnlineTable
from reachmpc.reachset.refine import grid_vertex, input_grid_neighbours
from reachmpc.mission.paths import as_state, sample_index
from reachmpc.vehicle.frames import body_to_world, to_slot


_SCRATCH = threading.local()


def _scratch(K: int, d: int) -> tuple:
    """``(workspace, J, excess, world, (F, I))`` of the compiled step for ``K`` candidates on a
    ``d``-axis table, one set per thread, shared by every controller that steps in it (issue 10:
    the step's scratch is about 0.2 MB, so 50 vehicles with their own would not stay in the core's
    1 MB L2 between steps; steps in one thread never overlap); ``workspace`` is the tuple of views
    of the two buffers ``(F, I)`` (:func:`reachmpc.reachset.kernels.workspace_buffers`). The arrays
    are valid until the next step in the thread."""
    bufs = getattr(_SCRATCH, "bufs", None)
    if bufs is None:
        bufs = _SCRATCH.bufs = {}
    got = bufs.get((K, d))
    if got is None:
        F, I = workspace_buffers(K, d)
        got = bufs[(K, d)] = (workspace_views(F, I, K, d), np.empty(K), np.empty(K), np.empty((K, 6)), (F, I))
    return got


_BOXED_IN_WARM = set()


def _warm_boxed_in(K: int) -> None:
    """Load the boxed-in rule's compiled distance (:func:`reachmpc.reachset.kernels.neg_polygon_distance`)
    once per process before a mission with obstacles: its first use, at the first step with every
    candidate rejected, otherwise loads it from numba's cache inside that step (measured: 347 ms on
    the 2-core dev box of session 7, a 521 ms step in the speed section's n = 2 obstacle mission)."""
    if K in _BOXED_IN_WARM:
        return
    import shapely

    neg_polygon_distance(pack_obstacles([shapely.box(0.0, 0.0, 1.0, 1.0)]), np.zeros((K, 6)), np.zeros(K))
    _BOXED_IN_WARM.add(K)


def _velocity_weights(p, R, U_s):
    """``P_u, P_r``: cost-to-go of a surge / yaw-rate error in the velocity loop (scalar LQR).

    The kinematic table assumes the commanded ``(u, r)`` is held; an endpoint whose velocity differs
    from the table's optimal command costs about ``P (nu - nu*)^2`` more, with ``P`` the Riccati
    solution of ``d(dnu)/dt = -a dnu + tau / m`` (``a`` the damping slope about cruise), state weight
    the kinematic control weight ``R_kin`` and input weight the scenario's ``R`` (docs/design.md 7).
    """
    from reachmpc.reachset.problems import kinematic_weights

    Rk = kinematic_weights(p, R, U_s)
    out = []
    for a, m, q, r in (
        (-(p.X_u + 2 * p.X_uu * U_s) / p.m11, p.m11, Rk[0], R[0]),
        (-p.N_r / p.m33, p.m33, Rk[1], R[1]),
    ):
        b = 1.0 / m
        out.append(r * (-a + math.sqrt(a * a + b * b * q / r)) / (b * b))
    return tuple(out)


def _slot_errors(x, slot, f, err):
    """``err`` (4,) = ``f`` times state ``x``'s heading (wrapped) and velocity errors about ``slot``
    (the neighbour errors of the formation modes, :meth:`ReachSetController._neighbour_data`)."""
    err[0] = f * (((x[2] - slot[2]) + math.pi) % (2.0 * math.pi) - math.pi)
    err[1] = f * (x[3] - slot[3])
    err[2] = f * (x[4] - slot[4])
    err[3] = f * (x[5] - slot[5])


class ReachSetController(Controller):
    """Reach-set MPC (2.7) for one vehicle; build it with :meth:`from_tables`."""

    name = "reachset"

    def __init__(self, table: OnlineTable, predict_neighbours: bool | None = None, local_updates: bool = True,
                 velocity_weight_scale: float = 10.0, inner_loop: bool = True, value_tables: tuple = (),
                 relax_stale: bool = True, background_updates: bool = True, update_latency=10.0,
                 refine_iters: int = 0, obstacle_lookahead: bool = True, lqr_core: bool = True,
                 speed_tables: tuple = (), table_dtype: str = "float32", formation_obstacles: bool = False,
                 image_weight: float = 1.0, image_margin: float = 0.0, mode_shift: str = "state",
                 update_nice: int = UPDATE_NICE, preview: bool = True, turn_sway: bool = True,
                 interpolate: bool = False, residual: str = "vehicle", second_step: int = 4,
                 second_step_beyond: float = 1.0, stall_guard: float = 0.5, rollout: int = 0,
                 rollout_periods: int = 20, rollout_beyond: float = 1.0, rollout_budget: float | None = 0.8,
                 rollout_spread: float = 0.1, stale_policy: bool = True,
                 body_core_within: float = 1.0, rollout_beside: bool = False, rollout_guard: float = 0.5,
                 formation_cost: str = "team"):
        self._init_options = {k: v for k, v in locals().items() if k not in ("self", "table", "__class__")}
        # docs/design.md 10.27: an edge between planned vehicles weighs 2 L ("team", as Table 2.1's
        # C counts it) or L ("once"): the one-step term, the value tables' modes, the rollout
        self.formation_cost = formation_cost
        self.form_factor = formation_factor(formation_cost)
        if not (math.isfinite(velocity_weight_scale) and velocity_weight_scale >= 0):
            raise ValueError("velocity_weight_scale: must be a finite number >= 0")
        if not (update_latency == "measured" or (isinstance(update_latency, (int, float))
                                                 and not isinstance(update_latency, bool)
                                                 and math.isfinite(update_latency) and update_latency >= 0)):
            raise ValueError(f"update_latency: 'measured' or a number of seconds >= 0, got {update_latency!r}")
        # issue 10 item 3: the local value update runs beside the control loop (a worker thread;
        # JAX releases the GIL) and is swapped in at a step boundary once usable
        if not (isinstance(refine_iters, int) and not isinstance(refine_iters, bool) and 0 <= refine_iters <= 20):
            raise ValueError(f"refine_iters: an integer in 0..20, got {refine_iters!r}")
        self.refine_iters = refine_iters  # issue 9 item 3: continuous refinement of the argmin
        # issue 10: the step's table reads (reach endpoints, value and optimal command) stored in
        # float32, half the memory traffic (V is float32 on disk already); "float64": the reference
        if table_dtype not in ("float32", "float64"):
            raise ValueError(f"table_dtype: 'float32' or 'float64', got {table_dtype!r}")
        self.table_dtype = table_dtype
        self.obstacle_lookahead = bool(obstacle_lookahead)
        self.lqr_core = bool(lqr_core)
        # docs/design.md 7.4: the reference's motion over the rest of the horizon in the core's
        # linear term (the LQ tracking problem's preview); finite-horizon tables with the core only
        self.preview = bool(preview)
        # docs/design.md 10.9: the slots' reference about the sway a turn holds (VehicleParams.steady_sway)
        self.turn_sway = bool(turn_sway)
        # docs/design.md 10.9: the argmin moved to the vertex of the parabolas through its grid
        # neighbours' costs (constant candidates only; no extra evaluation)
        self.interpolate = bool(interpolate)
        # docs/design.md 10.14, 10.28: with the formation in the value, while a local obstacle value
        # is active and the vehicle's surge speed has fallen below stall_guard x its slot's speed,
        # the step is the plain read's (own table, the formation over the one step) until the
        # vehicle is back at its slot's speed or the local value ends; 0: never
        if not (isinstance(stall_guard, (int, float)) and not isinstance(stall_guard, bool)
                and 0.0 <= stall_guard < 1.0):
            raise ValueError(f"stall_guard: a fraction of the slot speed in [0, 1), got {stall_guard!r}")
        self.stall_guard = float(stall_guard)
        # docs/design.md 7.1: the formation modes' centres c_mu from the neighbours' predicted
        # slot-frame errors: "state" (position, heading and velocities: the derivation's full
        # error), "position" (positions only, neighbours at their slots' heading and speed: before)
        if mode_shift not in ("state", "position"):
            raise ValueError(f"mode_shift: 'state' or 'position', got {mode_shift!r}")
        self.mode_shift = mode_shift
        # docs/design.md 7.2, session 11: with the formation in the value, the table's nonlinear
        # residual read once at the vehicle's own error from the table of its own weight Q + deg L
        # ("vehicle"), the modes carrying their linear cores; "mode": a residual per mode (before)
        if residual not in ("vehicle", "mode"):
            raise ValueError(f"residual: 'vehicle' or 'mode', got {residual!r}")
        self.residual = residual
        # docs/design.md 10.13: where the vehicle is far from its slot (its tracking cost e'Qe above
        # that of a `second_step_beyond` metre offset; 0: at every step), the best `second_step`
        # candidates of the one-step cost (2.7) are expanded by a second reach step from their
        # endpoints, and the choice is the least stage + second step + value at t + 2 Delta (a
        # fixed look-ahead over the stored reach sets: second_step + 1 passes of the compiled
        # step, no iteration); second_step = 0: the one step everywhere
        if not (isinstance(second_step, int) and not isinstance(second_step, bool) and second_step >= 0):
            raise ValueError(f"second_step: an integer >= 0 (0: off), got {second_step!r}")
        if not (isinstance(second_step_beyond, (int, float)) and not isinstance(second_step_beyond, bool)
                and math.isfinite(second_step_beyond) and second_step_beyond >= 0):
            raise ValueError(f"second_step_beyond: metres >= 0 (0: the second step at every step), "
                             f"got {second_step_beyond!r}")
        if refine_iters or interpolate:  # each replaces the one-step argmin
            second_step = 0
        # docs/design.md 10.23-10.24 (reachset/rollout.py): while a member of the local formation
        # is more than rollout_beyond metres off its slot, `rollout` candidates (the step's choice
        # and the next by cost, rollout_spread apart) are flown rollout_periods periods under the
        # step itself and the cheapest closed loop is applied; 0: off
        for name, v in (("rollout", rollout), ("rollout_periods", rollout_periods)):
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 0):
                raise ValueError(f"{name}: an integer >= 0, got {v!r}")
        if rollout and not rollout_periods:
            raise ValueError("rollout_periods: at least 1 period with a rollout")
        if not (isinstance(rollout_beyond, (int, float)) and not isinstance(rollout_beyond, bool)
                and math.isfinite(rollout_beyond) and rollout_beyond >= 0):
            raise ValueError(f"rollout_beyond: metres >= 0 (0: the rollout at every step), got {rollout_beyond!r}")
        # the rollout's deadline: the candidates are flown in order (the step's own choice first)
        # and those not started within rollout_budget x T of the step's start are left out, so a
        # step with a rollout ends inside its period on a slow or loaded computer; None: no
        # deadline (every candidate flown whatever it takes: reproducible on any machine); inf the
        # same (the command line's `--option rollout_budget=inf`: TOML has no null)
        if isinstance(rollout_budget, float) and rollout_budget == math.inf:
            rollout_budget = None
        if rollout_budget is not None and not (isinstance(rollout_budget, (int, float))
                                               and not isinstance(rollout_budget, bool)
                                               and 0.0 <= rollout_budget <= 1.0):
            raise ValueError(f"rollout_budget: a fraction of the period T in [0, 1], or None / inf (no deadline), "
                             f"got {rollout_budget!r}")
        self.rollout_budget = None if rollout_budget is None else float(rollout_budget)
        # docs/design.md 10.24: the candidates flown spread over the actuator box (Rollout.candidates)
        if not (isinstance(rollout_spread, (int, float)) and not isinstance(rollout_spread, bool)
                and 0.0 <= rollout_spread < 2.0):
            raise ValueError(f"rollout_spread: a distance in [0, 2) in the actuator box normalised by its limits "
                             f"(0: the candidates of least one-step cost), got {rollout_spread!r}")
        self.rollout_spread = float(rollout_spread)
        self.rollout, self.rollout_periods, self.rollout_beyond = rollout, rollout_periods, float(rollout_beyond)
        # docs/design.md 10.26: the rollout one period ahead, beside the control loop (its own
        # thread; in simulated time run by wait_background), the first step's inline
        if not isinstance(rollout_beside, bool):
            raise ValueError(f"rollout_beside: True or False, got {rollout_beside!r}")
        self.rollout_beside = rollout_beside
        # ... whose advice is dropped where the state the step sees differs from the planned one it
        # was flown from by more than rollout_guard velocity cells of the table on a velocity axis
        if not (isinstance(rollout_guard, (int, float)) and not isinstance(rollout_guard, bool)
                and rollout_guard > 0):
            raise ValueError(f"rollout_guard: velocity cells > 0 (inf: never dropped), got {rollout_guard!r}")
        self.rollout_guard = float(rollout_guard)
        self.second_step, self.second_step_beyond = second_step, float(second_step_beyond)
        self.background_updates = bool(background_updates)
        # issue 10 item 3: the background update's threads run at this much lower priority (nice)
        if not (isinstance(update_nice, int) and not isinstance(update_nice, bool) and 0 <= update_nice <= 19):
            raise ValueError(f"update_nice: an integer in 0..19 (0: the update at the control loop's priority), "
                             f"got {update_nice!r}")
        self.update_nice = update_nice
        self.update_latency = update_latency
        self._worker = self._ro_worker = None
        self.base_table = self.table = table
        # formation-in-value tables (docs/design.md sec. 7.1): folders or OnlineTables, one per
        # weight Q + n L needed; vehicle i picks the one for its neighbour count n_i in reset
        self.value_tables = tuple(value_tables)
        # issue 9 item 5: tables (base and formation weights) built for other slot speeds; the step
        # reads the complete set whose speed is nearest the slot's (_use_group)
        self.speed_tables = tuple(speed_tables)
        self.inner_loop = inner_loop
        self.velocity_weight_scale = float(velocity_weight_scale)
        self._predict = predict_neighbours
        self.local_updates = local_updates
        self.relax_stale = bool(relax_stale)
        # a neighbour whose data is older than 2 T flown by its own step (docs/design.md 10.25)
        self.stale_policy = bool(stale_policy)
        if not (isinstance(body_core_within, (int, float)) and not isinstance(body_core_within, bool)
                and math.isfinite(body_core_within) and body_core_within >= 0):
            raise ValueError(f"body_core_within: metres >= 0 (0: the slot-frame read everywhere), got {body_core_within!r}")
        self.body_core_within = float(body_core_within)
        self._near_slot = False
        # issue 9 item 6 (docs/design.md 7.1.1): the local value update also carries the obstacle's
        # images in the slot frames of the vehicle's local formation problem (itself and its
        # neighbours), so the members value the same rigid-body detour and pick the same side
        self.formation_obstacles = bool(formation_obstacles)
        if not (isinstance(image_weight, (int, float)) and not isinstance(image_weight, bool)
                and math.isfinite(image_weight) and 0 < image_weight <= 1):
            raise ValueError(f"image_weight: a number in (0, 1] (1: the images as hard as the own obstacle), got {image_weight!r}")
        self.image_weight = float(image_weight)
        if not (isinstance(image_margin, (int, float)) and not isinstance(image_margin, bool)
                and math.isfinite(image_margin) and image_margin >= 0):
            raise ValueError(f"image_margin: metres >= 0 (0: the whole image), got {image_margin!r}")
        self.image_margin = float(image_margin)

    @classmethod
    def from_tables(cls, path, **kw) -> "ReachSetController":
        return cls(OnlineTable.from_tables(path), **kw)

    def reset(self, setup):
        super().reset(setup)
        sc = setup.scenario
        self.params = p = sc.params
        self.T = sc.mpc.T
        self.table = tb = self._select_table(sc, setup)
        # endpoint weight of the formation term over the step: the whole step when it is the only
        # formation term (one-step), the trapezoid's half when the value carries it (sec. 7.1)
        self._form_T = 0.5 * self.T if self.formation_value else self.T
        self.Q = np.asarray(sc.cost.Q, float)
        self.L = self.form_factor * np.asarray(sc.form.weight, float)  # the objective's edge weight (10.27)
        self.beta = math.exp(-tb.discount * self.T)
        self.velocity_weights = (tuple(self.velocity_weight_scale * w for w in _velocity_weights(p, sc.cost.R, tb.U_s))
                                 if tb.u_opt is not None and not self.lqr_core else (0.0, 0.0))
        self.nbrs = setup.neighbours
        self.models = {j: NeighbourModel(p, sc.dt, self.current) for j in self.nbrs}
        self.predict = setup.predict if self._predict is None else self._predict
        self.comm = setup.communicate
        self.S = tb.controls.shape[1]
        trim = np.array([p.trim_thrust(tb.U_s), 0.0])
        self.k_trim = int(np.argmin(((tb.controls - trim) ** 2).sum((1, 2))))
        self.plan = tb.controls[self.k_trim]
        self.t_plan = 0.0
        # the message of each candidate's plan (encode_state's wire format, issue 10): the plan's
        # float16 rounding done once here, the state's float32 rounding at each step (_decision)
        K = tb.controls.shape[0]
        self._plan16 = np.ascontiguousarray(
            np.asarray(tb.controls, float).reshape(K, -1).astype(np.float16).astype(float))
        self._msg_probe = encode_state(0.0, np.zeros(6), tb.controls[0], self.T / self.S)
        self._msg_len, self._msg_size = len(self._msg_probe[0]), self._msg_probe[1]
        self._grid_nbrs = input_grid_neighbours(tb.controls) if (self.interpolate and self.S == 1) else None
        self._msg_dt = float(self._msg_probe[0][1])
        # the kernel writes the chosen candidate's message here (kernels.fused_step); empty: not at all
        self._msg_buf = np.zeros(self._msg_len if self.comm else 0)
        if self.comm:
            self._msg_buf[1] = self._msg_dt
        self._msg_t = None
        # fused_step's second-step arguments when it makes one pass (no rows), and no message
        self._no_rows, self._no_jmin, self._no_msg = np.empty(0, np.int64), np.empty(0), np.empty(0)
        self.low = PlanTracker(p, sc.dt, self.T, sc.cost.R, current=self.current, enabled=self.inner_loop)
        # the mission's reference on the sampling grid, and d^ij there (known before the mission)
        # issue 9 item 5: the water current displaces every one-step endpoint by (c - c_table) Delta
        # (exact for (2.1): the current enters only the kinematics); the table's own current is in its spec
        c_tab = np.asarray(tb.spec.current if tb.spec is not None else (0.0, 0.0), float)
        self._c_tab = c_tab
        self._drift = (np.asarray(self.current, float) - c_tab) * self.T
        self._has_drift = bool(self._drift.any())
        self._zero2 = np.zeros(2)
        # the navigation estimates the current (set_current each step): its gains computed in reset
        self._estimated_current = bool(getattr(sc.navigation, "estimate_current", False))
        self.ref_times, x_given, tau_ref = sc.sampled_reference
        # own writable copies, as _cover_reference makes them: the kernels compile per argument
        # type, and a read-only array is another type (a second 15-20 s compilation of fused_step)
        self.tau_ref = np.array(tau_ref)
        self.x_ref = self._turn_sway(x_given)
        self._preview_reset(x_given)
        self.R = np.asarray(sc.cost.R, float)
        self.d_ref = {j: sc.form.desired_offset(sc.ref, setup.index, j, self.ref_times) for j in self.nbrs}
        self._core_cache = {}
        self._core_last = (None, math.nan, math.nan, None)  # (group, speed, turn rate, cores) of the last step
        self._groups = [self._online_reads(tabs, res) for (_, tabs), res in zip(self.speed_groups, self._residual_tables)]
        self._group_speeds = np.asarray([U for U, _ in self.speed_groups], float)
        self._use_group(int(np.argmin(np.abs(self._group_speeds - float(sc.reference.speed)))))
        self._ends_flat = self._groups[0]["ends"]
        self._Pq = np.zeros((0, 6, 6))
        self._shape = np.asarray(tb.V.shape, np.int64)
        self._zcols = np.asarray(tb.state_cols, np.int64)
        # mission-constant arguments and scratch of the compiled step, bound once (issue 10 item 2)
        self._ws, self._J, self._excess, self._world, self._wsb = _scratch(tb.controls.shape[0], tb.V.ndim)
        self._Vbase = np.ascontiguousarray(tb.V.ravel())
        self._vax = tuple(np.ascontiguousarray(a, dtype=np.float64) for a in tb.vel_axes)
        self._cidx, self._cw = np.empty(8, np.int64), np.empty(8)
        # the candidates' effort about tau_ref, kept while tau_ref is unchanged (kernels.fused_costs)
        self._effort, self._eff_key = np.empty(tb.controls.shape[0]), np.zeros(3)
        self._nbr_buf = np.empty(6)
        # per-step small arrays, filled in place (issue 10: no per-step allocation in the step's Python)
        nn = len(self.nbrs)
        self._nbr_pos, self._nbr_d = np.empty((nn, 2)), np.empty((nn, 2))
        self._nbr_err = np.zeros((nn, 4))  # predicted heading and velocity errors (mode_shift)
        # the neighbours' message data for the compiled prediction (_neighbour_data), refreshed per message
        self._nb_models = [self.models[j] for j in self.nbrs]
        self._nb_int = np.zeros((3, nn), np.int64)  # kind, first candidate, vehicle id (kernels.neighbour_data)
        self._nb_int[2] = self.nbrs
        self._nb_flt = np.zeros((nn, 7))  # message state, stamp
        self._nb_seen = [-1] * nn
        lam = (tb.discount or 1.0 / (tb.spec.N_p * self.T)) if (tb.discount or tb.spec is not None) else None
        self._nb_lam = lam
        self._nb_par = np.array([0.0, self.T, 2.0 * self.T, lam or 0.0, float(self.relax_stale),
                                 float(self.mode_shift == "state" and self.formation_value), float(self.k_trim)])
        # the prediction runs inside the step's compiled call, and the formation modes' centres from
        # it there too (kernels.mode_centres; 2: with the heading and velocity columns)
        self._nb_fused = lam is not None
        self._sh_mode = (2 if self.mode_shift == "state" else 1) if (self.formation_value and nn) else 0
        self._stack_dref()
        self._zero_shifts = np.zeros((len(self.mode_tables), 6))
        self._shifts = np.zeros((len(self.mode_tables), 6))
        self._et, self._neg_coef = np.empty((nn, 2)), np.ascontiguousarray(-self.mode_coef)
        self._box = [(tb.state_cols[a], float(tb.lo[a]), float(tb.hi[a])) for a in range(tb.ndim) if not tb.periodic[a]]
        self._tau_box = (float(p.tau_lb[0]), float(p.tau_ub[0]), float(p.tau_lb[1]), float(p.tau_ub[1]))
        # obstacle rejection looks ahead by the time to turn a quarter circle at the yaw-rate limit
        self.lookahead = (0.5 * math.pi / p.r_max) if (self.obstacle_lookahead and p.r_max > 0) else 0.0
        self._nbr_k = {}  # neighbour -> candidate nearest its shared plan (matched once per message)
        self._nearest_memo = self.table.__dict__.setdefault("_nearest_memo", {})
        self._packed = (None, no_obstacles())  # (ids of the visible obstacles, their packed rings)
        self._no_obstacles = no_obstacles()
        self._packed_first = (None, None)
        if self.refine_iters:
            from reachmpc.vehicle.model import packed_params

            S = tb.controls.shape[1]
            self._prm = packed_params(p)
            self._nsub = max(1, int(round(self.T / S / sc.dt)))
            self._h = self.T / S / self._nsub
            self._ws_ref = workspace(1 + 4 * S, tb.V.ndim)
        self.n_fallback = 0
        self._stale_sh, self._stale_x, self._own_now, self._obstacles_now = {}, {}, None, ()  # _stale_model
        self._step_t = None  # the time of the step being taken (step)
        self.n_stale_model = 0
        self.local_values = []  # LocalValue of each obstacle seen so far (usable ones)
        self._seen_obstacles = set()
        self._drop_worker()
        self._pending = []  # background updates not yet swapped in (BackgroundUpdate)
        self.updates_skipped = 0  # obstacles whose swept region cannot touch this vehicle's table
        self.updates_failed = 0
        if self.local_updates and setup.max_obstacles:
            self.table.local_updater()  # compile before the mission, not at the obstacle
            self._warm_local_increment()
        if setup.max_obstacles:
            _warm_boxed_in(len(self.table.controls))
        self._warm_cores()
        self._twin, self._stalled, self.stall_steps = None, False, 0
        if self.formation_value and self.local_updates and setup.max_obstacles and self.stall_guard > 0:
            # the plain read of the stall guard: this controller without the formation tables, fed
            # the same messages; its local values are this controller's (the same update, the Q table)
            kw = dict(self._init_options, value_tables=(), local_updates=False, stall_guard=0.0, rollout=0)
            self._twin = ReachSetController(self.base_table, **kw)
            self._twin.reset(setup)
        self._rollout, self._ro_job, self._clocked, self._first_step = None, None, False, True
        # beside jobs not done by their step, raised, dropped by the guard
        self.rollout_late = self.rollout_failed = self.rollout_discarded = 0
        if self.rollout:
            from reachmpc.reachset.rollout import Rollout

            self._rollout = Rollout(self, setup, self.rollout, self.rollout_periods, self.rollout_beyond,
                                    self.rollout_spread)

    def _warm_local_increment(self):
        """Compile (or load from numba's cache) the local increment for the updater's value dtype
        now: its first use, when the first local value becomes usable mid-mission, would otherwise
        take the compilation's seconds inside a step (seen: 2.3 s at the swap of triangle_obstacle)."""
        from reachmpc.reachset.local_update import LocalValue

        up = self.table.local_updater()
        lv = LocalValue(np.array([0.0, 1.0]), np.stack([up.V_sub] * 2), up.sub_grid, up.window, up.layer)
        ws = workspace(len(self.table.controls), self.table.ndim)
        for a in ws:
            a[...] = 0  # defined points (e = 0, in the region)
        self._add_local(lv, 0.5, np.zeros(len(self.table.controls)), ws)

    def _online_reads(self, tables, residual=None):
        """What the compiled step reads for one set of mode tables (one slot speed), in
        ``table_dtype``, built once per process and shared by every controller on them (cached on
        the base table: one copy for any number of vehicles, so more vehicles do not mean more
        distinct memory to read): ``ends`` ``(cells, 6, K)``, the reach endpoints, one contiguous
        block per velocity cell, each component a contiguous row (structure of arrays: the
        candidate loop vectorises); ``V`` per mode ``(M, N)`` (``lqr_core``, docs/design.md 7.2: the
        residual ``V - q_table`` of each table on its grid,
        :func:`reachmpc.reachset.lqr_core.residual_table`; the six-state core is added exactly at
        the endpoint, :meth:`_cores`), the optimal commands ``U = (u*_u, u*_r)`` of the
        velocity-consistency term; on three-axis tables ``VU3`` ``(M, N, 3)`` interleaves the three
        (read with one set of weights), or is ``V`` alone ``(M, N, 1)`` with ``lqr_core`` (no
        velocity term there: issue 10, a third of the cache lines per read), and ``V`` / ``U`` are
        ``(M, 0)`` (unread: the kernel takes ``M`` from them); otherwise ``VU3`` is ``(0, 0, 3)``.
        ``residual`` (:meth:`_residual_source`): ``VU3`` is that table's residual alone, ``(1, N, 1)``,
        read once at the vehicle's own error (the kernel's one-residual read)."""
        tb = self.table
        dt = np.dtype(self.table_dtype)
        key = (tuple(id(t) for t in tables), self.lqr_core, dt.str, id(residual) if residual is not None else None)
        cache = self.base_table.__dict__.setdefault("_online_reads", {})
        if key not in cache:
            ends = np.ascontiguousarray(tb.endpoints.reshape((-1,) + tb.endpoints.shape[3:]).transpose(0, 2, 1),
                                        dtype=dt)
            if self.lqr_core:
                from reachmpc.reachset.lqr_core import residual_table

                V = np.stack([residual_table(t)[0].ravel() for t in tables])
            else:
                V = np.stack([t.V.ravel() for t in tables])
            U = [np.stack([(t.u_opt[c] if t.u_opt is not None else t.V).ravel() for t in tables]) for c in (0, 1)]
            if residual is not None and len(tables) > 1:  # one residual, at the vehicle's own error
                M = V.shape[0]
                VU3 = np.ascontiguousarray(residual_table(residual)[0].ravel()[None, :, None], dtype=dt)
                V, U = np.zeros((M, 0), dt), [np.zeros((M, 0), dt)] * 2
            elif tb.V.ndim == 3 and self.lqr_core:  # no velocity term (velocity_weights 0): V alone, (M, N, 1),
                VU3 = np.ascontiguousarray(V[..., None], dtype=dt)  # a third of the cache lines per read
                M = V.shape[0]
                V, U = np.zeros((M, 0), dt), [np.zeros((M, 0), dt)] * 2
            elif tb.V.ndim == 3:
                VU3 = np.ascontiguousarray(np.stack([V, U[0], U[1]], -1), dtype=dt)
                M = V.shape[0]
                V, U = np.zeros((M, 0), dt), [np.zeros((M, 0), dt)] * 2
            else:
                VU3 = np.zeros((0, 0, 3), dt)
                V, U = np.ascontiguousarray(V, dtype=dt), [np.ascontiguousarray(u, dtype=dt) for u in U]
            # the mode tables are kept alive with their arrays, so their ids stay unique in the key
            one = residual if (residual is not None and len(tables) > 1) else None
            cache[key] = (tuple(tables) + (residual,), {"tables": list(tables), "ends": ends, "V": V, "U": U, "VU3": VU3,
                                                        "residual": one})
        return cache[key][1]

    def _use_group(self, g):
        """Read the mode tables of speed group ``g`` from now on (:meth:`_select_table`)."""
        a = self._groups[g]
        self._g, self._cur_tables, self._cur_residual = g, a["tables"], a["residual"]
        self._Vstack, self._Ustack, self._VU3 = a["V"], a["U"], a["VU3"]

    def _speed_group(self, s1):
        """The speed family's set nearest the slot's speed at ``t + Delta`` (one set: nothing to do)."""
        if len(self._groups) > 1:
            g = int(np.argmin(np.abs(self._group_speeds - float(s1[3]))))
            if g != self._g:
                self._use_group(g)

    def _cores(self, s1):
        """The mode cores ``(M, 6, 6)`` linearised about the slot's motion at ``t + Delta`` (speed
        ``s1[3]``, turn rate ``s1[5]``; :func:`reachmpc.reachset.lqr_core.core_at`), cached per
        rounded motion; ``(0, 6, 6)`` without ``lqr_core``."""
        if not self.lqr_core:
            return self._Pq
        u, w = float(s1[3]), float(s1[5])
        last = self._core_last
        if last[0] == self._g and last[1] == u and last[2] == w:  # the slot's motion unchanged (a line)
            return last[3]
        from reachmpc.reachset.lqr_core import SPEED_STEP, TURN_STEP, core_at

        key = (self._g, round(u / SPEED_STEP), round(w / TURN_STEP))
        P = self._core_cache.get(key)
        if P is None:
            P = self._core_cache[key] = np.ascontiguousarray(
                np.stack([core_at(t.spec, s1[3], s1[5]) for t in self._cur_tables]))
        self._core_last = (self._g, u, w, P)
        return P

    def _coupling(self, t) -> int:
        """How the six-state core couples position and velocity errors (docs/design.md 7.2): 1,
        with the endpoint's slot-frame velocity error ``R(e_psi) (u, v) - (U, 0)`` (exact
        kinematics, so the coupling keeps its meaning tens of metres and tens of degrees from the
        slot); 0, with the body-frame velocity deviations, the core's own coordinates (its
        linearisation about the slot), while the vehicle is within ``body_core_within`` of its
        slot (:meth:`_set_near`; docs/design.md 10.25: under a crab the slot-frame read sees a
        sway error the vehicle does not have) or a local obstacle value is active (the vehicle is
        then meant to leave its slot's motion: heading across the track to go round the obstacle
        must not read as a velocity error)."""
        if self._near_slot:
            return 0
        for lv in self.local_values:
            if lv.active(t + self.T):
                return 0
        return 1

    def _cover_reference(self, k):
        """Extend ``ref_times, x_ref, tau_ref, d_ref`` past step ``k + 1`` on demand (issue 14
        item 8: the path has no fixed end; the mission's ``sampled_reference`` stays as it is)."""
        if k + 2 <= len(self.ref_times):
            return
        sc = self.setup.scenario
        self.ref_times = np.arange(max(k + 2, 2 * len(self.ref_times))) * self.T
        x_given, self.tau_ref = sc.reference_states(self.ref_times)
        self.x_ref = self._turn_sway(x_given)
        self.d_ref = {j: sc.form.desired_offset(sc.ref, self.setup.index, j, self.ref_times) for j in self.nbrs}
        self._preview_reset(x_given)
        self._stack_dref()

    def _turn_sway(self, x_ref):
        """The slots' reference states with the sway a turn holds (design sec. 10.9): the reference
        carries ``v = 0``, but a vehicle on a slot turning at ``r`` with surge ``u`` slides sideways
        at :meth:`VehicleParams.steady_sway` ``(u, r)``; the core's velocity error, the neighbours'
        predicted errors and the mode centres are taken about that motion, so the value's minimum
        is the slot itself, not a cross offset beside it (the preview's defects keep the reference
        as given, :meth:`_preview_reset`). A writable copy either way (``turn_sway=False``: the
        reference as given), so the kernels see one argument type."""
        x_ref = np.array(x_ref, dtype=float)
        if not self.turn_sway:
            return x_ref
        x_ref[..., 4] = self.params.steady_sway(x_ref[..., 3], x_ref[..., 5])
        return x_ref

    def _stack_dref(self):
        """``d_ref`` as one ``(steps, n_nbrs, 2)`` array (a step's ``nbr_d`` is a view of one row)."""
        nn = len(self.nbrs)
        self._dref = (np.ascontiguousarray(np.stack([self.d_ref[j] for j in self.nbrs], 1), dtype=float) if nn
                      else np.zeros((len(self.ref_times), 0, 2)))

    def _select_table(self, sc, setup) -> OnlineTable:
        """The value tables of this vehicle, one per cooperative mode (docs/design.md sec. 7.1), per
        slot speed served.

        Without ``value_tables`` (or without neighbours): the table of the scenario's own ``Q``, the
        formation term entering over the one step of (2.7) only. With them: for each eigenvalue
        ``mu`` of the local formation graph's Laplacian that involves this vehicle, the table of
        position weight ``Q + l mu`` (:mod:`reachmpc.reachset.formation_value`), read at
        ``P_ii (e - c_mu)`` and weighted ``1 / P_ii``. With ``speed_tables`` (issue 9 item 5) the
        same set for every slot speed ``U_s`` the tables were built for (a *speed family*): the
        scenario's ``reference.speed`` must lie within the family's speeds, and the step reads the
        set nearest the slot's current speed. Refuses (one line) when a weight has no table at a
        speed. Returns the table whose reach sets the step uses (the ``mu = 0`` one of the first
        set; the one-step reach sets do not depend on the slot speed).
        """
        from reachmpc.mission.config import ConfigError
        from reachmpc.reachset.formation_value import check_isotropic, mode_weights, modes

        n = len(setup.neighbours)
        self.formation_value = bool(self.value_tables) and n > 0
        base = self.base_table
        pool = [base]
        for t in self.value_tables + self.speed_tables:
            if not isinstance(t, OnlineTable):
                from reachmpc.control.registry import online_table

                t = online_table(t)
            pool.append(t)
        speeds = sorted({round(float(t.U_s), 6) for t in pool if t.spec is not None} | {round(float(base.U_s), 6)})
        S = float(sc.reference.speed)
        if len(speeds) == 1:
            base.check_scenario(sc)
        elif not speeds[0] - 1e-9 <= S <= speeds[-1] + 1e-9:
            raise ConfigError(f"reference.speed: the reach-set tables serve slot speeds {speeds} m/s, the scenario has "
                              f"{S:g}; precompute a table at it: reachmpc precompute default --out tables/default_u{S:g} "
                              f"--set solver.speed={S:g} (and pass it in speed_tables)")
        if self.formation_value:
            l = self.form_factor * check_isotropic(sc.form.weight)
            wanted = [(mu, Pii, c, mode_weights(sc.cost.Q, l, mu)) for mu, Pii, c in modes(sc.form, setup.index)]
        else:
            wanted = [(0.0, 1.0, np.zeros(n), list(map(float, sc.cost.Q)))]
        groups = []
        for U in speeds:
            tabs = []
            for mu, Pii, c, want in wanted:
                m = f"{self.form_factor * mu:g}"  # the table's name: Q + m L with the objective's edge weight
                rebuild = (f"reachmpc precompute formation_n{m} --out tables/formation_n{m}" if mu else
                           "reachmpc precompute default --out tables/default")
                if len(speeds) > 1:
                    rebuild += f"_u{U:g} --set solver.speed={U:g}"
                hit = [t for t in pool if t.spec is not None and np.allclose(list(t.spec.Q), want)
                       and abs(t.U_s - U) < 1e-6]
                if not hit and not mu and abs(base.U_s - U) < 1e-6:
                    hit = [base]
                if not hit:
                    what = "value_tables" if len(speeds) == 1 else f"the tables at {U:g} m/s"
                    raise ConfigError(f"cost.Q: vehicle {setup.index}'s formation mode mu = {mu:g} needs a value table with "
                                      f"Q + {m} L = {want}, none of {what} has it; {rebuild}")
                t = hit[0]
                t.check_scenario(sc, value_Q=want, what=f"Q + {m} L, formation in the value" if mu else "",
                                 rebuild=rebuild, speed=None if len(speeds) == 1 else U)
                if t.V.shape != base.V.shape or not (np.allclose(t.lo, base.lo) and np.allclose(t.dx, base.dx)):
                    raise ConfigError(f"value_tables: the table for Q + {m} L has another grid than {base.V.shape}; "
                                      f"build all formation tables on the default grid ({rebuild})")
                tabs.append(t)
            groups.append((U, tabs, self._residual_source(pool, sc, n, U, len(speeds) > 1, tabs)))
        self.speed_groups = [(U, tabs) for U, tabs, _ in groups]
        self._residual_tables = [r for _, _, r in groups]
        nominal = int(np.argmin([abs(U - S) for U, _, _ in groups]))
        self.mode_tables = groups[nominal][1]
        self.mode_scale = np.asarray([w[1] for w in wanted], float)
        self.mode_coef = np.asarray([w[2] for w in wanted], float).reshape(len(wanted), n)
        return base

    def _residual_source(self, pool, sc, n, U, family, tabs):
        """With ``residual="vehicle"`` and the formation in the value (docs/design.md 7.2, session
        11): the table whose nonlinear residual the step reads once at the vehicle's own error, the
        one of its own weight ``Q + deg L`` (``deg`` = its neighbours in its local problem, the
        diagonal of the local problem's position weight). Falls back, with a warning naming the
        table to build, to the ``mu = 0`` table (weight ``Q``). ``None``: a residual per mode
        (``residual="mode"``, no formation in the value, a table with velocity axes or without the
        core)."""
        if not (self.residual == "vehicle" and self.formation_value and self.lqr_core and self.base_table.V.ndim == 3):
            return None
        from reachmpc.reachset.formation_value import check_isotropic, mode_weights

        want = mode_weights(sc.cost.Q, self.form_factor * check_isotropic(sc.form.weight), float(n))
        hit = [t for t in pool if t.spec is not None and np.allclose(list(t.spec.Q), want) and abs(t.U_s - U) < 1e-6]
        if hit and hit[0].V.shape == self.base_table.V.shape and np.allclose(hit[0].lo, self.base_table.lo) \
                and np.allclose(hit[0].dx, self.base_table.dx):
            return hit[0]
        import warnings

        m = f"{self.form_factor * n:g}"  # Q + m L: the objective's edge weight (10.27)
        build = f"reachmpc precompute formation_n{m} --out tables/formation_n{m}" + (
            f"_u{U:g} --set solver.speed={U:g}" if family else "")
        warnings.warn(f"residual='vehicle': no value table with Q + {m} L = {want} (vehicle {self.setup.index}'s own "
                      f"weight) among value_tables; reading the residual of the Q table instead ({build})",
                      stacklevel=3)
        return tabs[0]

    def _preview_reset(self, x_given):
        """The reference's defects (:func:`reachmpc.reachset.preview.reference_defects`) of the slots
        of this vehicle's local problem (itself first, then its neighbours: O(n) per vehicle, not
        O(n^2) per formation) on the sampling grid and, per sample, whether any is nonzero within
        the horizon after it (a straight line: none, and the step is the one without preview, bit
        for bit)."""
        spec = getattr(self.base_table, "spec", None)
        self._pv_steps = 0
        self._pvq = np.zeros(8)
        self._pvq_rows = {}  # sample -> pvq of _preview_q, while it depends on the sample alone
        self._eo_G, self._eo_slots = {}, None
        if not (self.lqr_core and spec is not None and getattr(spec, "horizon", None)):
            return
        members = [self.setup.index] + list(self.nbrs)
        self._effort_offset_reset(x_given[:, members], int(round(spec.horizon / self.T)))
        if not self.preview:
            return
        from reachmpc.reachset.preview import reference_defects

        sc = self.setup.scenario
        self._pv_steps = int(round(spec.horizon / self.T))
        # of the reference as the path gives it (``x_given``, without _turn_sway's steady sway):
        # started at the steady sway, the defects would carry its jumps at every change of turn
        # rate, which a vehicle's sway follows over seconds (measured worse, design sec. 10.9)
        g = reference_defects(x_given[:, members], self.tau_ref[:, members], self.T, sc.dt, self.params)
        nz = np.concatenate([[0], np.cumsum(np.any(np.abs(g) > 1e-12, axis=(1, 2)))])
        K = len(g)
        lo = np.minimum(np.arange(K) + 1, K)
        hi = np.minimum(lo + self._pv_steps, K)
        self._pv_active = nz[hi] - nz[lo] > 0  # sample k: any defect in the periods k+1 .. k+steps
        # per mode the members' defects projected (P_ii (g_i + sum_b coef_b g_b)), and the gains
        # N per mode and rounded slot motion (preview_gains' own cache is keyed by the spec)
        steps, M = self._pv_steps, len(self.mode_tables)
        proj = np.zeros((M, K + steps, 6))
        for m in range(M):
            gm = g[:, 0].copy()
            for b in range(len(self.nbrs)):
                gm += self.mode_coef[m, b] * g[:, 1 + b]
            proj[m, :K] = self.mode_scale[m] * gm
        # row k: every mode's projected defects of the periods k .. k + steps - 1, flat (M * steps * 6)
        win = np.lib.stride_tricks.sliding_window_view(proj, steps, axis=1)  # (M, K + 1, 6, steps)
        self._pv_proj = np.ascontiguousarray(win[:, :K].transpose(1, 0, 3, 2).reshape(K, M, steps * 6))
        self._pv_N = {}

    def _effort_offset_reset(self, slots, steps):
        """Docs/design.md 7.4, "The effort offset": under a water current the thrust that holds a
        slot, ``tau_eq = trim(u_eq)`` at the crab's water speed ``u_eq = U + du_c``
        (:meth:`_current_shift`), is not the reference's feed-forward ``tau_ref``, about which every
        period's effort is weighed. The offset ``Delta = tau_eq - tau_ref`` (its current-induced part
        ``trim(U + du_c) - trim(U)``, surge only: the yaw moment that holds a crab is zero) adds the
        linear term ``G Delta`` (:func:`reachmpc.reachset.preview.effort_gains`) to the value over
        the horizon; without it the step weighs the offset over its first period only, and a
        little more thrust than the equilibrium's always looks cheaper (a single vehicle settled
        0.092 m ahead of its slot, where the LQ MPC, which weighs it over its horizon, holds the
        slot). Keeps the members' slots ``slots`` (samples, members, 6) and the horizon's periods;
        :meth:`_eo_row` projects the offsets of one sample for the current now."""
        self._eo_slots, self._eo_steps = slots, int(steps)

    def _eo_row(self, k):
        """The effort offset's projection ``(M * 2,)`` at sample ``k`` for the current now: per mode,
        the members' offsets projected as the preview's defects (``P_ii (Delta_i + sum_b coef_b
        Delta_b)``; a common current lands in the mean mode). :meth:`_preview_q` keeps it per sample
        until the current changes."""
        p, slots = self.params, self._eo_slots[k]
        d0, d1 = self._drift[0] / self.T, self._drift[1] / self.T
        du = np.empty(len(slots))
        for a, sl in enumerate(slots):
            c, s = math.cos(sl[2]), math.sin(sl[2])
            U = float(sl[3])
            u_eq = math.hypot(U - (c * d0 + s * d1), -s * d0 + c * d1)
            du[a] = p.trim_thrust(u_eq) - p.trim_thrust(U)
        M = len(self.mode_tables)
        row = np.zeros(M * 2)
        row[0::2] = self.mode_scale * (du[0] + self.mode_coef @ du[1:])
        return row

    def _eo_gains(self, U, W):
        """Every mode's effort-offset gains (:func:`reachmpc.reachset.preview.effort_gains`) at the
        slot motion ``(U, W)``, side by side ``(6, M * 2)``, cached as :meth:`_pv_gains`."""
        from reachmpc.reachset.lqr_core import SPEED_STEP, TURN_STEP

        key = (self._g, round(U / SPEED_STEP), round(W / TURN_STEP))
        G = self._eo_G.get(key)
        if G is None:
            from reachmpc.reachset.preview import effort_gains

            G = self._eo_G[key] = np.ascontiguousarray(np.concatenate(
                [effort_gains(t.spec, U, W, self.T, self._eo_steps) for t in self._cur_tables], axis=1))
        return G

    def _pv_gains(self, U, W):
        """Every mode's preview gains (:func:`reachmpc.reachset.preview.preview_gains`) at the slot
        motion ``(U, W)``, side by side ``(6, M * steps * 6)`` (one product per step), cached per
        speed group and rounded motion as the cores are (:meth:`_cores`)."""
        from reachmpc.reachset.lqr_core import SPEED_STEP, TURN_STEP

        key = (self._g, round(U / SPEED_STEP), round(W / TURN_STEP))
        N = self._pv_N.get(key)
        if N is None:
            from reachmpc.reachset.preview import preview_gains

            steps = self._pv_steps
            N = self._pv_N[key] = np.ascontiguousarray(np.concatenate(
                [preview_gains(t.spec, U, W, self.T, steps).transpose(1, 0, 2).reshape(6, -1)
                 for t in self._cur_tables], axis=1))
        return N

    def _warm_cores(self):
        """The cores (:meth:`_cores`) and preview gains (:meth:`_pv_gains`) of every rounded slot
        motion the mission's sampled reference passes through, computed in ``reset`` (a Riccati
        solution takes 16 ms and a gain set 9 ms per mode on the 2-core box: in a step they made the
        60 ms steps of the curved missions; on a line there is one)."""
        if not self.lqr_core:
            return
        from reachmpc.reachset.lqr_core import SPEED_STEP, TURN_STEP

        seen = set()
        for s1 in self.x_ref[1:, self.setup.index]:
            key = (round(float(s1[3]) / SPEED_STEP), round(float(s1[5]) / TURN_STEP))
            if key in seen:
                continue
            seen.add(key)
            self._cores(s1)
            if self._pv_steps:
                self._pv_gains(float(s1[3]), float(s1[5]))
            if self._eo_slots is not None and (self._has_drift or self._estimated_current):
                self._eo_gains(float(s1[3]), float(s1[5]))
        self._core_last = (-1, math.nan, math.nan, None)

    def _preview_q(self, k_ref):
        """Docs/design.md 7.4: the candidates' preview term ``2 beta q' (x - x_s)`` as the kernel's
        ``pvq`` (8,) (:func:`reachmpc.reachset.kernels.fused_step`): ``[active, 2 beta q, 2 beta
        q . (0, 0, 0, U, V, W)]``, ``q = sum_mu sum_j N_j g^mu_j`` with mode ``mu``'s projection
        ``g^mu = P_ii (g_i + sum_b coef_b g_b)`` of the members' defects (``x``: the core's
        slot-frame error at ``t + Delta`` and body velocities; ``x_s`` the slot's motion there).
        ``active`` 0 where no defect lies within the horizon (a straight line: the step without
        preview, bit for bit)."""
        pvq = self._pvq
        pv = bool(self._pv_steps) and k_ref + 1 < len(self._pv_active) and bool(self._pv_active[k_ref])
        eo = self._has_drift and self._eo_slots is not None and k_ref + 1 < len(self._eo_slots)
        if not (pv or eo):
            pvq[0] = 0.0
            return pvq
        # a function of the sample and the current alone: computed once per sample (issue 10),
        # until the current changes (_current_changed)
        hit = self._pvq_rows.get(k_ref)
        if hit is not None:
            return hit
        s1 = self.x_ref[k_ref + 1, self.setup.index]
        U, V, W = float(s1[3]), float(s1[4]), float(s1[5])
        q = self._pv_gains(U, W) @ self._pv_proj[k_ref + 1].reshape(-1) if pv else np.zeros(6)
        if eo:  # the current's effort offset (_effort_offset_reset, _eo_row)
            q = q + self._eo_gains(U, W) @ self._eo_row(k_ref + 1)
        q *= 2.0 * self.beta
        pvq[0] = 1.0
        pvq[1:7] = q
        pvq[7] = q[3] * U + q[4] * V + q[5] * W
        rows = self._pvq_rows
        if len(rows) > 64:  # a step reads its own sample and the next (the second step); a rollout's
            rows.clear()    # shadows read the same H + 2 samples for each of its candidates
        rows[k_ref] = pvq.copy()
        return pvq

    def _mode_shifts(self, s1, nbr_pos, nbr_d):
        """Mode centres ``c_mu = -sum_j P_ij e~_j / P_ii`` ``(M, 6)``, slot frame at ``t + Delta``:
        ``e~_j`` is neighbour ``j``'s predicted position plus ``d^ij`` in this vehicle's slot frame
        (columns 0-1) and, with ``mode_shift="state"``, its predicted heading and velocity errors
        about its own slot (columns 2-5, :meth:`_neighbour_data`; zero with ``"position"``)."""
        if not self.formation_value or len(nbr_pos) == 0:
            return self._zero_shifts
        c, s = math.cos(s1[2]), math.sin(s1[2])
        # e~_j in scalars into a buffer (the arithmetic of the array expression, without its
        # temporaries: issue 10), then the same matmul
        sx, sy = float(s1[0]), float(s1[1])
        et = self._et
        for a, ((px, py), (dx, dy)) in enumerate(zip(nbr_pos.tolist(), nbr_d.tolist())):
            qx, qy = px + dx - sx, py + dy - sy
            et[a, 0] = c * qx + s * qy
            et[a, 1] = -s * qx + c * qy
        np.matmul(self._neg_coef, et, out=self._shifts[:, :2])
        if self.mode_shift == "state":
            np.matmul(self._neg_coef, self._nbr_err, out=self._shifts[:, 2:])
        return self._shifts

    def _neighbour_data(self, k_ref, t):
        """``(nbr_pos, nbr_d)`` ``(n_nbrs, 2)``: each neighbour's predicted position at ``t + T`` and
        ``d^ij`` there (buffers bound in :meth:`reset`, valid until the next step); with
        ``mode_shift="state"`` also its predicted heading and velocity errors about its slot into
        ``_nbr_err`` ``(n_nbrs, 4)`` (relaxed like the position, :meth:`_relax`). Every neighbour in
        one compiled call (:func:`reachmpc.reachset.kernels.neighbour_data`, issue 10: the
        arithmetic of :meth:`_neighbour_data_ref`, tested equal); a neighbour's message data are
        copied into the call's arrays once per message (:meth:`_nb_refresh`)."""
        if self._nb_lam is None:
            return self._neighbour_data_ref(k_ref, t)
        self._nb_prepare(t)
        neighbour_data(self._ends_flat, *self._vax, self._nb_int, self._nb_flt, self._nb_par, self._drift,
                       self.x_ref[k_ref + 1], self._nbr_pos, self._nbr_err, self._nbr_buf)
        return self._nbr_pos, self._dref[k_ref + 1]

    def _nb_prepare(self, t):
        """The compiled prediction's inputs at step ``t``: each neighbour's data refreshed after a
        new message, a plan of another period integrated by its model, the target time."""
        kind, seen = self._nb_int[0], self._nb_seen
        t_target = t + self.T
        for a, m in enumerate(self._nb_models):
            if m.n_resets != seen[a]:
                self._nb_refresh(a, m)
            if kind[a] == 3:  # another plan period (LQ MPC): the model's own integration
                self._nb_flt[a, :6] = m.predict(t_target)
        if self.stale_policy:
            for a, x in self._stale_model(t).items():  # the state at t_target, as kind 3 (never relaxed)
                kind[a] = 3
                self._nb_flt[a, :6] = x
                self._nb_flt[a, 6] = t_target
                seen[a] = -1  # the message's own data back at the next step (_nb_refresh)
        self._nb_par[0] = t_target

    def _stale_model(self, t) -> dict:
        """The neighbours whose data is older than ``2 T`` at ``t`` (a dropout, lost messages),
        flown by their own reach-set step: ``{a: state at t + T}`` by neighbour position ``a``.

        The open-loop prediction of stale data (the last message's plan, then trim) drifts off the
        curving slot, while the neighbour steers back to it; :meth:`_relax` pulls it toward the slot
        at the value's discount rate. This is the closed-loop model instead, the reach-set
        counterpart of the LQ MPC's, whose QP carries the neighbour's planned inputs and which
        starts a neighbour without a new message at its own previous prediction (docs/lqmpc.md):
        neighbour ``j``'s state at ``t`` (the last message predicted to the first stale step, then
        this model's own last step) is stepped one period by a shadow of ``j``'s controller (this
        controller's tables and options, without local updates, second step, rollout or stall
        guard) told this vehicle's state at ``t`` and its last plan as a message; ``j``'s other
        neighbours are at their slots for it, as for a step without their data, and it sees the
        obstacles this vehicle sees, rejecting as a step whose local update is pending does. One
        shadow step (about 60 us on the 2-core dev box) per stale neighbour and period; measured
        in docs/design.md 10.25. Only the step's own time advances the model; a pass for a later
        time (the second reach step's, from ``t + T``) steps it from there without keeping it."""
        out, T = {}, self.T
        if not (self.comm and self.predict):
            return out
        keep = self._step_t is None or abs(t - self._step_t) < 1e-9
        for a, j in enumerate(self.nbrs):
            m = self.models[j]
            if not self.stale(j, t):
                if keep:
                    self._stale_x.pop(j, None)
                continue
            prev = self._stale_x.get(j)
            if prev is not None and prev[0] == m.n_resets and abs(prev[1] - t) < 1e-9:
                out[a] = prev[3]  # asked again at the same step
                continue
            if prev is not None and prev[0] == m.n_resets and abs(prev[1] + T - t) < 1e-9:
                x = prev[3]  # the model's own last step
            else:
                x = m.predict(t)  # the first stale step: the message's open-loop prediction
            sh = self._stale_sh.get(j)
            if sh is None:
                sh = self._stale_sh[j] = self.shadow(j)
            told = {} if self._own_now is None else {self.setup.index: (self._own_now, self.plan)}
            d = sh.step_told(t, np.asarray(x, float), told, self._obstacles_now)
            out[a] = d.planned_state.copy()
            if keep:
                self._stale_x[j] = (m.n_resets, t, x, out[a])
            self.n_stale_model += 1
        return out

    def shadow(self, j) -> "ReachSetController":
        """A shadow of vehicle ``j``'s controller, reset for it: this controller's tables and
        options without local updates, second step, rollout, stall guard or stale model (the
        one-step reach-set step, cheap enough to fly many periods). The rollout's members and
        :meth:`_stale_model`'s neighbours are flown by such shadows."""
        kw = dict(self._init_options, rollout=0, local_updates=False, stall_guard=0.0, second_step=0,
                  stale_policy=False)
        sh = ReachSetController(self.base_table, **kw)
        sh.reset(self.setup if j == self.setup.index else replace(self.setup, index=j))
        return sh

    def step_told(self, t, state, told, obstacles=()):
        """:meth:`step` at ``t`` from ``state``, told ``told`` ``{vehicle: (state, plan)}`` as
        messages stamped ``t`` and nothing older (a shadow's neighbour models hold only this
        instant's data); the vehicles that are not its neighbours are ignored."""
        for m in self.models.values():
            m.stamp = None
        i, dt = self.setup.index, self.T / self.S
        inbox = [Message(sender=a, receiver=i, send_time=t, payload=encode_state(t, x, plan, dt)[0],
                         size_bytes=0, arrival_time=t) for a, (x, plan) in told.items() if a != i and a in self.models]
        return self.step(t, state, inbox, obstacles)

    def stale(self, j, t) -> bool:
        """Whether neighbour ``j``'s data is older than the step's grace ``2 T`` at ``t`` (a
        dropout, lost messages; False before any message): the rule :meth:`_stale_model` and the
        rollout go by (the grace of :meth:`_relax_factor` and the compiled prediction's too)."""
        stamp = self.models[j].stamp
        return stamp is not None and t - stamp > 2.0 * self.T + 1e-9

    def _nb_refresh(self, a, m):
        """Copy neighbour ``a``'s model data (after a reset) into the arrays of :meth:`_neighbour_data`."""
        self._nb_seen[a] = m.n_resets
        kind = self._nb_int[0]
        if not (self.comm and m.stamp is not None):
            kind[a] = 0
            return
        self._nb_flt[a, :6] = m.state
        self._nb_flt[a, 6] = m.stamp
        if not self.predict:
            kind[a] = 2
        elif m.plan is not None and abs(m.plan_dt - self.T / self.S) > 1e-9:
            kind[a] = 3
        else:
            kind[a] = 1
            self._nb_int[1, a] = self._nbr_k.get(self.nbrs[a], self.k_trim)

    def _neighbour_data_ref(self, k_ref, t):
        """:meth:`_neighbour_data` neighbour by neighbour in Python (:meth:`_neighbour_position`):
        the reference the compiled call is tested against."""
        pos, dd = np.empty((len(self.nbrs), 2)), np.empty((len(self.nbrs), 2))
        full = self.mode_shift == "state" and self.formation_value
        modelled = self._stale_model(t) if self.stale_policy else {}
        for a, j in enumerate(self.nbrs):
            if a in modelled:
                pos[a] = modelled[a][:2]
                if full:
                    _slot_errors(modelled[a], self.x_ref[k_ref + 1, j], 1.0, self._nbr_err[a])
            else:
                pos[a] = self._neighbour_position(j, k_ref + 1, t + self.T, self._nbr_err[a] if full else None)
            dd[a] = self.d_ref[j][k_ref + 1]
        return pos, dd

    def _neighbour_position(self, j, k_ref, t_target, err=None):
        """Predicted position of neighbour ``j`` at ``t_target`` (seed sec. 2.3, step 3).

        With data: the neighbour's last state, run forward by its shared plan for one step and by
        trim afterwards, through the same reach-table flow map the controller uses (exact for the
        table's candidates; :func:`reachmpc.reachset.step_kernels.flow_steps`, compiled). Without
        prediction: the stale state. Without any data: its slot. ``err`` (4,), when given, receives
        the predicted heading and velocity errors about the slot ``x_ref[k_ref, j]`` (zero without
        data), relaxed like the position when stale (:meth:`_relax`).
        """
        m = self.models[j]
        if not (self.comm and m.stamp is not None):
            if err is not None:
                err[:] = 0.0
            return self.x_ref[k_ref, j, :2]
        if not self.predict:
            x, age = m.state, 0.0
        else:
            n = int(round((t_target - m.stamp) / self.T))
            if m.plan is not None and abs(m.plan_dt - self.T / self.S) > 1e-9:
                x = m.predict(t_target)  # another period (LQ MPC)
            else:
                k0 = self._nbr_k.get(j, self.k_trim)
                x = flow_steps(self._ends_flat, *self._vax, m.state, k0, self.k_trim, n, self._drift, self._nbr_buf)
            age = t_target - m.stamp
        if err is not None:
            _slot_errors(x, self.x_ref[k_ref, j], self._relax_factor(age), err)
        if not self.predict:
            return x[:2]
        return self._relax(x[:2], k_ref, j, age)  # copied into the caller's buffer

    def _relax_factor(self, age) -> float:
        """The factor :meth:`_relax` applies to a predicted error of data ``age`` seconds old."""
        grace = 2.0 * self.T
        if not self.relax_stale or age <= grace + 1e-9:
            return 1.0
        lam = self.table.discount or 1.0 / (self.table.spec.N_p * self.T)
        return math.exp(-lam * (age - grace))

    def _relax(self, pos, k_ref, j, age):
        """Stale data (older than the shared plan's step plus one period, e.g. a dropout): the
        open-loop prediction (trim from a stale state) drifts off the curving slot, while the
        neighbour itself is steering back to it under the same value function. The predicted error
        is relaxed toward the slot as ``exp(-lambda (age - 2 T))``, ``lambda`` the value's discount
        rate (its horizon ``1 / lambda = N_p T``): derived from the table, not tuned. An undiscounted
        finite-horizon table (design 7.3) uses the same ``1 / (N_p T)``."""
        f = self._relax_factor(age)
        if f == 1.0:
            return pos
        slot = self.x_ref[k_ref, j, :2]
        return slot + (pos - slot) * f

    def _read_inbox(self, inbox):
        models, S = self.models, self.S
        for msg in inbox:
            j = msg.sender
            m = models.get(j)
            if m is not None and m.reset_from_message(msg):
                plan = m.plan
                if plan is not None and len(plan) >= S:
                    self._nbr_k[j] = self._nearest(plan)
                else:
                    self._nbr_k.pop(j, None)

    def _nearest(self, plan):
        """:func:`reachmpc.reachset.step_kernels.nearest_control` of ``plan``, memoised on its first
        ``S`` entries (a neighbour on the same table sends one of its candidates: a few distinct
        plans recur; the memo is shared by the controllers on the table, bounded)."""
        key = plan[:self.S].tobytes()
        memo = self._nearest_memo
        k = memo.get(key)
        if k is None:
            if len(memo) > 4096:
                memo.clear()
            k = memo[key] = nearest_control(self.table.controls, plan)
        return k

    # ------------------------------------------------------------------ one step of (2.7)
    def step(self, t, state, inbox, obstacles=()):
        t_start = time.perf_counter()
        i, tb = self.setup.index, self.table
        if (type(state) is np.ndarray and state.dtype == np.float64 and state.shape == (6,)
                and math.isfinite(sum(state.tolist()))):  # the common case, checked without a NumPy call
            state = state.copy()
        else:
            state = as_state(state)  # issue 14 item 8: array-likes, one-line error otherwise
        # _stale_model tells a stale neighbour's shadow where this vehicle is and what it sees
        self._own_now, self._obstacles_now = state, obstacles
        k_ref = sample_index(t, self.T)  # same grid tolerance as the LQ MPC
        t = self._step_t = k_ref * self.T
        self._cover_reference(k_ref)
        if inbox:
            self._read_inbox(inbox)
            if self._twin is not None:
                self._twin._read_inbox(inbox)
        e0 = self._error0(state, self.x_ref[k_ref, i])
        info = {"outside": False}
        self._fallback, self._local_update = None, None
        if not self._inside_box(e0):
            # Outside the table: V is continued by its boundary value plus a quadratic penalty on
            # the distance to the box (OnlineTable.value), which steers back into the table while
            # obstacle rejection still applies; counted and reported.
            self.n_fallback += 1
            self._fallback = "extended_value"
            info["outside"] = True
        if self.local_updates and (obstacles or self._pending):
            self._update_for_obstacles(t, obstacles, e0, info)
        if self._twin is not None and self._stall_guard(t, state, k_ref):
            return self._twin_step(t, state, obstacles)
        # one compiled pass (same arithmetic as candidate_costs + _reject, tested against them)
        tp = time.perf_counter()
        J, excess, world, clamped, nrej = self.fused_costs(t, state, obstacles)
        info["t_pass_ms"] = 1e3 * (time.perf_counter() - tp)  # the pass with its arguments (issue 10 item 5)
        k, Jk = self._kbest, self._Jbest  # the kernel's argmin, valid while nothing below changes J
        stage = self._stage_costs(k_ref, J) if self.second_step and self._far(e0) else None
        # the rollout ranks the one-step costs, which the second step below rewrites (only its
        # rows stay finite), and its shadows step in this thread, whose scratch J / world they
        # overwrite: copies, only where it runs
        ro_on = self._rollout is not None and not obstacles and not self.local_values
        beside = ro_on and self.rollout_beside
        adv = self._take_advice(t, state, info) if beside else None
        # inline: the rollout's own mode, and the first step beside (no step before it to start one)
        ro_nbr = self._rollout.running(t, state) if ro_on and (not beside or self._first_step) else None
        self._first_step = False
        first = (J.copy(), excess.copy(), world.copy()) if (ro_nbr is not None or adv is not None) else None
        for lv in self.local_values:
            if lv.active(t + self.T):
                self._add_local(lv, t + self.T, J)
                k = -1
        if stage is not None:
            tp = time.perf_counter()
            J, excess, world = self._second_step(t, obstacles, J, excess, world, stage)
            k = -1
            info["second_step"] = True
            info["t_second_ms"] = 1e3 * (time.perf_counter() - tp)
        if obstacles:
            info["rejected"] = nrej
            if not (k >= 0 and math.isfinite(Jk)) and not np.isfinite(J).any():
                # boxed in: take the candidate that ends farthest out (compiled: the values of
                # -shapely.distance(obstacles[0].polygon, points), tested)
                J = neg_polygon_distance(self._first_polygon(obstacles), world, J)
                k = -1
        if k < 0:
            k = int(np.argmin(J))
            Jk, out_k = float(J[k]), bool(excess[k] > 0)
        else:
            out_k = self._out_best
        if ro_nbr is not None and math.isfinite(Jk):
            J1, ex1, w1 = first
            if stage is None:  # J / world are still the scratch the shadows overwrite
                J, world = J1, w1
            budget = self.rollout_budget
            k2, more = self._rollout.choose(t, state, J1, w1, k,
                                            math.inf if budget is None else t_start + budget * self.T, ro_nbr)
            info.update(more)
            if k2 != k:
                k, Jk, out_k, J, world = k2, float(J1[k2]), bool(ex1[k2] > 0), J1, w1
        if adv is not None and math.isfinite(Jk):  # the advice of the rollout run beside (10.26)
            J1, ex1, w1 = first
            k2 = self._rollout.apply(adv, J1, k)
            info["rollout"]["applied"] = k2 != k
            if k2 != k:
                k, Jk, out_k, J, world = k2, float(J1[k2]), bool(ex1[k2] > 0), J1, w1
        self.plan = tb.controls[k]
        info["vertex"], info["predicted_cost"], info["velocity_clamped"], info["endpoint_outside"] = k, Jk, clamped, out_k
        planned = world[k]
        kp = k
        if self.refine_iters and math.isfinite(Jk):
            self.plan, planned = self._refine(t, state, k, obstacles, info)
            kp = -1  # a refined plan is not a candidate's: encoded in full
        elif self._grid_nbrs is not None and math.isfinite(Jk) and not self.local_values:
            got = grid_vertex(self._grid_nbrs[k], tb.controls[:, 0], J, world, k)
            if got is not None:
                self.plan, planned = got
                kp = -1
        d = self._decision(t, state, self.plan[0], info, kp)
        d.planned_state = planned.copy()  # the chosen endpoint at t + T (planned: a workspace row)
        if beside:
            self._start_rollout(t, d.planned_state)
        return d

    # -- the rollout beside the control loop (docs/design.md 10.26) -------------------------------
    def _start_rollout(self, t, x1):
        """At the end of the step at ``t``: the rollout for the step at ``t + T`` from the planned
        state ``x1`` and the neighbours predicted to then, as a :class:`RolloutJob` (where the
        rollout runs there: a member more than ``rollout_beyond`` off its slot, no stale data). In
        the rollout thread (``background_updates``), in simulated time by :meth:`wait_background`
        (once the simulator calls it), inline otherwise."""
        from reachmpc.reachset.rollout import RolloutJob

        t1 = t + self.T
        nbr = self._rollout.running(t1, x1)
        if nbr is None:
            return
        job = self._ro_job = RolloutJob(t1, x1, nbr)
        if self._clocked:
            return  # wait_background(t1) runs it
        if self.background_updates:
            if self._ro_worker is None:
                self._ro_worker = concurrent.futures.ThreadPoolExecutor(
                    1, thread_name_prefix=f"rollout-{self.setup.index}")
            job.future = self._ro_worker.submit(job.run, self._rollout, self._rollout_budget_s(), True)
        else:
            job.run(self._rollout, self._rollout_budget_s())

    def _rollout_budget_s(self) -> float:
        return math.inf if self.rollout_budget is None else self.rollout_budget * self.T

    def _take_advice(self, t, state, info):
        """The beside rollout's advice for the step at ``t`` (None: no job for ``t``, not done by
        now (counted in ``rollout_late``; its thread finishes it and the result is dropped), failed
        (``rollout_failed``) or nothing flown); the step's ``info["rollout"]`` says which."""
        job, self._ro_job = self._ro_job, None
        if job is None or abs(job.t_for - t) > 1e-9:
            return None
        f = job.future
        if f is not None and not f.done():
            self.rollout_late += 1
            info["rollout"] = {"beside": True, "late": True}
            return None
        if job.error is not None:
            self.rollout_failed += 1
            info["rollout"] = {"beside": True, "error": f"{type(job.error).__name__}: {job.error}"}
            return None
        adv = job.advice
        dx = state - job.x
        g = self.rollout_guard
        if any(abs(dx[3 + a]) > g * (ax[1] - ax[0]) for a, ax in enumerate(self._vax) if len(ax) > 1):
            # the reach sets' one-step prediction missed by more than half the table's velocity
            # resolution (the nearest velocity cell changed; actuator saturation): the rollout
            # flew another state (docs/design.md 10.26: with 1.0 the saturation mission's C
            # rose 56 % over the one step's)
            self.rollout_discarded += 1
            info["rollout"] = {"beside": True, "discarded": True}
            return None
        info["rollout"] = {"beside": True, "candidates": adv["candidates"], "truncated": adv["truncated"],
                           "wall_ms": adv["wall_ms"], "applied": False,
                           "state_error": (math.hypot(dx[0], dx[1]), abs(math.remainder(dx[2], 2 * math.pi)),
                                           math.hypot(dx[3], dx[4]), abs(dx[5]))}
        return adv

    def _stall_guard(self, t, state, k_ref) -> bool:
        """docs/design.md 10.14, 10.28: whether this step is the plain read's (``stall_guard``):
        latched once the surge speed falls below ``stall_guard`` x the slot's speed ``U`` while a
        local obstacle value is active; released once the vehicle is back at ``U`` (its steerage
        regained: the cooperative modes' assumption, every member free to move, holds again) or no
        local value is active. Between the two speeds the latch keeps its state (hysteresis)."""
        if not any(lv.active(t + self.T) for lv in self.local_values):
            self._stalled = False
            return False
        U, u = float(self.x_ref[k_ref, self.setup.index][3]), float(state[3])
        self._stalled = u < U if self._stalled else u < self.stall_guard * U
        return self._stalled

    def _twin_step(self, t, state, obstacles):
        """The plain read's step (the twin's, with this controller's local values and current);
        its plan and message are this controller's for the period (:meth:`inner`)."""
        tw = self._twin
        tw.local_values = self.local_values
        if tw.current != self.current:
            tw.set_current(self.current)
        d = tw.step(t, state, (), obstacles)
        self.plan, self.t_plan = tw.plan, t
        self.stall_steps += 1
        d.info["stall_guard"] = True
        if self._local_update is not None:  # an update this controller started at this step
            d.local_update = self._local_update
        return d

    def _far(self, e0) -> bool:
        """Whether the step looks a second step ahead (:meth:`_second_step`): the tracking cost
        rate ``e' Q e`` of the slot-frame error ``e0`` (the cost's own weights on along, cross and
        heading error) exceeds that of a ``second_step_beyond`` metre position offset,
        ``min(Q_along, Q_cross) b^2``; always with ``b = 0``."""
        b = self.second_step_beyond
        if b == 0.0:
            return True
        Q = self.Q
        return Q[0] * e0[0] * e0[0] + Q[1] * e0[1] * e0[1] + Q[2] * e0[2] * e0[2] > min(Q[0], Q[1]) * b * b

    def _stage_costs(self, k_ref, J):
        """The candidates' cost (2.7) over ``[t, t + Delta]`` alone (tracking trapezoid, effort,
        formation): ``J`` of the pass just made less its value part, the discounted ``V`` (with
        the velocity term and the core) and the reference preview (kernels.fused_step); ``inf``
        where rejected. A copy."""
        K = len(J)
        stage = J - self.beta * self._ws[3][:K]
        pvq = self._preview_q(k_ref)
        if pvq[0]:
            stage -= pvq[1:7] @ self._ws[16][:6, :K] - pvq[7]
        return stage

    def _second_step(self, t, obstacles, J, excess, world, stage):
        """docs/design.md 10.13: ``J2_k = stage_k + beta min_k' J(t + Delta, x_k)_k'`` for the
        ``second_step`` least one-step costs ``J`` (``x_k`` the candidate's endpoint, the second
        step's costs those of the same compiled pass from there, with its local values), ``inf``
        for the other candidates; the one-step ``J`` again where no second step is finite (every
        continuation rejected). Returns copies ``(J2, excess, world)`` (the second passes reuse
        the workspace) and leaves no kernel argmin (``_kbest``) behind."""
        J1, excess, world = J.copy(), excess.copy(), world.copy()
        K = len(J1)
        n = min(self.second_step, K)
        top = np.argpartition(J1, n - 1)[:n] if n < K else np.arange(K)
        J2 = np.full(K, np.inf)
        t1 = t + self.T
        self._cover_reference(sample_index(t1, self.T))  # the second pass reads the slot one sample further
        live = [k for k in top.tolist() if math.isfinite(J1[k])]
        if any(lv.active(t1 + self.T) for lv in self.local_values):
            for k in live:  # the local values' increments are added between a pass and its minimum
                Jn = self.fused_costs(t1, world[k], obstacles)[0]
                for lv in self.local_values:
                    if lv.active(t1 + self.T):
                        self._add_local(lv, t1 + self.T, Jn)
                J2[k] = stage[k] + self.beta * float(np.min(Jn))
        elif live:  # every pass in one compiled call (the same values as one fused_costs per row)
            rows = np.array(live, np.int64)
            jmin = np.empty(len(live))
            fused_step(world[rows[0]], t1, self._no_msg, rows, world, jmin, *self._pass_args(t1, obstacles))
            J2[rows] = stage[rows] + self.beta * jmin
        self._kbest = -1
        if not np.isfinite(J2).any():
            return J1, excess, world
        return J2, excess, world

    def _inside_box(self, e0) -> bool:
        """:meth:`OnlineTable.inside` of the error ``e0`` (6,) on the table's axes, with the bounds
        bound in :meth:`reset`."""
        for col, lo, hi in self._box:
            if not lo <= e0[col] <= hi:
                return False
        return True

    def endpoints(self, state):
        """The reach set of ``state``: candidate endpoints in the world ``(K, 6)`` after ``Delta``.

        The velocity cells' body-frame endpoints are blended multilinearly at the current
        ``(u, v, r)``, then rotated by ``psi`` and translated by ``(x, y)`` (section 2.4).
        Returns ``(world, body, velocity_clamped)``.
        """
        tb = self.table
        corners, w, clamped = cell_weights(tb.vel_axes, state[3:6])
        ends = blend_cells(tb.endpoints, corners, w)
        world = body_to_world(state, ends)
        world[:, :2] += self._drift  # the water current over the step (reset)
        return world, ends, clamped

    def candidate_costs(self, t, state, world):
        """Cost (2.7) of every candidate with world endpoints ``world`` (K, 6) at ``t + Delta``.

        ``J_k = int_t^{t+Delta} l + exp(-lambda Delta) [V(e_k) + P_u du_k^2 + P_r dr_k^2]``: the
        tracking part of ``l`` by the trapezoid rule on the start and end errors, the effort of
        the candidate's inputs about the slot's feed-forward, the formation term (2.3) with the
        neighbours' predicted positions, and the discounted value at the endpoint (with the
        local obstacle update where active) plus the velocity-consistency term of the kinematic
        table (design sec. 7). Returns ``(J, squared_excess_outside_table)``.
        """
        i, tb = self.setup.index, self.table
        k_ref = int(round(t / self.T))
        self._set_near(t, state)
        s0, s1 = self.x_ref[k_ref, i], self.x_ref[k_ref + 1, i]
        e0 = self._error(state[None, :], s0)[0]
        e1 = self._error(world, s1)
        z = np.ascontiguousarray(e1[:, list(tb.state_cols)])
        nbr_pos, nbr_d = self._neighbour_data_ref(k_ref, t)
        shifts = self._mode_shifts(s1, nbr_pos, nbr_d)
        cshift = self._current_shift(s1)
        Vk, excess = np.zeros(len(z)), np.zeros(len(z))
        wu, wr = np.zeros(len(z)), np.zeros(len(z))
        self._speed_group(s1)
        for m, (tm, a) in enumerate(zip(self._cur_tables, self.mode_scale)):
            zl = z.copy()  # where mode m's value is read: P_ii (e - c_mu) (design sec. 7.1)
            zl[:, :2] -= shifts[m, :2]
            zl[:, 2] -= cshift[0] + shifts[m, 2]  # the current's crab angle (_current_shift)
            zl[:, 3:] -= shifts[m, list(tb.state_cols)[3:]]  # full6 / yaw4: the velocity axes
            zl[:, :3] *= a
            if self.lqr_core:  # residual read plus the six-state core (design 7.2)
                from reachmpc.reachset.lqr_core import residual_table

                P6 = self._cores(s1)[m]
                if self._cur_residual is None:
                    D = residual_table(tm)[0]
                    v, ex = interp_table(D, tm.lo, tm.dx, tm.periodic, zl)
                    v = v + tm.outside_weight * ex
                else:  # one residual at the own error, below: the mode adds its core alone
                    v, ex = np.zeros(len(z)), np.zeros(len(z))
                sh = shifts[m]
                x = np.column_stack([z[:, 0] - sh[0], z[:, 1] - sh[1], z[:, 2] - cshift[0] - sh[2],
                                     world[:, 3] - s1[3] - cshift[1] - sh[3], world[:, 4] - s1[4] - sh[4],
                                     world[:, 5] - s1[5] - sh[5]])
                y = x.copy()  # the position-velocity coupling's velocity error (_coupling)
                if self._coupling(t):
                    ce, se = np.cos(z[:, 2]), np.sin(z[:, 2])
                    y[:, 3] = world[:, 3] * ce - world[:, 4] * se - s1[3] - cshift[1] - sh[3]
                    y[:, 4] = world[:, 3] * se + world[:, 4] * ce - s1[3] * x[:, 2] - sh[4]
                p, n = x[:, :3], x[:, 3:]
                q = (np.einsum("ki,ij,kj->k", p, P6[:3, :3], p) + 2.0 * np.einsum("ki,ij,kj->k", p, P6[:3, 3:], y[:, 3:])
                     + np.einsum("ki,ij,kj->k", n, P6[3:, 3:], n))
                v = v + a * a * q
            else:
                v, ex = tm.value(zl)
            Vk += v / a
            excess += ex
            if tm.u_opt is not None:
                wu += interp_table(tm.u_opt[0], tm.lo, tm.dx, tm.periodic, zl)[0]
                wr += interp_table(tm.u_opt[1], tm.lo, tm.dx, tm.periodic, zl)[0]
        if self.lqr_core and self._cur_residual is not None:  # residual="vehicle" (_residual_source)
            from reachmpc.reachset.lqr_core import residual_table

            rt = self._cur_residual
            zo = z.copy()
            zo[:, 2] -= cshift[0]
            v, ex = interp_table(residual_table(rt)[0], rt.lo, rt.dx, rt.periodic, zo)
            Vk += v + tb.outside_weight * ex  # the kernel weighs the excess with the base table's
            excess += ex
        for lv in self.local_values:
            if lv.active(t + self.T):
                # the obstacle's increment over V, at the endpoint's true slot-frame position
                V0 = tb.value(z)[0]
                Vk = Vk + np.maximum(lv.evaluate(t + self.T, z, lambda q: tb.value(q)[0]) - V0, 0.0)
        # effort of (2.2) about the slot's actual feed-forward input (the stored table effort is
        # about the nominal trim; the reference speed varies along the sine)
        dev = tb.controls - self.tau_ref[k_ref, i]
        effort = (dev**2 @ self.R).sum(-1) * (self.T / self.S)
        q0 = float(np.sum(self.Q * e0[:3] ** 2))
        J = self.beta * Vk + effort + 0.5 * self.T * (q0 + (e1[:, :3] ** 2) @ self.Q)
        if tb.u_opt is not None:
            Pu, Pr = self.velocity_weights
            # the table's command is relative to its nominal slot (U_s, no turn); the actual slot
            # moves at s1's speed and turn rate, so they are fed forward
            J += self.beta * (Pu * (e1[:, 3] - s1[3] - cshift[1] - wu) ** 2 + Pr * (e1[:, 5] - s1[5] - wr) ** 2)
        for pj, dj in zip(nbr_pos, nbr_d):
            J += self._form_T * ((world[:, :2] - pj - dj) ** 2 @ self.L)
        pvq = self._preview_q(k_ref)
        if pvq[0]:  # the reference preview (design 7.4): 2 beta q' (x - x_s) at the core's coordinates
            x = np.concatenate([e1[:, :3], world[:, 3:6]], axis=1)
            J += x @ pvq[1:7] - pvq[7]
        return J, excess

    def _set_near(self, t, state):
        """Whether the step at ``t`` from ``state`` reads the core in body-frame deviations
        (:meth:`_coupling`): the vehicle within ``body_core_within`` metres of its slot. Decided
        once per step, from the step's own state, for every pass of the step."""
        r = self.body_core_within
        if r > 0.0:
            slot = self.x_ref[int(round(t / self.T)), self.setup.index]
            dx, dy = float(state[0]) - slot[0], float(state[1]) - slot[1]
            self._near_slot = dx * dx + dy * dy < r * r
        else:
            self._near_slot = False

    def fused_costs(self, t, state, obstacles=()):
        """:meth:`candidate_costs` and :meth:`_reject` of the table's own endpoints in one compiled
        pass (:func:`reachmpc.reachset.kernels.fused_costs`) over the workspace bound in
        :meth:`reset`. Returns ``(J, excess, world, velocity_clamped, n_rejected)``; the arrays are
        the workspace's (valid until the next call)."""
        self._set_near(t, state)
        args = self._pass_args(t, obstacles)
        # one compiled call: velocity cells, the cost pass, the argmin (kernels.fused_step)
        nrej, clamped, self._kbest, self._Jbest, self._out_best = fused_step(
            np.asarray(state, float), self._msg_t, self._msg_buf, self._no_rows, self._world, self._no_jmin, *args)
        return self._J, self._excess, self._world, bool(clamped), int(nrej)

    def _pass_args(self, t, obstacles):
        """The arguments of a compiled pass at ``t`` (:func:`reachmpc.reachset.kernels.fused_step`'s
        after its ``jmin``): the sample's reference, neighbours, speed group, current, cores and
        preview, and the workspace; sets ``_msg_t`` (the sample's time) and ``_step_data``."""
        tb, i = self.table, self.setup.index
        k_ref = int(round(t / self.T))
        x_ref = self.x_ref
        s1 = x_ref[k_ref + 1, i]
        nb_on = self._nb_fused
        if nb_on:  # predicted inside the compiled call, the mode centres from them there too
            self._nb_prepare(t)
            nbr_pos, nbr_d = self._nbr_pos, self._dref[k_ref + 1]
            shifts = self._shifts if self._sh_mode else self._zero_shifts
        else:
            nbr_pos, nbr_d = self._neighbour_data(k_ref, t)
            shifts = self._mode_shifts(s1, nbr_pos, nbr_d)
        # the trivial cases inline (issue 10: a method call each): one speed set, no current, no
        # local value
        self._step_data = (nbr_pos, nbr_d, shifts)
        if len(self._groups) > 1:
            self._speed_group(s1)
        cshift = self._current_shift(s1) if self._has_drift else self._zero2
        coupling = 0 if self._near_slot else (self._coupling(t) if self.local_values else 1)
        Pu, Pr = self.velocity_weights
        # this thread's scratch (shared by the controllers stepping in it: one copy in the caches
        # for any number of vehicles)
        self._ws, self._J, self._excess, self._world, wsb = _scratch(len(tb.controls), len(self._shape))
        self._msg_t = k_ref * self.T  # the message in _msg_buf is of this step's state
        return (*self._vax, self._cidx, self._cw, self._ends_flat, x_ref[k_ref, i], s1, self.tau_ref[k_ref, i],
                tb.controls, self.Q, self.R, self.T, self.beta, self._Vstack, self._shape, tb.lo, tb.dx, tb.periodic,
                tb.outside_weight, self._Ustack[0], self._Ustack[1], Pu, Pr, nbr_pos, nbr_d, self.L, self._form_T,
                self._J, self._excess, self._world, self._zcols, shifts, self.mode_scale, wsb[0], wsb[1],
                self._obstacle_rings(obstacles), self._VU3, self._drift, cshift, self.lookahead, self._cores(s1),
                coupling, self._effort, self._eff_key, nb_on, self._nb_int, self._nb_flt, self._nb_par,
                x_ref[k_ref + 1], self._nbr_err, self._nbr_buf, self._plan16, self._preview_q(k_ref),
                self._sh_mode if nb_on else 0, self._neg_coef, self._et)

    def batch_costs(self, t, state, plans, obstacles=()):
        """Cost (2.7) of arbitrary input sequences ``plans`` (B, S, 2) from ``state``, endpoints
        integrated with the model (:func:`reachmpc.reachset.refine.rollout_body`) instead of read
        from the reach table; everything else as :meth:`fused_costs` at the same step (call that
        first: the neighbours' predictions are reused). Returns ``(J (B,), world (B, 6))``."""
        from reachmpc.reachset.refine import rollout_body

        tb, i = self.table, self.setup.index
        k_ref = int(round(t / self.T))
        plans = np.ascontiguousarray(plans, dtype=float)
        B = plans.shape[0]
        cur = self.current
        body = rollout_body(state, plans, self._h, self._nsub, self._prm, float(cur[0]), float(cur[1]),
                            np.empty((B, 6)))
        nbr_pos, nbr_d, shifts = self._step_data
        Pu, Pr = self.velocity_weights
        J, excess, world = np.empty(B), np.empty(B), np.empty((B, 6))
        fused_costs(np.ascontiguousarray(body.T)[None], np.zeros(1, np.int64), np.ones(1), state,
                    self.x_ref[k_ref, i], self.x_ref[k_ref + 1, i], self.tau_ref[k_ref, i], plans,
                    self.Q, self.R, self.T, self.beta, self._Vstack, self._shape, tb.lo, tb.dx, tb.periodic,
                    tb.outside_weight, self._Ustack[0], self._Ustack[1], Pu, Pr, nbr_pos, nbr_d, self.L,
                    self._form_T, J, excess, world, self._zcols, shifts, self.mode_scale, self._ws_ref,
                    self._obstacle_rings(obstacles), self._VU3, np.zeros(2), self._current_shift(self.x_ref[k_ref + 1, i]),
                    self.lookahead, self._cores(self.x_ref[k_ref + 1, i]), 2 * self._coupling(t),  # 2: libm trig
                    np.empty(B), np.full(3, -1.0))  # the plans' effort is not kept
        pvq = self._preview_q(k_ref)
        if pvq[0]:  # the reference preview (design 7.4), as fused_step adds it
            e1 = self._error(world, self.x_ref[k_ref + 1, i])
            J += np.concatenate([e1[:, :3], world[:, 3:6]], axis=1) @ pvq[1:7] - pvq[7]
        for lv in self.local_values:
            if lv.active(t + self.T):
                self._add_local(lv, t + self.T, J, self._ws_ref)
        return J, world

    def _refine(self, t, state, k, obstacles, info):
        """Issue 9 item 3: refine candidate ``k`` continuously (:func:`reachmpc.reachset.refine.refine`);
        the plan and its world endpoint, kept only where cheaper than candidate ``k`` itself."""
        from reachmpc.reachset.refine import refine

        p = self.params
        u, J_u, world_u, J_k, n = refine(lambda plans: self.batch_costs(t, state, plans, obstacles),
                                          self.table.controls[k], p.tau_lb, p.tau_ub, iters=self.refine_iters)
        info.update(refined_gain=J_k - J_u, refine_evaluations=n)
        return u, world_u

    def _current_changed(self, current):
        """:meth:`Controller.set_current`: the endpoints' drift, the crab read, the effort offset
        (its kept rows dropped), the neighbours' prediction models and the lower layer carry the
        new current."""
        self._drift = (np.asarray(current, float) - self._c_tab) * self.T
        self._has_drift = bool(self._drift.any())
        self._pvq_rows = {}
        for m in self.models.values():
            m.current = current
        self.low.current = current
        if getattr(self, "_rollout", None) is not None:  # the rollout's shadows fly under the same current
            for sh in self._rollout.shadows.values():
                sh.set_current(current)

    def _current_shift(self, s1):
        """``(psi_c, du_c)``: heading offset and surge change that hold the slot against the water
        current the table was not built for (design sec. 9). In the slot frame at ``s1`` the current
        is ``d = R(-psi_s) (c - c_table)``; holding ``e = 0`` at speed ``u`` needs
        ``u sin(psi_c) = -d_cross`` and ``u cos(psi_c) = U - d_along`` (``U`` the slot speed)."""
        if not self._has_drift:
            return self._zero2
        d = self._drift / self.T
        c, s = math.cos(s1[2]), math.sin(s1[2])
        da, dc = c * d[0] + s * d[1], -s * d[0] + c * d[1]
        U = float(s1[3])
        psi = math.atan2(-dc, U - da)
        return np.array([psi, math.hypot(U - da, dc) - U])

    def _obstacle_rings(self, obstacles):
        """The visible obstacles' grown polygons packed for the kernel (re-packed only when the
        set of visible obstacles changes)."""
        if not obstacles:
            return self._no_obstacles
        key = tuple(id(ob) for ob in obstacles)
        if key != self._packed[0]:
            self._packed = (key, pack_obstacles([ob.grown for ob in obstacles]))
        return self._packed[1]

    def _first_polygon(self, obstacles):
        """The first visible obstacle's own polygon packed for the boxed-in rule (cached per obstacle)."""
        ob = obstacles[0]
        if self._packed_first[0] is not ob:
            self._packed_first = (ob, pack_obstacles([ob.polygon], raster=False))
        return self._packed_first[1]

    def _add_local(self, lv, t, J, ws=None):
        """Add the active local value ``lv``'s increment over the table at time ``t`` to ``J``
        (compiled: :func:`reachmpc.reachset.kernels.local_increment`)."""
        tb = self.table
        tt = min(max(float(t), lv.t0), lv.t_end)
        k = int(np.clip(np.searchsorted(lv.times, tt, side="right") - 1, 0, len(lv.times) - 2))
        span = lv.times[k + 1] - lv.times[k]
        w = (tt - lv.times[k]) / span if span > 0 else 0.0
        g = lv.grid
        local_increment((self._ws if ws is None else ws)[0], self._Vbase, lv.values[k].ravel(), lv.values[k + 1].ravel(), w, self._shape,
                        tb.lo, tb.dx, tb.periodic, np.asarray(g.shape, np.int64), lv._lo, lv._dx, lv._per,
                        lv._ilo, lv._ihi, self.beta, J, self._ws if ws is None else ws)

    def _update_for_obstacles(self, t, obstacles, e0, info):
        """Seed sec. 2.4: when an obstacle appears, update V locally (``reachmpc.reachset.local_update``).

        The update is skipped when the obstacle stays farther from this vehicle's slot path, over
        the updater's longest horizon, than the table's position box reaches (it cannot change
        ``V`` anywhere in the table). Otherwise it runs in a worker thread (``background_updates``)
        while the step goes on with the old ``V`` and obstacle rejection; :meth:`_swap_ready` makes
        it usable at the first step at or after ``t_start + latency`` (``update_latency``: the
        measured wall time of the update, or a fixed budget in seconds).
        """
        from reachmpc.reachset.geometry import scenario_slot_pose

        for ob in obstacles:
            key = id(ob)
            if key in self._seen_obstacles:
                continue
            self._seen_obstacles.add(key)
            if not self._may_touch(ob, t):
                self.updates_skipped += 1
                info["local_update_skipped"] = info.get("local_update_skipped", 0) + 1
                continue
            sc, i = self.setup.scenario, self.setup.index
            members = tuple(scenario_slot_pose(sc, j) for j in self._members()) if self.formation_obstacles else ()
            args = (ob.grown, scenario_slot_pose(sc, i), t, np.array(e0[:3]), members, self.image_weight, self.image_margin)
            job = BackgroundUpdate(t_start=t, wall_start=time.perf_counter())
            if self.background_updates:
                job.future = self._pool().submit(job.run, self.table.local_updater(), args, self.update_nice)
            else:  # inline (the step that sees the obstacle takes the update's wall time)
                job.run(self.table.local_updater(), args)
            self._pending.append(job)
            info["local_update_started"] = True
        self._swap_ready(t)

    def _may_touch(self, ob, t) -> bool:
        """Whether the grown obstacle comes within the table's position box (its half-diagonal
        plus 1 m for the sampled path) of this vehicle's slot over the updater's longest horizon."""
        import shapely

        up, tb = self.table.local_updater(), self.table
        taus = t + np.arange(0.0, up.horizon_max + 1.0, 1.0)
        xs, _ = self.setup.scenario.reference_states(taus)
        reach = math.hypot(*(max(abs(tb.lo[a]), abs(tb.lo[a] + tb.dx[a] * (tb.V.shape[a] - 1))) for a in (0, 1)))
        who = (self.setup.index,) + (self._members() if self.formation_obstacles else ())
        # with formation_obstacles the images count too: a member's slot path near the obstacle
        return any(bool(ob.grown.distance(shapely.LineString(xs[:, j, :2])) <= reach + 1.0) for j in who)

    def _members(self) -> tuple:
        """The other members of this vehicle's local formation problem (its neighbours, the set
        the cooperative modes of sec. 7.1 use), whose slot frames carry the obstacle's images."""
        return tuple(self.setup.scenario.form.neighbours(self.setup.index))

    def _latency(self, job) -> float:
        if job.future is None:  # inline: usable at the step that ran it
            return 0.0
        return job.wall_s if self.update_latency == "measured" else float(self.update_latency)

    def _swap_ready(self, t):
        """Swap finished background updates in (step boundary) once usable at ``t``."""
        for job in list(self._pending):
            if job.future is not None and not job.future.done():
                continue
            if job.error is not None:
                self._pending.remove(job)
                self.updates_failed += 1
                self._fallback = "local_update_failed"
                continue
            if t + 1e-9 < job.t_start + self._latency(job):
                continue
            self._pending.remove(job)
            lv = job.value
            self.local_values.append(lv)
            self._local_update = {k: lv.stats.get(k) for k in ("wall_s", "region_nodes", "region_fraction",
                                                               "chunks", "steps", "horizon_s", "grid")}
            self._local_update.update(t_start=job.t_start, t_usable=t, latency_s=t - job.t_start, worker_wall_s=job.wall_s,
                                      latency_mode=str(self.update_latency), background=job.future is not None,
                                      within_budget=bool(job.future is None or self.update_latency == "measured"
                                                         or job.wall_s <= float(self.update_latency)))

    def wait_background(self, t):
        """Simulated time only (:func:`reachmpc.sim.simulate` calls it before each step, outside the
        timed region): block until every background update that a real vehicle would have finished
        by time ``t`` has finished, so a simulation running faster than real time sees it when the
        vehicle would. ``update_latency = "measured"``: wait at most the wall time the vehicle would
        have had, ``t - t_start``, minus what has passed; a fixed budget: wait for completion once
        ``t >= t_start + budget``."""
        self._clocked = True  # simulated time: the rollout's jobs run here from now on
        ro = self._ro_job
        if ro is not None and t + 1e-9 >= ro.t_for:
            if ro.future is not None:
                concurrent.futures.wait([ro.future])
            elif not ro.started:
                ro.run(self._rollout, self._rollout_budget_s())
        for job in self._pending:
            f = job.future
            if f is None or f.done():
                continue
            if self.update_latency == "measured":
                left = (t - job.t_start) - (time.perf_counter() - job.wall_start)
                if left > 0:
                    concurrent.futures.wait([f], timeout=left)
            elif t + 1e-9 >= job.t_start + float(self.update_latency):
                concurrent.futures.wait([f])

    def _pool(self):
        if self._worker is None:
            self._worker = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix=f"local-update-{self.setup.index}")
        return self._worker

    def _drop_worker(self):
        if self._worker is not None:
            self._worker.shutdown(wait=False, cancel_futures=True)
            self._worker = None
        if self._ro_worker is not None:
            self._ro_worker.shutdown(wait=False, cancel_futures=True)
            self._ro_worker = None

    def _reject(self, J, state, world, ends, obstacles):
        J = J.copy()
        nrej = 0
        reach = float(np.max(np.hypot(ends[:, 0], ends[:, 1]))) + 1.0
        p = shapely.Point(state[0], state[1])
        mx = 0.5 * (state[0] + world[:, 0])
        my = 0.5 * (state[1] + world[:, 1])
        c, sn, a = np.cos(world[:, 2]), np.sin(world[:, 2]), self.lookahead
        lx = world[:, 0] + a * (c * world[:, 3] - sn * world[:, 4])  # the endpoint coasting `lookahead` s
        ly = world[:, 1] + a * (sn * world[:, 3] + c * world[:, 4])
        for ob in obstacles:
            g = ob.grown
            if g.distance(p) > reach + a * float(np.max(np.hypot(world[:, 3], world[:, 4]))):
                continue
            bad = shapely.contains_xy(g, world[:, 0], world[:, 1]) | shapely.contains_xy(g, mx, my)
            if a > 0:
                bad |= shapely.contains_xy(g, lx, ly)
            nrej += int(bad.sum())
            J[bad] = np.inf
        if not np.isfinite(J).any():  # boxed in: take the candidate that ends farthest out
            d = shapely.distance(obstacles[0].polygon, shapely.points(world[:, 0], world[:, 1]))
            J = -d
        return J, nrej

    @staticmethod
    def _error0(x, slot):
        """:meth:`_error` of one state, in scalar arithmetic: a tuple of six floats."""
        x0, x1, x2, x3, x4, x5 = x.tolist()
        s0, s1, s2 = slot[:3].tolist()
        c, s = math.cos(s2), math.sin(s2)
        dx, dy = x0 - s0, x1 - s1
        return (c * dx + s * dy, -s * dx + c * dy, (x2 - s2 + math.pi) % (2.0 * math.pi) - math.pi, x3, x4, x5)

    def _error(self, X, slot):
        """Slot-frame error ``(e_along, e_cross, e_psi, u, v, r)`` of states ``X`` (P, 6)."""
        return to_slot(X, slot)

    def _decision(self, t, state, tau, info, k=-1):
        """The step's :class:`Decision`; ``k >= 0``: the plan is candidate ``k``, whose message is
        :func:`encode_state`'s payload built from the candidates' float16 rows rounded in
        :meth:`reset` (the same values, without encoding the plan again; issue 10)."""
        self.t_plan = t
        self.low.plan(t, state, self.plan)
        l0, h0, l1, h1 = self._tau_box
        a, b = tau.tolist()
        tau = np.array((min(max(a, l0), h0), min(max(b, l1), h1)))
        if not self.comm:
            return Decision(tau=tau, info=info, fallback=self._fallback, local_update=self._local_update)
        if k >= 0 and k == self._kbest and self._msg_t == t:  # the kernel's message of its argmin
            payload, size = self._msg_buf.copy(), self._msg_size
        elif k >= 0:
            payload = np.empty(self._msg_len)
            payload[0] = round(t * 1000.0) / 1000.0
            payload[1] = self._msg_dt
            payload[2:8] = state.astype(np.float32)
            payload[8:] = self._plan16[k]
            size = self._msg_size
        else:
            payload, size = encode_state(t, state, self.plan, self.T / self.S)
        return Decision(tau=tau, message=payload, size_bytes=size, info=info, fallback=self._fallback,
                        local_update=self._local_update)

    def inner(self, t, state, tau):
        """Lower layer: the candidate's inputs, tracked by :class:`reachmpc.control.lowlevel.PlanTracker`
        (the stall guard's twin's while its step decides, :meth:`_twin_step`)."""
        return (self._twin.low if getattr(self, "_stalled", False) else self.low).command(t, state)

    def plan_tracker(self):
        """:meth:`Controller.plan_tracker`: the tracker :meth:`inner` uses, while :meth:`inner` is
        this class's own (a subclass that overrides it gets the guarded per-vehicle call)."""
        low = self._twin.low if getattr(self, "_stalled", False) else self.low
        ok = type(self).inner is ReachSetController.inner and low.enabled and self._safe_hold is None
        return low if ok else None
