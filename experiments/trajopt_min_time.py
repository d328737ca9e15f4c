"""Minimum-time swing-up on ``qube2`` and ``rotpen``, cross-checked, against the energy swing-up.

Per preset: ``ripjax trajopt``'s solve (``ripjax.cli.trajopt.solve``: :mod:`ripjax.trajopt`
at ``n = 60`` intervals, 4 RK4 substeps, arm free, and the CasADi + IPOPT cross-check of
:mod:`ripjax.trajopt_casadi`); the replay of the voltage table by ``ripjax simulate
--controller open-loop --input file:...`` (``engine.rollout`` at dt = 1 ms, open-loop
sample ``delay_ctrl_every``) to ``T + delay`` rounded up to the sample, and how far from
upright it ends; the energy swing-up ``energy+lqg`` as ``ripjax simulate --controller
energy+lqg --preset P --json`` runs it (5 s at 1 ms from ``x0 = (0, 0, 0.05, 0)``): its
``swingup_time`` (the stabilizer engaged for good, within 30 deg of upright) and
``t_last_out`` (the last time it was outside the 4 deg band: upright for good).

Outputs: ``docs/results/trajopt_min_time.{json,md}`` and ``trajopt_min_time.png``
(theta, alpha, V against t for both presets). Run: ``python experiments/trajopt_min_time.py``
(about a minute on 2 cores). ``--quick --out DIR``: ``rotpen`` only, the same settings,
compared with the committed numbers (what the test suite runs).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import ripjax  # noqa: E402
from ripjax.cli.trajopt import solve  # noqa: E402
from ripjax.closed_loop import build  # noqa: E402
from ripjax.controllers import open_loop  # noqa: E402
from ripjax.engine import RolloutConfig, delay_ctrl_every, rollout  # noqa: E402
from _results import add_quick_args, out_dir, report, write_results  # noqa: E402

PRESETS = ("qube2", "rotpen")
N, SUBSTEPS = 60, 4
DT = 1e-3
SWINGUP_X0 = [0.0, 0.0, 0.05, 0.0]  # ripjax simulate's default start of a swing-up
REPLAY_TOL_DEG = 5.0  # |alpha - pi| at T + delay after the open-loop replay at 1 ms (docs/trajopt.md)


def energy_swingup(p, preset: str) -> dict:
    cl = build("energy+lqg", p, preset_name=preset)
    res = rollout(p, cl.controller, cl.gains, jnp.asarray(SWINGUP_X0, jnp.float64), cl.rollout_config(duration=5.0, dt=DT))
    m = res.metrics
    return {"swingup_time": float(m.swingup_time), "t_last_out": float(m.t_last_out), "success": bool(m.success)}


def replay(p, arrays: dict, T: float) -> dict:
    """The open-loop replay as ``ripjax simulate --input file:`` runs it, ended at ``T + delay``."""
    k = delay_ctrl_every(p, DT)
    ctrl_dt = k * DT
    duration = math.ceil((T + float(p.delay)) / ctrl_dt - 1e-9) * ctrl_dt
    gains = {"t": arrays["t"], "V": np.append(arrays["V"], 0.0)}
    res = rollout(p, open_loop("file"), gains, jnp.zeros(4), RolloutConfig(duration=duration, dt=DT, ctrl_every=k))
    x = np.asarray(res.x_final)
    return {"duration": duration, "x_final": [float(v) for v in x],
            "alpha_error_deg": float(np.degrees(abs(x[2] - np.pi * np.sign(x[2] or 1.0))))}  # fmt: skip


def run(presets=PRESETS) -> tuple[dict, dict]:
    out, traj = {}, {}
    for name in presets:
        p = ripjax.preset(name)
        t0 = time.perf_counter()
        s = solve(p, n=N, substeps=SUBSTEPS, theta_max=None, crosscheck=True)
        r = s["result"]
        wall = time.perf_counter() - t0
        e = energy_swingup(p, name)
        out[name] = {"T": r["T"], "T_with_delay": r["T_with_delay"], "delay": r["delay"], "converged": r["converged"],
                     "switch_times": r["switch_times"], "first_sign": r["first_sign"],
                     "solver": {k: r["solver"][k] for k in ("iterations", "violation", "stationarity", "bound_kkt")},
                     "crosscheck": {k: r["crosscheck"][k] for k in ("T", "difference", "tolerance", "agree", "status",
                                                                    "switch_times")},
                     "replay": replay(p, s["arrays"], r["T"]), "energy_swingup": e,
                     "below_energy_swingup_time": r["T_with_delay"] < e["swingup_time"],
                     "below_energy_settled_time": r["T_with_delay"] < e["t_last_out"], "wall_s": wall}  # fmt: skip
        traj[name] = s["arrays"]
    return {"n": N, "substeps": SUBSTEPS, "presets": out}, traj


def table(r: dict) -> str:
    lines = ["# Minimum-time swing-up (`experiments/trajopt_min_time.py`)", "",
             f"`ripjax trajopt` at n = {r['n']} intervals, {r['substeps']} RK4 substeps each, arm free; cross-check "
             "CasADi + IPOPT (Hermite-Simpson, same intervals); energy swing-up `energy+lqg` as `ripjax simulate "
             "--controller energy+lqg --preset P --json` (from alpha = 0.05 rad).", "",
             "| preset | T [s] | T + delay [s] | IPOPT T [s] | difference [s] | switch times [s] | replay |alpha - pi| "
             "at T + delay | energy swing-up: engaged [s] | upright for good [s] |",
             "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for name, v in r["presets"].items():
        c, e = v["crosscheck"], v["energy_swingup"]
        lines.append(f"| {name} | {v['T']:.6f}{'' if v['converged'] else ' (NOT converged)'} | {v['T_with_delay']:.6f} | "
                     f"{c['T']:.6f} | {c['difference']:+.1e} | {', '.join(f'{t:.4f}' for t in v['switch_times'])} | "
                     f"{v['replay']['alpha_error_deg']:.2f} deg | {e['swingup_time']:.3f} | {e['t_last_out']:.3f} |")
    lines += ["", "The switch times are those of the equivalent single jumps between the saturated arcs "
              "(`ripjax.trajopt.switch_times`); the first arc is at "
              + ", ".join(f"{'+' if v['first_sign'] > 0 else '-'}V_max ({k})" for k, v in r["presets"].items()) + ".",
              "", "![theta, alpha and V of the minimum-time swing-ups](trajopt_min_time.png)", ""]  # fmt: skip
    return "\n".join(lines)


def figure(path: Path, traj: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    for name, a in traj.items():
        t, x, V = a["t"], a["x"], a["V"]
        (line,) = ax[0].plot(t, np.degrees(x[:, 0]), label=name)
        ax[1].plot(t, np.degrees(x[:, 2]), color=line.get_color())
        ax[2].step(t, np.append(V, V[-1]), where="post", color=line.get_color())
    ax[0].set_ylabel("theta [deg]")
    ax[1].set_ylabel("alpha [deg]")
    ax[2].set_ylabel("V [V]")
    ax[2].set_xlabel("t [s]")
    ax[0].legend()
    for a_ in ax:
        a_.grid(True, alpha=0.3)
    fig.suptitle("Minimum-time swing-up (ripjax trajopt, n = 60)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None) -> int:
    args = add_quick_args(argparse.ArgumentParser(description=__doc__.splitlines()[0])).parse_args(argv)
    out = out_dir(args)
    r, traj = run(("rotpen",) if args.quick else PRESETS)
    if args.quick:
        write_results("trajopt_min_time", r, table(r), out)
        return report("trajopt_min_time", r, rtol=1e-6)
    figure(out / "trajopt_min_time.png", traj)
    write_results("trajopt_min_time", r, table(r), out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
