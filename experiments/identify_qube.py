"""Identify the real rigs of ``../shared/realdata`` and validate on logs not fitted.

1. **QUBE-Servo 2** (``qube2_swingup_samir``: three 10 s closed-loop swing-ups, controller
   not documented). Leave-one-out over the three logs: fit on two, predict the third;
   the k-step prediction errors of the courseware parameters (``qube2-courseware``) and of
   the fit, side by side. Then one fit on all three, with its standard errors (before
   issue 28 this fit, by the solver of the time, not converged, was the ``qube2`` preset;
   now the preset is a fit of two units, ``experiments/identify_units.py``).
2. **QUBE-Servo (v1)** (``qube1_balance_decar``: three 20 s PD balance logs with PRBS
   excitation, controller documented exactly). Fit on two logs, hold out the third:
   k-step errors, and the closed-loop replay of the held-out log with its own controller
   from 4 s on: how long does the simulated loop stay within 30 deg of upright, against
   the real loop's whole log?

Fitted fields: :data:`FIELDS` (geometry and masses are the courseware's; the motor's
``k_t`` stands for the whole gain ``K_u / J``). Outputs: ``docs/results/identify_qube.{json,md}``
and ``identify_qube2_posterior.toml`` (the all-logs fit's uncertainty, a ``[mvnormal]``
distribution file).

Run: ``python experiments/identify_qube.py`` (a few minutes on 2 cores). ``--quick``
re-evaluates the committed fits (prediction errors and the closed-loop replay, no
fitting) and checks them against the committed numbers; the test suite runs it when the
data folder is there.
"""

from __future__ import annotations

import argparse
import glob
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

import ripjax  # noqa: E402
from ripjax.data import load_qube1_balance, load_qube2_swingup, shared_realdata_dir  # noqa: E402
from ripjax.identify import identify  # noqa: E402
from ripjax.identify.replay import closed_loop_replay, pd_outputs  # noqa: E402
from ripjax.identify.report import posterior_toml  # noqa: E402
from ripjax.identify.segments import sample_time  # noqa: E402
from ripjax.identify.validate import prediction_errors, summarize_errors  # noqa: E402
from ripjax.params import params_from_dict, params_to_dict  # noqa: E402
from _results import OUT, committed_run, differences, write_results  # noqa: E402

FIELDS = ("J_p", "b_p", "c_p", "k_t", "b_a", "c_a", "delay")
POSTERIOR = OUT / "identify_qube2_posterior.toml"  # the all-logs fit's uncertainty (experiments/identify_robust.py)
START = "qube2-courseware"


def qube2_logs(d: Path):
    return [load_qube2_swingup(d / f"qube2_swingup_samir/SwingUpData{i}") for i in (1, 2, 3)]


def qube1_logs(d: Path):
    files = sorted(glob.glob(str(d / "qube1_balance_decar/controller_20230828/*.csv")))
    return [load_qube1_balance(f) for f in files]


def _fit_summary(r) -> dict:
    return dict(
        values=r.fit.values(), se=r.fit.standard_errors(), ci95={k: list(v) for k, v in r.fit.intervals().items()},
        corr=np.round(r.fit.corr, 3).tolist(), warnings=r.fit.warnings(), sigma=r.fit.sigma.tolist(),
        iterations=r.fit.n_iter, converged=r.fit.converged, segments=r.fit.n_segments, fit_s=r.seconds,
        params=params_to_dict(r.params), train=list(r.train), heldout=list(r.heldout),
        errors_start=r.errors_start, errors_fit=r.errors_fit,
    )  # fmt: skip


def run_qube2(d: Path, out_dir: Path = OUT) -> dict:
    logs = qube2_logs(d)
    start = ripjax.preset(START)
    folds = []
    for i in range(3):
        train = [lg for j, lg in enumerate(logs) if j != i]
        r = identify(train, start, fields=FIELDS, heldout=[logs[i]])
        folds.append(_fit_summary(r))
        print(f"qube2 fold {i}: held out {logs[i].source}, fit {r.seconds:.1f} s", flush=True)
    t0 = time.perf_counter()
    full = identify(logs, start, fields=FIELDS)
    wall = time.perf_counter() - t0
    out = _fit_summary(full)
    out["wall_s"] = wall
    out["posterior"] = POSTERIOR.name
    (out_dir / POSTERIOR.name).write_text(posterior_toml(full.fit))
    return dict(folds=folds, all_logs=out, start=START)


def run_qube1(d: Path) -> dict:
    logs = qube1_logs(d)
    u, _ = pd_outputs(logs[0])
    ctrl_err = float(np.max(np.abs(u - logs[0].voltage)))
    start = ripjax.preset(START)
    r = identify(logs[1:], start, fields=FIELDS, heldout=logs[:1])
    out = _fit_summary(r)
    out["controller_reproduces_log_V"] = ctrl_err
    out["replay"] = {}
    for name, p in (("start", start), ("fit", r.params)):
        rep = closed_loop_replay(p, logs[0], start=4.0)
        out["replay"][name] = dict(t_up=rep["t_up"], fell=rep["fell"], remaining=rep["remaining"])
    return out


def check_committed(d: Path, committed: dict) -> dict:
    """Re-evaluate the committed fits (no fitting) and compare with the committed numbers."""
    out = {}
    logs = qube2_logs(d)
    for i, fold in enumerate(committed["qube2"]["folds"]):
        p = params_from_dict(fold["params"])
        e = summarize_errors(prediction_errors(p, [logs[i]], sample_time(logs)))
        out[f"qube2 fold {i}"] = (e, fold["errors_fit"])
    q1 = qube1_logs(d)
    p = params_from_dict(committed["qube1"]["params"])
    out["qube1 replay"] = (closed_loop_replay(p, q1[0], start=4.0)["t_up"], committed["qube1"]["replay"]["fit"]["t_up"])
    return out


