"""What ``ripjax identify`` writes: the fitted plant, the report, the posterior, figures.

=====================  ==================================================================
file                   content
=====================  ==================================================================
``params.json``        the fitted plant, every field (``--params`` of every command)
``report.json``        fit (values, standard errors, 95 % intervals, correlations,
                       warnings, noise scale, iterations), data (train / held-out logs),
                       k-step prediction errors of the start and the fit
``report.md``          the same, short, for people
``posterior.toml``     the fitted fields' uncertainty as a ``[mvnormal]`` distribution
                       (``ripjax sweep --dist``, ``ripjax tune --robust M --dist``)
``heldout.png/.csv``   measured against predicted (100 ms windows, back to back) on the
                       first held-out log; the CSV: ``t, theta, alpha`` measured and
                       ``theta_start, alpha_start, theta_fit, alpha_fit`` predicted (empty
                       where no window covers a sample)
``identify.rrd``       the same as a Rerun recording (with ``--rerun``)
=====================  ==================================================================
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..distributions import mvnormal_toml
from ..params import params_to_dict

__all__ = ["posterior_toml", "report_dict", "report_markdown", "prediction_windows"]


def posterior_toml(res) -> str:
    """The fit's covariance as a ``[mvnormal]`` table: log fields in ``ln value``, linear
    fields in their own units. Fields that ended on a bound are left out (held at their
    fitted value by the parameter file): a normal around a constraint would put half its
    draws outside it; the others keep their marginal distribution."""
    sp = res.space
    keep = [i for i, f in enumerate(sp.fields) if not res.at_bound()[f]]
    d = np.array([1.0 if s == "log" else u for s, u in zip(sp.scale, sp.unit)])
    mean = [float(res.z[i]) if s == "log" else float(res.z[i] * u) for i, (s, u) in enumerate(zip(sp.scale, sp.unit))]
    cov = res.cov_z * np.outer(d, d)
    cov = 0.5 * (cov + cov.T)
    cov = cov[np.ix_(keep, keep)] + 1e-30 * np.eye(len(keep))
    held = [f for i, f in enumerate(sp.fields) if i not in keep]
    head = ("# The uncertainty that the identification leaves (ripjax identify): a joint normal\n"
            "# over the fitted fields; log fields are log-normal. Use with `ripjax sweep --dist`.\n"
            + (f"# Held at their fitted values (on a bound): {', '.join(held)}.\n" if held else "") + "\n")
    return head + mvnormal_toml([sp.fields[i] for i in keep], [sp.scale[i] == "log" for i in keep],
                                [mean[i] for i in keep], cov)


def report_dict(ident, *, command: str = "", seconds_total: float | None = None) -> dict:
    r = ident.fit
    ci = r.intervals()
    return {
        "command": command,
        "fit": {
            "fields": list(r.space.fields),
            "scale": list(r.space.scale),
            "start": {f: float(getattr(ident.start, f)) for f in r.space.fields},
            "values": r.values(),
            "se": r.standard_errors(),
            "ci95": {f: list(v) for f, v in ci.items()},
            "bounds": {f: [lo, hi] for f, lo, hi in zip(r.space.fields, r.space.lower, r.space.upper)},
            "at_bound": r.at_bound(),
            "corr": np.round(r.corr, 4).tolist(),
            "warnings": r.warnings(),
            "sigma": r.sigma.tolist(),
            "cost": r.cost,
            "iterations": r.n_iter,
            "converged": r.converged,
            "stopped": r.reason,
            "newton_decrement": r.decrement,
            "starts": r.starts,
            "segments": r.n_segments,
            "residuals": r.n_residuals,
            "sample_time": r.ts,
            "rk4_steps_per_sample": r.n_sub,
            "fit_s": ident.seconds,
        },
        "data": {"train": list(ident.train), "heldout": list(ident.heldout)},
        "prediction_errors": {
            "evaluated_on": "heldout" if ident.heldout else "train (no held-out log: these are fit errors)",
            "start": ident.errors_start,
            "fit": ident.errors_fit,
        },
        "params": params_to_dict(ident.params),
        "seconds_total": seconds_total,
    }


def report_markdown(rep: dict) -> str:
    f = rep["fit"]
    lines = ["# ripjax identify", "", f"`{rep['command']}`" if rep["command"] else "", "",
             f"Fitted on {', '.join(f'`{s}`' for s in rep['data']['train'])}; "
             + (f"held out {', '.join(f'`{s}`' for s in rep['data']['heldout'])}." if rep["data"]["heldout"]
                else "nothing held out (the errors below are fit errors)."), "",
             "| field | start | fitted | standard error | 95 % interval |", "|---|---|---|---|---|"]
    for k in f["fields"]:
        lo, hi = f["ci95"][k]
        lines.append(f"| `{k}` | {f['start'][k]:.4g} | {f['values'][k]:.4g} | {f['se'][k]:.2g} | [{lo:.4g}, {hi:.4g}] |")
    lines += [""] + [f"- warning: {w}" for w in f["warnings"]]
    st = f.get("starts")
    conv = (f"converged: {f.get('stopped', '')}" if f["converged"] else f"NOT converged: {f.get('stopped', '')}")
    lines += ["", f"**{conv}** (Newton decrement {f.get('newton_decrement', float('nan')):.2g}).", ""]
    if st:
        lines += [f"Multi-start: {st['reached_best']} of {st['n']} starts (seed {st['seed']}, explored on "
                  f"{st['explored_on_segments']} segments) reached the best cost; {st['distinct_optima']} distinct "
                  f"optim{'um' if st['distinct_optima'] == 1 else 'a'}.", ""]
    else:
        lines += ["Multi-start: one start (`--starts N` fits from N spread starts and counts the optima).", ""]
    lines += [f"{f['segments']} segments, {f['iterations']} iterations, "
              f"noise scale ({f['sigma'][0]*1e3:.2f}, {f['sigma'][1]*1e3:.2f}) mrad, fit {f['fit_s']:.1f} s.", "",
              f"Prediction errors on the {rep['prediction_errors']['evaluated_on']} logs [mrad], start → fit:", "",
              "| horizon | θ median | θ p90 | α median | α p90 |", "|---|---|---|---|---|"]
    es, ef = rep["prediction_errors"]["start"], rep["prediction_errors"]["fit"]
    for h in ef:
        lines.append(" | ".join([f"| {h}"] + [f"{es[h][c][q]*1e3:.1f} → {ef[h][c][q]*1e3:.1f}"
                                              for c in ("theta", "alpha") for q in ("median", "p90")]) + " |")
    g = rep.get("graybox")
    if g:
        lines += ["", f"Gray-box (`--residual {g['hidden']}`, `graybox.json`; simulation only): a learned residual on "
                  f"the fit above, trained on {len(g['train'])} log(s), early-stopped on {len(g['validation'])} "
                  + ("(kept: step {0} of {1})".format(g["best_step"], g["steps"]) if g["kept"]
                     else "(none kept: the physics alone was best on the validation logs)")
                  + f", {g['seconds']:.1f} s. Prediction errors [mrad], fit → gray-box:", "",
                  "| horizon | θ median | θ p90 | α median | α p90 |", "|---|---|---|---|---|"]
        eg = g["errors"]
        for h in eg:
            lines.append(" | ".join([f"| {h}"] + [f"{ef[h][c][q]*1e3:.1f} → {eg[h][c][q]*1e3:.1f}"
                                                  for c in ("theta", "alpha") for q in ("median", "p90")]) + " |")
    return "\n".join(lines) + "\n"


def graybox_dict(rf, errors: dict, cfg) -> dict:
    """The report's ``graybox`` entry: what :func:`ripjax.identify.graybox.fit_residual` did
    (``rf``), the gray-box plant's k-step ``errors`` (:func:`summarize_errors` form), ``cfg``."""
    return {"hidden": int(cfg.hidden), "steps": int(cfg.steps), "seed": int(cfg.seed), "kept": rf.residual is not None,
            "best_step": int(rf.best_step), "validation_cost_physics": rf.validation_cost_physics,
            "validation_cost": rf.validation_cost, "sigma": list(rf.sigma), "train": list(rf.train),
            "validation": list(rf.validation), "seconds": rf.seconds, "errors": errors,
            "history": [list(h) for h in rf.history]}


