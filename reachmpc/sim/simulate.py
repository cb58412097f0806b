"""Closed-loop simulation of ``n`` vehicles: full nonlinear model (2.1), RK4, acoustic channel.

Timeline of one sampling period ``[kT, (k+1)T)`` (seed section 2.3, steps 2-7):

1. every vehicle's controller gets its own state *estimate* (:mod:`reachmpc.sim.navigation`:
   the true state only with ``navigation.kind = "fix"``) and the messages *arrived* by ``kT``;
   its :meth:`~reachmpc.control.interface.Controller.step` returns a command and an optional message,
   which the channel sends to each formation neighbour (distance from the true positions);
2. one process-noise draw ``w ~ N(mean, variance)`` per vehicle and axis is added to
   ``(udot, vdot, rdot)`` (m/s^2, m/s^2, rad/s^2) or, with ``noise.entry = "velocity"``, to
   ``(xdot, ydot)`` (m/s) for the whole period (:mod:`reachmpc.sim.noise`);
3. ``T / dt`` RK4 steps of (2.1), each with the controller's fast :meth:`inner` command (given
   the estimate), each followed by the navigation update (dead reckoning, arrived fixes).

The RK4 of all vehicles is one call of the compiled twin of (2.1)
(:func:`reachmpc.vehicle.model.rk4_into`, bit-identical to :func:`~reachmpc.vehicle.model.rk4_step`);
:func:`rk4_all` is the hook the tests swap for the NumPy definition to show it.

Randomness comes from one seed split (``numpy.random.SeedSequence.spawn``) into independent
streams for the noise, the channel and the navigation fixes, so the noise realisation is identical
for every controller and a run is reproducible bit for bit.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numba as nb
import numpy as np
import shapely

from reachmpc.sim.channel import (AcousticChannel, Bernoulli, ChannelConfig, ChannelStats, DuneRange,
                                  GilbertElliott, LinkStats, NoLoss)
from reachmpc.control.interface import Controller, Setup
from reachmpc.control.lowlevel import track_all
from reachmpc.sim.navigation import Navigation, _dead_reckon_estimate
from reachmpc.sim.noise import process_noise
from reachmpc.vehicle.model import NX, packed_params, rk4_into


def rk4_all(x, tau, dt, p, current, accel, prm):
    """One RK4 step of (2.1) for every vehicle: ``x`` (n, 6), ``tau`` (n, 2), ``accel`` (n, 6)."""
    out = np.empty_like(x)
    rk4_into(x, tau, dt, prm, float(current[0]), float(current[1]), accel, out)
    return out


@nb.njit(cache=True, nogil=True)
def _all_finite(x) -> bool:
    """``np.all(np.isfinite(x))`` of a 2-D array, without the temporary."""
    for i in range(x.shape[0]):
        for j in range(x.shape[1]):
            if not math.isfinite(x[i, j]):
                return False
    return True


#: The compiled run of the substeps between fixes (:func:`_substeps`); the tests turn it off to
#: run every substep through the per-step path, whose hooks (:func:`rk4_all`,
#: :meth:`Navigation.propagate`, :meth:`PlanTracker.command`) they swap for the NumPy definitions.
BATCHED = True


@nb.njit(cache=True, nogil=True)
def _substeps(k0, k1, dt, t0, XS, TAUS, K, lb, ub, use0, x, tmp, xs, taus, accel, s0, prm, cx, cy,
              mode, raw, prev, chat, est, offset, xh, diff):
    """Simulation steps ``k0 .. k1 - 1`` of one period in one compiled call (issue 10 item 4):
    per step the fast layer of every vehicle (:func:`track_all` on the estimates ``xh``, into
    ``taus[k]``), the RK4 of (2.1) (:func:`rk4_into` with ``accel[s0 + k - k0]``, into ``x`` in
    place, ``xs[k + 1]``) and, with ``mode`` 1, the navigation's dead reckoning and estimate
    (:func:`reachmpc.sim.navigation._dead_reckon_estimate`; ``mode`` 0: ``xh`` is ``x``, the
    ``fix`` estimate). The same calls in the same order as the per-step path, so the same bits
    (tested). Returns the first step not taken: ``k1``, or the step at which an estimate or
    command is not finite or the state would become non-finite, which the caller then takes on
    its guarded per-step path (nothing of that step has been written but ``taus[k]``)."""
    use = use0.copy()
    for k in range(k0, k1):
        tk = k * dt
        for i in range(use.shape[0]):
            use[i] = use0[i]
        if track_all(tk, dt, t0, XS, TAUS, K, lb, ub, xh, use, taus[k]):
            return k
        acc = accel[s0 + k - k0]
        rk4_into(x, taus[k], dt, prm, cx, cy, acc, tmp)
        if not _all_finite(tmp):
            return k
        for i in range(x.shape[0]):
            for j in range(x.shape[1]):
                x[i, j] = tmp[i, j]
        if mode == 1:
            _dead_reckon_estimate(raw, k + 1, x, prev, acc, dt, chat, est, offset, xh, diff)
        for i in range(x.shape[0]):
            for j in range(x.shape[1]):
                xs[k + 1, i, j] = x[i, j]
    return k1


class _FastLayer:
    """The period's plans of the vehicles whose :meth:`Controller.plan_tracker` serves their
    fast layer (:func:`reachmpc.control.lowlevel.track_all`), stacked in buffers reused across
    periods."""

    def __init__(self, n: int, S: int):
        self.t0 = np.zeros(n)
        self.xs = np.zeros((n, S + 1, NX))
        self.taus = np.zeros((n, S, 2))
        self.K = np.zeros((n, 2, NX))
        self.use = np.zeros(n, dtype=np.bool_)

    def period(self, ctrls, S: int, dt: float):
        """``(self or None, slow)``: ``slow`` the vehicles that take the guarded per-vehicle path."""
        slow = []
        self.use[:] = False
        for i, c in enumerate(ctrls):
            tr = c.plan_tracker()
            if tr is None or tr.n != S or abs(tr.dt - dt) > 1e-12 or not tr.enabled:
                slow.append(i)
                continue
            self.t0[i], xs, taus = tr.period_plan()
            self.xs[i], self.taus[i], self.K[i] = xs, taus, tr.K
            self.use[i] = True
        return (self if self.use.any() else None), slow


class ControllerError(RuntimeError):
    """A controller returned a command that is not finite or leaves the actuator box."""


@dataclass(frozen=True)
class LocalUpdateRecord:
    """A value-function update a controller started (:attr:`Decision.local_update`)."""

    t: float
    vehicle: int
    stats: dict


def _empty_stats() -> ChannelStats:
    return ChannelStats(LinkStats(None, None), {})


@dataclass
class SimResult:
    """Logged closed loop. Times ``t`` (K+1,), states ``x`` (K+1, n, 6), inputs ``tau`` (K, n, 2).

    Per upper-layer step ``m`` and vehicle ``i``: ``step_times[m, i]`` (wall s),
    ``fallbacks[m][i]`` (:attr:`Decision.fallback`), ``infos[m][i]`` (free diagnostics); every
    :attr:`Decision.local_update` in ``local_updates`` and the size of every message sent in
    ``message_bytes``.
    """

    scenario: object
    controller: str
    t: np.ndarray
    x: np.ndarray
    tau: np.ndarray
    x_ref: np.ndarray
    tau_ref: np.ndarray
    step_times: np.ndarray  # (M, n) wall seconds of each upper-layer step
    infos: list = field(default_factory=list)  # per MPC step, list of n info dicts
    channel_stats: ChannelStats = field(default_factory=_empty_stats)
    lost_times: dict = field(default_factory=dict)  # (sender, receiver) -> send times lost
    queue_dropped_times: dict = field(default_factory=dict)  # (sender, receiver) -> times a full modem queue dropped
    message_bytes: list = field(default_factory=list)  # int, one per message sent
    message_times: list = field(default_factory=list)  # (t, sender), one per message sent (plots)
    fallbacks: list = field(default_factory=list)  # per MPC step, list of n (str | None)
    local_updates: list = field(default_factory=list)  # LocalUpdateRecord, in step order
    min_obstacle_distance: float = float("inf")
    collisions: int = 0
    navigation: dict = field(default_factory=dict)  # Navigation.summary() (estimate errors, fixes)
    faults: dict = field(default_factory=dict)  # FaultyChannel.fault_counts() when faults were injected
    reset_s: float = 0.0  # wall seconds of every controller's reset (set-up before the first step)

    @property
    def n(self) -> int:
        return self.x.shape[1]

    @property
    def fallback_count(self) -> int:
        """Upper-layer steps (all vehicles) that fell back (:attr:`Decision.fallback` set)."""
        return int(sum(bool(f) for step in self.fallbacks for f in step))

    @property
    def max_message_bytes(self) -> int:
        """Largest message sent (0 without messages)."""
        return int(max(self.message_bytes)) if self.message_bytes else 0


def channel_config(sc) -> ChannelConfig:
    """The :class:`ChannelConfig` of a scenario's ``[channel]`` section."""
    ch = sc.channel
    loss = {
        "none": lambda: NoLoss(),
        "bernoulli": lambda: Bernoulli(ch.loss.p),
        "gilbert_elliott": lambda: GilbertElliott(ch.loss.p_good_to_bad, ch.loss.p_bad_to_good),
        "dune": lambda: DuneRange(),
    }[ch.loss.kind]()
    schedule: dict = {}
    for t0, t1, s, r in ch.dropouts:
        schedule.setdefault((s, r), []).append((t0, t1))
    return ChannelConfig(
        bit_rate=ch.bit_rate or None if ch.mode == "acoustic" else None,
        fixed_delay={"ideal": 0.0, "delay": ch.delay}.get(ch.mode),
        jitter_std=ch.jitter_std,
        duplicate_prob=ch.duplicate_prob,
        loss=loss,
        enabled=ch.mode != "none",
        dropout_schedule=schedule,
        queue_limit=None if ch.queue_limit < 0 else ch.queue_limit,
        queue_drop=ch.queue_drop,
        tdma_slot=ch.tdma_slot or None,
        tdma_slots=ch.tdma_slots or sc.n,
    )


