r"""Nonlinear model predictive control (MPC): box-constrained iLQR over a receding horizon.

At every sample (period :math:`T_s`, the loop's ``ctrl_dt``) the controller solves, from
its estimate :math:`\hat x` of the state, the finite-horizon problem

.. math::
    \min_{|u_k| \le V_{max}} \; \sum_{k=0}^{N-1} \tfrac12 \|r(x_k, u_k)\|^2
        + \tfrac{w_N}{2}\, e(x_N)^T P\, e(x_N),
    \qquad x_{k+1} = f_m(x_k, u_k),\ x_0 = \hat x,

with a fixed number of iterations of :func:`ripjax.ilqr.ilqr` warm-started from the
previous sample's plan shifted by one sample (its last input repeated), and applies the
first input :math:`u_0` (held for the sample). :math:`f_m` is ``substeps`` RK4 steps of
the MPC's own model (``gains.model``: the plant preset given alongside, or another one,
``[mpc] model``: model mismatch) over one sample, so the horizon is :math:`N T_s`.

Running cost (one sample), on the upright error measured through :math:`\sin, \cos` (so it is
periodic in :math:`\alpha` and smooth through the hanging position):

.. math::
    \|r\|^2 = w_\theta (\theta - \theta_{ref})^2 + w_{\dot\theta}\dot\theta^2
        + w_\alpha \big(\sin^2\alpha + (1 + \cos\alpha)^2\big) + w_{\dot\alpha}\dot\alpha^2
        + w_E \big((E - E_{up}) / E_{up}\big)^2 + r\,u^2 ,

where :math:`\sin^2\alpha + (1+\cos\alpha)^2 = 2 (1 + \cos\alpha) \approx \mathrm{wrap}(\alpha - \pi)^2`
near the upright and :math:`E` is the pendulum energy (:func:`ripjax.dynamics.pendulum_energy`)
of the model. Terminal cost: ``P`` is the stabilizing solution of the discrete Riccati
equation of the model's upright linearization, ZOH at :math:`T_s`, for the same weights
:math:`Q = \mathrm{diag}(w_\theta, w_{\dot\theta}, w_\alpha, w_{\dot\alpha})`, ``R = r``
(designed once, at build), on the error
:math:`e = (\theta - \theta_{ref}, \dot\theta, \mathrm{wrap}(\alpha - \pi), \dot\alpha)`: near
the upright the tail of the horizon is priced at the infinite-horizon LQR cost-to-go,
which makes swing-up and balance one law (no supervisor, no switch). ``w_N`` scales it.

The voltage limit is a constraint of the problem, :math:`|u_k| \le V_{max}` at every step
of the plan, handled inside iLQR's backward pass (the clamped box QP, Tassa et al. 2014),
and the command is within it at every sample.

Input: the encoder angles ``obs.y`` and their filtered differences, the velocity filter
of the rig loops (:mod:`ripjax.export.rig`):
:math:`v_k = a v_{k-1} + (1 - a)\,\Delta y_k / T_s`, :math:`a = e^{-2\pi f_c T_s}`
(the pendulum difference wrapped), zero velocities at the first sample. From an exact
rest at the hanging equilibrium the cost is stationary (every gradient is zero there), so
the first plan is the constant ``u_seed`` [V], which starts the swing.

The horizon ``N``, the iteration count and the RK4 substeps are static (they shape the
compiled program: :func:`mpc_controller`'s arguments); the weights, the model, the
voltage limit and the filter cut-off are gains leaves (tunable inside ``jit``). The
model's input delay is not modelled by the MPC.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..dynamics import pendulum_energy, upright_energy, wrap_angle
from ..ilqr import ilqr, total_cost
from ..integrate import derivative, rk4_step
from ..params import PlantParams
from .base import Controller
from .swingup import nominal_model

__all__ = ["MpcGains", "MpcState", "MPC_DEFAULTS", "mpc_gains", "mpc_controller", "mpc_model_step",
           "mpc_residuals", "rk4_jacobians", "terminal_matrix", "warm_start"]  # fmt: skip

# Defaults of the [mpc] table (closed_loop); weights per sample, on (theta, theta_dot,
# alpha, alpha_dot) [1/rad^2, s^2/rad^2], energy (dimensionless), r [1/V^2].
MPC_DEFAULTS = {
    "horizon": 50, "iterations": 2, "substeps": 1,
    "w_theta": 1.0, "w_theta_dot": 0.01, "w_alpha": 10.0, "w_alpha_dot": 0.01, "w_energy": 0.0,
    "r": 0.01, "w_terminal": 1.0, "u_seed": 1.0, "vel_cutoff_hz": 50.0,
}  # fmt: skip


ENGAGE_ANGLE = float(np.deg2rad(30.0))  # record()["mode"] is 1 within this of upright [rad]


class MpcGains(NamedTuple):  # of mpc_controller (module docstring)
    model: PlantParams  # the MPC's own plant model (float64)
    w_theta: Any  # running weight on theta - theta_ref [1/rad^2]
    w_theta_dot: Any  # [s^2/rad^2]
    w_alpha: Any  # on sin^2(alpha) + (1 + cos(alpha))^2
    w_alpha_dot: Any  # [s^2/rad^2]
    w_energy: Any  # on ((E - E_up) / E_up)^2
    r: Any  # on u^2 [1/V^2]
    w_terminal: Any  # scale of the terminal LQR cost
    P: Any  # (4, 4) terminal matrix: the DARE solution for (Q, r) at ts
    K_lqr: Any  # (4,) the LQR gain of that design, u = -K_lqr e [V/rad, V s/rad, ...]
    v_max: Any  # the voltage constraint |u| <= v_max [V]
    u_seed: Any  # the first plan's constant input [V]
    vel_cutoff_hz: Any  # the velocity filter's cut-off f_c [Hz]
    ts: Any  # the sample time T_s [s]
    theta_ref: Any  # arm angle reference [rad]


class MpcState(NamedTuple):
    U: Any  # (N,) the plan of the last sample [V]
    X: Any  # (N + 1, 4) its predicted states
    K: Any  # (N, 4) its feedback gains (iLQR's last backward pass)
    y_prev: Any  # (2,) the last measured angles [rad]
    v: Any  # (2,) the velocity estimates [rad/s]
    cost: Any  # the plan's cost
    mode: Any  # int32: 1 while the measured pendulum is within ENGAGE_ANGLE of upright
    started: Any  # bool: a first measurement has been taken


def terminal_matrix(model: PlantParams, q, r: float, ts: float) -> tuple[np.ndarray, np.ndarray]:
    """The terminal matrix ``P`` (module docstring) and its LQR gain, float64 NumPy.

    Args:
      model: the MPC's model.
      q: the 4 running weights on ``(theta, theta_dot, alpha, alpha_dot)``.
      r: the running weight on ``u^2`` [1/V^2], > 0.
      ts: the sample time [s].

    Returns:
      ``(P, K)``: the ``(4, 4)`` stabilizing DARE solution of the ZOH upright linearization at
      ``ts`` and the gain ``K`` (4,) of ``u = -K e``.
    """
    import scipy.linalg

    from .lqg import lqr_design

    d = lqr_design(model, np.diag(q), [[r]], Ts=ts, discrete=True)
    p = scipy.linalg.solve_discrete_are(d.Ad, d.Bd, np.diag(q), np.array([[r]]))
    return 0.5 * (p + p.T), d.K


def mpc_gains(model: PlantParams, ts: float, *, v_max: float | None = None, theta_ref: float = 0.0,
              **weights) -> MpcGains:  # fmt: skip
    """Gains of :func:`mpc_controller`.

    Args:
      model: the MPC's model.
      ts: the sample time [s].
      v_max: the voltage constraint [V] (None: the model's ``V_max``).
      theta_ref: the arm reference [rad].
      weights: the numeric keys of :data:`MPC_DEFAULTS` but the static three (defaults there).

    Returns:
      an :class:`MpcGains` (float64 leaves).
    """
    w = {k: float(v) for k, v in MPC_DEFAULTS.items() if k not in ("horizon", "iterations", "substeps")}
    unknown = set(weights) - set(w)
    if unknown:
        raise ValueError(f"unknown MPC setting(s): {', '.join(sorted(unknown))}")
    w.update({k: float(v) for k, v in weights.items()})
    if not w["r"] > 0:
        raise ValueError(f"r must be > 0 (the voltage weight), got {w['r']}")
    q = [w["w_theta"], w["w_theta_dot"], w["w_alpha"], w["w_alpha_dot"]]
    P, K = terminal_matrix(model, q, w["r"], ts)
    v_max = float(model.V_max) if v_max is None else float(v_max)
    f64 = lambda v: jnp.asarray(v, jnp.float64)  # noqa: E731
    return MpcGains(model=nominal_model(model), P=f64(P), K_lqr=f64(K), v_max=f64(v_max), ts=f64(ts),
                    theta_ref=f64(theta_ref), **{k: f64(v) for k, v in w.items()})  # fmt: skip


def mpc_model_step(gains: MpcGains, x, u, substeps: int):
    """The MPC's discrete model :math:`f_m`: ``substeps`` RK4 steps of ``gains.model`` over ``gains.ts``.

    Args:
      gains: the MPC's gains (its model, ``ts``).
      x: the state ``(4,)`` [rad, rad/s].
      u: the voltage held over the sample [V].
      substeps: RK4 steps per sample (a Python int).

    Returns:
      the state one sample later, ``(4,)``.
    """
    h = gains.ts / substeps
    xs = (x[0], x[1], x[2], x[3])
    for _ in range(substeps):
        xs = rk4_step(gains.model, xs, u, jnp.zeros((), x.dtype), h)
    return jnp.stack(xs)


def rk4_jacobians(gains: MpcGains, X, U, substeps: int):
    r"""The exact Jacobians of :func:`mpc_model_step` along a trajectory, from the vector field's.

    For one RK4 step with stage points :math:`x_1 = x`, :math:`x_2 = x + \tfrac h2 k_1`,
    :math:`x_3 = x + \tfrac h2 k_2`, :math:`x_4 = x + h k_3` and the vector field's Jacobians
    :math:`F_i, g_i` there (``jax.jacfwd`` of :func:`ripjax.integrate.derivative`, one
    evaluation per stage), the chain rule through the stages,
    :math:`M_1 = F_1`, :math:`M_2 = F_2 (I + \tfrac h2 M_1)`, :math:`M_3 = F_3 (I + \tfrac h2 M_2)`,
    :math:`M_4 = F_4 (I + h M_3)` (and the same for the input column), gives
    :math:`A = I + \tfrac h6 (M_1 + 2 M_2 + 2 M_3 + M_4)`; substeps multiply. The same
    numbers as ``jax.jacfwd`` of the RK4 step to round-off, at a fraction of the compile time
    (the vector field is differentiated once, not through four nested stages).

    Args:
      gains: the MPC's gains (its model, ``ts``).
      X: the states (N, 4) [rad, rad/s].
      U: the inputs (N,) [V].
      substeps: RK4 steps per sample (a Python int).

    Returns:
      ``(A, B)``: shapes ``(N, 4, 4)`` and ``(N, 4)``.
    """
    h = gains.ts / substeps

    def vf(x, u):
        return jnp.stack(derivative(gains.model, (x[0], x[1], x[2], x[3]), u, jnp.zeros((), x.dtype)))

    jac = jax.vmap(jax.jacfwd(vf, argnums=(0, 1)), in_axes=(0, None))  # over the 4 stage points

    def one(x, u):
        eye = jnp.eye(4, dtype=x.dtype)
        A, B = eye, jnp.zeros(4, x.dtype)
        for _ in range(substeps):
            k1 = vf(x, u)
            k2 = vf(x + 0.5 * h * k1, u)
            k3 = vf(x + 0.5 * h * k2, u)
            pts = jnp.stack([x, x + 0.5 * h * k1, x + 0.5 * h * k2, x + h * k3])
            F, g = jac(pts, u)
            m1, n1 = F[0], g[0]
            m2, n2 = F[1] @ (eye + 0.5 * h * m1), F[1] @ (0.5 * h * n1) + g[1]
            m3, n3 = F[2] @ (eye + 0.5 * h * m2), F[2] @ (0.5 * h * n2) + g[2]
            m4, n4 = F[3] @ (eye + h * m3), F[3] @ (h * n3) + g[3]
            a = eye + (h / 6.0) * (m1 + 2.0 * m2 + 2.0 * m3 + m4)
            b = (h / 6.0) * (n1 + 2.0 * n2 + 2.0 * n3 + n4)
            A, B = a @ A, a @ B + b
            x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + vf(x + h * k3, u))
        return A, B

    return jax.vmap(one)(X, U)


def mpc_residuals(gains: MpcGains):
    """The running and terminal residuals of the MPC's cost (module docstring).

    Args:
      gains: the MPC's gains.

    Returns:
      ``(running, terminal)``: ``running(x, u) -> r`` (7,), ``terminal(x) -> r_N`` (4,).
    """
    e_up = upright_energy(gains.model)
    # P = L L^T: e^T P e = |L^T e|^2 (P is positive definite: the DARE of a controllable pair, r > 0)
    lt = jnp.linalg.cholesky(gains.P).T

    def running(x, u):
        s, c = jnp.sin(x[2]), jnp.cos(x[2])
        e_n = (pendulum_energy(gains.model, x) - e_up) / e_up
        return jnp.stack([
            jnp.sqrt(gains.w_theta) * (x[0] - gains.theta_ref), jnp.sqrt(gains.w_theta_dot) * x[1],
            jnp.sqrt(gains.w_alpha) * s, jnp.sqrt(gains.w_alpha) * (1.0 + c), jnp.sqrt(gains.w_alpha_dot) * x[3],
            jnp.sqrt(gains.w_energy) * e_n, jnp.sqrt(gains.r) * u,
        ])  # fmt: skip

    def terminal(x):
        return jnp.sqrt(gains.w_terminal) * (lt @ _error(gains, x))

    return running, terminal


def _error(gains: MpcGains, x):
    """The deviation from the upright, ``(theta - theta_ref, theta_dot, wrap(alpha - pi), alpha_dot)``."""
    return jnp.stack([x[0] - gains.theta_ref, x[1], wrap_angle(x[2] - jnp.pi), x[3]])


def warm_start(gains: MpcGains, cstate: MpcState, f, running, terminal, x_hat):
    r"""The first guess of this sample's plan: the cheaper of two rollouts from ``x_hat``.

    Both are affine policies in the state difference :math:`d(x, \bar x)` (its
    :math:`\alpha` entry wrapped), :math:`u_k = \mathrm{clip}(\bar u_k + K_k d(x_k, \bar x_k))`,
    run as one ``vmap`` of one scan: (a) the last plan's policy shifted by one sample
    (:math:`\bar u_{k+1}, \bar x_{k+1}, K_{k+1}`), its last step the terminal LQR law (at the
    first sample: the constant ``u_seed``, no feedback); (b) the LQR law
    :math:`u = \mathrm{clip}(-K_{lqr} e(x))` over the whole horizon (:math:`\bar u = 0`,
    :math:`\bar x` the upright), which wins near the upright after a disturbance the plan did
    not foresee.

    Args:
      gains: the MPC's gains.
      cstate: the controller state (the last plan).
      f: the MPC's discrete model.
      running: the running residual.
      terminal: the terminal residual.
      x_hat: the state estimate (4,).

    Returns:
      ``(X0, U0)``: the chosen rollout's states (N + 1, 4) and inputs (N,), within the voltage limit.
    """
    lo, hi = -gains.v_max, gains.v_max
    X, U, K = cstate.X, cstate.U, cstate.K
    dt = x_hat.dtype
    k_lqr = -gains.K_lqr.astype(dt)
    top = jnp.stack([gains.theta_ref, 0.0, jnp.pi, 0.0]).astype(dt)
    Xs = jnp.concatenate([X[1:-1], X[-1:]])  # (N, 4): the nominal state of step k is x_{k+1}
    Us = jnp.concatenate([U[1:], (k_lqr @ _error(gains, X[-1]))[None]])
    Ks = jnp.concatenate([K[1:], k_lqr[None]])
    started = cstate.started
    Xbar = jnp.stack([Xs, jnp.broadcast_to(top, Xs.shape)])
    Ubar = jnp.stack([jnp.where(started, Us, U), jnp.zeros_like(U)])
    Kbar = jnp.stack([jnp.where(started, Ks, 0.0 * K), jnp.broadcast_to(k_lqr, K.shape)])

    def policy(xb, ub, kb):
        def body(x, inp):
            xk, uk, kk = inp
            d = x - xk
            d = jnp.stack([d[0], d[1], wrap_angle(d[2]), d[3]])
            u = jnp.clip(uk + kk @ d, lo, hi)
            return f(x, u), (x, u)

        xn, (xs, us) = jax.lax.scan(body, x_hat, (xb, ub, kb))
        return jnp.concatenate([xs, xn[None]]), us

    Xc, Uc = jax.vmap(policy)(Xbar, Ubar, Kbar)
    J = jax.vmap(lambda xx, uu: total_cost(running, terminal, xx, uu))(Xc, Uc)
    i = jnp.where(J[0] <= J[1], 0, 1)
    return Xc[i], Uc[i]


@functools.cache
def mpc_controller(horizon: int = 50, iterations: int = 2, substeps: int = 1) -> Controller:
    """The MPC (module docstring): ``horizon`` samples, ``iterations`` iLQR iterations per sample.

    Args:
      horizon: the number of samples ``N`` of the plan (>= 2).
      iterations: iLQR iterations per sample (>= 1).
      substeps: RK4 steps of the model per sample (>= 1).

    Returns:
      the :class:`~ripjax.controllers.base.Controller` (``record``: ``mode``, 1 within
      :data:`ENGAGE_ANGLE` of upright, as the engine's swing-up time reads it; the plan's
      ``cost``; the velocity estimates ``v_theta``, ``v_alpha``).
    """

    def init(gains, x0):
        dtype = jnp.asarray(x0).dtype
        return MpcState(U=jnp.full((horizon,), gains.u_seed, dtype), X=jnp.zeros((horizon + 1, 4), dtype),
                        K=jnp.zeros((horizon, 4), dtype), y_prev=jnp.zeros(2, dtype),
                        v=jnp.zeros(2, dtype), cost=jnp.zeros((), dtype), mode=jnp.zeros((), jnp.int32),
                        started=jnp.zeros((), bool))  # fmt: skip

    def step(gains, cstate, obs, t):
        del t
        y = jnp.asarray(obs.y)
        dtype = y.dtype
        a = jnp.exp(-2.0 * jnp.pi * gains.vel_cutoff_hz * gains.ts)
        dy = jnp.stack([y[0] - cstate.y_prev[0], wrap_angle(y[1] - cstate.y_prev[1])])
        v = jnp.where(cstate.started, a * cstate.v + (1.0 - a) * dy / gains.ts, jnp.zeros(2, dtype))
        x_hat = jnp.stack([y[0], v[0], y[1], v[1]])
        f = lambda x, u: mpc_model_step(gains, x, u, substeps)  # noqa: E731
        running, terminal = mpc_residuals(gains)
        X0, U0 = warm_start(gains, cstate, f, running, terminal, x_hat)
        res = ilqr(f, running, terminal, x_hat, U0, -gains.v_max, gains.v_max, iterations, X0=X0,
                   linearize=lambda X, U: rk4_jacobians(gains, X, U, substeps))  # fmt: skip
        u = jnp.clip(res.U[0], -gains.v_max, gains.v_max)
        mode = (jnp.abs(wrap_angle(y[1] - jnp.pi)) < ENGAGE_ANGLE).astype(jnp.int32)
        return u, MpcState(U=res.U, X=res.X, K=res.K, y_prev=y, v=v, cost=res.J, mode=mode,
                           started=jnp.ones((), bool))  # fmt: skip

    def record(cstate):
        return {"mode": cstate.mode, "cost": cstate.cost, "v_theta": cstate.v[0], "v_alpha": cstate.v[1]}

    return Controller(init=init, step=step, record=record, name="mpc")
