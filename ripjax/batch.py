"""Batches of rollouts: :func:`rollout_batch` ``vmap``s :func:`ripjax.engine.simulate` over
any leading batch axis of ``params``, ``x0``, ``gains`` or ``sensor`` (other leaves are
shared), jitted once at the top; and the batching rules it shares with :mod:`ripjax.parallel`
(:func:`prepare_batch`: the checks, the batch axes and the per-rollout keys; :func:`pad_batch`
to whole SIMD vectors; :func:`cast_floats`).
"""

from __future__ import annotations

import functools
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from .controllers.base import Controller
from .engine import RolloutConfig, RolloutResult, check_delay, default_key, simulate
from .engine import _cast_floating as cast_floats  # the one copy: floating leaves to a dtype, others kept
from .params import PlantParams
from .residual import residual_base_ndims
from .sensors import Sensor

__all__ = ["ALIGN", "AxesKey", "batch_keys", "cast_floats", "pad_batch", "prepare_batch", "resolve_batch", "rollout_batch"]


# Batches are padded to a multiple of this (16 = float32 lanes of AVX-512; the cost is
# < 16 rollouts): XLA's CPU loop emitter vectorizes a kernel only by a factor that divides
# its element count (docs/speed.md, "Kernels").
ALIGN = 16


def _pad(tree, axes_tree, b: int, bp: int):
    """Pad the batched leaves of ``tree`` (axis 0, size ``b``) to ``bp`` by repeating the last sample.

    ``axes_tree``: 0 / None per leaf (or a prefix of ``tree``, e.g. None for a shared tree).
    """
    if bp == b:
        return tree
    idx = np.minimum(np.arange(bp), b - 1)
    flat_ax, ax_def = jax.tree_util.tree_flatten(axes_tree, is_leaf=lambda v: v is None)
    flat = ax_def.flatten_up_to(tree)

    def pad(v):
        v = v if isinstance(v, jax.Array) else jnp.asarray(v)  # jax.Array covers PRNG key arrays
        return v[idx]

    return ax_def.unflatten([pad(v) if a == 0 else v for v, a in zip(flat, flat_ax)])


def pad_batch(axes, b: int, bp: int, params, gains, x0, keys, sensor):
    """``(params, gains, x0, keys, sensor)`` with their batched leaves (``axes``, as
    :func:`prepare_batch` returns them) padded from ``b`` to ``bp`` rollouts."""
    p_ax, g_ax, x_ax, _, s_ax = axes
    params, gains = _pad(params, p_ax, b, bp), _pad(gains, g_ax, b, bp)
    x0, keys = _pad(x0, x_ax, b, bp), _pad(keys, 0, b, bp)
    return params, gains, x0, keys, (None if sensor is None else _pad(sensor, s_ax, b, bp))


def plant_leaf_ndims(params: PlantParams) -> list[int]:
    """The dimensions of each leaf of one unbatched plant: 0 for a physical field, the
    residual's own (:func:`ripjax.residual.residual_base_ndims`) for a gray-box plant's MLP."""
    n = len(jax.tree_util.tree_leaves(params._replace(residual=None)))
    return [0] * n + (list(residual_base_ndims()) if params.residual is not None else [])


