"""Model ladder on the open-loop QUBE-Servo 2 logs: which mechanisms does held-out error support?

Data: ``../shared/realdata/qube2_prbs_proffit_train`` (100 open-loop trajectories of random
+-7 V, 8 ms; read at run time, never copied). Protocol: every rung is fitted with
``ripjax.identify.identify`` from the ``qube2-courseware`` preset on trajectories 0-79 and
scored on 80-99, which it never saw (the same protocol as the project's judgement on the
other 100): the median k-step errors of :mod:`ripjax.identify.validate` (initial state from
the 16 ms before each instant, causal; the model then replays the logged voltage) at 48 ms
(theta) and 96 ms (alpha), and their ratio to the course-ware values. The score of a rung
is the mean of the two ratios.

Selection: the rung with the fewest fitted fields whose score is within 2 % (relative) of
the best rung's; it is ``ripjax.identify.DEFAULT_FIT`` (the test checks it).

Outputs: ``docs/results/identify_ladder.{json,md}`` and the selected fit as a parameter
file, ``docs/results/identify_qube2_openloop_params.json`` (``--params`` of every command:
the open-loop unit's candidate preset; not registered as a preset, see
``docs/identification.md``).
Run: ``python experiments/identify_ladder.py`` (9 fits on 80 trajectories: 15-25 min on 2
busy cores); ``--quick`` (3 rungs, 6 trajectories fitted, 3 scored, results not written)
is what the test suite runs.
"""

from __future__ import annotations

import argparse
import glob
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import ripjax  # noqa: E402
from ripjax.data import load_log, shared_realdata_dir  # noqa: E402
from ripjax.identify import FitConfig, identify  # noqa: E402
from ripjax.identify.segments import sample_time  # noqa: E402
from ripjax.identify.validate import causal_states, prediction_errors, summarize_errors  # noqa: E402
from _results import OUT, write_results  # noqa: E402  (experiments/_results.py)

START = "qube2-courseware"
VISCOUS = ("J_p", "b_p", "k_t", "b_a")
COULOMB = VISCOUS[:2] + ("c_p",) + VISCOUS[2:] + ("c_a",)  # the default before issue 28
RUNGS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("nominal (course-ware values)", ()),
    ("viscous", VISCOUS),
    ("+ Coulomb (the default before issue 28)", COULOMB),
    ("+ Coulomb + arm spring k_s", COULOMB + ("k_s",)),
    ("+ Coulomb + arm inertia J_a", COULOMB + ("J_a",)),
    ("+ Coulomb + k_s + J_a", COULOMB + ("k_s", "J_a")),
    ("viscous + k_s + J_a (no Coulomb)", VISCOUS + ("k_s", "J_a")),
    ("+ Coulomb + k_s + J_a + delay (<= 1 sample)", COULOMB + ("k_s", "J_a", "delay")),
    ("viscous + k_s + J_a + delay (no Coulomb)", VISCOUS + ("k_s", "J_a", "delay")),
    ("+ Coulomb + k_s + J_a + V_off", COULOMB + ("k_s", "J_a", "V_off")),
    # the gray-box residual on the selected rung (experiments/identify_graybox.py) adds an arm
    # acceleration that follows alpha_dot: is it the coupling m_p l_a l_1 (l_a fixed at the
    # course-ware's 85 mm)?
    ("viscous + k_s + J_a + delay + coupling l_a", VISCOUS + ("k_s", "J_a", "delay", "l_a")),
)
QUICK = (0, 2, 5)  # rungs of the quick mode
# Rungs fitted with a smoother Coulomb friction: without the spring, Coulomb friction at the
# shaft fits large (c_a ~ 8e-3 N m), and with the default smoothing (omega_c = 0.05 rad/s) its
# slope c_a / omega_c at zero speed makes the replay rough in the parameters: the fit creeps
# and does not converge (Newton decrement 1.8 after 240 iterations; 0.012 after 600 with RK4 at
# 1 ms). With omega_c = 0.5 rad/s (the friction at 76 % of c_a at 0.5 rad/s, a fraction of the
# arm's speeds in these logs) it converges in under 200 iterations, with the same held-out score.
SMOOTHER = {2: 0.5, 4: 0.5}  # rung index -> omega_c [rad/s]
H_THETA, H_ALPHA = "50 ms", "100 ms"  # validate's 0.05 and 0.1 s: 6 and 12 samples of 8 ms = 48 and 96 ms
TOLERANCE = 0.02


def realdata_with_prbs() -> Path | None:
    """The shared real-data folder if it holds the open-loop set; else says so and ``None``."""
    d = shared_realdata_dir()
    if d is None or not (d / "qube2_prbs_proffit_train").is_dir():
        print("../shared/realdata/qube2_prbs_proffit_train is not here: nothing to do", file=sys.stderr)
        return None
    return d


def prbs_logs(d: Path):
    files = sorted(glob.glob(str(d / "qube2_prbs_proffit_train" / "prbs_*.csv")))
    return [load_log(f) for f in files]