def _err_rows(e_s: dict, e_f: dict) -> list[str]:
    rows = []
    for h in e_f:
        s, f = e_s[h], e_f[h]
        rows.append(f"| {h} | {s['theta']['median']*1e3:.1f} → **{f['theta']['median']*1e3:.1f}** | "
                    f"{s['theta']['p90']*1e3:.1f} → **{f['theta']['p90']*1e3:.1f}** | "
                    f"{s['alpha']['median']*1e3:.1f} → **{f['alpha']['median']*1e3:.1f}** | "
                    f"{s['alpha']['p90']*1e3:.1f} → **{f['alpha']['p90']*1e3:.1f}** |")
    return rows


def _converged(fit: dict) -> str:
    """Whether a committed fit converged, as the tables say it."""
    return f"converged in {fit['iterations']} iterations" if fit["converged"] else (
        f"**not converged**: stopped at the {fit['iterations']}-iteration cap")


def table(r: dict) -> str:
    q2, q1 = r["qube2"], r["qube1"]
    hdr = ["| horizon | θ median [mrad] | θ p90 | α median [mrad] | α p90 |", "|---|---|---|---|---|"]
    lines = ["# Identification of the shared real rigs (`experiments/identify_qube.py`)", "",
             f"Start: the `{START}` preset. Fitted: {', '.join(f'`{f}`' for f in FIELDS)}. "
             "Errors are k-step prediction errors on a log **not fitted**: courseware → fit.", ""]
    lines += ["## QUBE-Servo 2, leave one log out", ""]
    for i, fold in enumerate(q2["folds"]):
        lines += [f"Held out `{fold['heldout'][0]}` (fitted on {', '.join(f'`{s}`' for s in fold['train'])}; "
                  f"{_converged(fold)}):", ""]
        lines += hdr + _err_rows(fold["errors_start"], fold["errors_fit"]) + [""]
    a = q2["all_logs"]
    lines += ["## QUBE-Servo 2, all three logs", "",
              "(The `qube2` preset is a fit of two units: [`identify_units.md`](identify_units.md); its posterior "
              "for the sweeps of `experiments/identify_robust.py` is this fit's.)", "",
              "| field | courseware | fitted | standard error | 95 % interval |", "|---|---|---|---|---|"]
    cw = ripjax.preset(START)
    for f in FIELDS:
        lo, hi = a["ci95"][f]
        lines.append(f"| `{f}` | {getattr(cw, f):.4g} | {a['values'][f]:.4g} | {a['se'][f]:.2g} | [{lo:.4g}, {hi:.4g}] |")
    lines += [""] + [f"- {w}" for w in a["warnings"]] + [
        "", f"{_converged(a)}. {a['segments']} segments of 100 ms; fit {a['fit_s']:.1f} s, whole identification {a['wall_s']:.1f} s "
        f"(3 × 10 s logs at 2 ms); noise scale σ = ({a['sigma'][0]*1e3:.2f}, {a['sigma'][1]*1e3:.2f}) mrad.", ""]
    lines += ["## QUBE-Servo (v1), DECAR balance logs", "",
              f"The documented controller reproduces the logged voltage to {q1['controller_reproduces_log_V']:.1e} V. "
              f"Fitted on {', '.join(f'`{s}`' for s in q1['train'])}; held out `{q1['heldout'][0]}`:", ""]
    lines += hdr + _err_rows(q1["errors_start"], q1["errors_fit"]) + [""]
    rs, rf = q1["replay"]["start"], q1["replay"]["fit"]
    lines += [f"Closed-loop replay of the held-out log from 4 s with its own controller (the real loop stays up "
              f"the remaining {rs['remaining']:.1f} s): courseware parameters stay within 30° of upright "
              f"**{rs['t_up']:.2f} s**, the fitted ones **{rf['t_up']:.2f} s**"
              f"{' (to the end of the log)' if not rf['fell'] else ''}.", ""]
    lines += ["Fitted values (v1):", ""] + [f"- `{f}` = {q1['values'][f]:.4g} ± {q1['se'][f]:.2g}" for f in FIELDS]
    lines += [""] + [f"- {w}" for w in q1["warnings"]]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="re-evaluate the committed fits and compare (writes nothing)")
    ap.add_argument("--out", type=Path, default=OUT, help="folder for the full run's outputs (default: docs/results)")
    ap.add_argument("--from-json", action="store_true", help="rewrite the markdown from the committed JSON (no fitting)")
    args = ap.parse_args(argv)
    if args.from_json:
        r = committed_run("identify_qube")
        (args.out / "identify_qube.md").write_text(table(r))
        return 0
    d = shared_realdata_dir()
    if d is None:
        print("no ../shared/realdata folder (or $RIPJAX_REALDATA): nothing to identify")
        return 0
    if args.quick:
        committed = json.loads((OUT / "identify_qube.json").read_text())
        differ = 0
        for k, (got, want) in check_committed(d, committed).items():
            diffs = differences(got, want, rtol=1e-6)  # as tests/test_identify.py checks it
            differ += bool(diffs)
            print(k, "reproduced" if not diffs else "DIFFERS: " + "; ".join(diffs[:5]))
        return 1 if differ else 0
    args.out.mkdir(parents=True, exist_ok=True)
    r = dict(qube2=run_qube2(d, args.out), qube1=run_qube1(d))
    write_results("identify_qube", r, table(r), args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
