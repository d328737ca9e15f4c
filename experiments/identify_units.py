"""Unit-to-unit variation of the QUBE-Servo 2: each unit's fit, one joint fit, and whether
one parameter set predicts both units.

Data (``../shared/realdata``, read at run time): two QUBE-Servo 2 units,

- the **open-loop unit** (``qube2_prbs_proffit_train``: random +-7 V, 8 ms, LabVIEW over
  USB): fitted on trajectories 0-79, scored on 80-99, which no fit sees;
- the **swing-up unit** (``qube2_swingup_samir``: three 10 s closed-loop swing-ups, 2 ms):
  scored on its three logs, which the fits that include it have seen (so its scores are
  in-sample, as they are for the ``qube2`` preset, fitted on the same three logs).

Fits (all from ``qube2-courseware``, fields :data:`ripjax.identify.DEFAULT_FIT`):

1. each unit alone (:func:`ripjax.identify.identify`);
2. both units at once (:func:`ripjax.identify.identify_joint`): one set of physical fields
   shared by the units, each unit with its own input delay (a property of its loop) and
   its own arm spring ``k_s`` (:data:`OWN`); and, for comparison, the same with the spring
   shared too (``own = ("delay",)``, the full run only).

Scores (lower is better, 1 = as good as the reference): on the open-loop unit, the mean of
the ratios of the median k-step errors (theta at 48 ms, alpha at 96 ms) to the course-ware
values' (the identification issue's measure); on the swing-up unit, the mean of the ratios
of the four medians (theta, alpha at 50 and 100 ms) to those of the ``qube2`` preset before
issue 28 (:func:`reference_params`: the old solver's fit of those three logs).

3. **the preset fit**: both units, weighted (the open-loop unit's 80 trajectories hold
   eleven times the swing-up unit's segments and would decide every shared field alone),
   the fields of 1. plus the arm's Coulomb friction ``c_a``, every field shared but the
   delay: one plant for the rig type. The swing-up unit's weight is chosen from
   :data:`WEIGHTS` as the one whose fit has the smallest worse score of the two units
   (converged fits only); its plant with the swing-up unit's loop delay is the ``qube2``
   preset (:data:`ripjax.params.QUBE2_IDENTIFIED`; the test checks they agree), and what
   that fit leaves uncertain about it is ``docs/results/identify_units_qube2_posterior.toml``
   (``ripjax sweep --dist``: a joint normal over its fields off their bounds).

The unit-to-unit table sets each field's value on the two units side by side with their
95 % intervals; the ``qube2-units`` distribution preset (:func:`dist_toml`, written into
the results and carried by :mod:`ripjax.distributions`: the test checks they agree) draws
each field between the two units' intervals. ``--from-json`` rewrites the preset text and
the markdown from the committed JSON (no fitting).

Outputs: ``docs/results/identify_units.{json,md}`` and the posterior above. Run: ``python
experiments/identify_units.py`` (three fits: about 2 minutes on 2 cores); ``--quick``
(6 + 1 logs, a few iterations, nothing written) is what the test suite runs.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ripjax.parallel import set_host_device_count  # noqa: E402

set_host_device_count()  # before JAX starts: the fits' segments run on every core

import numpy as np  # noqa: E402

import ripjax  # noqa: E402
import ripjax.params  # noqa: E402
from ripjax.params import params_from_dict, params_to_dict  # noqa: E402
from ripjax.identify import DEFAULT_FIT, FitConfig, identify, identify_joint  # noqa: E402
from ripjax.identify.report import posterior_toml  # noqa: E402
from ripjax.identify.segments import sample_time  # noqa: E402
from ripjax.identify.validate import prediction_errors, summarize_errors  # noqa: E402
from _results import OUT, committed_run, write_results  # noqa: E402
from identify_ladder import prbs_logs, realdata_with_prbs  # noqa: E402
from identify_qube import qube2_logs  # noqa: E402

START = "qube2-courseware"
# the swing-up unit's reference: the qube2 preset before issue 28 (the fit of its three logs
# by the solver before issue 28, as docs/results/identify_qube.json held it until then)
REFERENCE = "qube2 before issue 28"
REFERENCE_VALUES = {"J_p": 1.418e-05, "b_p": 2.564e-05, "c_p": 0.0, "k_t": 0.03608, "b_a": 3.321e-04,
                    "c_a": 5.998e-04, "delay": 2e-3}


def reference_params():
    """The ``qube2`` preset before issue 28: :data:`REFERENCE_VALUES` on the course-ware values."""
    return ripjax.preset(START)._replace(**REFERENCE_VALUES)


OWN = ("delay", "k_s")
UNITS = ("openloop", "swingup")
DIST_FIELDS = tuple(f for f in DEFAULT_FIT if f != "delay")
PRESET_FIELDS = DEFAULT_FIT[:4] + ("c_a",) + DEFAULT_FIT[4:]
# the swing-up unit's weight in the preset fit (the open-loop unit's: 1). 1.5 was in the scan
# until 2026-12-24: its fit did not converge in 800 iterations (and its worse score, 1.05 on
# the swing-up unit, was above 1.75's 0.95, so it could not have been chosen); a committed fit
# must converge, so it is out (the other entries are unchanged: each weight's fit is its own)
WEIGHTS = (1.75, 2.0)
PRESET_CFG = FitConfig(max_iter=200)  # the weighted fits need more iterations per round than the default 60
# the engine simulates an input delay of at most one controller sample (2 ms on qube2)
DELAY_RANGE = (0.0, 2e-3)
POSTERIOR = OUT / "identify_units_qube2_posterior.toml"  # the preset fit's uncertainty (the swing-up unit's view)


def _medians(p, logs) -> list[float]:
    e = summarize_errors(prediction_errors(p, logs, sample_time(logs)))
    return [e[h][c]["median"] for h in ("50 ms", "100 ms") for c in ("theta", "alpha")]


def scores(p, held_open, swing, ref_open, ref_swing) -> dict:
    """The two units' scores of ``p`` (module docstring) and the medians behind them [rad]."""
    mo, ms = _medians(p, held_open), _medians(p, swing)
    return dict(openloop=0.5 * (mo[0] / ref_open[0] + mo[3] / ref_open[3]),
                swingup=float(np.mean(np.array(ms) / np.array(ref_swing))), medians_openloop=mo, medians_swingup=ms)


