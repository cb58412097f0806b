"""The one Controller interface every controller implements, with a validated boundary.

Decentralisation is structural: the simulator holds one :class:`Controller` per vehicle and gives
vehicle ``i`` only its own state estimate and the messages the acoustic channel has delivered to it
(seed section 2.3, steps 2-3). The upper, MPC layer runs at the sampling period ``T``; the lower,
fast layer (:meth:`Controller.inner`) at every simulation step ``dt`` between two MPC steps (by
default it holds the command: zero-order hold). The simulator never branches on the controller type.

**The boundary** (:meth:`Controller.decide`, a template method; the simulator calls it, never
:meth:`Controller.step` directly):

1. *inputs* are checked (:mod:`reachmpc.control.validation`): ``t`` finite, not before 0, not
   before the previous step and within ``1e-3 T`` of the grid ``k T`` (snapped onto it); the state
   six finite numbers with a plausible position and plausible velocities for the vehicle's
   parameters; the heading brought within ``pi`` of the slot's reference heading; every message
   a :class:`~reachmpc.control.messages.Message` for this vehicle from a formation neighbour with
   a finite, decodable payload, a time stamp neither in the future nor before 0, and a plan
   period in ``(0, 1000]`` s. A bad message is **dropped and counted** (:attr:`Controller.message_drops`,
   :attr:`Decision.dropped_messages`), never stored;
2. the controller's own :meth:`Controller.step` runs on the checked inputs;
3. its output is checked: a :class:`Decision` whose command is two finite numbers inside the
   actuator box and whose message (if any) is finite.

On an invalid state or time, an exception in ``step`` or an invalid command, ``decide`` returns
the **safe command** -- surge thrust that trims the mission's reference speed (``reference.speed``,
clipped to ``[tau_u_min, tau_u_max]``) and zero yaw moment, no message -- with
:attr:`Decision.fallback` = ``"safe:<reason>"`` (``invalid_state``, ``invalid_time``,
``time_went_back``, ``off_grid``, ``invalid_obstacles``, ``step_error``, ``invalid_command``) and
the one-line reason in ``info["fallback_detail"]``; the lower layer then holds that command until
the next valid step. Never NaN, never an exception in the control loop. With ``strict=True``
(constructor-independent: the attribute :attr:`Controller.strict` or the keyword of ``decide``)
an invalid input raises one :class:`ControllerInputError` line and a failing step or output one
:class:`ControllerOutputError` line instead.

**The water current** the controller's models carry starts as the scenario's known ``current``
(:attr:`Controller.current`). A navigation that estimates the current the sensors do not see
(``[navigation] estimate_current``) hands its estimate over before each step with
:meth:`Controller.set_current` (checked: two finite numbers, else one
:class:`ControllerInputError` line; a controller whose models carry the current overrides
:meth:`Controller._current_changed`).

Every subclass's :meth:`inner` is wrapped once at class creation (``__init_subclass__``): a
non-finite or out-of-box fast command, or an exception, is replaced by the upper layer's command
(if valid) or the safe command, and counted in :attr:`Controller.inner_fallbacks`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from abc import ABC, abstractmethod
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from reachmpc.control.validation import (ControllerInputError, ControllerOutputError, check_message,
                                         check_state, check_time, first_line)
from reachmpc.vehicle.model import VehicleParams

__all__ = ["Setup", "Decision", "Controller", "ControllerInputError", "ControllerOutputError"]


@dataclass(frozen=True)
class Setup:
    """What a vehicle's controller may know before the mission.

    ``scenario`` is the mission as planned (reference, formation, cost, horizon, vehicle) without
    its obstacles: those reach the controller through :meth:`Controller.step` once they are
    visible. ``communicate`` says whether messages are exchanged at all (the seed's "no
    communication" case), ``predict`` whether neighbour data is predicted through the delay
    (seed sec. 2.3, "a prediction model was used to mitigate the impact of the delay"), and
    ``max_obstacles`` how many obstacles the mission area may hold (so a controller can size its
    problem and compile its obstacle machinery before the mission, not when one appears).
    """

    scenario: "object"  # reachmpc.mission.scenario.Scenario, obstacles removed
    index: int
    communicate: bool = True
    predict: bool = True
    max_obstacles: int = 0

    @classmethod
    def for_vehicle(cls, scenario, index: int) -> "Setup":
        """The setup the simulator hands vehicle ``index`` of ``scenario``."""
        return cls(scenario.with_(obstacles=()), index, communicate=scenario.channel.mode != "none",
                   predict=bool(scenario.channel.predict), max_obstacles=len(scenario.obstacles))

    @classmethod
    def for_path(cls, path, *, params: VehicleParams | None = None, T: float | None = None,
                 N_p: int | None = None, Q=None, R=None, speed: float | None = None,
                 turn_radius: float | None = None, current=(0.0, 0.0), span: float | None = None) -> "Setup":
        """The setup of one vehicle following ``path`` alone, without a scenario file (issue 14 item 8).

        ``path`` is any of: an object with ``path(t) -> (p, pdot, pddot)``
        (:class:`reachmpc.mission.paths.WaypointReference`, :func:`~reachmpc.mission.paths.lawnmower`,
        ...); ``"sine"`` or ``"line"`` (the embedded references of the seed, sec. 2.3); an array-like
        of ``(north, east)`` waypoints in metres (legs joined by arcs of ``turn_radius``, default
        20 m, at ``speed``, default 1 m/s); or a callable ``position(t) -> (..., 2)``
        (:class:`~reachmpc.mission.paths.CallableReference`). Anything else is a ``ValueError``.

        Defaults are those of the embedded ``side_by_side`` scenario (so the default reach-set
        table fits): LAUV ``params``, ``T = 0.5`` s, ``N_p = 20``, ``Q = (1, 1, 2)``, ``R = (0.02,
        0.2)``, no current, no communication. The path has no end: ``span`` (default ``10 N_p T``)
        only sizes the cached sampled reference, steps past it evaluate the path directly.
        """
        from reachmpc.mission.paths import CallableReference, WaypointReference, with_path
        from reachmpc.mission.scenario import (ChannelSection, CostSection, FormationSection, MPCSection,
                                               ReferenceSection, Scenario, VehicleSection)
        from reachmpc.vehicle.model import LAUV, PARAMETER_SETS

        base = Scenario()
        ref = base.reference if speed is None else ReferenceSection(speed=float(speed))
        if isinstance(path, str):
            if path not in ("sine", "line"):
                raise ValueError(f"path '{path}': the embedded references are 'sine' and 'line'; pass waypoints, "
                                 "a callable position(t) or an object with path(t) otherwise")
            ref, path = ReferenceSection(kind=path, speed=ref.speed), None
        elif hasattr(path, "path") and callable(path.path):
            pass
        elif callable(path):
            path = CallableReference(path)
        else:
            try:
                w = np.asarray(path, dtype=float)
            except (TypeError, ValueError):
                w = None
            if w is None or w.ndim != 2 or w.shape[1] != 2:
                raise ValueError(f"path: expected 'sine', 'line', (north, east) waypoints, a callable position(t) "
                                 f"or an object with path(t), got {type(path).__name__}")
            path = WaypointReference(tuple(map(tuple, w)), speed=ref.speed,
                                     turn_radius=20.0 if turn_radius is None else float(turn_radius))
        if params is None:
            vehicle = base.vehicle
        elif isinstance(params, VehicleParams):
            known = PARAMETER_SETS.get(params.name, LAUV)
            vehicle = VehicleSection(known.name, {k: v for k, v in params.as_dict().items()
                                                  if getattr(known, k) != v})
        else:
            raise ValueError(f"params: expected a reachmpc.vehicle.model.VehicleParams, got {type(params).__name__}")
        mpc = MPCSection(horizon=base.mpc.horizon if N_p is None else int(N_p), T=base.mpc.T if T is None else float(T))
        cost = CostSection(Q=tuple(base.cost.Q if Q is None else map(float, Q)),
                           R=tuple(base.cost.R if R is None else map(float, R)))
        dt = mpc.T / max(1, round(mpc.T / base.dt))  # the simulation step nearest 0.05 s dividing T
        sc = Scenario(name="path", duration=float(span) if span is not None else 10.0 * mpc.horizon * mpc.T,
                      dt=dt, vehicle=vehicle, reference=ref, mpc=mpc, cost=cost,
                      formation=FormationSection(offsets=((0.0, 0.0),), edges=()),
                      channel=ChannelSection(mode="none"), current=tuple(map(float, current)),
                      navigation=dataclasses.replace(  # position fixes on the new dt grid (simulate() only)
                          base.navigation, fix_period=mpc.T * max(1, round(base.navigation.fix_period / mpc.T))))
        if path is not None:
            sc = with_path(sc, path)
        return cls(sc, 0, communicate=False, predict=False, max_obstacles=0)

    @property
    def params(self) -> VehicleParams:
        return self.scenario.params

    @property
    def neighbours(self) -> list[int]:
        return self.scenario.form.neighbours(self.index)


@dataclass
class Decision:
    """Output of one upper-layer step of one vehicle.

    ``fallback`` names why the step did not apply its optimiser's own answer (``None``: it did),
    e.g. ``"extended_value"`` (reach-set MPC outside its table), ``"qp_primal_infeasible"``
    (LQ MPC, shifted previous plan applied) or ``"safe:<reason>"`` (the boundary of
    :meth:`Controller.decide` replaced an invalid input or output by the safe command); the
    simulator counts these. ``local_update`` holds the statistics of a value-function update
    started at this step (reach-set MPC, obstacles). ``dropped_messages`` counts the inbox
    messages the boundary dropped at this step. ``info`` carries controller-specific diagnostics
    no other stage reads.
    """

    tau: np.ndarray  # (2,) command [tau_u, tau_r]
    message: np.ndarray | None = None  # payload broadcast to neighbours (None: send nothing)
    size_bytes: int = 0
    fallback: str | None = None
    local_update: dict | None = None
    dropped_messages: int = 0
    info: dict = field(default_factory=dict)
    #: the plan's own state ``[x, y, psi, u, v, r]`` at ``t + T`` (what an autopilot setpoint
    #: needs, e.g. :mod:`reachmpc.bridge`); None for a controller without a state plan
    planned_state: np.ndarray | None = None


def safe_command(setup: Setup) -> np.ndarray:
    """The documented safe command of ``setup``'s vehicle: trim thrust of the reference speed
    (``p.trim_thrust(reference.speed)``, clipped to ``[tau_u_min, tau_u_max]``), zero yaw moment."""
    p = setup.params
    u = float(getattr(getattr(setup.scenario, "reference", None), "speed", p.u_cruise))
    return np.array([float(np.clip(p.trim_thrust(u), p.tau_u_min, p.tau_u_max)), 0.0])


def _box_tol(p) -> np.ndarray:
    return 1e-9 * np.maximum(1.0, np.abs(p.tau_ub))


def _valid_command(tau, p) -> np.ndarray | None:
    """``tau`` as a (2,) float array clipped onto the box if it is finite and inside it (up to
    rounding); ``None`` otherwise."""
    if not (type(tau) is np.ndarray and tau.dtype == np.float64):
        try:
            tau = np.asarray(tau, dtype=float)
        except (TypeError, ValueError):
            return None
    if tau.shape != (2,):
        return None
    a, b = tau.tolist()  # scalar fast path: called at every simulation step
    (lo0, lo1), (hi0, hi1), (t0, t1) = _box(p)
    if not (math.isfinite(a) and math.isfinite(b)):
        return None
    if a < lo0 - t0 or b < lo1 - t1 or a > hi0 + t0 or b > hi1 + t1:
        return None
    return np.array([min(max(a, lo0), hi0), min(max(b, lo1), hi1)])


_BOXES: dict = {}


def _box(p):
    """``(tau_lb, tau_ub, tolerance)`` of ``p`` as float pairs, cached by identity (``p`` is frozen
    and kept alive by the cache; hashing the dataclass for an ``lru_cache`` cost more)."""
    got = _BOXES.get(id(p))
    if got is None or got[0] is not p:
        if len(_BOXES) > 256:
            _BOXES.clear()
        got = _BOXES[id(p)] = (p, (tuple(p.tau_lb.tolist()), tuple(p.tau_ub.tolist()), tuple(_box_tol(p).tolist())))
    return got[1]


def _guard_inner(fn):
    """Wrap a subclass's :meth:`Controller.inner` (see module docstring)."""

    @functools.wraps(fn)
    def inner(self, t, state, tau):
        hold = getattr(self, "_safe_hold", None)
        if hold is not None:
            return hold.copy()
        p = self.setup.params
        try:
            out = _valid_command(fn(self, t, state, tau), p)
        except Exception as exc:
            if getattr(self, "strict", False):
                raise ControllerOutputError(f"{self.name} inner loop at t = {t} s failed: "
                                            f"{type(exc).__name__}: {first_line(exc)}") from exc
            out = None
        if out is None:
            if getattr(self, "strict", False):
                raise ControllerOutputError(f"{self.name} inner loop at t = {t} s: command is not two finite "
                                            f"numbers inside the actuator box [{p.tau_lb}, {p.tau_ub}]")
            self.inner_fallbacks = getattr(self, "inner_fallbacks", 0) + 1
            out = _valid_command(tau, p)
            if out is None:
                out = safe_command(self.setup)
        return out

    inner._validated = True
    return inner


class Controller(ABC):
    """One vehicle's controller (see module docstring)."""

    name = "controller"
    #: raise (ControllerInputError / ControllerOutputError) instead of returning the safe command
    strict = False

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        own = cls.__dict__.get("inner")
        if own is not None and not getattr(own, "_validated", False):
            cls.inner = _guard_inner(own)

    def reset(self, setup: Setup) -> None:
        """Prepare for a new mission; called once before the first :meth:`decide`."""
        self.setup = setup
        self._last_t = None
        self._safe_hold = None
        self.message_drops = Counter()  # reason -> messages dropped at the boundary
        self.inner_fallbacks = 0
        #: the water current the controller's models carry, m/s NED (:meth:`set_current`)
        self.current = tuple(float(c) for c in setup.scenario.current)

    def set_current(self, current) -> None:
        """The water current ``(c_N, c_E)`` m/s the vehicle's navigation estimates now: the
        scenario's known current plus the estimate of what the sensors do not see
        (``[navigation] estimate_current``, reachmpc/sim/navigation.py). The controller's models
        carry it from the next :meth:`decide` on. Two finite numbers, else
        :class:`ControllerInputError` naming the value. Kept in ``self.current``; a subclass whose
        models carry the current updates them in :meth:`_current_changed` (called only on a change)."""
        if getattr(self, "setup", None) is None:
            raise ControllerInputError(f"{self.name}: call reset(setup) before set_current()", reason="not_reset")
        try:
            c = tuple(float(v) for v in np.asarray(current, dtype=float).reshape(-1))
        except (TypeError, ValueError):
            c = ()
        if len(c) != 2 or not all(math.isfinite(v) for v in c):
            raise ControllerInputError(f"{self.name}: set_current expects two finite numbers (m/s north, east), "
                                       f"got {current!r}", reason="invalid_current")
        if c != getattr(self, "current", None):
            self.current = c
            self._current_changed(c)

    def _current_changed(self, current: tuple) -> None:
        """Hook of :meth:`set_current`: the models' current changed to ``current`` (default: none
        to update)."""

    # -- the validated boundary (template method) -------------------------------------------
    def decide(self, t, state, inbox=(), obstacles=(), *, strict: bool | None = None) -> Decision:
        """The upper layer at ``t = k T`` behind the validated boundary (module docstring):
        checks ``t``, ``state`` and the messages, calls :meth:`step`, checks its decision."""
        strict = self.strict if strict is None else bool(strict)
        setup = getattr(self, "setup", None)
        if setup is None:
            raise ControllerInputError(f"{self.name}: call reset(setup) before decide()")
        if not hasattr(self, "message_drops"):  # a subclass whose reset() skipped super().reset()
            Controller.reset(self, setup)
        T = setup.scenario.mpc.T
        try:
            t = check_time(t, T, self._last_t)
        except ControllerInputError as exc:
            if strict:
                raise
            return self._safe(exc.reason, str(exc))
        self._last_t = t  # a valid time is the controller's "now", whatever else the call holds
        try:
            state = check_state(state, setup, t)
            obstacles = tuple(obstacles) if obstacles else ()
            if obstacles and not all(hasattr(ob, "polygon") and hasattr(ob, "grown") for ob in obstacles):
                raise ControllerInputError("obstacles: expected reachmpc.mission.scenario.Obstacle objects",
                                           reason="invalid_obstacles")
        except ControllerInputError as exc:
            if strict:
                raise
            return self._safe(exc.reason, str(exc))
        except TypeError:
            exc = ControllerInputError("obstacles: expected an iterable of Obstacle objects",
                                       reason="invalid_obstacles")
            if strict:
                raise exc from None
            return self._safe(exc.reason, str(exc))
        good, dropped = [], 0
        for msg in (inbox or ()):
            try:
                good.append(check_message(msg, setup, t))
            except ControllerInputError as exc:
                if strict:
                    raise
                self.message_drops[exc.reason] += 1
                dropped += 1
        try:
            d = self.step(t, state, good, obstacles)
        except Exception as exc:
            if strict:
                raise ControllerOutputError(f"{self.name} step at t = {t} s failed: {type(exc).__name__}: "
                                            f"{first_line(exc)}") from exc
            return self._safe("step_error", f"{type(exc).__name__}: {first_line(exc)}", dropped)
        return self._check_output(d, t, strict, dropped)

    def _check_output(self, d, t, strict, dropped) -> Decision:
        p = self.setup.params
        tau = _valid_command(getattr(d, "tau", None), p) if isinstance(d, Decision) else None
        if tau is None:
            why = (f"step returned {type(d).__name__}, not a Decision" if not isinstance(d, Decision) else
                   f"command {getattr(d, 'tau', None)!r} is not two finite numbers inside the actuator box "
                   f"[{p.tau_lb}, {p.tau_ub}]")
            if strict:
                raise ControllerOutputError(f"{self.name} at t = {t} s: {why}")
            return self._safe("invalid_command", why, dropped)
        msg, size = d.message, d.size_bytes
        if msg is not None:
            try:
                arr = np.asarray(msg, dtype=float)
                # a finite sum of the entries (a Python sum of the list: no NumPy reduction per step)
                ok = arr.ndim == 1 and arr.size > 0 and math.isfinite(sum(arr.tolist()))
            except (TypeError, ValueError):
                ok = False
            if not ok or not isinstance(size, (int, np.integer)) or size < 0:
                if strict:
                    raise ControllerOutputError(f"{self.name} at t = {t} s: outgoing message is not a finite "
                                                "payload with a size >= 0 bytes")
                self.message_drops["outgoing_invalid"] += 1
                msg, size = None, 0
        self._safe_hold = None
        # the step's own Decision, completed in place (dataclasses.replace costs ~10 us a step)
        d.tau, d.message, d.size_bytes = tau, msg, int(size) if msg is not None else 0
        d.dropped_messages += dropped
        return d

    def _safe(self, reason: str, detail: str, dropped: int = 0) -> Decision:
        tau = safe_command(self.setup)
        self._safe_hold = tau.copy()
        return Decision(tau=tau, fallback=f"safe:{reason}", dropped_messages=dropped,
                        info={"fallback_detail": detail})

    # -- what a controller implements --------------------------------------------------------
    @abstractmethod
    def step(self, t: float, state: np.ndarray, inbox: list, obstacles: tuple = ()) -> Decision:
        """Upper layer at ``t = k T``: own state estimate ``(6,)``, the messages delivered since
        the last step and the obstacles visible now (:class:`reachmpc.mission.scenario.Obstacle`).
        Called by :meth:`decide` with checked inputs."""

    def wait_background(self, t: float) -> None:
        """Simulated time only: block until background work a real vehicle would have finished by
        time ``t`` has finished (a controller without background work: nothing to do). The
        simulator calls it before each :meth:`decide`, outside the timed step."""

    def plan_tracker(self):
        """The :class:`reachmpc.control.lowlevel.PlanTracker` whose ``command`` *is* this
        controller's :meth:`inner` this period, or ``None`` (the default). The simulator then runs
        the fast layer of every such vehicle in one compiled call (``track_all``) and keeps the
        guarded :meth:`inner` for the rest, for a vehicle in safe hold, and for any non-finite
        command; the commands are the same either way."""
        return None

    def inner(self, t: float, state: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """Lower layer at every simulation step; default: hold the upper layer's ``tau``."""
        hold = getattr(self, "_safe_hold", None)
        return tau if hold is None else hold.copy()

