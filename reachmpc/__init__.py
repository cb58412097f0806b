"""reachmpc: model predictive control of AUV formations.

Two controllers behind one interface (:class:`reachmpc.control.interface.Controller`): the seed's
decentralised LQ MPC (section 2.3) and the HJB reach-set MPC (section 2.4), on one vehicle model
(:mod:`reachmpc.vehicle.model`, seed eq. 2.1), one simulator and one acoustic channel.

Importing the package points numba's on-disk cache (``NUMBA_CACHE_DIR``) at a per-user cache
folder, ``$XDG_CACHE_HOME/reachmpc/numba/<source digest>`` (default ``~/.cache/reachmpc/numba/...``),
unless the user set ``NUMBA_CACHE_DIR``: compiled kernels never land in site-packages or the source
tree, and a changed source file never leaves a stale kernel behind (:func:`_source_fingerprint`).
"""

import os as _os

__version__ = "0.1.0"


def _source_fingerprint() -> str:
    """A digest of every module's path, size and modification time. numba's cache checks only the
    file of the function it compiled, not the files of the kernels that function calls
    (``kernels.fused_costs`` calls ``discretize``/``model`` twins in other modules): keying the
    cache folder by the whole package makes any edit recompile every kernel that may depend on it."""
    import hashlib

    h = hashlib.sha256(__version__.encode())
    root = _os.path.dirname(_os.path.abspath(__file__))
    for d, _, files in sorted(_os.walk(root)):
        for f in sorted(files):
            if f.endswith(".py"):
                st = _os.stat(_os.path.join(d, f))
                h.update(f"{_os.path.relpath(_os.path.join(d, f), root)}:{st.st_size}:{st.st_mtime_ns};".encode())
    return h.hexdigest()[:16]


def _numba_cache_dir() -> str:
    base = _os.environ.get("XDG_CACHE_HOME") or _os.path.join(_os.path.expanduser("~"), ".cache")
    return _os.path.join(base, "reachmpc", "numba", _source_fingerprint())


if not _os.environ.get("NUMBA_CACHE_DIR"):
    _os.environ["NUMBA_CACHE_DIR"] = _numba_cache_dir()
