r"""Minimum-time swing-up: the least time in which a bounded voltage brings the pendulum
from hanging at rest to upright at rest (direct multiple shooting, solved in JAX).

The problem
    With the plant :math:`\dot x = f(x, V)` of :mod:`ripjax.dynamics` (state
    :math:`x = (\theta, \dot\theta, \alpha, \dot\alpha)` [rad, rad/s], ``alpha = 0`` hanging),

    .. math::

        \min_{T, V(\cdot)} T \quad\text{s.t.}\quad x(0) = 0,\;
        \alpha(T) = \pm\pi,\; \dot\alpha(T) = \dot\theta(T) = 0,\;
        |V(t)| \le V_{max},\; [\,|\theta(t)| \le \theta_{max}\,],

    ``theta(T)`` free (the optional arm bound is imposed at the nodes below). The sign of
    the upright target is the one the initial guess swings to (both are upright; for a
    plant symmetric under :math:`(\theta, \alpha, V) \to -(\theta, \alpha, V)`, which every
    preset is, both give the same ``T``).

Discretization
    Time is scaled, :math:`t = T s`, :math:`s \in [0, 1]`, cut into ``n`` equal intervals
    of :math:`h = T/n` [s]. The voltage is constant on each, :math:`V_k` [V]; the state at
    the nodes :math:`X_1 \dots X_n` is a decision variable (multiple shooting, :math:`X_0 = 0`)
    and each interval is integrated by ``substeps`` steps of the project's RK4
    (:func:`ripjax.integrate.plant_step`, the one plant step of the rollout):
    :math:`X_{k+1} = \Phi(X_k, V_k, h)`. Unknowns
    :math:`z = (\tau, u_0 \dots u_{n-1}, X_1 \dots X_n)` with

    .. math:: T = T_0 e^{\tau}, \qquad V_k = V_{max} u_k, \quad |u_k| \le 1

    (velocities scaled by :data:`VSCALE` inside ``z`` and the constraints;
    :math:`|\tau| \le \log 4` keeps ``T`` within a factor 4 of the guess). Equality
    constraints :math:`c(z) = 0`: the ``4 n`` continuity defects
    :math:`\Phi(X_k, V_k) - X_{k+1}` and the 3 terminal conditions; the box: the voltages,
    ``tau`` and, with ``theta_max``, ``|theta_k| <= theta_max`` at the nodes.

Solver (augmented Lagrangian with a log barrier, damped Newton steps)
    .. math::

        L_A(z) = e^{\tau} + \lambda^T c + \tfrac{\rho}{2}\lVert c\rVert^2
               - \mu \textstyle\sum_i \big[\log(hi_i - z_i) + \log(z_i - lo_i)\big].

    Each iteration takes one Levenberg-Marquardt-damped Newton step on :math:`L_A`: the
    Hessian is :math:`\sum_k \nu_k^T \nabla^2 \Phi_k + \rho J^T J + \nabla^2(e^\tau + B_\mu)`
    with :math:`\nu = \lambda + \rho c`; the interval Jacobians come from ``jax.jacfwd`` of
    one interval's 6 inputs :math:`(X_k, V_k, \tau)` (``vmap``-ed over the intervals) and
    the interval Hessians from central differences of those exact Jacobians (step
    :data:`FD_STEP`; ``jax.hessian`` of the RK4 substeps took minutes to compile on 2 CPU
    cores). :math:`H + \delta I` is factored by Cholesky; the step is cut to stay 0.5 % of
    the slack inside the box and accepted when :math:`L_A` falls by at least 1e-4 of the
    predicted amount; :math:`\delta` grows after a rejected step or a failed factorization
    (an indefinite :math:`H`) and shrinks after a good one. When the subproblem is solved
    (:math:`\lVert\nabla L_A\rVert_\infty \le 10\mu`) the multipliers are updated
    (:math:`\lambda \leftarrow \lambda + \rho c`), :math:`\mu` falls
    (:math:`\min(\mu/10, \mu^{1.5})`, down to ``MU_MIN``) and :math:`\rho` grows tenfold
    (up to ``RHO_MAX``) where :math:`\lVert c\rVert` fell by less than 4x; after
    :data:`INNER_MAX` steps without, only the multipliers are updated.

Convergence (reported, never assumed)
    :math:`\nabla L_A` is the gradient of the Lagrangian at the multiplier estimates
    (:math:`\nu` and the bound multipliers :math:`\mu/(hi_i - z_i)`, :math:`\mu/(z_i - lo_i)`,
    whose complementarity is :math:`\mu`), so the run has converged when ``violation``
    :math:`= \lVert c\rVert_\infty` (scaled units: rad and ``VSCALE`` rad/s) is below
    ``tol_constraint``, ``stationarity`` :math:`= \lVert\nabla L_A\rVert_\infty` below
    ``tol_kkt`` and :math:`\mu` is at ``MU_MIN``. ``bound_kkt`` (:func:`bound_kkt`) checks
    the sign of the saturated voltages' multipliers directly.

Initial guess
    :math:`T_0` is ``GUESS_FACTOR`` times the first time at which the energy pump
    :math:`V = -V_{max}\,\mathrm{sgn}(\dot\alpha\cos\alpha)` (``sgn(0) = +1``: a first kick),
    simulated at ``guess_dt``, brings the pendulum energy
    (:func:`ripjax.dynamics.pendulum_energy`) to the upright one; the upright target is on
    the side the pump reached; the nodes start with the pendulum angle linear from 0 to
    the target (its rate the slope), the arm at rest and ``V = 0`` (as IPOPT's start in
    :mod:`ripjax.trajopt_casadi`: inside the box, away from the bang-bang arcs).

Everything is pure JAX with static settings (:class:`MinTimeConfig`): :func:`min_time_swingup`
is jitted and ``jax.vmap`` of it over a batch of :class:`~ripjax.params.PlantParams` solves
each plant (:func:`min_time_swingup_batch`). :func:`switch_times` (NumPy) reads the
bang-bang structure off one solution. The input delay ``p.delay`` is not part of the
problem: from rest, a delayed command only shifts the motion (upright at ``T + delay``
after the command starts; exact where ``x = 0`` is an equilibrium at ``V = 0``).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .dynamics import pendulum_energy, upright_energy
from .integrate import plant_step, state_from_tuple, state_to_tuple
from .params import PlantParams

__all__ = ["MinTimeConfig", "MinTimeResult", "min_time_swingup", "min_time_swingup_batch", "switch_times",
           "bound_kkt", "VSCALE", "INNER_MAX"]  # fmt: skip

VSCALE = 10.0  # [rad/s]: the velocities' unit inside z and the constraints
INNER_MAX = 60  # Newton steps of one augmented-Lagrangian subproblem at most
SATURATED = 1.0 - 1e-6  # |V_k| >= SATURATED V_max: the interval is on the bound


@dataclasses.dataclass(frozen=True)
class MinTimeConfig:
    """Static settings of :func:`min_time_swingup` (hashable: one compilation each).

    n: voltage intervals; substeps: RK4 steps per interval; theta_max: the arm bound [rad]
    at the nodes (``None``: free); max_iter: Newton steps at most (all subproblems);
    tol_constraint: the largest constraint violation accepted (scaled: rad, ``VSCALE`` rad/s);
    tol_kkt: the largest stationarity :math:`\\lVert\\nabla L_A\\rVert_\\infty` accepted;
    guess_dt, guess_horizon: step and horizon [s] of the pump simulation that gives the
    initial guess.
    """

    n: int = 60
    substeps: int = 4
    theta_max: float | None = None
    max_iter: int = 1000
    tol_constraint: float = 1e-9
    tol_kkt: float = 1e-7
    guess_dt: float = 1e-3
    guess_horizon: float = 4.0

    def __post_init__(self):
        def bad(field, rule, value):
            raise ValueError(f"MinTimeConfig.{field} {rule}, got {value!r}")

        if not (isinstance(self.n, int) and self.n >= 4):
            bad("n", "must be an integer >= 4", self.n)
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            bad("substeps", "must be an integer >= 1", self.substeps)
        if self.theta_max is not None and not (np.isfinite(self.theta_max) and self.theta_max > 0):
            bad("theta_max", "must be None or a finite number > 0 [rad]", self.theta_max)
        if not (isinstance(self.max_iter, int) and self.max_iter >= 1):
            bad("max_iter", "must be an integer >= 1", self.max_iter)
        for f in ("tol_constraint", "tol_kkt", "guess_dt", "guess_horizon"):
            v = getattr(self, f)
            if not (np.isfinite(v) and v > 0):
                bad(f, "must be a finite number > 0", v)


class MinTimeResult(NamedTuple):
    """What :func:`min_time_swingup` returns (each field batched under ``vmap``).

    ``T`` [s]; ``t`` (n+1,) node times [s]; ``x`` (n+1, 4) node states [rad, rad/s];
    ``V`` (n,) the voltage held on ``[t_k, t_{k+1})`` [V]; ``converged`` (bool);
    ``violation``, ``stationarity`` (module docstring, at the returned point);
    ``bound_kkt``: the worst sign violation of a saturated voltage's multiplier
    (:func:`bound_kkt`, zero or negative when consistent); ``iterations``: Newton steps
    taken; ``alpha_target``: the upright angle aimed at (``pi`` or ``-pi``); ``T_guess``:
    the starting :math:`T_0` [s] (``GUESS_FACTOR`` times the pump's time);
    ``multipliers``: :math:`\\lambda + \\rho c` of the equality constraints (scaled units).
    """

    T: Any
    t: Any
    x: Any
    V: Any
    converged: Any
    violation: Any
    stationarity: Any
    bound_kkt: Any
    iterations: Any
    alpha_target: Any
    T_guess: Any
    multipliers: Any


_SCALE = np.array([1.0, VSCALE, 1.0, VSCALE])
UNBOUNDED = 1e20  # the box of an unbounded coordinate
RHO0, RHO_MAX = 10.0, 1e6  # the penalty: first and largest
MU0, MU_MIN = 1e-2, 1e-10  # the barrier parameter: first and last
TAU_MAX = float(np.log(4.0))  # |log(T / T0)| at most
GUESS_FACTOR = 1.5  # T0 = this times the energy pump's time
FD_STEP = 1e-5  # relative step of the central differences of the interval Jacobians (the Hessian)


def _interval(p: PlantParams, u, T0, cfg: MinTimeConfig):
    """One interval's end state (scaled) from ``u = (X_k scaled (4), V_k [V], tau)``."""
    h = T0 * jnp.exp(u[5]) / (cfg.n * cfg.substeps)
    v = u[4]

    def sub(_, xs):
        return plant_step(p, xs, v, v, 0, h).xs  # u_prev = u_new: the input delay plays no part

    xs = jax.lax.fori_loop(0, cfg.substeps, sub, state_to_tuple(u[:4] * _SCALE))
    return state_from_tuple(xs) / _SCALE


def _layout(n: int):
    """Static index arrays: ``cols`` (n, 6): the z-columns of each interval's inputs (the
    fixed X_0's are ``n_z``, a dummy column); the z-index of each X_{k+1} (n, 4)."""
    n_z = 1 + n + 4 * n
    xcol = 1 + n + 4 * np.arange(n)[:, None] + np.arange(4)[None, :]  # X_{k+1}, k = 0..n-1
    prev = np.concatenate([np.full((1, 4), n_z), xcol[:-1]])
    cols = np.concatenate([prev, (1 + np.arange(n))[:, None], np.zeros((n, 1), int)], axis=1)
    return n_z, cols, xcol


def _bounds(p: PlantParams, cfg: MinTimeConfig, n_z: int, xcol):
    """Box ``lo <= z <= hi``: ``|u_k| <= 1`` (``V_k = V_max u_k``), ``|tau| <= TAU_MAX`` (``T`` within a
    factor 4 of ``T0``: a safeguard against ``T -> 0`` far from feasibility), ``|theta_k| <= theta_max``."""
    lo = jnp.full(n_z, -UNBOUNDED).at[1:1 + cfg.n].set(-1.0).at[0].set(-TAU_MAX)
    hi = jnp.full(n_z, UNBOUNDED).at[1:1 + cfg.n].set(1.0).at[0].set(TAU_MAX)
    if cfg.theta_max is not None:
        lo = lo.at[xcol[:, 0]].set(-cfg.theta_max)
        hi = hi.at[xcol[:, 0]].set(cfg.theta_max)
    return lo, hi


def _pump_time(p: PlantParams, cfg: MinTimeConfig):
    """The first time [s] at which the energy pump (module docstring) brings the pendulum
    energy to the upright one (``guess_horizon`` if never), and the sign of alpha then."""
    dt = cfg.guess_dt
    steps = int(round(cfg.guess_horizon / dt))
    e_up = upright_energy(p)

    def step(c, i):
        xs, t_hit, sgn = c
        s = xs[3] * jnp.cos(xs[2])
        v = -p.V_max * jnp.where(s >= 0.0, 1.0, -1.0)
        xs = plant_step(p, xs, v, v, 0, dt).xs
        t = (i + 1) * dt
        hit = (pendulum_energy(p, state_from_tuple(xs)) >= e_up) & jnp.isinf(t_hit)
        return (xs, jnp.where(hit, t, t_hit), jnp.where(hit, jnp.sign(xs[2]), sgn)), None

    dtype = jnp.result_type(float)
    x0 = tuple(jnp.zeros((), dtype) for _ in range(4))
    (_, t_hit, sgn), _ = jax.lax.scan(step, (x0, jnp.asarray(jnp.inf, dtype), jnp.asarray(1.0, dtype)),
                                      jnp.arange(steps))  # fmt: skip
    return jnp.where(jnp.isinf(t_hit), cfg.guess_horizon, t_hit), jnp.where(sgn == 0, 1.0, sgn)


def _initial(p: PlantParams, cfg: MinTimeConfig):
    """``(T0, target, z0)``: ``T0 = GUESS_FACTOR`` times the pump's time, the upright angle on
    the pump's side, and z0: ``T = T0``, the pendulum angle linear from 0 to the target
    (its rate the constant slope), the arm at rest, ``V = 0``."""
    t_pump, sgn = _pump_time(p, cfg)
    T0 = GUESS_FACTOR * t_pump
    target = jnp.pi * sgn
    s = jnp.arange(1, cfg.n + 1) / cfg.n
    X = jnp.zeros((cfg.n, 4)).at[:, 2].set(target * s).at[:, 3].set(target / T0 / VSCALE)
    return T0, target, jnp.concatenate([jnp.zeros(1 + cfg.n), X.reshape(-1)])


class _Problem(NamedTuple):
    """The traced data of one problem: the plant, ``T0`` [s], the upright target [rad], the box."""

    p: Any
    T0: Any
    target: Any
    lo: Any
    hi: Any


def _inputs(pr: _Problem, z, n):
    """The (n, 6) interval inputs ``(X_k, V_k, tau)`` of ``z``, and the nodes X_1..X_n (n, 4)."""
    X = z[1 + n:].reshape(n, 4)
    prev = jnp.concatenate([jnp.zeros((1, 4), z.dtype), X[:-1]])
    v = pr.p.V_max * z[1:1 + n, None]
    return jnp.concatenate([prev, v, jnp.broadcast_to(z[0], (n, 1))], axis=1), X


def _terminal(pr: _Problem, X):
    xn = X[-1]
    return jnp.stack([xn[2] - pr.target, xn[1], xn[3]])


def _constraints(pr: _Problem, z, cfg: MinTimeConfig):
    """``c(z)``: the 4n continuity defects and the 3 terminal conditions (scaled)."""
    U, X = _inputs(pr, z, cfg.n)
    phi = jax.vmap(lambda u: _interval(pr.p, u, pr.T0, cfg))(U)
    return jnp.concatenate([(phi - X).reshape(-1), _terminal(pr, X)])


def _barrier(pr: _Problem, z, mu):
    r"""The log barrier :math:`-\mu \sum_i [\log(hi_i - z_i) + \log(z_i - lo_i)]` of the bounded
    coordinates (``inf`` outside the box), its gradient and Hessian diagonal, and the bound
    multipliers :math:`\mu / (hi_i - z_i)`, :math:`\mu / (z_i - lo_i)`."""
    bnd = pr.hi < UNBOUNDED
    su = jnp.where(bnd, pr.hi - z, 1.0)
    sl = jnp.where(bnd, z - pr.lo, 1.0)
    inside = jnp.all((su > 0) & (sl > 0))
    value = -mu * jnp.sum(jnp.where(bnd, jnp.log(jnp.maximum(su, 1e-300)) + jnp.log(jnp.maximum(sl, 1e-300)), 0.0))
    z_hi, z_lo = jnp.where(bnd, mu / su, 0.0), jnp.where(bnd, mu / sl, 0.0)
    diag = jnp.where(bnd, mu / su**2 + mu / sl**2, 0.0)
    return jnp.where(inside, value, jnp.inf), z_hi - z_lo, diag, su, sl


def _merit(pr: _Problem, z, lam, mu, rho, cfg: MinTimeConfig):
    """The augmented Lagrangian with the barrier, ``L_A`` (module docstring)."""
    c = _constraints(pr, z, cfg)
    return jnp.exp(z[0]) + lam @ c + 0.5 * rho * (c @ c) + _barrier(pr, z, mu)[0]


def _derivatives(pr: _Problem, z, lam, rho, cfg: MinTimeConfig):
    """``c``, ``nu = lam + rho c``, the gradient and the Hessian of the equality part of
    ``L_A`` at ``z``, and ``dL/dV`` (n,) [1/V] (the Lagrangian's, at the multipliers ``nu``)."""
    n = cfg.n
    n_z, cols, xcol = _layout(n)
    rows = 4 * np.arange(n)[:, None] + np.arange(4)[None, :]
    term_cols = np.array([xcol[-1, 2], xcol[-1, 1], xcol[-1, 3]])
    p = pr.p
    fd = FD_STEP * jnp.array([1.0, 1.0, 1.0, 1.0, p.V_max, 1.0])
    shifts = jnp.concatenate([jnp.zeros((1, 6)), jnp.diag(fd), -jnp.diag(fd)])  # (13, 6)
    # values and Jacobians d Phi / d (X_k, V_k, tau) at every interval's inputs, and at each
    # input moved by +-fd (the central differences of the Hessian): one program for all
    jac_phi = jax.vmap(jax.jacfwd(lambda u: (_interval(p, u, pr.T0, cfg),) * 2, has_aux=True))
    U, X = _inputs(pr, z, n)
    Ju_all, val = jac_phi((U[None] + shifts[:, None, :]).reshape(-1, 6))
    Ju_all = Ju_all.reshape(13, n, 4, 6)
    Ju = Ju_all[0]  # (n, 4, 6)
    c = jnp.concatenate([(val[:n] - X).reshape(-1), _terminal(pr, X)])
    D = jnp.ones((n, 6)).at[:, 4].set(p.V_max)  # d (X_k, V_k, tau) / d (X_k, u_k, tau)
    J = jnp.zeros((4 * n + 3, n_z + 1), z.dtype)
    J = J.at[rows[:, :, None], cols[:, None, :]].add(Ju * D[:, None, :])[:, :n_z]
    J = J.at[rows.reshape(-1), xcol.reshape(-1)].add(-1.0)
    J = J.at[4 * n + np.arange(3), term_cols].add(1.0)
    nu = lam + rho * c
    grad = (J.T @ nu).at[0].add(jnp.exp(z[0]))
    # Hessian of nu_k^T Phi_k: central differences of its gradient J_u^T nu_k
    nuk = nu[: 4 * n].reshape(n, 4)
    gu = jnp.einsum("snij,ni->snj", Ju_all, nuk)  # (13, n, 6)
    Hu = jnp.transpose((gu[1:7] - gu[7:13]) / (2.0 * fd)[:, None, None], (1, 0, 2))  # (n, 6, 6)
    Hy = 0.5 * (Hu + jnp.swapaxes(Hu, 1, 2)) * D[:, :, None] * D[:, None, :]
    H = jnp.zeros((n_z + 1, n_z + 1), z.dtype)
    H = H.at[cols[:, :, None], cols[:, None, :]].add(Hy)[:n_z, :n_z]
    H = (H + rho * (J.T @ J)).at[0, 0].add(jnp.exp(z[0]))
    return c, nu, grad, H, gu[0, :, 4]


def _solve(p: PlantParams, cfg: MinTimeConfig) -> MinTimeResult:
    n = cfg.n
    n_z, cols, xcol = _layout(n)
    p = jax.tree_util.tree_map(lambda v: jnp.asarray(v, jnp.float64), p)
    T0, target, z0 = _initial(p, cfg)
    lo, hi = _bounds(p, cfg, n_z, xcol)
    pr = _Problem(p=p, T0=T0, target=target, lo=lo, hi=hi)
    eye = jnp.eye(n_z)

    class S(NamedTuple):
        z: Any
        lam: Any
        mu: Any
        rho: Any
        delta: Any
        omega: Any
        inner: Any
        c_outer: Any
        it: Any
        done: Any

    def measures(s):
        c, nu, grad, H, dl_dv = _derivatives(pr, s.z, s.lam, s.rho, cfg)
        _, gb, hb, _, _ = _barrier(pr, s.z, s.mu)
        # grad + gb: the Lagrangian's gradient at the multiplier estimates (nu and the bound
        # multipliers mu / slack, whose complementarity is mu)
        return nu, grad + gb, H + jnp.diag(hb), dl_dv, jnp.max(jnp.abs(c)), jnp.max(jnp.abs(grad + gb))

    def converged(viol, kkt, mu):
        return (viol <= cfg.tol_constraint) & (kkt <= cfg.tol_kkt) & (mu <= MU_MIN)

    def body(s: S) -> S:
        nu, grad, H, _, viol, kkt = measures(s)
        # a multiplier and barrier update when the subproblem is solved (or has had its steps)
        solved = kkt <= s.omega
        outer = (solved | (s.inner >= INNER_MAX)) & ~converged(viol, kkt, s.mu)
        rho_o = jnp.where(solved & (viol > 0.25 * s.c_outer), jnp.minimum(10.0 * s.rho, RHO_MAX), s.rho)
        # a damped Newton step on L_A (a failed factorization: H + delta I is indefinite),
        # shortened to stay 0.5 % of the slack inside the box
        L = jnp.linalg.cholesky(H + s.delta * eye)
        d = -jax.scipy.linalg.cho_solve((L, True), grad)
        ok_factor = jnp.all(jnp.isfinite(d))
        d = jnp.where(ok_factor, d, 0.0)
        _, _, _, su, sl = _barrier(pr, s.z, s.mu)
        bnd = pr.hi < UNBOUNDED
        reach = jnp.where(bnd & (d > 0), d / su, 0.0) + jnp.where(bnd & (d < 0), -d / sl, 0.0)
        d = d * jnp.minimum(1.0, 0.995 / jnp.maximum(jnp.max(reach), 1e-300))
        f0 = _merit(pr, s.z, s.lam, s.mu, s.rho, cfg)
        f1 = _merit(pr, s.z + d, s.lam, s.mu, s.rho, cfg)
        pred = -(grad @ d + 0.5 * d @ (H @ d))
        ratio = (f0 - f1) / jnp.maximum(pred, 1e-300)
        accept = ok_factor & jnp.isfinite(f1) & (ratio > 1e-4) & (pred > 0)
        delta = jnp.where(accept, jnp.where(ratio > 0.75, s.delta / 4.0, jnp.where(ratio < 0.25, 2.0 * s.delta, s.delta)),
                          8.0 * s.delta)  # fmt: skip
        delta = jnp.clip(delta, 1e-12, 1e12)
        stepped = s._replace(z=jnp.where(accept, s.z + d, s.z), delta=delta, inner=s.inner + 1)
        # the barrier falls only after a solved subproblem; its tolerance follows it
        mu_o = jnp.where(solved, jnp.maximum(MU_MIN, jnp.minimum(0.1 * s.mu, s.mu**1.5)), s.mu)
        upd = s._replace(lam=nu, mu=mu_o, rho=rho_o, omega=jnp.maximum(10.0 * mu_o, 0.1 * cfg.tol_kkt),
                         inner=jnp.zeros_like(s.inner), c_outer=jnp.where(solved, viol, s.c_outer))  # fmt: skip
        new = jax.tree_util.tree_map(lambda a, b: jnp.where(outer, a, b), upd, stepped)
        return new._replace(it=s.it + 1, done=converged(viol, kkt, s.mu))

    s0 = S(z=z0, lam=jnp.zeros(4 * n + 3), mu=jnp.asarray(MU0), rho=jnp.asarray(RHO0), delta=jnp.asarray(1e-2),
           omega=jnp.asarray(10.0 * MU0), inner=jnp.asarray(0), c_outer=jnp.asarray(jnp.inf), it=jnp.asarray(0),
           done=jnp.asarray(False))  # fmt: skip
    # max_iter counts the Newton steps and the multiplier updates
    s = jax.lax.while_loop(lambda s: ~s.done & (s.it < cfg.max_iter), body, s0)
    nu, grad, H, dl_dv, viol, kkt = measures(s)
    z = s.z
    T = T0 * jnp.exp(z[0])
    V = p.V_max * z[1:1 + n]
    X = jnp.concatenate([jnp.zeros((1, 4)), z[1 + n:].reshape(n, 4) * _SCALE])
    return MinTimeResult(T=T, t=T * jnp.arange(n + 1) / n, x=X, V=V, converged=converged(viol, kkt, s.mu),
                         violation=viol, stationarity=kkt, bound_kkt=bound_kkt(V, dl_dv, p.V_max), iterations=s.it,
                         alpha_target=target, T_guess=T0, multipliers=nu)  # fmt: skip


def bound_kkt(V, dL_dV, V_max):
    r"""The sign condition of the voltage bounds' multipliers.

    At a minimum, a voltage on its bound must not be able to lower the Lagrangian by
    moving inwards: :math:`\partial L/\partial V_k \le 0` at ``+V_max`` and ``>= 0`` at
    ``-V_max``, i.e. :math:`\mathrm{sgn}(V_k)\,\partial L/\partial V_k \le 0`.

    Args:
      V: the voltages (n,) [V].
      dL_dV: the Lagrangian's gradient w.r.t. them (n,) [1/V, scaled objective].
      V_max: the bound [V].

    Returns:
      :math:`\max_k \mathrm{sgn}(V_k)\,\partial L/\partial V_k` over the saturated
      intervals (``-inf`` where none is saturated): ``<= 0`` when the signs are consistent.
    """
    sat = jnp.abs(V) >= SATURATED * V_max
    return jnp.max(jnp.where(sat, jnp.sign(V) * dL_dV, -jnp.inf))


@functools.partial(jax.jit, static_argnames=("cfg",))
def min_time_swingup(p: PlantParams, cfg: MinTimeConfig = MinTimeConfig()) -> MinTimeResult:
    """Solve the minimum-time swing-up of plant ``p`` (module docstring).

    Args:
      p: the plant (one; :func:`min_time_swingup_batch` for a batch).
      cfg: the static settings.

    Returns:
      :class:`MinTimeResult`; check ``converged`` (and ``bound_kkt <= 0``) before using ``T``.
    """
    return _solve(p, cfg)


def min_time_swingup_batch(p: PlantParams, cfg: MinTimeConfig = MinTimeConfig()) -> MinTimeResult:
    """``jax.vmap`` of :func:`min_time_swingup` over a batch of plants.

    Args:
      p: a :class:`~ripjax.params.PlantParams` whose every field has the same leading
        dimension ``B`` (``jax.tree.map(lambda *v: jnp.stack(v), p1, p2)``).
      cfg: the static settings, shared.

    Returns:
      :class:`MinTimeResult` with a leading ``B`` on every field: each plant's own solution.
    """
    return jax.vmap(functools.partial(min_time_swingup, cfg=cfg))(p)


def switch_times(t, V, V_max, saturated: float = SATURATED) -> dict:
    r"""The bang-bang structure of a piecewise-constant voltage.

    Intervals with :math:`|V_k| \ge` ``saturated`` :math:`V_{max}` form saturated arcs.
    Between two arcs of opposite sign, the switch time is that of the single jump with the
    same voltage integral over the transition :math:`[t_a, t_b]` (from the end of one arc
    to the start of the next): with the arcs' signs :math:`s_1 = -s_2`,

    .. math:: t_{sw} = t_a + \frac{\int_{t_a}^{t_b} V\,dt - s_2 V_{max}(t_b - t_a)}{(s_1 - s_2) V_{max}},

    which is where the voltage crosses zero when the transition is one interval's jump.

    Args:
      t: the node times (n+1,) [s].
      V: the voltages (n,) [V], ``V[k]`` held on ``[t[k], t[k+1])``.
      V_max: the bound [V].
      saturated: the share of ``V_max`` from which an interval counts as saturated.

    Returns:
      ``{"switch_times": [s, ...], "first_sign": +1/-1 (the first arc's), "saturated_share":
      share of the time on the bound, "transition_intervals": intervals off the bound}``.
    """
    t, V = np.asarray(t, float), np.asarray(V, float)
    sat = np.abs(V) >= saturated * V_max
    arcs = []  # (sign, first interval, last interval)
    for k in np.flatnonzero(sat):
        s = int(np.sign(V[k]))
        if arcs and arcs[-1][0] == s and arcs[-1][2] == k - 1:
            arcs[-1][2] = k
        elif arcs and arcs[-1][0] == s and not sat[arcs[-1][2] + 1:k].any() and np.all(np.sign(V[arcs[-1][2] + 1:k]) == s):
            arcs[-1][2] = k  # a dip that does not change sign: the same arc
        else:
            arcs.append([s, k, k])
    out = []
    for (s1, _, e1), (s2, b2, _) in zip(arcs, arcs[1:]):
        if s1 == s2:
            continue
        ta, tb = t[e1 + 1], t[b2]
        integral = float(np.sum(V[e1 + 1:b2] * np.diff(t)[e1 + 1:b2]))
        out.append(ta + (integral - s2 * V_max * (tb - ta)) / ((s1 - s2) * V_max))
    h = np.diff(t)
    return {"switch_times": [float(v) for v in out], "first_sign": arcs[0][0] if arcs else 0,
            "saturated_share": float(np.sum(h[sat]) / np.sum(h)), "transition_intervals": int(np.sum(~sat))}  # fmt: skip