def _fit_dict(f, seconds) -> dict:
    return dict(values=f.values(), se=f.standard_errors(), ci95={k: list(v) for k, v in f.intervals().items()},
                converged=bool(f.converged), stopped=f.reason, iterations=int(f.n_iter), at_bound=f.at_bound(),
                segments=int(f.n_segments), fit_s=seconds)


def identified(fit: dict, f: str) -> bool:
    """Whether ``fit`` pins field ``f`` down: off its bounds, relative standard error < 50 %
    (the threshold of :meth:`ripjax.identify.FitResult.warnings`)."""
    v, se = fit["values"][f], fit["se"][f]
    return not fit["at_bound"][f] and v != 0 and abs(se / v) < 0.5


def dist_toml(units: dict, fields=DIST_FIELDS) -> str:
    """The ``qube2-units`` distribution: every field of ``fields`` drawn between the two
    units' fits, from the lowest to the highest end of their 95 % intervals, where a unit's
    fit does not identify the field (:func:`identified`: on a bound, or no better than
    +-50 %) its value alone (that interval says nothing); log-uniform where both ends are
    positive, uniform otherwise. Values to 3 significant digits."""
    lines = ["# Unit-to-unit spread of the QUBE-Servo 2 (experiments/identify_units.py,",
             "# docs/results/identify_units.md): each field between the 95 % intervals of two units'",
             "# fits (an open-loop unit and a swing-up unit; a field a unit's logs do not identify:",
             "# its value), the input delay uniform up to one 2 ms controller sample (the longest",
             "# the engine simulates). Two units only: a spread measured on two samples, not a population's.",
             "[plant]"]
    for f in fields:
        ends = [units[u]["ci95"][f] if identified(units[u], f) else [units[u]["values"][f]] * 2 for u in UNITS]
        lo, hi = max(min(e[0] for e in ends), 0.0), max(e[1] for e in ends)
        lo, hi = float(f"{lo:.3g}"), float(f"{hi:.3g}")
        kind = "loguniform" if lo > 0 else "uniform"
        lines.append(f'{f} = {{ dist = "{kind}", low = {lo:g}, high = {hi:g} }}')
    lines.append(f'delay = {{ dist = "uniform", low = {DELAY_RANGE[0]:g}, high = {DELAY_RANGE[1]:g} }}')
    return "\n".join(lines) + "\n"


