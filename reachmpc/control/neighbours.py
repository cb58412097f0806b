"""A vehicle's model of its neighbours (seed sec. 2.3, MPC step 3: "generate estimates of the
neighbours' state by running their models"; "the model state value is reset when a message with
the true state data of other AUVs is received")."""

from __future__ import annotations

import math

import numba
import numpy as np

from reachmpc.control.messages import _HEAD, Message, decode_state
from reachmpc.vehicle.model import NU, NX, VehicleParams, packed_params, rk4_into
from reachmpc.vehicle.model import rk4_step_compiled as rk4_step  # bit-identical to model.rk4_step

_NO_ACCEL = np.zeros((1, NX))
_NO_PLAN = np.zeros((0, NU))
_TIME_TOL = 1e-9  # s; query times this close to an integration node snap onto it


@numba.njit(cache=True)
def _clip_rows(a, lb, ub):
    """``a[...] = np.clip(a, lb, ub)`` in place for ``a`` (N, 2) (NaN stays NaN, as in np.clip);
    a compiled loop: NumPy's broadcast ufuncs cost about 4 us on a plan of a few rows (issue 10)."""
    for i in range(a.shape[0]):
        for c in range(a.shape[1]):
            x = a[i, c]
            if x < lb[c]:
                a[i, c] = lb[c]
            elif x > ub[c]:
                a[i, c] = ub[c]



@numba.njit(cache=True)
def _advance(x, seg_h, seg_n, seg_tau, k, j, k_t, j_t, prm, cx, cy, acc, out):
    """The node loop of :meth:`NeighbourModel.predict`, compiled (issue 10: a 0.5 s delay is ten
    RK4 substeps, 30 us as a Python loop of :func:`rk4_step` calls): from node ``j`` of segment
    ``k`` to node ``j_t`` of segment ``k_t``, ``x`` (1, 6) advanced in place by
    :func:`reachmpc.vehicle.model.rk4_into` (the same arithmetic, so the same bits as the loop);
    returns the reached ``(k, j)``."""
    while k < k_t or (k == k_t and j < j_t):
        if j >= seg_n[k]:
            k += 1
            j = 0
            continue
        rk4_into(x, seg_tau[k:k + 1], seg_h[k], prm, cx, cy, acc, out)
        x[0, :] = out[0, :]
        j += 1
    return k, j


@numba.njit(cache=True)
def _predict_from_stamp(stamp, state, plan, plan_dt, tail_tau, dt_sim, t, prm, cx, cy, acc, node, x_out):
    """:meth:`NeighbourModel.predict`'s first query after a reset, compiled (issue 10: the
    segment list, its arrays and the segment search were about 30 us of Python per message):
    the segments of :meth:`NeighbourModel._build_segments` (``plan`` (P, 2), ``P = 0`` without a
    plan, then the tail with ``tail_tau``), the segment of ``t`` as :meth:`_segment_of` finds it,
    :func:`_advance` from the stamp to the last node at or before ``t`` (written to ``node``) and
    the partial step to ``t`` (``x_out``). The same operations in the same order, so the same bits
    (tested). Returns the reached ``(k, j)`` for the model's node cache."""
    P = plan.shape[0]
    nseg = P + 1
    seg_h = np.empty(nseg)
    seg_n = np.empty(nseg)
    seg_tau = np.empty((nseg, 2))
    seg_t0 = np.empty(nseg)
    if P > 0:
        n = max(1, math.ceil(plan_dt / dt_sim - 1e-9))
        h = plan_dt / n
        for k in range(P):
            seg_t0[k] = stamp + k * plan_dt
            seg_h[k] = h
            seg_n[k] = n
            seg_tau[k, 0] = plan[k, 0]
            seg_tau[k, 1] = plan[k, 1]
        seg_t0[P] = stamp + P * plan_dt
    else:
        seg_t0[P] = stamp
    seg_h[P] = dt_sim
    seg_n[P] = math.inf
    seg_tau[P, 0] = tail_tau[0]
    seg_tau[P, 1] = tail_tau[1]
    k_t = 0
    if P > 0:
        k_t = min(max(int((t - stamp) / plan_dt), 0), nseg - 1)
    while k_t + 1 < nseg and t >= seg_t0[k_t + 1] - _TIME_TOL:
        k_t += 1
    while k_t > 0 and t < seg_t0[k_t] - _TIME_TOL:
        k_t -= 1
    t0, h = seg_t0[k_t], seg_h[k_t]
    q = math.floor((t - t0 + _TIME_TOL) / h)
    j_t = int(q) if q < seg_n[k_t] else int(seg_n[k_t])
    z = np.empty((1, 6))
    for c in range(6):
        z[0, c] = state[c]
    out = np.empty((1, 6))
    k, j = 0, 0
    if k_t > 0 or j_t > 0:
        k, j = _advance(z, seg_h, seg_n, seg_tau, 0, 0, k_t, j_t, prm, cx, cy, acc, out)
    for c in range(6):
        node[c] = z[0, c]
    rem = t - (t0 + j_t * h)
    if rem > _TIME_TOL:
        rk4_into(z, seg_tau[k_t:k_t + 1], rem, prm, cx, cy, acc, out)
        for c in range(6):
            x_out[c] = out[0, c]
    else:
        for c in range(6):
            x_out[c] = z[0, c]
    return k, j


