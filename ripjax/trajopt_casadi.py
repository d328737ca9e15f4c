r"""An independent cross-check of :mod:`ripjax.trajopt`: the same minimum-time problem as a
CasADi NLP solved by IPOPT (needs ``casadi``: ``pip install "ripjax[trajopt]"``).

Written apart from the JAX model: the equations of motion are derived here by CasADi's
own differentiation from the energies of ``docs/model.md`` (no line of
:mod:`ripjax.dynamics` or :mod:`ripjax.integrate` is used). With the pendulum's centre of
mass :math:`p = l_a \hat r + l_1(\sin\alpha\,\hat t - \cos\alpha\,\hat z)` and its angular
velocity in body axes :math:`(\dot\alpha, \dot\theta\sin\alpha, -\dot\theta\cos\alpha)`,

.. math::

    T = \tfrac12 J_a\dot\theta^2 + \tfrac12 m_p |\dot p|^2
        + \tfrac12 J_p(\dot\alpha^2 + \sin^2\alpha\,\dot\theta^2),
    \qquad U = m_p g l_1 (1 - \cos\alpha),

and Lagrange's equations :math:`M(q)\ddot q = Q - \dot M \dot q + \partial(T - U)/\partial q`
with :math:`M = \partial^2 T/\partial\dot q^2` and the generalized forces
:math:`Q = (\tau - b_a\dot\theta - c_a\tanh(\dot\theta/\omega_c) - k_s(\theta - \theta_s),\;
-b_p\dot\alpha - c_p\tanh(\dot\alpha/\omega_c))`, :math:`\tau = \eta_g K_g \eta_m k_t
(V_a - K_g k_m\dot\theta)/R_m`, :math:`V_a = \mathrm{clip}(V + V_{off}, \pm V_{max})`.

Discretization: the same ``n`` equal intervals of ``T/n`` with one voltage each as the JAX
solver, each cut into ``sub`` Hermite-Simpson collocation segments (separated form: the
states at the segment ends and midpoints are NLP variables):

.. math::

    x_m = \tfrac12(x_i + x_{i+1}) + \tfrac{h}{8}(f_i - f_{i+1}), \qquad
    x_{i+1} = x_i + \tfrac h6 (f_i + 4 f_m + f_{i+1}),

a fourth-order rule (as RK4) but a different one: the two solvers discretize the same
control problem with different integrators, so their ``T`` differ by the integration
errors only. Terminal conditions, voltage bound and arm bound (imposed at every
collocation point) as in :mod:`ripjax.trajopt`. IPOPT starts from its own guess: the
pendulum angle linear from 0 to the target, the rates its derivative, the voltage zero.
"""

from __future__ import annotations

import time

import numpy as np

from .params import FIELDS, PlantParams

__all__ = ["casadi_available", "min_time_casadi"]


def casadi_available() -> bool:
    """Whether ``casadi`` can be imported.

    Returns:
      ``True`` when the optional dependency is installed.
    """
    try:
        import casadi  # noqa: F401
    except ImportError:
        return False
    return True


def _vector_field(ca, p: PlantParams):
    """A CasADi function ``f(x, V) -> dx/dt`` derived from the energies (module docstring)."""
    q = ca.SX.sym("q", 2)
    qd = ca.SX.sym("qd", 2)
    V = ca.SX.sym("V")
    th, al = q[0], q[1]
    r_hat = ca.vertcat(ca.cos(th), ca.sin(th), 0)
    t_hat = ca.vertcat(-ca.sin(th), ca.cos(th), 0)
    z_hat = ca.vertcat(0, 0, 1)
    pos = p.l_a * r_hat + p.l_1 * (ca.sin(al) * t_hat - ca.cos(al) * z_hat)
    vel = ca.jtimes(pos, q, qd)
    w_body = ca.vertcat(qd[1], qd[0] * ca.sin(al), -qd[0] * ca.cos(al))
    T = (0.5 * p.J_a * qd[0] ** 2 + 0.5 * p.m_p * ca.dot(vel, vel)
         + 0.5 * p.J_p * (w_body[0] ** 2 + w_body[1] ** 2))  # zero inertia about the rod  # fmt: skip
    U = p.m_p * p.g * p.l_1 * (1 - ca.cos(al))
    Lag = T - U
    M = ca.hessian(T, qd)[0]
    dL_dqd = ca.gradient(Lag, qd)
    dL_dq = ca.gradient(Lag, q)
    coriolis = ca.jtimes(dL_dqd, q, qd)  # d/dt dL/dqd = M qdd + (d^2 L / dqd dq) qd
    v_app = ca.fmin(ca.fmax(V + p.V_off, -p.V_max), p.V_max)
    tau = p.eta_g * p.K_g * p.eta_m * p.k_t * (v_app - p.K_g * p.k_m * qd[0]) / p.R_m
    Q = ca.vertcat(tau - p.b_a * qd[0] - p.c_a * ca.tanh(qd[0] / p.omega_c) - p.k_s * (th - p.theta_s),
                   -p.b_p * qd[1] - p.c_p * ca.tanh(qd[1] / p.omega_c))  # fmt: skip
    qdd = ca.solve(M, Q + dL_dq - coriolis)
    x = ca.vertcat(q[0], qd[0], q[1], qd[1])
    xdot = ca.vertcat(qd[0], qdd[0], qd[1], qdd[1])
    return ca.Function("f", [x, V], [xdot])