def run(d: Path, *, quick: bool = False) -> dict:
    logs = prbs_logs(d)
    train_open, held_open = (logs[:6], logs[80:83]) if quick else (logs[:80], logs[80:100])
    swing = qube2_logs(d)
    swing_fit = [swing[0].segment(0, 1500)] if quick else swing
    start = ripjax.preset(START)
    cfg = FitConfig(max_iter=8, rounds=1) if quick else FitConfig()
    ref_open, ref_swing = _medians(start, held_open), _medians(reference_params(), swing)
    units = {}
    fitted = {}
    for name, train in zip(UNITS, (train_open, swing_fit)):
        t0 = time.perf_counter()
        r = identify(train, start, cfg=cfg)
        units[name] = _fit_dict(r.fit, time.perf_counter() - t0)
        fitted[name] = r.params
        print(f"{name} unit alone: converged {r.fit.converged} ({r.fit.n_iter} iterations)", flush=True)
    t0 = time.perf_counter()
    j = identify_joint([train_open, swing_fit], start, labels=UNITS, own=OWN, cfg=cfg)
    joint = _fit_dict(j.fit, time.perf_counter() - t0)
    print(f"joint: converged {j.fit.converged} ({j.fit.n_iter} iterations)", flush=True)
    shared_spring = None
    if not quick:
        t0 = time.perf_counter()
        j1 = identify_joint([train_open, swing_fit], start, labels=UNITS, own=("delay",), cfg=cfg)
        shared_spring = _fit_dict(j1.fit, time.perf_counter() - t0)
    cands = {"qube2-courseware": start, REFERENCE: reference_params()}
    for name in UNITS:
        cands[f"{name} unit alone"] = fitted[name]
    for name, p in zip(UNITS, j.params):
        cands[f"joint, the {name} unit's own fields"] = p
    if not quick:
        for name, p in zip(UNITS, j1.params):
            cands[f"joint with a shared spring, the {name} unit's delay"] = p
    ks = [p.k_s for p in j.params]
    cands["joint, k_s geometric mean of the units'"] = j.shared._replace(k_s=float(math.sqrt(ks[0] * ks[1])),
                                                                           delay=min(j.params[1].delay, DELAY_RANGE[1]))
    table = {k: scores(p, held_open, swing, ref_open, ref_swing) for k, p in cands.items()}
    preset = None
    if not quick:
        scan, fits = [], {}
        for w in WEIGHTS:
            t0 = time.perf_counter()
            jw = identify_joint([train_open, swing_fit], start, labels=UNITS, fields=PRESET_FIELDS, own=("delay",),
                                weights=[1.0, w], cfg=PRESET_CFG)  # fmt: skip
            sc = scores(jw.params[1], held_open, swing, ref_open, ref_swing)
            fits[w] = jw
            scan.append(dict(weight=w, fit=_fit_dict(jw.fit, time.perf_counter() - t0), params=params_to_dict(jw.params[1]),
                             **{k: sc[k] for k in ("openloop", "swingup")}))  # fmt: skip
            print(f"preset fit, weight {w}: converged {jw.fit.converged}, scores {sc['openloop']:.3f} / "
                  f"{sc['swingup']:.3f}", flush=True)
        ok = [x for x in scan if x["fit"]["converged"]]
        best = min(ok, key=lambda x: max(x["openloop"], x["swingup"])) if ok else None
        preset = dict(fields=list(PRESET_FIELDS), weights=list(WEIGHTS), scan=scan,
                      chosen=None if best is None else best["weight"],
                      values=None if best is None else {f: best["params"][f] for f in PRESET_FIELDS},
                      posterior_toml=None if best is None else posterior_toml(fits[best["weight"]].group_fit("swingup")))
        if best is not None:
            cands["the preset fit (weighted joint, the swing-up unit's loop)"] = params_from_dict(best["params"])
            table["the preset fit (weighted joint, the swing-up unit's loop)"] = {
                **scores(params_from_dict(best["params"]), held_open, swing, ref_open, ref_swing)}
    both = [k for k, s in table.items() if s["openloop"] <= 1.0 and s["swingup"] <= 1.0]
    return dict(start=START, quick=quick, own=list(OWN), train_openloop=[lg.source for lg in train_open],
                heldout_openloop=[lg.source for lg in held_open], swingup=[lg.source for lg in swing_fit],
                units=units, joint=joint, joint_shared_spring=shared_spring, preset_fit=preset, scores=table, serves_both=both, dist_toml=dist_toml(units))


