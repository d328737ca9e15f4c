"""Synthetic rig logs from known parameters: the honest test of an identification method.

A log is simulated from ``params`` under a seeded excitation voltage, integrated finely
(``n_sub`` RK4 steps per sample, the plant's delay included), then measured like a QUBE:
Gaussian noise and 2048-count quantization on both angles.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..params import PlantParams

__all__ = ["excitation", "synthetic_log"]


def excitation(rng: np.random.Generator, n: int, ts: float, *, amplitude: float = 2.0,
               hold: tuple[float, float] = (0.05, 0.3)) -> np.ndarray:
    """A random multi-level step voltage [V]: levels uniform in ``+-amplitude``, each held
    for a time uniform in ``hold`` [s] (a PRBS-like signal rich in the pendulum's band)."""
    v = np.empty(n)
    k = 0
    while k < n:
        m = max(1, int(round(rng.uniform(*hold) / ts)))
        v[k : k + m] = rng.uniform(-amplitude, amplitude)
        k += m
    return v


def synthetic_log(params: PlantParams, seed: int, *, duration: float = 4.0, ts: float = 2e-3,
                  x0=(0.0, 0.0, 0.3, 0.0), amplitude: float = 2.0, noise_std: float = 1e-3,
                  counts_per_rev: int = 2048, n_sub: int = 8, source: str = "synthetic"):
    """A :class:`ripjax.data.Log` simulated from ``params`` (see the module docstring).

    Returns the log and the true states at the samples, shape ``(N, 4)``.
    """
    from ..data import Log

    rng = np.random.default_rng(seed)
    n = int(round(duration / ts))
    v = excitation(rng, n, ts, amplitude=amplitude)
    p64 = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), params)
    states = _simulate_states(p64, jnp.asarray(x0, jnp.float64), jnp.asarray(v), ts, n_sub)
    y = np.asarray(states)[:, [0, 2]]
    y = y + noise_std * rng.standard_normal(y.shape)
    if counts_per_rev:
        q = 2 * np.pi / counts_per_rev
        y = q * np.round(y / q)
    t = ts * np.arange(n)
    log = Log(t=t, theta=y[:, 0], alpha=y[:, 1], voltage=v, theta_dot=None, alpha_dot=None, extra={}, source=source)
    return log, np.asarray(states)


def _simulate_states(p, x0, v, ts, n_sub):
    """States at every sample 0..N-1 under ``v``; before the log ``V[-1] := V[0]``."""
    from ..integrate import delayed_input, rk4_step

    h = ts / n_sub

    @jax.jit
    def run(p, x0, v):
        def sample(xs, vv):
            out = jnp.stack(xs)
            v_prev, v_new = vv
            for j in range(n_sub):
                xs = rk4_step(p, xs, delayed_input(v_prev, v_new, j, h, p.delay), 0.0, h)
            return xs, out

        _, xs = jax.lax.scan(sample, tuple(x0), (jnp.concatenate([v[:1], v[:-1]]), v))
        return xs

    return run(p, x0, v)
