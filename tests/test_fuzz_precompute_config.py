"""Fuzz of the precompute TOML schema (issue 13, item 5): generated configs.

Properties: every generated config is either refused with one :class:`ConfigError` line that
names the edited field (``section.key``, or the scenario it points to), or accepted; an accepted
config sets up (:func:`make_setup`) or is refused the same way, and a few accepted ones are run
to the end (:func:`run_precompute`, tiny grids, at most a few chunks, under a watchdog): they
finish with a table that loads and nothing else left next to it (no temp file, no checkpoint), or
are refused by the cost guard, never raise anything else or hang.
"""

import math
import signal

import pytest
from hypothesis import given, strategies as st

from reachmpc.mission.config import ConfigError
from reachmpc.reachset.job_config import load_config
from reachmpc.reachset.precompute import make_setup, run_precompute
from reachmpc.reachset.tables import load_table

from fuzz_util import fuzz_settings, long_run, one_line

#: a tiny job (a 7 x 7 x 4 grid, 3 velocity cells, 2 x 2 candidates, one 2 s chunk): seconds to run
TINY = {
    "grid.e_along": [-6.0, 6.0, 7], "grid.e_cross": [-6.0, 6.0, 7], "grid.e_psi": 4,
    "solver.chunk_time": 2.0, "solver.max_time": 2.0,
    "reach.u0": [0.6, 1.4, 3], "reach.v0": [-0.1, 0.1, 3], "reach.r0": [-0.2, 0.2, 3],
    "reach.segments": 1, "reach.levels": 2, "reach.fine_tau_u": [0.0], "reach.fine_tau_r": [0.0],
    "reach.levelset_cells": [],
}
NAN, INF = math.nan, math.inf
BAD = [NAN, INF, -INF, -1.0, 0.0, 1e300, -1e-9, "x", "", True, None, [], [1.0], {"a": 1}, 2**63]
#: key -> values a person might write (valid ones mixed in; few grid shapes, so few JIT compiles)
KEYS = {
    "grid.e_along": [[-6.0, 6.0, 7], [-8.0, 8.0, 9], [6.0, -6.0, 7], [-6.0, 6.0, 2], [-6, 6, 7.5], [0, 1]],
    "grid.e_cross": [[-6.0, 6.0, 7], [-5.0, 5.0, 7], [-6.0, 6.0, 1]],
    "grid.e_psi": [4, 6, 3, 4.0, -4],
    "grid.e_bogus": [[0.0, 1.0, 3]],
    "solver.scheme": ["upwind1", "eno2", "eno3", "weno5", "weno9", "ENO2"],
    "solver.rk_order": [1, 2, 3, 4, 0, 2.0],
    "solver.cfl": [0.5, 0.75, 1.0, 1.5],
    "solver.dtype": ["float32", "float64", "float16", "double"],
    "solver.discount": [0.05, 0.1, 1.0, 1e-9, 1e9],
    "solver.omega_max": [0.0, 0.02, 0.1, 1e6],
    "solver.chunk_time": [1.0, 2.0, 0.5, 1e-9, 1e9],
    "solver.converge_tol": [1e-3, 1e-12, 10.0],
    "solver.max_time": [2.0, 4.0, 1.0, 1e12],
    "reach.u0": [[0.6, 1.4, 3], [1.4, 0.6, 3], [0.6, 1.4, 2], [0.6, 1.4]],
    "reach.v0": [[-0.1, 0.1, 3], [0.1, -0.1, 3]],
    "reach.r0": [[-0.2, 0.2, 3], [-0.2, 0.2, 1e9]],
    "reach.segments": [1, 2, 0, 5],
    "reach.levels": [2, 3, 1, 10],
    "reach.fine_tau_u": [[0.0], [-0.6, 0.6], [], [NAN]],
    "reach.fine_tau_r": [[0.0], [0.2], [INF]],
    "reach.substeps": [0, 2, -1],
    "reach.levelset_cells": [[], [[1.0, 0.0, 0.0]], [[1.0, 0.0]]],
    "reach.levelset_shape": [[9, 9, 9], [8, 9, 9], [9, 9]],
    "job.checkpoint_chunks": [1, 25, 0],
    "job.checkpoint_seconds": [30.0, 0.0, -1.0],
    "name": ["tiny", "", "a/b"],
    "scenario": ["side_by_side", "triangle_obstacle", "dropouts", "nope", "missing.toml", "/etc/passwd"],
    "problem": ["kinematic3", "full6", "kinematic9"],
    "solver.cfl ": [0.5],
    "bogus": [1],
    "base_dir": ["/tmp"],
}


