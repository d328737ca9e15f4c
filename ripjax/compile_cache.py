"""JAX's persistent compilation cache for ripjax: where it lives, how it is keyed, on/off.

A command's cold start is mostly XLA compilation (seconds per program on a CPU; see
``docs/results/bench_latency.md``). JAX can keep compiled executables on disk
(``jax_compilation_cache_dir``); a later process that compiles the same program (same
HLO, compile options, backend and jaxlib: JAX's own key) loads it instead.

Where: ``$RIPJAX_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/ripjax/jax``, else
``~/.cache/ripjax/jax``; inside it one folder per
``jax-<version>_jaxlib-<version>_ripjax-<version>_<backend>``, so that an upgrade starts a
clean folder (and old ones can be deleted whole) rather than mixing entries.
``RIPJAX_CACHE_DIR=off`` (or ``0``, ``none``, ``false``) turns the cache off.

The backend tag is read without starting a JAX backend (``JAX_PLATFORMS`` if set, else
``cuda``/``rocm`` when a JAX GPU plugin is installed, else ``cpu``): callers may still set
``XLA_FLAGS`` (devices per host) afterwards. JAX's own key includes the platform, so a
wrong tag can only put entries in a shared folder, never load a wrong executable.

Processes sharing the folder. Without a size limit JAX writes and reads entries unlocked,
so two commands started at once can meet a half-written entry (a warning, then a
recompilation). So :func:`enable` sets a limit too large to evict anything
(:data:`NO_EVICTION`, 1 TiB) where ``filelock`` is installed (a dependency of ripjax):
JAX then reads and writes every entry under the folder's file lock. Entries written
without a limit (by an older ripjax, or JAX alone) get the access-time file that the
limited cache expects beside each entry first. A limit the user set
(``JAX_COMPILATION_CACHE_MAX_SIZE``, ``jax_compilation_cache_max_size``) is kept.

The cache is never needed for correctness: if the folder cannot be created,
:func:`enable` warns once on stderr and the process compiles as usual. Standard library
only at import; JAX is imported inside :func:`enable`.
"""

from __future__ import annotations

import os
import sys
from importlib import metadata, util
from pathlib import Path

__all__ = ["ENV", "OFF_VALUES", "NO_EVICTION", "base_dir", "cache_dir", "enable", "backend_tag"]

ENV = "RIPJAX_CACHE_DIR"
OFF_VALUES = ("off", "0", "none", "false", "no")
NO_EVICTION = 1 << 40  # bytes: a size limit that turns JAX's entry locking on and evicts nothing


def base_dir() -> Path | None:
    """The cache's root (``None``: turned off by ``RIPJAX_CACHE_DIR=off``)."""
    v = os.environ.get(ENV)
    if v is not None and v.strip().lower() in OFF_VALUES:
        return None
    if v:
        return Path(v).expanduser()
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "ripjax" / "jax"


def _version(dist: str, fallback: str = "unknown") -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return fallback


def backend_tag() -> str:
    """The platform JAX will run on, without initializing a backend (see the module docstring)."""
    plats = os.environ.get("JAX_PLATFORMS", "").strip().lower()
    if plats:
        return plats.split(",")[0]
    for plugin, tag in (("jax-cuda13-plugin", "cuda"), ("jax-cuda12-plugin", "cuda"), ("jax-rocm7-plugin", "rocm")):
        if _version(plugin, "") != "":
            return tag
    return "cpu"


def cache_dir() -> Path | None:
    """This installation's folder under :func:`base_dir` (``None`` when the cache is off)."""
    root = base_dir()
    if root is None:
        return None
    key = (  # ripjax from a source tree that is not installed: "src" (JAX's key still covers the programs)
        f"jax-{_version('jax')}_jaxlib-{_version('jaxlib')}_ripjax-{_version('ripjax', 'src')}"
        f"_{backend_tag()}"
    )
    return root / key


def enable(path: str | Path | None = None) -> Path | None:
    """Turn on the persistent cache for every program, however quick to compile.

    ``path``: the folder to use as is (no keying); default :func:`cache_dir`. Returns the
    folder used, or ``None`` when the cache is off or its folder cannot be created
    (one warning on stderr; compilation then works as without a cache).
    """
    folder = cache_dir() if path is None else Path(path)
    if folder is None:
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        print(f"ripjax: warning: compilation cache off ({ENV}={folder}: {e.strerror or e})", file=sys.stderr)
        return None
    import jax

    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    if jax.config.jax_compilation_cache_max_size == -1 and util.find_spec("filelock") is not None:
        if _stamp_unlocked_entries(folder):
            jax.config.update("jax_compilation_cache_max_size", NO_EVICTION)  # entries read and written under a lock
    return folder


def _stamp_unlocked_entries(folder: Path) -> bool:
    """Give every entry that a process without a size limit wrote (``KEY-cache`` alone) the
    access-time file (``KEY-atime``) that JAX's size-limited cache reads beside each entry
    (without it, every later write warns and is not cached). ``False`` where the folder
    could not be fixed: the cache then stays unlocked."""
    import time

    import filelock

    try:
        with filelock.FileLock(folder / ".lockfile", timeout=10):
            stamp = time.time_ns().to_bytes(8, "little")
            for entry in folder.glob("*-cache"):
                atime = entry.with_name(entry.name[: -len("-cache")] + "-atime")
                if not atime.exists():
                    atime.write_bytes(stamp)
    except (OSError, filelock.Timeout):
        return False
    return True
