"""Batches of rollouts spread over all local devices (on CPU: one XLA device per core).

Why. On CPU, XLA runs one program on one device. It splits its biggest loop kernels over
an intra-op thread pool, but a rollout step is a few dozen small kernels and that split
costs more in synchronisation than it brings. Declaring one *host device* per core and
giving each device its own slice of the batch keeps every core busy with no
synchronisation inside the time loop (on the 2-core development machine, batch 10 000,
with the 512-bit code below: 3.5-4x the throughput of :func:`ripjax.rollout_batch`; see
``experiments/bench_engine.py`` and ``docs/results/bench_engine.json``).

How:

1. :func:`set_host_device_count` sets ``XLA_FLAGS=--xla_force_host_platform_device_count=N``
   (``N`` = the number of usable cores by default). XLA reads the flag once, when JAX
   creates its CPU backend, so call it **before importing jax**, or at least before the
   first JAX computation (importing :mod:`ripjax` alone does not create the backend);
2. :func:`sharded_rollout_batch` takes the arguments of :func:`ripjax.rollout_batch`, pads
   the batch (repeating the last sample) to a multiple of the device count, in fact to a
   multiple of 16 samples per device (``ripjax.batch.ALIGN``: XLA vectorizes only kernels whose size
   it can split into whole vectors), runs ``vmap`` of the same one-rollout simulation
   under :func:`jax.shard_map` on a 1-D mesh over the batch axis, and strips the padding.
   Large per-device batches run as a sequence of chunks (``chunk_size``) so that a step's
   arrays stay in the core's L2 cache.

Each sample gets the same PRNG key (``fold_in(key, b)``) as in
:func:`~ripjax.rollout_batch`, so per-sample results are the same up to float round-off
(the same computation; only where one side runs as vector code and the other as scalar
code may a fused multiply-add round differently, ~1e-16).

On CPU the compilation also asks LLVM for 512-bit vectors (``vector_width``), which
AVX-512 machines run ~1.2x faster than the default 256-bit code; the option is ignored
on other backends and has no effect where the CPU lacks the wider registers.
"""

from __future__ import annotations

import functools
import os
import re
import sys
import warnings
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec

from .controllers.base import Controller
from .params import PlantParams
from .batch import ALIGN, AxesKey, batch_keys, pad_batch, resolve_batch
from .engine import RolloutConfig, RolloutResult, simulate
from .sensors import Sensor

__all__ = ["set_host_device_count", "usable_cores", "sharded_rollout_batch", "device_mesh", "compiled_text"]

_FLAG = "--xla_force_host_platform_device_count"
_AXIS = "batch"


