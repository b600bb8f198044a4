"""How crowdsim's numba kernels are compiled: ``@compiled``, numba's ``njit`` cached on disk, with a cache
that goes stale whenever any source file of the package changes.

numba invalidates a cached function when *its own* source file changes, but not when a function it calls
from another file does (numba issue #6845): the cache keeps the old callee's machine code linked in. After a
``git pull`` or an edit that touches ``crowdsim/orca/agent.py`` but not ``crowdsim/batch.py``, the batch's
step would keep running the old ORCA code -- a wrong answer without a word, or a segfault when the layout of
an array the two share has changed (both seen here). So every kernel's cache stamp is numba's own (its
file's hash) *and* a digest of every ``.py`` file of the package: any change recompiles the package's
kernels once, in the first process that calls them, and later processes load them again.

The cache files stay where numba puts them (``__pycache__`` beside the sources, ``$NUMBA_CACHE_DIR``, or the
user-wide cache when the package folder is read-only), with numba's names.
"""

from __future__ import annotations

import functools
import hashlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

from numba import njit
from numba.core.caching import CompileResultCacheImpl, FunctionCache

PACKAGE_ROOT = Path(__file__).resolve().parent


@functools.cache
def source_digest() -> str:
    """SHA-256 over the relative path and bytes of every ``.py`` file of the package (read once a process)."""
    digest = hashlib.sha256()
    for path in sorted(PACKAGE_ROOT.rglob("*.py")):
        digest.update(path.relative_to(PACKAGE_ROOT).as_posix().encode() + b"\0")
        digest.update(path.read_bytes() + b"\0")
    return digest.hexdigest()


class _PackageStamp:
    """A numba cache locator's source stamp extended by :func:`source_digest`."""

    def get_source_stamp(self) -> tuple[Any, str]:
        return super().get_source_stamp(), source_digest()


class _PackageCacheImpl(CompileResultCacheImpl):
    # numba's locators, in numba's order, each with the package's stamp
    _locator_classes = [
        type(cls.__name__, (_PackageStamp, cls), {}) for cls in CompileResultCacheImpl._locator_classes
    ]


class PackageFunctionCache(FunctionCache):
    """numba's on-disk function cache, stale when the function's file or any other file of the package changes."""

    _impl_class = _PackageCacheImpl


def compiled(function: Callable | None = None, /, **options: Any):
    """``numba.njit(**options)`` with the package's disk cache; ``@compiled`` or ``@compiled(inline="always")``.

    Arithmetic options are the caller's (numba's defaults unless given): never ``fastmath``, which would
    reorder arithmetic and break the bit-for-bit agreements the tests hold.
    """
    if function is None:
        return functools.partial(compiled, **options)
    if "cache" in options:
        raise TypeError("compiled() always caches on disk; do not pass cache=")
    dispatcher = njit(**options)(function)
    dispatcher._cache = PackageFunctionCache(dispatcher.py_func)  # what njit(cache=True) does, our stamp
    return dispatcher
