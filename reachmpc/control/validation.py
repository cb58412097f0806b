"""The checks behind :meth:`reachmpc.control.interface.Controller.decide`: time, state, messages.

Plausible ranges come from the vehicle parameters (seed eq. 2.1): the steady surge speed at full
thrust ``u_full`` solves ``tau_u_max = -(X_u u + X_uu |u| u)`` (:func:`steady_speed`); a state
whose ``|u|`` or ``|v|`` exceeds ``3 u_full + 1 m/s``, whose ``|r|`` exceeds
``max(3 r_max, 1 rad/s)``, whose position lies beyond ``1e7 m`` of the origin or whose heading
magnitude exceeds ``1e9 rad`` is not a state the vehicle can be in: it is refused, not integrated.
Every refusal is a :class:`ControllerInputError` of one line with a machine-readable ``reason``.
"""

from __future__ import annotations

import dataclasses
import math
import numbers

import numpy as np

from reachmpc.vehicle.frames import wrap_angle
from reachmpc.control.messages import _HEAD, Message
from reachmpc.vehicle.model import NU, NX

MAX_POSITION = 1e7  # m
MAX_HEADING = 1e9  # rad
MAX_PLAN_PERIOD = 1000.0  # s
GRID_TOL = 1e-3  # fraction of T: how far t may lie from the grid k T (snapped onto it)


class ControllerInputError(ValueError):
    """An input of :meth:`Controller.decide` is invalid (strict mode); one line, with ``reason``."""

    def __init__(self, message: str, reason: str = "invalid_input"):
        super().__init__(message)
        self.reason = reason


class ControllerOutputError(RuntimeError):
    """A controller's step failed or returned an invalid decision (strict mode); one line."""


def first_line(exc) -> str:
    lines = str(exc).strip().splitlines()
    return lines[0] if lines else type(exc).__name__


def steady_speed(p, tau_u: float | None = None) -> float:
    """Steady straight-line surge speed at thrust ``tau_u`` (default ``tau_u_max``): the positive
    root of ``tau_u = -(X_u u + X_uu |u| u)``; ``inf`` for a vehicle without surge drag."""
    tau = p.tau_u_max if tau_u is None else float(tau_u)
    a, b = -p.X_uu, -p.X_u  # >= 0 (Fossen's sign convention)
    if tau <= 0:
        return 0.0
    if a > 0:
        return (-b + math.sqrt(b * b + 4.0 * a * tau)) / (2.0 * a)
    return tau / b if b > 0 else math.inf


def velocity_limits(p) -> tuple[float, float]:
    """``(speed, yaw rate)`` magnitudes beyond which a state is implausible (module docstring)."""
    u_full = steady_speed(p)
    u_lim = 3.0 * u_full + 1.0 if math.isfinite(u_full) else 100.0
    return u_lim, max(3.0 * p.r_max, 1.0)


def _number(v, what: str, reason: str) -> float:
    """``v`` as a float if it is a real number (not a bool, not a string)."""
    if isinstance(v, np.ndarray) and v.shape == ():
        v = v[()]
    if isinstance(v, bool) or not isinstance(v, numbers.Real):
        raise ControllerInputError(f"{what}: expected a number, got {type(v).__name__} {v!r:.40}", reason)
    return float(v)


def check_time(t, T: float, last_t: float | None) -> float:
    """``t`` snapped onto the grid ``k T``; refuses non-finite, negative, off-grid or earlier times."""
    t = _number(t, "t", "invalid_time")
    if not math.isfinite(t) or abs(t) > 1e9:
        raise ControllerInputError(f"t = {t!r} s: time must be a finite number of seconds", "invalid_time")
    tol = GRID_TOL * T
    if t < -tol:
        raise ControllerInputError(f"t = {t:g} s: before the mission start (t >= 0)", "invalid_time")
    k = round(t / T)
    if abs(k * T - t) > tol:
        raise ControllerInputError(f"t = {t:g} s is not on the sampling grid k T (T = {T:g} s, tolerance "
                                   f"{tol:g} s)", "off_grid")
    tk = k * T
    if last_t is not None and tk < last_t - tol:
        raise ControllerInputError(f"t = {tk:g} s is before the previous step at {last_t:g} s: time must not "
                                   "go back (reset() starts a new mission)", "time_went_back")
    return tk


_LIMITS: dict = {}


def _limits(p) -> tuple[float, float]:
    """:func:`velocity_limits` of ``p``, cached by identity (issue 10: hashing and comparing a
    parameter dataclass for an ``lru_cache`` cost more than the check; ``p`` is frozen and kept
    alive by the cache, so its id is not reused)."""
    got = _LIMITS.get(id(p))
    if got is None or got[0] is not p:
        if len(_LIMITS) > 256:
            _LIMITS.clear()
        got = _LIMITS[id(p)] = (p, velocity_limits(p))
    return got[1]


def _plausible(x, p, what: str, reason: str):
    _plausible_values(x.tolist(), p, what, reason)


