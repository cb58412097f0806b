"""``reachmpc precompute`` on the command line: argument parser, entry point, summary text.

The job itself is :func:`reachmpc.reachset.precompute.run_precompute` (seed sec. 2.4, eqs. 2.7-2.8);
the TOML schema :mod:`reachmpc.reachset.job_config`.
"""

from __future__ import annotations

import sys

from reachmpc.reachset.job_config import load_config, parse_override
from reachmpc.reachset.precompute import Interrupted, run_precompute


def format_summary(s: dict, out) -> str:
    w = s["wall_s"]
    return "\n".join([
        f"wrote {out}",
        f"  grid        {'x'.join(map(str, s['grid_shape']))} = {s['grid_points']:,} points",
        f"  solve       {s['chunks']} chunks, {s['steps']} steps (dt {s['dt']:.4g} s), "
        f"residual {s['residual']:.3g} ({'converged' if s['converged'] else 'NOT converged'})",
        f"  time        reach {w['reach']:.1f} s, value {w['value_this_run']:.1f} s, "
        f"tables+levelset {w['tables_and_levelset']:.1f} s, total {w['total_this_run']:.1f} s",
        f"  peak memory {s['peak_rss_mb']:.0f} MB (ru_maxrss)",
    ])


def cmd_precompute(args) -> int:
    """CLI entry (``reachmpc precompute``)."""
    sets = list(args.set or []) + ([f"job.devices={args.devices}"] if args.devices else [])
    overrides = [parse_override(t) for t in sets]
    cfg = load_config(args.config, overrides)
    cmd = f"reachmpc precompute {args.config} --out {args.out}" + "".join(f" --set {t}" for t in (args.set or []))
    try:
        summary = run_precompute(cfg, args.out, resume=args.resume, max_chunks=args.max_chunks,
                                 progress=not args.quiet, command=cmd, force=args.force)
    except Interrupted as exc:
        print(f"reachmpc: {exc}; continue with --resume", file=sys.stderr)
        return 3
    print(format_summary(summary, args.out))
    return 0


def add_parser(sub):
    """Register ``precompute`` on the CLI's subparsers."""
    p = sub.add_parser(
        "precompute",
        help="offline tables for the reach-set MPC: value function (HJB) and one-step reach sets",
        description="Solve the slot-frame HJB value function and the one-step reach sets of the NAUV "
                    "(seed sec. 2.4) and write a verified table folder (tables/README.md).",
    )
    p.add_argument("config", help="precompute TOML path, or the name of a shipped config: default, fine, full6, "
                                  "yaw4, formation_n2, ... (reachmpc/precompute_configs/, precompute/ in a clone)")
    p.add_argument("--out", required=True, help="table folder to write, e.g. tables/default (replaced atomically)")
    p.add_argument("--resume", action="store_true",
                   help="continue from OUT.checkpoint.npz of an interrupted run (bit-identical result)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a config value (TOML syntax), e.g. --set grid.e_psi=24 "
                        "--set 'grid.e_along=[-10,10,21]'; repeatable")
    p.add_argument("--max-chunks", type=int, default=None, metavar="N",
                   help="stop after N solver chunks of this run, right after a checkpoint (exit 3; for testing --resume)")
    p.add_argument("--force", action="store_true",
                   help="run even if the estimated step count or wall time is beyond the limit")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--devices", type=int, default=None, metavar="N",
                   help="split the HJB solve over N JAX devices (same as --set job.devices=N; docs/design.md 8.6)")
    p.set_defaults(func=cmd_precompute)
    return p
