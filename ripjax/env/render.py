r"""A small RGB image of the pendulum (for ``render_mode="rgb_array"`` and ``RecordVideo``).

Geometry as in ``ripjax.viz``: the hinge at ``H = l_a (cos theta, sin theta, 0)``, the bob
direction ``d = sin(alpha) t - cos(alpha) e_z`` with ``t = (-sin theta, cos theta, 0)`` the
arm's direction of positive motion (``alpha = 0`` hanging). The scene is drawn in an
oblique view from the front (camera on the ``-y`` side, raised 30 deg), the arm blue, the
pendulum red, the motor grey; pure NumPy (no plotting library).
"""

from __future__ import annotations

import numpy as np

__all__ = ["render_rgb"]

_ELEV = np.deg2rad(30.0)


def _project(p, scale, size):
    """World point (3,) -> pixel (col, row), oblique front view."""
    x, y, z = p
    u = x
    v = z * np.cos(_ELEV) + y * np.sin(_ELEV)
    return np.array([size / 2 + scale * u, size * 0.45 - scale * v])


def _segment(img, a, b, width, color):
    """Draw a thick segment from pixel ``a`` to ``b`` (distance-to-segment mask)."""
    h, w, _ = img.shape
    lo = np.floor(np.minimum(a, b) - width).astype(int)
    hi = np.ceil(np.maximum(a, b) + width).astype(int)
    c0, r0 = max(lo[0], 0), max(lo[1], 0)
    c1, r1 = min(hi[0] + 1, w), min(hi[1] + 1, h)
    if c0 >= c1 or r0 >= r1:
        return
    cc, rr = np.meshgrid(np.arange(c0, c1) + 0.5, np.arange(r0, r1) + 0.5)
    ab = b - a
    L2 = float(ab @ ab) or 1.0
    s = np.clip(((cc - a[0]) * ab[0] + (rr - a[1]) * ab[1]) / L2, 0.0, 1.0)
    d2 = (cc - a[0] - s * ab[0]) ** 2 + (rr - a[1] - s * ab[1]) ** 2
    img[r0:r1, c0:c1][d2 <= width * width] = color


def render_rgb(x, l_a: float, l_p: float, size: int = 128) -> np.ndarray:
    """``(size, size, 3)`` uint8 image of the state ``x = (theta, theta_dot, alpha, alpha_dot)``."""
    th, al = float(x[0]), float(x[2])
    scale = 0.42 * size / (l_a + l_p)
    img = np.full((size, size, 3), 245, np.uint8)
    base = np.zeros(3)
    hinge = l_a * np.array([np.cos(th), np.sin(th), 0.0])
    t = np.array([-np.sin(th), np.cos(th), 0.0])
    bob = hinge + l_p * (np.sin(al) * t - np.cos(al) * np.array([0.0, 0.0, 1.0]))
    P = lambda p: _project(p, scale, size)  # noqa: E731
    _segment(img, P(base - np.array([0, 0, 0.6 * l_p])), P(base), 0.05 * size, (150, 150, 150))  # motor
    _segment(img, P(base), P(hinge), 0.025 * size, (40, 90, 200))  # arm
    _segment(img, P(hinge), P(bob), 0.02 * size, (210, 50, 40))  # pendulum
    _segment(img, P(bob), P(bob), 0.04 * size, (120, 20, 20))  # bob
    return img
