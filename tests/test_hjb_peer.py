"""Cross-check against hj_reachability's Air3d (skipped when the peer is not installed)."""

import os
import sys

import numpy as np
import pytest

hj = pytest.importorskip("hj_reachability")
sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))
import hjb_vs_hj_reachability as bench  # noqa: E402


def test_air3d_matches_hj_reachability():
    shape = (25, 20, 24)
    ours, info = bench.run_reachmpc(shape, "local_lf", repeats=0)
    peer, pinfo = bench.run_peer(shape, repeats=0)
    assert info["steps"] == pinfo["steps"]  # identical (tight = loose here) CFL bounds
    d = np.abs(ours - peer)
    assert d.mean() < 1e-3 and d.max() < 0.05
    assert abs(np.mean(ours <= 0) - np.mean(peer <= 0)) < 0.005
