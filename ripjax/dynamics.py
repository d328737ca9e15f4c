r"""Nonlinear equations of motion of the Furuta pendulum with a DC-motor drive.

Conventions (the derivation is in ``docs/model.md``):

- state ``x = (theta, theta_dot, alpha, alpha_dot)`` [rad, rad/s];
- ``theta``: arm angle about the vertical motor shaft, positive counter-clockwise seen
  from above;
- ``alpha``: pendulum angle about the arm's axis, **alpha = 0 hanging down, alpha = pi
  upright**; positive alpha tilts the pendulum towards the arm's direction of positive
  motion (at ``theta = 0`` the bob moves towards +y for small positive alpha).

With :math:`\hat J_p = J_p + m_p l_1^2` (pendulum about the hinge), Lagrange's equations
are :math:`M(\alpha)\,\ddot q = r(q, \dot q, \tau)` with

.. math::

    M = \begin{bmatrix} J_a + m_p l_a^2 + \hat J_p \sin^2\alpha & m_p l_a l_1 \cos\alpha \\
                        m_p l_a l_1 \cos\alpha & \hat J_p \end{bmatrix},

    r_1 = \tau - b_a\dot\theta - \hat J_p \sin 2\alpha\,\dot\theta\dot\alpha
          + m_p l_a l_1 \sin\alpha\,\dot\alpha^2 - c_a \tanh(\dot\theta/\omega_c),

    r_2 = \tau_p - b_p\dot\alpha + \tfrac12 \hat J_p \sin 2\alpha\,\dot\theta^2
          - m_p g l_1 \sin\alpha - c_p \tanh(\dot\alpha/\omega_c),

(with :math:`\tau` including the arm's restoring torque :math:`-k_s(\theta - \theta_s)`,
zero by default),

and the motor shaft torque (armature inductance neglected)

.. math:: \tau = \eta_g K_g \eta_m k_t (V - K_g k_m \dot\theta) / R_m,
          \quad V = \mathrm{clip}(u + V_{off}, -V_{max}, V_{max}).

The Coulomb terms (``c_a``, ``c_p``, smoothed by ``omega_c``), the offset ``V_off`` and the
spring ``k_s`` default to zero; they are added last, so that with zero values every result
is bit for bit that of the ideal model. Energy balance (checked in the tests): with ``V = 0``,
:math:`\dot E = -(b_a + K_\theta)\dot\theta^2 - b_p\dot\alpha^2
- c_a\dot\theta\tanh(\dot\theta/\omega_c) - c_p\dot\alpha\tanh(\dot\alpha/\omega_c) + \tau_p\dot\alpha`.

``tau_p`` is an external disturbance torque on the pendulum hinge [N m].
The 2x2 system is solved exactly (Cramer's rule; ``det M > 0`` for every physical
parameter set since ``J_a > 0``).
"""

from __future__ import annotations

from typing import Literal

import jax.numpy as jnp

from .kernels import sincos
from .params import PlantParams

__all__ = ["INPUTS", "residual_terms", "friction_torques", "arm_spring_torque", "motor_torque", "motor_gains",
           "mass_matrix", "accelerations", "vector_field", "kinetic_energy", "potential_energy",
           "total_energy", "pendulum_energy", "pivot_inertia", "upright_energy", "wrap_angle"]  # fmt: skip

InputKind = Literal["voltage", "torque"]
INPUTS: tuple[str, ...] = ("voltage", "torque")


def wrap_angle(a):
    """Wrap an angle to ``[-pi, pi)``.

    Args:
      a: angle [rad], any shape.

    Returns:
      ``a`` plus a multiple of ``2 pi``, in ``[-pi, pi)``, of the same shape.
    """
    return (a + jnp.pi) % (2.0 * jnp.pi) - jnp.pi


def pivot_inertia(p: PlantParams):
    r"""The pendulum's inertia about its hinge.

    Args:
      p: the plant.

    Returns:
      :math:`\hat J_p = J_p + m_p l_1^2` [kg m^2].
    """
    return p.J_p + p.m_p * p.l_1**2


def upright_energy(p: PlantParams):
    r"""The pendulum energy upright at rest (:func:`pendulum_energy`).

    Args:
      p: the plant.

    Returns:
      :math:`E_{up} = 2 m_p g l_1` [J].
    """
    return 2.0 * p.m_p * p.g * p.l_1


def motor_gains(p: PlantParams):
    r"""The gains of the linear motor law :math:`\tau = K_u V - K_\theta \dot\theta`.

    Args:
      p: the plant.

    Returns:
      ``(K_u, K_theta)``: :math:`K_u = \eta_g K_g \eta_m k_t / R_m` [N m/V],
      :math:`K_\theta = K_u K_g k_m` [N m s/rad] (back-EMF damping seen at the shaft).
    """
    k_u = p.eta_g * p.K_g * p.eta_m * p.k_t / p.R_m
    return k_u, k_u * p.K_g * p.k_m


