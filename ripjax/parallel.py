"""Batches of rollouts spread over all local devices (on CPU: one XLA device per core).

Why. On CPU a rollout step is a few dozen small kernels, which XLA's intra-op threads
split at more cost in synchronisation than they bring; one *host device* per core, each
with its own slice of the batch, keeps every core busy with no synchronisation inside the
time loop (throughput: ``docs/speed.md``, "Measurements by module").

- :func:`set_host_device_count` sets ``XLA_FLAGS=--xla_force_host_platform_device_count=N``
  (``N`` = the usable cores by default): call it **before importing jax**, or at least
  before the first JAX computation (importing :mod:`ripjax` does not create the backend);
- :class:`DeviceMap` (and :func:`device_map`) is the one device runner (the sweeps, the
  tuners' fitness and gradient, :func:`sharded_rollout_batch`);
- :func:`sharded_rollout_batch` takes the arguments of :func:`ripjax.rollout_batch`.

Each sample gets the same PRNG key (``fold_in(key, b)``) as in :func:`~ripjax.rollout_batch`,
so per-sample results are the same up to round-off (only where one side runs as vector
code and the other as scalar code may a fused multiply-add round differently, ~1e-16).
On CPU the compilation asks LLVM for 512-bit vectors (``vector_width``); ignored on other
backends and where the CPU lacks the wider registers.
"""

from __future__ import annotations

import os
import re
import warnings
from concurrent.futures import ThreadPoolExecutor
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, SingleDeviceSharding

from . import programs
from .controllers.base import Controller
from .params import PlantParams
from .batch import ALIGN, AxesKey, prepare_batch
from .engine import RolloutConfig, RolloutResult, simulate
from .sensors import Sensor
from .xla_flags import backend_started

__all__ = ["set_host_device_count", "usable_cores", "sharded_rollout_batch", "device_mesh", "compiled_text", "DeviceMap",
           "device_map", "layout", "plan"]

_FLAG = "--xla_force_host_platform_device_count"
_AXIS = "batch"


def usable_cores() -> int:
    """CPU cores this process may run on (its affinity mask), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not Linux
        return max(1, os.cpu_count() or 1)


def set_host_device_count(n: int | None = None) -> int | None:
    """Ask XLA for ``n`` CPU devices (default: one per usable core) via ``XLA_FLAGS``.

    Must run before JAX creates its CPU backend (``jax.devices()`` or a first array does;
    importing ``jax`` or :mod:`ripjax` does not). Returns the device count that will be in
    effect, or ``None`` (with a warning) when the backend already exists. An existing
    ``--xla_force_host_platform_device_count`` is replaced when ``n`` is given and kept
    when it is not; other XLA flags are left untouched.
    """
    if backend_started():
        warnings.warn(
            "set_host_device_count: JAX's backend is already initialized; "
            f"{_FLAG} can no longer take effect (call it before importing jax)",
            stacklevel=2,
        )
        return None
    flags = os.environ.get("XLA_FLAGS", "")
    m = re.search(rf"{_FLAG}=(\d+)", flags)
    if m and n is None:
        return int(m.group(1))
    n = usable_cores() if n is None else int(n)
    if n < 1:
        raise ValueError(f"set_host_device_count: n must be >= 1, got {n}")
    flags = re.sub(rf"\s*{_FLAG}=\S*", "", flags).strip()
    os.environ["XLA_FLAGS"] = f"{flags} {_FLAG}={n}".strip()
    return n


# ---- the device runner -------------------------------------------------------------------

BLOCK = 4096  # most samples a device simulates at once (a block's working set stays in the core's L2)
_COMPILED: dict = {}
_BLOBS: dict = {}  # per program of _COMPILED: its executable as bytes (ripjax.programs.to_bytes), loaded for other devices
_SIZES: dict = {}  # the per-device sizes compiled for each program family (all but the batch size)
_POOL: list = []


def device_mesh(devices=None) -> Mesh:
    """A 1-D mesh named ``"batch"`` over ``devices`` (default: all local devices)."""
    devices = jax.local_devices() if devices is None else list(devices)
    return Mesh(np.array(devices), (_AXIS,))


def plan(b: int, n_dev: int, block: int = BLOCK, lanes: int = ALIGN) -> tuple[int, int]:
    """``(per_device, blocks_per_device)`` for ``b`` samples on ``n_dev`` devices: each
    device's share rounded up to a multiple of ``lanes``, in equal blocks of at most
    ``block`` samples (rounded up to a multiple of ``lanes``)."""
    per = -(-max(1, b) // n_dev)
    n_blk = -(-per // max(lanes, -(-block // lanes) * lanes))
    return -(-(-(-per // n_blk)) // lanes) * lanes * n_blk, n_blk


def layout(b: int, n_dev: int, block: int = BLOCK, lanes: int = ALIGN) -> tuple[int, int, int]:
    """``(devices, per_device, blocks_per_device)`` a :class:`DeviceMap` uses for ``b``
    samples and ``n_dev`` devices: at most one device per ``lanes`` samples, :func:`plan`."""
    n = max(1, min(n_dev, -(-b // lanes)))
    return (n, *plan(b, n, block, lanes))


def _program(fn, n_blk: int):
    """The one-device program: ``fn(sample, shared)`` vmapped over a block, ``lax.map`` over
    the device's ``n_blk`` blocks (batched leaves shaped ``(n_blk, block, ...)``)."""

    def program(batched, shared):
        return jax.lax.map(lambda blk: jax.vmap(fn, in_axes=(0, None))(blk, shared), batched)

    return program


