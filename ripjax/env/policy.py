r"""Policies: a small MLP over the env's observation, and the bridge back into the simulator.

A policy is ``u = v_scale * tanh(f_net(s * obs))`` [V], with ``f_net`` an MLP (tanh hidden
layers, linear output), ``s`` a fixed per-feature input scale (velocities divided by
10 rad/s) and ``v_scale`` the nominal plant's ``V_max``. Its parameters are a pytree
(:class:`MlpParams`): an ES population ``vmap``s over it.

:func:`policy_controller` wraps a policy as a ripjax
:class:`~ripjax.controllers.Controller`: its ``cstate`` repeats the env's observation
pipeline (the velocity estimate's low-pass and the optional one-sample delay) on the
encoder angles ``obs.y``, so that the policy sees in :func:`ripjax.rollout`,
``ripjax.sweep.run_sweep`` and ``ripjax.viz`` what it saw in training; its gains are the
policy's parameters. ``record()["mode"]`` is 1 while the measured pendulum is within
``engage_angle`` (30 deg, the supervisor's switching angle) of upright, so that the
rollout's ``swingup_time`` (the start of the first stretch of 1 s inside it) means what it
means for the supervisor's loops. :func:`policy_closed_loop` makes a
:class:`~ripjax.closed_loop.ClosedLoop` of it for the sweep and the recordings.

A policy file (:func:`save_policy`, ``.npz``) holds the weights and the settings of the env
it was trained on (``env_config``: the observation, its velocity filter and delay, the
sample time), so that the closed-loop name ``policy`` with ``[policy] file = "FILE.npz"``
(:func:`policy_from_config`, through :func:`ripjax.closed_loop.build`) rebuilds the
controller for ``ripjax simulate``, ``ripjax sweep`` and everything else that takes a
closed-loop name and ``--config``.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..closed_loop import ClosedLoop
from ..controllers.base import Controller
from ..kernels import sincos
from ..sensors import Sensor
from .core import EnvConfig, obs_size

__all__ = ["MlpParams", "init_mlp", "mlp_apply", "obs_scale", "policy_controller", "policy_closed_loop", "sweep_policy", "count_params",
           "save_policy", "load_policy", "read_policy", "policy_from_config", "policy_env_config", "policy_program"]


def obs_scale(kind: str) -> np.ndarray:
    """Fixed input scale per feature: angles and sin/cos as they are, velocities / 10 rad/s."""
    return {"sincos": np.array([1, 1, 1, 1, 0.1, 0.1]), "angles": np.array([1, 1, 0.1, 0.1]),
            "state": np.array([1, 0.1, 1, 0.1])}[kind]  # fmt: skip


class MlpParams(NamedTuple):  # an MLP policy's parameters (its gains)
    layers: list  # [(W (n_in, n_out), b (n_out,)), ...]: tanh hidden layers, linear output
    v_scale: Any  # output scale [V]: u = v_scale tanh(...)


def init_mlp(key, obs_kind: str, hidden=(32, 32), v_scale: float = 10.0, dtype=jnp.float32, out_scale: float = 0.1):
    """Policy parameters: Glorot-normal hidden layers, zero biases, a small output layer."""
    sizes = (obs_size(obs_kind), *hidden, 1)
    layers = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        key, k = jax.random.split(key)
        std = math.sqrt(2.0 / (a + b)) * (out_scale if i == len(sizes) - 2 else 1.0)
        layers.append((std * jax.random.normal(k, (a, b), dtype), jnp.zeros((b,), dtype)))
    return MlpParams(layers, jnp.asarray(v_scale, dtype))


def save_policy(path, params, config: EnvConfig | None = None) -> None:
    """Write an MLP policy's parameters to ``path`` (``.npz``: ``W0, b0, W1, ..., v_scale``)
    and, with ``config``, the env's settings it was trained with (``env_config``, JSON)."""
    arrays = {f"W{i}": np.asarray(W) for i, (W, _) in enumerate(params.layers)}
    arrays |= {f"b{i}": np.asarray(b) for i, (_, b) in enumerate(params.layers)}
    if config is not None:
        arrays["env_config"] = np.asarray(json.dumps(dataclasses.asdict(config)))
    np.savez(path, v_scale=np.asarray(params.v_scale), **arrays)


