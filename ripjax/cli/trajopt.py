"""``ripjax trajopt [--preset NAME | --params FILE] --out DIR``: the minimum-time swing-up
(``docs/trajopt.md``): the least time in which a voltage within +-V_max brings the pendulum
from hanging at rest to upright at rest, by :mod:`ripjax.trajopt`, cross-checked by CasADi +
IPOPT (:mod:`ripjax.trajopt_casadi`; ``--no-crosscheck`` without it).

Writes ``DIR/result.json`` (``T``, ``switch_times``, ``solver``, ``converged``,
``crosscheck``) and ``DIR/trajectory.npz`` (``t`` (n+1,) [s], ``x`` (n+1, 4), ``V`` (n,) [V]
held on ``[t[k], t[k+1])``), which ``ripjax simulate --controller open-loop --input
file:DIR/trajectory.npz`` replays. Exit status 1 when the solver did not converge (the
files are written, flagged), 2 for a bad input.
"""

from __future__ import annotations

import math
import sys

from ._common import CliError, add_plant_args, float_in, int_at_least, plant, preset_name

OUTPUTS = ("result.json", "trajectory.npz")
MAX_N = 300  # voltage intervals at most (dense matrices of 5 n + 1 rows)
MAX_SUBSTEPS = 32
# |T_jax - T_casadi| <= CROSSCHECK_RTOL * T: docs/trajopt.md ("The cross-check")
CROSSCHECK_RTOL = 1e-3
CASADI_GUESSES = (1.5, 2.0, 1.25)  # IPOPT's T guesses, times the energy pump's time, tried in turn


def add_parser(subparsers):
    p = subparsers.add_parser("trajopt", help="minimum-time swing-up (direct multiple shooting), cross-checked by IPOPT")
    add_plant_args(p)
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (new or empty; see --overwrite)")
    p.add_argument("--theta-max", type=float_in("--theta-max", 0.0, 360.0, lo_open=True), default=None, metavar="DEG",
                   help="bound |theta| <= DEG on the arm at the nodes (e.g. 135, a rig's arm limit; default: free)")
    p.add_argument("--n", type=int_at_least("--n", 4), default=60, metavar="N",
                   help=f"voltage intervals (4..{MAX_N}, default 60)")
    p.add_argument("--substeps", type=int_at_least("--substeps", 1), default=4, metavar="M",
                   help=f"RK4 steps per interval (1..{MAX_SUBSTEPS}, default 4)")
    p.add_argument("--no-crosscheck", action="store_true", help="skip the CasADi + IPOPT cross-check")
    p.add_argument("--overwrite", action="store_true", help="replace the files of a trajopt run already in --out")
    p.add_argument("--json", action="store_true", help="print result.json on stdout")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    import json

    import numpy as np

    from ..io import OutputDir, atomic_savez, atomic_write_text
    from ..params import params_to_dict

    if args.n > MAX_N:
        raise CliError(f"--n must be an integer in [4, {MAX_N}], got {args.n}")
    if args.substeps > MAX_SUBSTEPS:
        raise CliError(f"--substeps must be an integer in [1, {MAX_SUBSTEPS}], got {args.substeps}")
    p = plant(args)
    if not args.no_crosscheck:
        from ..trajopt_casadi import casadi_available

        if not casadi_available():
            raise CliError("the cross-check needs casadi (pip install 'ripjax[trajopt]'); or pass --no-crosscheck")
    theta_max = None if args.theta_max is None else math.radians(args.theta_max)
    guard = OutputDir(args.out, "trajopt").claim(overwrite=args.overwrite)
    try:
        res = solve(p, n=args.n, substeps=args.substeps, theta_max=theta_max, crosscheck=not args.no_crosscheck)
        out = guard.path
        result = res["result"]
        result["preset"] = preset_name(args)
        result["params"] = params_to_dict(p)
        result["theta_max_deg"] = args.theta_max
        atomic_savez(out / "trajectory.npz", **res["arrays"], params=np.array(json.dumps(params_to_dict(p))),
                     **({"preset": np.array(preset_name(args))} if preset_name(args) else {}))  # fmt: skip
        atomic_write_text(out / "result.json", json.dumps(result, indent=1) + "\n")
    finally:
        guard.release()
    if args.json:
        print(json.dumps(result))
    else:
        _print_summary(result, out)
    if not result["converged"]:
        print("ripjax: warning: the solver did not converge (result.json says how far it got)", file=sys.stderr)
        return 1
    return 0


