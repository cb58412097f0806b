"""Compile the controllers' numba kernels into the on-disk cache before a mission.

A cold cache (a first install, or any edit of the package: the cache folder is keyed by the
package's source, :mod:`reachmpc`; installs of the same source share it, :mod:`reachmpc.numba_cache`) makes the first mission compile every kernel it meets: about
30 s for the LQ MPC and 45 s for the reach-set MPC on the 2-core development box (AMD EPYC, no
GPU; measured 2026-12-24, side_by_side, 77.8 s for both in one process). The two controllers'
kernels are mostly disjoint, so :func:`warm_kernels` compiles them in two processes at once, each
by running the same code a mission runs (a few seconds of ``side_by_side`` and of a copy of
``triangle_obstacle`` whose obstacle is visible from the start), so the kernels are compiled for the
argument types a mission passes. Nothing is simulated that anyone reads: the point is the cache.

Each finished part leaves a marker in the cache folder (``NUMBA_CACHE_DIR``), so a warm cache is
warmed once; a part that fails is reported and the mission compiles in-process as before.

``reachmpc warmup`` (the CLI) and ``reachmpc run`` (on a cold cache, with both controllers) call
:func:`warm_kernels`. The test suite does not: before its xdist workers it cost 72 s and saved 54 s
(docs/design.md 10.15).
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PARTS = ("lqmpc", "reachset")

# A tiny table of the default precompute job (precompute/default.toml): the same value dtype and
# dimension as the default table, so the same kernel specialisations, on a grid that builds in
# seconds. Used only when warm_kernels is given no table.
TINY = {
    "grid.e_along": [-10.0, 10.0, 21], "grid.e_cross": [-10.0, 10.0, 21], "grid.e_psi": 8,
    "solver.chunk_time": 2.0, "solver.max_time": 4.0,
    "reach.u0": [0.4, 1.6, 3], "reach.v0": [-0.2, 0.2, 3], "reach.r0": [-0.4, 0.4, 3],
    "reach.levelset_cells": [], "reach.fine_tau_u": [-1.2, 0.0, 1.2], "reach.fine_tau_r": [-0.6, 0.0, 0.6],
}


def cache_dir() -> Path | None:
    """numba's cache folder for this source of the package (None when caching cannot work)."""
    d = os.environ.get("NUMBA_CACHE_DIR")
    if not d or os.environ.get("NUMBA_DISABLE_JIT", "0") not in ("", "0"):
        return None
    return Path(d)


def _marker(part: str) -> Path | None:
    d = cache_dir()
    return None if d is None else d / f"warm_{part}"


def is_warm(part: str) -> bool:
    """Whether ``part``'s kernels were compiled into the current cache folder."""
    m = _marker(part)
    return m is not None and m.is_file()


def _missions():
    """The warm-up missions: side_by_side and triangle_obstacle with the obstacle in view at once
    (both 4 s), as loaded scenarios."""
    import tomllib

    from reachmpc.mission.scenario import load_scenario, scenario_path

    pair = tomllib.loads(scenario_path("side_by_side").read_text())
    tri = tomllib.loads(scenario_path("triangle_obstacle").read_text())
    tri["obstacles"] = [{**ob, "appear_time": 0.0, "polygon": [[x - 58.0, y] for x, y in ob["polygon"]]}
                        for ob in tri["obstacles"]]
    return [load_scenario({**d, "duration": 4.0}) for d in (pair, tri)]


def warm_part(part: str, table: str | os.PathLike | None = None) -> None:
    """Run ``part``'s warm-up missions in this process (their kernels land in numba's cache).
    ``table``: the reach-set table (``reachset`` only; default: a tiny one, :data:`TINY`, built in
    a temporary folder)."""
    import warnings

    from reachmpc.control.registry import make_controllers
    from reachmpc.sim.simulate import simulate

    if part not in PARTS:
        raise ValueError(f"warm-up part: one of {PARTS}, got {part!r}")
    with warnings.catch_warnings(), tempfile.TemporaryDirectory(prefix="reachmpc-warmup-") as tmp:
        warnings.simplefilter("ignore")  # the tiny table's grid and turn rate: not read by anyone
        names, opts = ("lqmpc", "los"), {}
        if part == "reachset":
            if table is None:
                from reachmpc.reachset.job_config import load_config
                from reachmpc.reachset.precompute import run_precompute

                table = Path(tmp) / "tiny"
                run_precompute(load_config(None, TINY), table, progress=False, log=lambda *a: None)
            names, opts = ("reachset",), {"table": str(table)}
        for sc in _missions():
            for name in names:
                simulate(sc, make_controllers(name, sc, **opts))
    m = _marker(part)
    if m is not None:
        m.parent.mkdir(parents=True, exist_ok=True)
        m.write_text(f"{time.strftime('%Y-%m-%dT%H:%M:%S')}\n")


def warm_kernels(table: str | os.PathLike | None = None, *, parts=PARTS, log=print) -> list[str]:
    """Compile the kernels of each cold ``part`` (``lqmpc``: LQ MPC, line of sight, simulator;
    ``reachset``: the reach-set MPC on ``table``), one process per part, all at once. Returns the
    parts compiled now; a failing part is logged (its last lines) and left cold."""
    cold = [p for p in parts if not is_warm(p)]
    if not cold or cache_dir() is None:
        return []
    t0 = time.perf_counter()
    log(f"compiling the controllers' kernels into {cache_dir()} ({', '.join(cold)}; once per source of the "
        f"package, shared by its installs)")
    # the child must import this very copy of the package (numba's cache entries are per source
    # file): `python -m` would put the working directory first, and from a source checkout that
    # is the tree, not the installed copy this process runs
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    procs = {}
    for p in cold:
        argv = [p] + ([str(table)] if table and p == "reachset" else [])
        code = f"import sys; sys.path.insert(0, {here!r}); from reachmpc.warmup import main; sys.exit(main({argv!r}))"
        procs[p] = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE,
                                    stderr=subprocess.STDOUT, text=True)
    done = []
    for p, proc in procs.items():
        out, _ = proc.communicate()
        if proc.returncode == 0:
            done.append(p)
        else:
            tail = "\n  ".join(out.strip().splitlines()[-5:])
            log(f"warm-up of {p} failed (exit {proc.returncode}); its kernels compile at first use:\n  {tail}")
    log(f"compiled {', '.join(done) or 'nothing'} in {time.perf_counter() - t0:.1f} s")
    return done


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if not args or args[0] not in PARTS or len(args) > 2:
        print(f"usage: python -m reachmpc.warmup {{{','.join(PARTS)}}} [TABLE]", file=sys.stderr)
        return 2
    warm_part(args[0], args[1] if len(args) > 1 else None)
    return 0


if __name__ == "__main__":
    sys.exit(main())
