"""Command line: ``reachmpc run | simulate | precompute``.

Every error a user can cause (bad file, bad field, bad option) is reported as one line
``reachmpc: error: ...`` with exit status 2, never as a traceback.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from reachmpc.control.registry import CONTROLLERS, DEFAULT_TABLE, UnknownController, make_controllers
from reachmpc.mission.config import ConfigError
from reachmpc.reachset.tables import TableError


def _controllers(name: str, scenario, **options):
    """:func:`reachmpc.control.registry.make_controllers`, an unknown name or a value the
    controller refuses (its constructor's ``ValueError``) being a user error."""
    try:
        return make_controllers(name, scenario, **options)
    except UnknownController:
        raise ConfigError(f"--controller: unknown controller '{name}', choose one of {list(CONTROLLERS)}") from None
    except (ValueError, TypeError) as exc:
        if not options.keys() - {"table"}:
            raise
        raise ConfigError(f"--option: {name}: {str(exc).strip().splitlines()[0]}") from None


def parse_options(pairs, controller: str) -> dict:
    """``--option KEY=VALUE`` pairs as the controller's constructor keywords. ``VALUE`` is read as
    a TOML value (``2``, ``1e3``, ``true``, ``[0.0, 1.4]``, ``"text"``), else taken as a bare
    string (``solver=osqp``); a key the controller does not take is refused with its list."""
    import tomllib

    if controller not in CONTROLLERS:
        raise ConfigError(f"--controller: unknown controller '{controller}', choose one of {list(CONTROLLERS)}")
    names = CONTROLLERS[controller].option_names()
    out = {}
    for pair in pairs or ():
        key, eq, text = pair.partition("=")
        key = key.strip()
        if not eq or not key:
            raise ConfigError(f"--option {pair!r}: expected KEY=VALUE (e.g. --option solver=osqp)")
        if key not in names:
            raise ConfigError(f"--option {key}: not an option of {controller}; its options: {', '.join(names)}")
        if key in out:
            raise ConfigError(f"--option {key}: given twice")
        try:
            out[key] = tomllib.loads(f"v = {text.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            out[key] = text.strip()
    return out


def parse_run_options(pairs, controllers) -> dict:
    """``run --option CONTROLLER.KEY=VALUE`` pairs as ``{controller: options}``
    (:func:`parse_options` for each of ``controllers``)."""
    per = {c: [] for c in controllers}
    for pair in pairs or ():
        head, eq, _ = pair.partition("=")
        name, dot, _ = head.partition(".")
        name = name.strip()
        if not eq or not dot:
            raise ConfigError(f"--option {pair!r}: expected CONTROLLER.KEY=VALUE (e.g. --option lqmpc.solver=osqp)")
        if name not in per:
            raise ConfigError(f"--option {pair!r}: {name!r} is not among --controllers ({', '.join(controllers)})")
        per[name].append(pair.split(".", 1)[1])  # the first "." is the head's: it comes before the "="
    return {c: parse_options(p, c) for c, p in per.items()}


def write_json_atomic(path, data) -> Path:
    """Write JSON through a temporary file and rename, so a reader never sees half a file
    (strict JSON, normal file mode: :func:`reachmpc.sim.results.write_json`)."""
    from reachmpc.sim.results import write_json

    return write_json(path, data)


def _out_folder(arg) -> Path:
    """``--out``: a folder (created); an existing file is refused and left untouched."""
    out = Path(arg)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: an existing file, not a folder; choose another path (the file is left untouched)")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out {out}: cannot create the folder ({exc.strerror or exc})") from None
    return out


def _resolve_scenario(arg):
    from reachmpc.mission.scenario import load_scenario, scenario_path

    if arg is None:
        return load_scenario(None)
    p = Path(arg)
    if p.suffix == ".toml" or p.exists():
        return load_scenario(p)
    return load_scenario(scenario_path(arg))


def format_table(rows: dict) -> str:
    """``{label: {TM, FM, CM, C}}`` as a fixed-width table."""
    lines = [f"{'run':<34}{'TM':>9}{'FM':>9}{'CM':>9}{'C':>11}",
             f"{'':<34}{'[m s^.5]':>9}{'[m s^.5]':>9}{'[s]':>9}{'[1]':>11}"]
    for label, m in rows.items():
        lines.append(f"{label:<34}{m['TM']:>9.2f}{m['FM']:>9.2f}{m['CM']:>9.2f}{m['C']:>11.1f}")
    return "\n".join(lines)


def _figures(args, results, out, stem, titles):
    """``--format`` / ``--animate``: the trajectory figure, the time series and the animation
    (:func:`reachmpc.sim.plotting.write_mission_figures`; formats checked by :func:`_check_animate`)."""
    from reachmpc.sim.plotting import write_mission_figures

    return write_mission_figures(results, out, stem, args.format, args.animate, titles)


def _check_animate(args):
    """``--animate mp4`` without ffmpeg is refused before any simulation runs."""
    from reachmpc.sim.plotting import check_animation_path

    if args.animate:
        try:
            check_animation_path("animation", args.animate)
        except ValueError as exc:
            raise ConfigError(f"--animate: {exc}") from None


def cmd_simulate(args) -> int:
    from reachmpc.sim.results import write_results
    from reachmpc.sim.simulate import simulate

    if args.seed is not None and args.seed < 0:
        raise ConfigError(f"--seed: must be an integer >= 0, got {args.seed}")
    _check_animate(args)
    out = _out_folder(args.out)
    opts = parse_options(args.option, args.controller)
    sc = _resolve_scenario(args.scenario)
    if args.controller == "reachset":
        opts["table"] = args.table
    if args.controller == "reachset":
        prepare_table(args.table, sc, rebuild=args.rebuild, quiet=args.quiet, use_any_valid=True)
    res = simulate(sc, _controllers(args.controller, sc, **opts), seed=args.seed,
                   progress=False if args.quiet else f"simulate {sc.name} / {args.controller}")
    out = Path(args.out)
    user = {k: v for k, v in opts.items() if k != "table"}
    written = write_results(out, sc.name, {args.controller: res}, options={args.controller: user})  # shared writer
    figs = _figures(args, {args.controller: res}, out, "trajectories", [f"{sc.name}: {args.controller}"])
    print(format_table({f"{sc.name} / {args.controller}": written["data"]["metrics"]}))
    print(format_run_facts(written["data"]["controllers"]))
    print(f"wrote {written['metrics']}, {written['trajectories'][args.controller]} and "
          f"{', '.join(str(f) for f in figs)}")
    return 0


def cmd_scenarios(args) -> int:
    """``reachmpc scenarios``: name, vehicles, duration and first comment line of each embedded one."""
    from importlib import resources

    from reachmpc.mission.scenario import load_scenario

    files = sorted(p for p in resources.files("reachmpc").joinpath("data").iterdir() if p.name.endswith(".toml"))
    print(f"{'name':<20}{'vehicles':>9}{'duration [s]':>14}  description")
    for f in files:
        sc = load_scenario(Path(str(f)))
        first = next((ln.lstrip("# ").strip() for ln in f.read_text().splitlines() if ln.startswith("#")), "")
        print(f"{f.name[:-5]:<20}{sc.n:>9}{sc.duration:>14.0f}  {first}")
    return 0


def cmd_run(args) -> int:
    """The main job on embedded defaults: precompute (or reuse) the default table, run every
    controller on the seed's side-by-side scenario, print the comparison, write the figures."""
    from reachmpc.sim.results import write_results, write_text_atomic
    from reachmpc.sim.simulate import simulate

    _check_animate(args)
    user = parse_run_options(args.option, args.controllers)
    out = _out_folder(args.out)
    sc = _resolve_scenario(args.scenario)
    if "reachset" in args.controllers:
        prepare_table(args.table, sc, rebuild=args.rebuild, quiet=args.quiet)
    _warm_for(args.controllers, args.table, args.quiet)
    results = {}
    for k, name in enumerate(args.controllers, 1):
        opts = {**user[name], **({"table": args.table} if name == "reachset" else {})}
        results[name] = simulate(sc, _controllers(name, sc, **opts), progress=False if args.quiet else
                                 f"[{k}/{len(args.controllers)}] simulate {sc.name} / {name}")
    written = write_results(out, sc.name, results, options=user)  # issue 14 item 2: the writer simulate uses
    blocks = written["data"]["controllers"]
    figs = _figures(args, results, out, sc.name, [f"{sc.name}: {c}" for c in args.controllers])
    table = format_comparison({name: {**b["metrics"], **b["step_time"]} for name, b in blocks.items()})
    table += "\n" + format_run_facts(blocks)
    write_text_atomic(out / "metrics.txt", table + "\n")
    print(table)
    print(f"wrote {written['metrics']}, {out / 'metrics.txt'}, "
          f"{', '.join(str(p) for p in written['trajectories'].values())} and {', '.join(str(f) for f in figs)}")
    return 0


def _warm_for(controllers, table, quiet):
    """On a cold kernel cache, compile the kernels of ``controllers`` two processes at once before
    the first mission (:mod:`reachmpc.warmup`: about 55 s instead of 78 s for the LQ MPC and the
    reach-set MPC on the 2-core box); only when at least two parts are cold and two cores exist."""
    from reachmpc.warmup import is_warm, warm_kernels

    parts = tuple(p for p, names in (("lqmpc", ("lqmpc", "los")), ("reachset", ("reachset",)))
                  if any(c in names for c in controllers) and not is_warm(p))
    if len(parts) >= 2 and (os.cpu_count() or 1) >= 2:
        warm_kernels(table, parts=parts, log=(lambda *a: None) if quiet else print)


def cmd_warmup(args) -> int:
    """Compile the controllers' kernels into numba's cache now (before a mission, a sweep, or
    on a vehicle before it dives): the first step of a cold run otherwise waits for them."""
    from reachmpc.warmup import PARTS, cache_dir, is_warm, warm_kernels

    if cache_dir() is None:
        raise SystemExit("reachmpc warmup: numba's cache is off (NUMBA_DISABLE_JIT or no NUMBA_CACHE_DIR); "
                         "nothing to warm")
    if args.table is not None and not Path(args.table, "manifest.json").is_file():
        raise SystemExit(f"reachmpc warmup: --table {args.table}: no table there (no manifest.json); "
                         f"build one with `reachmpc precompute default --out {args.table}` or leave --table out")
    if args.force:
        for p in PARTS:
            (cache_dir() / f"warm_{p}").unlink(missing_ok=True)
    done = warm_kernels(args.table)
    if not done:
        print(f"kernel cache {cache_dir()} is warm ({', '.join(p for p in PARTS if is_warm(p))})")
    return 0 if all(is_warm(p) for p in PARTS) else 1


def format_run_facts(blocks: dict) -> str:
    """Channel counts, collisions, minimum obstacle distance and fallbacks per controller, with units."""
    lines = [f"{'controller':<12}{'sent':>7}{'lost':>7}{'delivered':>11}{'collisions':>12}"
             f"{'min obst [m]':>14}{'fallbacks':>11}{'max msg [B]':>13}",
             f"{'':<12}{'[msg]':>7}{'[msg]':>7}{'[msg]':>11}{'[1]':>12}{'':>14}{'[1]':>11}{'':>13}"]
    for name, b in blocks.items():
        tot = b["channel"]["total"]
        d = b["min_obstacle_distance"]
        dist = f"{d:>14.2f}" if d is not None and d != float("inf") else f"{'-':>14}"
        lines.append(f"{name:<12}{tot['sent']:>7}{tot['lost']:>7}{tot['delivered']:>11}{b['collisions']:>12}"
                     f"{dist}{b['fallbacks']:>11}{b['max_message_bytes']:>13}")
    return "\n".join(lines)


def _check_table_for(folder, sc):
    """Load (verify) the table ``folder`` and refuse a scenario it was not built for."""
    from reachmpc.reachset.tables import load_table, rebuild_command

    t = load_table(folder)
    if t.spec is None:
        raise TableError(f"{folder}: manifest has no spec (an older table); rebuild it: "
                         f"{rebuild_command(folder, t.manifest)}")
    t.spec.check_scenario(sc, folder)


def prepare_table(folder, sc, *, rebuild=False, quiet=False, use_any_valid=False):
    """The reach-set table for ``run`` and ``simulate`` (one code path, issue 14 item 4): reuse
    ``folder`` if it holds the default table (``precompute/default.toml``'s job) valid for ``sc``,
    build it if the folder is missing or empty or holds an outdated table ``run`` built, and refuse
    (never replace) a folder ``run`` did not build unless ``rebuild``
    (:func:`reachmpc.reachset.precompute.ensure_table`). With ``use_any_valid`` (``simulate``) a
    verified table of any config that fits ``sc`` is used as it is (one that does not fit is a
    one-line error naming the field, from :meth:`TableSpec.check_scenario`)."""
    from reachmpc.reachset.job_config import load_config
    from reachmpc.reachset.precompute import ensure_table

    folder = Path(folder)
    if use_any_valid and not rebuild and folder.is_dir() and any(folder.iterdir()):
        try:
            _check_table_for(folder, sc)
            print(f"using value and reach-set table {folder}")
            return folder
        except TableError:
            pass  # not a valid table: ensure_table rebuilds it if run built it, else refuses (left as it is)
    folder, reused = ensure_table(load_config(None), folder, progress=not quiet, rebuild=rebuild, scenario=sc)
    print(f"{'reusing' if reused else 'built'} value and reach-set table {folder}")
    return folder


def format_comparison(rows: dict) -> str:
    """``{controller: {TM, FM, CM, C, median_ms, p99_ms}}`` as a table; step-time ratio to lqmpc."""
    base = rows.get("lqmpc", {}).get("median_ms")
    lines = [f"{'controller':<12}{'TM':>10}{'FM':>10}{'CM':>8}{'C':>10}{'step med':>13}{'p99':>9}{'vs lqmpc':>10}",
             f"{'':<12}{'[m s^.5]':>10}{'[m s^.5]':>10}{'[s]':>8}{'[1]':>10}{'[ms]':>13}{'[ms]':>9}{'[x]':>10}"]
    for name, r in rows.items():
        ratio = f"{r['median_ms'] / base:>10.3f}" if base else f"{'-':>10}"
        lines.append(f"{name:<12}{r['TM']:>10.2f}{r['FM']:>10.2f}{r['CM']:>8.2f}{r['C']:>10.1f}"
                     f"{r['median_ms']:>13.3f}{r['p99_ms']:>9.3f}{ratio}")
    return "\n".join(lines)


def _figure_args(p):
    from reachmpc.sim.plotting import ANIMATION_FORMATS, FORMATS

    p.add_argument("--format", choices=FORMATS, default="png",
                   help="file format of the trajectory and time-series figures (default: png)")
    p.add_argument("--animate", nargs="?", const="gif", default=None, choices=ANIMATION_FORMATS,
                   help="also write an animation of each run (gif, the default, or mp4 with ffmpeg)")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="reachmpc",
        description="MPC for AUV formations: decentralised LQ MPC and HJB reach-set MPC.",
    )
    from reachmpc import __version__

    ap.add_argument("--version", action="version", version=f"reachmpc {__version__}")
    sub = ap.add_subparsers(dest="command", required=True)
    sc_p = sub.add_parser("scenarios", help="list the embedded scenarios (names usable as SCENARIO)")
    sc_p.set_defaults(func=cmd_scenarios)

    r = sub.add_parser("run", help="main job: default table, LQ MPC vs reach-set MPC on the side-by-side pair")
    r.add_argument("scenario", nargs="?", default=None, help="scenario TOML or embedded name (default: side_by_side)")
    r.add_argument("--out", default="results", help="output folder (default: results)")
    r.add_argument("--controllers", nargs="+", default=["lqmpc", "reachset"], choices=list(CONTROLLERS),
                   help="controllers to compare (default: lqmpc reachset)")
    r.add_argument("--table", default=DEFAULT_TABLE,
                   help=f"table folder, reused if valid for the default config (precompute/default.toml), "
                        f"built if missing (default: {DEFAULT_TABLE})")
    r.add_argument("--rebuild", action="store_true",
                   help="replace the --table folder even if run did not build it (default: refuse)")
    r.add_argument("--quiet", action="store_true", help="no progress bars")
    r.add_argument("--option", action="append", metavar="CONTROLLER.KEY=VALUE",
                   help="a constructor option of one of the controllers, repeatable (e.g. --option lqmpc.solver=osqp; "
                        "VALUE read as TOML, else as text)")
    _figure_args(r)
    r.set_defaults(func=cmd_run)

    w = sub.add_parser("warmup", help="compile the controllers' kernels into numba's cache (once per source)")
    w.add_argument("--table", default=None,
                   help="reach-set table to compile for (default: a tiny table of the default job, built in a "
                        "temporary folder: same kernels as the default table)")
    w.add_argument("--force", action="store_true", help="run the warm-up even if the cache is marked warm")
    w.set_defaults(func=cmd_warmup)

    s = sub.add_parser("simulate", help="simulate one scenario with one controller")
    s.add_argument("scenario", help="scenario TOML path or embedded name (side_by_side, triangle_obstacle, dropouts)")
    s.add_argument("--controller", default="lqmpc", help=f"one of {list(CONTROLLERS)} (default: lqmpc)")
    s.add_argument("--table", default=DEFAULT_TABLE,
                   help=f"table folder for reachset: used if it verifies and fits the scenario, built (the default "
                        f"table, as run does) if missing (default: {DEFAULT_TABLE})")
    s.add_argument("--out", required=True, help="output folder for metrics.json and trajectories.png")
    s.add_argument("--seed", type=int, default=None, help="override the scenario's random seed")
    s.add_argument("--option", action="append", metavar="KEY=VALUE",
                   help="a constructor option of the controller, repeatable (e.g. --option solver=osqp for "
                        "lqmpc, --option second_step=0 for reachset; VALUE read as TOML, else as text)")
    s.add_argument("--rebuild", action="store_true",
                   help="reachset: rebuild the default table into --table even if run did not build it")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    _figure_args(s)
    s.set_defaults(func=cmd_simulate)

    from reachmpc.reachset.precompute_cli import add_parser as add_precompute_parser

    add_precompute_parser(sub)
    from reachmpc.bridge.cli import add_parser as add_bridge_parser

    add_bridge_parser(sub)
    return ap


