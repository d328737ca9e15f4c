"""What the shared real-rig logs hold, read through ripjax.data (docs/identification_data.md).

For every log in ``../shared/realdata`` (or ``$RIPJAX_REALDATA``): samples, sample time,
duration, ``alpha[0]``, the ranges of theta and alpha, max |V|, and the time from which the
pendulum stays within 10 deg of upright for good; plus the velocity estimate's size (the
rms of ``estimate_velocity`` against the rms of the raw central difference, whose
quantization noise it removes). Writes ``docs/results/realdata_summary.{json,md}``;
``tests/test_data.py`` runs :func:`summarize` (skipped when the folder is absent).

    PYTHONPATH=. python experiments/realdata_summary.py [--quick --out DIR]

``--quick`` (what the test suite runs): the same summary, written under ``DIR`` and
compared with the committed numbers.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from ripjax.data import estimate_velocity, load_qube1_balance, load_qube2_swingup, shared_realdata_dir  # noqa: E402

UPRIGHT_TOL = np.deg2rad(10.0)


def upright_for_good(log) -> float | None:
    """First time after which |wrap(alpha - pi)| <= 10 deg to the end (None: never)."""
    err = np.abs((log.alpha - np.pi + np.pi) % (2 * np.pi) - np.pi)
    out = np.nonzero(err > UPRIGHT_TOL)[0]
    if out.size == 0:
        return float(log.t[0])
    k = int(out[-1]) + 1
    return float(log.t[k]) if k < log.n else None


def describe(log) -> dict:
    raw = np.gradient(log.alpha, log.t)
    est = estimate_velocity(log.t, log.alpha)
    return {
        "n": log.n,
        "dt_s": log.dt,
        "duration_s": log.duration,
        "alpha0_rad": float(log.alpha[0]),
        "theta_range_rad": [float(log.theta.min()), float(log.theta.max())],
        "alpha_range_rad": [float(log.alpha.min()), float(log.alpha.max())],
        "max_abs_voltage_V": float(np.abs(log.voltage).max()),
        "upright_for_good_from_s": upright_for_good(log),
        # |wrap(alpha - pi)| over the second half of the log
        "max_upright_error_second_half_deg": float(np.rad2deg(np.abs(log.alpha[log.n // 2:] % (2 * np.pi) - np.pi).max())),
        "rms_alpha_rate_raw_diff_minus_estimate": float(np.sqrt(np.mean((raw - est) ** 2))),
        "extra_columns": sorted(log.extra),
    }


def summarize(root: Path) -> dict:
    out = {}
    for k in (1, 2, 3):
        folder = root / "qube2_swingup_samir" / f"SwingUpData{k}"
        out[f"qube2_swingup_samir/{folder.name}"] = describe(load_qube2_swingup(folder))
    for f in sorted((root / "qube1_balance_decar" / "controller_20230828").glob("*.csv")):
        out[f"qube1_balance_decar/{f.stem}"] = describe(load_qube1_balance(f))
    return out


def table(results: dict) -> str:
    rows = ["| log | n | dt [ms] | alpha[0] [rad] | alpha range [rad] | max abs V [V] | within 10° of upright from [s] | max abs wrap(α − π), 2nd half [°] |",
            "|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        up = r["upright_for_good_from_s"]
        rows.append(
            f"| {name} | {r['n']} | {1e3 * r['dt_s']:.3f} | {r['alpha0_rad']:+.3f} | "
            f"{r['alpha_range_rad'][0]:+.2f} … {r['alpha_range_rad'][1]:+.2f} | {r['max_abs_voltage_V']:.2f} | "
            f"{'never' if up is None else f'{up:.3f}'} | {r['max_upright_error_second_half_deg']:.1f} |"
        )
    return "\n".join(rows) + "\n\n" + (
        "alpha is ripjax's (0 hanging, pi upright, alpha[0] in (-pi, pi]: the decar logs start upright on the -pi "
        "side); dt is the median sample time; rms of (raw central difference − estimate_velocity) of alpha [rad/s]: "
        + ", ".join(f"{r['rms_alpha_rate_raw_diff_minus_estimate']:.2f}" for r in results.values())
        + ".\n"
    )


def main(argv=None) -> int:
    from _results import add_quick_args, out_dir, report, write_results

    args = add_quick_args(argparse.ArgumentParser(description=__doc__.splitlines()[0])).parse_args(argv)
    out = out_dir(args)
    root = shared_realdata_dir()
    if root is None:
        print("../shared/realdata not found (set $RIPJAX_REALDATA)")
        return 1
    t0 = time.perf_counter()
    results = {"logs": summarize(root), "wall_s": time.perf_counter() - t0}
    text = "# The shared real-rig logs, read by ripjax.data\n\n" + table(results["logs"])
    write_results("realdata_summary", results, text, out)
    return report("realdata_summary", results) if args.quick else 0


if __name__ == "__main__":
    raise SystemExit(main())
