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



def test_the_same_source_installed_twice_compiles_once(tmp_path):
    """Two copies of the package with the same content (an editable checkout and the wheel built from
    it) share numba's cache folder (reachmpc.numba_cache): a kernel compiled from one loads from the
    cache in the other; an edited copy gets a folder of its own."""
    import shutil

    from reachmpc.reachset import kernels

    code = ("import numpy as np, numba, reachmpc\n"
            "from reachmpc.reachset import kernels\n"
            "V = np.arange(12.0).reshape(3, 4)\n"
            "kernels._interp(V.reshape(-1), np.array([3, 4]), np.zeros(2), np.ones(2), np.array([False, True]),\n"
            "                np.array([[0.5, 1.5]]), np.zeros(1), np.zeros(1))\n"
            "print(numba.config.CACHE_DIR, sum(kernels._interp.stats.cache_hits.values()),\n"
            "      sum(kernels._interp.stats.cache_misses.values()))\n")
    assert hasattr(kernels._interp, "stats")
    copies = []
    for name in ("a", "b", "edited"):
        shutil.copytree(PKG, tmp_path / name / "reachmpc", copy_function=shutil.copy,  # fresh mtimes
                        ignore=shutil.ignore_patterns("__pycache__"))
        copies.append(tmp_path / name)
    with open(copies[2] / "reachmpc" / "vehicle" / "model.py", "a") as fh:
        fh.write("\n# edited\n")
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "XDG_CACHE_HOME",
                                                             "NUMBA_CACHE_LOCATOR_CLASSES")}
    env["XDG_CACHE_HOME"] = str(tmp_path / "xdg")
    out = []
    for root in copies:
        r = subprocess.run([sys.executable, "-c", code], env={**env, "PYTHONPATH": str(root)}, capture_output=True,
                           text=True, timeout=300, cwd="/")
        assert r.returncode == 0, r.stderr
        folder, hits, misses = r.stdout.split()
        out.append((folder, int(hits), int(misses)))
    (fa, ha, ma), (fb, hb, mb), (fe, he, me) = out
    assert (ha, ma) == (0, 1), "the first copy compiles"
    assert fb == fa and (hb, mb) == (1, 0), "the second copy, same content: loaded from the first's cache"
    assert fe != fa and (he, me) == (0, 1), "an edited copy: its own folder, compiled afresh"
