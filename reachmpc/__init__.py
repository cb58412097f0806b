"""reachmpc: model predictive control of AUV formations.

Two controllers behind one interface (:class:`reachmpc.control.interface.Controller`): the seed's
decentralised LQ MPC (section 2.3) and the HJB reach-set MPC (section 2.4), on one vehicle model
(:mod:`reachmpc.vehicle.model`, seed eq. 2.1), one simulator and one acoustic channel.

Importing the package points numba's on-disk cache (``NUMBA_CACHE_DIR``) at a per-user cache
folder, ``$XDG_CACHE_HOME/reachmpc/numba`` (default ``~/.cache/reachmpc/numba``), unless the user
set ``NUMBA_CACHE_DIR``: compiled kernels never land in site-packages or the source tree.
"""

import os as _os

__version__ = "0.1.0"


def _numba_cache_dir() -> str:
    base = _os.environ.get("XDG_CACHE_HOME") or _os.path.join(_os.path.expanduser("~"), ".cache")
    return _os.path.join(base, "reachmpc", "numba")


if not _os.environ.get("NUMBA_CACHE_DIR"):
    _os.environ["NUMBA_CACHE_DIR"] = _numba_cache_dir()
