"""Command line: ``reachmpc run | simulate | precompute``.

Every error a user can cause (bad file, bad field, bad option) is reported as one line
``reachmpc: error: ...`` with exit status 2, never as a traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

from .config import ConfigError

CONTROLLERS = ("lqmpc", "reachset", "los")
DEFAULT_TABLE = "tables/default"


def make_controllers(name: str, scenario, **options):
    """One controller per vehicle of ``scenario``, by registry name."""
    if name == "los":
        from .controller import SlotTracker

        return [SlotTracker(**options) for _ in range(scenario.n)]
    if name == "reachset":
        from .reachset_mpc import OnlineTable, ReachSetController

        table = OnlineTable.from_tables(options.pop("table", DEFAULT_TABLE))
        return [ReachSetController(table, **options) for _ in range(scenario.n)]
    if name == "lqmpc":
        from .lqmpc import LQMPC

        return [LQMPC(**options) for _ in range(scenario.n)]
    raise ConfigError(f"--controller: unknown controller '{name}', choose one of {list(CONTROLLERS)}")


def write_json_atomic(path, data) -> Path:
    """Write JSON through a temporary file and rename, so a reader never sees half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        json.dump(data, fh, indent=2, default=float)
    os.replace(tmp, path)
    return path


def _resolve_scenario(arg):
    from .scenario import load_scenario, scenario_path

    if arg is None:
        return load_scenario(None)
    p = Path(arg)
    if p.suffix == ".toml" or p.exists():
        return load_scenario(p)
    return load_scenario(scenario_path(arg))


def format_table(rows: dict) -> str:
    """``{label: {TM, FM, CM, C}}`` as a fixed-width table."""
    lines = [f"{'run':<34}{'TM':>9}{'FM':>9}{'CM':>9}{'C':>11}"]
    for label, m in rows.items():
        lines.append(f"{label:<34}{m['TM']:>9.2f}{m['FM']:>9.2f}{m['CM']:>9.2f}{m['C']:>11.1f}")
    return "\n".join(lines)


def cmd_simulate(args) -> int:
    from .metrics import metrics, step_time_stats
    from .plotting import save_figure
    from .simulate import simulate

    sc = _resolve_scenario(args.scenario)
    res = simulate(sc, make_controllers(args.controller, sc), seed=args.seed, progress=not args.quiet)
    m = metrics(res)
    out = Path(args.out)
    data = {"scenario": sc.name, "controller": args.controller, "metrics": m,
            "step_time": step_time_stats(res), "channel": {f"{k}": v for k, v in res.channel_stats.items()},
            "collisions": res.collisions, "min_obstacle_distance": res.min_obstacle_distance}
    write_json_atomic(out / "metrics.json", data)
    fig = save_figure([res], out / "trajectories.png", titles=[f"{sc.name}: {args.controller}"])
    print(format_table({f"{sc.name} / {args.controller}": m}))
    print(f"wrote {out / 'metrics.json'} and {fig}")
    return 0


def cmd_run(args) -> int:
    """The main job on embedded defaults: the seed's side-by-side pair, every controller."""
    from .metrics import metrics, step_time_stats
    from .plotting import save_figure
    from .simulate import simulate

    sc = _resolve_scenario(args.scenario)
    out = Path(args.out)
    rows, results, data = {}, [], {}
    for name in args.controllers:
        res = simulate(sc, make_controllers(name, sc), progress=not args.quiet)
        m = metrics(res)
        rows[f"{sc.name} / {name}"] = m
        results.append(res)
        data[name] = {"metrics": m, "step_time": step_time_stats(res)}
    write_json_atomic(out / "metrics.json", {"scenario": sc.name, "controllers": data})
    fig = save_figure(results, out / "side_by_side.png", titles=[f"{sc.name}: {c}" for c in args.controllers])
    table = format_table(rows)
    (out / "metrics.txt").write_text(table + "\n")
    print(table)
    print(f"wrote {out / 'metrics.json'}, {out / 'metrics.txt'} and {fig}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="reachmpc",
        description="MPC for AUV formations: decentralised LQ MPC and HJB reach-set MPC.",
    )
    sub = ap.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="main job: simulate the default scenario with every controller")
    r.add_argument("scenario", nargs="?", default=None, help="scenario TOML or embedded name (default: side_by_side)")
    r.add_argument("--out", default="results", help="output folder (default: results)")
    r.add_argument("--controllers", nargs="+", default=list(CONTROLLERS), choices=CONTROLLERS)
    r.add_argument("--quiet", action="store_true", help="no progress bars")
    r.set_defaults(func=cmd_run)

    s = sub.add_parser("simulate", help="simulate one scenario with one controller")
    s.add_argument("scenario", help="scenario TOML path or embedded name (side_by_side, triangle_obstacle, dropouts)")
    s.add_argument("--controller", default="lqmpc", help=f"one of {list(CONTROLLERS)} (default: lqmpc)")
    s.add_argument("--out", required=True, help="output folder for metrics.json and trajectories.png")
    s.add_argument("--seed", type=int, default=None, help="override the scenario's random seed")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_simulate)

    from .precompute import add_parser as add_precompute_parser

    add_precompute_parser(sub)
    return ap


def main(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"reachmpc: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("reachmpc: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
