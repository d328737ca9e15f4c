r"""Linearization of the nonlinear plant about an equilibrium.

``A = df/dx``, ``B = df/du`` are computed with ``jax.jacfwd`` of
:func:`ripjax.dynamics.vector_field` in float64, at ``x_eq`` with ``u = 0``. The outputs
are the encoder angles, ``C = [[1,0,0,0],[0,0,1,0]]``, ``D = 0``. Named equilibria:
``"upright"`` ``x = (0, 0, pi, 0)`` and ``"down"`` ``x = (0, 0, 0, 0)``.

The state is ripjax's ``(theta, theta_dot, alpha, alpha_dot)`` with alpha measured from
hanging down, so at the upright the linear model's alpha is ``pi + delta`` and a state
feedback must act on ``alpha - pi`` (controllers do this wrapping themselves).

The closed form the Jacobian is tested against (``docs/model.md``, "Linearization"):
with :math:`c_0 = \cos\alpha_{eq} = \pm1`, :math:`k = m_p l_a l_1`,
:math:`M_0 = \begin{bmatrix} J_a + m_p l_a^2 & c_0 k \\ c_0 k & \hat J_p \end{bmatrix}`,

.. math::
    M_0 \ddot{\delta q} + \mathrm{diag}(b_a + K_\theta, b_p)\,\dot{\delta q}
    + \mathrm{diag}(k_s, c_0 m_p g l_1)\,\delta q = [K_u, 0]^T \delta V ,

with :math:`k_s` the arm spring (``PlantParams.k_s``, towards ``theta_s``: the named
equilibria are ones for ``theta_s = 0``).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import programs
from .dynamics import motor_gains, pivot_inertia, vector_field
from .params import PlantParams

__all__ = [
    "EQUILIBRIA",
    "smooth_model",
    "LinearModel",
    "equilibrium",
    "linearize",
    "analytic_linearization",
    "ctrb_rank",
    "obsv_rank",
]

EQUILIBRIA = {"upright": (0.0, 0.0, np.pi, 0.0), "down": (0.0, 0.0, 0.0, 0.0)}
C_ANGLES = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])


class LinearModel(NamedTuple):
    """``dx = A dx + B du``, ``y = C dx + D du`` about ``x_eq`` (numpy float64 arrays)."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    x_eq: np.ndarray

    @property
    def eigenvalues(self) -> np.ndarray:
        return np.linalg.eigvals(self.A)

    def ss(self):
        """The model as a ``control.StateSpace`` (continuous time)."""
        import control

        return control.ss(self.A, self.B, self.C, self.D)


def equilibrium(which) -> np.ndarray:
    """An equilibrium state.

    Args:
      which: ``"upright"``, ``"down"`` or a state ``(4,)``.

    Returns:
      ``x_eq``, float64 ``(4,)``.
    """
    if isinstance(which, str):
        try:
            return np.array(EQUILIBRIA[which], dtype=np.float64)
        except KeyError:
            raise ValueError(f"unknown equilibrium {which!r}; choose one of {', '.join(EQUILIBRIA)}") from None
    x = np.asarray(which, dtype=np.float64)
    if x.shape != (4,):
        raise ValueError(f"equilibrium state must have shape (4,), got {x.shape}")
    return x


def smooth_model(p: PlantParams) -> PlantParams:
    """``p`` without Coulomb friction, voltage offset and input delay: the model designs use.

    The smoothed Coulomb term's slope at zero velocity, ``c / omega_c``, is an artefact of
    the smoothing (a true dry friction has no linear part), an offset moves the
    equilibrium, and a delay is not a finite-dimensional state.

    Args:
      p: the plant.

    Returns:
      ``p`` with ``c_p = c_a = V_off = delay = 0``.
    """
    return p._replace(c_p=0.0, c_a=0.0, V_off=0.0, delay=0.0)