def _pool(n: int) -> ThreadPoolExecutor:
    """The process's device threads (at least ``n``): one host thread per device, so that the
    devices run concurrently even where the CPU client executes a computation in the calling thread."""
    if not _POOL or _POOL[0]._max_workers < n:
        _POOL[:] = [ThreadPoolExecutor(max_workers=n, thread_name_prefix="ripjax-device")]
    return _POOL[0]


def _in_device_threads(fn, items):
    """``fn`` over ``items`` in the device threads (an iterator of the results, in order),
    or at once in this thread where it is :func:`ripjax.programs.prepare`'s background
    thread (whose compilation must not queue behind the caller's in the device threads)."""
    if programs.in_background():
        return iter([fn(x) for x in items])
    return _pool(len(items)).map(fn, items)


def _load(blob: bytes, device):
    """The program of ``blob`` (:func:`ripjax.programs.to_bytes`) loaded for ``device``, or
    ``None`` (the caller then compiles for ``device``). An XLA CPU executable is bound to its
    device, but its machine code is not: the same binary on every device, hence bitwise the
    same results, without a compilation per device."""
    return programs.from_bytes(blob, device)


def _traced(tree) -> bool:
    return any(isinstance(v, jax.core.Tracer) for v in jax.tree_util.tree_leaves(tree))


class Pending:
    """A :class:`DeviceMap` call in flight: :meth:`result` waits and returns the outputs (NumPy)
    with the batch axis in front, devices concatenated in order, padding removed."""

    def __init__(self, futures, b: int):
        self.futures, self.b = futures, b

    def result(self):
        host = [jax.tree_util.tree_map(lambda v: np.asarray(v).reshape((v.shape[0] * v.shape[1],) + v.shape[2:]), f.result())
                for f in self.futures]  # fmt: skip
        return jax.tree_util.tree_map(lambda *v: np.concatenate(v)[: self.b], *host)

    def cancel(self):
        for f in self.futures:
            f.cancel()


