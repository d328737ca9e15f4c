r"""Box-constrained iLQR (iterative LQR, Gauss-Newton DDP) for one input, in JAX.

The problem, over ``N`` steps of a discrete model :math:`x_{k+1} = f(x_k, u_k)` from a given
:math:`x_0`:

.. math::
    \min_{u_0..u_{N-1}} \; J = \sum_{k=0}^{N-1} \tfrac12 \|r(x_k, u_k)\|^2
        + \tfrac12 \|r_N(x_N)\|^2
    \qquad \text{s.t.} \quad u_{lo} \le u_k \le u_{hi},

with the costs given as residuals ``r`` and ``r_N`` (any length), so that the cost
Hessians are taken in their Gauss-Newton form :math:`J_r^T J_r` (positive semidefinite
by construction: a cost like :math:`1 + \cos\alpha` has an indefinite Hessian, its
residual form :math:`(\sin\alpha, 1 + \cos\alpha)` does not).

One iteration (Li & Todorov 2004; the box as in Tassa, Mansard & Todorov 2014,
"Control-limited differential dynamic programming"):

1. linearize along the current trajectory: :math:`A_k = \partial f / \partial x`,
   :math:`B_k = \partial f / \partial u` (``jax.jacfwd``), and the residuals;
2. backward pass from :math:`V_x = J_N^T r_N`, :math:`V_{xx} = J_N^T J_N`:

   .. math::
       Q_x = l_x + A^T V_x,\; Q_u = l_u + B^T V_x,\; Q_{xx} = l_{xx} + A^T V_{xx} A,\;
       Q_{uu} = l_{uu} + B^T V_{xx} B + \mu,\; Q_{ux} = l_{ux} + B^T V_{xx} A,

   the step the box allows, :math:`k = \mathrm{clip}(-Q_u / Q_{uu},\ u_{lo} - u,\ u_{hi} - u)`
   (the exact box QP for one input), and the feedback :math:`K = -Q_{ux} / Q_{uu}`,
   zeroed where the bound is active (the "clamped" rule: a saturated input does not
   respond to a state deviation);
   :math:`V_x = Q_x + K^T Q_{uu} k + K^T Q_u + Q_{ux}^T k`,
   :math:`V_{xx} = Q_{xx} + K^T Q_{uu} K + K^T Q_{ux} + Q_{ux}^T K`;
3. forward pass for each step length :math:`a` of a fixed list (all at once, ``vmap``):
   :math:`u_k = \mathrm{clip}(\bar u_k + a k_k + K_k (x_k - \bar x_k), u_{lo}, u_{hi})`,
   :math:`x_{k+1} = f(x_k, u_k)`; the trajectory of least cost is kept, the old one if
   none is better (the cost never increases). The regularization :math:`\mu` (Levenberg-
   Marquardt) is divided by ``MU_FACTOR`` after an iteration that lowered the cost (not
   below the given ``mu``) and multiplied by it after one that did not (at most ``MU_MAX``),
   which turns a failed Gauss-Newton step into a shorter, gradient-like one.

The iteration count is fixed (``lax.scan``), so the solver has the same cost for every
member of a ``vmap`` and inside a controller's step. Every input stays within the box at
every iteration (the forward pass clips), not only at convergence.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["IlqrResult", "ILQR_STEPS", "rollout", "total_cost", "ilqr"]

ILQR_STEPS = (1.0, 0.5, 0.25, 0.1, 0.03)  # the forward pass's step lengths a, tried at once
MU_FACTOR, MU_MAX = 10.0, 1e8  # the regularization: times (or over) this per iteration; at most


class IlqrResult(NamedTuple):
    """What :func:`ilqr` returns: the trajectory ``X`` (N+1, n), the inputs ``U`` (N,), its
    cost ``J``, the feedback gains ``K`` (N, n) of the last backward pass and the cost
    after each iteration, ``costs`` (iterations,)."""

    X: Any
    U: Any
    J: Any
    K: Any
    costs: Any


def rollout(f: Callable, x0, U):
    """The states of the model ``f`` from ``x0`` under the inputs ``U``.

    Args:
      f: the discrete model, ``f(x, u) -> x_next``.
      x0: the start state, shape ``(n,)``.
      U: the inputs, shape ``(N,)``.

    Returns:
      the states ``X``, shape ``(N + 1, n)``: ``X[0] = x0``, ``X[k + 1] = f(X[k], U[k])``.
    """

    def body(x, u):
        xn = f(x, u)
        return xn, xn

    _, xs = jax.lax.scan(body, x0, U)
    return jnp.concatenate([x0[None], xs], axis=0)


def total_cost(running: Callable, terminal: Callable, X, U):
    r"""The cost :math:`J` of a trajectory (module docstring).

    Args:
      running: the running residual, ``running(x, u) -> r`` (a vector).
      terminal: the terminal residual, ``terminal(x) -> r_N``.
      X: the states, shape ``(N + 1, n)``.
      U: the inputs, shape ``(N,)``.

    Returns:
      :math:`\sum_k \tfrac12 \|r(x_k, u_k)\|^2 + \tfrac12 \|r_N(x_N)\|^2`, a scalar.
    """
    r = jax.vmap(running)(X[:-1], U)
    rn = terminal(X[-1])
    return 0.5 * jnp.sum(r * r) + 0.5 * jnp.sum(rn * rn)


def _backward(A, B, lx, lu, lxx, luu, lux, vx, vxx, U, u_lo, u_hi, mu):
    """The backward pass (module docstring, step 2): ``(k (N,), K (N, n))``."""

    def body(carry, inp):
        vx, vxx = carry
        a, b, lx_, lu_, lxx_, luu_, lux_, u = inp
        qx = lx_ + a.T @ vx
        qu = lu_ + b @ vx
        qxx = lxx_ + a.T @ vxx @ a
        quu = luu_ + b @ vxx @ b + mu
        qux = lux_ + b @ vxx @ a
        k_free = -qu / quu
        k = jnp.clip(k_free, u_lo - u, u_hi - u)
        clamped = k != k_free
        K = jnp.where(clamped, jnp.zeros_like(qux), -qux / quu)
        vx_n = qx + K * (quu * k) + K * qu + qux * k
        vxx_n = qxx + quu * jnp.outer(K, K) + jnp.outer(K, qux) + jnp.outer(qux, K)
        return (vx_n, 0.5 * (vxx_n + vxx_n.T)), (k, K)

    _, (k, K) = jax.lax.scan(body, (vx, vxx), (A, B, lx, lu, lxx, luu, lux, U), reverse=True)
    return k, K


def _forward(f, x0, X, U, k, K, a, u_lo, u_hi):
    """The forward pass at step length ``a`` (module docstring, step 3): ``(X, U)``."""

    def body(x, inp):
        xb, ub, kk, KK = inp
        u = jnp.clip(ub + a * kk + KK @ (x - xb), u_lo, u_hi)
        xn = f(x, u)
        return xn, (xn, u)

    _, (xs, us) = jax.lax.scan(body, x0, (X[:-1], U, k, K))
    return jnp.concatenate([x0[None], xs], axis=0), us


def ilqr(f: Callable, running: Callable, terminal: Callable, x0, U0, u_lo, u_hi, iterations: int,
         mu: float = 1e-6, linearize: Callable | None = None, X0=None):  # fmt: skip
    """Box-constrained iLQR (module docstring): ``iterations`` iterations from the inputs ``U0``.

    Args:
      f: the discrete model, ``f(x, u) -> x_next`` (differentiable).
      running: the running residual, ``running(x, u) -> r``.
      terminal: the terminal residual, ``terminal(x) -> r_N``.
      x0: the start state, shape ``(n,)``.
      U0: the first guess of the inputs, shape ``(N,)`` (clipped into the box first).
      u_lo: the lower input bound (a scalar).
      u_hi: the upper input bound (a scalar), ``> u_lo``.
      iterations: the number of iterations (a Python int, >= 1: the trip count is fixed).
      mu: the smallest regularization added to :math:`Q_{uu}`, the first one (in the unit of the
        cost per input squared; module docstring).
      linearize: ``linearize(X, U) -> (A (N, n, n), B (N, n))``, the model's Jacobians along
        ``X`` (N, n), ``U`` (N,); ``None``: ``jax.jacfwd`` of ``f`` (a model with a cheaper exact
        form passes it: :func:`ripjax.controllers.mpc.rk4_jacobians`).
      X0: the states of ``U0`` from ``x0`` (N + 1, n) where the caller has them (``U0`` then
        within the box already); ``None``: rolled out here.

    Returns:
      an :class:`IlqrResult`; every input within ``[u_lo, u_hi]``, the cost not above that of
      the clipped ``U0``.
    """
    dtype = jnp.result_type(x0)
    steps = jnp.asarray(ILQR_STEPS, dtype)
    jac_f = jax.vmap(jax.jacfwd(f, argnums=(0, 1))) if linearize is None else linearize
    jac_r = jax.vmap(jax.jacfwd(running, argnums=(0, 1)))
    jac_t = jax.jacfwd(terminal)
    U = jnp.clip(U0, u_lo, u_hi)
    X = rollout(f, x0, U) if X0 is None else X0
    J = total_cost(running, terminal, X, U)

    def iteration(carry, _):
        X, U, J, _K, mu_k = carry
        A, B = jac_f(X[:-1], U)
        r = jax.vmap(running)(X[:-1], U)
        jx, ju = jac_r(X[:-1], U)
        lx = jnp.einsum("kri,kr->ki", jx, r)
        lu = jnp.einsum("kr,kr->k", ju, r)
        lxx = jnp.einsum("kri,krj->kij", jx, jx)
        luu = jnp.einsum("kr,kr->k", ju, ju)
        lux = jnp.einsum("kr,kri->ki", ju, jx)
        rn, jn = terminal(X[-1]), jac_t(X[-1])
        k, K = _backward(A, B, lx, lu, lxx, luu, lux, jn.T @ rn, jn.T @ jn, U, u_lo, u_hi, mu_k)
        Xs, Us = jax.vmap(lambda a: _forward(f, x0, X, U, k, K, a, u_lo, u_hi))(steps)
        Js = jax.vmap(lambda xx, uu: total_cost(running, terminal, xx, uu))(Xs, Us)
        Js = jnp.where(jnp.isfinite(Js), Js, jnp.inf)
        i = jnp.argmin(Js)
        better = Js[i] < J
        X = jnp.where(better, Xs[i], X)
        U = jnp.where(better, Us[i], U)
        J = jnp.where(better, Js[i], J)
        mu_k = jnp.where(better, jnp.maximum(mu_k / MU_FACTOR, mu), jnp.minimum(mu_k * MU_FACTOR, MU_MAX))
        return (X, U, J, K, mu_k), J

    K0 = jnp.zeros((U.shape[0], x0.shape[0]), dtype)
    carry = (X, U, J, K0, jnp.asarray(mu, dtype))
    (X, U, J, K, _), costs = jax.lax.scan(iteration, carry, None, length=iterations)
    return IlqrResult(X=X, U=U, J=J, K=K, costs=costs)
