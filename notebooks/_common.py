"""Shared helpers of the notebooks in this folder (not part of the ``reachmpc`` package).

* ``QUICK``: ``REACHMPC_NB_QUICK=1`` (set by ``tests/test_notebooks.py``) shrinks every notebook to
  CI size (seconds); without it the notebooks run the fuller settings (minutes).
* :func:`build_table`: a reduced reach-set MPC precompute (seed eqs. 2.7-2.8), cached by
  configuration and by the source of ``reachmpc`` so that notebooks 02-04 share one table.
  The cache lives in ``$REACHMPC_NB_TABLES`` (the test points it to a temporary folder) or else in
  the system temporary folder, never in the repository.
* :func:`format_table_2_1`: the seed's Table 2.1 layout with several controllers side by side.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

QUICK = os.environ.get("REACHMPC_NB_QUICK", "") not in ("", "0")
ROOT = Path(__file__).resolve().parents[1]
DEFAULT_CONFIG = ROOT / "precompute" / "default.toml"

#: Reduced precompute for CI: 1 m / 22.5 deg slot-frame grid on [-15, 15] m, a coarse velocity
#: grid for the reach sets and one small level-set comparison. About 5 s on 2 CPU cores.
QUICK_TABLE = {
    "grid.e_along": [-15.0, 15.0, 31], "grid.e_cross": [-15.0, 15.0, 31], "grid.e_psi": 16,
    "solver.max_time": 120.0,
    "reach.u0": [0.2, 1.8, 5], "reach.v0": [-0.2, 0.2, 3], "reach.r0": [-0.4, 0.4, 5],
    "reach.levelset_cells": [[1.0, 0.0, 0.0]], "reach.levelset_shape": [21, 21, 21],
    "job.checkpoint_chunks": 1000,
}
#: The fuller setting: ``precompute/default.toml`` as shipped (81 x 81 x 48, about 20-30 s).
FULL_TABLE: dict = {}


def table_overrides(quick: bool = QUICK) -> dict:
    return dict(QUICK_TABLE if quick else FULL_TABLE)


def _source_digest() -> str:
    """Digest of the reachmpc sources and the base config: a code change invalidates the cache."""
    h = hashlib.sha256()
    pkg = ROOT / "reachmpc"
    for p in sorted(pkg.rglob("*.py")) + sorted(pkg.rglob("*.toml")) + [DEFAULT_CONFIG]:
        h.update(str(p.relative_to(ROOT)).encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def cache_dir() -> Path:
    d = os.environ.get("REACHMPC_NB_TABLES")
    return Path(d) if d else Path(tempfile.gettempdir()) / "reachmpc-notebook-tables"


def build_table(overrides: dict | None = None, config=DEFAULT_CONFIG, log=print) -> Path:
    """Folder of a finished table for ``config`` + ``overrides`` (built on first use, then cached).

    Uses the documented batch job, ``run_precompute(load_config(config, overrides), out, ...)``.
    Built under a private name and renamed into place, so two kernels never see half a table.
    """
    from reachmpc.reachset.precompute import load_config, run_precompute
    from reachmpc.reachset.tables import TableError, verify_table

    overrides = table_overrides() if overrides is None else dict(overrides)
    cfg_key = hashlib.sha256(json.dumps([str(config), overrides], sort_keys=True).encode()).hexdigest()[:12]
    key = f"{cfg_key}-{_source_digest()[:12]}"
    root = cache_dir()
    root.mkdir(parents=True, exist_ok=True)
    out = root / f"table-{key}"
    for old in root.glob(f"table-{cfg_key}-*"):  # same config, older reachmpc sources
        if old != out:
            shutil.rmtree(old, ignore_errors=True)
    if out.is_dir():
        try:
            verify_table(out)
            log(f"using cached table {out}")
            return out
        except TableError:
            shutil.rmtree(out, ignore_errors=True)
    tmp = root / f".build-{key}-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    t0 = time.perf_counter()
    run_precompute(load_config(config, overrides), tmp, progress=False, log=log)
    try:
        os.rename(tmp, out)
    except OSError:  # another kernel finished the same table first
        shutil.rmtree(tmp, ignore_errors=True)
    log(f"precompute finished in {time.perf_counter() - t0:.1f} s -> {out}")
    return out


# ----------------------------------------------------------------------------------- Table 2.1
def format_table_2_1(results: dict, seed_table=None, nominal=None) -> str:
    """Text table in the seed's layout: rows (communication mode, controller), blocks of TM FM CM C
    per noise level. ``results`` maps a controller name to :func:`reachmpc.sim.experiments.run_cells`
    output (``{label: CellResult}``); the seed's values (``seed_table``) are printed in parentheses under each row."""
    from reachmpc.sim.experiments import METRICS, NOISES, ROW_TITLES

    width = 9
    head = f"{'':44}" + "".join(f"{f'mean={m:g} var={v:g}':^{4 * width}}" for m, v in NOISES)
    sub = f"{'':44}" + "".join("".join(f"{k:>{width}}" for k in METRICS) for _ in NOISES)
    lines = [head, sub]
    by = {name: {(v.cell.row, tuple(v.cell.noise)): v for v in res.values()} for name, res in results.items()}
    rows = [r for r in ("none", "ideal", "delay", "delay-nopred")
            if any((r, nz) in b for b in by.values() for nz in NOISES)]
    for row in rows:
        for name, b in by.items():
            s = f"{ROW_TITLES[row] + ' | ' + name:44}"
            for nz in NOISES:
                m = b.get((row, nz))
                s += "".join(f"{m.mean(k):>{width}.1f}" if m else f"{'-':>{width}}" for k in METRICS)
            lines.append(s)
        if seed_table and row in seed_table:
            s = f"{ROW_TITLES[row] + ' | seed (LQ MPC)':44}"
            for nz in NOISES:
                v = seed_table[row].get(nz)
                s += "".join(f"{'(' + format(x, '.1f') + ')':>{width}}" for x in v) if v else " " * 4 * width
            lines.append(s)
    for name, b in by.items():
        nom = b.get(("ideal", (0.0, 0.0)))
        if nom:
            txt = ", ".join(f"{k} = {nom.mean(k):.1f}" for k in METRICS)
            if nominal:
                txt += "   (seed: " + ", ".join(f"{k} = {x:g}" for k, x in zip(METRICS, nominal)) + ")"
            lines.append(f"no noise, no delay | {name}: {txt}")
    return "\n".join(lines)


def mean_metric(results: dict, row: str, noise, key: str = "C") -> float:
    """Mean of ``key`` over the seeds of the cell (``row``, ``noise``); NaN if it was not run."""
    from reachmpc.sim.experiments import find_cell

    v = find_cell(results, row, noise)
    return float("nan") if v is None else v.mean(key)