def simulate(scenario, controllers, seed: int | None = None, progress: bool | str = False, faults=None) -> SimResult:
    """Run ``scenario`` closed loop with one :class:`Controller` per vehicle.

    ``controllers`` is a list of ``n`` controllers or a callable ``i -> Controller``. ``seed``
    overrides the scenario's seed. Raises :class:`ControllerError` on a non-finite or
    out-of-bounds command (naming the vehicle and time) instead of integrating garbage.
    ``faults`` (a :class:`reachmpc.sim.faults.PayloadFaults`) damages delivered messages, from a
    random stream of its own (the run's losses, delays and noise are those without it).
    """
    sc = scenario
    n, p = sc.n, sc.params
    ctrls: list[Controller] = [controllers(i) for i in range(n)] if callable(controllers) else list(controllers)
    if len(ctrls) != n:
        raise ValueError(f"need one controller per vehicle: got {len(ctrls)} for a formation of {n}")
    # one Setup, re-indexed: every vehicle's setup holds the same scenario object, so what its
    # controller derives from it (the sampled reference, reference_states) is computed once per
    # run, not once per vehicle (Setup.for_vehicle copies the scenario: O(n^2) at n = 50)
    setup0 = Setup.for_vehicle(sc, 0)
    t_reset = time.perf_counter()
    for i, c in enumerate(ctrls):
        c.reset(setup0 if i == 0 else replace(setup0, index=i))
    reset_s = time.perf_counter() - t_reset
    ss = np.random.SeedSequence(sc.seed if seed is None else seed)
    rng_noise, rng_chan = (np.random.default_rng(s) for s in ss.spawn(2))
    channel = AcousticChannel(channel_config(sc), rng_chan)
    neighbours = [sc.form.neighbours(i) for i in range(n)]

    T, dt, S = sc.mpc.T, sc.dt, sc.substeps
    M = int(round(sc.duration / T))
    K = M * S
    t_grid = np.arange(K + 1) * dt
    x_ref, tau_ref = sc.reference_states(t_grid)
    xs = np.empty((K + 1, n, NX))
    taus = np.empty((K, n, 2))
    step_times = np.empty((M, n))
    infos, msg_bytes, fallbacks, local_updates, msg_times = [], [], [], [], []
    x = np.array(sc.initial_states(), dtype=float)  # private: the batched substeps write it in place
    xs[0] = x
    # navigation (issue 11): controllers see nav.x_hat, never x (reachmpc/sim/navigation.py)
    nav = Navigation.for_scenario(sc, x, np.random.default_rng(ss.spawn(1)[0]), channel_config(sc))
    if faults is not None:
        channel = faults.wrap(channel, np.random.default_rng(ss.spawn(1)[0]))
    lb, ub = p.tau_lb, p.tau_ub
    tol = 1e-9 * np.maximum(1.0, np.abs(ub))
    lo0, lo1 = (float(v) for v in lb - tol)
    hi0, hi1 = (float(v) for v in ub + tol)
    prm = packed_params(p)
    current = (float(sc.current[0]), float(sc.current[1]))
    obstacles = sc.obstacle_list
    min_dist, collisions = float("inf"), 0
    iterator = range(M)
    if progress:
        from tqdm import tqdm

        # a str progress names the bar (the CLI: "simulate side_by_side / lqmpc"); total M steps, fixed
        iterator = tqdm(iterator, total=M, desc=progress if isinstance(progress, str) else f"simulate {sc.name}",
                        unit="step", leave=False)

    def check(tau, i, t):
        if not (type(tau) is np.ndarray and tau.dtype == np.float64):
            tau = np.asarray(tau, dtype=float)
        if tau.shape != (2,):
            raise ControllerError(f"vehicle {i} at t={t:.2f} s: command {tau!r} is not two finite numbers")
        a, b = tau.tolist()  # scalars: this runs for every vehicle at every dt
        if not (math.isfinite(a) and math.isfinite(b)):
            raise ControllerError(f"vehicle {i} at t={t:.2f} s: command {tau!r} is not two finite numbers")
        if not (lo0 <= a <= hi0 and lo1 <= b <= hi1):
            raise ControllerError(
                f"vehicle {i} at t={t:.2f} s: command {tau} outside the actuator box [{lb}, {ub}]"
            )
        return tau

    fast_layer = _FastLayer(n, S)
    tmp = np.empty((n, NX))
    for m in iterator:
        t = m * T
        cmd = np.empty((n, 2))
        step_info, step_fb = [], []
        visible = sc.visible_obstacles(t)
        for i, c in enumerate(ctrls):
            inbox = channel.receive(i, t)
            c.wait_background(t)  # simulated time: background work done by t on a real vehicle
            t0 = time.perf_counter()
            if nav.estimates_current:  # the navigation's current estimate for the models (timed: their update)
                c.set_current((current[0] + nav.current_hat[i, 0], current[1] + nav.current_hat[i, 1]))
            d = c.decide(t, nav.x_hat[i].copy(), inbox, visible)
            step_times[m, i] = time.perf_counter() - t0
            cmd[i] = check(d.tau, i, t)
            step_info.append(d.info)
            step_fb.append(d.fallback)
            if d.local_update is not None:
                local_updates.append(LocalUpdateRecord(t, i, d.local_update))
            if d.message is not None:
                msg_bytes.append(d.size_bytes)
                msg_times.append((t, i))
                for j in neighbours[i]:
                    dist = float(np.hypot(*(x[i, :2] - x[j, :2])))
                    channel.send(i, j, t, d.message, d.size_bytes, dist)
        infos.append(step_info)
        fallbacks.append(step_fb)
        accel = process_noise(sc.noise, rng_noise, n, S)  # (S, n, 6): sc.noise.entry, .hold
        # the fast layer: every vehicle whose inner() is its PlanTracker in one compiled call per
        # dt (track_all, bit-identical to the tracker's command); the others, and any non-finite
        # command, through their guarded inner() as before
        fast, slow = fast_layer.period(ctrls, S, dt)
        s = 0
        while s < S:
            k = m * S + s
            if BATCHED and fast is not None and not slow:
                # the steps up to the next one whose navigation handles fixes, compiled
                k_end = nav.quiet_steps(k + 1, m * S + S + 1) - 1
                if k_end > k:
                    mode, raw, prev, chat, est, off, xh, diff = nav.compiled_state(x)
                    k = _substeps(k, k_end, dt, fast.t0, fast.xs, fast.taus, fast.K, lb, ub, fast.use, x, tmp,
                                  xs, taus, np.ascontiguousarray(accel), s, prm, current[0], current[1],
                                  mode, raw, prev, chat, est, off, xh, diff)
                    nav.adopt(xh)
                    s = k - m * S
                    if s >= S:
                        break
            # one step on the guarded per-step path
            tk = k * dt
            tau = taus[k]  # filled in place: the fast layer's command of every vehicle
            x_hat = nav.x_hat
            if fast is not None:
                use = fast.use.copy()
                if track_all(tk, dt, fast.t0, fast.xs, fast.taus, fast.K, lb, ub, x_hat, use, tau):
                    for i in np.flatnonzero(fast.use & ~use).tolist():
                        tau[i] = check(ctrls[i].inner(tk, x_hat[i].copy(), cmd[i]), i, tk)
            for i in slow:
                tau[i] = check(ctrls[i].inner(tk, x_hat[i].copy(), cmd[i]), i, tk)
            acc = accel[s]
            x = rk4_all(x, tau, dt, p, current, acc, prm)
            if not _all_finite(x):
                raise ControllerError(f"state became non-finite at t={tk + dt:.2f} s")
            nav.propagate(k + 1, x, acc)  # navigation: the estimate the controllers see next
            xs[k + 1] = x
            s += 1
        if obstacles:  # the period's S states at once, each against the obstacles present by then
            ks = np.arange(m * S, m * S + S)
            t_after = ks * dt + dt  # the same float operations as tk + dt per step
            for ob in obstacles:
                sel = ks[ob.appear_time <= t_after] + 1
                if len(sel):
                    pos = xs[sel, :, :2].reshape(-1, 2)
                    dists = shapely.distance(ob.polygon, shapely.points(pos[:, 0], pos[:, 1]))
                    min_dist = min(min_dist, float(dists.min()))
                    collisions += int(np.sum(dists <= 0.0))
    stats = channel.stats()
    lost = {link: np.asarray(channel.dropped_times(*link)) for link in stats.links}
    qdrop = {link: channel.queue_dropped_times(*link) for link in stats.links}
    return SimResult(
        scenario=sc,
        controller=getattr(ctrls[0], "name", type(ctrls[0]).__name__),
        t=t_grid,
        x=xs,
        tau=taus,
        x_ref=x_ref,
        tau_ref=tau_ref,
        step_times=step_times,
        infos=infos,
        channel_stats=stats,
        lost_times=lost,
        queue_dropped_times=qdrop,
        message_bytes=msg_bytes,
        message_times=msg_times,
        fallbacks=fallbacks,
        local_updates=local_updates,
        min_obstacle_distance=min_dist,
        collisions=collisions,
        navigation=nav.summary(),
        faults=channel.fault_counts() if faults is not None else {},
        reset_s=reset_s,
    )
