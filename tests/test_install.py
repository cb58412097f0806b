"""The install (issue 13, item 4): numba's cache goes to a user cache folder, never next to the code."""

import os
import subprocess
import sys
from pathlib import Path

import reachmpc

PKG = Path(reachmpc.__file__).resolve().parent

KERNEL = ("import numpy as np, reachmpc, numba\n"
          "from reachmpc.reachset.kernels import interp_table\n"
          "V = np.arange(12.0).reshape(3, 4)\n"
          "interp_table(V, np.zeros(2), np.ones(2), np.array([False, True]), np.array([[0.5, 1.5]]))\n"
          "print(numba.config.CACHE_DIR)\n")


def _run(env):
    full = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "XDG_CACHE_HOME")}
    full.update(env, PYTHONPATH=str(PKG.parent))
    r = subprocess.run([sys.executable, "-c", KERNEL], env=full, capture_output=True, text=True, timeout=300,
                       cwd="/")
    assert r.returncode == 0, r.stderr
    return r.stdout.strip().splitlines()[-1]


def _nb_files(root):
    return sorted(p for p in Path(root).rglob("*") if p.suffix in (".nbi", ".nbc"))


def test_numba_cache_goes_to_the_user_cache(tmp_path):
    before = _nb_files(PKG)
    cache = _run({"XDG_CACHE_HOME": str(tmp_path / "xdg")})
    assert Path(cache).parent == tmp_path / "xdg" / "reachmpc" / "numba"  # .../<source digest>
    assert _nb_files(cache), "the cached kernels are in the user cache"
    assert _nb_files(PKG) == before, "nothing new next to the package"


def test_numba_cache_dir_set_by_the_user_is_kept(tmp_path):
    cache = _run({"NUMBA_CACHE_DIR": str(tmp_path / "mine"), "XDG_CACHE_HOME": str(tmp_path / "xdg")})
    assert Path(cache) == tmp_path / "mine" and _nb_files(tmp_path / "mine")
    assert not (tmp_path / "xdg").exists()
