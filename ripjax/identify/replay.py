r"""Closed-loop replay of a log whose controller is known: the strongest validation.

The ``qube1_balance_decar`` logs (``../shared/realdata``) were recorded under a documented
PD balance controller on both angles (DECAR's ``qube_balance.c``), in the log's own
coordinates (:math:`\alpha_{log} = \pi - \alpha`, zero upright; :math:`\theta_{log} = \theta`):

.. math::
    e = r - y_{log}, \qquad D[e]_k = a (e_k - e_{k-1}) + b\, D[e]_{k-1},
    \quad a = \frac{\tau}{1 + \tau / f}, \; b = \frac{1}{1 + \tau / f},

    V_k = \mathrm{clip}\big(-k_{p\theta} e_\theta - k_{d\theta} D[e_\theta]
          - k_{p\alpha} e_\alpha - k_{d\alpha} D[e_\alpha] + V_{ff,k}, \pm 10\big),

with the logged targets :math:`r = (\theta^*, \alpha^*)` and feed-forward :math:`V_{ff}`
(PRBS excitation from 4 s on), ``e_{-1} = D_{-1} = 0``. :func:`logged_pd_controller` is that
controller as a ripjax :class:`~ripjax.controllers.Controller`, driven by the log's
exogenous signals sample by sample; :func:`closed_loop_replay` runs it on a model from a
state estimated at ``start`` and reports how long the simulated loop stays up, against
the real one's whole log.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from ..controllers.base import Controller
from ..params import PlantParams

__all__ = ["PDGains", "logged_pd_controller", "pd_gains_from_log", "pd_outputs", "closed_loop_replay"]

DECAR = dict(kp_theta=6.0, kd_theta=1.8, kp_alpha=30.0, kd_alpha=2.5, tau=50.0, rate=500.0, v_max=10.0)


class PDGains(NamedTuple):
    kp: Any  # (2,) on (theta, alpha) errors [V/rad]
    kd: Any  # (2,) on the filtered differences [V s/rad]
    a: Any  # filter input gain
    b: Any  # filter pole
    v_max: Any  # output clamp [V]
    exo: Any  # (N, 3): target_theta, target_alpha [rad, log coordinates], feed-forward [V]
    k0: Any  # log sample index of t = 0 of the rollout
    ts: Any  # log sample time [s]
    e0: Any = (0.0, 0.0)  # filter state at t = 0: the last errors ...
    d0: Any = (0.0, 0.0)  # ... and filtered differences (zero at the log's start)


class PDState(NamedTuple):
    e_prev: Any  # (2,)
    d: Any  # (2,)


def _wrap(a):
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def _errors(g: PDGains, y, k):
    r = g.exo[k]
    y_log = jnp.stack([y[0], _wrap(jnp.pi - y[1])])
    return r[:2] - y_log, r[2]


@functools.cache
def logged_pd_controller() -> Controller:
    """The DECAR PD balance loop (module docstring) as a ripjax controller."""

    def init(g: PDGains, x0):
        del x0
        dt = jnp.asarray(g.a).dtype
        return PDState(e_prev=jnp.asarray(g.e0, dt), d=jnp.asarray(g.d0, dt))

    def step(g: PDGains, s: PDState, obs, t):
        k = jnp.clip(jnp.round(t / g.ts).astype(jnp.int32) + g.k0, 0, g.exo.shape[0] - 1)
        e, ff = _errors(g, obs.y, k)
        d = g.a * (e - s.e_prev) + g.b * s.d
        u = -jnp.dot(g.kp, e) - jnp.dot(g.kd, d) + ff
        return jnp.clip(u, -g.v_max, g.v_max), PDState(e_prev=e, d=d)

    return Controller(init=init, step=step, name="logged-pd")


def pd_gains_from_log(log, *, k0: int = 0, settings: dict | None = None, state: PDState | None = None) -> PDGains:
    s = {**DECAR, **(settings or {})}
    ts = float(np.median(np.diff(log.t)))
    a = s["tau"] / (1.0 + s["tau"] / s["rate"])
    b = 1.0 / (1.0 + s["tau"] / s["rate"])
    exo = np.stack([log.extra["target_theta"], log.extra["target_alpha"], log.extra["feedforward"]], axis=1)
    return PDGains(
        kp=np.array([s["kp_theta"], s["kp_alpha"]]), kd=np.array([s["kd_theta"], s["kd_alpha"]]),
        a=a, b=b, v_max=s["v_max"], exo=exo, k0=k0, ts=ts,
        e0=(0.0, 0.0) if state is None else tuple(np.asarray(state.e_prev, float)),
        d0=(0.0, 0.0) if state is None else tuple(np.asarray(state.d, float)),
    )  # fmt: skip


def pd_outputs(log, settings: dict | None = None) -> tuple[np.ndarray, PDState]:
    """The controller's outputs over the log's own measurements (to check it against the
    logged voltage), and its state after the last sample."""
    g = pd_gains_from_log(log, settings=settings)
    out = np.empty(log.t.size)
    e_prev, d = np.zeros(2), np.zeros(2)
    for k in range(log.t.size):  # plain numpy: an independent check of the jnp step
        y_log = np.array([log.theta[k], (np.pi - log.alpha[k] + np.pi) % (2 * np.pi) - np.pi])
        e = g.exo[k, :2] - y_log
        d = g.a * (e - e_prev) + g.b * d
        out[k] = np.clip(-g.kp @ e - g.kd @ d + g.exo[k, 2], -g.v_max, g.v_max)
        e_prev = e
    return out, PDState(e_prev=e_prev, d=d)


def closed_loop_replay(params: PlantParams, log, *, start: float = 4.0, fall: float = np.deg2rad(30.0),
                       counts_per_rev: int = 2048, settings: dict | None = None) -> dict:
    """Run the logged controller on ``params`` from the state estimated at ``start`` [s].

    The initial state comes from a fit of the model to the 50 ms of angles from ``start``
    on (:func:`ripjax.identify.lm.fit_states`); the controller's filter state from the
    logged angles before ``start``. Returns the time the simulated loop stays within
    ``fall`` of upright (``t_up`` [s] from ``start``; the whole remaining log if it never
    falls), the log's remaining duration, and the simulated and logged trajectories.
    """
    import ripjax
    from ..sensors import Sensor
    from .lm import fit_states
    from .segments import make_segments

    ts = float(np.median(np.diff(log.t)))
    k0 = int(round((start - log.t[0]) / ts))
    if not 1 <= k0 < log.t.size - 10:
        raise ValueError(f"start = {start} s is outside the log (0 .. {log.t[-1]:.3f} s)")
    head = log._replace(t=log.t[: k0], theta=log.theta[: k0], alpha=log.alpha[: k0], voltage=log.voltage[: k0],
                        extra={k: v[: k0] for k, v in log.extra.items()})
    _, st = pd_outputs(head, settings)
    seg = make_segments([log], 25, first=k0)
    seg = seg.take(np.array([0]))
    x0 = fit_states(params, seg, ts)[0]
    g = pd_gains_from_log(log, k0=k0, settings=settings, state=st)
    ctrl = logged_pd_controller()  # cached: every replay shares one compilation
    n = log.t.size - k0
    duration = (n - 1) * ts
    n_sub = max(1, int(np.ceil(ts / 1e-3 - 1e-9)))
    cfg = ripjax.RolloutConfig(duration=round(duration / ts) * ts, dt=ts / n_sub, ctrl_every=n_sub, save_every=1,
                               theta_dot_max=1e4, alpha_dot_max=1e4)
    res = ripjax.rollout(params, ctrl, g, jnp.asarray(x0), cfg,
                         sensor=Sensor(noise_std=jnp.zeros(2), counts_per_rev=jnp.asarray(float(counts_per_rev))))
    tr = res.trajectory
    t = np.asarray(tr.t)
    e = np.abs(np.asarray(ripjax.wrap_angle(np.asarray(tr.x)[:, 2] - np.pi)))
    out = np.flatnonzero(e > fall)
    t_up = float(t[out[0]]) if out.size else float(t[-1])
    return dict(t_up=t_up, fell=bool(out.size), remaining=float(t[-1]), start=float(start),
                t=t + start, x=np.asarray(tr.x), u=np.asarray(tr.u),
                logged_alpha=log.alpha[k0 : k0 + t.size], logged_theta=log.theta[k0 : k0 + t.size],
                logged_voltage=log.voltage[k0 : k0 + t.size])
