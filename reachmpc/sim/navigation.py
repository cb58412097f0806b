"""What each vehicle knows of its own state: the estimate its controller is given (issue 11).

The seed's step 2 is "sample the state variable, compute its estimate, and communicate it"
(section 2.3); its NAUV navigates with an IMU and an ADCP (footnote 1): under water there is no
GPS, and absolute position comes acoustically. Its Table 2.1 calls the no-communication row "the
open-loop case". Scenario ``[navigation] kind`` (:class:`~reachmpc.mission.scenario.NavigationSection`):

``fix``
    the true state at every step (an ideal position sensor: our earlier reading).
``dead_reckoning``
    heading ``psi``, water-relative velocities ``(u, v)`` and yaw rate ``r`` are measured
    exactly; the position is their integral ``R(psi) (u, v) + current`` on board (the known mean
    water ``current`` of the scenario, measured by the ADCP). Anything that moves the vehicle over
    ground without showing in these sensors (the random current ``w`` of ``noise.entry =
    "velocity"``) goes unobserved and the estimate drifts; it is never corrected. The integral
    is taken as a continuous-rate INS would, exactly: the RK4 step's position increment less
    ``dt w`` (``w`` enters ``(xdot, ydot)`` additively and constant over the step, so that is
    exactly its share, and the rest is the integral of what the sensors measure). With zero
    noise the estimate equals the true state to rounding; with a constant ``w`` its error is
    ``w t``.
``acoustic_fix``
    dead reckoning reset by position fixes from a navigation station (USBL/LBL-like) at
    ``beacon``: every ``fix_period`` s it measures every vehicle's position (Gaussian error
    ``fix_std`` m per axis) and telemeters it over the scenario's acoustic channel (same delay,
    loss model and bit rate as the neighbour messages, link ``-1 -> i``, its own random stream;
    the dropout schedule is for vehicle links and does not apply). ``channel.mode = "none"``
    switches the modems off: no fixes, the estimate drifts as with ``dead_reckoning``.

The estimator (``acoustic_fix``): the raw dead-reckoned track ``p_DR(t)`` is kept for the whole
mission, and the estimate is ``p_hat(t) = p_DR(t) + o_i``. When a fix ``p_f`` taken at ``t_f``
arrives (and is newer than the last one used), ``o_i = p_f - p_DR(t_f)`` with ``predict`` (the fix
is carried forward by the dead-reckoned displacement since it was taken: exact for what dead
reckoning does see), else ``o_i = p_f - p_DR(t)`` (the stale fix taken as the position now).
Fixes are handled when they arrive, at the simulation step. A reset, not a filter: with exact
velocity sensors the only error is the unobserved drift since the fix, so weighting the fix
against the prediction (an EKF) would only matter with ``fix_std > 0``.

*The water current* (``estimate_current``, ``acoustic_fix`` only; off by default, as in the seed,
whose vehicles do not estimate it). A steady current the sensors do not see moves the vehicle by
``w Delta_f`` between two fixes ``Delta_f`` apart, and the fix's innovation (the fix less the
estimate at the time it was taken) measures it. The estimate ``c_hat`` is a first-order filter of
the innovation rate with time constant ``tau_c`` (``current_time_constant``):

    c_hat <- c_hat + min(1, Delta_f / tau_c) nu / Delta_f,   nu = p_f - p_hat(t_f),

so under a constant ``w`` and exact fixes ``c_hat -> w`` as ``1 - exp(-t / tau_c)`` (tested), and a
random current of zero mean averages out over ``tau_c``. The dead reckoning integrates ``c_hat``
with the measured velocities (``p_DR += dt c_hat``), and the simulator gives each controller its
vehicle's ``current + c_hat`` (:meth:`reachmpc.control.interface.Controller.set_current`): the
models of both MPCs then carry the estimated current as they carry a known one. This is the
disturbance state of offset-free MPC (an integrator on the fix innovations), in its simplest form: with
exact velocity sensors the current is the only unobserved state of the position, so a scalar gain
per axis is the steady-state Kalman gain of a random-walk current for some process noise, and
``tau_c`` names it in seconds.

Heading and velocities in the estimate are the measured (true) ones; only ``(x, y)`` is estimated.
The simulator calls :meth:`Navigation.propagate` after every RK step; metrics use the true state.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from reachmpc.sim.channel import AcousticChannel, ChannelConfig

#: Sender id of the navigation station on the acoustic channel.
BEACON = -1
#: A fix on the wire: float64 time stamp + two float32 coordinates.
FIX_BYTES = 16


@nb.njit(cache=True, nogil=True)
def _dead_reckon(raw, k, x, prev, disturbance, dt, chat, est):
    """:meth:`Navigation.propagate_reference`'s dead-reckoning update, compiled: ``raw[k] =
    raw[k - 1] + ((x[:, :2] - prev) - dt * disturbance[:, :2])`` (``+ dt * chat`` with ``est``, the
    estimated current) and ``prev = x[:, :2]``, the same operations in the same order
    (elementwise, so bit-identical; tested)."""
    for i in range(x.shape[0]):
        for j in range(2):
            step = x[i, j] - prev[i, j]
            step = step - dt * disturbance[i, j]
            if est:
                step = step + dt * chat[i, j]
            raw[k, i, j] = raw[k - 1, i, j] + step
            prev[i, j] = x[i, j]


@nb.njit(cache=True, nogil=True)
def _estimate(raw, k, offset, x, xh, diff):
    """:meth:`Navigation._set`, compiled: ``xh = x`` with ``xh[:, :2] = raw[k] + offset``, and
    ``diff[k] = xh[:, :2] - x[:, :2]`` (the error's components; its norm is taken once, at the
    end: :attr:`Navigation.error`)."""
    for i in range(x.shape[0]):
        for j in range(x.shape[1]):
            xh[i, j] = x[i, j]
        for j in range(2):
            xh[i, j] = raw[k, i, j] + offset[i, j]
            diff[k, i, j] = xh[i, j] - x[i, j]


@nb.njit(cache=True, nogil=True)
def _dead_reckon_estimate(raw, k, x, prev, disturbance, dt, chat, est, offset, xh, diff):
    """:func:`_dead_reckon` then :func:`_estimate` in one call, for a step at which no fix is
    sent or can arrive (the same operations: bit-identical to the two calls; one dispatch instead
    of two and the Python between them: 2.4 us for two vehicles on the 2-core dev box, issue 10
    item 4). Also the navigation part of :func:`reachmpc.sim.simulate._substeps`."""
    _dead_reckon(raw, k, x, prev, disturbance, dt, chat, est)
    _estimate(raw, k, offset, x, xh, diff)


class Navigation:
    """On-board position estimates of all ``n`` vehicles over one run.

    Parameters
    ----------
    section : NavigationSection
        The scenario's ``[navigation]``.
    x0 : ndarray (n, 6)
        True initial states (known exactly at the start, e.g. a surface GPS fix before diving).
    dt : float
        Simulation step, s.
    steps : int
        Number of simulation steps of the run (``K``).
    channel : ChannelConfig or None
        The scenario's channel, over which ``acoustic_fix`` fixes travel.
    rng : numpy.random.Generator
        Fix errors and the fix channel's losses (independent of the other streams).
    """

    def __init__(self, section, x0, dt: float, steps: int, channel: ChannelConfig | None = None,
                 rng: np.random.Generator | None = None):
        self.kind = section.kind
        self.section = section
        x0 = np.asarray(x0, dtype=float)
        self.n = x0.shape[0]
        self.dt = float(dt)
        self._x = x0
        self.fixes_sent = 0
        self.fixes_used = 0
        #: the estimated unobserved water current (n, 2), m/s NED (zero unless ``estimate_current``)
        self.current_hat = np.zeros((self.n, 2))
        self.estimates_current = bool(getattr(section, "estimate_current", False)) and self.kind == "acoustic_fix"
        self._tau_c = float(getattr(section, "current_time_constant", 20.0))
        if self.kind == "fix":
            return
        rng = np.random.default_rng() if rng is None else rng
        self.rng = rng
        self.raw = np.empty((steps + 1, self.n, 2))
        self.raw[0] = x0[:, :2]
        self.offset = np.zeros((self.n, 2))
        self.last_fix = np.full(self.n, -np.inf)
        self._prev = x0[:, :2].copy()
        self._diff = np.zeros((steps + 1, self.n, 2))  # estimate - true position, per step
        self._error = None
        self.channel = None
        if self.kind == "acoustic_fix" and channel is not None:
            self.channel = AcousticChannel(channel, rng)
            self.stride = int(round(section.fix_period / self.dt))
            self.beacon = np.asarray(section.beacon, dtype=float)
            self._quiet = -np.inf
        self._fixes(0, x0)
        self._set(0, x0)

    @classmethod
    def for_scenario(cls, sc, x0, rng, channel: ChannelConfig | None) -> "Navigation":
        """The navigation of scenario ``sc`` for a run starting at ``x0``."""
        steps = int(round(sc.duration / sc.mpc.T)) * sc.substeps
        return cls(sc.navigation, x0, sc.dt, steps, channel, rng)

    @property
    def x_hat(self) -> np.ndarray:
        """The estimates ``(n, 6)`` now (the true state for ``fix``); do not modify."""
        return self._x

    @property
    def error(self):
        """Position estimate error (m), ``(steps + 1, n)``: ``|p_hat - p|`` at every simulation
        step so far (None for ``fix``)."""
        if self.kind == "fix":
            return None
        if self._error is None:
            self._error = np.hypot(self._diff[..., 0], self._diff[..., 1])
        return self._error

    def propagate(self, k: int, x, disturbance=None) -> None:
        """Advance to simulation step ``k`` (time ``k dt``) given the true states ``x`` there and
        the step's additive ``xdot`` disturbance ``(n, 6)`` (:func:`reachmpc.sim.noise.process_noise`):
        integrate the measured velocities, send the fixes due now, use the fixes arrived by now.

        Compiled (:func:`_dead_reckon`, :func:`_estimate`) and bit-identical to
        :meth:`propagate_reference`, the NumPy statement of the same update (tested)."""
        if self.kind == "fix":
            self._x = x
            return
        x = np.ascontiguousarray(x, dtype=float)
        d = _ZERO_DISTURBANCE if disturbance is None else np.asarray(disturbance, dtype=float)
        if d.shape != x.shape:
            d = np.broadcast_to(d, x.shape)
        xh = np.empty_like(x)
        if self._fix_free(k):  # no fix sent and none can arrive at this step
            _dead_reckon_estimate(self.raw, k, x, self._prev, d, self.dt, self.current_hat,
                                  self.estimates_current, self.offset, xh, self._diff)
        else:
            _dead_reckon(self.raw, k, x, self._prev, d, self.dt, self.current_hat, self.estimates_current)
            self._fixes(k, x)
            _estimate(self.raw, k, self.offset, x, xh, self._diff)
        self._error = None
        self._x = xh

    def _fix_free(self, k: int) -> bool:
        """Whether :meth:`_fixes` has nothing to do at step ``k``: no fix is due to be sent and
        none can arrive (:meth:`reachmpc.sim.channel.AcousticChannel.quiet_until`; only this
        object uses its channel, so its state is that of the last :meth:`_fixes`)."""
        ch = self.__dict__.get("channel")  # unset for "fix"
        return ch is None or (k * self.dt < self._quiet and not (k % self.stride == 0 and ch.config.enabled))

    def quiet_steps(self, k0: int, k1: int) -> int:
        """The first step ``k`` in ``[k0, k1)`` whose :meth:`propagate` must handle fixes, ``k1``
        if none. Up to it, :func:`reachmpc.sim.simulate._substeps` may advance the estimate in its
        compiled loop: what :meth:`propagate` does at those steps is :func:`_dead_reckon_estimate`
        alone."""
        for k in range(k0, k1):
            if not self._fix_free(k):
                return k
        return k1

    def compiled_state(self, x):
        """``(mode, raw, prev, current_hat, estimates_current, offset, x_hat, diff)`` for
        :func:`reachmpc.sim.simulate._substeps`: ``mode`` 0 for ``fix`` (the estimate is the true
        state ``x``: the buffer ``x_hat`` is ``x`` itself, the other arrays unused placeholders), 1
        otherwise (``x_hat`` a copy of the estimate now). After the loop, :meth:`adopt` the buffer."""
        if self.kind == "fix":
            v, r = np.zeros((1, 2)), np.zeros((1, 1, 2))
            return 0, r, v, v, False, v, x, r
        return 1, self.raw, self._prev, self.current_hat, self.estimates_current, self.offset, \
            np.array(self._x, dtype=float), self._diff

    def adopt(self, x_hat) -> None:
        """Take ``x_hat`` (the buffer :func:`reachmpc.sim.simulate._substeps` wrote) as the
        estimate now."""
        self._x = x_hat
        self._error = None

    def propagate_reference(self, k: int, x, disturbance=None) -> None:
        """:meth:`propagate` as NumPy statements (the reference of the tests)."""
        if self.kind == "fix":
            self._x = x
            return
        pos = x[:, :2]
        step = pos - self._prev
        if disturbance is not None:
            step = step - self.dt * np.asarray(disturbance)[:, :2]  # the unmeasured current's share
        if self.estimates_current:
            step = step + self.dt * self.current_hat  # the estimated current (module docstring)
        self.raw[k] = self.raw[k - 1] + step
        self._prev = pos.copy()
        self._fixes(k, x)
        self._set(k, x)

    def summary(self) -> dict:
        """``kind``, fixes sent and used, RMS and max position estimate error (m) over the run, and
        with ``estimate_current`` the current estimate at its end (``current_estimate_m_s``)."""
        err = self.error if self.error is not None else np.zeros((1, self.n))
        out = {"kind": self.kind, "fixes_sent": self.fixes_sent, "fixes_used": self.fixes_used,
               "rms_error_m": float(np.sqrt(np.mean(err**2))), "max_error_m": float(err.max())}
        if self.estimates_current:  # the estimate at the end of the run, m/s NED per vehicle
            out["current_estimate_m_s"] = self.current_hat.tolist()
        return out

    # -- internals ------------------------------------------------------------------------
    def _fixes(self, k: int, x) -> None:
        ch = self.channel
        if ch is None:
            return
        t = k * self.dt
        due = k % self.stride == 0 and ch.config.enabled
        if not due and t < self._quiet:
            # nothing sent, nothing can arrive: the receives below would return nothing (only
            # this object uses its channel, so its state is that of the last call below)
            return
        if due:
            std = self.section.fix_std
            for i in range(self.n):
                p = x[i, :2] + (self.rng.normal(0.0, std, 2) if std > 0 else 0.0)
                dist = float(np.hypot(*(x[i, :2] - self.beacon)))
                ch.send(BEACON, i, t, p, FIX_BYTES, dist)  # None when lost
                self.fixes_sent += 1
        for i in range(self.n):
            for msg in ch.receive(i, t):
                if msg.send_time <= self.last_fix[i]:
                    continue  # older than the fix in use (reordering, duplicate)
                kf = int(round(msg.send_time / self.dt)) if self.section.predict else k
                pf = np.asarray(msg.payload, dtype=float)
                if self.estimates_current and np.isfinite(self.last_fix[i]):
                    # the innovation over the time between the two fixes (module docstring)
                    gap = msg.send_time - self.last_fix[i]
                    nu = pf - (self.raw[kf, i] + self.offset[i])
                    self.current_hat[i] += min(1.0, gap / self._tau_c) * nu / gap
                self.last_fix[i] = msg.send_time
                self.offset[i] = pf - self.raw[kf, i]
                self.fixes_used += 1
        self._quiet = ch.quiet_until()

    def _set(self, k: int, x) -> None:
        xh = np.array(x, dtype=float, copy=True)
        xh[:, :2] = self.raw[k] + self.offset
        self._diff[k] = xh[:, :2] - x[:, :2]
        self._error = None
        self._x = xh


_ZERO_DISTURBANCE = np.zeros((1, 6))
