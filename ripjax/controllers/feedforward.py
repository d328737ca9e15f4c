"""Open-loop input signals, as controllers that ignore their observation.

Each signal is a function of time only. Its parameters are the ``gains`` pytree so a batch
of amplitudes or frequencies can be ``vmap``-ed like any other controller setting.

===============  ==============================  ===========================================
spec             gains                           u(t) [V]
===============  ==============================  ===========================================
``zero``         ``{}``                          0
``const:V``      ``{"level": V}``                V
``step:V@T0``    ``{"level": V, "t0": T0}``      V for t >= T0, else 0
``sine:A@F``     ``{"amp": A, "freq": F}``       A sin(2 pi F t)
``chirp:A@F0-F1`` ``{"amp", "f0", "f1", "t1"}``  A sin(2 pi (F0 t + (F1 - F0) t^2 / (2 t1)))
``file:PATH``    ``{"t": (K+1,), "V": (K+1,)}``   ``V[k]`` for ``t[k] <= t < t[k+1]``, 0 before
                                                 ``t[0]``, ``V[K]`` from ``t[K]`` on
===============  ==============================  ===========================================

The chirp sweeps its instantaneous frequency linearly from F0 at t = 0 to F1 at ``t1``
(the rollout's duration when built by :func:`parse_input_spec`).

``file:PATH`` plays a zero-order-held voltage table from a ``.npz`` file with arrays ``t``
[s] (strictly increasing, finite, ``t[0] >= 0``) and ``V`` [V] of the same length (the
last value held after ``t[-1]``) or one shorter (then zero after ``t[-1]``), such as the
``trajectory.npz`` of ``ripjax trajopt``. The controller reads the table at its sample
instants: a table step that falls between two samples acts from the next sample on.
"""

from __future__ import annotations

import functools
import math

import jax.numpy as jnp

from .base import Controller, no_state

__all__ = ["open_loop", "parse_input_spec", "SIGNALS"]

SIGNALS = ("zero", "const", "step", "sine", "chirp", "file")


def _value(kind: str, g, t):
    if kind == "zero":
        return jnp.zeros_like(t)
    if kind == "const":
        return g["level"] + jnp.zeros_like(t)
    if kind == "step":
        return jnp.where(t >= g["t0"], g["level"], 0.0)
    if kind == "sine":
        return g["amp"] * jnp.sin(2.0 * jnp.pi * g["freq"] * t)
    if kind == "chirp":
        phase = g["f0"] * t + 0.5 * (g["f1"] - g["f0"]) * t**2 / g["t1"]
        return g["amp"] * jnp.sin(2.0 * jnp.pi * phase)
    if kind == "file":
        k = jnp.searchsorted(g["t"], t, side="right") - 1
        return jnp.where(k >= 0, g["V"][jnp.clip(k, 0, g["V"].shape[-1] - 1)], 0.0)
    raise ValueError(f"unknown signal {kind!r}; choose one of {', '.join(SIGNALS)}")


@functools.cache
def open_loop(kind: str) -> Controller:
    """An open-loop controller playing the signal ``kind`` (see the module table)."""
    if kind not in SIGNALS:
        raise ValueError(f"unknown signal {kind!r}; choose one of {', '.join(SIGNALS)}")

    def step(gains, cstate, obs, t):
        del obs
        return _value(kind, gains, t), cstate

    return Controller(init=no_state, step=step, name=f"open-loop:{kind}")


def _number(text: str, what: str, spec: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise ValueError(f"input spec {spec!r}: {what} {text!r} is not a number") from None
    if not math.isfinite(v):
        raise ValueError(f"input spec {spec!r}: {what} must be finite")
    return v


def _table(path: str, spec: str) -> dict:
    """The gains of ``file:PATH``: the table ``t``, ``V`` (module docstring), checked."""
    import numpy as np

    try:
        with np.load(path, allow_pickle=False) as d:
            if "t" not in d.files or "V" not in d.files:
                raise ValueError(f"input spec {spec!r}: {path!r} needs arrays 't' [s] and 'V' [V], has {sorted(d.files)}")
            t, v = np.asarray(d["t"], np.float64), np.asarray(d["V"], np.float64)
    except (OSError, EOFError) as e:
        raise ValueError(f"input spec {spec!r}: cannot read {path!r}: {getattr(e, 'strerror', None) or e}") from None
    except ValueError as e:
        if str(e).startswith("input spec"):
            raise
        raise ValueError(f"input spec {spec!r}: {path!r} is not a readable .npz file ({e})") from None
    if t.ndim != 1 or v.ndim != 1 or t.size < 2 or v.size not in (t.size, t.size - 1):
        raise ValueError(f"input spec {spec!r}: 't' must be 1-D with >= 2 values and 'V' 1-D of the same length or one "
                         f"shorter, got shapes {t.shape} and {v.shape}")  # fmt: skip
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(v))):
        raise ValueError(f"input spec {spec!r}: 't' and 'V' must be finite")
    if t[0] < 0 or np.any(np.diff(t) <= 0):
        raise ValueError(f"input spec {spec!r}: 't' must start at >= 0 s and increase strictly")
    if v.size == t.size - 1:
        v = np.append(v, 0.0)  # zero after the last node
    return {"t": t, "V": v}


def parse_input_spec(spec: str, duration: float) -> tuple[Controller, dict]:
    """Parse ``zero | const:V | step:V@T0 | sine:A@F | chirp:A@F0-F1 | file:PATH`` (volts, hertz, s).

    Returns ``(controller, gains)``. Raises ``ValueError`` naming the bad part.
    """
    usage = "expected zero, const:V, step:V@T0, sine:A@F, chirp:A@F0-F1 or file:PATH.npz"
    kind, _, rest = spec.partition(":")
    if kind == "file":
        if not rest:
            raise ValueError(f"input spec {spec!r}: file needs a path; {usage}")
        return open_loop(kind), _table(rest, spec)
    if kind == "zero":
        if rest:
            raise ValueError(f"input spec {spec!r}: 'zero' takes no value; {usage}")
        return open_loop("zero"), {}
    if kind not in SIGNALS or not rest:
        raise ValueError(f"input spec {spec!r}: {usage}")
    if kind == "const":
        return open_loop(kind), {"level": _number(rest, "level V", spec)}
    head, at, tail = rest.partition("@")
    if not at:
        raise ValueError(f"input spec {spec!r}: missing '@'; {usage}")
    if kind == "step":
        t0 = _number(tail, "step time T0", spec)
        if t0 < 0:
            raise ValueError(f"input spec {spec!r}: step time T0 must be >= 0, got {t0}")
        return open_loop(kind), {"level": _number(head, "level V", spec), "t0": t0}
    amp = _number(head, "amplitude A", spec)
    if kind == "sine":
        freq = _number(tail, "frequency F", spec)
        if freq < 0:
            raise ValueError(f"input spec {spec!r}: frequency F must be >= 0, got {freq}")
        return open_loop(kind), {"amp": amp, "freq": freq}
    f0s, dash, f1s = tail.partition("-")
    if not dash:
        raise ValueError(f"input spec {spec!r}: chirp needs F0-F1; {usage}")
    f0, f1 = _number(f0s, "start frequency F0", spec), _number(f1s, "end frequency F1", spec)
    if f0 < 0 or f1 < 0:
        raise ValueError(f"input spec {spec!r}: chirp frequencies must be >= 0")
    return open_loop(kind), {"amp": amp, "f0": f0, "f1": f1, "t1": float(duration)}
