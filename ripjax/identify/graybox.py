r"""The gray-box option: a learned residual trained on top of an identified physical model.

After the physical fit (:func:`ripjax.identify.identify`), :func:`fit_residual` trains a
:class:`ripjax.residual.Residual` (a small MLP adding to the accelerations) through the same
replay of the logged voltage, with the physical fields held at their fitted values. The
training windows are those the held-out judgement uses (:mod:`ripjax.identify.validate`):
at instants every ``stride`` seconds, the state from a causal quadratic through the last
``window`` seconds of angles, then the model replays the logged voltage for ``horizon``
seconds; the cost is the mean Huber loss of the angle errors in units of the physical fit's
noise scale,

.. math::

    L(w) = \frac{1}{N K} \sum_{i, k} \rho_c\!\left(\frac{\hat y_{ik}(w) - y_{ik}}{\sigma}\right)
           + \lambda \left(\lVert W_1 \rVert^2 + \lVert W_2 \rVert^2\right),

minimized by Adam (optax; the step decays along a cosine to 0) on minibatches of windows. Early stopping: the last
``validation`` fraction of the training logs (whole logs) is not trained on; the residual
kept is the one with the lowest validation cost, and the output layer starts at zero, so
the physical model itself (step 0) is a candidate: a residual that does not help on the
validation logs is not kept. The result is judged like any other model: on held-out logs.

The causal initial state is the same for every model, so training on it does not favour
the residual over the physics; it does make the residual learn the k-step predictor's
error, including the initial state's, which is what the held-out score measures.
"""

from __future__ import annotations

import functools
import math
import time
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..params import PlantParams
from ..residual import Residual, init_residual
from .segments import make_segments, predict_segment, sample_time
from .space import IdentifyError
from .validate import causal_states

__all__ = ["ResidualConfig", "ResidualFit", "fit_residual", "residual_windows"]


class ResidualConfig(NamedTuple):
    """Settings of :func:`fit_residual`.

    hidden: the MLP's hidden width; steps: Adam steps; batch: windows per step;
    learning_rate: Adam's initial step (cosine decay to 0); l2: the weight penalty
    ``lambda``; horizon, window, stride: the training windows [s] (module docstring);
    validation: the fraction of the training logs kept for early stopping; eval_every: steps
    between validation checks; huber: the Huber threshold ``c`` [sigma]; seed: initial weights
    and minibatches.
    """

    hidden: int = 16
    steps: int = 1500
    batch: int = 512
    learning_rate: float = 3e-3
    l2: float = 1e-3
    horizon: float = 0.1
    window: float = 0.02
    stride: float = 0.016
    validation: float = 0.1
    eval_every: int = 100
    huber: float = 1.5
    seed: int = 0


class ResidualFit(NamedTuple):
    """What :func:`fit_residual` returns."""

    params: PlantParams  # the gray-box plant: the physical fit with the residual kept
    residual: Residual | None  # None where the physics alone was best on the validation logs
    history: tuple  # ((step, minibatch cost (None at step 0), validation cost), ...)
    best_step: int  # the step of the kept residual (0: none kept)
    validation_cost_physics: float
    validation_cost: float  # of the kept residual
    sigma: tuple[float, float]  # the noise scale of the cost [rad]
    train: tuple[str, ...]  # the logs trained on
    validation: tuple[str, ...]  # the logs of the early stopping
    seconds: float


def residual_windows(logs: Sequence, ts: float, *, horizon: float, window: float, stride: float):
    """Training windows: ``(x0 (N, 4), v (N, K + 1), y (N, K + 1, 2))``, causal initial states.

    Args:
      logs: the logs.
      ts: their sample time [s].
      horizon, window, stride: the prediction horizon, the state window and the spacing of
        the windows [s].

    Returns:
      the initial states, the voltages from each instant on and the measured angles.
    """
    w = max(2, int(round(window / ts)))
    k = max(1, int(round(horizon / ts)))
    seg = make_segments(logs, w + k, stride=max(1, int(round(stride / ts))))
    return causal_states(seg.y[:, : w + 1], ts), seg.v[:, w:], seg.y[:, w:]


@functools.lru_cache(maxsize=8)
def _programs(ts: float, n_sub: int, huber: float, l2: float):
    """The jitted validation cost and Adam step for one set of static settings; the physical
    plant and the noise scale are arguments (one compilation serves every fit)."""
    import optax

    def cost_of(w, base, sig, x0, v, y):
        p = base._replace(residual=w)
        pred = jax.vmap(lambda a, b: predict_segment(p, a, b, ts, n_sub))(x0, v)
        r = (pred[:, 1:] - y[:, 1:]) / sig
        a = jnp.abs(r)
        rho = jnp.where(a <= huber, 0.5 * r * r, huber * a - 0.5 * huber * huber)
        return jnp.mean(jnp.where(jnp.isfinite(rho), rho, 1e6))

    def loss(w, base, sig, x0, v, y):
        return cost_of(w, base, sig, x0, v, y) + l2 * (jnp.sum(w.W1**2) + jnp.sum(w.W2**2))

    opt = optax.scale_by_adam()  # times -lr: the cosine-decayed step is an argument, not a constant
    frozen = ("feature_scale", "accel_scale")

    @jax.jit
    def step(w, state, lr, base, sig, x0, v, y):
        c, g = jax.value_and_grad(loss)(w, base, sig, x0, v, y)
        g = g._replace(**{k: jnp.zeros_like(getattr(g, k)) for k in frozen})  # fixed scales
        up, state = opt.update(g, state, w)
        return jax.tree_util.tree_map(lambda a, u: a - lr * u, w, up), state, c

    @jax.jit
    def predict(base, x0, v):
        return jax.vmap(lambda a, b: predict_segment(base, a, b, ts, n_sub))(x0, v)

    return jax.jit(cost_of), step, opt, predict