def _plausible_values(vals, p, what: str, reason: str):
    """:func:`_plausible` of the six numbers ``vals`` (a list)."""
    # scalar fast path (a valid state costs ~2 us, not ~15 us of NumPy reductions on 6 numbers)
    x0, x1, x2, x3, x4, x5 = vals
    u_lim, r_lim = _limits(p)
    if (math.isfinite(x0 + x1 + x2 + x3 + x4 + x5) and abs(x0) <= MAX_POSITION and abs(x1) <= MAX_POSITION
            and abs(x2) <= MAX_HEADING and abs(x3) <= u_lim and abs(x4) <= u_lim and abs(x5) <= r_lim):
        return
    x = np.asarray(vals, float)
    if not np.all(np.isfinite(x)):
        raise ControllerInputError(f"{what}: not finite ({np.array2string(x, precision=3)})", reason)
    if np.any(np.abs(x[:2]) > MAX_POSITION):
        raise ControllerInputError(f"{what}: position ({x[0]:.3g}, {x[1]:.3g}) m beyond {MAX_POSITION:g} m", reason)
    if abs(x[2]) > MAX_HEADING:
        raise ControllerInputError(f"{what}: heading {x[2]:.3g} rad is absurd (|psi| > {MAX_HEADING:g})", reason)
    if abs(x[3]) > u_lim or abs(x[4]) > u_lim:
        raise ControllerInputError(f"{what}: body velocity (u, v) = ({x[3]:.3g}, {x[4]:.3g}) m/s exceeds "
                                   f"{u_lim:.3g} m/s, implausible for vehicle {p.name}", reason)
    if abs(x[5]) > r_lim:
        raise ControllerInputError(f"{what}: yaw rate {x[5]:.3g} rad/s exceeds {r_lim:.3g} rad/s, "
                                   f"implausible for vehicle {p.name}", reason)


def _near_heading(x, psi_ref: float):
    """``x`` with its heading brought within ``pi`` of ``psi_ref`` (unchanged when it already is)."""
    if abs(x[2] - psi_ref) > math.pi:
        x = x.copy()
        x[2] = psi_ref + float(wrap_angle(x[2] - psi_ref))
    return x


def check_state(state, setup, t: float) -> np.ndarray:
    """The vehicle's state as a float ``(6,)`` array, plausible, heading within ``pi`` of its slot's."""
    try:
        x = np.array(state, dtype=float)
    except (TypeError, ValueError):
        raise ControllerInputError(f"state: expected {NX} numbers (x, y, psi, u, v, r), got "
                                   f"{type(state).__name__}", "invalid_state") from None
    if x.shape != (NX,):
        raise ControllerInputError(f"state: expected shape ({NX},) (x, y, psi, u, v, r), got {x.shape}",
                                   "invalid_state")
    _plausible(x, setup.params, "state", "invalid_state")
    return _near_heading(x, setup.scenario.slot_heading(t, setup.index))


def _senders(setup) -> frozenset:
    """``setup.neighbours`` as a set, computed once per setup (issue 10: a message check is on
    the step's path; ``Setup`` is frozen, so its neighbours never change)."""
    got = setup.__dict__.get("_sender_set")
    if got is None:
        got = frozenset(setup.neighbours)
        object.__setattr__(setup, "_sender_set", got)
    return got


def check_message(msg, setup, t: float):
    """``msg`` if it is a valid neighbour message at ``t`` (heading brought near the sender's slot);
    raises :class:`ControllerInputError` with the drop reason otherwise."""
    if not isinstance(msg, Message):
        raise ControllerInputError(f"inbox: {type(msg).__name__} is not a Message", "not_a_message")
    if msg.receiver != setup.index:
        raise ControllerInputError(f"message for vehicle {msg.receiver!r} delivered to vehicle {setup.index}",
                                   "wrong_receiver")
    if isinstance(msg.sender, bool) or msg.sender not in _senders(setup):
        raise ControllerInputError(f"message from {msg.sender!r}, not a formation neighbour of vehicle "
                                   f"{setup.index} ({setup.neighbours})", "unknown_sender")
    try:
        payload = np.asarray(msg.payload, dtype=float)
    except (TypeError, ValueError):
        raise ControllerInputError("message payload is not numeric", "bad_payload") from None
    if payload.ndim != 1:
        raise ControllerInputError(f"message payload has shape {payload.shape}, expected 1-D", "bad_length")
    v = payload.tolist()
    # fast path: a finite sum means finite entries; only an overflowing sum needs the exact check
    if not math.isfinite(sum(v)) and not all(map(math.isfinite, v)):
        raise ControllerInputError("message payload is not finite", "non_finite")
    # the wire format of reachmpc.control.messages.encode_state, read as scalars (issue 10: the
    # check is on every step's path; decode_state's arrays cost more than the checks)
    n = payload.shape[0]
    if n < _HEAD + NX or (n - _HEAD - NX) % NU:
        raise ControllerInputError(f"payload of length {n} is not an encoded state", "bad_length")
    stamp, plan_dt = v[0], v[1]
    tol = GRID_TOL * setup.scenario.mpc.T
    if stamp < -tol:
        raise ControllerInputError(f"message time stamp {stamp:g} s is before the mission start", "absurd_stamp")
    if stamp > t + tol:
        raise ControllerInputError(f"message time stamp {stamp:g} s is in the future (now {t:g} s)", "future_stamp")
    if n > _HEAD + NX and not 0.0 < plan_dt <= MAX_PLAN_PERIOD:
        raise ControllerInputError(f"message plan period {plan_dt:g} s is not in (0, {MAX_PLAN_PERIOD:g}] s",
                                   "bad_plan_period")
    _plausible_values(v[_HEAD:_HEAD + NX], setup.params, f"message state from vehicle {msg.sender}",
                      "implausible_state")
    psi = v[_HEAD + 2]
    psi_ref = setup.scenario.slot_heading(stamp, msg.sender)
    if abs(psi - psi_ref) > math.pi:  # _near_heading
        payload = payload.copy()
        payload[_HEAD + 2] = psi_ref + float(wrap_angle(psi - psi_ref))  # header (stamp, plan period), x, y, psi
        msg = dataclasses.replace(msg, payload=payload)
    return msg
