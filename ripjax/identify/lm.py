r"""Robust, structured Levenberg-Marquardt fit of plant fields to segmented logs.

Unknowns: the fitted fields' vector ``z`` (:mod:`ripjax.identify.space`) shared by all
segments, and one initial state :math:`x_s \in \mathbb{R}^4` per segment. Residuals are the
measured angles minus the predicted ones, per channel divided by a noise scale
:math:`\sigma = (\sigma_\theta, \sigma_\alpha)`; the loss is Huber's,

.. math:: L(z, x) = \sum_{s,k,c} \rho\big(r_{skc}\big), \quad
          \rho(r) = \begin{cases} r^2/2 & |r| \le \kappa \\ \kappa |r| - \kappa^2/2 & |r| > \kappa \end{cases}

(``kappa = 3``: 99.5 % efficiency under Gaussian noise, yet a residual of 10 sigma weighs
like 3, not 100; the textbook 1.345 made the intervals of the synthetic recovery too narrow,
see ``docs/identification.md``), minimized by iteratively
reweighted Gauss-Newton with Marquardt damping. :math:`\sigma` is re-estimated from the
residuals' median absolute deviation between rounds (an M-estimate of scale).

Why hand-written rather than ``optimistix.LevenbergMarquardt`` or
``scipy.optimize.least_squares``: the Jacobian has block-arrow structure. Each segment's
residuals depend on ``z`` and on its own ``x_s`` only, so the normal equations are solved
by eliminating the 4x4 blocks (a Schur complement): one small dense solve in ``z`` plus
``S`` 4x4 solves, instead of a dense problem in ``n_z + 4 S`` unknowns (1 200 for three 10 s
logs at 100 ms segments). The per-segment Jacobians come from one jitted, vmapped
``jax.jacfwd``; the few dozen iterations run on the host.

Uncertainty. Two estimates of the covariance of ``z``, both with the initial states
profiled out (:math:`B = H_{zz} - \sum_s H_{zx_s} H_{x_s x_s}^{-1} H_{x_s z}`):

- model-based (Huber 1981), right when residuals are independent:
  :math:`\mathrm{Cov}_m = \frac{\sum \psi(r)^2 / (N - p)}{(\overline{\psi'(r)})^2} B_1^{-1}`,
  with :math:`B_1` from unweighted residuals;
- segment-clustered sandwich, right when residuals within a segment are correlated (model
  error, quantization of a slow signal): with the bread :math:`B_{\psi'}` (the robust
  cost's Gauss-Newton Hessian) and the per-segment profile scores
  :math:`u_s = g_{z,s} - H_{zx_s} H_{x_s x_s}^{-1} g_{x_s}`,
  :math:`\mathrm{Cov}_s = B_{\psi'}^{-1} \big(\tfrac{S}{S-1} \sum_s u_s u_s^T\big) B_{\psi'}^{-1}`.

The reported covariance is the smallest one that bounds both in every direction
(:func:`loewner_max`): the sandwich is noisy with few segments, the model-based one
optimistic under model error, and neither is allowed to make an interval narrower than
the other does.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..params import PlantParams
from .segments import Segments, predict_segment
from .space import FitSpace

__all__ = ["FitConfig", "FitResult", "fit", "initial_states", "fit_states", "predict_segments", "default_n_sub"]

HUBER = 3.0


class FitConfig(NamedTuple):
    """Settings of :func:`fit`.

    horizon: segment length [s] (default 0.1: long enough to see the dynamics, short
    enough that an unstable closed loop's replay stays near the data); n_sub: RK4 steps per
    log sample (``None``: the smallest that makes a step <= 1 ms); huber: the Huber
    threshold in units of sigma; max_iter: LM iterations per round; rounds: rounds of
    sigma re-estimation; tol: relative cost decrease that ends a round; sigma0: the
    starting noise scale [rad] (default: the 2048-count encoder's quantization std).
    """

    horizon: float = 0.1
    n_sub: int | None = None
    huber: float = HUBER
    max_iter: int = 60
    rounds: int = 3
    tol: float = 1e-8
    sigma0: float = 2 * math.pi / 2048 / math.sqrt(12)


class FitResult(NamedTuple):
    space: FitSpace
    z: np.ndarray
    params: PlantParams
    x0: np.ndarray  # (S, 4) fitted initial states
    cov_z: np.ndarray  # reported: bounds both below in every direction
    cov_z_model: np.ndarray  # Huber's asymptotic covariance (independent residuals)
    cov_z_sandwich: np.ndarray  # segment-clustered sandwich
    sigma: np.ndarray  # (2,) final noise scale [rad]
    cost: float
    n_iter: int
    converged: bool
    history: list  # cost after each accepted step
    n_segments: int
    n_residuals: int
    ts: float
    n_sub: int

    @property
    def se_z(self) -> np.ndarray:
        return np.sqrt(np.maximum(np.diag(self.cov_z), 0.0))

    @property
    def corr(self) -> np.ndarray:
        se = self.se_z
        with np.errstate(invalid="ignore", divide="ignore"):
            c = self.cov_z / np.outer(se, se)
        return np.where(np.isfinite(c), c, 0.0)

    def values(self) -> dict[str, float]:
        return {f: float(getattr(self.params, f)) for f in self.space.fields}

    def intervals(self, level: float = 0.95) -> dict[str, tuple[float, float]]:
        """Confidence intervals per field on the natural scale (log fields: asymmetric)."""
        from scipy.stats import norm

        q = float(norm.ppf(0.5 + level / 2))
        out = {}
        for i, f in enumerate(self.space.fields):
            lo, hi = self.z[i] - q * self.se_z[i], self.z[i] + q * self.se_z[i]
            if self.space.scale[i] == "log":
                out[f] = (math.exp(lo), math.exp(hi))
            else:
                out[f] = (lo * self.space.unit[i], hi * self.space.unit[i])
        return out

    def standard_errors(self) -> dict[str, float]:
        """Standard errors on the natural scale (delta method for log fields)."""
        vals = self.values()
        return {
            f: float(self.se_z[i] * (vals[f] if self.space.scale[i] == "log" else self.space.unit[i]))
            for i, f in enumerate(self.space.fields)
        }

    def at_bound(self) -> dict[str, bool]:
        lo, hi = self.space.z_bounds()
        tol = 1e-6 * np.maximum(1.0, np.abs(self.z))
        return {f: bool(self.z[i] <= lo[i] + tol[i] or self.z[i] >= hi[i] - tol[i]) for i, f in enumerate(self.space.fields)}

    def warnings(self, *, rel_se: float = 0.5, corr: float = 0.95) -> list[str]:
        """Fields the data cannot identify: large relative errors, strong correlations, bounds."""
        out = []
        vals, se, c = self.values(), self.standard_errors(), self.corr
        for f, hit in self.at_bound().items():
            if hit:
                out.append(f"{f} ended on a bound ({vals[f]:.4g}): the data push it outside the allowed range")
        for i, f in enumerate(self.space.fields):
            if self.space.scale[i] == "log" and self.se_z[i] > rel_se:
                out.append(f"{f} is poorly identified: relative standard error {self.se_z[i]:.0%}")
            elif self.space.scale[i] == "linear" and abs(vals[f]) < 2 * se[f]:
                out.append(f"{f} = {vals[f]:.3g} is not distinguishable from zero (standard error {se[f]:.2g})")
        n = len(self.space.fields)
        for i in range(n):
            for j in range(i + 1, n):
                if abs(c[i, j]) > corr:
                    a, b = self.space.fields[i], self.space.fields[j]
                    out.append(f"{a} and {b} are strongly correlated ({c[i, j]:+.3f}): the data fix a combination of them only")
        return out


def default_n_sub(ts: float, max_step: float = 1e-3) -> int:
    return max(1, int(math.ceil(ts / max_step - 1e-9)))


# ----------------------------------------------------------------- jitted building blocks


@functools.lru_cache(maxsize=32)
def _programs(static: tuple, ts: float, n_sub: int):
    """Jitted residual/linearization functions for one (fields, scales, units, ts, n_sub)."""
    shape = FitSpace(*static, lower=(), upper=(), base=None)  # the z -> field map; the base per call

    def params_of(base, z):
        return shape._replace(base=base).params(z)

    def resid(base, z, x0, v, y, sigma):
        yhat = predict_segment(params_of(base, z), x0, v, ts, n_sub)
        return ((yhat - y) / sigma).reshape(-1)

    def huber(r, c):
        a = jnp.abs(r)
        w = jnp.where(a <= c, 1.0, c / jnp.maximum(a, 1e-300))
        rho = jnp.where(a <= c, 0.5 * r * r, c * a - 0.5 * c * c)
        return w, rho

    @jax.jit
    def cost(base, z, X, V, Y, sigma, c):  # noqa: D401 - the robust cost only
        r = jax.vmap(resid, in_axes=(None, None, 0, 0, 0, None))(base, z, X, V, Y, sigma)
        r = jnp.where(jnp.isfinite(r), r, 1e6)
        return jnp.sum(huber(r, c)[1])

    @jax.jit
    def linear(base, z, X, V, Y, sigma):
        def one(x0, v, y):
            r = resid(base, z, x0, v, y, sigma)
            jz, jx = jax.jacfwd(resid, argnums=(1, 2))(base, z, x0, v, y, sigma)
            return r, jz, jx

        return jax.vmap(one)(X, V, Y)

    @jax.jit
    def predict(base, z, X, V):
        return jax.vmap(lambda x0, v: predict_segment(params_of(base, z), x0, v, ts, n_sub))(X, V)

    return cost, linear, predict


def _static(space: FitSpace) -> tuple:
    return (space.fields, space.scale, space.unit)


def quadratic_states(y: np.ndarray, ts: float, *, at_end: bool = False) -> np.ndarray:
    """States ``(S, 4)`` from a least-squares quadratic through each window of angles
    ``y`` (S, W, 2): value and slope at the window's first sample (or its last, ``at_end``:
    a causal estimate). Quantized differences are too coarse for velocities."""
    w = y.shape[1]
    k = np.arange(w, dtype=np.float64) - (w - 1 if at_end else 0)
    vand = np.stack([np.ones_like(k), k, k * k], axis=1)
    coef = np.linalg.lstsq(vand, y.transpose(1, 0, 2).reshape(w, -1), rcond=None)[0].reshape(3, -1, 2)
    x = np.empty((y.shape[0], 4))
    x[:, 0], x[:, 2] = coef[0, :, 0], coef[0, :, 1]
    x[:, 1], x[:, 3] = coef[1, :, 0] / ts, coef[1, :, 1] / ts
    return x


def initial_states(seg: Segments, ts: float, n_fit: int = 8) -> np.ndarray:
    """First guesses of each segment's initial state from its first ``n_fit`` samples."""
    return quadratic_states(seg.y[:, : min(n_fit, seg.y.shape[1])], ts)


def _huber_np(r, c):
    a = np.abs(r)
    inside = a <= c
    w = np.where(inside, 1.0, c / np.maximum(a, 1e-300))
    rho = np.where(inside, 0.5 * r * r, c * a - 0.5 * c * c)
    return w, rho, inside.astype(np.float64)


def _blocks(r, jz, jx, w):
    """Weighted normal-equation blocks and per-segment gradients (NumPy)."""
    wr = w * r
    return dict(
        r=r, w=w,
        gz=np.einsum("smk,sm->sk", jz, wr),
        gx=np.einsum("smj,sm->sj", jx, wr),
        hzz=np.einsum("smk,sm,sml->kl", jz, w, jz),
        hzx=np.einsum("smk,sm,smj->skj", jz, w, jx),
        hxx=np.einsum("smi,sm,smj->sij", jx, w, jx),
    )  # fmt: skip


def _linearize(lin_f, base, z, X, V, Y, sigma, c):
    r, jz, jx = (np.asarray(a) for a in lin_f(base, jnp.asarray(z), jnp.asarray(X), V, Y, sigma))
    w, rho, _ = _huber_np(r, c)
    out = _blocks(r, jz, jx, w)
    out["cost"], out["jz"], out["jx"] = float(rho.sum()), jz, jx
    return out


def _solve_step(lin, lam: float, fix_z: bool):
    """LM step (dz, dX) from the linearization, eliminating the 4x4 state blocks."""
    hxx = np.asarray(lin["hxx"])
    hzx = np.asarray(lin["hzx"])
    gz = np.asarray(lin["gz"]).sum(0)
    gx = np.asarray(lin["gx"])
    dxx = np.einsum("sii->si", hxx)
    hxx_d = hxx + lam * np.einsum("si,ij->sij", dxx, np.eye(4)) + 1e-12 * np.eye(4)
    inv = np.linalg.inv(hxx_d)
    k = gz.shape[0]
    if fix_z or k == 0:
        dz = np.zeros(k)
    else:
        hzz = np.asarray(lin["hzz"])
        schur = hzz + lam * np.diag(np.diag(hzz)) + 1e-12 * np.eye(k) - np.einsum("ski,sij,slj->kl", hzx, inv, hzx)
        g = gz - np.einsum("ski,sij,sj->k", hzx, inv, gx)
        dz = -np.linalg.lstsq(schur, g, rcond=None)[0]
    dx = -np.einsum("sij,sj->si", inv, gx + np.einsum("skj,k->sj", hzx, dz))
    return dz, dx


def _lm(progs, base, space, z, X, seg, sigma, c, max_iter, tol, fix_z, history):
    cost_f, lin_f, _ = progs
    lo, hi = space.z_bounds()
    V, Y = jnp.asarray(seg.v), jnp.asarray(seg.y)
    lam = 1e-3
    lin = _linearize(lin_f, base, z, X, V, Y, sigma, c)
    cur = lin["cost"]
    n_iter, converged = 0, False
    for n_iter in range(1, max_iter + 1):
        improved = False
        for _ in range(12):
            dz, dx = _solve_step(lin, lam, fix_z)
            z_new = np.clip(z + dz, lo, hi)
            X_new = X + dx
            new = float(cost_f(base, jnp.asarray(z_new), jnp.asarray(X_new), V, Y, sigma, c))
            if np.isfinite(new) and new < cur:
                improved = True
                break
            lam = min(lam * 4.0, 1e8)
        if not improved:
            converged = True  # no descent direction left at any damping: a minimum
            break
        rel = (cur - new) / max(cur, 1e-300)
        z, X, cur = z_new, X_new, new
        history.append(cur)
        lam = max(lam / 3.0, 1e-9)
        lin = _linearize(lin_f, base, z, X, V, Y, sigma, c)
        if rel < tol:
            converged = True
            break
    return z, X, lin, n_iter, converged


def fit(space: FitSpace, seg: Segments, ts: float, cfg: FitConfig = FitConfig(), *, x0=None) -> FitResult:
    """Fit ``space``'s fields (and every segment's initial state) to ``seg``; see the module docstring."""
    n_sub = cfg.n_sub or default_n_sub(ts)
    progs = _programs(_static(space), float(ts), int(n_sub))
    base = jax.tree_util.tree_map(lambda v: jnp.asarray(v, jnp.float64), space.base)
    z = space.z0()
    X = initial_states(seg, ts) if x0 is None else np.array(x0, dtype=np.float64)
    sigma = np.full(2, cfg.sigma0)
    c = cfg.huber
    history: list = []
    # the initial states alone first, with the starting parameters (cheap, and the joint
    # fit then starts near the data)
    z, X, lin, _, _ = _lm(progs, base, space, z, X, seg, jnp.asarray(sigma), c, 20, cfg.tol, True, [])
    total, converged = 0, False
    for _ in range(cfg.rounds):
        z, X, lin, n_it, converged = _lm(progs, base, space, z, X, seg, jnp.asarray(sigma), c, cfg.max_iter, cfg.tol, False, history)
        total += n_it
        raw = np.asarray(lin["r"]).reshape(seg.n, -1, 2) * sigma
        new_sigma = np.maximum(1.4826 * np.median(np.abs(raw - np.median(raw, axis=(0, 1))), axis=(0, 1)), 1e-7)
        if np.all(np.abs(new_sigma / sigma - 1.0) < 0.02):
            sigma = new_sigma
            break
        sigma = new_sigma
    # final linearization at the solution with the final sigma
    cost_f, lin_f, _ = progs
    lin = _linearize(lin_f, base, z, X, jnp.asarray(seg.v), jnp.asarray(seg.y), jnp.asarray(sigma), c)
    cov, cov_model, cov_sandwich = _covariances(lin, c, n_unknowns=space.n + 4 * seg.n)
    return FitResult(
        space=space, z=np.asarray(z), params=space.params(np.asarray(z)),
        x0=np.asarray(X), cov_z=cov, cov_z_model=cov_model, cov_z_sandwich=cov_sandwich, sigma=np.asarray(sigma),
        cost=float(lin["cost"]), n_iter=total, converged=converged, history=history,
        n_segments=seg.n, n_residuals=int(np.asarray(lin["r"]).size), ts=float(ts), n_sub=int(n_sub),
    )  # fmt: skip


def _profiled(blocks):
    """``(B, u)``: the information of ``z`` with the initial states eliminated, and the
    per-segment profile scores."""
    hxx = blocks["hxx"] + 1e-12 * np.eye(4)
    hzx = blocks["hzx"]
    inv = np.linalg.inv(hxx)
    b = blocks["hzz"] - np.einsum("ski,sij,slj->kl", hzx, inv, hzx)
    u = blocks["gz"] - np.einsum("ski,sij,sj->sk", hzx, inv, blocks["gx"])
    return b, u


def loewner_max(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest-by-construction covariance ``C >= a`` and ``C >= b`` in every direction:
    ``a = L L^T``, ``L^-1 b L^-T = U diag(l) U^T``, ``C = L U diag(max(l, 1)) U^T L^T``."""
    n = a.shape[0]
    if n == 0:
        return a
    ev, vec = np.linalg.eigh(0.5 * (a + a.T))
    ev = np.maximum(ev, 1e-300)
    l_half = vec * np.sqrt(ev)  # a = l_half l_half^T
    li = np.linalg.pinv(l_half)
    m = li @ b @ li.T
    lm, um = np.linalg.eigh(0.5 * (m + m.T))
    t = l_half @ um
    return (t * np.maximum(lm, 1.0)) @ t.T


def _covariances(lin, c: float, n_unknowns: int):
    """Reported, model-based and sandwich covariances of ``z`` (module docstring)."""
    r, jz, jx = lin["r"], lin["jz"], lin["jx"]
    w, _, dpsi = _huber_np(r, c)
    psi = w * r
    # model-based (Huber 1981): E[psi^2] / E[psi']^2 (J^T J)^-1, with J profiled
    b1, _ = _profiled(_blocks(r, jz, jx, np.ones_like(r)))
    k = float(np.sum(psi**2) / max(r.size - n_unknowns, 1)) / max(float(np.mean(dpsi)), 1e-12) ** 2
    cov_model = k * np.linalg.pinv(b1)
    # clustered sandwich: bread from psi' (the robust cost's Gauss-Newton Hessian), meat from
    # the per-segment profile scores of psi
    bread, u = _profiled(_blocks(r, jz, jx, dpsi))
    s = u.shape[0]
    bi = np.linalg.pinv(bread)
    cov_sw = bi @ ((s / max(s - 1, 1)) * u.T @ u) @ bi
    return loewner_max(cov_model, cov_sw), cov_model, cov_sw


def _fixed(params: PlantParams) -> FitSpace:
    """A space with no fitted field: the model ``params`` as it is."""
    return FitSpace(fields=(), scale=(), unit=(), lower=(), upper=(), base=params)


def fit_states(params: PlantParams, seg: Segments, ts: float, *, n_sub: int | None = None,
               sigma: Sequence[float] | None = None, huber: float = HUBER, x0=None) -> np.ndarray:
    """Every segment's initial state for fixed ``params`` (the parameters are not moved)."""
    space = _fixed(params)
    n_sub = n_sub or default_n_sub(ts)
    progs = _programs(_static(space), float(ts), int(n_sub))
    base = jax.tree_util.tree_map(lambda v: jnp.asarray(v, jnp.float64), space.base)
    X = initial_states(seg, ts) if x0 is None else np.array(x0, dtype=np.float64)
    sig = jnp.asarray(np.full(2, FitConfig().sigma0) if sigma is None else np.asarray(sigma, np.float64))
    _, X, _, _, _ = _lm(progs, base, space, space.z0(), X, seg, sig, huber, 30, 1e-10, True, [])
    return X


def predict_segments(params: PlantParams, seg: Segments, X, ts: float, n_sub: int | None = None) -> np.ndarray:
    """Predicted angles (S, H + 1, 2) of every segment from the initial states ``X``."""
    space = _fixed(params)
    n_sub = n_sub or default_n_sub(ts)
    _, _, pred = _programs(_static(space), float(ts), int(n_sub))
    base = jax.tree_util.tree_map(lambda v: jnp.asarray(v, jnp.float64), space.base)
    return np.asarray(pred(base, jnp.asarray(space.z0()), jnp.asarray(X), jnp.asarray(seg.v)))

