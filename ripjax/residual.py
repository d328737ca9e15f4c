r"""A learned residual on the plant's accelerations: the gray-box part of a model.

Physics does not explain everything a real rig does (``docs/identification.md``, "What the
model still misses"). A :class:`Residual` is a small MLP on the state and the applied
voltage whose two outputs add to the arm's and the pendulum's accelerations:

.. math::

    \ddot\theta = \ddot\theta_{phys} + a_1 \, [W_2 \tanh(W_1 f + b_1) + b_2]_1, \qquad
    \ddot\alpha = \ddot\alpha_{phys} + a_2 \, [W_2 \tanh(W_1 f + b_1) + b_2]_2,

    f = \big(\theta, \dot\theta, \sin\alpha, \cos\alpha, \dot\alpha, V\big) / s,

with ``V = clip(u + V_off, -V_max, V_max)`` the voltage the motor sees [V], ``s`` fixed
feature scales (:data:`FEATURE_SCALE`) and ``a`` fixed output scales [rad/s^2]
(:data:`ACCEL_SCALE`). It lives in the plant (``PlantParams.residual``; ``None``, the
default, is the physical model bit for bit) so that every rollout, sweep, tuning run and
identifier replay steps the same gray-box plant through
:func:`ripjax.integrate.derivative`. It is trained by
:func:`ripjax.identify.graybox.fit_residual` and kept in a parameter file's ``residual``
table. Simulation only: the controller designs linearize the physical part (the residual
is zero-mean around no equilibrium in particular), and ``ripjax export`` refuses a
gray-box plant.
"""

from __future__ import annotations

import math
from typing import Any, Mapping, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .errors import RipjaxError

__all__ = ["Residual", "ResidualError", "FEATURE_SCALE", "ACCEL_SCALE", "init_residual", "residual_accelerations",
           "residual_from_dict", "residual_to_dict", "residual_base_ndims", "tile_residual", "freeze_residual",
           "thaw_residual"]  # fmt: skip

# features (theta [rad], theta_dot [rad/s], sin alpha, cos alpha, alpha_dot [rad/s], V [V])
FEATURE_SCALE = (0.5, 10.0, 1.0, 1.0, 20.0, 5.0)
ACCEL_SCALE = (20.0, 20.0)  # [rad/s^2] per unit output
N_FEATURES = len(FEATURE_SCALE)
MAX_HIDDEN = 256


class ResidualError(RipjaxError):
    """A residual's table was refused (the message names the entry and the rule)."""


class Residual(NamedTuple):
    """An MLP residual on the accelerations (module docstring); a pytree of arrays.

    Fields: ``W1`` (H, 6), ``b1`` (H,), ``W2`` (2, H), ``b2`` (2,) and the fixed scales
    ``feature_scale`` (6,) and ``accel_scale`` (2,) [rad/s^2].
    """

    W1: Any
    b1: Any
    W2: Any
    b2: Any
    feature_scale: Any
    accel_scale: Any

    @property
    def hidden(self) -> int:
        return int(np.shape(self.b1)[-1])


_BASE_NDIMS = (2, 1, 2, 1, 1, 1)


def residual_base_ndims() -> tuple[int, ...]:
    """The number of dimensions of each leaf of one (unbatched) :class:`Residual`.

    Returns:
      a tuple, one entry per field in order.
    """
    return _BASE_NDIMS


def init_residual(key, hidden: int = 16, dtype=jnp.float64) -> Residual:
    """A residual that adds nothing yet: random first layer, zero output layer.

    Args:
      key: a JAX PRNG key.
      hidden: the hidden width ``H``.
      dtype: the arrays' dtype.

    Returns:
      a :class:`Residual` whose accelerations are exactly zero.
    """
    if not 1 <= int(hidden) <= MAX_HIDDEN:
        raise ResidualError(f"residual: hidden must be an integer in [1, {MAX_HIDDEN}], got {hidden}")
    w1 = jax.random.normal(key, (hidden, N_FEATURES), dtype) / math.sqrt(N_FEATURES)
    return Residual(W1=w1, b1=jnp.zeros(hidden, dtype), W2=jnp.zeros((2, hidden), dtype), b2=jnp.zeros(2, dtype),
                    feature_scale=jnp.asarray(FEATURE_SCALE, dtype), accel_scale=jnp.asarray(ACCEL_SCALE, dtype))  # fmt: skip