class DeviceMap:
    r"""``fn(sample, shared)`` over the leading axis of a batch, spread over ``devices``.

    The one device runner of ripjax (:func:`sharded_rollout_batch`, the sweeps, the tuners).
    A batch of ``b`` samples is padded (repeating the last) to ``n_dev * per_device``
    (:func:`plan`); device ``d`` takes samples ``d per_device + [0, per_device)`` in
    ``lax.map`` blocks, from one host thread per device. Every device runs **the same
    single-device program**, compiled for the first device and loaded for the others from
    its bytes, which go to the program store (:mod:`ripjax.programs`; a ``fn`` and ``key``
    without a canonical form are traced, only their compilation cached). Not an SPMD
    program (``shard_map``, ``pmap``): that rounds differently (``docs/speed.md``). With
    ``per_device`` a multiple of ``lanes``, a sample's result is bitwise the same on 1, 2
    or 4 devices and in a batch of any size; so a one-block batch runs on a program already
    compiled for up to 4 times its per-device size, padded (a tuner's rescoring of its best
    candidate reuses the population's program). At most ``lanes`` samples: the first device.

    ``example``: a batch of the shapes that :meth:`start` will get (compiles now, cached
    in the process under ``key``, default ``fn``: pass a hashable description where ``fn``
    is a fresh closure; the store's key holds both); ``shared``: unbatched inputs, put on every device once.
    ``vector_width``: preferred SIMD width in bits of CPU code (``None``: XLA's default).
    """

    def __init__(self, fn, example, shared=(), *, devices=None, block: int = BLOCK, lanes: int = ALIGN,
                 vector_width: int | None = 512, key=None):  # fmt: skip
        leaves = jax.tree_util.tree_leaves(example)
        self.b = int(np.shape(leaves[0])[0])
        devs = tuple(jax.local_devices() if devices is None else devices)
        n, self.per, self.n_blk = layout(self.b, len(devs), block, lanes)
        self.devs = devs[:n]
        self.shared = [jax.device_put(shared, d) for d in self.devs]
        opts = {"xla_cpu_prefer_vector_width": int(vector_width)} if vector_width and devs[0].platform == "cpu" else None
        sig = jax.tree_util.tree_structure((example, shared)), tuple(
            (np.shape(v)[1:], str(jnp.result_type(v)), getattr(v, "weak_type", False)) for v in jax.tree_util.tree_leaves(example)
        ) + tuple((np.shape(v), str(v.dtype), getattr(v, "weak_type", False)) for v in jax.tree_util.tree_leaves(self.shared[0]))  # fmt: skip
        family = (fn if key is None else key, self.n_blk, sig, opts and opts["xla_cpu_prefer_vector_width"])
        if self.n_blk == 1:  # a program compiled for a larger one-block batch serves (padded)
            bigger = [p for p in list(_SIZES.get(family, ())) if self.per < p <= 4 * self.per
                      and all(((family, p), d) in _COMPILED for d in self.devs)]  # fmt: skip
            if bigger:
                self.per = min(bigger)
        ck = (family, self.per)
        _SIZES.setdefault(family, set()).add(self.per)
        missing = [i for i, d in enumerate(self.devs) if (ck, d) not in _COMPILED]
        if missing:  # the same program for each device that has none yet: compiled once, then loaded for the others
            args = self._split(example)  # the example's parts, placed: only lowering needs them
            todo = [(self.devs[i], args[i], self.shared[i]) for i in missing]
            prog = _program(fn, self.n_blk)

            def lower(d, a, s):
                return jax.jit(prog, in_shardings=SingleDeviceSharding(d), out_shardings=SingleDeviceSharding(d)).lower(a, s)

            def compile_all(todo):  # lowered here, compiled concurrently in the device threads (XLA compiles without the GIL)
                low = [lower(*t) for t in todo]
                running = _in_device_threads(lambda lo: programs.compile_program(lo, opts), low)
                programs.start_prepared()  # the programs a caller queued for later compile meanwhile (GIL free)
                out = list(running)
                for (d, _, _), (c, _) in zip(todo, out):
                    _COMPILED[(ck, d)] = c
                return out

            def load_all(todo, blob):  # the same binary for each device, loaded concurrently in the device threads
                # (docs/speed.md): neither lowered nor compiled again; the devices it could not be loaded for
                loaded = list(_in_device_threads(lambda t: _load(blob, t[0]), todo)) if blob and todo else [None] * len(todo)
                for (d, _, _), c in zip(todo, loaded):
                    if c is not None:
                        _COMPILED[(ck, d)] = c
                return [t for t, c in zip(todo, loaded) if c is None]

            blob, stored = _BLOBS.get(ck), None
            if blob is None and not any((ck, d) in _COMPILED for d in devs):  # not in this process: the program store's
                stored = programs.digest(("DeviceMap", fn, key, family[1:], self.per), todo[0][0])
                blob = programs.load(stored)
            left = load_all(todo, blob)
            if left and not any((ck, d) in _COMPILED for d in devs):  # not stored (or an entry that does not load)
                blob = compile_all(left[:1])[0][1]
                programs.save(stored, blob)
                left = load_all(left[1:], blob)
            if blob is not None:
                _BLOBS[ck] = blob
            if left:  # where loading is not possible: compiled (or loaded from its own cache entry) per device
                compile_all(left)
            # bookkeeping on snapshots (list() of a dict is one step for the GIL): a DeviceMap can be
            # built in the background thread of ripjax.programs.prepare while another is built here
            for k in list(_COMPILED)[: max(0, len(_COMPILED) - 64)]:
                _COMPILED.pop(k, None)
            live = {k for k, _ in list(_COMPILED)}
            for k in [k for k in list(_BLOBS) if k not in live]:
                _BLOBS.pop(k, None)
        self.compiled = [_COMPILED[(ck, d)] for d in self.devs]

    def _split(self, batched):
        """The batch padded to the plan, cut per device into blocks, each part on its device."""
        n, bp = len(self.devs), len(self.devs) * self.per
        idx = np.minimum(np.arange(bp), self.b - 1).reshape(n, self.n_blk, -1)
        return [jax.device_put(jax.tree_util.tree_map(lambda v: v[idx[d]], batched), dev)
                for d, dev in enumerate(self.devs)]  # fmt: skip

    def start(self, batched) -> Pending:
        """Start the program on every device (asynchronously) for ``batched`` (``b`` samples)."""
        pool = _pool(len(self.devs))
        return Pending([pool.submit(c, a, s) for c, a, s in zip(self.compiled, self._split(batched), self.shared)],
                       self.b)  # fmt: skip

    def text(self) -> str:
        """The optimized HLO (text) of the program (the first device's)."""
        return self.compiled[0].as_text()


