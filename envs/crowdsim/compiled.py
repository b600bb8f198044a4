"""How crowdsim's numba kernels are compiled: ``@compiled``, numba's ``njit`` cached on disk, with a cache
that goes stale whenever any source file of the package changes, or numba's thread settings do.

numba invalidates a cached function when *its own* source file changes, but not when a function it calls
from another file does (numba issue #6845): the cache keeps the old callee's machine code linked in. After a
``git pull`` or an edit that touches ``crowdsim/orca/agent.py`` but not ``crowdsim/batch.py``, the batch's
step would keep running the old ORCA code -- a wrong answer without a word, or a segfault when the layout of
an array the two share has changed (both seen here). So every kernel's cache stamp is numba's own (its
file's hash) *and* a digest of every ``.py`` file of the package: any change recompiles the package's
kernels once, in the first process that calls them, and later processes load them again.

The stamp also holds the thread count the process started with (``NUMBA_NUM_THREADS``) and the threading
layer asked for: a parallel kernel cached by a ``NUMBA_NUM_THREADS=1`` process, then linked into a kernel by a
two-thread process, crashed the next two-thread process that loaded that kernel (seen here; numba keys its
cache by neither). A process started with other settings recompiles instead. ``numba.set_num_threads`` at
run time changes nothing here.

Importing this module registers numba's threading layer (``numba.get_num_threads()`` does it). A kernel that
links in a parallel one (the batch step holds the humans' threaded ORCA kernel as a branch) refers to the
layer's symbols; numba registers them when it compiles a parallel kernel, not when it loads one from the
cache, so a process that compiled such a caller against a cached parallel kernel before anything had
registered them stopped with ``LLVM ERROR: Symbol not found: allocate_sched`` or a segfault (seen here: a
single env's first step, whose small batch never asks numba for its threads). Registering starts no thread.

Registering the layer loads numba's OpenMP runtime, the system's ``libgomp.so.1``. torch's Linux wheels bring
a ``libgomp.so.1`` of their own, and the dynamic linker, finding that name loaded already, hands torch the
system's copy instead: a process that imported crowdsim before torch ran torch's two-thread work 2.5-3x slower
(a flow fit, 9.8 s against 3.2 s). So this module first loads torch's copy, where torch is installed and not
imported yet, without importing torch: each library then runs on its own runtime, as when torch comes first.

The cache files stay where numba puts them (``__pycache__`` beside the sources, ``$NUMBA_CACHE_DIR``, or the
user-wide cache when the package folder is read-only), with numba's names.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import importlib.util
import sys
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numba
from numba import njit

PACKAGE_ROOT = Path(__file__).resolve().parent


def torch_openmp_runtime() -> Path | None:
    """The OpenMP runtime an installed torch wheel brings (``torch/lib/libgomp*.so*``), found without importing
    torch; None where there is none (no torch, another platform, or a torch that uses the system's)."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        spec = importlib.util.find_spec("torch")
    except (ImportError, ValueError):
        return None
    if spec is None:
        return None
    for folder in spec.submodule_search_locations or []:
        found = sorted(Path(folder, "lib").glob("libgomp*.so*"))
        if found:
            return found[0]
    return None


def _load_torch_openmp_first() -> None:
    """Load torch's OpenMP runtime before numba loads the system's, so that a torch imported later gets its own
    (see the module's docstring). A runtime that cannot be loaded is left to torch, as before."""
    if "torch" in sys.modules:
        return  # its runtime is loaded already
    runtime = torch_openmp_runtime()
    if runtime is None:
        return
    try:
        ctypes.CDLL(str(runtime), mode=ctypes.RTLD_GLOBAL)  # global, as torch's own import loads it
    except OSError as error:
        warnings.warn(
            f"could not load torch's OpenMP runtime {runtime} ({error}): importing torch after crowdsim may make "
            "torch's threaded work slower; import torch first",
            RuntimeWarning,
            stacklevel=2,
        )


_load_torch_openmp_first()
numba.get_num_threads()  # registers the threading layer's symbols before any kernel is loaded (see above)


@functools.cache
def source_digest() -> str:
    """SHA-256 over the relative path and bytes of every ``.py`` file of the package (read once a process)."""
    digest = hashlib.sha256()
    for path in sorted(PACKAGE_ROOT.rglob("*.py")):
        digest.update(path.relative_to(PACKAGE_ROOT).as_posix().encode() + b"\0")
        digest.update(path.read_bytes() + b"\0")
    return digest.hexdigest()


def compile_settings() -> tuple[int, str]:
    """The numba settings that compiled code depends on beyond its sources: the thread count the process
    started with (``NUMBA_NUM_THREADS``) and the threading layer asked for. A parallel kernel compiled and
    cached under one thread count segfaults here when a process started with another loads a kernel that
    calls it (numba keys its cache by neither)."""
    return numba.config.NUMBA_NUM_THREADS, str(numba.config.THREADING_LAYER)


class _PackageStamp:
    """A numba cache locator's source stamp extended by :func:`source_digest` and :func:`compile_settings`."""

    def get_source_stamp(self) -> tuple[Any, str, tuple[int, str]]:
        return super().get_source_stamp(), source_digest(), compile_settings()


def _package_function_cache() -> type | None:
    """numba's on-disk function cache with the package's stamp, or None where this numba lacks the classes it
    extends (``numba.core.caching``'s cache implementation and locators: stable for years, but not public)."""
    try:
        from numba.core.caching import CompileResultCacheImpl, FunctionCache

        locators = [
            type(cls.__name__, (_PackageStamp, cls), {}) for cls in CompileResultCacheImpl._locator_classes
        ]
    except (ImportError, AttributeError, TypeError):
        return None
    impl = type("_PackageCacheImpl", (CompileResultCacheImpl,), {"_locator_classes": locators})
    doc = "numba's on-disk function cache, stale when any file of the package or numba's thread settings change."
    return type("PackageFunctionCache", (FunctionCache,), {"_impl_class": impl, "__doc__": doc})


#: None where numba's cache internals are not there (then kernels are cached by numba alone, with a warning)
PackageFunctionCache = _package_function_cache()


def compiled(function: Callable | None = None, /, **options: Any):
    """``numba.njit(**options)`` with the package's disk cache; ``@compiled`` or ``@compiled(inline="always")``.

    Arithmetic options are the caller's (numba's defaults unless given): never ``fastmath``, which would
    reorder arithmetic and break the bit-for-bit agreements the tests hold.
    """
    if function is None:
        return functools.partial(compiled, **options)
    if "cache" in options:
        raise TypeError("compiled() always caches on disk; do not pass cache=")
    if PackageFunctionCache is None:
        _warn_plain_cache()
        return njit(cache=True, **options)(function)
    dispatcher = njit(**options)(function)
    dispatcher._cache = PackageFunctionCache(dispatcher.py_func)  # what njit(cache=True) does, our stamp
    return dispatcher


@functools.cache
def _warn_plain_cache() -> None:
    warnings.warn(
        f"numba {numba.__version__} lacks the cache classes crowdsim.compiled extends: kernels are cached by numba "
        "alone, which can keep a stale copy of a changed file's kernel inside another file's; delete crowdsim's "
        "__pycache__ folders after changing or upgrading the package",
        RuntimeWarning,
        stacklevel=3,
    )