def markdown(r: dict) -> str:
    u, j = r["units"], r["joint"]
    lines = ["# Unit-to-unit variation of the QUBE-Servo 2 (`experiments/identify_units.py`)", "",
             f"Two units, fitted from `{r['start']}` on the default fields: the open-loop unit "
             f"(`qube2_prbs_proffit_train`, {len(r['train_openloop'])} trajectories fitted, "
             f"{len(r['heldout_openloop'])} held out) and the swing-up unit (`qube2_swingup_samir`, "
             f"{len(r['swingup'])} closed-loop logs). Joint fit: the physical fields shared, each unit with its own "
             f"{', '.join(f'`{f}`' for f in r['own'])}.", "",
             "| field | open-loop unit | 95 % | swing-up unit | 95 % | swing-up / open-loop | joint (shared) |",
             "|---|---|---|---|---|---|---|"]
    for f in u["openloop"]["values"]:
        a, b = u["openloop"]["values"][f], u["swingup"]["values"][f]
        ca, cb = u["openloop"]["ci95"][f], u["swingup"]["ci95"][f]
        jv = j["values"].get(f)
        jtxt = f"{jv:.4g}" if jv is not None else " / ".join(f"{j['values'][f + '@' + x]:.4g}" for x in UNITS) + " (own)"
        bound = lambda n: " (bound)" if u[n]["at_bound"][f] else ""  # noqa: E731
        ratio = f"{b / a:.2f}" if a else "—"
        lines.append(f"| `{f}` | {a:.4g}{bound('openloop')} | [{ca[0]:.3g}, {ca[1]:.3g}] | {b:.4g}{bound('swingup')} | "
                     f"[{cb[0]:.3g}, {cb[1]:.3g}] | {ratio} | {jtxt} |")
    conv = lambda x: "converged" if x["converged"] else f"**not converged** ({x['stopped']})"  # noqa: E731
    lines += ["", f"Open-loop unit alone: {conv(u['openloop'])}, {u['openloop']['iterations']} iterations; swing-up "
              f"unit alone: {conv(u['swingup'])}, {u['swingup']['iterations']} iterations; joint: {conv(j)}, "
              f"{j['iterations']} iterations" + (f"; joint with a shared spring: {conv(r['joint_shared_spring'])}, "
              f"{r['joint_shared_spring']['iterations']} iterations" if r.get("joint_shared_spring") else "") + ".", "",
              "Which parameter set predicts both units? Scores (1 = as good as the reference; open-loop: the "
              "course-ware values on the held-out trajectories, θ 48 ms and α 96 ms; swing-up: the `qube2` preset before "
              "issue 28 on its own training logs, θ and α at 50 and 100 ms):", "",
              "| parameters | open-loop unit (held out) | swing-up unit (in-sample) |", "|---|---|---|"]
    for k, s in r["scores"].items():
        lines.append(f"| {k} | {s['openloop']:.3f} | {s['swingup']:.3f} |")
    pf = r.get("preset_fit")
    if pf:
        lines += ["", "The preset fit: both units, the swing-up unit weighted, fields "
                  + ", ".join(f"`{f}`" for f in pf["fields"]) + " (all shared but the delay); the weight with the smallest "
                  "worse score (converged fits only):", "",
                  "| swing-up weight | converged (iterations) | open-loop unit | swing-up unit |", "|---|---|---|---|"]
        for x in pf["scan"]:
            mark = " **(chosen)**" if x["weight"] == pf["chosen"] else ""
            lines.append(f"| {x['weight']:g}{mark} | {'yes' if x['fit']['converged'] else 'NO'} ({x['fit']['iterations']}) | "
                         f"{x['openloop']:.3f} | {x['swingup']:.3f} |")
        if pf["values"]:
            lines += ["", "Its values, the `qube2` preset (the swing-up unit's loop delay):", "",
                      "| field | value |", "|---|---|"] + [f"| `{f}` | {v:.4g} |" for f, v in pf["values"].items()]
    lines += ["", ("Parameter sets at most 1 on both: " + ", ".join(r["serves_both"]) + ".") if r["serves_both"] else
              "**No parameter set scores at most 1 on both units**: the units differ beyond what one model of the "
              "rig type predicts as well as each unit's own fit (see `docs/identification.md`).", "",
              "The `qube2-units` distribution preset (`--dist-preset qube2-units`), from the intervals above:", "",
              "```toml", r["dist_toml"].rstrip(), "```", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="6 + 1 logs, a few iterations, results not written")
    ap.add_argument("--out", type=Path, default=OUT, help="folder for the full run's outputs (default: docs/results)")
    ap.add_argument("--from-json", action="store_true", help="rewrite the preset text and the markdown from the committed JSON")
    args = ap.parse_args(argv)
    if args.from_json:
        r = committed_run("identify_units")
        r["dist_toml"] = dist_toml(r["units"])
        write_results("identify_units", r, markdown(r), args.out)
        return 0
    d = realdata_with_prbs()
    if d is None or not (d / "qube2_swingup_samir").is_dir():
        return 2
    r = run(d, quick=args.quick)
    if args.quick:
        print(markdown(r))
    else:
        write_results("identify_units", r, markdown(r), args.out)
        if r["preset_fit"] and r["preset_fit"]["posterior_toml"]:
            (args.out / POSTERIOR.name).write_text(r["preset_fit"]["posterior_toml"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
