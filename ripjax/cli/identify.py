"""``ripjax identify --data LOG [LOG ...] [--preset NAME | --params FILE] [--fit FIELDS] --out DIR``:
fit plant fields to a rig's logs and report how well the fit predicts a log it was not
fitted to (``docs/identification.md``).

Writes ``DIR/params.json`` (the fitted plant: ``--params`` of every command),
``DIR/report.json``, ``DIR/report.md``, ``DIR/posterior.toml`` (the uncertainty, for
``ripjax sweep --dist``) and ``DIR/heldout.png`` / ``DIR/heldout.csv``; ``--rerun FILE.rrd`` records the held-out
log against the predictions; ``--residual H`` also trains a learned residual on the fit
and writes the gray-box plant, ``DIR/graybox.json`` (``--params`` of simulate, sweep and
tune; not of export). A CSV with the header ``t,theta,alpha,voltage`` in SI units
and ripjax's convention (alpha = 0 hanging) needs no other option.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

from ._common import CliError, add_plant_args, add_recording_args, float_in, int_at_least, int_in, plant, recording_path


OUTPUTS = ("params.json", "report.json", "report.md", "posterior.toml", "heldout.png", "heldout.csv", "graybox.json")
RIGS = ("qube2-samir", "qube1-decar")


def add_parser(subparsers):
    p = subparsers.add_parser("identify", help="fit the plant to a rig's logs; validate on held-out logs")
    p.add_argument("--data", nargs="+", required=True, metavar="LOG",
                   help="log files (CSV, NPZ, Parquet, .mat) or, with --rig, the shared sets' files/folders")
    p.add_argument("--heldout", nargs="+", default=None, metavar="LOG",
                   help="logs to validate on, not fitted (default: the last --data log, or the last 30 %% of one log)")
    p.add_argument("--holdout", type=int_at_least("--holdout", 0), default=None, metavar="N",
                   help="hold out the last N --data logs (0: validate on the fitted data)")
    add_plant_args(p)
    p.add_argument("--fit", default=None, metavar="FIELDS",
                   help="comma-separated plant fields to fit (default J_p,b_p,k_t,b_a,k_s,J_a,delay: docs/identification.md)")
    p.add_argument("--bounds", default=None, metavar="F=LO:HI,...", help="bounds of fitted fields")
    p.add_argument("--starts", type=int_at_least("--starts", 1), default=1, metavar="N",
                   help="fit from N spread starts (seeded) and report how many reach the best cost (default 1)")
    p.add_argument("--seed", type=int_at_least("--seed", 0), default=0, metavar="S", help="seed of the spread starts")
    p.add_argument("--horizon", type=float_in("--horizon", 0.0, 2.0, lo_open=True), default=0.1, metavar="S",
                   help="segment length [s] (default 0.1)")
    p.add_argument("--residual", type=int_in("--residual", 1, 256), default=None, metavar="H",
                   help="also train a learned residual (an MLP of H hidden units) on the fit: the gray-box plant, "
                        "DIR/graybox.json (simulate/sweep/tune; not exportable); docs/identification.md")
    p.add_argument("--residual-steps", type=int_at_least("--residual-steps", 1), default=1500, metavar="N",
                   help="Adam steps of the residual's training (default 1500)")
    g = p.add_argument_group("log conventions (see docs/identification_data.md)")
    g.add_argument("--rig", choices=RIGS, default=None, help="read the shared real-rig sets with their own mapping")
    g.add_argument("--columns", default=None, metavar="NAME=COL,...", help="map t, theta, alpha, voltage to columns")
    g.add_argument("--angle-unit", choices=("rad", "deg"), default="rad")
    g.add_argument("--alpha-zero", choices=("down", "up"), default="down", help="where the log's alpha is 0")
    for s in ("theta", "alpha", "voltage"):
        g.add_argument(f"--sign-{s}", type=int, choices=(-1, 1), default=1, help=f"multiply the log's {s} by this")
    g.add_argument("--dt", type=float_in("--dt", 0.0, 1.0, lo_open=True), default=None, metavar="S",
                   help="sample time [s] when the log has no time column")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--overwrite", action="store_true", help="replace the results of an earlier identify in --out")
    add_recording_args(p)
    p.set_defaults(func=run)
    return p


def _load(paths, args):
    from ..data import load_log, load_qube1_balance, load_qube2_swingup

    logs = []
    for path in paths:
        if args.rig == "qube2-samir":
            logs.append(load_qube2_swingup(path))
        elif args.rig == "qube1-decar":
            logs.append(load_qube1_balance(path))
        else:
            cols = None
            if args.columns:
                try:
                    cols = dict(kv.split("=", 1) for kv in args.columns.split(","))
                except ValueError:
                    raise CliError(f"--columns: expected NAME=COLUMN,..., got {args.columns!r}") from None
            logs.append(load_log(path, columns=cols, angle_unit=args.angle_unit, alpha_zero=args.alpha_zero,
                                 sign_theta=args.sign_theta, sign_alpha=args.sign_alpha,
                                 sign_voltage=args.sign_voltage, dt=args.dt))
    return logs


def _check_out(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise CliError(f"--out: {str(out)!r} exists and is not a folder")
    if out.is_dir():
        present = [f for f in os.listdir(out) if not f.startswith(".")]
        ours = set(OUTPUTS) | {"identify.rrd"}
        if present and not overwrite:
            what = "the results of an earlier identify" if set(present) <= ours else "other files"
            raise CliError(f"--out: {str(out)!r} holds {what}; choose another folder or pass --overwrite")
        if present and not set(present) <= ours:
            raise CliError(f"--out: {str(out)!r} holds files that identify did not write; choose another folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise CliError(f"--out: cannot write to {str(out)!r}: {e.strerror}") from None


def _write_atomic(path: Path, data: bytes | str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data if isinstance(data, bytes) else data.encode())
    os.replace(tmp, path)


def run(args) -> int:
    import json
    import warnings

    from ..parallel import set_host_device_count

    with warnings.catch_warnings():  # too late where JAX already runs in this process (tests): keep its devices
        warnings.simplefilter("ignore")
        set_host_device_count()

    from ..identify import FitConfig, identify, split_logs
    from ..identify.report import heldout_csv, posterior_toml, prediction_windows, report_dict, report_markdown
    from ..params import params_to_dict

    t_start = time.perf_counter()
    out = Path(args.out)
    rrd = recording_path(args)
    _check_out(out, args.overwrite)
    start = plant(args)
    logs = _load(args.data, args)
    if args.heldout:
        if args.holdout:
            raise CliError("give --heldout LOGS or --holdout N, not both")
        same = sorted({str(Path(a)) for a in args.heldout if Path(a).resolve() in {Path(d).resolve() for d in args.data}})
        if same:
            raise CliError(f"--heldout {same[0]}: also given as --data; a held-out log must not be fitted")
        train, held = logs, _load(args.heldout, args)
    else:
        train, held = split_logs(logs, holdout=args.holdout)
    ident = identify(train, start, fields=args.fit, bounds=args.bounds, heldout=held,
                     cfg=FitConfig(horizon=args.horizon), starts=args.starts, seed=args.seed)
    rep = report_dict(ident, command="ripjax " + " ".join(sys.argv[1:]) if sys.argv else "")
    gray = None
    if args.residual is not None:
        from ..identify.graybox import ResidualConfig, fit_residual
        from ..identify.report import graybox_dict
        from ..identify.validate import prediction_errors, summarize_errors

        rcfg = ResidualConfig(hidden=args.residual, steps=args.residual_steps, seed=args.seed)
        rf = fit_residual(train, ident.params, rcfg,
                          progress=lambda i, c, v: print(f"  residual step {i}: cost {c:.4g}, validation {v:.4g}", flush=True))
        gray = rf.params
        errs = summarize_errors(prediction_errors(gray, held or train, ident.fit.ts, n_sub=ident.fit.n_sub))
        rep["graybox"] = graybox_dict(rf, errs, rcfg)
    rep["seconds_total"] = time.perf_counter() - t_start
    _write_atomic(out / "params.json", json.dumps(params_to_dict(ident.params), indent=1) + "\n")
    if gray is not None:
        _write_atomic(out / "graybox.json", json.dumps(params_to_dict(gray), indent=1) + "\n")
    _write_atomic(out / "posterior.toml", posterior_toml(ident.fit))
    _write_atomic(out / "report.json", json.dumps(rep, indent=1) + "\n")
    _write_atomic(out / "report.md", report_markdown(rep))
    ev = held[0] if held else train[0]
    preds = {}
    for label, p in (("start", start), ("fit", ident.params)):
        t, y, tw, yw = prediction_windows(p, ev, ident.fit.ts)
        preds[label] = (tw, yw)
    from ..viz.figures import prediction_overlay

    prediction_overlay(out / "heldout.png", t, y, preds, title=f"{ev.source}: 100 ms predictions")
    _write_atomic(out / "heldout.csv", heldout_csv(t, y, preds))
    if rrd is not None:
        from ..data import estimate_velocity
        from ..viz.recording import record_identification

        rates = (estimate_velocity(ev.t, ev.theta), estimate_velocity(ev.t, ev.alpha))
        record_identification(rrd, ev, ident.params, preds, rates=rates, spawn=args.spawn)
    _print_summary(rep, out)
    return 0


def _print_summary(rep: dict, out: Path) -> None:
    f = rep["fit"]
    print(f"identified {', '.join(f['fields'])} on {len(rep['data']['train'])} log(s) "
          f"({f['segments']} segments, {f['iterations']} iterations, fit {f['fit_s']:.1f} s)")
    for k in f["fields"]:
        print(f"  {k:8s} {f['start'][k]:11.4g} -> {f['values'][k]:11.4g} +- {f['se'][k]:.2g}")
    for w in f["warnings"]:
        print(f"  warning: {w}")
    es, ef = rep["prediction_errors"]["start"], rep["prediction_errors"]["fit"]
    print(f"prediction errors on the {rep['prediction_errors']['evaluated_on']} logs, median [mrad] start -> fit:")
    for h in ef:
        print(f"  {h:>7s}: theta {es[h]['theta']['median']*1e3:7.2f} -> {ef[h]['theta']['median']*1e3:7.2f}"
              f"   alpha {es[h]['alpha']['median']*1e3:7.2f} -> {ef[h]['alpha']['median']*1e3:7.2f}")
    print(f"{'converged' if f['converged'] else 'NOT converged'}: {f['stopped']}")
    g = rep.get("graybox")
    if g:
        eg = g["errors"]
        print(f"gray-box (a residual of {g['hidden']} units, {'kept at step %d' % g['best_step'] if g['kept'] else 'none kept'}),"
              " median [mrad] fit -> gray-box:")
        for h in eg:
            print(f"  {h:>7s}: theta {ef[h]['theta']['median']*1e3:7.2f} -> {eg[h]['theta']['median']*1e3:7.2f}"
                  f"   alpha {ef[h]['alpha']['median']*1e3:7.2f} -> {eg[h]['alpha']['median']*1e3:7.2f}")
    print(f"wrote {out}/params.json, report.json, report.md, posterior.toml, heldout.png, heldout.csv"
          + (", graybox.json" if g else ""))
