r"""Fixed-step classical Runge-Kutta (RK4) with a zero-order-hold input.

The input ``u`` (and the hinge disturbance ``tau_p``) is held constant over a step, as a
sampled-data controller holds its output; switching controllers make adaptive steps the
wrong tool, and a fixed step makes every rollout in a batch cost the same.

For ``dx/dt = f(x, u)`` and step ``h``:

.. math::
    k_1 = f(x), \; k_2 = f(x + \tfrac h2 k_1), \; k_3 = f(x + \tfrac h2 k_2), \;
    k_4 = f(x + h k_3), \quad x^+ = x + \tfrac h6 (k_1 + 2k_2 + 2k_3 + k_4).

The global error is :math:`O(h^4)` (checked in ``tests/test_integrate.py``).

:func:`plant_step` is the one plant step of the rollout, the env and the identifier's
replay: the command delayed by the plant's ``delay`` (:func:`delayed_input`), one RK4 step
with it and the hinge disturbance held, and the divergence check: a new state with a
non-finite component, ``|theta_dot| > theta_dot_max`` or ``|alpha_dot| > alpha_dot_max``
diverges the plant, which stays frozen at its last good state (a batch's diverged lanes
stay finite, their metrics stop growing).

The state is handled internally as a tuple of four arrays ``(theta, theta_dot, alpha,
alpha_dot)``: under ``vmap`` each is a contiguous batch vector (``docs/speed.md``, "Kernels").
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp

from .dynamics import _accelerations_sc, arm_spring_torque, motor_torque, residual_terms
from .kernels import shared_flag, sincos
from .params import PlantParams

__all__ = ["rk4_step", "derivative", "delayed_input", "plant_step", "Stepped", "state_to_tuple",
           "state_from_tuple"]  # fmt: skip


def state_to_tuple(x):
    """The state as the hot loop holds it (a structure of arrays, module docstring).

    Args:
      x: states ``(..., 4)`` = ``(theta, theta_dot, alpha, alpha_dot)``.

    Returns:
      the 4-tuple ``(x[..., 0], ..., x[..., 3])``.
    """
    x = jnp.asarray(x)
    return (x[..., 0], x[..., 1], x[..., 2], x[..., 3])


def state_from_tuple(xs):
    """Inverse of :func:`state_to_tuple`.

    Args:
      xs: a 4-tuple of arrays of one shape.

    Returns:
      the states, shape ``(..., 4)``.
    """
    return jnp.stack(xs, axis=-1)


def derivative(p: PlantParams, xs, tau_in, tau_p, input: str = "voltage"):
    r"""The vector field :math:`\dot x = f(x, u)` (:func:`ripjax.dynamics.vector_field`) on tuples.

    Args:
      p: the plant.
      xs: the state, a 4-tuple [rad, rad/s].
      tau_in: the voltage [V] (``input="voltage"``) or shaft torque [N m] (``"torque"``).
      tau_p: the hinge disturbance torque [N m].
      input: ``"voltage"`` or ``"torque"``.

    Returns:
      ``(theta_dot, theta_ddot, alpha_dot, alpha_ddot)`` [rad/s, rad/s^2].
    """
    th, thd, al, ald = xs
    tau = motor_torque(p, tau_in, thd) if input == "voltage" else tau_in
    tau = tau + arm_spring_torque(p, th)  # zero (an exact no-op) unless k_s is set
    s, c = sincos(al)
    thdd, aldd = _accelerations_sc(p, s, c, thd, ald, tau, tau_p)
    if p.residual is not None:  # a gray-box plant: its learned accelerations, added last
        d1, d2 = residual_terms(p, xs, tau_in, input)
        thdd, aldd = thdd + d1, aldd + d2
    return (thd, thdd, ald, aldd)


def rk4_step(p: PlantParams, xs, u, tau_p, h, input: str = "voltage"):
    """One RK4 step (module docstring) with ``u`` and ``tau_p`` held constant (ZOH).

    Args:
      p: the plant.
      xs: the state, a 4-tuple [rad, rad/s].
      u: the input, as :func:`derivative`'s ``tau_in``.
      tau_p: the hinge disturbance torque [N m].
      h: the step [s].
      input: ``"voltage"`` or ``"torque"``.

    Returns:
      the state after ``h``, a 4-tuple.
    """

    def f(y):
        return derivative(p, y, u, tau_p, input)

    def axpy(a, k, y):
        return tuple(yi + a * ki for yi, ki in zip(y, k))

    k1 = f(xs)
    k2 = f(axpy(0.5 * h, k1, xs))
    k3 = f(axpy(0.5 * h, k2, xs))
    k4 = f(axpy(h, k3, xs))
    return tuple(
        xi + (h / 6.0) * (a + 2.0 * b + 2.0 * c + d) for xi, a, b, c, d in zip(xs, k1, k2, k3, k4)
    )


def delayed_input(u_prev, u_new, j, h, delay):
    r"""The input held over plant step ``j`` of a sample when commands arrive ``delay`` late.

    A command issued at the sample instant reaches the plant ``delay`` [s] later; before
    that the previous command ``u_prev`` still acts. Plant step ``j`` covers
    ``[j h, (j + 1) h)`` after the sample instant and is given the mean of the delayed
    input over it:

    .. math:: u_j = f_j u_{prev} + (1 - f_j) u_{new}, \quad
              f_j = \mathrm{clip}\big((d - j h) / h, 0, 1\big).

    A delay of a whole number of plant steps is exactly that many steps of the old input; a
    fraction of a step is its time average (differentiable in ``d``, which the identifier
    uses). ``delay = 0`` gives ``u_new`` exactly; a delay beyond the sample is one sample.

    Args:
      u_prev: the previous command.
      u_new: the command of this sample.
      j: the plant step's index in the sample.
      h: the plant step [s].
      delay: the input delay ``d`` [s].

    Returns:
      ``u_j``, in the commands' unit.
    """
    f = jnp.clip((delay - j * h) / h, 0.0, 1.0)
    return f * u_prev + (1.0 - f) * u_new


class Stepped(NamedTuple):
    """What :func:`plant_step` returns (a NamedTuple: its fields are its contract). ``xs``:
    the new state, a 4-tuple (the old one where diverged); ``live``: ``1.0`` while live,
    ``0.0`` once diverged (:func:`~ripjax.kernels.shared_flag`; None without a check);
    ``u``: the input that acted over the step."""

    xs: tuple
    live: Any
    u: Any


def plant_step(p: PlantParams, xs, u_prev, u_new, j, h, diverged=None, limits=None, tau_p=None,
               input: str = "voltage") -> Stepped:  # fmt: skip
    """Plant step ``j`` of a sample, ``[j h, (j + 1) h)`` after its instant (module docstring).

    Args:
      p: the plant.
      xs: the state ``(theta, theta_dot, alpha, alpha_dot)`` [rad, rad/s], a 4-tuple.
      u_prev: the command of the previous sample [V, or N m with ``input="torque"``].
      u_new: the command of this sample, same unit.
      j: the step's index in the sample (an int or a traced integer).
      h: the step [s].
      diverged: whether the plant has diverged already (bool); ``None``: no check.
      limits: ``(theta_dot_max, alpha_dot_max)`` [rad/s], with ``diverged``.
      tau_p: the hinge disturbance torque [N m] held over the step (``None``: zero).
      input: ``"voltage"`` or ``"torque"``.

    Returns:
      :class:`Stepped` ``(xs, live, u)``.
    """
    u = delayed_input(u_prev, u_new, j, h, p.delay)
    dtype = jnp.result_type(xs[0])
    xn = rk4_step(p, xs, u, jnp.zeros((), dtype) if tau_p is None else tau_p, h, input)
    if diverged is None:
        return Stepped(xn, None, u)
    bad = ~jnp.isfinite(xn[0] + xn[1] + xn[2] + xn[3])
    bad = bad | (jnp.abs(xn[1]) > limits[0]) | (jnp.abs(xn[3]) > limits[1])
    live = shared_flag(~(diverged | bad), dtype)
    div = live == 0.0
    return Stepped(tuple(jnp.where(div, xo, xi) for xo, xi in zip(xs, xn)), live, u)