def residual_accelerations(r: Residual, xs, voltage):
    r"""The residual's added accelerations (module docstring).

    Args:
      r: the residual (unbatched leaves; under ``vmap`` each lane its own or shared).
      xs: the state, a 4-tuple ``(theta, theta_dot, alpha, alpha_dot)`` [rad, rad/s] of arrays
        of one shape (scalars under ``vmap``).
      voltage: the voltage the motor sees [V], of the same shape.

    Returns:
      ``(d_theta_ddot, d_alpha_ddot)`` [rad/s^2], of the state's shape and dtype.
    """
    th, thd, al, ald = xs
    dtype = jnp.result_type(thd)
    f = jnp.stack(jnp.broadcast_arrays(th, thd, jnp.sin(al), jnp.cos(al), ald, jnp.asarray(voltage, dtype)), axis=-1)
    f = f / jnp.asarray(r.feature_scale, dtype)
    hid = jnp.tanh(f @ jnp.asarray(r.W1, dtype).T + jnp.asarray(r.b1, dtype))
    out = (hid @ jnp.asarray(r.W2, dtype).T + jnp.asarray(r.b2, dtype)) * jnp.asarray(r.accel_scale, dtype)
    return out[..., 0], out[..., 1]


def _matrix(value, shape: tuple[int, ...], name: str, source: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ResidualError(f"{source}: residual.{name} must be an array of numbers of shape {shape}") from None
    if a.shape != shape:
        raise ResidualError(f"{source}: residual.{name} must have shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ResidualError(f"{source}: residual.{name} must be finite")
    return a


def residual_from_dict(table: Mapping[str, Any], *, source: str = "parameters") -> Residual:
    """A validated residual from a parameter file's ``residual`` table.

    Args:
      table: ``{"W1": [[..]], "b1": [..], "W2": [[..]], "b2": [..]}`` and optionally
        ``feature_scale`` (6 positive numbers) and ``accel_scale`` (2 positive numbers).
      source: what the table came from, the start of every error message.

    Returns:
      a :class:`Residual` of float64 NumPy arrays.

    Raises:
      ResidualError: naming the entry: an unknown or missing entry, a wrong shape, a
        non-finite number, a non-positive scale, a hidden width outside ``[1, 256]``.
    """
    if not isinstance(table, Mapping):
        raise ResidualError(f"{source}: 'residual' must be a table of W1, b1, W2, b2")
    allowed = set(Residual._fields)
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ResidualError(f"{source}: unknown residual entry {unknown[0]!r}; allowed: {', '.join(Residual._fields)}")
    for k in ("W1", "b1", "W2", "b2"):
        if k not in table:
            raise ResidualError(f"{source}: residual.{k} is missing (W1, b1, W2 and b2 are required)")
    b1 = np.asarray(table["b1"], dtype=object)
    h = int(b1.shape[0]) if b1.ndim == 1 else -1
    if not 1 <= h <= MAX_HIDDEN:
        raise ResidualError(f"{source}: residual.b1 must be a list of 1 to {MAX_HIDDEN} numbers (the hidden width)")
    out = dict(W1=_matrix(table["W1"], (h, N_FEATURES), "W1", source), b1=_matrix(table["b1"], (h,), "b1", source),
               W2=_matrix(table["W2"], (2, h), "W2", source), b2=_matrix(table["b2"], (2,), "b2", source))  # fmt: skip
    for k, default in (("feature_scale", FEATURE_SCALE), ("accel_scale", ACCEL_SCALE)):
        a = _matrix(table.get(k, default), (len(default),), k, source)
        if not np.all(a > 0):
            raise ResidualError(f"{source}: residual.{k} must be > 0 everywhere")
        out[k] = a
    return Residual(**out)


def residual_to_dict(r: Residual) -> dict[str, list]:
    """The inverse of :func:`residual_from_dict`: nested lists of floats.

    Args:
      r: one (unbatched) residual.

    Returns:
      ``{field: nested list}`` in field order.
    """
    return {k: np.asarray(v, np.float64).tolist() for k, v in r._asdict().items()}


def tile_residual(r: Residual | None, n: int) -> Residual | None:
    """``r`` repeated along a new leading axis of ``n`` (a batch of plants that share it,
    for runners that split every leaf of a batch; ``None`` stays ``None``).

    Args:
      r: one (unbatched) residual or ``None``.
      n: the batch size.

    Returns:
      a :class:`Residual` whose leaves have the shape ``(n, ...)``, or ``None``.
    """
    if r is None:
        return None
    return Residual(*(np.repeat(np.asarray(a)[None], n, axis=0) for a in r))


def freeze_residual(r: Residual | None):
    """A hashable form of ``r`` (nested tuples of floats; ``None`` stays ``None``), for
    static arguments of jitted programs such as a resolved sweep specification.

    Args:
      r: a residual or ``None``.

    Returns:
      a tuple per field of nested tuples, or ``None``.
    """
    if r is None:
        return None

    def tup(a):
        a = np.asarray(a, np.float64)
        return tuple(tup(x) for x in a) if a.ndim > 1 else tuple(float(x) for x in a)

    return tuple(tup(v) for v in r)


def thaw_residual(frozen) -> Residual | None:
    """The inverse of :func:`freeze_residual` (float64 arrays).

    Args:
      frozen: the output of :func:`freeze_residual`.

    Returns:
      a :class:`Residual`, or ``None``.
    """
    if frozen is None:
        return None
    return Residual(*(jnp.asarray(np.asarray(v, np.float64)) for v in frozen))
