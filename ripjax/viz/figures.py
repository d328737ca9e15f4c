r"""Matplotlib figures of rollouts, tuning runs and sweeps: a PNG plus the data behind it.

Every function writes ``PATH.png`` and the plotted numbers beside it (``PATH.csv``, same
stem) and returns the PNG's path. Figures are drawn with the object-oriented API on an
Agg canvas (no pyplot, no display needed); matplotlib is imported on first use.

Units on the axes: angles in degrees (``theta``, ``alpha``, ``wrap(alpha - pi)``), rates
in rad/s, voltage in V, energy in J. ``alpha = 0`` is hanging, ``alpha = 180 deg``
upright. Long rollouts are drawn (and saved) every k-th sample so that at most
``max_points`` points per run remain (the samples kept are the ones in the CSV).

Runs are passed as ``{label: trajectory}`` (anything :func:`ripjax.viz.as_trajectory`
reads); ``params`` is one plant or ``{label: plant}`` when runs simulate different plants
(their energy and heteroclinic orbit differ); ``styles`` maps labels to matplotlib line
keyword arguments (``color``, ``linestyle``, ...).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ..dynamics import upright_energy
from ..params import FIELDS
from . import heteroclinic_orbit, signals

__all__ = [
    "SIGNALS",
    "plot_panels",
    "time_responses",
    "phase_portrait",
    "energy_plot",
    "ga_convergence",
    "success_map",
]

_DEG = 180.0 / math.pi

# signal -> (axis label, unit, scale from SI)
SIGNALS: dict[str, tuple[str, str, float]] = {
    "theta": ("arm angle θ", "deg", _DEG),
    "alpha": ("pendulum angle α (0 hanging)", "deg", _DEG),
    "alpha_err": ("pendulum error wrap(α − π)", "deg", _DEG),
    "theta_dot": ("arm rate θ̇", "rad/s", 1.0),
    "alpha_dot": ("pendulum rate α̇", "rad/s", 1.0),
    "u": ("motor voltage V", "V", 1.0),
    "energy": ("pendulum energy E", "J", 1.0),
    "mode": ("supervisor mode (1 = stabilizing)", "-", 1.0),
    "omega_hat": ("L1 estimate ω̂", "-", 1.0),
    "sigma_hat": ("L1 estimate σ̂", "-", 1.0),
    "u_ad": ("L1 input u_ad", "V", 1.0),
}


def _figure(nrows: int, ncols: int, *, width: float = 7.0, row_height: float = 2.3, sharex: bool = True):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width * ncols if ncols > 1 else width, row_height * nrows + 0.8), dpi=110)
    axes = fig.subplots(nrows, ncols, sharex=sharex, squeeze=False)
    return fig, axes


def _save(fig, path: Path) -> Path:
    path = Path(path).with_suffix(".png")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


def _save_table(path: Path, header: Sequence[str], rows) -> Path:
    """The data behind a figure: ``path`` with a ``.csv`` suffix, one row per item of ``rows``."""
    p = Path(path).with_suffix(".csv")
    with p.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(list(header))
        w.writerows(rows)
    return p


def _plant(params, label):
    if params is None:
        return None
    if isinstance(params, Mapping):
        return params.get(label)
    return params


def _stride(n: int, max_points: int) -> int:
    return max(1, int(math.ceil(n / max(1, max_points))))


def _run_signals(runs: Mapping, params, e_ref, max_points: int) -> dict[str, dict[str, np.ndarray]]:
    out = {}
    for label, traj in runs.items():
        s = signals(traj, _plant(params, label), e_ref=e_ref)
        k = _stride(s["t"].shape[0], max_points)
        idx = np.arange(0, s["t"].shape[0], k)
        if idx[-1] != s["t"].shape[0] - 1:
            idx = np.append(idx, s["t"].shape[0] - 1)
        out[label] = {n: v[idx] for n, v in s.items()}
    return out


def _write_csv(path: Path, data: dict[str, dict[str, np.ndarray]], columns: Sequence[str]) -> Path:
    """Long format: one row per (run, sample): ``run, t, <columns in SI units>``."""
    path = Path(path).with_suffix(".csv")
    path.parent.mkdir(parents=True, exist_ok=True)
    cols = [c for c in columns if c != "t"]
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["run", "t"] + cols)
        for label, s in data.items():
            n = s["t"].shape[0]
            for i in range(n):
                w.writerow([label, f"{s['t'][i]:.6g}"] + [f"{s[c][i]:.6g}" if c in s else "" for c in cols])
    return path


def plot_panels(
    panels: Sequence[Mapping[str, Any]],
    path: str | Path,
    *,
    params=None,
    e_ref: float | None = None,
    ncols: int = 1,
    title: str | None = None,
    max_points: int = 600,
    band_deg: float | None = None,
    t_max: float | None = None,
    row_height: float = 2.3,
) -> Path:
    """A grid of time-response panels (row-major, ``ncols`` wide).

    Each panel: ``{"runs": {label: trajectory}, "signal": name (see :data:`SIGNALS`),
    "title": str (optional), "styles": {label: kwargs} (optional), "legend": bool,
    "legend_loc", "legend_ncols", "ylim": (lo, hi) in the drawn unit (optional)}``.
    ``band_deg`` shades ``+-band_deg`` on ``alpha_err`` panels (the thesis's 4 degrees).
    The CSV holds every run's samples of every signal used.
    """
    n = len(panels)
    nrows = int(math.ceil(n / ncols))
    fig, axes = _figure(nrows, ncols, width=6.4 if ncols > 1 else 8.0, row_height=row_height)
    every: dict[str, dict[str, np.ndarray]] = {}
    used = set()
    for i, pan in enumerate(panels):
        ax = axes[i // ncols][i % ncols]
        sig = pan["signal"]
        used.add(sig)
        name, unit, scale = SIGNALS.get(sig, (sig, "-", 1.0))
        data = _run_signals(pan["runs"], params, e_ref, max_points)
        for label, s in data.items():
            every.setdefault(label, {}).update(s)
            style = dict((pan.get("styles") or {}).get(label, {}))
            style.setdefault("linewidth", 1.3)
            y = s[sig] * scale if sig in s else np.full_like(s["t"], np.nan)
            if sig == "alpha_err":  # break the line where the wrapped error jumps by 2 pi
                y = y.copy()
                y[1:][np.abs(np.diff(s[sig])) > np.pi] = np.nan
            ax.plot(s["t"], y, label=label, **style)
        if sig == "alpha_err" and band_deg:
            ax.axhspan(-band_deg, band_deg, color="0.85", zorder=0, label=f"±{band_deg:g}°")
        if sig == "energy" and params is not None and not isinstance(params, Mapping):
            ax.axhline(float(upright_energy(params)), color="k", linestyle=":", linewidth=1.0, label="E_up = 2 m_p g l_1")
        ax.set_ylabel(f"{name} [{unit}]" if unit != "-" else name, fontsize=8.5)
        if pan.get("title"):
            ax.set_title(pan["title"], fontsize=9.5)
        ax.grid(True, alpha=0.3)
        if pan.get("ylim"):
            ax.set_ylim(*pan["ylim"])
        if pan.get("legend", True):
            ax.legend(fontsize=pan.get("legend_fontsize", 7), loc=pan.get("legend_loc", "best"),
                      ncols=pan.get("legend_ncols", 1))
        if t_max is not None:
            ax.set_xlim(0.0, t_max)
    for j in range(n, nrows * ncols):
        axes[j // ncols][j % ncols].set_visible(False)
    for c in range(ncols):
        last = min(n - 1, (nrows - 1) * ncols + c)
        axes[last // ncols][last % ncols].set_xlabel("time t [s]")
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    out = _save(fig, path)
    cols = ["theta", "theta_dot", "alpha", "alpha_dot", "u"] + sorted(used - {"theta", "theta_dot", "alpha", "alpha_dot", "u"})
    _write_csv(path, every, cols)
    return out


def time_responses(
    runs: Mapping,
    path: str | Path,
    *,
    signals: Sequence[str] = ("alpha_err", "theta", "u"),
    params=None,
    e_ref: float | None = None,
    title: str | None = None,
    styles: Mapping | None = None,
    max_points: int = 600,
    band_deg: float | None = None,
    t_max: float | None = None,
) -> Path:
    """Time responses of several runs, one panel per signal, runs overlaid."""
    panels = [{"runs": runs, "signal": s, "styles": styles, "legend": i == 0} for i, s in enumerate(signals)]
    return plot_panels(panels, path, params=params, e_ref=e_ref, title=title, max_points=max_points,
                       band_deg=band_deg, t_max=t_max)  # fmt: skip


def phase_portrait(
    runs: Mapping,
    params,
    path: str | Path,
    *,
    title: str | None = None,
    styles: Mapping | None = None,
    max_points: int = 1500,
) -> Path:
    r"""Phase portrait ``(alpha, alpha_dot)`` of the runs with the heteroclinic orbit.

    ``alpha`` is drawn unwrapped (0 hanging, ``+-180 deg`` upright); the orbit
    ``alpha_dot = +-2 omega_0 |cos(alpha/2)|`` (the level ``E = E_up`` of the frictionless
    pendulum, through the upright saddles) is drawn over the span of the data for each
    distinct plant. The CSV holds the runs' samples and the orbit (run ``orbit``).
    """
    fig, axes = _figure(1, 1, width=7.5, row_height=4.6, sharex=False)
    ax = axes[0][0]
    data = _run_signals(runs, params, None, max_points)
    lo = min(float(np.min(s["alpha"])) for s in data.values())
    hi = max(float(np.max(s["alpha"])) for s in data.values())
    lo, hi = min(lo, -np.pi), max(hi, np.pi)
    plants = {}
    for label in data:
        pl = _plant(params, label)
        if pl is not None:
            plants.setdefault(tuple(float(getattr(pl, f)) for f in FIELDS), (label, pl))
    orbit = {}
    for i, (_, (label, pl)) in enumerate(plants.items()):
        two_w0 = heteroclinic_orbit(pl, n=3)[1][1]  # 2 omega_0, the orbit's speed at the bottom
        a = np.linspace(lo, hi, 1201)
        w = two_w0 * np.abs(np.cos(a / 2.0))
        tag = "heteroclinic orbit (E = E_up)" + ("" if len(plants) == 1 else f", {label}")
        ax.plot(a * _DEG, w, color="k", linestyle="--", linewidth=1.0, label=tag, alpha=0.8 - 0.15 * i)
        ax.plot(a * _DEG, -w, color="k", linestyle="--", linewidth=1.0, alpha=0.8 - 0.15 * i)
        orbit[f"orbit {label}" if len(plants) > 1 else "orbit"] = {
            "t": np.full_like(a, np.nan), "alpha": a, "alpha_dot": w,
        }  # fmt: skip
    for label, s in data.items():
        style = dict((styles or {}).get(label, {}))
        style.setdefault("linewidth", 1.1)
        ax.plot(s["alpha"] * _DEG, s["alpha_dot"], label=label, **style)
        ax.plot(s["alpha"][0] * _DEG, s["alpha_dot"][0], "o", color=ax.lines[-1].get_color(), markersize=4)
    for k in range(int(np.floor(lo / np.pi)), int(np.ceil(hi / np.pi)) + 1):
        if k % 2:
            ax.axvline(k * 180.0, color="0.6", linewidth=0.8, linestyle=":")
    ax.set_xlabel("pendulum angle α [deg] (0 hanging, ±180 upright)")
    ax.set_ylabel("pendulum rate α̇ [rad/s]")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7.5, loc="best")
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    out = _save(fig, path)
    _write_csv(path, {**data, **orbit}, ["alpha", "alpha_dot"])
    return out


def energy_plot(
    runs: Mapping,
    params,
    path: str | Path,
    *,
    e_ref: float | None = None,
    title: str | None = None,
    styles: Mapping | None = None,
    normalized: bool = False,
    max_points: int = 600,
) -> Path:
    """Pendulum energy vs time, with ``E_up`` (and ``e_ref`` when given) as lines.

    ``normalized`` draws ``E / E_up`` (each run's own ``E_up``) instead of joules.
    """
    fig, axes = _figure(1, 1, width=8.0, row_height=3.4)
    ax = axes[0][0]
    data = _run_signals(runs, params, e_ref, max_points)
    for label, s in data.items():
        style = dict((styles or {}).get(label, {}))
        style.setdefault("linewidth", 1.3)
        pl = _plant(params, label)
        e = s["energy"] / float(upright_energy(pl)) if normalized else s["energy"]
        ax.plot(s["t"], e, label=label, **style)
    single = params is not None and not isinstance(params, Mapping)
    if normalized:
        ax.axhline(1.0, color="k", linestyle=":", linewidth=1.0, label="E_up")
        ax.set_ylabel("pendulum energy E / E_up [-]")
    else:
        if single:
            ax.axhline(float(upright_energy(params)), color="k", linestyle=":", linewidth=1.0, label="E_up = 2 m_p g l_1")
        ax.set_ylabel("pendulum energy E [J]")
    if e_ref is not None and not normalized:
        ax.axhline(e_ref, color="tab:red", linestyle="--", linewidth=1.0, label=f"E_ref = {e_ref:.4g} J")
    ax.set_xlabel("time t [s]")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7.5, loc="best")
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    out = _save(fig, path)
    _write_csv(path, data, ["alpha", "alpha_dot", "energy"])
    return out


def ga_convergence(
    best,
    mean,
    path: str | Path,
    *,
    thesis_best: float | None = None,
    thesis_mean: float | None = None,
    title: str | None = None,
    ylabel: str = "fitness (IAE)",
) -> Path:
    """Best and mean fitness per generation (the thesis's Fig. 7.21), with the thesis's
    reported final values as horizontal lines when given."""
    best = np.asarray(best, dtype=np.float64)
    mean = np.asarray(mean, dtype=np.float64)
    g = np.arange(best.shape[0])
    fig, axes = _figure(1, 1, width=7.0, row_height=3.6)
    ax = axes[0][0]
    ax.plot(g, best, "k-", marker=".", label=f"best (final {best[-1]:.5g})")
    ax.plot(g, mean, "r:", marker=".", label=f"mean (final {mean[-1]:.5g})")
    lo, hi = float(np.nanmin(best)), float(np.nanmax(mean))
    span = max(hi - lo, 1e-12)
    off_scale = []
    for v, color, what in ((thesis_best, "k", "best"), (thesis_mean, "r", "mean")):
        if v is None:
            continue
        if lo - span <= v <= hi + span:  # near the data: a reference line
            ax.axhline(v, color=color, linewidth=0.8, alpha=0.5, linestyle="--", label=f"thesis {what} {v:g}")
        else:  # far off: as text, so the curves keep their scale
            off_scale.append(f"thesis {what}: {v:g}")
    if off_scale:
        ax.text(0.02, 0.04, "off scale (another plant and error signal):\n" + "\n".join(off_scale),
                transform=ax.transAxes, fontsize=8, va="bottom", bbox={"facecolor": "white", "alpha": 0.8, "lw": 0.5})
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("generation")
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    out = _save(fig, path)
    _save_table(path, ["generation", "best", "mean"],
                ([int(g[i]), f"{best[i]:.8g}", f"{mean[i]:.8g}"] for i in range(g.shape[0])))  # fmt: skip
    return out


def success_map(
    x,
    y,
    z,
    path: str | Path,
    *,
    xlabel: str,
    ylabel: str,
    zlabel: str = "success rate",
    title: str | None = None,
    logx: bool = True,
    logy: bool = True,
    vmin: float = 0.0,
    vmax: float = 1.0,
    marker: tuple[float, float] | None = None,
    marker_label: str = "nominal",
) -> Path:
    """A sweep's success map: ``z[j, i]`` (e.g. the success rate, or 0/1) at ``(x[i], y[j])``,
    each cell annotated; ``marker`` marks the nominal plant. CSV: ``x, y, z`` rows."""
    x, y, z = np.asarray(x, float), np.asarray(y, float), np.asarray(z, float)
    if z.shape != (y.shape[0], x.shape[0]):
        raise ValueError(f"z must have shape (len(y), len(x)) = {(y.shape[0], x.shape[0])}, got {z.shape}")

    def edges(v, log):
        if v.shape[0] == 1:
            return np.array([v[0] * 0.8, v[0] * 1.25]) if log else np.array([v[0] - 0.5, v[0] + 0.5])
        w = np.log(v) if log else v
        mid = 0.5 * (w[1:] + w[:-1])
        e = np.concatenate([[w[0] - (mid[0] - w[0])], mid, [w[-1] + (w[-1] - mid[-1])]])
        return np.exp(e) if log else e

    fig, axes = _figure(1, 1, width=6.6, row_height=4.8, sharex=False)
    ax = axes[0][0]
    m = ax.pcolormesh(edges(x, logx), edges(y, logy), z, cmap="RdYlGn", vmin=vmin, vmax=vmax, shading="flat")
    for j in range(y.shape[0]):
        for i in range(x.shape[0]):
            if np.isfinite(z[j, i]):
                ax.text(x[i], y[j], f"{z[j, i]:.2g}", ha="center", va="center", fontsize=6.5)
    if marker is not None:
        ax.plot(*marker, marker="*", color="k", markersize=11, linestyle="none", label=marker_label)
        ax.legend(fontsize=8, loc="upper right")
    if logx:
        ax.set_xscale("log")
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    fig.colorbar(m, ax=ax, label=zlabel)
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    out = _save(fig, path)
    _save_table(path, ["x", "y", "z"],
                ([f"{x[i]:.6g}", f"{y[j]:.6g}", f"{z[j, i]:.6g}"] for j in range(y.shape[0]) for i in range(x.shape[0])))  # fmt: skip
    return out


def prediction_overlay(path: str | Path, t: np.ndarray, measured: np.ndarray, predictions: Mapping[str, tuple],
                       *, title: str = "") -> Path:
    """Measured angles against short-horizon model predictions (``ripjax identify``).

    ``t`` (N,), ``measured`` (N, 2) = (theta, alpha) [rad]; ``predictions``: label ->
    ``(t_windows (W, K), y_windows (W, K, 2))``, each window a prediction from its own
    initial state (drawn as separate line pieces). Writes the PNG and the CSV behind it.
    """
    fig, axes = _figure(2, 1, width=8.0)
    names = ("theta [rad]", "alpha [rad]")
    colors = {"measured": "k"}
    for i, ax in enumerate(axes[:, 0]):
        ax.plot(t, measured[:, i], color="k", lw=1.0, label="measured")
        for j, (label, (tw, yw)) in enumerate(predictions.items()):
            c = colors.get(label, f"C{j}")
            for w in range(tw.shape[0]):
                ax.plot(tw[w], yw[w, :, i], color=c, lw=1.2, label=label if w == 0 else None)
        ax.set_ylabel(names[i])
        ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="best", fontsize=8)
    axes[-1, 0].set_xlabel("t [s]")
    if title:
        axes[0, 0].set_title(title, fontsize=9)
    fig.tight_layout()
    rows = [["measured", f"{ti:.6g}", f"{a:.6g}", f"{b:.6g}"] for ti, (a, b) in zip(t, measured)]
    for label, (tw, yw) in predictions.items():
        rows += [[label, f"{tw[w, k]:.6g}", f"{yw[w, k, 0]:.6g}", f"{yw[w, k, 1]:.6g}"]
                 for w in range(tw.shape[0]) for k in range(tw.shape[1])]
    _save_table(path, ["series", "t", "theta", "alpha"], rows)
    return _save(fig, path)
