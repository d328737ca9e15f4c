r"""Baselines for bench_engine.py: the same closed loop as ripjax's engine, written as a
Python user would write it fast, in NumPy and in numba.

Both integrate the model of :mod:`ripjax.dynamics` (Lagrange, DC motor with back-EMF and
clipping, viscous + smoothed-Coulomb friction) with RK4 at ``dt`` and the engine's timing
(:mod:`ripjax.engine`): the controller is sampled every ``ctrl_every`` plant steps, its
clipped output held, and the plant's input delay blends the previous and the new command
per plant step (:func:`ripjax.integrate.delayed_input`). Accelerations from the 2x2 mass
matrix by Cramer's rule (closed form, one ``det`` per stage):

.. math::
    \hat J = J_p + m_p l_1^2,\; k = m_p l_a l_1,\; m_{11} = J_a + m_p l_a^2 + \hat J s^2,\;
    m_{12} = k c,\; \det = m_{11}\hat J - m_{12}^2,\\
    \ddot\theta = (\hat J r_1 - m_{12} r_2)/\det,\quad \ddot\alpha = (m_{11} r_2 - m_{12} r_1)/\det.

Controllers: ``const`` (open loop, ``u = level``) and ``lqg`` (the Kalman filter on the
measured angles + LQR of :func:`ripjax.controllers.lqg.lqg_controller`, with the gains of
``ripjax.closed_loop.build("lqg", ...)``). Final state only: no metrics (in the baselines'
favour: ripjax accumulates 10 metrics and checks divergence every step).

- :func:`numpy_rollout`: vectorized over the batch, ``np.sin``/``np.cos``/``np.tanh``,
  in the dtype of ``x0``; one thread.
- :func:`numba_rollout`: ``@njit(parallel=True, fastmath=True)``, lanes in blocks of 64
  (``prange`` over blocks, all threads), the state of a block in registers/L1, the
  polynomial sine/cosine of :mod:`ripjax.kernels` and Eigen's rational ``tanh`` (float32
  accuracy, ~1e-7 relative: in float64 a 1e-11 N m change of a 0.6 mN m Coulomb term),
  all in plain multiply-adds that LLVM vectorizes. Optional: ``numba`` is in the ``bench``
  extra; :data:`HAVE_NUMBA` is False without it.
"""

from __future__ import annotations

import numpy as np

try:
    import numba

    HAVE_NUMBA = True
except ImportError:  # optional (pip install "ripjax[bench]")
    numba = None
    HAVE_NUMBA = False

__all__ = ["HAVE_NUMBA", "Loop", "loop_for", "numpy_rollout", "numba_rollout"]

BLOCK = 64


class Loop:
    """Plain-number description of a loop: plant constants, timing, controller, in ``dtype``."""

    def __init__(self, p, dt, ctrl_every, n_ticks, kind, level=0.0, gains=None, dtype=np.float64):
        from ripjax.dynamics import motor_gains

        f = lambda v: float(np.asarray(v))  # noqa: E731
        k_u, k_th = motor_gains(p)
        j_hat = f(p.J_p) + f(p.m_p) * f(p.l_1) ** 2
        self.dtype = np.dtype(dtype)
        self.c = np.array(
            [
                j_hat,  # 0
                f(p.m_p) * f(p.l_a) * f(p.l_1),  # 1 k
                f(p.J_a) + f(p.m_p) * f(p.l_a) ** 2,  # 2 m11 at s = 0
                f(p.b_a), f(p.b_p), f(p.m_p) * f(p.g) * f(p.l_1),  # 3, 4, 5
                f(p.c_a), f(p.c_p), 1.0 / f(p.omega_c),  # 6, 7, 8
                f(k_u), f(k_th), f(p.V_off), f(p.V_max),  # 9..12
                f(p.k_s), f(p.theta_s),  # 13, 14: the arm spring -k_s (theta - theta_s)
            ],
            self.dtype,
        )  # fmt: skip
        self.dt, self.ctrl_every, self.n_ticks, self.kind = float(dt), int(ctrl_every), int(n_ticks), kind
        self.level = float(level)
        delay = f(p.delay)
        # delayed_input: u_j = f_j u_prev + (1 - f_j) u_new, f_j = clip((d - j dt) / dt, 0, 1)
        self.f_delay = np.clip((delay - np.arange(self.ctrl_every) * dt) / dt, 0.0, 1.0).astype(self.dtype)
        z = lambda *s: np.zeros(s, self.dtype)  # noqa: E731
        g = gains or {}
        self.K = np.asarray(g.get("K", z(4)), self.dtype).reshape(4)
        self.Ad = np.asarray(g.get("Ad", z(4, 4)), self.dtype).reshape(4, 4)
        self.Bd = np.asarray(g.get("Bd", z(4)), self.dtype).reshape(4)
        self.C = np.asarray(g.get("C", z(2, 4)), self.dtype).reshape(2, 4)
        self.L = np.asarray(g.get("L", z(4, 2)), self.dtype).reshape(4, 2)
        self.theta_ref = float(np.asarray(g.get("theta_ref", 0.0)))


