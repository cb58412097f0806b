import os
import shutil
import tempfile

os.environ.setdefault("MPLBACKEND", "Agg")

# One XLA compilation cache for the whole test session (the xdist workers and every subprocess a
# test starts inherit it): the same HJB programs are compiled by many modules (each builds its own
# small table, tests/small_table.py) and by the CLI and notebook subprocesses; with the cache the
# first compile of each program is the only one. A fresh folder per session (removed at its end),
# so no run reuses programs compiled by older code; a user's own JAX_COMPILATION_CACHE_DIR is kept.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="reachmpc-tests-xla-")
    os.environ["REACHMPC_TESTS_OWN_XLA_CACHE"] = os.environ["JAX_COMPILATION_CACHE_DIR"]
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")


def pytest_unconfigure(config):
    own = os.environ.get("REACHMPC_TESTS_OWN_XLA_CACHE")
    if own and not hasattr(config, "workerinput"):  # the controller (or a run without xdist)
        shutil.rmtree(own, ignore_errors=True)
