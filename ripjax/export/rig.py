r"""The controller as it runs on a rig: encoder angles in, voltage out.

ripjax's swing-ups, the LQR and the supervisor read the full state ``obs.x``; a rig measures
only the encoder angles ``(theta, alpha)``. :func:`rig_loop` wraps such a closed loop's
controller so that it sees, instead of the true state, the angles it measured and their
velocities from a first-order filtered difference (a "dirty derivative"),

.. math::
    v_k = a\,v_{k-1} + (1 - a)\,\frac{y_k - y_{k-1}}{T_s}, \qquad a = e^{-2\pi f_c T_s},
    \qquad v_0 = 0,

per angle (``f_c`` the cutoff [Hz], ``T_s`` the controller sample time). The exported code
(:mod:`ripjax.export`) is exactly this wrapped controller, so simulating ``rig_loop(loop)``
in ripjax is simulating what the exported code does. Output-feedback LQG (and its L1
augmentation) reads only ``obs.y`` and ``obs.u_prev`` and is not wrapped.

:func:`record_observations` runs a rollout and returns what the controller saw at every
sample (measured angles, previous applied input) and what it applied; :func:`replay` runs
a controller's ``init``/``step`` over such a record.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..closed_loop import LOOP_BUILDERS, PLANNERS, ClosedLoop, parse_name
from ..controllers.base import Controller, Observation
from ..sensors import measure

__all__ = ["DEFAULT_CUTOFF_HZ", "VelocityGains", "VelocityState", "with_velocity_estimate", "reads_state", "rig_loop",
           "record_observations", "replay"]  # fmt: skip

DEFAULT_CUTOFF_HZ = 50.0


class VelocityGains(NamedTuple):  # of with_velocity_estimate
    ctrl: Any  # the inner controller's gains
    vel_a: Any  # low-pass pole a = exp(-2 pi f_c T_s)
    ts: Any  # controller sample time T_s [s]


class VelocityState(NamedTuple):
    inner: Any
    y_prev: Any  # (2,) last measured (theta, alpha)
    v: Any  # (2,) filtered velocities (theta_dot, alpha_dot)
    started: Any  # bool


@functools.cache
def with_velocity_estimate(inner: Controller) -> Controller:
    """``inner`` fed ``x = (theta, v_theta, alpha, v_alpha)`` from the measured angles (module
    docstring); its gains are :class:`VelocityGains`."""

    def init(gains, x0):
        z = jnp.zeros(2, jnp.asarray(x0).dtype)
        return VelocityState(inner=inner.init(gains.ctrl, x0), y_prev=z, v=z, started=jnp.zeros((), bool))

    def step(gains, cstate, obs, t):
        a = gains.vel_a
        v_new = a * cstate.v + (1.0 - a) * (obs.y - cstate.y_prev) / gains.ts
        v = jnp.where(cstate.started, v_new, jnp.zeros_like(v_new))
        x = jnp.stack([obs.y[0], v[0], obs.y[1], v[1]])
        u, s = inner.step(gains.ctrl, cstate.inner, obs._replace(x=x), t)
        return u, VelocityState(inner=s, y_prev=obs.y, v=v, started=jnp.ones((), bool))

    def record(cstate):
        return {**inner.record(cstate.inner), "v_theta": cstate.v[0], "v_alpha": cstate.v[1]}

    return Controller(init=init, step=step, record=record, name=f"vel({inner.name})")


def reads_state(name: str) -> bool:
    """Whether the closed loop ``name`` reads the full state (everything but plain ``lqg``
    and ``l1-lqg``, which read the angles and the previous input, a learned ``policy``,
    which filters the angles itself as it did in training, and ``mpc``, which has its own
    velocity filter)."""
    if name in LOOP_BUILDERS or name in PLANNERS:
        return False
    sw, st = parse_name(name)
    return not (sw is None and st in ("lqg", "l1-lqg"))


def rig_loop(loop: ClosedLoop, cutoff_hz: float = DEFAULT_CUTOFF_HZ) -> ClosedLoop:
    """``loop`` with its controller fed from the encoder angles only (module docstring)."""
    if not (math.isfinite(cutoff_hz) and cutoff_hz > 0):
        raise ValueError(f"cutoff_hz must be a finite number > 0 [Hz], got {cutoff_hz}")
    if not reads_state(loop.name):
        return loop
    a = math.exp(-2.0 * math.pi * cutoff_hz * loop.ctrl_dt)
    gains = VelocityGains(loop.gains, jnp.asarray(a), jnp.asarray(loop.ctrl_dt))
    return loop._replace(controller=with_velocity_estimate(loop.controller), gains=gains)


def record_observations(plant, loop: ClosedLoop, x0, cfg, key=None) -> dict:
    """Run ``ripjax.rollout`` of ``loop`` (its sensor, ``key``) and return per controller sample:
    ``t``, ``x`` (true state), ``y`` (measured angles), ``u_prev`` and ``u`` (applied input), NumPy.

    The measurements are recomputed from the saved states with the rollout's own noise keys
    (``measure(sensor, x_i, fold_in(key, i))``), so they are what the controller saw.
    """
    from .. import rollout  # the package-level name (the module is being renamed)

    key = jax.random.key(0) if key is None else key
    cfg = dataclasses.replace(cfg, save_every=1)
    res = rollout(plant, loop.controller, loop.gains, jnp.asarray(x0), cfg, key=key, sensor=loop.sensor)
    tr = res.trajectory
    xs = jnp.asarray(tr.x)
    n = xs.shape[0]
    if loop.sensor is None:
        ys = jnp.stack([xs[:, 0], xs[:, 2]], axis=1)
    else:
        ys = jax.vmap(lambda x, i: measure(loop.sensor, x, jax.random.fold_in(key, i)))(xs, jnp.arange(n))
    u = np.asarray(tr.u)
    return {
        "t": np.asarray(tr.t),
        "x": np.asarray(xs),
        "y": np.asarray(ys),
        "u": u,
        "u_prev": np.concatenate([[0.0], u[:-1]]),
    }


def replay(controller: Controller, gains, rec: dict, v_max: float) -> np.ndarray:
    """``controller``'s outputs, clipped to ``+-v_max``, over the measured angles of ``rec``.

    A ``lax.scan``; ``obs.u_prev`` is the controller's own previous clipped output (0 at
    the first sample), as in the exported code; ``obs.x`` is the recorded true state (a
    :func:`rig_loop` controller does not read it).
    """
    x = jnp.asarray(rec["x"])
    y = jnp.asarray(rec["y"])
    t = jnp.asarray(rec["t"])

    def body(c, inp):
        cs, u_prev = c
        xi, yi, ti = inp
        u, cs = controller.step(gains, cs, Observation(x=xi, y=yi, u_prev=u_prev), ti)
        u = jnp.clip(u, -v_max, v_max)
        return (cs, u), u

    def run():
        c0 = (controller.init(gains, x[0]), jnp.zeros((), x.dtype))
        return jax.lax.scan(body, c0, (x, y, t))[1]

    return np.asarray(jax.jit(run)())
