"""Shared settings of the fuzz tests (issue 13, item 5): bounded, derandomised hypothesis runs.

The default run uses each test's small ``n``; the ``slow``-marked long runs use their share of
10,000 generated inputs in all, scaled by ``REACHMPC_FUZZ_SCALE`` (e.g. ``0.1`` for a quicker
long run, ``10`` for a longer one)::

    REACHMPC_FUZZ_SCALE=1 python -m pytest -m slow tests/test_fuzz_*.py
"""

import os

from hypothesis import HealthCheck, settings


def long_run(n: int) -> int:
    """``n`` scaled by ``REACHMPC_FUZZ_SCALE`` (default 1), at least 1."""
    return max(1, int(round(n * float(os.environ.get("REACHMPC_FUZZ_SCALE", "1")))))


def fuzz_settings(n: int):
    """``n`` examples, reproducible (derandomised, no example database), no deadline."""
    return settings(max_examples=n, deadline=None, derandomize=True, database=None,
                    suppress_health_check=list(HealthCheck))


def one_line(msg: str) -> str:
    """Assert ``msg`` is one non-empty line without a traceback; return it."""
    assert msg and "\n" not in msg and "Traceback" not in msg, repr(msg)
    return msg
