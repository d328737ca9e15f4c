"""A shared sine/cosine for the dynamics' hot loop.

XLA's CPU ``sin`` and ``cos`` in float64 each cost tens of cycles and are computed
separately. The equations of motion need ``sin(alpha)`` and ``cos(alpha)`` of one angle in
every derivative evaluation, so :func:`sincos` computes both from one range reduction and
two short polynomials, in plain multiplies and adds that XLA vectorizes and fuses into the
surrounding kernel.

Method: ``k = round(x / pi)``, ``r = x - k pi`` (Cody-Waite: ``pi`` split into a head whose
products ``k * head`` are exact and a tail, so ``r`` keeps full precision for ``|x|`` up to
~3e6 rad in float64, ~2e5 rad in float32), then near-minimax polynomials of ``sin r`` and
``cos r`` on ``|r| <= pi/2``, and one shared sign: ``sin x = (-1)^k sin r``,
``cos x = (-1)^k cos r``. Reducing by ``pi`` rather than ``pi/2`` costs one or two more
polynomial terms but needs no quadrant swap (four compares and four selects fewer).

The polynomial degree follows the dtype (the arrays' dtype is static under ``jit``):

- float64: ``sin`` to ``r^15``, ``cos`` to ``r^14`` (7 coefficients each); truncation error
  below 1.5e-14 on ``|r| <= pi/2``, end-to-end error against NumPy 1e-14 up to
  ``|x| = 1e4``, derivatives within 1e-13 (``tests/test_fastmath.py`` asserts 1e-12 and
  1e-11). One coefficient fewer in ``sin`` would still give 5e-14 but 7e-12 in the
  derivative, too close to the test's bound for a saving of ~1% of a rollout step;
- float32 (and narrower): ``sin`` to ``r^9``, ``cos`` to ``r^8`` (4 coefficients each);
  truncation error 5e-8, end-to-end 2e-7 (the previous float64-degree version: 3.4e-7).

The coefficients were fitted by iteratively reweighted least squares on Chebyshev nodes
in ``z = r^2`` (a near-minimax fit of the absolute error). The result is an analytic function
of ``x`` between the points ``x = (k + 1/2) pi`` where ``k`` changes, so ``jax.grad`` /
``jax.jacfwd`` through it are accurate too.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

__all__ = ["sincos"]

_INV_PI = 0.3183098861837907

# pi = _PI_HI + _PI_LO (Cody-Waite). float64: a 33-significant-bit head, k * _PI_HI exact
# for |k| < 2**20. float32: an 8-bit head, exact for |k| < 2**16.
_PI_HI_64, _PI_LO_64 = 3.1415926534682512, 1.2154201013012384e-10
_PI_HI_32, _PI_LO_32 = 3.140625, 0.0009676535846665502

# sin r = r + r^3 P(z), cos r = 1 + z Q(z), z = r^2, |r| <= pi/2.
_S64 = (
    -0.16666666666675148,
    0.008333333333719025,
    -0.00019841269899480542,
    2.755732280467835e-06,
    -2.5052152633957336e-08,
    1.60541767017655e-10,
    -7.427993678902679e-13,
)
_C64 = (
    -0.49999999999982775,
    0.041666666665072544,
    -0.0013888888840280203,
    2.4801580294555553e-05,
    -2.7556777730258924e-07,
    2.085362470238178e-09,
    -1.0953687503929857e-11,
)
_S32 = (-0.16666657095340706, 0.008333017268593288, -0.00019806613797194517, 2.6000520546648428e-06)
_C32 = (-0.4999993228626865, 0.041663989302944904, -0.0013855926168185298, 2.319436545194338e-05)


def _horner(z, coeffs):
    acc = coeffs[-1]
    for c in reversed(coeffs[:-1]):
        acc = acc * z + c
    return acc


def sincos(x):
    """Return ``(sin x, cos x)`` elementwise, sharing one range reduction and one sign.

    Works for float32 and float64 arrays: the constants and the polynomial degree follow
    ``x``'s dtype (integer input is treated as the default float type).
    """
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    wide = np.finfo(x.dtype).bits >= 64
    pi_hi, pi_lo = (_PI_HI_64, _PI_LO_64) if wide else (_PI_HI_32, _PI_LO_32)
    s_coef, c_coef = (_S64, _C64) if wide else (_S32, _C32)
    k = jnp.round(x * _INV_PI)
    r = (x - k * pi_hi) - k * pi_lo
    z = r * r
    s = r + (r * z) * _horner(z, s_coef)
    c = 1.0 + z * _horner(z, c_coef)
    sign = 1.0 - 4.0 * (0.5 * k - jnp.floor(0.5 * k))  # (-1)^k, exact for float k
    # Divided by the sign, not multiplied: the same bits (both are exact), but XLA copies
    # cheap elementwise producers into every kernel that consumes them and never duplicates
    # a division, so each of sin and cos is computed once per call and read by its
    # consumers, instead of its polynomial being evaluated again inside each of them (as
    # ripjax.dynamics._accelerations_sc ends in divisions). Measured on an LQG rollout step:
    # 1435 -> 1267 multiplies, adds and subtracts in float32 (1627 -> 1363 in float64).
    return s / sign, c / sign