class NeighbourModel:
    """A vehicle's running model of one neighbour (seed sec. 2.3, MPC step 3).

    Holds the latest known state of the neighbour with its time stamp and, optionally, the
    neighbour's planned inputs (period ``plan_dt``, starting at the stamp). :meth:`predict`
    integrates (2.1) forward from the stamp with :func:`reachmpc.vehicle.model.rk4_step`, applying the
    plan (holding its last entry after the end) or, without a plan, straight-cruise trim
    (``tau_u = p.trim_thrust(u_stamp)`` clipped to the actuator box, ``tau_r = 0``).

    Integration grid: plan period ``k`` is split into ``ceil(plan_dt / dt_sim)`` equal RK4
    substeps; after the plan (or without one) the substep is ``dt_sim``. Node times are computed
    from the stamp by multiplication, never accumulated. The model caches the latest node it
    reached, so increasing queries cost O(new steps) and the result does not depend on the
    query history; a query between nodes adds one partial step from the preceding node (not
    cached). This matches a simulator that steps the true vehicle on the same grid exactly.

    Parameters
    ----------
    params : VehicleParams
        The neighbour's model.
    dt_sim : float
        Largest RK4 substep, s.
    current : tuple of float
        Assumed constant NED water current, m/s.
    """

    def __init__(self, params: VehicleParams, dt_sim: float, current=(0.0, 0.0)):
        if not dt_sim > 0:
            raise ValueError(f"dt_sim must be > 0, got {dt_sim!r}")
        self.params = params
        self.dt_sim = float(dt_sim)
        self.current = (float(current[0]), float(current[1]))
        self.stamp: float | None = None
        self.state: np.ndarray | None = None
        self.plan: np.ndarray | None = None
        self.plan_dt: float | None = None
        self.n_resets = 0
        self._segments: list | None = None
        self._arrays = None  # the segments as arrays (_seg_arrays)
        self._cache = None  # (segment index, node index, state)

    # -- updates ---------------------------------------------------------------------------

    def reset(self, msg_time: float, state, plan=None, plan_dt: float | None = None) -> bool:
        """Reset the model to a received true state (seed: "the model state value is reset").

        Messages older than the current stamp (overtaken by a newer one) are ignored.

        Parameters
        ----------
        msg_time : float
            Time stamp of ``state`` (the sender's send time), s.
        state : array_like, shape (6,)
        plan : array_like, shape (N, 2), optional
            Neighbour's planned inputs over ``[msg_time + k plan_dt, msg_time + (k+1) plan_dt)``.
        plan_dt : float, optional
            Plan period ``T``; required with ``plan``.

        Returns
        -------
        bool
            True if the model was reset, False if the message was stale.
        """
        if self.stamp is not None and msg_time < self.stamp:
            return False
        state = state.copy() if type(state) is np.ndarray and state.dtype == np.float64 else np.array(state, dtype=float)
        if state.shape != (NX,) or not math.isfinite(sum(state.tolist())) and not np.all(np.isfinite(state)):
            raise ValueError(f"state must be a finite array of shape ({NX},), got {state!r}")
        if plan is not None:
            plan = (plan.copy() if type(plan) is np.ndarray and plan.dtype == np.float64 and plan.ndim == 2
                    and plan.shape[1] == NU else np.array(plan, dtype=float).reshape(-1, NU))
            if plan.shape[0] == 0:
                plan = None
            elif plan_dt is None or not plan_dt > 0:
                raise ValueError("a plan needs plan_dt > 0")
            else:  # np.clip onto the actuator box, in place on the copy (the same values; issue 10)
                _clip_rows(plan, *self._box())
        self.stamp = float(msg_time)
        self.state = state
        self.plan = plan
        self.plan_dt = None if plan is None else float(plan_dt)
        self.n_resets += 1
        # the integration segments and the node cache are built at the first query (issue 10: a
        # reset is on the receiver's step path; a controller that reads only the state and plan,
        # like the reach-set MPC's flow map, never builds them)
        self._segments = None
        self._arrays = None
        self._cache = None
        return True

    def reset_from_message(self, msg: Message) -> bool:
        """Decode a :func:`reachmpc.control.messages.encode_state` payload and :meth:`reset` to
        it (the plan's period travels in the payload)."""
        pl = msg.payload
        if type(pl) is np.ndarray and pl.dtype == np.float64 and pl.ndim == 1:
            # the wire format read in place (issue 10: on every receiver's step): what decode_state
            # returns, as views that reset copies
            n = pl.shape[0]
            if n >= _HEAD + NX and (n - _HEAD - NX) % NU == 0:
                if n > _HEAD + NX:
                    return self.reset(float(pl[0]), pl[_HEAD:_HEAD + NX], pl[_HEAD + NX:].reshape(-1, NU),
                                      float(pl[1]))
                return self.reset(float(pl[0]), pl[_HEAD:_HEAD + NX])
        d = decode_state(pl, copy=False)  # reset copies the state and the plan
        return self.reset(d.stamp, d.state, d.plan, d.plan_dt)

    def _box(self):
        box = self.__dict__.get("_tau_box")
        if box is None:
            p = self.params
            box = self._tau_box = (np.asarray(p.tau_lb, float), np.asarray(p.tau_ub, float))
        return box

    # -- queries ---------------------------------------------------------------------------

    def age(self, t: float) -> float:
        """Staleness ``t - stamp`` of the model's data, s (inf before the first message)."""
        return math.inf if self.stamp is None else t - self.stamp

    def control_at(self, t: float) -> np.ndarray:
        """The input the model assumes the neighbour applies at time ``t``."""
        self._require()
        return self._segs()[self._segment_of(t)][3].copy()

    def predict(self, t: float) -> np.ndarray:
        """Predicted neighbour state at time ``t >= stamp``.

        Raises
        ------
        RuntimeError
            Before the first :meth:`reset`.
        ValueError
            For ``t`` earlier than the stamp.
        """
        self._require()
        if t < self.stamp - _TIME_TOL:
            raise ValueError(f"cannot predict backwards: t={t} < stamp={self.stamp}")
        if self._cache is None and self._segments is None:  # the first query after a reset: compiled
            plan = self.plan if self.plan is not None else _NO_PLAN
            tail = plan[-1] if self.plan is not None else self._trim_tail()
            prm = self.__dict__.get("_prm")
            if prm is None:
                prm = self._prm = packed_params(self.params)
            node, x = np.empty(NX), np.empty(NX)
            k, j = _predict_from_stamp(self.stamp, self.state, plan, self.plan_dt or 1.0, tail, self.dt_sim,
                                       float(t), prm, self.current[0], self.current[1], _NO_ACCEL, node, x)
            self._cache = (k, j, node)
            return x
        segs = self._segs()
        k_t = self._segment_of(t)
        t0, h, n, tau = segs[k_t]
        j_t = min(int(math.floor((t - t0 + _TIME_TOL) / h)), n)
        k, j, x = self._cache if self._cache is not None else (0, 0, self.state.copy())
        if (k, j) > (k_t, j_t):  # query behind the cache: restart from the stamp
            k, j, x = 0, 0, self.state.copy()
        p, c = self.params, self.current
        if (k, j) < (k_t, j_t):
            h_arr, n_arr, tau_arr, prm = self._seg_arrays()
            z = x.reshape(1, NX).copy()
            k, j = _advance(z, h_arr, n_arr, tau_arr, k, j, k_t, j_t, prm, c[0], c[1], _NO_ACCEL,
                            np.empty((1, NX)))
            x = z[0]
        self._cache = (k, j, x)
        rem = t - (t0 + j_t * h)
        if rem > _TIME_TOL:
            x = rk4_step(x, tau, rem, p, c)
        return x.copy()

    # -- internals -------------------------------------------------------------------------

    def _require(self):
        if self.stamp is None:
            raise RuntimeError("NeighbourModel has no data yet: call reset() first")

    def _segs(self):
        """The segments of :meth:`_build_segments`, built at the first query after a reset."""
        if self._segments is None:
            self._segments = self._build_segments()
        return self._segments

    def _seg_arrays(self):
        """The segments as arrays for :func:`_advance` (substep, substep count, input per segment;
        the open tail's count ``inf``) and the packed vehicle coefficients, built once per reset."""
        arr = self.__dict__.get("_arrays")
        if arr is None:
            segs = self._segs()
            prm = self.__dict__.get("_prm")
            if prm is None:
                prm = self._prm = packed_params(self.params)
            # every plan segment has the same substep and count (_build_segments); the tail its own;
            # the same from one message to the next (same plan length and period): kept, read-only
            key = (len(segs), segs[0][1], segs[0][2], segs[-1][1], segs[-1][2])
            hn = self.__dict__.get("_hn")
            if hn is None or hn[0] != key:
                h, n = np.full(len(segs), segs[0][1]), np.full(len(segs), float(segs[0][2]))
                h[-1], n[-1] = segs[-1][1], segs[-1][2]
                h.flags.writeable = n.flags.writeable = False
                hn = self._hn = (key, h, n)
            h, n = hn[1], hn[2]
            tau = (np.concatenate((self.plan, self.plan[-1:])) if self.plan is not None
                   else np.asarray(segs[-1][3], float).reshape(1, NU))
            arr = self._arrays = (h, n, tau, prm)
        return arr

    def _build_segments(self):
        """``(t_start, substep, n_substeps, tau)`` per plan period, then an open-ended tail."""
        segs = []
        if self.plan is not None:
            n = max(1, math.ceil(self.plan_dt / self.dt_sim - 1e-9))
            h = self.plan_dt / n
            for k, tau in enumerate(self.plan):
                segs.append((self.stamp + k * self.plan_dt, h, n, tau))
            tail_tau = self.plan[-1]
            tail_t0 = self.stamp + len(self.plan) * self.plan_dt
        else:
            tail_tau = self._trim_tail()
            tail_t0 = self.stamp
        segs.append((tail_t0, self.dt_sim, math.inf, tail_tau))
        return segs

    def _trim_tail(self):
        """The input without a plan: straight-cruise trim at the stamp's surge, in the box."""
        p = self.params
        return np.array([float(np.clip(p.trim_thrust(self.state[3]), p.tau_u_min, p.tau_u_max)), 0.0])

    def _segment_of(self, t: float) -> int:
        """Index of the segment containing ``t`` (nodes within the tolerance go right)."""
        segs = self._segs()
        k = 0
        # plan segments are few (N ~ 10); a linear scan from the plan period index is enough
        if self.plan_dt is not None:
            k = min(max(int((t - self.stamp) / self.plan_dt), 0), len(segs) - 1)
        while k + 1 < len(segs) and t >= segs[k + 1][0] - _TIME_TOL:
            k += 1
        while k > 0 and t < segs[k][0] - _TIME_TOL:
            k -= 1
        return k