def linearize(p: PlantParams, at="upright", input: str = "voltage") -> LinearModel:
    """Jacobian linearization of the plant at ``at`` (name or state) with ``u = 0``.

    Always float64. ``input="torque"`` linearizes with the shaft torque as input. The
    plant's Coulomb friction, voltage offset and delay are left out (:func:`smooth_model`).

    Args:
      p: the plant.
      at: ``"upright"``, ``"down"`` or a state (:func:`equilibrium`).
      input: ``"voltage"`` or ``"torque"``.

    Returns:
      :class:`LinearModel`, ``y`` the two angles.
    """
    p = smooth_model(p)
    x_eq = equilibrium(at)
    if input not in ("voltage", "torque"):
        raise ValueError(f"input must be 'voltage' or 'torque', got {input!r}")
    with jax.enable_x64(True):
        p64 = jax.tree_util.tree_map(lambda v: jnp.asarray(v, jnp.float64), p)
        a, b = _jacobians(p64, jnp.asarray(x_eq), input)
    return LinearModel(
        A=np.asarray(a, dtype=np.float64),
        B=np.asarray(b, dtype=np.float64).reshape(4, 1),
        C=C_ANGLES.copy(),
        D=np.zeros((2, 1)),
        x_eq=x_eq,
    )


@functools.partial(programs.jit, static_argnames=("input",))
def _jacobians(p, x, input):
    """``(df/dx, df/du)`` at ``(x, u = 0)``: one compiled call (op-by-op jacfwd costs seconds)."""

    def f(x, u):
        return vector_field(p, x, u, 0.0, input)

    u = jnp.zeros((), x.dtype)
    return jax.jacfwd(f, argnums=0)(x, u), jax.jacfwd(f, argnums=1)(x, u)


def analytic_linearization(p: PlantParams, at: str = "upright") -> LinearModel:
    """The hand-derived linear model (closed form in the module docstring), float64.

    Independent of the JAX code path: used to check :func:`linearize`.

    Args:
      p: the plant.
      at: ``"upright"`` or ``"down"``.

    Returns:
      :class:`LinearModel`.
    """
    c0 = {"upright": -1.0, "down": 1.0}[at]
    m11 = p.J_a + p.m_p * p.l_a**2
    m12 = c0 * p.m_p * p.l_a * p.l_1
    m22 = pivot_inertia(p)
    det = m11 * m22 - m12**2
    k_u, k_th = motor_gains(p)
    d1, d2 = p.b_a + k_th, p.b_p
    kg = c0 * p.m_p * p.g * p.l_1  # stiffness of the alpha equation
    ks = p.k_s  # stiffness of the theta equation (the arm spring)
    # q_ddot = M0^-1 (-D q_dot - K q + B0 u),  M0^-1 = [[m22, -m12], [-m12, m11]] / det
    a = np.zeros((4, 4))
    a[0, 1] = a[2, 3] = 1.0
    a[1, 0] = -m22 * ks / det
    a[3, 0] = m12 * ks / det
    a[1, 1] = -m22 * d1 / det
    a[1, 2] = m12 * kg / det
    a[1, 3] = m12 * d2 / det
    a[3, 1] = m12 * d1 / det
    a[3, 2] = -m11 * kg / det
    a[3, 3] = -m11 * d2 / det
    b = np.array([[0.0], [m22 * k_u / det], [0.0], [-m12 * k_u / det]])
    return LinearModel(A=a, B=b, C=C_ANGLES.copy(), D=np.zeros((2, 1)), x_eq=equilibrium(at))


def ctrb_rank(model: LinearModel) -> int:
    """The rank of the controllability matrix ``[B, AB, A^2 B, A^3 B]``.

    Args:
      model: a linear model.

    Returns:
      the rank (4: controllable).
    """
    import control

    return int(np.linalg.matrix_rank(control.ctrb(model.A, model.B)))


def obsv_rank(model: LinearModel) -> int:
    """The rank of the observability matrix ``[C; CA; CA^2; CA^3]``.

    Args:
      model: a linear model.

    Returns:
      the rank (4: observable from ``y``).
    """
    import control

    return int(np.linalg.matrix_rank(control.obsv(model.A, model.C)))
