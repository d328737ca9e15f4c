r"""Robust, structured Levenberg-Marquardt fit of plant fields to segmented logs.

Unknowns: the fitted fields' vector ``z`` (:mod:`ripjax.identify.space`) shared by all
segments, and one initial state :math:`x_s \in \mathbb{R}^4` per segment. Residuals are the
measured angles minus the predicted ones, per channel divided by a noise scale
:math:`\sigma = (\sigma_\theta, \sigma_\alpha)`; the loss is Huber's,

.. math:: L(z, x) = \sum_{s,k,c} \rho\big(r_{skc}\big), \quad
          \rho(r) = \begin{cases} r^2/2 & |r| \le \kappa \\ \kappa |r| - \kappa^2/2 & |r| > \kappa \end{cases}

(``kappa = 3``: 99.5 % efficiency under Gaussian noise, yet a residual of 10 sigma weighs
like 3, not 100; not the textbook 1.345: ``docs/identification.md``), minimized by
iteratively reweighted Gauss-Newton with Marquardt damping. :math:`\sigma` is re-estimated
from the residuals' median absolute deviation between rounds (an M-estimate of scale), and
the fit is polished at the final :math:`\sigma`.

Bounds (:func:`_solve_step`): a primal active-set method on the reduced system. A field on
its bound whose descent direction points outside is held out of the step; a field whose
step would leave the box is stopped at the bound and held, and the others are re-solved;
a held field whose gradient at the step points back inside is released. The states' step
is then solved for the field step actually taken (not for the unclipped one).

Convergence (:func:`_lm`): the Newton decrement :math:`g^T H^{-1} g` over the free
unknowns below ``DEC_TOL`` (the Gauss-Newton model predicts a further decrease of under
``DEC_TOL / 2``, a small fraction of the cost's change over one standard error), or a
relative decrease below ``tol`` over a step below ``STEP_TOL``. A line search that finds
no decrease at any damping ends the iterations *unconverged*; so does the iteration cap.

Why hand-written rather than ``optimistix.LevenbergMarquardt`` or
``scipy.optimize.least_squares``: the Jacobian has block-arrow structure. Each segment's
residuals depend on ``z`` and on its own ``x_s`` only, so the normal equations are solved
by eliminating the 4x4 blocks (a Schur complement): one small dense solve in ``z`` plus
``S`` 4x4 solves, instead of a dense problem in ``n_z + 4 S`` unknowns (1 200 for three 10 s
logs at 100 ms segments). The per-segment residuals and Jacobians (``jax.jacfwd``) are one
program mapped over the segments on every local device
(:func:`ripjax.parallel.device_map`: on CPU one device per core where the command set
them up, ``ripjax identify`` does); the few dozen iterations run on the host.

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

from ..parallel import device_map
from ..params import PlantParams
from .segments import Segments, predict_segment
from .space import FitSpace

__all__ = ["FitConfig", "FitResult", "fit", "fit_joint", "fit_multistart", "spread_starts", "newton_decrement", "initial_states", "fit_states", "predict_segments", "default_n_sub"]

HUBER = 3.0


class FitConfig(NamedTuple):
    """Settings of :func:`fit`.

    horizon: segment length [s] (default 0.1: long enough to see the dynamics, short
    enough that an unstable closed loop's replay stays near the data); n_sub: RK4 steps per
    log sample (``None``: :func:`default_n_sub`, steps <= 1 ms, at most 4 per sample); huber: the Huber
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
    reason: str = ""  # why the iterations stopped
    decrement: float = float("nan")  # Newton decrement at the solution (final noise scale)
    starts: dict | None = None  # multi-start summary (fit_multistart), None for one start
    groups: tuple | None = None  # fit_joint: each group's PlantParams (``params`` is the first's); None otherwise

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
        return {f: float(v) for f, v in zip(self.space.fields, self.space.from_z(self.z))}

    def intervals(self, level: float = 0.95) -> dict[str, tuple[float, float]]:
        """Confidence intervals per field on the natural scale (log fields: asymmetric)."""
        from scipy.stats import norm

        q = float(norm.ppf(0.5 + level / 2))
        out = {}
        for i, f in enumerate(self.space.fields):
            lo, hi = self.z[i] - q * self.se_z[i], self.z[i] + q * self.se_z[i]
            if self.space.scale[i] == "log":  # an unidentified field's interval may overflow: inf
                out[f] = (math.exp(min(lo, 709.0)), math.exp(hi) if hi < 709.0 else math.inf)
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


def default_n_sub(ts: float, max_step: float = 1e-3, most: int = 4) -> int:
    """RK4 steps per log sample: the fewest that make a step <= ``max_step``, at most
    ``most`` (an 8 ms log: 4 steps of 2 ms; ``docs/identification.md``)."""
    return max(1, min(most, int(math.ceil(ts / max_step - 1e-9))))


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

    def cost_one(sample, shared):  # one segment's robust cost
        x0, v, y = sample
        base, z, sigma, c = shared
        r = resid(base, z, x0, v, y, sigma)
        r = jnp.where(jnp.isfinite(r), r, 1e6)
        return jnp.sum(huber(r, c)[1])

    def linear_one(sample, shared):  # one segment's residuals and Jacobians in z and x0
        x0, v, y = sample
        base, z, sigma = shared
        r = resid(base, z, x0, v, y, sigma)
        jz, jx = jax.jacfwd(resid, argnums=(1, 2))(base, z, x0, v, y, sigma)
        return r, jz, jx

    key = ("ripjax.identify.lm", static, ts, n_sub)

    def cost(base, z, X, V, Y, sigma, c):  # noqa: D401 - the robust cost only
        shared = (base, jnp.asarray(z), jnp.asarray(sigma), jnp.asarray(c, jnp.float64))
        return float(np.sum(device_map(cost_one, _host(X, V, Y), shared, key=key + ("cost",))))

    def linear(base, z, X, V, Y, sigma):
        return device_map(linear_one, _host(X, V, Y), (base, jnp.asarray(z), jnp.asarray(sigma)), key=key + ("linear",))

    @jax.jit
    def predict(base, z, X, V):
        return jax.vmap(lambda x0, v: predict_segment(params_of(base, z), x0, v, ts, n_sub))(X, V)

    return cost, linear, predict


def _host(*arrays):
    """The per-segment inputs as NumPy (float64), as :func:`ripjax.parallel.device_map` splits them."""
    return tuple(np.asarray(a, np.float64) for a in arrays)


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


class _Part(NamedTuple):
    """One group of segments of a fit: its own sample time, programs and (sub)space.

    ``idx``: positions of the part's fields (``space.fields``) in the fit's ``z``;
    ``rows``: its segments in the fit's stacked initial states ``X``."""

    space: FitSpace
    seg: Segments
    ts: float
    n_sub: int
    idx: np.ndarray
    rows: slice
    progs: tuple
    base: PlantParams
    weight: float = 1.0


def _make_parts(groups, k: int, cfg: FitConfig, weights=None) -> list:
    """``groups``: ``[(space, seg, ts, idx)]`` -> :class:`_Part` s (segments stacked in order);
    ``weights``: each group's weight in the cost (default 1)."""
    parts, row = [], 0
    weights = [1.0] * len(groups) if weights is None else [float(w) for w in weights]
    if len(weights) != len(groups) or not all(math.isfinite(w) and w > 0 for w in weights):
        raise ValueError(f"weights: one positive, finite weight per group ({len(groups)}), got {weights}")
    for (space, seg, ts, idx), weight in zip(groups, weights):
        n_sub = cfg.n_sub or default_n_sub(ts)
        base = jax.tree_util.tree_map(lambda v: jnp.asarray(v, jnp.float64), space.base)
        idx = np.asarray(idx, dtype=int).reshape(-1)
        if idx.size and (idx.min() < 0 or idx.max() >= k):
            raise ValueError(f"a part's field index {idx.tolist()} is outside the fit's {k} fields")
        parts.append(_Part(space, seg, float(ts), int(n_sub), idx, slice(row, row + seg.n),
                           _programs(_static(space), float(ts), int(n_sub)), base, weight))
        row += seg.n
    return parts


def _cost(parts, z, X, sigmas, c) -> float:
    """The robust cost summed over the parts."""
    return sum(_weighted(p.weight, p.progs[0](p.base, z[p.idx], X[p.rows], p.seg.v, p.seg.y, sigmas[i], c))
               for i, p in enumerate(parts))  # fmt: skip


def _weighted(weight: float, value):
    return value if weight == 1.0 else weight * value


def _joined(blocks: list) -> dict:
    """Per-part normal-equation blocks as one system (segments stacked, ``hzz`` summed)."""
    if len(blocks) == 1:
        return dict(blocks[0])
    out = {key: np.concatenate([b[key] for b in blocks]) for key in ("gz", "gx", "hzx", "hxx")}
    out["hzz"] = sum(b["hzz"] for b in blocks)
    return out


def _scatter(jz, idx, k: int):
    """A part's Jacobian in its own fields, placed in the fit's ``k`` fields."""
    if jz.shape[-1] == k and np.array_equal(idx, np.arange(k)):
        return jz
    out = np.zeros(jz.shape[:-1] + (k,))
    out[..., idx] = jz
    return out


def _linearize(parts, z, X, sigmas, c):
    """Residuals, Jacobians (lists, one entry per part), the joined blocks and the cost."""
    k = z.shape[0]
    rs, jzs, jxs, blocks, cost = [], [], [], [], 0.0
    for i, p in enumerate(parts):
        r, jz, jx = (np.asarray(a) for a in p.progs[1](p.base, jnp.asarray(z[p.idx]), X[p.rows], p.seg.v, p.seg.y,
                                                         sigmas[i]))  # fmt: skip
        jz = _scatter(jz, p.idx, k)
        w, rho, _ = _huber_np(r, c)
        blocks.append(_blocks(r, jz, jx, _weighted(p.weight, w)))
        rs.append(r), jzs.append(jz), jxs.append(jx)
        cost += _weighted(p.weight, float(rho.sum()))
    out = _joined(blocks)
    out["r"], out["jz"], out["jx"], out["cost"] = rs, jzs, jxs, cost
    return out


def _schur(lin, lam: float):
    """The damped, state-eliminated system in ``z``: ``(S, g, inv, gx, hzx)`` with
    ``S dz = -g`` the reduced normal equations and ``inv`` the damped 4x4 inverses."""
    hxx = np.asarray(lin["hxx"])
    hzx = np.asarray(lin["hzx"])
    gz = np.asarray(lin["gz"]).sum(0)
    gx = np.asarray(lin["gx"])
    dxx = np.einsum("sii->si", hxx)
    hxx_d = hxx + lam * np.einsum("si,ij->sij", dxx, np.eye(4)) + 1e-12 * np.eye(4)
    inv = np.linalg.inv(hxx_d)
    k = gz.shape[0]
    hzz = np.asarray(lin["hzz"])
    schur = hzz + lam * np.diag(np.diag(hzz)) + 1e-12 * np.eye(k) - np.einsum("ski,sij,slj->kl", hzx, inv, hzx)
    g = gz - np.einsum("ski,sij,sj->k", hzx, inv, gx)
    return schur, g, inv, gx, hzx


def _solve_step(lin, lam: float, fix_z: bool, z=None, lo=None, hi=None):
    """Projected LM step ``(dz, dX, free)`` from the linearization, the 4x4 state blocks
    eliminated (Schur complement); the bounds' active set: the module docstring, "Bounds"."""
    schur, g, inv, gx, hzx = _schur(lin, lam)
    k = g.shape[0]
    dz = np.zeros(k)
    free = np.zeros(k, bool)
    if not fix_z and k:
        if z is None:
            lo, hi, z = np.full(k, -np.inf), np.full(k, np.inf), np.zeros(k)
        tol = 1e-10 * np.maximum(1.0, np.abs(z))
        at_lo, at_hi = z <= lo + tol, z >= hi - tol
        free = ~((at_lo & (g > 0)) | (at_hi & (g < 0)))  # -g points out of the box: held
        for _ in range(3 * k + 3):  # a primal active-set method on the (small) reduced system
            fixed = ~free
            step = np.where(free, 0.0, dz)
            if free.any():
                rhs = g[free] + schur[np.ix_(free, fixed)] @ dz[fixed]
                step[free] = -np.linalg.lstsq(schur[np.ix_(free, free)], rhs, rcond=None)[0]
            out = free & ((z + step < lo) | (z + step > hi))
            if out.any():
                # stop at the bound the fields that would leave it, hold them there, re-solve the rest
                dz = np.where(out, np.clip(z + step, lo, hi) - z, step)
                free = free & ~out
                continue
            dz = step
            # a held field whose gradient at the step points into the box is released
            grad = g + schur @ dz
            zt = z + dz
            on_lo, on_hi = zt <= lo + tol, zt >= hi - tol
            release = fixed & ((on_lo & (grad < 0)) | (on_hi & (grad > 0)))
            if not release.any():
                break
            free = free | release
        dz = np.clip(z + dz, lo, hi) - z
    dx = -np.einsum("sij,sj->si", inv, gx + np.einsum("skj,k->sj", hzx, dz))
    return dz, dx, free


def newton_decrement(lin, z, lo, hi, fix_z: bool = False) -> float:
    """``g^T H^-1 g`` over the free unknowns (fields off their bounds or pointing inward,
    and every initial state), at no damping: twice the decrease of the cost that the
    Gauss-Newton model still predicts. Small (<< 1, the cost's change over one standard
    error being ~1/2) means the fit is at its optimum to well within its uncertainty."""
    dz, dx, _ = _solve_step(lin, 0.0, fix_z, z, lo, hi)
    gz = np.asarray(lin["gz"]).sum(0)
    gx = np.asarray(lin["gx"])
    return float(-(gz @ dz) - np.einsum("sj,sj->", gx, dx))


# convergence (the module docstring): DEC_TOL on the Newton decrement, STEP_TOL on z's step
DEC_TOL = 1e-3
STEP_TOL = 1e-6
# the rounds before the last noise scale stop earlier (their sigma is provisional): within
# about a tenth of a standard error of their optimum
DEC_TOL_ROUND = 1e-2


def _lm(parts, space, z, X, sigmas, c, max_iter, tol, fix_z, history, dec_tol=DEC_TOL):
    """LM iterations; returns ``(z, X, lin, n_iter, converged, reason)``. ``converged`` is
    True only when a convergence test passed (never because a line search failed)."""
    lo, hi = space.z_bounds()
    lam = 1e-3
    lin = _linearize(parts, z, X, sigmas, c)
    cur = lin["cost"]
    n_iter, converged, reason = 0, False, f"iteration limit ({max_iter})"
    for n_iter in range(1, max_iter + 1):
        if newton_decrement(lin, z, lo, hi, fix_z) < dec_tol:
            converged, reason, n_iter = True, "Newton decrement below %g" % dec_tol, n_iter - 1
            break
        improved = False
        for _ in range(12):
            dz, dx, _ = _solve_step(lin, lam, fix_z, z, lo, hi)
            z_new = np.clip(z + dz, lo, hi)  # dz already respects the box: round-off only
            X_new = X + dx
            new = float(_cost(parts, z_new, X_new, sigmas, c))
            if np.isfinite(new) and new < cur:
                improved = True
                break
            lam = min(lam * 4.0, 1e8)
        if not improved:
            reason = "line search failed: no decrease at any damping (the cost is flat to round-off or not smooth)"
            break
        rel = (cur - new) / max(cur, 1e-300)
        z, X, cur = z_new, X_new, new
        history.append(cur)
        lam = max(lam / 3.0, 1e-9)
        lin = _linearize(parts, z, X, sigmas, c)
        if rel < tol and (fix_z or np.max(np.abs(dz), initial=0.0) < STEP_TOL):
            converged, reason = True, "relative cost decrease below %g over a step below %g" % (tol, STEP_TOL)
            break
    return z, X, lin, n_iter, converged, reason


def fit(space: FitSpace, seg: Segments, ts: float, cfg: FitConfig = FitConfig(), *, x0=None, z0=None) -> FitResult:
    """Fit ``space``'s fields (and every segment's initial state) to ``seg``; see the module
    docstring. ``z0``: the start of the fields in ``z`` (default: ``space``'s base values)."""
    return _fit(space, [(space, seg, ts, np.arange(space.n))], cfg, x0=x0, z0=z0)


def fit_joint(space: FitSpace, groups: Sequence, cfg: FitConfig = FitConfig(), *, x0=None, z0=None,
              weights: Sequence[float] | None = None) -> FitResult:
    """One fit over groups of segments with their own sample times and fields.

    ``groups``: ``[(part_space, seg, ts, idx)]``: each group's segments ``seg`` at sample
    time ``ts`` [s] are predicted by ``part_space.params`` of ``z[idx]`` (``idx``: the
    positions of ``part_space.fields`` among ``space.fields``). Fields shared by groups
    share an entry of ``z``; a field one group has on its own (its input delay, say) is an
    entry of its own. Each group gets its own noise scale (``sigma`` of the result:
    ``(groups, 2)``). ``space`` holds the joint fields' scales and bounds; its ``base`` is
    not used to predict (each group's is). ``weights``: each group's weight in the cost
    (default 1 each: every residual counts the same); the intervals of a weighted fit are
    its sandwich's (the model-based ones assume weight 1).
    """
    if not groups:
        raise ValueError("fit_joint: give at least one group")
    return _fit(space, list(groups), cfg, x0=x0, z0=z0, weights=weights)


def _fit(space: FitSpace, groups: list, cfg: FitConfig, *, x0=None, z0=None, weights=None) -> FitResult:
    parts = _make_parts(groups, space.n, cfg, weights)
    z = space.z0() if z0 is None else np.array(z0, dtype=np.float64)
    X = (np.concatenate([initial_states(p.seg, p.ts) for p in parts]) if x0 is None
         else np.array(x0, dtype=np.float64))  # fmt: skip
    sigma = [np.full(2, cfg.sigma0) for _ in parts]
    c = cfg.huber
    history: list = []
    # the initial states alone first, with the starting parameters (cheap, and the joint
    # fit then starts near the data)
    z, X, lin, _, _, _ = _lm(parts, space, z, X, sigma, c, 20, cfg.tol, True, [])
    total, moved = 0, 0.0
    for _ in range(cfg.rounds):
        z, X, lin, n_it, converged, reason = _lm(parts, space, z, X, sigma, c, cfg.max_iter, cfg.tol, False, history,
                                                 DEC_TOL_ROUND)  # fmt: skip
        total += n_it
        new_sigma = []
        for p, r, sg in zip(parts, lin["r"], sigma):
            raw = r.reshape(p.seg.n, -1, 2) * sg
            new_sigma.append(np.maximum(1.4826 * np.median(np.abs(raw - np.median(raw, axis=(0, 1))), axis=(0, 1)), 1e-7))
        moved = max(float(np.max(np.abs(ns / sg - 1.0))) for ns, sg in zip(new_sigma, sigma))
        sigma = new_sigma
        if moved < 0.02:
            break
    # the fit is the optimum of the cost at the reported noise scale: polish at the final sigma
    # (a few iterations: the optimum moves little with sigma), and test convergence there
    z, X, lin, n_it, converged, reason = _lm(parts, space, z, X, sigma, c, cfg.max_iter, cfg.tol, False, history)
    total += n_it
    if moved >= 0.02:
        reason += f"; the noise scale moved by {moved:.0%} in the last of {cfg.rounds} rounds"
    # final linearization at the solution with the final sigma
    lin = _linearize(parts, z, X, sigma, c)
    n_seg = sum(p.seg.n for p in parts)
    cov, cov_model, cov_sandwich = _covariances(lin, c, n_unknowns=space.n + 4 * n_seg,
                                                weights=[p.weight for p in parts])  # fmt: skip
    lo, hi = space.z_bounds()
    dec = newton_decrement(lin, np.asarray(z), lo, hi)
    joint = len(parts) > 1 or parts[0].space is not space
    return FitResult(
        space=space, z=np.asarray(z), params=parts[0].space.params(np.asarray(z)[parts[0].idx]),
        x0=np.asarray(X), cov_z=cov, cov_z_model=cov_model, cov_z_sandwich=cov_sandwich,
        sigma=np.asarray(sigma) if joint else np.asarray(sigma[0]),
        cost=float(lin["cost"]), n_iter=total, converged=converged, history=history,
        n_segments=n_seg, n_residuals=int(sum(r.size for r in lin["r"])), ts=parts[0].ts, n_sub=parts[0].n_sub,
        reason=reason, decrement=dec,
        groups=tuple(p.space.params(np.asarray(z)[p.idx]) for p in parts) if joint else None,
    )  # fmt: skip


def spread_starts(space: FitSpace, n: int, seed: int = 0, log_spread: float = math.log(3.0)) -> np.ndarray:
    """``n`` starts in ``z`` (n, k): the space's own start first, then seeded draws: log
    fields uniform within a factor ``exp(log_spread)`` (default 3) of the start, linear
    fields uniform over their bounds; all inside the box."""
    z0 = space.z0()
    lo, hi = space.z_bounds()
    rng = np.random.default_rng(seed)
    out = [z0]
    for _ in range(n - 1):
        z = np.array([z0[i] + rng.uniform(-log_spread, log_spread) if sc == "log" else rng.uniform(lo[i], hi[i])
                      for i, sc in enumerate(space.scale)])
        out.append(np.clip(z, lo, hi))
    return np.array(out).reshape(n, space.n)


def fit_multistart(space: FitSpace, seg: Segments, ts: float, cfg: FitConfig = FitConfig(), *, n_starts: int = 4,
                   seed: int = 0, explore_every: int = 4, rel_cost: float = 1e-5) -> FitResult:
    """Fit from ``n_starts`` spread starts (:func:`spread_starts`) and keep the best.

    Each start is fitted on every ``explore_every``-th segment (a quarter of the data by
    default: the landscape's shape, at a quarter of the cost); the best is then refitted on
    all segments from its optimum. ``starts`` of the result says how many starts reached
    the best cost (within ``rel_cost``; every cost at the first start's noise scale), how many distinct optima they found (costs apart
    by more than ``rel_cost``, or fields apart by more than 1 % in ``z``) and every start's
    final cost."""
    starts = spread_starts(space, n_starts, seed)
    sub = seg.take(np.arange(0, seg.n, max(1, explore_every))) if explore_every > 1 else seg
    runs = [fit(space, sub, ts, cfg, z0=z) for z in starts]
    # each run ends at its own noise scale: compare the costs at one (the first start's)
    parts = _make_parts([(space, sub, ts, np.arange(space.n))], space.n, cfg._replace(n_sub=runs[0].n_sub))
    costs = np.array([_cost(parts, r.z, r.x0, [runs[0].sigma], cfg.huber) for r in runs])
    ok = np.isfinite(costs)
    best = int(np.nanargmin(np.where(ok, costs, np.inf)))
    reached = int(np.sum(ok & (costs <= costs[best] * (1 + rel_cost) + 1e-12)))
    optima: list[int] = []
    for i in np.argsort(np.where(ok, costs, np.inf)):
        if not ok[i]:
            continue
        if not any(abs(costs[i] - costs[j]) <= rel_cost * costs[best] and np.max(np.abs(runs[i].z - runs[j].z)) < 1e-2
                   for j in optima):
            optima.append(int(i))
    res = fit(space, seg, ts, cfg, z0=runs[best].z)
    summary = dict(n=int(n_starts), seed=int(seed), explored_on_segments=int(sub.n), best=best,
                   reached_best=reached, distinct_optima=len(optima), converged=[bool(r.converged) for r in runs],
                   costs=[float(c) for c in costs], values=[r.values() for r in runs])
    return res._replace(starts=summary)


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


def _covariances(lin, c: float, n_unknowns: int, weights=None):
    """Reported, model-based and sandwich covariances of ``z`` (module docstring); with
    ``weights`` (one per part) the sandwich's bread and scores are weighted."""
    parts = list(zip(lin["r"], lin["jz"], lin["jx"]))
    weights = [1.0] * len(parts) if weights is None else weights
    hub = [_huber_np(r, c) for r, _, _ in parts]
    psi = [w * r for (w, _, _), (r, _, _) in zip(hub, parts)]
    n = sum(r.size for r, _, _ in parts)
    mean_dpsi = sum(float(np.sum(d)) for _, _, d in hub) / n if len(parts) > 1 else float(np.mean(hub[0][2]))
    # model-based (Huber 1981): E[psi^2] / E[psi']^2 (J^T J)^-1, with J profiled
    b1, _ = _profiled(_joined([_blocks(r, jz, jx, np.ones_like(r)) for r, jz, jx in parts]))
    k = float(sum(np.sum(p**2) for p in psi) / max(n - n_unknowns, 1)) / max(mean_dpsi, 1e-12) ** 2
    cov_model = k * np.linalg.pinv(b1)
    # clustered sandwich: bread from psi' (the robust cost's Gauss-Newton Hessian), meat from
    # the per-segment profile scores of psi(r) (an outlier adds +-kappa to the score, not 0)
    bbs = []
    for (r, jz, jx), (_, _, dpsi), ps, wt in zip(parts, hub, psi, weights):
        bb = _blocks(r, jz, jx, _weighted(wt, dpsi))
        bb["gz"] = np.einsum("smk,sm->sk", jz, _weighted(wt, ps))
        bb["gx"] = np.einsum("smj,sm->sj", jx, _weighted(wt, ps))
        bbs.append(bb)
    bread, u = _profiled(_joined(bbs))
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
    parts = _make_parts([(space, seg, ts, np.arange(0))], 0, FitConfig(n_sub=n_sub))
    X = initial_states(seg, ts) if x0 is None else np.array(x0, dtype=np.float64)
    sig = np.full(2, FitConfig().sigma0) if sigma is None else np.asarray(sigma, np.float64)
    _, X, _, _, _, _ = _lm(parts, space, space.z0(), X, [sig], huber, 30, 1e-10, True, [])
    return X


def predict_segments(params: PlantParams, seg: Segments, X, ts: float, n_sub: int | None = None) -> np.ndarray:
    """Predicted angles (S, H + 1, 2) of every segment from the initial states ``X``."""
    space = _fixed(params)
    n_sub = n_sub or default_n_sub(ts)
    _, _, pred = _programs(_static(space), float(ts), int(n_sub))
    base = jax.tree_util.tree_map(lambda v: jnp.asarray(v, jnp.float64), space.base)
    return np.asarray(pred(base, jnp.asarray(space.z0()), jnp.asarray(X), jnp.asarray(seg.v)))