def read_policy(path, dtype=jnp.float32):
    """``(params, config)`` of a policy file: the weights (:func:`load_policy`) and the
    :class:`~ripjax.env.core.EnvConfig` it was trained with (the default ``EnvConfig()``
    for a file written without one). Raises ``ValueError`` naming the file otherwise."""
    params = load_policy(path, dtype)
    with np.load(path) as z:
        if "env_config" not in z.files:
            return params, EnvConfig()
        try:
            fields = json.loads(str(z["env_config"]))
            config = EnvConfig(**fields)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{path}: env_config is not an EnvConfig ({e})") from None
    n_in = int(np.shape(params.layers[0][0])[0])
    if n_in != obs_size(config.obs):
        raise ValueError(f"{path}: the first layer takes {n_in} inputs, the {config.obs!r} observation has "
                         f"{obs_size(config.obs)}")  # fmt: skip
    return params, config


def policy_from_config(model, cfg: dict, source: str = "config"):
    """The builder of the closed-loop name ``policy`` (:data:`ripjax.closed_loop.LOOP_BUILDERS`):
    ``(controller, gains, ctrl_dt)`` of the policy file ``cfg["policy"]["file"]``.
    ``model`` (the nominal plant) is not used: the policy's model is its training."""
    from ..closed_loop import ConfigError

    del model
    f = cfg["policy"]["file"]
    if not f:
        raise ConfigError(f'{source}: policy.file must name the policy\'s .npz file ([policy] file = "policy.npz")')
    if not Path(f).is_file():
        raise ConfigError(f"{source}: policy.file {f!r} is not a file")
    try:
        params, config = read_policy(f, jnp.float64)
    except (ValueError, OSError, KeyError) as e:
        raise ConfigError(f"{source}: policy.file: {e}") from None
    return policy_controller(config), params, config.ctrl_dt


def load_policy(path, dtype=jnp.float32):
    """An MLP policy written by :func:`save_policy` (e.g. ``docs/results/rl_es_swingup_policy.npz``)."""
    with np.load(path) as z:
        n = sum(1 for k in z.files if k.startswith("W") and k[1:].isdigit())
        if n == 0 or "v_scale" not in z.files or any(f"b{i}" not in z.files for i in range(n)):
            raise ValueError(f"{path}: not a policy file (expected W0, b0, ..., v_scale)")
        layers = [(jnp.asarray(z[f"W{i}"], dtype), jnp.asarray(z[f"b{i}"], dtype)) for i in range(n)]
        return MlpParams(layers, jnp.asarray(z["v_scale"], dtype))


def count_params(params) -> int:
    return int(sum(np.size(v) for v in jax.tree_util.tree_leaves(params.layers)))


def mlp_apply(params, obs, obs_kind: str):
    """The voltage [V] for one observation (shape ``(obs_size,)``)."""
    h = obs * jnp.asarray(obs_scale(obs_kind), obs.dtype)
    layers = params.layers
    for W, b in layers[:-1]:
        h = jnp.tanh(h @ W.astype(h.dtype) + b.astype(h.dtype))
    W, b = layers[-1]
    out = (h @ W.astype(h.dtype) + b.astype(h.dtype))[0]
    return params.v_scale.astype(h.dtype) * jnp.tanh(out)


