"""crowdsim's kernel cache: every kernel goes through ``@compiled``, whose disk cache goes stale with the package."""

from __future__ import annotations

import importlib
import importlib.util
import pkgutil
import sys

import pytest
from numba.core.registry import CPUDispatcher

import crowdsim
import crowdsim.compiled as compiled_module
from crowdsim.compiled import PackageFunctionCache, compiled, source_digest


def _package_kernels() -> list[CPUDispatcher]:
    found = []
    for info in pkgutil.walk_packages(crowdsim.__path__, "crowdsim."):
        module = importlib.import_module(info.name)
        for value in vars(module).values():
            if isinstance(value, CPUDispatcher) and value.py_func.__module__ == info.name:
                found.append(value)
    return found


def test_every_kernel_of_the_package_uses_the_package_cache():
    kernels = _package_kernels()
    assert len(kernels) > 40  # orca, batch, observation, placement, perception ...
    plain = [k.py_func.__qualname__ for k in kernels if not isinstance(k._cache, PackageFunctionCache)]
    assert not plain, f"kernels compiled without crowdsim.compiled (stale caches possible): {plain}"


def _load(path, name):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def test_a_change_elsewhere_in_the_package_makes_the_cache_stale(tmp_path, monkeypatch):
    source = tmp_path / "kernel_under_test.py"
    source.write_text(
        "from crowdsim.compiled import compiled\n\n@compiled\ndef twice(x):\n    return 2.0 * x\n"
    )
    monkeypatch.setattr(sys, "dont_write_bytecode", True)

    def hits_and_misses():
        module = _load(source, "kernel_under_test")  # a fresh dispatcher, as a new process would make
        assert module.twice(1.5) == 3.0
        stats = module.twice.stats
        return sum(stats.cache_hits.values()), sum(stats.cache_misses.values())

    assert hits_and_misses() == (0, 1)  # compiled and written
    assert hits_and_misses() == (1, 0)  # loaded from disk
    monkeypatch.setattr(compiled_module, "source_digest", lambda: "another version of the package")
    assert hits_and_misses() == (0, 1)  # the stored code belongs to other sources: compiled again
    assert hits_and_misses() == (1, 0)
    monkeypatch.setattr(compiled_module, "compile_settings", lambda: (1, "default"))
    assert hits_and_misses() == (0, 1)  # compiled under other thread settings: compiled again
    assert hits_and_misses() == (1, 0)


def test_the_digest_covers_every_source_file(tmp_path, monkeypatch):
    (tmp_path / "sub").mkdir()
    (tmp_path / "a.py").write_text("A = 1\n")
    (tmp_path / "sub" / "b.py").write_text("B = 1\n")
    monkeypatch.setattr(compiled_module, "PACKAGE_ROOT", tmp_path)
    source_digest.cache_clear()
    try:
        first = source_digest()
        (tmp_path / "sub" / "b.py").write_text("B = 2\n")
        source_digest.cache_clear()
        assert source_digest() != first
    finally:
        source_digest.cache_clear()


def test_cache_is_not_an_option():
    with pytest.raises(TypeError, match="always caches"):
        compiled(cache=False)(lambda x: x)


def test_without_numbas_cache_classes_kernels_still_compile_and_cache(monkeypatch):
    assert PackageFunctionCache is not None  # this numba has them
    monkeypatch.setattr(compiled_module, "PackageFunctionCache", None)
    compiled_module._warn_plain_cache.cache_clear()
    with pytest.warns(RuntimeWarning, match="cached by numba alone"):
        kernel = compiled(lambda x: x + 1.0)
    assert kernel(1.0) == 2.0
    compiled_module._warn_plain_cache.cache_clear()


_ONE_THREAD_BATCH = """
import numpy as np
from crowdsim import CrowdNavVectorEnv, ORCAPolicy
obs = CrowdNavVectorEnv(400).reset(seed=1000)[0]
ORCAPolicy().predict(obs)  # 2400 agents: the batch kernel, parallel code, compiled on one thread
"""
_ENV_STEP = """
import numpy as np
from crowdsim import CrowdNavEnv
env = CrowdNavEnv()
env.reset(seed=1001)
env.step(np.array([1.0, 0.0]))
print("stepped")
"""