def _median(e: dict, h: str, ch: str) -> float:
    return float(e[h][ch]["median"])


def run(d: Path, *, quick: bool = False) -> dict:
    logs = prbs_logs(d)
    train, held = (logs[:6], logs[80:83]) if quick else (logs[:80], logs[80:100])
    start = ripjax.preset(START)
    ts = sample_time(train + held)
    cfg = FitConfig(max_iter=8, rounds=1) if quick else FitConfig()
    base = summarize_errors(prediction_errors(start, held, ts))
    rows = []
    for i, (name, fields) in enumerate(RUNGS):
        if quick and i not in QUICK:
            continue
        t0 = time.perf_counter()
        if fields:
            p0 = start._replace(omega_c=SMOOTHER[i]) if i in SMOOTHER and not quick else start
            r = identify(train, p0, fields=fields, heldout=held, cfg=cfg)
            err, fit = r.errors_fit, dict(values=r.fit.values(), se=r.fit.standard_errors(), converged=r.fit.converged,
                                          stopped=r.fit.reason, iterations=r.fit.n_iter, at_bound=r.fit.at_bound(),
                                          cost=r.fit.cost, sigma=r.fit.sigma.tolist())
        else:
            err, fit = base, dict(values={}, converged=True, stopped="nothing fitted", iterations=0)
        th, al = _median(err, H_THETA, "theta"), _median(err, H_ALPHA, "alpha")
        rth, ral = th / _median(base, H_THETA, "theta"), al / _median(base, H_ALPHA, "alpha")
        rows.append(dict(name=name, fields=list(fields), omega_c=float(r.fit.params.omega_c) if fields else None,
                         theta_48ms=th, alpha_96ms=al, ratio_theta=rth, ratio_alpha=ral,
                         score=0.5 * (rth + ral), errors=err, fit_s=time.perf_counter() - t0, **fit))
        print(f"{name}: theta@48 {th * 1e3:.1f} mrad, alpha@96 {al * 1e3:.1f} mrad, score {0.5 * (rth + ral):.3f} "
              f"({rows[-1]['fit_s']:.0f} s, converged {fit['converged']})", flush=True)
    best = min(r["score"] for r in rows)
    near = [r for r in rows if r["score"] <= best * (1 + TOLERANCE)]
    ok = [r for r in near if r["converged"]] or near  # quick mode: too few iterations to converge
    chosen = min(ok, key=lambda r: (len(r["fields"]), r["score"]))
    fitted = start._replace(**chosen["values"])
    diag = {"nominal": residual_correlations(start, held, ts), "selected": residual_correlations(fitted, held, ts)}
    sw = d / "qube2_swingup_samir"
    other = swingup_errors(sw, {"qube2": ripjax.preset("qube2"), START: start, "selected fit": fitted,
                                "selected fit, k_s = 0": fitted._replace(k_s=0.0)}) if sw.is_dir() and not quick else {}
    return dict(start=START, train=[lg.source for lg in train], heldout=[lg.source for lg in held], quick=quick,
                tolerance=TOLERANCE, rungs=rows, selected=chosen["name"], selected_fields=chosen["fields"],
                residuals=diag, swingup_unit=other)


FEATURES = ("theta", "theta_dot", "alpha_dot", "sign(alpha_dot)", "sin(alpha)")


def residual_correlations(p, held, ts) -> dict:
    """Correlation of the signed held-out errors (predicted - measured) with the state at the
    start of each prediction (the causal estimate validate.py uses): what the model still lacks."""
    import numpy as np

    raw = prediction_errors(p, held, ts)
    seg, pred = raw["_segments"], raw["_pred"]
    y = [np.stack([lg.theta, lg.alpha], 1) for lg in held]
    x0 = causal_states(np.stack([y[i][k - 2 : k + 1] for i, k in zip(seg.log, seg.start)]), ts)
    feats = dict(zip(FEATURES, (x0[:, 0], x0[:, 1], x0[:, 3], np.sign(x0[:, 3]), np.sin(x0[:, 2]))))
    out = {}
    for label, j, ch in (("theta 48 ms", 6, 0), ("theta 96 ms", 12, 0), ("alpha 96 ms", 12, 1)):
        e = pred[:, j, ch] - seg.y[:, j, ch]
        out[label] = {n: float(np.corrcoef(v, e)[0, 1]) for n, v in feats.items()}
    return out


def swingup_errors(folder: Path, models: dict) -> dict:
    """Median k-step errors of ``models`` on the other QUBE-Servo 2 unit's three swing-up logs."""
    from ripjax.data import load_qube2_swingup

    logs = [load_qube2_swingup(folder / f"SwingUpData{i}") for i in (1, 2, 3)]
    ts = sample_time(logs)
    out = {}
    for name, p in models.items():
        e = summarize_errors(prediction_errors(p, logs, ts))
        out[name] = {h: {ch: e[h][ch]["median"] for ch in ("theta", "alpha")} for h in ("50 ms", "100 ms")}
    return out


