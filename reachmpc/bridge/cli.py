"""``reachmpc bridge imc``: run one vehicle's controller on a DUNE vehicle over IMC (docs/bridge.md)."""

from __future__ import annotations

import math
import time

from reachmpc.mission.config import ConfigError


def _hostport(text: str, what: str) -> tuple:
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit():
        raise ConfigError(f"{what}: expected HOST:PORT (e.g. 127.0.0.1:6002), got {text!r}")
    return (host or "127.0.0.1", int(port))


def _names(items) -> dict:
    out = {}
    for item in items or ():
        idx, sep, name = item.partition("=")
        if not sep or not idx.isdigit() or not name:
            raise ConfigError(f"--name: expected INDEX=IMC_SYSTEM_NAME (e.g. 1=lauv-xplore-2), got {item!r}")
        out[int(idx)] = name
    return out


def add_parser(sub) -> None:
    b = sub.add_parser("bridge", help="run a controller on a real or simulated vehicle")
    bsub = b.add_subparsers(dest="bridge", required=True)
    p = bsub.add_parser("imc", help="LSTS IMC over UDP (DUNE); needs imcpy: pip install 'reachmpc[imc]'")
    p.add_argument("scenario", help="scenario TOML or embedded name (reference, formation, cost, T)")
    p.add_argument("--index", type=int, required=True, help="this vehicle's index in the formation")
    p.add_argument("--controller", default="lqmpc", help="lqmpc or reachset (default: lqmpc)")
    p.add_argument("--table", default="tables/default", help="table folder for reachset")
    p.add_argument("--vehicle", required=True, help="HOST:PORT of the vehicle's IMC UDP endpoint")
    p.add_argument("--listen", default="0.0.0.0:0", help="HOST:PORT to receive on (default: any free port)")
    p.add_argument("--vehicle-id", type=lambda s: int(s, 0), default=None,
                   help="the vehicle's IMC address, e.g. 0x2001 (default: accept state from any source)")
    p.add_argument("--imc-id", type=lambda s: int(s, 0), default=0x4100, help="the bridge's IMC address")
    p.add_argument("--origin", required=True, help="LAT,LON of the formation's NED origin, degrees")
    p.add_argument("--epoch", type=float, default=None,
                   help="UNIX time of mission t = 0, the same on every vehicle (default: now)")
    p.add_argument("--name", action="append", metavar="INDEX=NAME",
                   help="IMC system name of a formation neighbour (repeat per neighbour)")
    p.add_argument("--stale-after", type=float, default=2.0, help="watchdog: state older than this, s (default 2)")
    p.add_argument("--max-late", type=float, default=0.25, help="a tick may start this fraction of T late (0.25)")
    p.add_argument("--depth", type=float, default=None, help="DesiredZ depth, m (default: none sent)")
    p.add_argument("--duration", type=float, default=None, help="stop at this mission time, s (default: the scenario's)")
    p.add_argument("--rate", type=float, default=1.0, help="mission seconds per wall second (1 on a vehicle)")
    p.add_argument("--log", default=None, help="LSF log of every IMC message sent and received")
    p.set_defaults(func=cmd_bridge_imc)


def cmd_bridge_imc(args) -> int:
    from reachmpc.bridge.clock import MissionClock
    from reachmpc.bridge.imc import BridgeConfig, ImcBridge, require_imcpy, warm_up
    from reachmpc.cli import _controllers, _resolve_scenario
    from reachmpc.control.interface import Setup

    try:
        require_imcpy()
    except ImportError as exc:
        raise ConfigError(str(exc)) from None
    sc = _resolve_scenario(args.scenario)
    if not 0 <= args.index < sc.n:
        raise ConfigError(f"--index: {args.index} is not a vehicle of '{sc.name}' (0..{sc.n - 1})")
    try:
        lat, lon = (math.radians(float(v)) for v in args.origin.split(","))
    except ValueError:
        raise ConfigError(f"--origin: expected LAT,LON in degrees, got {args.origin!r}") from None
    opts = {"table": args.table} if args.controller == "reachset" else {}
    ctrl = _controllers(args.controller, sc, **opts)[args.index]
    setup = Setup.for_vehicle(sc, args.index)
    warm_up(ctrl, setup)  # compile before the clock starts, so the first deadlines are met
    cfg = BridgeConfig(vehicle=_hostport(args.vehicle, "--vehicle"), origin=(lat, lon),
                       listen=_hostport(args.listen, "--listen"), imc_id=args.imc_id, vehicle_id=args.vehicle_id,
                       names=_names(args.name), stale_after=args.stale_after, depth=args.depth, log=args.log)
    try:
        clock = MissionClock(sc.mpc.T, epoch=args.epoch if args.epoch is not None else time.time(),
                             rate=args.rate, max_late=args.max_late)
        bridge = ImcBridge(ctrl, setup, cfg, clock)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    print(f"reachmpc bridge: vehicle {args.index} of '{sc.name}' ({args.controller}), "
          f"listening on {bridge.address[0]}:{bridge.address[1]}", flush=True)
    rep = bridge.run(until=args.duration if args.duration is not None else sc.duration)
    print(f"stopped ({rep.stop_reason}): {rep.ticks} ticks, {rep.skipped} skipped (late), {rep.stale} stale, "
          f"{rep.states_received} states, {rep.frames_sent} frames sent, {rep.frames_received} received")
    return 1 if rep.aborted else 0
