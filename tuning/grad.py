r"""Gradient tuning: the gradient of the batch fitness through a differentiable RK4 rollout
(``jax.jvp`` / ``jax.grad``), optimized with optax (gradient clipping + Adam), from
several starts at once.

Parametrization (bounds). A candidate is :math:`z = \sigma(w)` with :math:`w \in
\mathbb R^d` unconstrained and :math:`\sigma` the logistic function, so every iterate lies
inside the normalized box of the :class:`~tuning.space.SearchSpace` (reparametrization,
no projection needed). Starts: ``starts`` points drawn uniformly in the box from the
seed (kept away from the faces, :math:`z \in [0.02, 0.98]`, where :math:`\sigma'` would
vanish).

Smooth surrogates while differentiating. The exact closed loop has kinks and jumps
whose derivatives are zero or undefined; the gradient is taken through a *surrogate*
closed loop (:func:`smooth_controller`) with:

- **saturations** (the motor's :math:`\pm V_{max}`, the PD swing-up's :math:`\theta_d \in
  [-\pi, \pi]`, the energy law's :math:`\pm a_{max}`) replaced by the soft clip
  :math:`\mathrm{sc}_a(x) = x - \mathrm{sp}_k(x - a) + \mathrm{sp}_k(-x - a)` with
  :math:`\mathrm{sp}_k(y) = \log(1 + e^{k y})/k` and :math:`k = \kappa / a`
  (``saturation_sharpness`` :math:`\kappa`, default 50: the corner is rounded over ~2% of
  the limit; the output stays within :math:`[-a, a]` (it reaches the bound only in
  round-off), so the rollout's own hard clip does not bind);
- **sign** functions (the energy law's :math:`\mathrm{sgn}(\dot\alpha\cos\alpha)`) replaced by
  :math:`\tanh(v/\varepsilon)` (``sign_eps``, default 0.05 rad/s);
- **mode switching** of the supervisor replaced by a continuous mode :math:`m \in [0, 1]`
  that follows the exact hysteresis logic with soft indicators,
  :math:`m^+ = (1 - m)\,n + m\,(1 - f)`, :math:`n = \sigma((\alpha_{sw} - |e_\alpha|)/\tau)\,
  \sigma((f_E |E_r| - |E_r - E|)/(\tau_E |E_r|))`, :math:`f = \sigma((|e_\alpha| -
  \alpha_{rel})/\tau)`, and the output blend :math:`u = m^+ u_{stab} + (1 - m^+) u_{swing}`
  (``mode_tau`` :math:`\tau` = 0.02 rad, ``energy_tau`` :math:`\tau_E` = 0.05). With crisp
  indicators this is exactly the supervisor's logic.

The pendulum error :math:`|\mathrm{wrap}(\alpha - \pi)|` keeps its absolute value and its
wrap (their kinks and jumps have measure zero along a trajectory). The penalty for
failure and divergence is piecewise constant in the gains (zero gradient almost
everywhere): the surrogate objective is the weighted integral only (the same weights as
the fitness; plus :math:`P_{fail} + P_{div}` for a candidate whose LQR/Kalman design
failed, the Riccati solver's ``ok`` flag, as the fitness scores it), reduced over the scenarios as the fitness is (mean or CVaR). **Every
reported candidate is scored with the exact controller and the full fitness**
(penalties included): at the end of every chunk of steps all starts are scored exactly,
and the best exactly-scored candidate seen so far is the tuner's answer.

Differentiation mode and memory. The default, ``mode="forward"``, takes the gradient
by forward-mode differentiation: one ``jvp`` per setting, carried through the rollout's
``lax.scan`` (:func:`ripjax.engine.simulate` itself, with the surrogate controller) next
to the state, so nothing is stored per step and memory does not grow with the horizon.
For the few settings a controller has it is also the faster mode on CPU (``docs/speed.md``).
``mode="reverse"`` is ``jax.grad`` through the rollout: the
differentiable rollout (:func:`smooth_cost`) is then the engine's scan in segments of
``segment`` controller ticks, each under ``jax.checkpoint``
(``RolloutConfig.remat_segment``), so the backward pass
stores one carry per segment and recomputes a segment's steps when it needs them:
memory grows like ``n_ticks / segment + segment`` carries, not like the horizon times
the step's intermediates. Use it for spaces of many settings. Both modes give the same
gradient (``tests/test_tuning_grad.py`` checks both against finite differences).

Devices and budget. A step's ``starts * M`` differentiable rollouts run through the
device runner (:meth:`tuning.fitness.Problem.run_flat`): a gradient is bitwise the same on
1, 2 or 4 devices. The reported rollout count counts each once, plus the exact scorings.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ripjax.closed_loop import parse_name
from ripjax.controllers.base import Controller
from ripjax.controllers.swingup import arm_acceleration_to_voltage
from ripjax.dynamics import pendulum_energy, upright_energy, wrap_angle
from ripjax.engine import simulate
from ripjax.errors import RipjaxError

from .fitness import Problem

__all__ = ["GradConfig", "GradError", "GradState", "Surrogate", "soft_clip", "smooth_controller", "smooth_cost",
           "Tuner"]  # fmt: skip


MODES = ("forward", "reverse")


class GradError(RipjaxError):
    """A gradient-tuner setting was refused; the message names it."""


@dataclasses.dataclass(frozen=True)
class Surrogate:
    """Sharpness of the smooth surrogates (see the module docstring)."""

    saturation_sharpness: float = 50.0
    sign_eps: float = 0.05
    mode_tau: float = 0.02
    energy_tau: float = 0.05

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not (math.isfinite(v) and v > 0):
                raise GradError(f"surrogate.{f.name} must be a finite number > 0, got {v!r}")


@dataclasses.dataclass(frozen=True)
class GradConfig:
    """Gradient-tuner settings: starts >= 1 (multi-start), steps >= 0 (Adam steps per
    start), learning_rate > 0 (in the unconstrained coordinates ``w``), clip > 0 (global
    gradient norm per start), eval_every >= 1 (steps between exact scorings = the chunk
    length), mode: ``"forward"`` (one ``jvp`` per setting: no memory growth, faster on CPU
    for a handful of settings) or ``"reverse"`` (``jax.grad`` through the checkpointed
    segments), segment >= 1 (controller ticks per checkpointed segment, reverse mode),
    surrogate."""

    starts: int = 8
    steps: int = 100
    learning_rate: float = 0.05
    clip: float = 1.0
    eval_every: int = 10
    mode: str = "forward"
    segment: int = 50
    surrogate: Surrogate = Surrogate()

    def __post_init__(self):
        def bad(field, rule, value):
            raise GradError(f"grad.{field} {rule}, got {value!r}")

        def is_int(v):
            return isinstance(v, int) and not isinstance(v, bool)

        if not is_int(self.starts) or self.starts < 1:
            bad("starts", "must be an integer >= 1", self.starts)
        if not is_int(self.steps) or self.steps < 0:
            bad("steps", "must be an integer >= 0", self.steps)
        for f in ("learning_rate", "clip"):
            v = getattr(self, f)
            if not (math.isfinite(v) and v > 0):
                bad(f, "must be a finite number > 0", v)
        if self.mode not in MODES:
            bad("mode", f"must be one of {', '.join(MODES)}", self.mode)
        for f in ("eval_every", "segment"):
            v = getattr(self, f)
            if not is_int(v) or v < 1:
                bad(f, "must be an integer >= 1", v)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# ------------------------------------------------------------------ smooth controller


def soft_clip(x, a, sharpness):
    """Smooth saturation to ``(-a, a)``: ``x - sp(x - a) + sp(-x - a)``, ``sp(y) =
    softplus(k y) / k``, ``k = sharpness / a``; within ``log(2) a / sharpness`` of
    ``clip(x, -a, a)``."""
    k = sharpness / a
    return x - jax.nn.softplus(k * (x - a)) / k + jax.nn.softplus(k * (-x - a)) / k


def _pd_smooth(gains, x, scale, s: Surrogate):
    # ripjax.controllers.swingup._pd_voltage with a soft clip: the outer loop acts on the
    # thesis's pendulum angle phi = -wrap(alpha) (tests/test_tuning_grad.py checks that the
    # sharp limit of this surrogate is the exact controller)
    th_ref = -scale * (gains.kp_alpha * wrap_angle(x[2]) + gains.kd_alpha * x[3])
    th_ref = soft_clip(th_ref, jnp.pi, s.saturation_sharpness)
    return gains.kp_theta * (th_ref - x[0]) - gains.kd_theta * x[1]


def _swing_step(kind: str, s: Surrogate):
    def step(gains, x):
        if kind == "pd":
            return _pd_smooth(gains, x, 1.0, s)
        p = gains.model
        if kind == "ebpd":
            return _pd_smooth(gains, x, (gains.e_ref - pendulum_energy(p, x)) / upright_energy(p), s)
        e = pendulum_energy(p, x)
        sgn = jnp.tanh(x[3] * jnp.cos(x[2]) / s.sign_eps)
        a = -gains.mu * (gains.e_ref - e) * sgn - gains.k_c * x[0] - gains.k_cd * x[1]
        a = soft_clip(a, gains.a_max, s.saturation_sharpness)
        return arm_acceleration_to_voltage(p, x, a)

    return step


class _SmoothSupState(NamedTuple):
    stab: Any
    m: Any  # continuous mode in [0, 1]


@functools.cache
def smooth_controller(name: str, v_max: float, surrogate: Surrogate = Surrogate()) -> Controller:
    """The surrogate of the exact closed loop ``name`` (same gains pytree), output soft-
    clipped to ``+-v_max`` [V]. Stabilizers (LQR, LQG, L1) are the exact ones."""
    from ripjax.controllers.l1 import l1_lqg_controller
    from ripjax.controllers.lqg import lqg_controller, lqr_controller

    sw, st = parse_name(name)
    if sw == st:  # a loop that is both (an MPC, a learned policy): no surrogate written for it
        raise GradError(f"the gradient tuner has no smooth surrogate of closed loop {name!r}: use the GA or CMA-ES")
    s = surrogate
    stab = {"lqr": lqr_controller, "lqg": lqg_controller, "l1-lqg": l1_lqg_controller}[st]() if st else None
    swing = _swing_step(sw, s) if sw else None

    def out(u):
        return soft_clip(u, v_max, s.saturation_sharpness)

    if sw is None:

        def step(gains, cstate, obs, t):
            u, c = stab.step(gains, cstate, obs, t)
            return out(u), c

        return Controller(init=stab.init, step=step, record=stab.record, name=f"smooth-{name}")
    if st is None:
        return Controller(init=lambda g, x0: (), step=lambda g, c, obs, t: (out(swing(g, obs.x)), c),
                          name=f"smooth-{name}")  # fmt: skip

    def init(gains, x0):
        return _SmoothSupState(stab=stab.init(gains.stab, x0), m=jnp.zeros((), jnp.asarray(x0).dtype))

    def step(gains, c: _SmoothSupState, obs, t):
        x = obs.x
        err = jnp.abs(wrap_angle(x[2] - jnp.pi))
        e = pendulum_energy(gains.model, x)
        e_r = jnp.abs(gains.e_ref)
        near = jax.nn.sigmoid((gains.alpha_switch - err) / s.mode_tau) * jax.nn.sigmoid(
            (gains.energy_frac * e_r - jnp.abs(gains.e_ref - e)) / (s.energy_tau * e_r))
        fallen = jax.nn.sigmoid((err - gains.alpha_release) / s.mode_tau)
        m = (1.0 - c.m) * near + c.m * (1.0 - fallen)
        u_sw = swing(gains.swing, x)
        u_st, s_st = stab.step(gains.stab, c.stab, obs._replace(active=m > 0.5), t)
        u = m * u_st + (1.0 - m) * u_sw
        return out(u), _SmoothSupState(stab=s_st, m=m.astype(c.m.dtype))

    def record(c):
        return {"mode": (c.m > 0.5).astype(jnp.int32)}

    return Controller(init=init, step=step, record=record, name=f"smooth-{name}")


# ------------------------------------------------------------------ differentiable rollout


def _segment_len(n_ticks: int, want: int) -> int:
    """The largest divisor of ``n_ticks`` that is <= ``want``."""
    for k in range(min(want, n_ticks), 0, -1):
        if n_ticks % k == 0:
            return k
    return 1


def smooth_cost(problem: Problem, z, plant, x0, *, surrogate: Surrogate = Surrogate(), segment: int = 50, key=None):
    """Surrogate per-rollout cost of candidate ``z`` (normalized, ``(dim,)``) on one scenario.

    The rollout of :func:`ripjax.engine.simulate` (RK4 at ``dt``, the controller every
    ``ctrl_every`` steps with a zero-order hold and the plant's input delay, the same
    divergence freeze, the trapezoidal integrals of :class:`~ripjax.engine.Metrics`) with
    the surrogate controller, returning :math:`\\sum_k w_k m_k`, plus the failure penalties
    when the LQR/Kalman design fails (the Riccati ``ok`` flag).
    Differentiable in ``z``. ``segment`` (reverse mode): the rollout runs in checkpointed
    segments of about ``segment`` ticks (``RolloutConfig.remat_segment``), so that reverse
    mode's memory stays bounded (module docstring); ``None`` (forward mode): one plain scan.
    """
    gains, ok = problem.gains_ok(z)
    # a failed LQR/Kalman design (the Riccati ``ok`` flag) costs the failure penalties on top,
    # as in the exact fitness (its gains are finite, its derivatives zero)
    pen = jnp.where(ok, 0.0, problem.cfg.p_fail + problem.cfg.p_div).astype(problem.dtype)
    ctrl = smooth_controller(problem.loop.name, float(problem.plant.V_max), surrogate)
    x0 = jnp.asarray(x0, problem.dtype)
    weights = problem.cfg.weights
    rc = problem.rollout_cfg
    if segment is not None:
        rc = dataclasses.replace(rc, remat_segment=_segment_len(rc.n_ticks, segment))
    m = simulate(rc, ctrl, plant, gains, x0, key, problem.sensor).metrics
    return sum(w * getattr(m, k) for k, w in weights) + pen


# ------------------------------------------------------------------ the optimizer


def _rollout_grad(problem: Problem, mode: str, segment: int, surrogate: Surrogate, sample, shared=()):
    """``(cost, d cost / d z)`` of one (start, scenario) rollout (the device runner's ``fn``)."""
    zi, plant, x0 = sample
    if mode == "reverse":
        return jax.value_and_grad(
            lambda zz: smooth_cost(problem, zz, plant, x0, surrogate=surrogate, segment=segment))(zi)

    def f(zz):
        return smooth_cost(problem, zz, plant, x0, surrogate=surrogate, segment=None)

    # forward mode: one jvp per coordinate, the primal computed once
    basis = jnp.eye(zi.shape[0], dtype=zi.dtype)
    return jax.vmap(lambda t: jax.jvp(f, (zi,), (t,)), out_axes=(None, 0))(basis)


def _reduce_grad(problem: Problem, w, costs, gz):
    """Per-start loss ``(S,)`` (the problem's reduction of the ``(S, M)`` costs) and its
    gradient in ``w`` from the per-rollout costs and their gradients in ``z``."""
    s, m = w.shape[0], problem.m
    z = jax.nn.sigmoid(w)
    costs = costs.reshape(s, m).astype(jnp.float64)
    gz = gz.reshape(s, m, -1).astype(jnp.float64)
    loss, dl_dc = jax.vmap(jax.value_and_grad(problem.reduce))(costs)  # (S,), (S, M)
    g_z = jnp.einsum("sm,smd->sd", dl_dc, gz)
    return loss, g_z * z * (1.0 - z)  # chain rule through z = sigmoid(w)


@functools.cache
def _adam(clip: float, learning_rate: float):
    """``(optimizer, jitted update)``: clipping then Adam, one per process and settings.
    optax is imported here, by the gradient tuner only (GA and CMA-ES runs import this
    module, not optax: ``docs/speed.md``)."""
    import optax

    opt = optax.chain(optax.clip_by_global_norm(clip), optax.adam(learning_rate))

    def update(w, state, g):
        upd, state = jax.vmap(opt.update)(g, state, w)
        return optax.apply_updates(w, upd), state

    return opt, jax.jit(update)


class GradState(NamedTuple):
    """w (S, d): unconstrained coordinates of the S starts; opt: the optax state (batched
    over starts); step: completed steps (int32); best_z (d,), best_fitness (): the best
    exactly-scored candidate so far."""

    w: Any
    opt: Any
    step: Any
    best_z: Any
    best_fitness: Any


class Tuner:
    """Gradient tuner of a :class:`~tuning.fitness.Problem` (see the module docstring).

    ``init(key)`` draws the starts and scores them exactly (``(state, fitness)``); ``run(state, n)``
    does ``n`` Adam steps and then scores all starts exactly. A step's rollouts run on the
    problem's devices; ``loss_and_grad`` is also traceable (inside ``jit`` its rollouts run inline).
    """

    def __init__(self, problem: Problem, cfg: GradConfig = GradConfig()):
        self.problem, self.cfg = problem, cfg
        self.opt, self._update = _adam(cfg.clip, cfg.learning_rate)
        # the programs depend on the problem and the differentiation settings only: every
        # Tuner of the same problem and settings (seeds, resumes, refinements) shares them
        progs = problem._programs
        key = ("grad-one", cfg.mode, cfg.segment, cfg.surrogate)
        if key not in progs:
            progs[key] = functools.partial(_rollout_grad, problem, cfg.mode, cfg.segment, cfg.surrogate)
        self._one = progs[key]
        if "grad-reduce" not in progs:
            progs["grad-reduce"] = jax.jit(functools.partial(_reduce_grad, problem))
        self._reduce = progs["grad-reduce"]

    def loss_and_grad(self, w):
        """Per-start surrogate loss ``(S,)`` and its gradient in ``w``, all starts x scenarios as one flat batch."""
        p = self.problem
        s = w.shape[0]
        zf = jnp.repeat(jax.nn.sigmoid(w).astype(p.dtype), p.m, axis=0)
        costs, gz = p.run_flat(self._one, (zf, *p.scenarios(np.tile(np.arange(p.m), s))), max(2, p.shard_min // 4))
        return self._reduce(w, costs, gz)

    def init(self, key, z0=None):
        """``(state, fitness)``: the starts and their exact fitness ``(S,)``. ``z0``:
        given starts ``(S, dim)`` (normalized; clipped to [0.02, 0.98]) instead of
        uniform random ones, e.g. a GA's best to refine."""
        s, d = self.cfg.starts, self.problem.dim
        if z0 is None:
            z0 = jax.random.uniform(key, (s, d), jnp.float64, 0.02, 0.98)
        else:
            z0 = jnp.clip(jnp.asarray(z0, jnp.float64), 0.02, 0.98)
        w = jnp.log(z0) - jnp.log1p(-z0)
        f = self.problem.fitness(z0)
        i = jnp.argmin(f)
        state = GradState(w=w, opt=jax.vmap(self.opt.init)(w), step=jnp.zeros((), jnp.int32), best_z=z0[i],
                          best_fitness=f[i])  # fmt: skip
        return state, f

    def run(self, state: GradState, n: int):
        """``n`` steps, then an exact scoring of every start. Records per step:
        ``loss_min``, ``loss_mean`` (surrogate, over starts); per call: the exact
        ``fitness`` of the starts."""
        w, opt, lmin, lmean = state.w, state.opt, [], []
        for _ in range(n):
            loss, g = self.loss_and_grad(w)
            w, opt = self._update(w, opt, g)
            lmin.append(jnp.min(loss))
            lmean.append(jnp.mean(loss))
        z = jax.nn.sigmoid(w)
        f = self.problem.fitness(z)
        i = jnp.argmin(f)
        better = f[i] < state.best_fitness
        state = GradState(w=w, opt=opt, step=state.step + n, best_z=jnp.where(better, z[i], state.best_z),
                          best_fitness=jnp.where(better, f[i], state.best_fitness))  # fmt: skip
        return state, {"loss_min": jnp.asarray(lmin), "loss_mean": jnp.asarray(lmean), "fitness": f}