def table(r: dict) -> str:
    lines = ["# Model ladder on the open-loop QUBE-Servo 2 logs (`experiments/identify_ladder.py`)", "",
             f"Fitted from `{r['start']}` on {len(r['train'])} trajectories of `qube2_prbs_proffit_train` "
             f"({r['train'][0]} … {r['train'][-1]}), scored on {len(r['heldout'])} it never saw "
             f"({r['heldout'][0]} … {r['heldout'][-1]}): median k-step errors (`ripjax/identify/validate.py`: "
             "causal initial state, then the logged voltage replayed), θ at 48 ms and α at 96 ms; the score is the "
             "mean of the two ratios to the course-ware values.", "",
             "| model | fitted fields | θ @ 48 ms [mrad] | α @ 96 ms [mrad] | θ ratio | α ratio | score | converged (iterations) |",
             "|---|---|---|---|---|---|---|---|"]
    for x in r["rungs"]:
        lines.append(f"| {x['name']} | {', '.join(f'`{f}`' for f in x['fields']) or '—'} | {x['theta_48ms'] * 1e3:.1f} | "
                     f"{x['alpha_96ms'] * 1e3:.1f} | {x['ratio_theta']:.3f} | {x['ratio_alpha']:.3f} | **{x['score']:.3f}** | "
                     f"{'yes' if x['converged'] else 'NO'} ({x['iterations']})"
                     + (" ¹ |" if x.get("omega_c") not in (None, 0.05) else " |"))
    smooth = sorted({x["omega_c"] for x in r["rungs"] if x.get("omega_c") not in (None, 0.05)})
    if smooth:
        lines += ["", f"¹ Coulomb friction smoothed at ω_c = {', '.join(f'{w:g}' for w in smooth)} rad/s (the others: "
                  "0.05): without the spring the shaft's Coulomb friction fits large, and its slope at zero speed "
                  "with the default smoothing makes the replay too rough for the fit to converge."]
    lines += ["", f"Selection: the fewest fields within {r['tolerance']:.0%} of the best score, converged: "
              f"**{r['selected']}** ({', '.join(r['selected_fields'])}), the default `--fit` of `ripjax identify`.", ""]
    lines += ["What the models still lack: the correlation of the signed held-out errors (predicted − measured) "
              "with the state at the start of the prediction:", "",
              "| model | error | " + " | ".join(FEATURES) + " |", "|---|---|" + "---|" * len(FEATURES)]
    for m, rows in r["residuals"].items():
        for lab, c in rows.items():
            lines.append(f"| {m} | {lab} | " + " | ".join(f"{c[f]:+.2f}" for f in FEATURES) + " |")
    if r.get("swingup_unit"):
        lines += ["", "The other QUBE-Servo 2 unit (`qube2_swingup_samir`, closed-loop swing-ups at 2 ms): median "
                  "k-step errors [mrad] of the presets and of the fit above:", "",
                  "| parameters | θ 50 ms | α 50 ms | θ 100 ms | α 100 ms |", "|---|---|---|---|---|"]
        for name, e in r["swingup_unit"].items():
            lines.append(f"| {name} | {e['50 ms']['theta'] * 1e3:.1f} | {e['50 ms']['alpha'] * 1e3:.1f} | "
                         f"{e['100 ms']['theta'] * 1e3:.1f} | {e['100 ms']['alpha'] * 1e3:.1f} |")
    lines.append("")
    vals = [x for x in r["rungs"] if x["name"] == r["selected"]][0]
    if vals["values"]:
        lines += ["Its fitted values (± standard error):", "", "| field | value | se |", "|---|---|---|"]
        for f, v in vals["values"].items():
            lines.append(f"| `{f}` | {v:.4g} | {vals['se'][f]:.2g} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="3 rungs on 6 + 3 trajectories, results not written")
    ap.add_argument("--out", type=Path, default=OUT, help="folder for the full run's outputs (default: docs/results)")
    args = ap.parse_args(argv)
    return realdata_main("identify_ladder", run, table, args, after=write_params)


def realdata_main(name: str, run, table, args, after=None) -> int:
    """The main of a script on the open-loop logs: ``run`` them (``--quick``: print the table
    only), write ``NAME.{json,md}`` under ``--out`` and ``after(results, out)``; 2 where the
    shared logs are not here."""
    d = realdata_with_prbs()
    if d is None:
        return 2
    r = run(d, quick=args.quick)
    if args.quick:
        print(table(r))
    else:
        write_results(name, r, table(r), args.out)
        if after is not None:
            after(r, args.out)
    return 0


def write_params(r: dict, out: Path = OUT) -> Path:
    """The selected rung's fit (from the course-ware values) as a parameter file."""
    import json

    from ripjax.params import params_to_dict

    chosen = [x for x in r["rungs"] if x["name"] == r["selected"]][0]
    p = ripjax.preset(r["start"])._replace(**chosen["values"])
    path = Path(out) / "identify_qube2_openloop_params.json"
    path.write_text(json.dumps(params_to_dict(p), indent=1) + "\n")
    return path


if __name__ == "__main__":
    raise SystemExit(main())