def _field(key: str) -> str:
    return key.strip()


@st.composite
def configs(draw):
    """Overrides on top of :data:`TINY`: 1-3 edited keys, each a listed or a garbage value."""
    keys = draw(st.lists(st.sampled_from(sorted(KEYS)), min_size=1, max_size=3, unique=True))
    edits = {}
    for k in keys:
        edits[k] = draw(st.one_of(st.sampled_from(KEYS[k]), st.sampled_from(BAD)) if draw(st.integers(0, 3)) == 0
                        else st.sampled_from(KEYS[k]))
    return edits


class Hang(Exception):
    pass


def _alarm(signum, frame):
    raise Hang()


def _check_refusal(exc: ConfigError, edits: dict):
    msg = one_line(str(exc))
    # names a field the user edited (or the cost guard's 'solver', or the scenario it points to)
    fields = {_field(k) for k in edits} | {_field(k).split(".")[0] for k in edits}
    named = [f for f in fields if f in msg]
    if "scenario" in edits:
        named += [str(edits["scenario"])] if str(edits["scenario"]) in msg else []
    assert named or msg.startswith("solver: CFL step"), (msg, edits)


def _fuzz(n, n_run, tmp_path):
    counts = {"refused": 0, "accepted": 0, "setup_refused": 0, "ran": 0, "cost_refused": 0}

    @fuzz_settings(n)
    @given(configs())
    def check(edits):
        try:
            cfg = load_config(None, {**TINY, **edits})
        except ConfigError as exc:
            _check_refusal(exc, edits)
            counts["refused"] += 1
            return
        counts["accepted"] += 1
        try:
            make_setup(cfg)
        except ConfigError as exc:
            _check_refusal(exc, edits)
            counts["setup_refused"] += 1
            return
        if counts["ran"] + counts["cost_refused"] >= n_run:
            return
        out = tmp_path / f"t{counts['accepted']}"
        old = signal.signal(signal.SIGALRM, _alarm)
        signal.alarm(120)
        try:
            run_precompute(cfg, out, progress=False, log=lambda *a: None)
        except ConfigError as exc:
            _check_refusal(exc, edits)
            counts["cost_refused"] += 1
            return
        except Hang:
            pytest.fail(f"precompute hung (> 120 s) on {edits}")
        finally:
            signal.alarm(0)
            signal.signal(signal.SIGALRM, old)
        left = [p.name for p in out.parent.iterdir() if p.name.startswith(".") or "checkpoint" in p.name]
        assert not left, left  # no temp files or checkpoint left next to a finished table
        t = load_table(out)
        assert t.spec.shape == tuple(cfg.grid[a] if isinstance(cfg.grid[a], int) else cfg.grid[a][2]
                                     for a in t.spec.axis_names)
        counts["ran"] += 1

    check()
    print(f"\nprecompute config fuzz: {counts}")
    assert counts["refused"] > 0 and counts["accepted"] > 0 and counts["ran"] > 0


def test_precompute_config_fuzz(tmp_path):
    _fuzz(120, 2, tmp_path)


@pytest.mark.slow
def test_precompute_config_fuzz_long(tmp_path):
    _fuzz(long_run(2000), long_run(40), tmp_path)