def fit_residual(logs: Sequence, physics: PlantParams, cfg: ResidualConfig = ResidualConfig(), *,
                 n_sub: int | None = None, progress=None) -> ResidualFit:  # fmt: skip
    """Train a residual on ``logs`` on top of ``physics`` (module docstring).

    Args:
      logs: the training logs (the last ``cfg.validation`` fraction of them, at least one,
        is kept for early stopping).
      physics: the identified physical plant (its ``residual`` is ignored).
      cfg: the settings.
      n_sub: RK4 steps per sample (default: as the identifier's).
      progress: ``None`` or a callable ``(step, cost, validation_cost)`` called at each check.

    Returns:
      a :class:`ResidualFit`.

    Raises:
      IdentifyError: fewer than 2 logs, or settings out of range (naming the setting).
    """
    from .lm import default_n_sub

    if len(logs) < 2:
        raise IdentifyError("--residual: give at least 2 training logs (one or more is kept for early stopping)")
    for name, v, lo in (("steps", cfg.steps, 0), ("batch", cfg.batch, 1), ("eval_every", cfg.eval_every, 1)):
        if int(v) != v or v < lo:
            raise IdentifyError(f"residual {name} must be an integer >= {lo}, got {v}")
    if not (0.0 < cfg.validation < 1.0):
        raise IdentifyError(f"residual validation must be in (0, 1), got {cfg.validation}")
    if not (cfg.learning_rate > 0 and cfg.l2 >= 0):
        raise IdentifyError("residual learning_rate must be > 0 and l2 >= 0")
    t0 = time.perf_counter()
    ts = sample_time(list(logs))
    n_sub = n_sub or default_n_sub(ts)
    n_val = max(1, int(math.ceil(cfg.validation * len(logs))))
    tr, va = list(logs[:-n_val]), list(logs[-n_val:])
    win = dict(horizon=cfg.horizon, window=cfg.window, stride=cfg.stride)
    X, V, Y = residual_windows(tr, ts, **win)
    Xv, Vv, Yv = residual_windows(va, ts, **win)
    w = init_residual(jax.random.key(cfg.seed), cfg.hidden)
    cost_of, step, opt, predict = _programs(float(ts), int(n_sub), float(cfg.huber), float(cfg.l2))
    base = jax.tree_util.tree_map(lambda q: jnp.asarray(q, jnp.float64), physics._replace(residual=None))
    jv = (jnp.asarray(Xv), jnp.asarray(Vv), jnp.asarray(Yv))
    # the noise scale: the physics' own k-step errors on the validation logs (robust), so
    # that the cost is in its units
    err = (np.asarray(predict(base, jv[0], jv[1]))[:, 1:] - Yv[:, 1:]).reshape(-1, 2)
    sigma = tuple(float(max(1.4826 * np.median(np.abs(err[:, i] - np.median(err[:, i]))), 1e-6)) for i in range(2))
    sig = jnp.asarray(sigma)
    state = opt.init(w)
    val0 = float(cost_of(w, base, sig, *jv))
    best, best_val, best_step = None, val0, 0
    history = [(0, None, val0)]
    rng = np.random.default_rng(np.random.SeedSequence([int(cfg.seed), 0x6B0]))
    jx, jvv, jy = jnp.asarray(X), jnp.asarray(V), jnp.asarray(Y)
    b = min(int(cfg.batch), X.shape[0])
    for i in range(1, int(cfg.steps) + 1):
        idx = jnp.asarray(rng.choice(X.shape[0], b, replace=False))
        lr = 0.5 * cfg.learning_rate * (1.0 + math.cos(math.pi * (i - 1) / cfg.steps))  # cosine decay
        w, state, c = step(w, state, jnp.float64(lr), base, sig, jx[idx], jvv[idx], jy[idx])
        if i % cfg.eval_every == 0 or i == cfg.steps:
            val = float(cost_of(w, base, sig, *jv))
            history.append((i, float(c), val))
            if progress is not None:
                progress(i, float(c), val)
            if val < best_val:
                best, best_val, best_step = w, val, i
    kept = None if best is None else jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), best)
    return ResidualFit(params=physics._replace(residual=kept), residual=kept, history=tuple(history),
                       best_step=best_step, validation_cost_physics=val0, validation_cost=best_val, sigma=sigma,
                       train=tuple(lg.source for lg in tr), validation=tuple(lg.source for lg in va),
                       seconds=time.perf_counter() - t0)  # fmt: skip