def device_map(fn, batched, shared=(), **kw):
    """``fn(sample, shared)`` over ``batched``'s leading axis on all devices (a
    :class:`DeviceMap` call; ``kw`` as there). Results as NumPy arrays. Inside a trace
    (``jit``, ``grad``) the same program runs inline, as on one device."""
    if _traced((batched, shared)):
        b = int(np.shape(jax.tree_util.tree_leaves(batched)[0])[0])
        per, n_blk = plan(b, 1, kw.get("block", BLOCK), kw.get("lanes", ALIGN))
        idx = np.minimum(np.arange(per), b - 1).reshape(n_blk, -1)
        out = _program(fn, n_blk)(jax.tree_util.tree_map(lambda v: v[idx], batched), shared)
        return jax.tree_util.tree_map(lambda v: v.reshape((v.shape[0] * v.shape[1],) + v.shape[2:])[:b], out)
    return DeviceMap(fn, batched, shared, **kw).start(batched).result()


# ---- batches of rollouts -----------------------------------------------------------------


def _rollout_map(params, controller, gains, x0, cfg, key, sensor, disturbance, gains_base, devices, vector_width,
                 chunk_size):  # fmt: skip
    """The :class:`DeviceMap` of a batch of rollouts and its batched leaves."""
    axes, b, args = prepare_batch(params, gains, x0, sensor, gains_base, key, cfg, "sharded_rollout_batch")
    flat_ax, ax_def = jax.tree_util.tree_flatten(axes, is_leaf=lambda v: v is None)
    flat = ax_def.flatten_up_to(args)
    batched = [v for v, a in zip(flat, flat_ax) if a == 0]
    shared = [v for v, a in zip(flat, flat_ax) if a != 0]

    def one(sample, shared):
        it, its = iter(sample), iter(shared)
        p, g, x, k, s = ax_def.unflatten([next(it) if a == 0 else next(its) for a in flat_ax])
        return simulate(cfg, controller, p, g, x, k, s, disturbance)

    m = DeviceMap(one, batched, shared, devices=devices, block=chunk_size or max(b, 1), vector_width=vector_width,
                  key=("rollout", cfg, controller, disturbance, AxesKey(axes)))  # fmt: skip
    return m, batched


def sharded_rollout_batch(
    params: PlantParams,
    controller: Controller,
    gains,
    x0,
    cfg: RolloutConfig = RolloutConfig(),
    *,
    key=None,
    sensor: Sensor | None = None,
    disturbance: Callable | None = None,
    gains_base=None,
    devices=None,
    vector_width: int | None = 512,
    chunk_size: int | None = 4096,
) -> RolloutResult:
    """:func:`ripjax.rollout_batch` with the batch split over ``devices`` (default: all local).

    Arguments, result and batching rules are those of :func:`~ripjax.rollout_batch` (one
    implementation, ``ripjax.batch.prepare_batch``). Extra: ``devices`` (default
    ``jax.local_devices()``; on CPU call :func:`set_host_device_count` first);
    ``vector_width``, the preferred SIMD width in bits for CPU code (``None``: XLA's
    default); ``chunk_size``, the most samples a device simulates at once (``None``: no
    limit), so that the step's arrays stay in the core's cache.

    One compilation (loaded for every other device) per (config, controller, disturbance,
    which leaves are batched, per-device batch size, vector width), cached in the process.
    """
    m, batched = _rollout_map(params, controller, gains, x0, cfg, key, sensor, disturbance, gains_base, devices,
                              vector_width, chunk_size)  # fmt: skip
    return jax.tree_util.tree_map(jnp.asarray, m.start(batched).result())


def compiled_text(params, controller, gains, x0, cfg: RolloutConfig = RolloutConfig(), **kw) -> str:
    """The optimized HLO (text) that :func:`sharded_rollout_batch` runs on one device for
    these arguments (``kw``: its keyword arguments). A diagnostic (``experiments/bench_engine.py``
    counts the step's kernels and ops in it). Compiles, does not run."""
    names = ("key", "sensor", "disturbance", "gains_base", "devices", "vector_width", "chunk_size")
    unknown = set(kw) - set(names)
    if unknown:
        raise TypeError(f"compiled_text: unexpected keyword arguments {sorted(unknown)}")
    opts = dict(dict.fromkeys(names), vector_width=512, chunk_size=4096) | kw
    return _rollout_map(params, controller, gains, x0, cfg, *(opts[n] for n in names))[0].text()