def min_time_casadi(p: PlantParams, n: int = 60, sub: int = 4, theta_max: float | None = None,
                    alpha_target: float = np.pi, T_guess: float = 0.5, tol: float = 1e-8,
                    max_iter: int = 3000) -> dict:  # fmt: skip
    """Solve the minimum-time swing-up with CasADi + IPOPT (module docstring).

    Args:
      p: the plant (one, Python floats).
      n: voltage intervals (as :class:`ripjax.trajopt.MinTimeConfig`'s ``n``).
      sub: Hermite-Simpson segments per interval.
      theta_max: the arm bound [rad] (``None``: free).
      alpha_target: the upright angle to reach, ``pi`` or ``-pi`` [rad].
      T_guess: the initial guess of ``T`` [s].
      tol: IPOPT's ``tol``.
      max_iter: IPOPT's ``max_iter``.

    Returns:
      ``{"T" [s], "t" (n+1,), "V" (n,), "x" (n+1, 4) at the interval ends, "converged"
      (IPOPT's "Solve_Succeeded"), "status", "iterations", "solve_s"}``.
    """
    import casadi as ca

    if p.residual is not None:
        raise ValueError("the CasADi cross-check models the physical plant only; this plant has a learned residual")
    p = PlantParams(*(float(getattr(p, f)) for f in FIELDS))
    f = _vector_field(ca, p)
    m = n * sub
    opti = ca.Opti()
    T = opti.variable()
    X = opti.variable(4, m + 1)
    Xm = opti.variable(4, m)
    V = opti.variable(n)
    h = T / m
    opti.minimize(T)
    opti.subject_to(X[:, 0] == 0)
    for i in range(m):
        v = V[i // sub]
        f0, f1 = f(X[:, i], v), f(X[:, i + 1], v)
        fm = f(Xm[:, i], v)
        opti.subject_to(Xm[:, i] == 0.5 * (X[:, i] + X[:, i + 1]) + h / 8 * (f0 - f1))
        opti.subject_to(X[:, i + 1] == X[:, i] + h / 6 * (f0 + 4 * fm + f1))
    opti.subject_to(X[2, m] == alpha_target)
    opti.subject_to(X[1, m] == 0)
    opti.subject_to(X[3, m] == 0)
    opti.subject_to(opti.bounded(-p.V_max, V, p.V_max))
    opti.subject_to(opti.bounded(0.05 * T_guess, T, 20.0 * T_guess))
    if theta_max is not None:
        opti.subject_to(opti.bounded(-theta_max, X[0, :], theta_max))
        opti.subject_to(opti.bounded(-theta_max, Xm[0, :], theta_max))
    s = np.linspace(0, 1, m + 1)
    opti.set_initial(T, T_guess)
    opti.set_initial(X[2, :], alpha_target * s)
    opti.set_initial(X[3, :], alpha_target / T_guess * np.ones(m + 1))
    opti.set_initial(Xm[2, :], alpha_target * 0.5 * (s[1:] + s[:-1]))
    opti.set_initial(Xm[3, :], alpha_target / T_guess * np.ones(m))
    opti.set_initial(V, 0.0)
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "tol": tol, "max_iter": max_iter,
                                                 "sb": "yes", "mu_strategy": "adaptive"})  # fmt: skip
    t0 = time.perf_counter()
    try:
        sol = opti.solve()
        ok = True
        get = sol.value
    except RuntimeError:  # not converged: report the last iterate, flagged
        ok = False
        get = opti.debug.value
    stats = opti.stats()
    Tv = float(get(T))
    return {"T": Tv, "t": Tv * np.arange(n + 1) / n, "V": np.asarray(get(V), float).reshape(-1),
            "x": np.asarray(get(X), float).T[::sub], "converged": ok and stats.get("return_status") == "Solve_Succeeded",
            "status": str(stats.get("return_status")), "iterations": int(stats.get("iter_count", -1)),
            "solve_s": time.perf_counter() - t0}  # fmt: skip
