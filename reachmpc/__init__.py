"""reachmpc: model predictive control of AUV formations.

Two controllers behind one interface (:class:`reachmpc.control.interface.Controller`): the seed's
decentralised LQ MPC (section 2.3) and the HJB reach-set MPC (section 2.4), on one vehicle model
(:mod:`reachmpc.vehicle.model`, seed eq. 2.1), one simulator and one acoustic channel.

Importing the package points numba's on-disk cache (``NUMBA_CACHE_DIR``) at a per-user cache
folder, ``$XDG_CACHE_HOME/reachmpc/numba/<source digest>`` (default ``~/.cache/reachmpc/numba/...``),
unless the user set ``NUMBA_CACHE_DIR``: compiled kernels never land in site-packages or the source
tree, a changed source file never leaves a stale kernel behind (:func:`_source_fingerprint`), and
the same source installed twice compiles once (:mod:`reachmpc.numba_cache`).
"""

import functools as _functools
import os as _os
import sys as _sys

__version__ = "0.1.0"


@_functools.lru_cache(maxsize=None)
def _source_fingerprint() -> str:
    """A digest of every module's path inside the package and content. numba's cache checks only
    the file of the function it compiled, not the files of the kernels that function calls
    (``kernels.fused_costs`` calls ``discretize``/``model`` twins in other modules): keying the
    cache folder by the whole package makes any edit recompile every kernel that may depend on it.
    By content, not modification time, so that the same source installed elsewhere (the wheel
    built from a checkout) shares the folder (:mod:`reachmpc.numba_cache`); about 2 ms (0.8 MB), once
    per process (run logs key their records by it too, :func:`reachmpc.sim.experiments.run_key`)."""
    import hashlib

    h = hashlib.sha256(__version__.encode())
    root = _os.path.dirname(_os.path.abspath(__file__))
    for d, dirs, files in _os.walk(root):
        dirs.sort()
        for f in sorted(files):
            if f.endswith(".py"):
                path = _os.path.join(d, f)
                with open(path, "rb") as fh:
                    body = fh.read()
                rel = _os.path.relpath(path, root).replace(_os.sep, "/")
                h.update(f"{rel}:{len(body)}:".encode() + hashlib.sha256(body).digest())
    return h.hexdigest()[:16]


def _numba_cache_dir() -> str:
    base = _os.environ.get("XDG_CACHE_HOME") or _os.path.join(_os.path.expanduser("~"), ".cache")
    return _os.path.join(base, "reachmpc", "numba", _source_fingerprint())


if not _os.environ.get("NUMBA_CACHE_DIR"):
    _os.environ["NUMBA_CACHE_DIR"] = _numba_cache_dir()
    if not _os.environ.get("NUMBA_CACHE_LOCATOR_CLASSES"):  # one cache per content (reachmpc.numba_cache)
        _os.environ["NUMBA_CACHE_LOCATOR_CLASSES"] = ("reachmpc.numba_cache.PackageLocator,UserProvidedCacheLocator,"
                                                      "InTreeCacheLocator,UserWideCacheLocator,IPythonCacheLocator,"
                                                      "ZipCacheLocator")
    if "numba" in _sys.modules:  # imported before us: have it read the variables again
        _sys.modules["numba"].core.config.reload_config()
