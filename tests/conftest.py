"""Test configuration: float64 on (importing ripjax does it), shared fixtures, and what
keeps the suite fast and small.

Compilation, not computation, is most of the suite's time, and live executables most of
its memory. So:

- two pytest-xdist workers (``addopts`` in pyproject.toml: ``-n 2 --dist loadfile``), each
  running whole test files: XLA compiles on one thread, so two processes use the two cores
  (measured on the idle 2-core machine: 15:13 serial, 8:35 with two workers). Each worker
  imports this file, and all of them use the one cache folder below;
- one JAX persistent compilation cache for the whole session, in a fresh temporary folder
  (a run starts cold: nothing from an earlier run or from ``~/.cache`` is reused), made
  by the process that imports this file first (pytest's controller, or a serial run) and
  handed to the xdist workers through ``RIPJAX_TEST_CACHE``. The command-line tests'
  subprocesses get it through ``JAX_COMPILATION_CACHE_DIR`` and ``RIPJAX_CACHE_DIR``
  (``ripjax tune``'s own cache), so a program compiled once is loaded, not compiled again,
  by every other process and after every cache clearing. The folder is part of JAX's key
  (its compile options name paths inside it), so one folder per worker would share
  nothing; every process that imports ripjax writes entries atomically
  (``ripjax.compile_cache.atomic_entries``), so two processes never see each other's
  half-written entry (JAX's own locking, with a size limit, lists the whole folder at each
  write). Measured
  on the 2 cores (2026-12-15): 11:17 with a folder per worker, 10:11 with one, in two
  profiled runs; ``.ci/run`` then took 11:36-12:02 with one, as noisy as the difference;
- ``jax.clear_caches()`` after every test module: the executables of a module are freed
  (another module that needs one loads it from the cache above), the device runner's
  (``ripjax.parallel``) with them, and the C heap's free
  pages are handed back to the system (``malloc_trim``), so that the memory of one module's
  compilations does not stay with the process for the rest of the session;
- at most 2 glibc malloc arenas per process (``MALLOC_ARENA_MAX=2`` for the xdist workers
  and every subprocess, ``mallopt`` for this process). XLA compiles on a pool of threads,
  and glibc gives each thread that finds the heap busy an arena of its own (up to 8 per
  core), whose free pages stay scattered between live blocks. Measured on the 2 cores
  (2026-12-22), ``tests/test_tuning_grad.py`` serially: peak RSS 1 068 and 1 112 MB with
  glibc's default, 895 and 895 MB with 2 arenas, in 65.8 / 65.1 vs 68.2 / 64.3 s
  (interleaved runs); one arena: 884 MB but slower.
"""

import ctypes
import ctypes.util
import gc
import os
import shutil
import tempfile

import jax
import numpy as np
import pytest

import ripjax

_OWNER = "RIPJAX_TEST_CACHE" not in os.environ  # the controller (or a serial run), not an xdist worker
if _OWNER:
    os.environ["RIPJAX_TEST_CACHE"] = tempfile.mkdtemp(prefix="ripjax-test-jax-cache-")
_CACHE = os.environ["RIPJAX_TEST_CACHE"]
os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE  # subprocesses
os.environ["RIPJAX_CACHE_DIR"] = _CACHE  # ripjax tune's enable_compilation_cache
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.2"
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)


def pytest_sessionfinish(session, exitstatus):
    if _OWNER:
        shutil.rmtree(_CACHE, ignore_errors=True)


os.environ.setdefault("MALLOC_ARENA_MAX", "2")  # read by glibc at start: the workers and subprocesses
try:
    _LIBC = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    _malloc_trim = _LIBC.malloc_trim
except (OSError, AttributeError):  # not glibc
    _LIBC = _malloc_trim = None
if _LIBC is not None and hasattr(_LIBC, "mallopt") and os.environ["MALLOC_ARENA_MAX"].isdigit():
    _LIBC.mallopt(-8, int(os.environ["MALLOC_ARENA_MAX"]))  # M_ARENA_MAX, for this process (started without it)


@pytest.fixture(autouse=True, scope="module")
def _free_executables_after_each_module():
    yield
    from ripjax import parallel, programs

    programs.clear()  # the stored-jit functions' executables, like the device runner's, outlive jax.clear_caches()
    for d in (parallel._COMPILED, parallel._BLOBS, parallel._SIZES):  # the device runner's executables outlive jax.clear_caches()
        d.clear()
    jax.clear_caches()
    gc.collect()
    if _malloc_trim is not None:
        _malloc_trim(0)


@pytest.fixture(params=sorted(ripjax.PRESETS))
def any_preset(request):
    return ripjax.preset(request.param)


@pytest.fixture
def qube2():
    """Quanser's published QUBE-Servo 2 (``qube2-courseware``): the plant the numbers of
    docs/controllers.md were measured on. The identified default ``qube2`` has its own
    tests (tests/test_identify.py)."""
    return ripjax.preset("qube2-courseware")


@pytest.fixture
def conservative(qube2):
    """qube2 without friction (used with torque input u = 0: no motor either)."""
    return qube2._replace(b_a=0.0, b_p=0.0)


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


@pytest.fixture
def rotpen():
    return ripjax.preset("rotpen")