def _batch_axes(tree, base_ndim: Callable[[Any], int]):
    """in_axes (0 or None per leaf) and the batch size from leaves with an extra leading axis."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    axes, sizes = [], set()
    for leaf, nd in zip(leaves, base_ndim(leaves)):
        a = jnp.ndim(leaf)
        if a == nd + 1:
            axes.append(0)
            sizes.add(int(jnp.shape(leaf)[0]))
        elif a == nd:
            axes.append(None)
        else:
            raise ValueError(f"leaf of shape {jnp.shape(leaf)} has neither {nd} nor {nd + 1} dimensions")
    return jax.tree_util.tree_unflatten(treedef, axes), sizes


@functools.partial(jax.jit, static_argnames=("cfg", "controller", "disturbance", "axes", "b", "bp"))
def _rollout_batch_jit(cfg, controller, params, gains, x0, key, sensor, disturbance, axes, b, bp):
    """The whole batch in one program: per-rollout keys, padding from ``b`` to ``bp``, the
    vmapped rollouts, padding dropped (op by op, outside a jit, each of those steps would be
    a program of its own, compiled at the first call for every batch size and leaf shape)."""

    def one(p, g, x, k, s):
        return simulate(cfg, controller, p, g, x, k, s, disturbance)

    args = pad_batch(tuple(axes), b, bp, params, gains, x0, batch_keys(key, b), sensor)
    res = jax.vmap(one, in_axes=tuple(axes))(*args)
    return res if bp == b else jax.tree_util.tree_map(lambda v: v[:b], res)


def rollout_batch(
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
) -> RolloutResult:
    """``vmap`` of :func:`~ripjax.engine.rollout` over one leading batch axis.

    A leaf of ``params`` (scalar per field), ``x0`` (``(4,)``), ``gains`` or ``sensor`` that
    carries one extra leading axis is batched; the others are shared. All batched leaves
    must have the same batch size B. Gains are shared by the whole batch unless
    ``gains_base``, an unbatched example of the gains (e.g. the design the population
    was drawn around), is given: then every gains leaf with one more axis than its
    counterpart in ``gains_base`` is batched. Each rollout gets its own key
    ``fold_in(key, b)``. Results carry the batch axis in front.

    The batch runs padded to a multiple of :data:`ALIGN` (copies of the last rollout,
    dropped from the results), so that any batch size compiles to vector code.
    Floating gains and sensor leaves run in the dtype of ``x0``, as in :func:`~ripjax.engine.rollout`.
    """
    axes, b, x0 = _checked_axes(params, gains, x0, sensor, gains_base, cfg, "rollout_batch")
    bp = -(-b // ALIGN) * ALIGN  # padded with copies of the last rollout, dropped in the program
    return _rollout_batch_jit(cfg, controller, params, gains, x0, default_key(key), sensor, disturbance,
                              AxesKey(axes), b, bp)  # fmt: skip


def resolve_batch(params, gains, x0, sensor, gains_base, who: str):
    """The batching rule shared by every batched runner (through :func:`prepare_batch`).

    Returns ``((p_ax, g_ax, x_ax, s_ax), B)``: ``in_axes`` (0 or None per leaf) of
    ``params``, ``gains``, ``x0`` and ``sensor``, and the batch size. See
    :func:`rollout_batch` for the rule; refuses disagreeing or missing batch axes.
    """
    p_ax, p_n = _batch_axes(params, lambda ls: plant_leaf_ndims(params))
    if gains_base is None:  # gains shared by the whole batch
        g_ax, g_n = None, set()
    else:
        base = [jnp.ndim(v) for v in jax.tree_util.tree_leaves(gains_base)]
        g_ax, g_n = _batch_axes(gains, lambda ls: base)
    x_ax, x_n = _batch_axes(x0, lambda ls: [1])
    s_ax, s_n = (None, set()) if sensor is None else _batch_axes(sensor, lambda ls: [1, 0])
    sizes = p_n | g_n | x_n | s_n
    if len(sizes) > 1:
        raise ValueError(f"batched arguments disagree on the batch size: {sorted(sizes)}")
    if not sizes:
        raise ValueError(f"{who}: no argument has a batch axis (use rollout for one plant)")
    (b,) = sizes
    return (p_ax, g_ax, x_ax, s_ax), b


def prepare_batch(params, gains, x0, sensor, gains_base, key, cfg: RolloutConfig, who: str):
    """The checks and batch layout every batched runner starts with: ``(axes, B, (params,
    gains, x0, keys, sensor))`` with ``axes`` of :func:`resolve_batch` (the keys: batched),
    ``x0`` as an array, per-rollout keys :func:`batch_keys`; refuses a plant delay longer
    than the controller sample (:func:`ripjax.engine.check_delay`)."""
    axes, b, x0 = _checked_axes(params, gains, x0, sensor, gains_base, cfg, who)
    return axes, b, (params, gains, x0, batch_keys(key, b), sensor)


def _checked_axes(params, gains, x0, sensor, gains_base, cfg: RolloutConfig, who: str):
    """:func:`prepare_batch` without the keys: ``(axes, B, x0)``, ``x0`` as an array (a JAX
    array or tracer as given, else NumPy: ``jnp.asarray`` would compile a program per shape)."""
    x0 = x0 if isinstance(x0, jax.Array) else np.asarray(x0)
    check_delay(params, cfg)
    (p_ax, g_ax, x_ax, s_ax), b = resolve_batch(params, gains, x0, sensor, gains_base, who)
    return (p_ax, g_ax, x_ax, 0, s_ax), b, x0


def batch_keys(key, b: int):
    """Per-rollout keys ``fold_in(key, i)``, ``i < b``: a rollout's noise depends only on its index."""
    return jax.vmap(lambda i: jax.random.fold_in(default_key(key), i))(jnp.arange(b))


class AxesKey:
    """Hashable wrapper of an in_axes pytree for use as a static jit argument."""

    def __init__(self, axes):
        self.axes = axes
        flat = (jax.tree_util.tree_flatten(a, is_leaf=lambda v: v is None) for a in axes)
        self._key = tuple((treedef, tuple(leaves)) for leaves, treedef in flat)

    def __hash__(self):
        return hash(self._key)

    def __eq__(self, other):
        return isinstance(other, AxesKey) and self._key == other._key

    def __iter__(self):
        return iter(self.axes)

    def _stable_key(self):  # the store's key (ripjax.programs.stable): what __eq__ compares, as jax.jit does
        return self._key