@functools.cache
def policy_controller(config: EnvConfig, engage_angle: float = math.pi / 6) -> Controller:
    """The MLP policy trained on an env with ``config`` as a ripjax controller (see the
    module docstring). Gains: the policy's parameters. Its sample time must be the env's
    ``ctrl_dt`` (``RolloutConfig(dt=config.dt, ctrl_every=config.ctrl_every)``)."""
    kind, T = config.obs, config.ctrl_dt
    a = float(np.exp(-2.0 * np.pi * config.vel_cutoff_hz * T)) if config.vel_cutoff_hz > 0 else 0.0
    bf = float(np.exp(-2.0 * np.pi * config.action_filter_hz * T)) if config.action_filter_hz > 0 else None

    def features(y, w):
        if kind == "angles":
            return jnp.stack([y[0], y[1], w[0], w[1]])
        st, ct = sincos(y[0])
        sa, ca = sincos(y[1])
        return jnp.stack([ct, st, ca, sa, w[0], w[1]])

    def init(gains, x0):
        dt = jnp.asarray(x0).dtype
        z2 = jnp.zeros(2, dt)
        return {"y": z2, "w": z2, "obs_prev": jnp.zeros(obs_size(kind), dt), "first": jnp.ones((), bool),
                "mode": jnp.zeros((), jnp.int32), "u": jnp.zeros((), dt)}  # fmt: skip

    def step(gains, cs, obs, t):
        del t
        y = jnp.asarray(obs.y)
        if kind == "state":
            feat = jnp.asarray(obs.x)
            w = cs["w"]
        else:
            d = (y - cs["y"]) / T
            w = jnp.where(cs["first"], jnp.zeros_like(y), a * cs["w"] + (1.0 - a) * d)
            feat = features(y, w)
        o = jnp.where(cs["first"], feat, cs["obs_prev"]) if config.delay else feat
        u = mlp_apply(gains, o.astype(y.dtype), kind)
        if bf is not None:  # the env's voltage low-pass (EnvConfig.action_filter_hz); its state starts at 0
            u = bf * cs["u"] + (1.0 - bf) * u
        e = (y[1] - 2.0 * np.pi * jnp.floor(y[1] / (2.0 * np.pi))) - np.pi
        mode = (jnp.abs(e) < engage_angle).astype(jnp.int32)
        return u, {"y": y, "w": w, "obs_prev": feat, "first": jnp.zeros((), bool), "mode": mode, "u": u}

    def record(cs):
        return {"mode": cs["mode"]}

    ctrl = Controller(init=init, step=step, record=record, name=f"mlp-policy[{kind}]")
    _ENV_OF[ctrl] = config
    return ctrl


_ENV_OF: dict = {}  # policy controller -> the EnvConfig it was built for (policy_controller is cached)


def policy_program(prog, loop: ClosedLoop) -> str:
    r"""The export program (:mod:`ripjax.export.program`) of :func:`policy_controller`: the filtered velocity
    estimate ``w_k = a w_{k-1} + (1 - a) (y_k - y_{k-1}) / T_s`` (``w_0 = 0``), the features
    (``angles``: theta, alpha, w; ``sincos``: cos, sin of each angle, w), optionally one sample
    late, scaled, then ``u = v_scale tanh(W_L^T h_L + b_L)`` with ``h_{l+1} = tanh(W_l^T h_l + b_l)``.
    Weights ``W_l`` are stored row-major, shape (inputs, outputs)."""
    from ..export.program import ExportError, velocity_estimate

    config = policy_env_config(loop.controller)
    if config is None:
        raise ExportError(f"closed loop {loop.name!r}: its controller is not a policy of ripjax.env.policy")
    if config.obs == "state":
        raise ExportError("a policy trained on the true state (EnvConfig.obs = 'state') cannot run on a rig, which "
                          "measures only the angles; train it with obs 'sincos' or 'angles'")  # fmt: skip
    T = config.ctrl_dt
    a = float(np.exp(-2.0 * np.pi * config.vel_cutoff_hz * T)) if config.vel_cutoff_hz > 0 else 0.0
    _, w0, _, w1 = velocity_estimate(prog, a, T)
    if config.obs == "angles":
        feats = ["theta", "alpha", w0, w1]
    else:
        feats = ["cos(theta)", "sin(theta)", "cos(alpha)", "sin(alpha)", w0, w1]
    feats = [prog.let(f"pol_f{k}", f) for k, f in enumerate(feats)]
    if config.delay:  # the policy sees the previous sample's features (the first sample's at the start)
        prog.state["first"] = 1.0
        for k in range(len(feats)):
            prog.state[f"o{k}"] = 0.0
        seen = [prog.let(f"pol_o{k}", f"sel(S.first, pol_f{k}, S.o{k})") for k in range(len(feats))]
    else:
        seen = feats
    scale = obs_scale(config.obs)
    h = [prog.let(f"pol_h0_{k}", f"{v} * {float(scale[k])!r}") for k, v in enumerate(seen)]
    layers = loop.gains.layers
    for li, (W, b) in enumerate(layers):
        W, b = np.asarray(W, np.float64), np.asarray(b, np.float64)
        n_in, n_out = W.shape
        prog.const(f"MLP_W{li}", W)
        prog.const(f"MLP_B{li}", b)
        last = li == len(layers) - 1
        out = []
        for j in range(n_out):
            z = " + ".join(f"MLP_W{li}[{i * n_out + j}] * {h[i]}" for i in range(n_in))
            z = f"({z}) + MLP_B{li}[{j}]"
            out.append(prog.let(f"pol_h{li + 1}_{j}", z if last else f"tanh({z})"))
        h = out
    prog.const("MLP_V_SCALE", float(np.asarray(loop.gains.v_scale)))
    if config.delay:
        for k in range(len(feats)):
            prog.let(f"S.o{k}", f"pol_f{k}")
        prog.let("S.first", "0.0")
    prog.notes.append(f"Learned MLP policy ({config.obs} observation, {len(layers) - 1} tanh hidden layers of "
                      f"{', '.join(str(np.shape(W)[1]) for W, _ in layers[:-1])}); velocities: its own filtered "
                      f"differences, cutoff {config.vel_cutoff_hz!r} Hz{'; features one sample late' if config.delay else ''}"
                      f"{f'; voltage low-pass {config.action_filter_hz!r} Hz' if config.action_filter_hz > 0 else ''}.")  # fmt: skip
    if config.action_filter_hz > 0:  # the voltage low-pass the policy was trained with (state starts at 0)
        bf = float(np.exp(-2.0 * np.pi * config.action_filter_hz * T))
        prog.state["pol_uf"] = 0.0
        prog.let("pol_un", f"MLP_V_SCALE * tanh({h[0]})")
        prog.let("pol_u", f"{bf!r} * S.pol_uf + {1.0 - bf!r} * pol_un")
        prog.let("S.pol_uf", "pol_u")
        return "pol_u"
    return prog.let("pol_u", f"MLP_V_SCALE * tanh({h[0]})")


