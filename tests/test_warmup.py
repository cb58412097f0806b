"""The kernel warm-up (reachmpc.warmup): markers in the cache folder, a warm cache spawns nothing,
a failing part is reported and left cold, the CLI refuses a missing table."""

import os
import subprocess
import sys

import pytest

from reachmpc import warmup


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "numba"))
    monkeypatch.delenv("NUMBA_DISABLE_JIT", raising=False)
    return tmp_path / "numba"


def test_a_warm_cache_spawns_nothing(cache, monkeypatch):
    assert not warmup.is_warm("lqmpc") and not warmup.is_warm("reachset")
    cache.mkdir()
    for p in warmup.PARTS:
        (cache / f"warm_{p}").write_text("x")
    monkeypatch.setattr(subprocess, "Popen", lambda *a, **k: pytest.fail("spawned a warm-up on a warm cache"))
    assert warmup.warm_kernels() == []
    assert all(warmup.is_warm(p) for p in warmup.PARTS)


def test_a_failing_part_is_reported_and_stays_cold(cache, tmp_path):
    logs = []
    bad = tmp_path / "no_table_here"
    assert warmup.warm_kernels(bad, parts=("reachset",), log=logs.append) == []
    assert not warmup.is_warm("reachset")
    text = "\n".join(logs)
    assert "warm-up of reachset failed" in text and "compile at first use" in text


def test_no_cache_folder_means_nothing_to_warm(monkeypatch):
    monkeypatch.setenv("NUMBA_DISABLE_JIT", "1")
    assert warmup.cache_dir() is None and warmup.warm_kernels() == []


def test_cli_refuses_a_folder_without_a_table(cache, tmp_path):
    r = subprocess.run([sys.executable, "-m", "reachmpc.cli", "warmup", "--table", str(tmp_path)],
                       capture_output=True, text=True, env={**os.environ})
    assert r.returncode != 0
    assert "no table there" in r.stderr and "reachmpc precompute default" in r.stderr
    assert "Traceback" not in r.stderr


def test_unknown_part_is_refused():
    with pytest.raises(ValueError, match="warm-up part"):
        warmup.warm_part("osqp")


def test_the_child_imports_this_copy_of_the_package_not_one_in_the_working_directory(cache, tmp_path, monkeypatch):
    """numba's cache entries are per source file: a warm-up child that imported another copy (a
    source tree in the working directory, beside an installed package) would warm the wrong one."""
    decoy = tmp_path / "cwd" / "reachmpc"
    decoy.mkdir(parents=True)
    (decoy / "__init__.py").write_text("")
    (decoy / "warmup.py").write_text("import sys\ndef main(argv):\n    print('decoy package')\n    return 3\n")
    monkeypatch.chdir(tmp_path / "cwd")
    logs = []
    assert warmup.warm_kernels(tmp_path / "no_table_here", parts=("reachset",), log=logs.append) == []
    text = "\n".join(logs)
    assert "decoy package" not in text and "exit 3" not in text
    assert "warm-up of reachset failed (exit 1)" in text