def prediction_windows(params, log, ts: float, *, horizon: float = 0.1, span: float = 2.0, start: float | None = None):
    """Back-to-back ``horizon`` predictions over ``span`` seconds of ``log`` (for figures):
    ``(t (N,), measured (N, 2), t_windows (W, K + 1), y_windows (W, K + 1, 2))``."""
    from .validate import prediction_errors

    t0 = float(log.t[0]) if start is None else start
    k0 = max(0, int(round((t0 - float(log.t[0])) / ts)))
    n = min(log.n - k0, int(round(span / ts)) + 1)
    piece = log.segment(k0, k0 + n)
    raw = prediction_errors(params, [piece], ts, horizons=(horizon,), stride=horizon)
    seg, pred = raw["_segments"], raw["_pred"]
    tw = piece.t[0] + ts * (seg.start[:, None] + np.arange(seg.y.shape[1])[None, :])
    y = np.stack([piece.theta, piece.alpha], axis=1)
    return piece.t, y, tw, pred


def heldout_csv(t, y, preds: dict) -> str:
    """The CSV of ``heldout.png``: measured angles and each model's back-to-back windowed
    predictions at the log's samples (a window's start sample is the measured state's)."""
    cols = {"t": np.asarray(t), "theta": y[:, 0], "alpha": y[:, 1]}
    for label, (tw, yw) in preds.items():
        th, al = np.full(len(t), np.nan), np.full(len(t), np.nan)
        idx = np.clip(np.searchsorted(t, tw.reshape(-1) - 1e-9), 0, len(t) - 1)
        th[idx], al[idx] = yw[..., 0].reshape(-1), yw[..., 1].reshape(-1)
        cols[f"theta_{label}"], cols[f"alpha_{label}"] = th, al
    lines = [",".join(cols)]
    for row in zip(*cols.values()):
        lines.append(",".join("" if not np.isfinite(v) else f"{v:.9g}" for v in row))
    return "\n".join(lines) + "\n"


def write_json(path: Path, obj) -> None:
    Path(path).write_text(json.dumps(obj, indent=1, default=lambda o: None if isinstance(o, float) and math.isnan(o) else str(o)))