def policy_env_config(controller: Controller) -> EnvConfig | None:
    """The :class:`~ripjax.env.core.EnvConfig` that :func:`policy_controller` built
    ``controller`` for (its observation pipeline: features, velocity filter, delay, sample
    time), or None for a controller that is not a policy (used by :mod:`ripjax.export`)."""
    return _ENV_OF.get(controller)


def policy_closed_loop(params, config: EnvConfig, *, noise_std=(0.0, 0.0), counts_per_rev: float = 2048.0,
                       name: str = "policy") -> ClosedLoop:  # fmt: skip
    """A :class:`~ripjax.closed_loop.ClosedLoop` of the policy: controller, gains (the
    policy's parameters), ``ctrl_dt`` and the encoder model the env used (2048 counts,
    ``noise_std``). For :func:`ripjax.rollout` use ``loop.controller``, ``loop.gains``,
    ``sensor=loop.sensor`` and ``RolloutConfig(dt=config.dt, ctrl_every=config.ctrl_every)``."""
    sensor = Sensor(noise_std=jnp.asarray(noise_std, jnp.float64), counts_per_rev=jnp.asarray(float(counts_per_rev)))
    return ClosedLoop(name=name, controller=policy_controller(config), gains=params, ctrl_dt=config.ctrl_dt,
                      sensor=sensor, config={"timing": {"ctrl_dt": config.ctrl_dt}})  # fmt: skip


def sweep_policy(params, config: EnvConfig, model, dist, *, n: int, seed: int = 0, duration: float = 5.0,
                 noise_std=(0.0, 0.0), counts_per_rev: float = 2048.0, dtype: str = "float32", **kw) -> dict:  # fmt: skip
    """``ripjax.sweep.run_sweep`` of the policy (the summary dict; see ``docs/sweeps.md``).

    The sweep picks the start states that a distribution file leaves out by the loop's
    name: a ``task="swingup"`` policy runs as ``policy`` (hanging starts, as a swing-up);
    a ``"balance"`` one under the stand-in name ``"lqr"`` (+-15.66 deg), with the summary's
    ``controller`` set back to ``policy``, and no files (``out`` is refused: they would name
    the stand-in)."""
    from ..sweep import run_sweep

    loop = policy_closed_loop(params, config, noise_std=noise_std, counts_per_rev=counts_per_rev, name="policy")
    if config.task == "swingup":
        return run_sweep(loop, model, dist, n=n, seed=seed, duration=duration, dt=config.dt, dtype=dtype, **kw)
    if "out" in kw:
        raise ValueError("sweep_policy: out is not supported for a balance policy (the files would name the stand-in); "
                         "save the returned summary")  # fmt: skip
    res = run_sweep(loop._replace(name="lqr"), model, dist, n=n, seed=seed, duration=duration, dt=config.dt,
                    dtype=dtype, **kw)  # fmt: skip
    if res is not None:
        res["setup"]["controller"] = loop.name
    return res


def _register_export():
    from ..export.program import PROGRAM_BUILDERS

    PROGRAM_BUILDERS["policy"] = policy_program


_register_export()