def solve(p, *, n: int, substeps: int, theta_max: float | None, crosscheck: bool) -> dict:
    """The solve and the cross-check of one plant: ``{"result": result.json's dict, "arrays":
    trajectory.npz's arrays}`` (the experiment script uses it too)."""
    import jax
    import numpy as np

    from ..trajopt import MinTimeConfig, min_time_swingup, switch_times

    cfg = MinTimeConfig(n=n, substeps=substeps, theta_max=theta_max)
    r = jax.tree_util.tree_map(np.asarray, min_time_swingup(p, cfg))
    T = float(r.T)
    sw = switch_times(r.t, r.V, float(p.V_max))
    result = {
        "T": T,
        "T_with_delay": T + float(p.delay),
        "delay": float(p.delay),
        "switch_times": sw["switch_times"],
        "first_sign": sw["first_sign"],
        "saturated_share": sw["saturated_share"],
        "converged": bool(r.converged),
        "alpha_target": float(r.alpha_target),
        "x_final": [float(v) for v in r.x[-1]],
        "solver": {"name": "ripjax.trajopt", "method": "multiple shooting, RK4; augmented Lagrangian + log barrier, "
                   "damped Newton", "n": n, "substeps": substeps, "converged": bool(r.converged),
                   "iterations": int(r.iterations), "violation": float(r.violation),
                   "stationarity": float(r.stationarity), "bound_kkt": float(r.bound_kkt),
                   "tol_constraint": cfg.tol_constraint, "tol_kkt": cfg.tol_kkt},  # fmt: skip
        "crosscheck": None,
    }
    if crosscheck:
        from ..trajopt_casadi import min_time_casadi

        for factor in CASADI_GUESSES:  # IPOPT's own guess (trajopt_casadi), at these times the pump's time
            c = min_time_casadi(p, n=n, sub=substeps, theta_max=theta_max, alpha_target=float(r.alpha_target),
                                T_guess=factor * float(r.T_guess) / 1.5)  # fmt: skip
            if c["converged"]:
                break
        c["T_guess"] = factor * float(r.T_guess) / 1.5
        diff = T - c["T"]
        result["crosscheck"] = {"solver": "casadi-ipopt", "method": f"Hermite-Simpson collocation, {substeps} segments "
                                "per interval", "T": c["T"], "difference": diff, "tolerance": CROSSCHECK_RTOL * T,
                                "agree": bool(abs(diff) <= CROSSCHECK_RTOL * T and c["converged"]),
                                "converged": c["converged"], "status": c["status"], "iterations": c["iterations"], "T_guess": c["T_guess"],
                                "switch_times": switch_times(c["t"], c["V"], float(p.V_max))["switch_times"]}  # fmt: skip
    arrays = {"t": np.asarray(r.t), "x": np.asarray(r.x), "V": np.asarray(r.V)}
    return {"result": result, "arrays": arrays, "raw": r}


def _print_summary(r: dict, out) -> None:
    s = r["solver"]
    print(f"minimum time T = {r['T']:.6f} s ({'converged' if r['converged'] else 'NOT converged'}: violation "
          f"{s['violation']:.2g}, stationarity {s['stationarity']:.2g}, {s['iterations']} iterations; n = {s['n']})")
    if r["delay"]:
        print(f"  with the plant's input delay: upright {r['T_with_delay']:.6f} s after the command starts")
    print("  switch times [s]: " + (", ".join(f"{v:.4f}" for v in r["switch_times"]) or "none")
          + f" (first arc {'+' if r['first_sign'] > 0 else '-'}V_max)")
    c = r["crosscheck"]
    if c is not None:
        print(f"  cross-check {c['solver']}: T = {c['T']:.6f} s, difference {c['difference']:+.2e} s "
              f"({'within' if c['agree'] else 'NOT within'} {c['tolerance']:.2e} s; IPOPT: {c['status']})")
    print(f"wrote {out}/result.json, trajectory.npz")
