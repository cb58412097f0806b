"""Scenario files: one TOML that both controllers read, so comparisons are like for like.

A scenario fixes the vehicle, the reference trajectory, the formation graph, the cost weights of
(2.2)/(2.3), horizon and sampling period, noise, channel, obstacles and duration. The embedded
default (``reachmpc/data/side_by_side.toml``) is the seed's Table 2.1 pair on the sine wave.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import Optional
from importlib import resources
from pathlib import Path

import numpy as np
import shapely

from reachmpc.mission.config import ConfigError, build, check, read_toml
from reachmpc.vehicle.model import VehicleParams, get_params
from reachmpc.mission.reference import Formation, LineReference, SineReference, slot_path, slot_states


@dataclass(frozen=True)
class VehicleSection:
    name: str = "LAUV"
    overrides: dict = field(default_factory=dict)  # e.g. {m = 20.0}

    def __post_init__(self):
        from reachmpc.vehicle.model import PARAMETER_SETS

        check(self.name in PARAMETER_SETS, "name",
              f"unknown vehicle '{self.name}': choose one of {sorted(PARAMETER_SETS)}")

    def params(self) -> VehicleParams:
        base = get_params(self.name)
        unknown = sorted(set(self.overrides) - set(base.as_dict()) - {"name", "source"})
        check(not unknown, f"vehicle.overrides.{unknown[0] if unknown else ''}",
              f"unknown vehicle parameter; known ones are {sorted(base.as_dict())}")
        try:
            return base.replace(**self.overrides)
        except (ValueError, TypeError) as exc:
            raise ConfigError(f"vehicle.overrides: {exc}") from None


@dataclass(frozen=True)
class ReferenceSection:
    kind: str = "sine"
    speed: float = 1.0
    amplitude: float = 20.0
    wavelength: float = 200.0
    heading: float = 0.0
    origin: tuple[float, float] = (0.0, 0.0)
    leg: Optional[float] = None  # lawnmower only (reachmpc/mission/survey.py): leg length, m
    turn_radius: Optional[float] = None  # lawnmower only: radius of the half-turns, m

    def __post_init__(self):
        check(self.kind in ("sine", "line", "lawnmower"), "kind",
              f"must be 'sine', 'line' or 'lawnmower', got {self.kind!r}")
        if self.kind == "lawnmower":
            check(self.leg is not None and self.leg > 0, "leg", "lawnmower needs leg > 0 m")
            check(self.turn_radius is not None and self.turn_radius > 0, "turn_radius",
                  "lawnmower needs turn_radius > 0 m")
        check(self.speed > 0, "speed", "must be > 0 m/s")
        check(self.wavelength > 0, "wavelength", "must be > 0 m")

    def build(self):
        if self.kind == "sine":
            return SineReference(self.speed, self.amplitude, self.wavelength, self.heading, self.origin)
        if self.kind == "lawnmower":
            from reachmpc.mission.survey import LawnmowerReference

            return LawnmowerReference(self.speed, self.leg, self.turn_radius, self.heading, self.origin)
        return LineReference(self.speed, self.heading, self.origin)


@dataclass(frozen=True)
class FormationSection:
    offsets: tuple[tuple[float, float], ...] = ((0.0, -5.0), (0.0, 5.0))
    edges: tuple[tuple[int, int], ...] = ((0, 1),)
    weight: tuple[float, float] = (1.0, 1.0)

    def __post_init__(self):
        check(len(self.offsets) >= 1, "offsets", "empty formation: give at least one [along, cross] offset")
        n = len(self.offsets)
        seen: dict = {}
        for k, (i, j) in enumerate(self.edges):
            check(0 <= i < n and 0 <= j < n and i != j, f"edges[{k}]", f"must link two different vehicles in 0..{n - 1}")
            key = (min(i, j), max(i, j))
            check(key not in seen, f"edges[{k}]", f"[{i}, {j}] duplicates edges[{seen.get(key)}]: list each link once")
            seen[key] = k
        check(all(w >= 0 for w in self.weight), "weight", "formation weights L^ij must be >= 0")

    def build(self) -> Formation:
        return Formation(self.offsets, self.edges, self.weight)


@dataclass(frozen=True)
class CostSection:
    """Weights of (2.2)/(2.3): ``Q`` on (x, y, psi) error, ``R`` on (tau_u, tau_r) - tau_ref."""

    Q: tuple[float, float, float] = (1.0, 1.0, 2.0)
    R: tuple[float, float] = (0.02, 0.2)

    def __post_init__(self):
        check(all(q >= 0 for q in self.Q), "Q", "weights must be >= 0")
        check(all(r > 0 for r in self.R), "R", "weights must be > 0 (the QP needs R > 0)")


@dataclass(frozen=True)
class MPCSection:
    horizon: int = 20  # N_p
    control_horizon: int = 1
    T: float = 0.5  # sampling period, s

    def __post_init__(self):
        check(self.horizon >= 1, "horizon", "prediction horizon N_p must be >= 1")
        check(1 <= self.control_horizon <= self.horizon, "control_horizon", "must be in 1..horizon")
        check(self.T > 0, "T", "sampling period must be > 0 s")


@dataclass(frozen=True)
class NoiseSection:
    """Process noise of Table 2.1: Gaussian ``N(mean, variance)``, held over each period ``T``.

    ``entry = "acceleration"``: drawn independently for surge, sway (m/s^2) and yaw (rad/s^2) of
    each vehicle and added to (udot, vdot, rdot) of (2.1). ``entry = "velocity"``: a random water
    current, drawn independently for north and east (m/s) and added to (xdot, ydot) of (2.1)
    (reachmpc/sim/noise.py). ``hold``: one draw per period ``T`` (``"period"``) or per
    simulation step ``dt`` (``"step"``).
    """

    mean: float = 0.0
    variance: float = 0.0
    # -- where the noise enters (issue 11; reachmpc/sim/noise.py, docs/design.md section 4) ----
    entry: str = "acceleration"  # acceleration: (udot, vdot, rdot) | velocity: (xdot, ydot), m/s
    hold: str = "period"  # one draw held over the sampling period T | "step": a fresh draw every dt

    def __post_init__(self):
        check(self.variance >= 0, "variance", "must be >= 0")
        check(self.entry in NOISE_ENTRIES, "entry", f"must be one of {', '.join(NOISE_ENTRIES)}, got {self.entry!r}")
        check(self.hold in ("period", "step"), "hold", f"must be 'period' or 'step', got {self.hold!r}")


#: Where the process noise enters (2.1): body accelerations or a random current on the kinematics.
NOISE_ENTRIES = ("acceleration", "velocity")
#: What a vehicle knows of its own state (reachmpc/sim/navigation.py).
NAVIGATION_KINDS = ("fix", "dead_reckoning", "acoustic_fix")


@dataclass(frozen=True)
class NavigationSection:
    """What the controller is told about its own vehicle (issue 11; reachmpc/sim/navigation.py).

    ``kind``: ``fix`` (the true state at every step), ``dead_reckoning`` (heading and
    water-relative velocities measured, position integrated on board from them plus the known
    ``current``; never corrected), ``acoustic_fix`` (dead reckoning reset by position fixes of a
    navigation station at ``beacon`` (NED m), taken every ``fix_period`` s with Gaussian error
    ``fix_std`` m and telemetered over the scenario's acoustic channel: its delay and losses apply,
    and ``channel.mode = "none"`` means no fixes either). ``predict``: carry a delayed fix forward
    by the dead-reckoned displacement since it was taken (else the stale fix is taken as now).
    ``estimate_current`` (``acoustic_fix`` only): estimate the water current the sensors do not see
    from the fixes' innovations, a first-order filter of time constant ``current_time_constant``
    s; the dead reckoning integrates the estimate and the controllers' models are given it
    (:meth:`reachmpc.control.interface.Controller.set_current`). Off: the seed's setting.
    """

    kind: str = "fix"
    fix_period: float = 0.5
    fix_std: float = 0.0
    beacon: tuple[float, float] = (0.0, 0.0)
    predict: bool = True
    estimate_current: bool = False
    current_time_constant: float = 20.0

    def __post_init__(self):
        check(self.kind in NAVIGATION_KINDS, "kind",
              f"must be one of {', '.join(NAVIGATION_KINDS)}, got {self.kind!r}")
        check(self.fix_period > 0, "fix_period", "must be > 0 s")
        check(self.fix_std >= 0, "fix_std", "must be >= 0 m")
        check(self.current_time_constant > 0, "current_time_constant", "must be > 0 s")
        check(not self.estimate_current or self.kind == "acoustic_fix", "estimate_current",
              f"needs position fixes: set kind = \"acoustic_fix\" (got {self.kind!r}) or estimate_current = false")


@dataclass(frozen=True)
class LossSection:
    kind: str = "none"  # none | bernoulli | gilbert_elliott | dune
    p: float = 0.0  # bernoulli loss probability
    p_good_to_bad: float = 0.05
    p_bad_to_good: float = 0.5

    def __post_init__(self):
        check(self.kind in ("none", "bernoulli", "gilbert_elliott", "dune"), "kind",
              "must be one of none, bernoulli, gilbert_elliott, dune")
        for name in ("p", "p_good_to_bad", "p_bad_to_good"):
            check(0.0 <= getattr(self, name) <= 1.0, name, "must be a probability in [0, 1]")


@dataclass(frozen=True)
class ChannelSection:
    """``mode``: ``none`` (no communication), ``ideal`` (instant), ``delay`` (fixed ``delay`` s),
    ``acoustic`` (distance / 1500 m/s + bits / bit_rate, with ``loss``)."""

    mode: str = "ideal"
    delay: float = 0.1
    bit_rate: float = 0.0  # 0 = infinite
    loss: LossSection = field(default_factory=LossSection)
    dropouts: tuple[tuple[float, float, int, int], ...] = ()  # (start, end, sender, receiver)
    predict: bool = True  # run neighbour models through the delay (seed: "prediction")
    jitter_std: float = 0.0  # s: Gaussian extra delay, clipped at 0 (> 0 reorders messages)
    duplicate_prob: float = 0.0  # probability that a delivered message arrives a second time
    # half-duplex modems (reachmpc.sim.channel): frames waiting per modem (-1 = unbounded) and which
    # one a full queue drops; TDMA slot length s (0 = no TDMA) and slots per frame (0 = one per vehicle)
    queue_limit: int = -1
    queue_drop: str = "oldest"
    tdma_slot: float = 0.0
    tdma_slots: int = 0

    def __post_init__(self):
        check(self.mode in ("none", "ideal", "delay", "acoustic"), "mode",
              "must be one of none, ideal, delay, acoustic")
        check(self.delay >= 0, "delay", "must be >= 0 s")
        check(self.bit_rate >= 0, "bit_rate", "must be >= 0 bit/s (0 = infinite)")
        check(0.0 <= self.jitter_std <= 60.0, "jitter_std", "must be in [0, 60] s")
        check(0.0 <= self.duplicate_prob <= 1.0, "duplicate_prob", "must be a probability in [0, 1]")
        check(self.queue_limit >= -1, "queue_limit", "must be >= 0 frames (or -1: unbounded)")
        check(self.queue_drop in ("oldest", "newest"), "queue_drop", "must be oldest or newest")
        check(self.tdma_slot >= 0, "tdma_slot", "must be >= 0 s (0 = no TDMA)")
        check(self.tdma_slots >= 0, "tdma_slots", "must be >= 0 (0 = one slot per vehicle)")
        check(self.tdma_slots == 0 or self.tdma_slot > 0, "tdma_slots", "needs tdma_slot > 0 s (the slot length)")
        for k, (t0, t1, s, r) in enumerate(self.dropouts):
            check(0.0 <= t0 <= t1, f"dropouts[{k}]", f"window [{t0:g}, {t1:g}] s must have 0 <= start <= end")


@dataclass(frozen=True)
class ObstacleSection:
    polygon: tuple[tuple[float, float], ...]
    appear_time: float = 0.0
    safety_radius: float = 2.0

    def __post_init__(self):
        check(len(self.polygon) >= 3, "polygon", "needs at least 3 [x, y] vertices")
        poly = shapely.Polygon(self.polygon)
        check(poly.is_valid and poly.area > 0, "polygon", "vertices must form a simple polygon with area > 0")
        check(self.safety_radius >= 0, "safety_radius", "must be >= 0 m")


@dataclass(frozen=True)
class Obstacle:
    polygon: shapely.Polygon
    appear_time: float
    safety_radius: float

    @cached_property
    def grown(self) -> shapely.Polygon:
        """The polygon grown by the safety radius: the set a vehicle must stay out of."""
        return self.polygon.buffer(self.safety_radius, quad_segs=4) if self.safety_radius > 0 else self.polygon


@dataclass(frozen=True)
class Scenario:
    """A closed-loop mission (the one file both controllers read)."""

    name: str = "side_by_side"
    duration: float = 200.0
    dt: float = 0.05  # simulation (fast, low-level) step, s
    seed: int = 0
    vehicle: VehicleSection = field(default_factory=VehicleSection)
    reference: ReferenceSection = field(default_factory=ReferenceSection)
    formation: FormationSection = field(default_factory=FormationSection)
    cost: CostSection = field(default_factory=CostSection)
    mpc: MPCSection = field(default_factory=MPCSection)
    noise: NoiseSection = field(default_factory=NoiseSection)
    channel: ChannelSection = field(default_factory=ChannelSection)
    navigation: NavigationSection = field(default_factory=NavigationSection)
    current: tuple[float, float] = (0.0, 0.0)
    obstacles: tuple[ObstacleSection, ...] = ()
    initial_error: tuple[float, float, float] = (0.0, 0.0, 0.0)  # (dx, dy, dpsi) added to vehicle 0

    def __post_init__(self):
        check(self.duration > 0, "duration", "must be > 0 s")
        check(self.dt > 0, "dt", "simulation step must be > 0 s")
        ratio = self.mpc.T / self.dt
        check(abs(ratio - round(ratio)) < 1e-9 and round(ratio) >= 1, "mpc.T",
              f"sampling period must be a whole multiple of dt = {self.dt}")
        check(self.seed >= 0, "seed", "must be >= 0")
        check(self.duration >= self.mpc.T, "duration",
              f"must be at least one sampling period mpc.T = {self.mpc.T} s (got {self.duration} s)")
        self.vehicle.params()  # validate overrides now, not at first use
        self._check_semantics()
        # -- navigation (issue 11) --
        fr = self.navigation.fix_period / self.dt
        check(abs(fr - round(fr)) < 1e-9 and round(fr) >= 1, "navigation.fix_period",
              f"must be a whole multiple of dt = {self.dt} s (got {self.navigation.fix_period} s)")

    #: a mission whose logs (states, inputs, references, diagnostics) would exceed this is refused
    MAX_LOG_BYTES = 2e9
    #: the LQ MPC's QP (every vehicle and its neighbours over N_p steps) must stay below this
    MAX_QP_VARIABLES = 5e6

    def log_bytes(self) -> float:
        """Estimated memory of :func:`reachmpc.sim.simulate.simulate`'s logs, bytes: per simulation
        step and vehicle the state, reference (6 + 6 floats) and input, feed-forward (2 + 2), and
        per MPC step and vehicle about 1 kB of decision diagnostics."""
        K = self.duration / self.dt
        M = self.duration / self.mpc.T
        return 8.0 * 16 * K * self.n + 1024.0 * M * self.n

    def _check_semantics(self):
        """What the types cannot say (issue 13): links exist, the mission fits in memory, the
        reference is within full thrust, no vehicle starts inside an obstacle."""
        from reachmpc.control.validation import steady_speed

        n = self.n
        edges = {(min(i, j), max(i, j)) for i, j in self.formation.edges}
        check(self.channel.tdma_slots == 0 or self.channel.tdma_slots >= n, "channel.tdma_slots",
              f"{self.channel.tdma_slots} slots for {n} vehicles; give each its own (>= {n}) or 0 for one per vehicle")
        for k, (t0, t1, s, r) in enumerate(self.channel.dropouts):
            check(0 <= s < n and 0 <= r < n and s != r, f"channel.dropouts[{k}]",
                  f"sender {s} / receiver {r} must be two different vehicles in 0..{n - 1}")
            check((min(s, r), max(s, r)) in edges, f"channel.dropouts[{k}]",
                  f"link {s}->{r} is not a formation edge (edges: {sorted(edges)}): no messages flow on it")
        need = self.log_bytes()
        check(need <= self.MAX_LOG_BYTES, "duration",
              f"the mission needs about {need / 1e9:.1f} GB of logs ({self.duration / self.dt:,.0f} steps x {n} "
              f"vehicles), above {self.MAX_LOG_BYTES / 1e9:.0f} GB: shorten duration, raise dt or split the mission")
        nbr = max(len(self.form.neighbours(i)) for i in range(n)) if n else 0
        nz = self.mpc.horizon * (1 + nbr) * 8
        check(nz <= self.MAX_QP_VARIABLES, "mpc.horizon",
              f"the LQ MPC's QP would have {nz:,} variables (N_p x (1 + neighbours) x 8), above "
              f"{self.MAX_QP_VARIABLES:,.0f}: shorten the horizon")
        p = self.params
        u_full = steady_speed(p)
        check(self.reference.speed <= u_full, "reference.speed",
              f"{self.reference.speed:.3g} m/s is above what full thrust (tau_u_max = {p.tau_u_max:g} N) holds, "
              f"{u_full:.3g} m/s for vehicle {p.name}: lower the speed")
        try:
            with np.errstate(over="raise", invalid="raise", divide="raise"):
                _, x_ref, _ = self.sampled_reference
        except (OverflowError, FloatingPointError, ValueError) as exc:
            raise ConfigError(f"reference: the reference trajectory cannot be evaluated over the mission "
                              f"({type(exc).__name__}); check amplitude, wavelength and origin") from None
        check(bool(np.all(np.isfinite(x_ref))), "reference", "the reference trajectory is not finite over the "
              "mission; check amplitude, wavelength and origin")
        u_slot = float(np.max(np.abs(x_ref[..., 3])))
        check(u_slot <= u_full, "reference.speed",
              f"the slots need up to {u_slot:.3g} m/s but full thrust (tau_u_max = {p.tau_u_max:g} N) holds "
              f"{u_full:.3g} m/s for vehicle {p.name}: lower the speed (or the formation's spread)")
        x0 = self.initial_states()
        for k, ob in enumerate(self.obstacles):
            poly = shapely.Polygon(ob.polygon)
            for i in range(n):
                check(not poly.intersects(shapely.Point(x0[i, 0], x0[i, 1])), f"obstacles[{k}]",
                      f"vehicle {i} starts inside it at ({x0[i, 0]:.3g}, {x0[i, 1]:.3g}) m: move the obstacle "
                      "or the start")
            if ob.appear_time > 0.0:
                # an obstacle that appears on a slot (grown by its safety radius) leaves that vehicle
                # no room to avoid it: a person might mean it (a stress test), so a warning, not an error
                xa, _ = self.reference_states(float(ob.appear_time))
                grown = poly.buffer(ob.safety_radius) if ob.safety_radius > 0 else poly
                for i in range(n):
                    if grown.intersects(shapely.Point(xa[i, 0], xa[i, 1])):
                        warnings.warn(f"obstacles[{k}]: appears at t = {ob.appear_time:g} s on vehicle {i}'s slot "
                                      f"({xa[i, 0]:.3g}, {xa[i, 1]:.3g}) m, inside its safety radius: a collision "
                                      "no controller can avoid; make it appear earlier or move it", stacklevel=2)

    # -- derived objects ----------------------------------------------------------------------
    @cached_property
    def params(self) -> VehicleParams:
        return self.vehicle.params()

    @cached_property
    def ref(self):
        return self.reference.build()

    @cached_property
    def form(self) -> Formation:
        return self.formation.build()

    @property
    def n(self) -> int:
        return self.form.n

    @property
    def substeps(self) -> int:
        return int(round(self.mpc.T / self.dt))

    @cached_property
    def obstacle_list(self) -> tuple[Obstacle, ...]:
        return tuple(Obstacle(shapely.Polygon(o.polygon), o.appear_time, o.safety_radius) for o in self.obstacles)

    def visible_obstacles(self, t: float) -> tuple[Obstacle, ...]:
        return tuple(o for o in self.obstacle_list if o.appear_time <= t)

    def reference_states(self, t):
        """Reference states ``(..., n, 6)`` and feed-forward inputs ``(..., n, 2)`` at ``t``.

        Memoised per scenario object on the times' bytes (the last :data:`REFERENCE_CACHE`
        time sets; fresh copies returned): every controller of a run asks for every slot over the
        same grid in its ``reset`` (issue 10: 50 vehicles did so 50 times, 1-9 s per run)."""
        key = (type(t), np.shape(t), np.asarray(t, dtype=float).tobytes())
        cache = self.__dict__.get("_reference_cache")
        if cache is None:
            cache = self.__dict__["_reference_cache"] = {}
        hit = cache.get(key)
        if hit is None:
            xs, taus = zip(*(slot_states(self.ref, o, t, self.params) for o in self.form.offsets))
            hit = (np.stack(xs, -2), np.stack(taus, -2))
            while len(cache) >= self.REFERENCE_CACHE:
                cache.pop(next(iter(cache)))
            cache[key] = hit
        return hit[0].copy(), hit[1].copy()

    #: time sets :meth:`reference_states` keeps per scenario object
    REFERENCE_CACHE = 8

    def __getstate__(self):
        """Pickled without the :meth:`reference_states` memo (process pools)."""
        state = dict(self.__dict__)
        state.pop("_reference_cache", None)
        return state

    @cached_property
    def sampled_reference(self):
        """Reference on the sampling grid ``t_k = k T`` (covering the mission plus two horizons):
        ``(times (K,), x_ref (K, n, 6), tau_ref (K, n, 2))``; computed once, shared by controllers."""
        K = int(round(self.duration / self.mpc.T)) + 2 * self.mpc.horizon + 2
        times = np.arange(K) * self.mpc.T
        x_ref, tau_ref = self.reference_states(times)
        for a in (times, x_ref, tau_ref):
            a.setflags(write=False)
        return times, x_ref, tau_ref

    def reference_at(self, t: float):
        """``reference_states(t)`` for one time, from :attr:`sampled_reference` when ``t = kT``."""
        times, x_ref, tau_ref = self.sampled_reference
        k = int(round(t / self.mpc.T))
        if 0 <= k < len(times) and abs(times[k] - t) < 1e-9:
            return x_ref[k], tau_ref[k]
        return self.reference_states(t)

    def slot_heading(self, t: float, j: int) -> float:
        """Slot ``j``'s reference heading at ``t``: ``reference_at(t)[0][j, 2]``, from
        :attr:`sampled_reference` when ``t = kT``; at any other time from that one slot alone (the
        direction of its velocity, the heading :func:`slot_states` gives), not from every slot's
        reference state: a message stamped off the grid (a neighbour on another period) cost 11 ms
        to check at n = 50 that way, against about 30 us (2-core dev box, session 24)."""
        times, x_ref, _ = self.sampled_reference
        k = int(round(t / self.mpc.T))
        if 0 <= k < len(times) and abs(times[k] - t) < 1e-9:
            return float(x_ref[k, j, 2])
        _, vel, _, _ = slot_path(self.ref, self.form.offsets[j], np.asarray(t, dtype=float))
        return float(np.arctan2(vel[..., 1], vel[..., 0]))

    def initial_states(self) -> np.ndarray:
        x0, _ = self.reference_states(0.0)
        x0 = x0.copy()
        x0[0, :3] += np.asarray(self.initial_error)
        return x0

    def with_(self, **changes) -> "Scenario":
        """A copy with top-level fields replaced (sections as dataclasses)."""
        return replace(self, **changes)


def load_scenario(source=None) -> Scenario:
    """Load a scenario from a TOML path, a dict, or (``None``) the embedded default."""
    if source is None:
        data = default_scenario_dict()
    elif isinstance(source, dict):
        data = source
    else:
        data = read_toml(source)
    return build(Scenario, data)


def default_scenario_dict() -> dict:
    import tomllib

    text = resources.files("reachmpc").joinpath("data/side_by_side.toml").read_text()
    return tomllib.loads(text)


def scenario_path(name: str) -> Path:
    """Path of an embedded scenario file (``side_by_side``, ``triangle_obstacle``, ...)."""
    p = Path(str(resources.files("reachmpc").joinpath(f"data/{name}.toml")))
    if not p.is_file():
        raise ConfigError(f"no embedded scenario named '{name}': pass a TOML path instead")
    return p
