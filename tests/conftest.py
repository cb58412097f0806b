import os

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.hookimpl(tryfirst=True)
def pytest_sessionstart(session):
    """With xdist workers (``-n 2``), compile the controllers' numba kernels once, two processes at
    once, before the workers start (:func:`reachmpc.warmup.warm_kernels`): on a cold cache each
    worker would otherwise compile the same kernels itself (about 75 s each on the 2-core box).
    Skipped on a warm cache, in the workers themselves, and with ``REACHMPC_TEST_WARMUP=0``."""
    cfg = session.config
    if (hasattr(cfg, "workerinput") or not getattr(cfg.option, "numprocesses", None)
            or os.environ.get("REACHMPC_TEST_WARMUP", "1") == "0"):
        return
    from reachmpc.warmup import warm_kernels

    tr = cfg.pluginmanager.get_plugin("terminalreporter")
    warm_kernels(log=(lambda msg: tr.write_line(f"conftest: {msg}")) if tr else (lambda msg: None))