def usable_cores() -> int:
    """CPU cores this process may run on (its affinity mask), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not Linux
        return max(1, os.cpu_count() or 1)


def _backend_started() -> bool:
    """Whether JAX has already created its backends (after which XLA_FLAGS are ignored)."""
    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge.backends_are_initialized())
    except Exception:  # private API moved: be conservative
        return True


def set_host_device_count(n: int | None = None) -> int | None:
    """Ask XLA for ``n`` CPU devices (default: one per usable core) via ``XLA_FLAGS``.

    Must run before JAX creates its CPU backend: call it before ``import jax`` (safest),
    or at least before any JAX computation. Importing ``jax`` or :mod:`ripjax` (which this
    module needs) does not create the backend; ``jax.devices()``, or creating an array,
    does. Returns the device count that will be in
    effect, or ``None`` (with a warning) when the backend already exists and the flag can
    no longer take effect. An existing ``--xla_force_host_platform_device_count`` in
    ``XLA_FLAGS`` is replaced when ``n`` is given and kept when it is not. Other XLA flags
    are left untouched.
    """
    if _backend_started():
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


# ---- the sharded runner ------------------------------------------------------------------


def device_mesh(devices=None) -> Mesh:
    """A 1-D mesh named ``"batch"`` over ``devices`` (default: all local devices)."""
    devices = jax.local_devices() if devices is None else list(devices)
    return Mesh(np.array(devices), (_AXIS,))


def _specs(axes_tree):
    """shard_map in_specs for one argument: batched leaves split over the mesh, others replicated."""
    return jax.tree_util.tree_map(
        lambda a: PartitionSpec(_AXIS) if a == 0 else PartitionSpec(),
        axes_tree,
        is_leaf=lambda v: v is None,
    )


@functools.cache
def _runner(vector_width: int | None):
    """The jitted sharded simulation (one per compiler setting; jit caches the rest)."""
    opts = {"xla_cpu_prefer_vector_width": int(vector_width)} if vector_width else None

    static = ("cfg", "controller", "disturbance", "axes", "mesh", "n_chunks")

    @functools.partial(jax.jit, static_argnames=static, compiler_options=opts)
    def run(cfg, controller, params, gains, x0, keys, sensor, disturbance, axes, mesh, n_chunks):
        p_ax, g_ax, x_ax, s_ax = axes
        in_axes = (p_ax, g_ax, x_ax, 0, s_ax)

        def one(p, g, x, k, s):
            return simulate(cfg, controller, p, g, x, k, s, disturbance)

        def local(*args):
            if n_chunks == 1:
                return jax.vmap(one, in_axes=in_axes)(*args)
            # The device's samples in n_chunks chunks, simulated one after the other
            # (lax.map): a chunk's working set (~30 arrays of its size) stays in the
            # core's cache, which a whole large batch would not.
            flat_ax, ax_def = jax.tree_util.tree_flatten(in_axes, is_leaf=lambda v: v is None)
            flat = ax_def.flatten_up_to(args)
            batched = [v.reshape((n_chunks, -1) + v.shape[1:]) for v, a in zip(flat, flat_ax) if a == 0]

            def chunk(part):
                it = iter(part)
                leaves = [next(it) if a == 0 else v for v, a in zip(flat, flat_ax)]
                return jax.vmap(one, in_axes=in_axes)(*ax_def.unflatten(leaves))

            out = jax.lax.map(chunk, batched)
            return jax.tree_util.tree_map(lambda v: v.reshape((-1,) + v.shape[2:]), out)

        # check_vma=False: the simulation's carry starts from constants (replicated) that
        # become per-sample (varying) inside the scan; that is what we want here.
        return jax.shard_map(
            local,
            mesh=mesh,
            in_specs=(_specs(p_ax), _specs(g_ax), _specs(x_ax), PartitionSpec(_AXIS), _specs(s_ax)),
            out_specs=PartitionSpec(_AXIS),
            check_vma=False,
        )(params, gains, x0, keys, sensor)

    return run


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

    Arguments and result are those of :func:`~ripjax.rollout_batch`, and so are the rules
    for which leaves are batched (one shared implementation, ``ripjax.batch.resolve_batch``):
    a leaf of ``params``, ``x0`` or ``sensor`` with one extra leading axis;
    a leaf of ``gains`` only when ``gains_base`` is given, with one more axis than its
    counterpart there. Results carry the batch axis in front, padding removed. Extra:
    ``devices``, the devices to spread over (default ``jax.local_devices()``; on CPU call
    :func:`set_host_device_count` first to get one per core); ``vector_width``, the
    preferred SIMD width in bits for CPU code (``None``: XLA's default); ``chunk_size``,
    the most samples a device simulates at once (``None``: no limit): larger per-device
    batches run as a sequence of equal chunks of at most this size (rounded up to a
    multiple of 16), so that the step's
    arrays stay in the core's cache.

    One compilation per (config, controller, disturbance, which leaves are batched,
    per-device batch size, devices, vector width), as for :func:`~ripjax.rollout_batch`.
    """
    run, call_args, b, bp = _prepare(
        params, controller, gains, x0, cfg, key, sensor, disturbance, gains_base, devices,
        vector_width, chunk_size,
    )
    out = run(*call_args)
    if bp != b:
        out = jax.tree_util.tree_map(lambda v: v[:b], out)
    return out


def compiled_text(params, controller, gains, x0, cfg: RolloutConfig = RolloutConfig(), **kw) -> str:
    """The optimized HLO (text) that :func:`sharded_rollout_batch` runs for these arguments.

    A diagnostic (``experiments/bench_engine.py`` counts the step's kernels and ops in it);
    ``kw`` are :func:`sharded_rollout_batch`'s keyword arguments. Compiles, does not run.
    """
    names = ("key", "sensor", "disturbance", "gains_base", "devices", "vector_width", "chunk_size")
    defaults = dict(key=None, sensor=None, disturbance=None, gains_base=None, devices=None)
    defaults.update(vector_width=512, chunk_size=4096)
    unknown = set(kw) - set(names)
    if unknown:
        raise TypeError(f"compiled_text: unexpected keyword arguments {sorted(unknown)}")
    defaults.update(kw)
    run, call_args, _, _ = _prepare(params, controller, gains, x0, cfg, *(defaults[n] for n in names))
    return run.lower(*call_args).compile().as_text()


def _prepare(
    params, controller, gains, x0, cfg, key, sensor, disturbance, gains_base, devices, vector_width,
    chunk_size,
):
    """Batch axes, padding, keys and mesh: the jitted runner and its arguments."""
    x0 = jnp.asarray(x0)
    (p_ax, g_ax, x_ax, s_ax), b = resolve_batch(params, gains, x0, sensor, gains_base, "sharded_rollout_batch")
    mesh = device_mesh(devices)
    n_dev = mesh.devices.size
    per_dev = -(-b // n_dev)
    n_chunks = 1 if not chunk_size else -(-per_dev // int(chunk_size))
    per_chunk = -(-per_dev // n_chunks)
    per_chunk = -(-per_chunk // ALIGN) * ALIGN
    bp = n_dev * n_chunks * per_chunk
    params, gains, x0, keys, sensor = pad_batch((p_ax, g_ax, x_ax, s_ax), b, bp, params, gains, x0,
                                                batch_keys(key, b), sensor)  # fmt: skip
    if mesh.devices.flat[0].platform != "cpu":
        vector_width = None
    axes = AxesKey((p_ax, g_ax, x_ax, s_ax))
    call_args = (cfg, controller, params, gains, x0, keys, sensor, disturbance, axes, mesh, n_chunks)
    return _runner(vector_width), call_args, b, bp
