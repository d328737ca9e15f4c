r"""A functional (gymnax-style) JAX environment of the Furuta pendulum: the simulator, stepped.

::

    env = FurutaEnv(EnvConfig(task="swingup"))
    params = env.default_params("rotpen")               # EnvParams: a pytree
    obs, state = env.reset(key, params)
    obs, state, reward, terminated, truncated, info = env.step(key, state, action, params)

Everything is pure: ``reset`` and ``step`` are ``jit``- and ``vmap``-able (``vmap`` over
keys, states, actions and, for domain randomization, over ``params``). The static
settings (:class:`EnvConfig`) live on the env object, which is hashable; the plant, the
sensor and the voltage limit live in :class:`EnvParams`, a pytree.

**Timing.** One env step is one controller sample, ``ctrl_dt = ctrl_every * dt``: the
action is clipped to ``+-V_max`` (the plant's amplifier limit, per plant) and held over
``ctrl_every`` plant steps at ``dt`` through :func:`ripjax.integrate.plant_step`, the rollout's
(RK4, the plant's input delay, e.g. the identified ``qube2``'s 2 ms, at most one sample,
and the divergence check). The encoders are read at every sample with
:func:`ripjax.sensors.measure`, the rollout's sensor model, with the step's ``key``
(noise only with ``EnvConfig.sensor_noise``). Given the same actions and keys the env's
states are those of :func:`ripjax.rollout` (``tests/test_env.py`` checks it, to round-off).

**Observation** (``EnvConfig.obs``), from the encoders only, as a real rig gives it:

- ``"sincos"`` (default): ``(cos theta, sin theta, cos alpha, sin alpha, w_theta, w_alpha)``;
- ``"angles"``: ``(theta, alpha, w_theta, w_alpha)`` (encoder angles, unwrapped);
- ``"state"``: the true state ``(theta, theta_dot, alpha, alpha_dot)`` (not available on a rig).

``w`` is the velocity estimated from the encoder angles ``y_k`` by a backward difference
through a first-order low-pass of cut-off ``f_c = vel_cutoff_hz``:

.. math:: w_k = a\,w_{k-1} + (1 - a)\,(y_k - y_{k-1})/T, \quad a = e^{-2\pi f_c T}

(``f_c = 0``: the plain difference; ``w_0 = 0``). With ``delay=True`` the observation
lags one sample (the agent at sample ``k`` sees the measurement of ``k - 1``).

**Reward** per step (dimensionless, at most 1):

.. math:: r = (1 - c_b)\,\tfrac12 (1 - \cos\alpha) + c_b\,e^{-(e_\alpha / \beta)^2}
          - c_\theta (\theta/\theta_{lim})^2 - c_u (V/V_{max})^2 - c_\omega (\dot\alpha/\omega_{ref})^2
          - c_{du} ((V_k - V_{k-1})/V_{max})^2

with ``e_alpha = wrap(alpha - pi)`` (1 upright and still, 0 hanging; ``V`` the applied
voltage; defaults ``c_b = 0.5``, ``beta = 0.1`` rad, ``c_theta = 0.1``, ``c_u = 0.05``,
``c_omega = 0.05``, ``omega_ref = 10`` rad/s, ``c_du = 0`` (the voltage-rate penalty, off); why these terms: ``docs/rl.md``).

**Termination**: ``|theta| > theta_limit`` (default 135 deg, inside the 138 deg that real
QUBE-Servo 2 logs reach; no documented end stop: ``docs/rl.md``), the rollout's
divergence test (a non-finite state or ``|theta_dot|``/``|alpha_dot|`` above 500 rad/s),
and for ``task="balance"`` a fall, ``|wrap(alpha - pi)| > fall_angle``. **Truncation** at
``max_steps``. On termination the state is frozen (as the rollout freezes a diverged run).

**Success** (``info["success"]``): the simulator's criterion
(:class:`ripjax.Metrics` ``success``): never diverged (nor terminated), inside
``upright_tol`` (4 deg) of upright now and at every plant step of the last
``min(success_window, episode length)`` seconds (1 s). At the last step of an episode it
equals ``rollout(...).metrics.success`` over the same horizon.

**Tasks**: ``"swingup"`` starts hanging, ``alpha ~ U(-init_alpha, init_alpha)`` (0.1 rad),
at rest; ``"balance"`` starts tilted, ``alpha = pi + tilt``, ``|tilt| ~ U(0, init_tilt)``
(the thesis's 15.66 deg) of either sign, at rest.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..engine import RolloutConfig
from ..integrate import plant_step
from ..kernels import shared_flag, sincos, upright_error
from ..params import PlantParams, preset
from ..sensors import QUBE2_COUNTS, Sensor, measure

__all__ = ["EnvConfig", "EnvParams", "EnvState", "FurutaEnv", "TASKS", "OBS_KINDS", "obs_size"]

TASKS = ("swingup", "balance")
OBS_KINDS = ("sincos", "angles", "state")
_ROLLOUT = RolloutConfig()  # the simulator's divergence bounds and success criterion
_LIMITS = (_ROLLOUT.theta_dot_max, _ROLLOUT.alpha_dot_max)
THESIS_TILT = float(np.deg2rad(15.66))


def obs_size(kind: str) -> int:
    return {"sincos": 6, "angles": 4, "state": 4}[kind]


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Static settings of an env (hashable; one compilation per distinct config).

    task: ``"swingup"`` or ``"balance"``; dt: plant step [s]; ctrl_every: plant steps per
    env step; max_steps: episode length [env steps] (truncation); obs: ``"sincos"``,
    ``"angles"`` or ``"state"``; delay: observe one sample late; vel_cutoff_hz: the
    velocity estimate's low-pass [Hz] (0: none); sensor_noise: draw the encoders' Gaussian
    noise (``EnvParams.sensor.noise_std``; off: quantization only, and no random draw per
    step, which is most of a noiseless step's cost); theta_limit: arm-angle termination [rad];
    fall_angle: the balance task's termination [rad] from upright; c_theta, c_u, c_omega:
    reward weights, omega_ref: the reward's pendulum-rate scale [rad/s]; c_du: the weight of
    the voltage-rate penalty ``c_du ((V_k - V_{k-1})/V_max)^2`` (0: none); action_filter_hz:
    a first-order low-pass of cut-off ``f_u`` on the voltage, ``V_k = b V_{k-1} + (1 - b) clip(a_k)``,
    ``b = exp(-2 pi f_u T)``, ``V_{-1} = 0`` (0: none; part of the policy: its controller and
    export apply it too); c_band, band:
    the weight and width [rad] of the reward's narrow upright term; init_alpha: swing-up start, ``|alpha| <=`` this [rad]; init_tilt: balance
    start, ``|tilt| <=`` this [rad]; init_random: the fraction of swing-up starts drawn at a
    pendulum angle uniform over the circle (at rest) instead of hanging (a training
    curriculum: those episodes begin near upright too; 0: none); upright_tol, success_window: the success criterion
    (the rollout's defaults).
    """

    task: str = "swingup"
    dt: float = 1e-3
    ctrl_every: int = 2
    max_steps: int = 2500
    obs: str = "sincos"
    delay: bool = False
    sensor_noise: bool = False
    vel_cutoff_hz: float = 50.0
    theta_limit: float = 0.75 * np.pi
    fall_angle: float = np.pi / 6
    c_theta: float = 0.1
    c_u: float = 0.05
    c_omega: float = 0.05
    omega_ref: float = 10.0
    c_du: float = 0.0
    action_filter_hz: float = 0.0
    c_band: float = 0.5
    band: float = 0.1
    init_alpha: float = 0.1
    init_tilt: float = THESIS_TILT
    init_random: float = 0.0
    upright_tol: float = _ROLLOUT.upright_tol
    success_window: float = _ROLLOUT.success_window

    def __post_init__(self):
        def bad(field, rule, value):
            raise ValueError(f"EnvConfig.{field} {rule}, got {value!r}")

        if self.task not in TASKS:
            bad("task", f"must be one of {TASKS}", self.task)
        if self.obs not in OBS_KINDS:
            bad("obs", f"must be one of {OBS_KINDS}", self.obs)
        if not (np.isfinite(self.dt) and self.dt > 0):
            bad("dt", "must be a finite number > 0 [s]", self.dt)
        for f in ("ctrl_every", "max_steps"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                bad(f, "must be an integer >= 1", v)
        for f in ("vel_cutoff_hz", "action_filter_hz", "c_theta", "c_u", "c_omega", "c_du", "c_band", "init_alpha", "init_tilt", "success_window"):
            v = getattr(self, f)
            if not (np.isfinite(v) and v >= 0):
                bad(f, "must be a finite number >= 0", v)
        if self.c_band > 1:
            bad("c_band", "must be in [0, 1]", self.c_band)
        if not 0 <= self.init_random <= 1:
            bad("init_random", "must be in [0, 1]", self.init_random)
        for f in ("theta_limit", "fall_angle", "upright_tol", "omega_ref", "band"):
            v = getattr(self, f)
            if not v > 0:
                bad(f, "must be > 0 [rad]", v)

    @property
    def ctrl_dt(self) -> float:
        return self.dt * self.ctrl_every

    @property
    def duration(self) -> float:
        """Episode length [s]."""
        return self.max_steps * self.ctrl_dt


class EnvParams(NamedTuple):
    """What may differ between envs (a pytree; domain randomization batches it):
    ``plant`` (:class:`~ripjax.params.PlantParams`; its ``V_max`` is the action limit),
    ``sensor`` (:class:`~ripjax.sensors.Sensor`: noise std (2,) [rad], counts/rev)."""

    plant: PlantParams
    sensor: Sensor


class EnvState(NamedTuple):
    """The env's state, every leaf a scalar (a contiguous vector under vmap: what the CPU's
    SIMD units want). ``y_*``: the last encoder reading; ``w_*``: the velocity estimate; ``obs_prev``:
    the observation of the last sample (for ``delay``; empty without); ``t_last_out``: the last time
    [s] out of the upright band (the rollout's metric); ``done``: terminated."""

    theta: Any
    theta_dot: Any
    alpha: Any
    alpha_dot: Any
    y_theta: Any
    y_alpha: Any
    w_theta: Any
    w_alpha: Any
    obs_prev: Any
    u_prev: Any
    step: Any
    t_last_out: Any
    done: Any

    @property
    def x(self):
        """The true state ``(theta, theta_dot, alpha, alpha_dot)`` (shape ``(..., 4)``)."""
        return jnp.stack([self.theta, self.theta_dot, self.alpha, self.alpha_dot], axis=-1)

    @property
    def y(self):
        """The last encoder reading ``(theta, alpha)`` (shape ``(..., 2)``)."""
        return jnp.stack([self.y_theta, self.y_alpha], axis=-1)

    @property
    def w(self):
        """The velocity estimate ``(theta, alpha)`` (shape ``(..., 2)``)."""
        return jnp.stack([self.w_theta, self.w_alpha], axis=-1)


@dataclasses.dataclass(frozen=True)
class FurutaEnv:
    """The functional env; see the module docstring. Hashable: pass it as a static argument."""

    config: EnvConfig = EnvConfig()

    # ------------------------------------------------------------------ params
    def default_params(self, preset_name: str = "qube2", *, plant: PlantParams | None = None,
                       noise_std=(0.0, 0.0), counts_per_rev: float = QUBE2_COUNTS, dtype=jnp.float32) -> EnvParams:  # fmt: skip
        """Nominal :class:`EnvParams`: a preset's plant (or ``plant``), 2048-count encoders
        and ``noise_std`` [rad] of Gaussian encoder noise (default none), in ``dtype``."""
        p = preset(preset_name) if plant is None else plant
        ns = np.broadcast_to(np.asarray(noise_std, np.float64), (2,))
        if not (np.all(np.isfinite(ns)) and np.all(ns >= 0)):
            raise ValueError(f"noise_std must be two finite numbers >= 0 [rad], got {noise_std!r}")
        if np.any(ns > 0) and not self.config.sensor_noise:
            raise ValueError("noise_std > 0 needs EnvConfig(sensor_noise=True) (the env would ignore it)")
        d = float(np.max(np.asarray(p.delay)))
        if not (np.isfinite(d) and 0 <= d <= self.config.ctrl_dt * (1 + 1e-9)):
            raise ValueError(f"plant field 'delay' must be in [0, ctrl_dt = {self.config.ctrl_dt:g}] s for the env, got {d:g} s")
        if not (np.isfinite(counts_per_rev) and counts_per_rev >= 0):
            raise ValueError(f"counts_per_rev must be a finite number >= 0 (0: no quantization), got {counts_per_rev!r}")
        cast = lambda v: jnp.asarray(v, dtype)  # noqa: E731
        return EnvParams(plant=jax.tree_util.tree_map(cast, p),
                         sensor=Sensor(noise_std=cast(ns), counts_per_rev=cast(counts_per_rev)))  # fmt: skip

    # ------------------------------------------------------------------ reset
    def initial_state(self, key, params: EnvParams):
        """A start state ``(4,)`` of the task (module docstring); one random draw of two
        uniforms (cheap: an auto-reset draws it for every env at every step)."""
        c = self.config
        dtype = jnp.asarray(params.plant.g).dtype
        r = jax.random.uniform(key, (2,), dtype)
        if c.task == "swingup":
            a = c.init_alpha * (2.0 * r[0] - 1.0)
            if c.init_random > 0:  # r[1] is unused by the hanging start: it picks the kind of start
                a = jnp.where(r[1] < c.init_random, 2.0 * jnp.pi * (r[0] - 0.5), a)
        else:
            tilt = c.init_tilt * r[0]
            a = jnp.pi + jnp.where(r[1] < 0.5, tilt, -tilt)
        z = jnp.zeros((), dtype)
        return jnp.stack([z, z, a, z])

    def reset(self, key, params: EnvParams):
        """``(obs, state)``: a task start (``initial_state``), read through the sensor."""
        if self.config.sensor_noise:
            k_x, k_y = jax.random.split(key)
        else:
            k_x = k_y = key  # the reading draws nothing
        return self.reset_to(k_y, params, self.initial_state(k_x, params))

    def reset_to(self, key, params: EnvParams, x0):
        """``(obs, state)`` from the given state ``x0 = (theta, theta_dot, alpha, alpha_dot)``;
        ``key`` seeds the first encoder reading (the rollout's ``fold_in(key, 0)``)."""
        dtype = jnp.asarray(params.plant.g).dtype
        x0 = jnp.asarray(x0, dtype)
        y = self._measure(params, x0, key, dtype)
        z = jnp.zeros((), dtype)
        # as the rollout: t_last_out is the last time out of the band, 0 if never
        state = EnvState(theta=x0[0], theta_dot=x0[1], alpha=x0[2], alpha_dot=x0[3], y_theta=y[0], y_alpha=y[1],
                         w_theta=z, w_alpha=z,
                         obs_prev=jnp.zeros(obs_size(self.config.obs) if self.config.delay else 0, dtype), u_prev=z,
                         step=jnp.zeros((), jnp.int32), t_last_out=z, done=jnp.zeros((), bool))  # fmt: skip
        obs = self._features(state)
        return obs, (state._replace(obs_prev=obs) if self.config.delay else state)

    # ------------------------------------------------------------------ step
    def _measure(self, params: EnvParams, xs, key, dtype):
        return measure(params.sensor, xs, key if self.config.sensor_noise else None).astype(dtype)

    def observation(self, s: EnvState):
        """The observation of the state ``s`` without the delay (module docstring)."""
        return self._features(s)

    def _features(self, s: EnvState):
        kind = self.config.obs
        if kind == "state":
            return jnp.stack([s.theta, s.theta_dot, s.alpha, s.alpha_dot], axis=-1)
        if kind == "angles":
            return jnp.stack([s.y_theta, s.y_alpha, s.w_theta, s.w_alpha], axis=-1)
        st, ct = sincos(s.y_theta)
        sa, ca = sincos(s.y_alpha)
        return jnp.stack([ct, st, ca, sa, s.w_theta, s.w_alpha], axis=-1)

    def step(self, key, state: EnvState, action, params: EnvParams):
        """``(obs, state, reward, terminated, truncated, info)`` after one controller sample.

        ``action``: the motor voltage [V] (shape ``()`` or ``(1,)``), clipped to
        ``+-V_max``. ``key`` seeds this sample's encoder noise. No auto-reset (see
        :meth:`step_autoreset`). ``info``: ``success``, ``u`` (applied voltage), ``e_alpha``
        (``wrap(alpha - pi)``), ``x`` (the true state (4,)), ``diverged``.
        """
        c = self.config
        p = params.plant
        dtype = jnp.asarray(p.g).dtype
        u = jnp.clip(jnp.reshape(jnp.asarray(action, dtype), ()), -p.V_max, p.V_max)
        if c.action_filter_hz > 0:  # the policy's own voltage low-pass (u_prev: the last applied voltage)
            b = float(np.exp(-2.0 * np.pi * c.action_filter_hz * c.ctrl_dt))
            u = b * state.u_prev + (1.0 - b) * u
        u = jnp.where(state.done, jnp.zeros((), dtype), u)
        xs = (state.theta, state.theta_dot, state.alpha, state.alpha_dot)
        zero = jnp.zeros((), dtype)
        tol = c.upright_tol
        t0 = state.step.astype(dtype) * c.ctrl_dt
        tlo, div = state.t_last_out, state.done
        for j in range(c.ctrl_every):  # the rollout's plant steps, and its band test
            st = plant_step(p, xs, state.u_prev, u, j, c.dt, div, _LIMITS)
            xs, div = st.xs, st.live == 0.0
            tlo = jnp.where((jnp.abs(upright_error(xs[2])) >= tol) & ~div, t0 + (j + 1) * c.dt, tlo)
        num_bad = div & ~state.done
        t_now = t0 + c.ctrl_dt
        y = self._measure(params, xs, key, dtype)
        a = float(np.exp(-2.0 * np.pi * c.vel_cutoff_hz * c.ctrl_dt)) if c.vel_cutoff_hz > 0 else 0.0
        g = (1.0 - a) / c.ctrl_dt
        wt = a * state.w_theta + g * (y[0] - state.y_theta)
        wa = a * state.w_alpha + g * (y[1] - state.y_alpha)
        new = state._replace(theta=xs[0], theta_dot=xs[1], alpha=xs[2], alpha_dot=xs[3], y_theta=y[0], y_alpha=y[1],
                             w_theta=wt, w_alpha=wa, u_prev=u, step=state.step + 1, t_last_out=tlo)  # fmt: skip
        feat = self._features(new)
        if c.delay:
            obs, new = state.obs_prev, new._replace(obs_prev=feat)
        else:
            obs = feat

        e_al = upright_error(xs[2])
        reward = ((1.0 - c.c_band) * 0.5 * (1.0 - sincos(xs[2])[1]) + c.c_band * jnp.exp(-((e_al / c.band) ** 2))
                  - c.c_theta * (xs[0] / c.theta_limit) ** 2 - c.c_u * (u / p.V_max) ** 2
                  - c.c_omega * (xs[3] / c.omega_ref) ** 2)  # fmt: skip
        if c.c_du > 0:  # the voltage-rate penalty (smooth voltage); u_prev: the last sample's applied voltage
            reward = reward - c.c_du * ((u - state.u_prev) / p.V_max) ** 2
        terminated = num_bad | state.done | (jnp.abs(xs[0]) > c.theta_limit)
        if c.task == "balance":
            terminated = terminated | (jnp.abs(e_al) > c.fall_angle)
        reward = jnp.where(state.done, zero, reward)
        truncated = (new.step >= c.max_steps) & ~terminated
        window = min(c.success_window, c.duration)
        success = ~terminated & (tlo <= t_now - window + 1e-9 * c.dt) & (jnp.abs(e_al) < tol)
        new = new._replace(done=terminated)
        info = {"success": success, "u": u, "e_alpha": e_al, "x": new.x, "diverged": num_bad}
        return obs, new, reward.astype(dtype), terminated, truncated, info

    def step_autoreset(self, key, state: EnvState, action, params: EnvParams, reset_params: EnvParams | None = None):
        """:meth:`step`, then, where the episode ended, a fresh :meth:`reset` (gymnax's and
        Gymnasium's ``SAME_STEP`` auto-reset): the returned ``obs``/``state`` are the new
        episode's; ``info["final_obs"]`` holds the last observation of the old one.
        ``reset_params`` (default ``params``): the plant of the next episode (domain
        randomization draws it per episode)."""
        if self.config.sensor_noise:
            k_step, k_reset = jax.random.split(key)
        else:
            k_step = k_reset = key  # the step draws nothing
        obs, st, r, term, trunc, info = self.step(k_step, state, action, params)
        rp = params if reset_params is None else reset_params
        _, st_r = self.reset(k_reset, rp)
        end = shared_flag(term | trunc, jnp.asarray(params.plant.g).dtype) > 0.5  # once for ~13 selects
        st_out = jax.tree_util.tree_map(lambda a, b: jnp.where(end, a, b), st_r, st)
        # the observation of whichever state is kept (one evaluation; final_obs is dropped by
        # XLA where the caller does not use it)
        obs_out = jnp.where(end, st_r.obs_prev, obs) if self.config.delay else self._features(st_out)
        info = dict(info, final_obs=obs)
        return obs_out, st_out, r, term, trunc, info
