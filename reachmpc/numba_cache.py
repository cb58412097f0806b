"""numba's on-disk cache for reachmpc's kernels, keyed by the package's content, not its path.

numba files a cached kernel under a folder named by a hash of its source file's directory, so the
same source installed twice (a checkout used editable and the wheel built from it, or two virtual
environments) compiles every kernel twice: 55 s of ``reachmpc warmup`` on the 2-core dev box.
:class:`PackageLocator` files reachmpc's kernels by their module path inside the package
(``<cache>/reachmpc.reachset/...``) under the folder :mod:`reachmpc` picks, which is named by a
digest of the package's source (:func:`reachmpc._source_fingerprint`): one cache per content,
wherever it is installed. numba still checks each entry against its source file's own content
hash (its default stamp), so an entry is used only for the very source it was compiled from.

``reachmpc`` names this class in ``NUMBA_CACHE_LOCATOR_CLASSES`` (numba >= 0.68 reads it; older
numba ignores it and keeps its own path-keyed folders) unless the user set that variable; files
outside the package fall through to numba's own locators, in numba's order. numba imports this
module when it first caches a kernel.
"""

from __future__ import annotations

import os

from numba.core.caching import UserProvidedCacheLocator

_ROOT = os.path.dirname(os.path.abspath(__file__))

def _module_dir(py_file: str) -> str | None:
    """``py_file``'s folder relative to the package root, or None outside the package."""
    d = os.path.dirname(os.path.abspath(py_file))
    rel = os.path.relpath(d, _ROOT)
    return None if rel == os.pardir or rel.startswith(os.pardir + os.sep) else rel


class PackageLocator(UserProvidedCacheLocator):
    """``NUMBA_CACHE_DIR/<package folder as a dotted name>`` for the package's own source files."""

    @classmethod
    def get_suitable_cache_subpath(cls, py_file):
        rel = _module_dir(py_file)
        return "reachmpc" if rel == os.curdir else "reachmpc." + rel.replace(os.sep, ".")

    @classmethod
    def from_function(cls, py_func, py_file):
        if _module_dir(py_file) is None:
            return None  # another package's kernel: numba's own locators
        return super().from_function(py_func, py_file)