def motor_torque(p: PlantParams, voltage, theta_dot):
    r"""Shaft torque for a commanded voltage: ``voltage + V_off`` clipped to ``+-V_max``.

    Args:
      p, voltage, theta_dot: the plant; the commanded voltage [V]; the arm rate [rad/s].

    Returns:
      :math:`K_u V - K_\theta \dot\theta` [N m] (:func:`motor_gains`), positive driving +theta.
    """
    k_u, k_th = motor_gains(p)
    v = jnp.clip(voltage + p.V_off, -p.V_max, p.V_max)
    return k_u * v - k_th * theta_dot


def friction_torques(p: PlantParams, theta_dot, alpha_dot):
    r"""Friction torques that oppose the motion: viscous plus smoothed Coulomb.

    Args:
      p, theta_dot, alpha_dot: the plant; the arm and pendulum rates [rad/s].

    Returns:
      ``(shaft, hinge)`` [N m], positive values brake positive motion:
      :math:`b_a\dot\theta + c_a\tanh(\dot\theta/\omega_c)` and
      :math:`b_p\dot\alpha + c_p\tanh(\dot\alpha/\omega_c)`.
    """
    return (
        p.b_a * theta_dot + p.c_a * jnp.tanh(theta_dot / p.omega_c),
        p.b_p * alpha_dot + p.c_p * jnp.tanh(alpha_dot / p.omega_c),
    )


def arm_spring_torque(p: PlantParams, theta):
    r"""Restoring torque on the arm (zero by default).

    Args:
      p, theta: the plant; the arm angle [rad].

    Returns:
      :math:`-k_s (\theta - \theta_s)` [N m], added to the shaft torque last.
    """
    return -p.k_s * (theta - p.theta_s)


def mass_matrix(p: PlantParams, alpha):
    """The symmetric mass matrix M(alpha) of the module docstring.

    Args:
      p, alpha: the plant; the pendulum angle [rad] (0 hanging), any shape.

    Returns:
      its entries ``(m11, m12, m22)`` [kg m^2] (``m22`` is :func:`pivot_inertia`, independent of alpha).
    """
    s, c = sincos(alpha)
    j_hat = pivot_inertia(p)
    m11 = p.J_a + p.m_p * p.l_a**2 + j_hat * s * s
    m12 = p.m_p * p.l_a * p.l_1 * c
    return m11, m12, j_hat


def _accelerations_sc(p: PlantParams, s, c, theta_dot, alpha_dot, tau, tau_p):
    """theta_ddot, alpha_ddot from ``M q_ddot = r`` given sin/cos of alpha.

    Each acceleration ends in its own division by ``det M`` (not a product with a shared
    ``1 / det M``), on purpose: XLA copies cheap elementwise producers into every kernel
    that consumes them but never duplicates a division. Ending in a division makes each
    acceleration a kernel output computed once per RK4 stage, where a product would be
    re-evaluated, with its sine and cosine, inside every later stage and every carried
    value of a rollout step (``docs/speed.md``, "Kernels"). The two forms agree to round-off.
    """
    j_hat = pivot_inertia(p)
    k = p.m_p * p.l_a * p.l_1
    s2 = 2.0 * s * c  # sin(2 alpha)
    m11 = p.J_a + p.m_p * p.l_a**2 + j_hat * s * s
    m12 = k * c
    r1 = tau - p.b_a * theta_dot - j_hat * s2 * theta_dot * alpha_dot + k * s * alpha_dot**2
    r2 = tau_p - p.b_p * alpha_dot + 0.5 * j_hat * s2 * theta_dot**2 - p.m_p * p.g * p.l_1 * s
    r1 = r1 - p.c_a * jnp.tanh(theta_dot / p.omega_c)  # Coulomb, last: exact no-op at c = 0
    r2 = r2 - p.c_p * jnp.tanh(alpha_dot / p.omega_c)
    det = m11 * j_hat - m12 * m12
    theta_ddot = (j_hat * r1 - m12 * r2) / det
    alpha_ddot = (m11 * r2 - m12 * r1) / det
    return theta_ddot, alpha_ddot


def accelerations(p: PlantParams, x, tau, tau_p=0.0):
    """Accelerations from ``M q_ddot = r`` (Cramer's rule).

    Args:
      p, x: the plant; the state ``(..., 4)`` [rad, rad/s].
      tau: shaft torque [N m] (motor plus :func:`arm_spring_torque`), positive driving +theta.
      tau_p: disturbance torque on the hinge [N m], positive driving +alpha.

    Returns:
      ``(theta_ddot, alpha_ddot)`` [rad/s^2], each of shape ``x.shape[:-1]``.
    """
    x = jnp.asarray(x)
    s, c = sincos(x[..., 2])
    return _accelerations_sc(p, s, c, x[..., 1], x[..., 3], tau, tau_p)