def loop_for(p, cfg, kind, level=0.0, gains=None, dtype=np.float64) -> Loop:
    """A :class:`Loop` for a ripjax ``RolloutConfig`` ``cfg``."""
    return Loop(p, cfg.dt, cfg.ctrl_every, cfg.n_ticks, kind, level, gains, dtype)


# ---- NumPy ---------------------------------------------------------------------------------


def _wrap_np(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def numpy_rollout(lp: Loop, x0, n_ticks: int | None = None):
    """Final states ``(B, 4)`` after ``n_ticks`` controller samples (default the loop's)."""
    c, dt = lp.c, lp.dtype.type(lp.dt)
    F = lp.dtype.type
    x = np.array(x0, lp.dtype).T.copy()  # (4, B)
    B = x.shape[1]
    jh, kk, m0, ba, bp, mgl, ca, cp, iw, ku, kth, voff, vmax, ks, ths = c

    def deriv(th, thd, al, ald, v):
        s, co = np.sin(al), np.cos(al)
        tau = ku * np.clip(v + voff, -vmax, vmax) - kth * thd
        s2 = F(2) * s * co
        m11 = m0 + jh * s * s
        m12 = kk * co
        r1 = tau - ba * thd - jh * s2 * thd * ald + kk * s * ald * ald - ca * np.tanh(thd * iw) - ks * (th - ths)
        r2 = -bp * ald + F(0.5) * jh * s2 * thd * thd - mgl * s - cp * np.tanh(ald * iw)
        det = m11 * jh - m12 * m12
        return (jh * r1 - m12 * r2) / det, (m11 * r2 - m12 * r1) / det

    u_prev = np.zeros(B, lp.dtype)
    e_hat = np.zeros((4, B), lp.dtype)
    h, h2, h6 = dt, F(0.5) * dt, dt / F(6)
    for tick in range(lp.n_ticks if n_ticks is None else n_ticks):
        if lp.kind == "lqg":
            y = np.stack([x[0] - F(lp.theta_ref), _wrap_np(x[2] - F(np.pi))])
            prior = lp.Ad @ e_hat + lp.Bd[:, None] * u_prev
            innov = y - lp.C @ prior
            innov[1] = _wrap_np(innov[1])
            post = prior + lp.L @ innov
            e_hat = post if tick else np.stack([y[0], np.zeros(B, lp.dtype), y[1], np.zeros(B, lp.dtype)])
            u = -(lp.K @ e_hat)
        else:
            u = np.full(B, F(lp.level))
        u_app = np.clip(u, -vmax, vmax).astype(lp.dtype)
        for j in range(lp.ctrl_every):
            fj = lp.f_delay[j]
            v = fj * u_prev + (F(1) - fj) * u_app
            th, thd, al, ald = x
            a1, b1 = deriv(th, thd, al, ald, v)
            a2, b2 = deriv(th + h2 * thd, thd + h2 * a1, al + h2 * ald, ald + h2 * b1, v)
            a3, b3 = deriv(th + h2 * (thd + h2 * a1), thd + h2 * a2, al + h2 * (ald + h2 * b1), ald + h2 * b2, v)
            a4, b4 = deriv(th + h * (thd + h2 * a2), thd + h * a3, al + h * (ald + h2 * b2), ald + h * b3, v)
            x = np.stack([
                th + h6 * (thd + F(2) * (thd + h2 * a1) + F(2) * (thd + h2 * a2) + (thd + h * a3)),
                thd + h6 * (a1 + F(2) * a2 + F(2) * a3 + a4),
                al + h6 * (ald + F(2) * (ald + h2 * b1) + F(2) * (ald + h2 * b2) + (ald + h * b3)),
                ald + h6 * (b1 + F(2) * b2 + F(2) * b3 + b4),
            ])  # fmt: skip
        u_prev = u_app
    return x.T


# ---- numba ---------------------------------------------------------------------------------

_KERNELS = {}


def _make_kernel(F, S, C, pi_hi, pi_lo):
    """The numba kernel for float type ``F`` (np.float32 / np.float64), sin/cos coefficients
    ``S``, ``C`` (ripjax.kernels) and the Cody-Waite split of pi."""
    s0, s1, s2, s3 = (F(v) for v in S[:4])
    s4, s5, s6 = (F(v) for v in (tuple(S[4:]) + (0.0, 0.0, 0.0))[:3])
    c0, c1, c2, c3 = (F(v) for v in C[:4])
    c4, c5, c6 = (F(v) for v in (tuple(C[4:]) + (0.0, 0.0, 0.0))[:3])
    PHI, PLO, INVPI = F(pi_hi), F(pi_lo), F(1.0 / np.pi)
    TWO_PI, INV_TWO_PI, PI = F(2 * np.pi), F(1 / (2 * np.pi)), F(np.pi)
    ONE, TWO, HALF, SIXTH, ZERO = F(1), F(2), F(0.5), F(1 / 6), F(0)
    # Eigen's generic_fast_tanh_float: x P(x^2) / Q(x^2) on |x| <= 7.905...
    TCL = F(7.90531110763549805)
    a1, a3, a5, a7 = F(4.89352455891786e-03), F(6.37261928875436e-04), F(1.48572235717979e-05), F(5.12229709037114e-08)
    a9, a11, a13 = F(-8.60467152213735e-11), F(2.00018790482477e-13), F(-2.76076847742355e-16)
    b0, b2, b4, b6 = F(4.89352518554385e-03), F(2.26843463243900e-03), F(1.18534705686654e-04), F(1.19825839466702e-06)
    njit = numba.njit(fastmath=True, inline="always")

    @njit
    def sincos(x):
        k = np.rint(x * INVPI)
        r = (x - k * PHI) - k * PLO
        z = r * r
        ps = s6
        ps = ps * z + s5
        ps = ps * z + s4
        ps = ps * z + s3
        ps = ps * z + s2
        ps = ps * z + s1
        ps = ps * z + s0
        pc = c6
        pc = pc * z + c5
        pc = pc * z + c4
        pc = pc * z + c3
        pc = pc * z + c2
        pc = pc * z + c1
        pc = pc * z + c0
        hk = HALF * k
        sign = ONE - F(4) * (hk - np.floor(hk))
        return sign * (r + (r * z) * ps), sign * (ONE + z * pc)

    @njit
    def tanh(x):
        x = min(max(x, -TCL), TCL)
        z = x * x
        p = ((((((a13 * z + a11) * z + a9) * z + a7) * z + a5) * z + a3) * z + a1) * x
        q = ((b6 * z + b4) * z + b2) * z + b0
        return p / q

    @njit
    def deriv(c, th, thd, al, ald, v):
        s, co = sincos(al)
        vv = min(max(v + c[11], -c[12]), c[12])
        tau = c[9] * vv - c[10] * thd
        s2 = TWO * s * co
        m11 = c[2] + c[0] * s * s
        m12 = c[1] * co
        r1 = tau - c[3] * thd - c[0] * s2 * thd * ald + c[1] * s * ald * ald - c[6] * tanh(thd * c[8]) - c[13] * (th - c[14])
        r2 = -c[4] * ald + HALF * c[0] * s2 * thd * thd - c[5] * s - c[7] * tanh(ald * c[8])
        det = m11 * c[0] - m12 * m12
        return (c[0] * r1 - m12 * r2) / det, (m11 * r2 - m12 * r1) / det

    @njit
    def wrap(a):  # into [-pi, pi), as ripjax.dynamics.wrap_angle
        return a - TWO_PI * np.floor((a + PI) * INV_TWO_PI)

    @numba.njit(parallel=True, fastmath=True)
    def kernel(x0, c, h, n_ticks, f_delay, lqg, level, K, Ad, Bd, Cm, L, th_ref, out):
        B = x0.shape[0]
        nblk = (B + BLOCK - 1) // BLOCK
        ce = f_delay.shape[0]
        h2, h6 = HALF * h, h * SIXTH
        vmax = c[12]
        for blk in numba.prange(nblk):
            lo = blk * BLOCK
            n = min(B, lo + BLOCK) - lo
            th = np.zeros(BLOCK, x0.dtype)
            thd = np.zeros(BLOCK, x0.dtype)
            al = np.zeros(BLOCK, x0.dtype)
            ald = np.zeros(BLOCK, x0.dtype)
            up = np.zeros(BLOCK, x0.dtype)
            ua = np.zeros(BLOCK, x0.dtype)
            e = np.zeros((4, BLOCK), x0.dtype)
            for i in range(n):
                th[i], thd[i], al[i], ald[i] = x0[lo + i, 0], x0[lo + i, 1], x0[lo + i, 2], x0[lo + i, 3]
            for tick in range(n_ticks):
                for i in range(n):
                    if lqg:
                        y0 = th[i] - th_ref
                        y1 = wrap(al[i] - PI)
                        if tick == 0:
                            e0, e1, e2, e3 = y0, ZERO, y1, ZERO
                        else:
                            p0 = Ad[0, 0] * e[0, i] + Ad[0, 1] * e[1, i] + Ad[0, 2] * e[2, i] + Ad[0, 3] * e[3, i] + Bd[0] * up[i]
                            p1 = Ad[1, 0] * e[0, i] + Ad[1, 1] * e[1, i] + Ad[1, 2] * e[2, i] + Ad[1, 3] * e[3, i] + Bd[1] * up[i]
                            p2 = Ad[2, 0] * e[0, i] + Ad[2, 1] * e[1, i] + Ad[2, 2] * e[2, i] + Ad[2, 3] * e[3, i] + Bd[2] * up[i]
                            p3 = Ad[3, 0] * e[0, i] + Ad[3, 1] * e[1, i] + Ad[3, 2] * e[2, i] + Ad[3, 3] * e[3, i] + Bd[3] * up[i]
                            i0 = y0 - (Cm[0, 0] * p0 + Cm[0, 1] * p1 + Cm[0, 2] * p2 + Cm[0, 3] * p3)
                            i1 = wrap(y1 - (Cm[1, 0] * p0 + Cm[1, 1] * p1 + Cm[1, 2] * p2 + Cm[1, 3] * p3))
                            e0 = p0 + L[0, 0] * i0 + L[0, 1] * i1
                            e1 = p1 + L[1, 0] * i0 + L[1, 1] * i1
                            e2 = p2 + L[2, 0] * i0 + L[2, 1] * i1
                            e3 = p3 + L[3, 0] * i0 + L[3, 1] * i1
                        e[0, i], e[1, i], e[2, i], e[3, i] = e0, e1, e2, e3
                        u = -(K[0] * e0 + K[1] * e1 + K[2] * e2 + K[3] * e3)
                    else:
                        u = level
                    ua[i] = min(max(u, -vmax), vmax)
                for j in range(ce):
                    fj = f_delay[j]
                    for i in range(n):
                        v = fj * up[i] + (ONE - fj) * ua[i]
                        t0, t1, t2, t3 = th[i], thd[i], al[i], ald[i]
                        a1_, b1_ = deriv(c, t0, t1, t2, t3, v)
                        a2_, b2_ = deriv(c, t0 + h2 * t1, t1 + h2 * a1_, t2 + h2 * t3, t3 + h2 * b1_, v)
                        a3_, b3_ = deriv(c, t0 + h2 * (t1 + h2 * a1_), t1 + h2 * a2_, t2 + h2 * (t3 + h2 * b1_),
                                         t3 + h2 * b2_, v)
                        a4_, b4_ = deriv(c, t0 + h * (t1 + h2 * a2_), t1 + h * a3_, t2 + h * (t3 + h2 * b2_),
                                         t3 + h * b3_, v)
                        th[i] = t0 + h6 * (t1 + TWO * (t1 + h2 * a1_) + TWO * (t1 + h2 * a2_) + (t1 + h * a3_))
                        thd[i] = t1 + h6 * (a1_ + TWO * a2_ + TWO * a3_ + a4_)
                        al[i] = t2 + h6 * (t3 + TWO * (t3 + h2 * b1_) + TWO * (t3 + h2 * b2_) + (t3 + h * b3_))
                        ald[i] = t3 + h6 * (b1_ + TWO * b2_ + TWO * b3_ + b4_)
                for i in range(n):
                    up[i] = ua[i]
            for i in range(n):
                out[lo + i, 0], out[lo + i, 1], out[lo + i, 2], out[lo + i, 3] = th[i], thd[i], al[i], ald[i]

    return kernel


def numba_rollout(lp: Loop, x0, n_ticks: int | None = None):
    """Final states ``(B, 4)`` (see the module docstring); the first call per dtype compiles."""
    if not HAVE_NUMBA:
        raise RuntimeError("numba is not installed (pip install 'ripjax[bench]')")
    from ripjax import kernels as fm

    F = lp.dtype.type
    if lp.dtype not in _KERNELS:
        if lp.dtype == np.float64:
            _KERNELS[lp.dtype] = _make_kernel(F, fm._S64, fm._C64, fm._PI_HI_64, fm._PI_LO_64)
        else:
            _KERNELS[lp.dtype] = _make_kernel(F, fm._S32, fm._C32, fm._PI_HI_32, fm._PI_LO_32)
    x0 = np.ascontiguousarray(x0, lp.dtype)
    out = np.empty_like(x0)
    _KERNELS[lp.dtype](x0, lp.c, F(lp.dt), lp.n_ticks if n_ticks is None else int(n_ticks), lp.f_delay,
                       lp.kind == "lqg", F(lp.level), lp.K, lp.Ad, lp.Bd, lp.C, lp.L, F(lp.theta_ref), out)  # fmt: skip
    return out
