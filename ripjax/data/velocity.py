"""Angular velocities from sampled angles: a centred Savitzky-Golay differentiator.

Real rigs measure angles only (2048-count encoders: steps of ``q = 2 pi / 2048`` =
3.07 mrad). The raw difference ``(x[k+1] - x[k]) / dt`` of such an angle jumps between 0 and
``q / dt`` (1.5 rad/s at 2 ms). :func:`estimate_velocity` fits a polynomial of degree
``polyorder`` by least squares to the ``w`` samples centred on each sample (``w`` odd, the
window ``window`` [s] rounded to samples) and returns its derivative there
(``scipy.signal.savgol_filter(deriv=1)``). For white quantization noise of variance
``q^2/12`` the centred slope of a degree-1 or -2 fit has the error standard deviation
``q / (dt sqrt(w (w^2 - 1)))`` (a degree-3 or -4 fit: larger, about 2.3x for large ``w``);
the bias grows with the window as ``x''' (w dt)^2`` (degree 1, 2) or ``x^(5) (w dt)^4``
(degree 3, 4). Near the ends the
window's polynomial fit is evaluated off-centre (``mode="interp"``).
"""

from __future__ import annotations

import numpy as np

from .log import LogError

__all__ = ["estimate_velocity"]


def estimate_velocity(t, angle, *, window: float = 0.04, polyorder: int = 3) -> np.ndarray:
    """The time derivative of ``angle`` [rad] sampled at times ``t`` [s], in rad/s.

    ``t`` must be uniformly sampled (every step within 1 % of the median ``dt``; split a
    log with gaps into segments first). ``window`` [s] is the width of the centred fit,
    rounded to an odd number ``w`` of samples, at least ``polyorder + 2`` (a ``window``
    below that uses the smallest). ``angle`` should be unwrapped (a :class:`Log`'s is).
    The defaults (40 ms, cubic: 21 samples at 2 ms) suit 2048-count encoders and pendulum
    motions of up to about 5 Hz (``tests/test_data.py`` checks 1.5 and 5 Hz sines).
    """
    t = np.asarray(t, dtype=np.float64)
    x = np.asarray(angle, dtype=np.float64)
    if t.ndim != 1 or x.shape != t.shape:
        raise LogError(f"estimate_velocity: t and angle must be 1-D, one length; got {t.shape}, {x.shape}")
    if not (isinstance(polyorder, (int, np.integer)) and 1 <= polyorder <= 6):
        raise LogError(f"estimate_velocity: polyorder must be an integer in [1, 6], got {polyorder!r}")
    if not (np.isfinite(window) and window > 0):
        raise LogError(f"estimate_velocity: window must be > 0 [s], got {window!r}")
    if not (np.isfinite(t).all() and np.isfinite(x).all()):
        raise LogError("estimate_velocity: t and angle must be finite")
    d = np.diff(t)
    if d.size == 0:
        raise LogError("estimate_velocity: need at least 2 samples")
    dt = float(np.median(d))
    if not dt > 0 or np.abs(d - dt).max() > 0.01 * dt:
        k = int(np.argmax(np.abs(d - dt))) + 1
        raise LogError(
            f"estimate_velocity: t is not uniformly sampled (row {k}: step {d[k - 1]:g} s, median {dt:g} s)"
        )
    w = int(round(window / dt))
    w = max(w + (w % 2 == 0), polyorder + 1 + polyorder % 2)  # odd, > polyorder
    if w > x.size:
        raise LogError(f"estimate_velocity: {x.size} samples are fewer than the window's {w}")
    from scipy.signal import savgol_filter  # here: keeps `import ripjax` light

    return savgol_filter(x, w, polyorder, deriv=1, delta=dt, mode="interp")