def configure_logging(quiet=False):
    """Show ``reachmpc.*`` INFO lines on stderr (WARNING only with ``--quiet``), through tqdm so
    progress bars are not broken; installed once."""
    import logging

    from tqdm import tqdm

    class Handler(logging.Handler):
        def emit(self, record):
            try:
                tqdm.write(self.format(record), file=sys.stderr)
            except Exception:  # noqa: BLE001 - logging must never break a run
                self.handleError(record)

    log = logging.getLogger("reachmpc")
    log.setLevel(logging.WARNING if quiet else logging.INFO)
    if not any(getattr(h, "_reachmpc_cli", False) for h in log.handlers):
        h = Handler()
        h._reachmpc_cli = True
        h.setFormatter(logging.Formatter("%(name)s: %(message)s"))
        log.addHandler(h)


def main(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    configure_logging(quiet=getattr(args, "quiet", False))
    from reachmpc.control.interface import ControllerInputError, ControllerOutputError
    from reachmpc.sim.simulate import ControllerError

    try:
        return args.func(args)
    except (ConfigError, TableError, ControllerError, ControllerInputError, ControllerOutputError) as exc:
        lines = str(exc).strip().splitlines() or [type(exc).__name__]
        print(f"reachmpc: error: {lines[0]}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("reachmpc: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `reachmpc scenarios | head`: the reader left, not an error of ours
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    sys.exit(main())