@pytest.mark.slow
def test_kernels_cached_under_another_thread_count_are_not_loaded(tmp_path):
    """The crash this guards against, end to end in fresh processes sharing one cache folder: a parallel
    kernel cached by a NUMBA_NUM_THREADS=1 process, linked into the env's step by a two-thread process, used
    to segfault the next two-thread process."""
    import os
    import subprocess

    def run(code, threads):
        env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path), "NUMBA_NUM_THREADS": str(threads)}
        return subprocess.run(
            [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600
        )

    assert run(_ONE_THREAD_BATCH, 1).returncode == 0
    for _ in range(2):
        done = run(_ENV_STEP, 2)
        assert done.returncode == 0 and "stepped" in done.stdout, done.stderr[-2000:]


def test_importing_crowdsim_registers_numbas_threading_layer():
    """Cached kernels that link in a parallel kernel refer to the threading layer's symbols; a fresh process
    must have them registered before its first kernel is loaded (else: LLVM's "Symbol not found:
    allocate_sched", or a segfault, in a single env's first step)."""
    import subprocess

    code = "import crowdsim, numba.np.ufunc.parallel as p; print(p._is_initialized)"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and done.stdout.strip() == "True", done.stderr[-2000:]


_TORCH_AFTER_CROWDSIM = """
import crowdsim, torch
torch.set_num_threads(2)
torch.ones(4096).mul(2).sum()  # a threaded op: torch's OpenMP runtime is in use
mapped = {line.split()[-1] for line in open("/proc/self/maps") if "libgomp" in line}
print(sorted(mapped))
"""


@pytest.mark.skipif(
    compiled_module.torch_openmp_runtime() is None, reason="no torch wheel with its own libgomp"
)
def test_torch_imported_after_crowdsim_keeps_its_own_openmp_runtime():
    """numba loads the system's libgomp.so.1; a torch imported afterwards must still get the one it ships (with
    the system's, its two-thread work ran 2.5-3x slower: ``benchmarks/bench_import_order.py``)."""
    import subprocess

    done = subprocess.run(
        [sys.executable, "-c", _TORCH_AFTER_CROWDSIM], capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert str(compiled_module.torch_openmp_runtime().resolve()) in done.stdout


def test_no_torch_no_openmp_preload(monkeypatch):
    monkeypatch.setattr(importlib.util, "find_spec", lambda name: None)
    assert compiled_module.torch_openmp_runtime() is None


_MISSES = """
import sys
from crowdsim.precompile import WORKLOADS
from tests.test_compiled import _package_kernels
WORKLOADS[sys.argv[1]]()
kernels = _package_kernels()
print(sum(sum(k.stats.cache_misses.values()) for k in kernels), sum(sum(k.stats.cache_hits.values()) for k in kernels))
"""


def test_precompile_caches_what_its_workloads_call_for_later_processes(tmp_path):
    import os
    import subprocess
    from pathlib import Path

    from crowdsim.precompile import WORKLOADS, precompile

    with pytest.raises(ValueError, match="unknown workload"):
        precompile(names=["no such workload"])
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}  # a cold cache of its own
    name = "ORCA solver"
    assert name in WORKLOADS
    subprocess.run(
        [sys.executable, "-m", "crowdsim.precompile", "--workload", name], env=env, cwd=root, check=True
    )
    result = subprocess.run(
        [sys.executable, "-c", _MISSES, name], env=env, cwd=root, check=True, capture_output=True, text=True
    )
    misses, hits = map(int, result.stdout.split()[-2:])
    assert misses == 0 and hits > 0  # every kernel it called came from the cache
    cold = subprocess.run(
        [sys.executable, "-c", _MISSES, name],
        env={**env, "NUMBA_CACHE_DIR": str(tmp_path / "cold")},
        cwd=root, check=True, capture_output=True, text=True,
    )  # fmt: skip
    assert int(cold.stdout.split()[-2]) > 0  # the check sees compilations where there was no cache