def residual_terms(p: PlantParams, xs, u, input: str = "voltage"):
    r"""A gray-box plant's learned accelerations (:mod:`ripjax.residual`), added last.

    Args:
      p: the plant; ``p.residual`` is not ``None`` (callers test that in Python).
      xs: the state, a 4-tuple [rad, rad/s] of arrays of one shape.
      u: the input: the commanded voltage [V] (its feature is the voltage the motor sees,
        ``clip(u + V_off, -V_max, V_max)``), or with ``input="torque"`` a torque (feature 0).
      input: ``"voltage"`` or ``"torque"``.

    Returns:
      ``(d_theta_ddot, d_alpha_ddot)`` [rad/s^2].
    """
    from .residual import residual_accelerations

    v = jnp.clip(u + p.V_off, -p.V_max, p.V_max) if input == "voltage" else jnp.zeros_like(xs[1])
    return residual_accelerations(p.residual, xs, v)


def vector_field(p: PlantParams, x, u, tau_p=0.0, input: InputKind = "voltage"):
    """Time derivative of the state.

    Args:
      p, x: the plant; the state ``(..., 4)`` [rad, rad/s].
      u: the motor voltage [V] (``input="voltage"``, clipped to ``+-V_max`` and passed
        through the motor model) or the shaft torque [N m] directly (``input="torque"``,
        for users who model their own actuator; no clipping, no back-EMF).
      tau_p: disturbance torque on the hinge [N m], positive driving +alpha.
      input: ``"voltage"`` or ``"torque"``; another value raises ``ValueError``.

    Returns:
      ``dx/dt = (theta_dot, theta_ddot, alpha_dot, alpha_ddot)``, shape ``(..., 4)``.
    """
    x = jnp.asarray(x)
    theta_dot, alpha_dot = x[..., 1], x[..., 3]
    if input == "voltage":
        tau = motor_torque(p, u, theta_dot)
    elif input == "torque":
        tau = u
    else:
        raise ValueError(f"input must be one of {INPUTS}, got {input!r}")
    tau = tau + arm_spring_torque(p, x[..., 0])
    s, c = sincos(x[..., 2])
    theta_ddot, alpha_ddot = _accelerations_sc(p, s, c, theta_dot, alpha_dot, tau, tau_p)
    if p.residual is not None:  # a gray-box plant (ripjax.residual)
        d1, d2 = residual_terms(p, (x[..., 0], theta_dot, x[..., 2], alpha_dot), u, input)
        theta_ddot, alpha_ddot = theta_ddot + d1, alpha_ddot + d2
    return jnp.stack([theta_dot, theta_ddot, alpha_dot, alpha_ddot], axis=-1)


def kinetic_energy(p: PlantParams, x):
    r"""Kinetic energy of arm and pendulum.

    Args:
      p, x: the plant; the state ``(..., 4)`` [rad, rad/s].

    Returns:
      :math:`T = \tfrac12 \dot q^T M(\alpha) \dot q` [J], shape ``x.shape[:-1]``.
    """
    x = jnp.asarray(x)
    m11, m12, m22 = mass_matrix(p, x[..., 2])
    td, ad = x[..., 1], x[..., 3]
    return 0.5 * (m11 * td**2 + 2.0 * m12 * td * ad + m22 * ad**2)


def potential_energy(p: PlantParams, x):
    r"""Potential energy of the pendulum, zero hanging.

    Args:
      p, x: the plant; the state ``(..., 4)`` [rad, rad/s].

    Returns:
      :math:`U = m_p g l_1 (1 - \cos\alpha)` [J], shape ``x.shape[:-1]``.
    """
    x = jnp.asarray(x)
    _, c = sincos(x[..., 2])
    return p.m_p * p.g * p.l_1 * (1.0 - c)


def total_energy(p: PlantParams, x):
    """Mechanical energy of arm and pendulum (the arm spring's is not included).

    Args:
      p, x: the plant; the state ``(..., 4)`` [rad, rad/s].

    Returns:
      ``T + U`` [J] (:func:`kinetic_energy`, :func:`potential_energy`), shape ``x.shape[:-1]``.
    """
    return kinetic_energy(p, x) + potential_energy(p, x)


def pendulum_energy(p: PlantParams, x):
    r"""Pendulum energy for swing-up.

    Args:
      p, x: the plant; the state ``(..., 4)`` [rad, rad/s] (a NumPy array too).

    Returns:
      :math:`E = \tfrac12 \hat J_p \dot\alpha^2 + m_p g l_1 (1-\cos\alpha)` [J], shape
      ``x.shape[:-1]``: zero at the hanging rest, :func:`upright_energy` at the upright rest.
    """
    x = jnp.asarray(x)
    return 0.5 * pivot_inertia(p) * x[..., 3] ** 2 + potential_energy(p, x)
