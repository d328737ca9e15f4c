"""Experiment 5: the thesis's requirements as a checklist, with measured values.

The thesis (Sec. 3.2) asks for a controller that swings the pendulum up from the downward
position and keeps it upright (functional requirement 1; "initial conditions zero"),
"stabilize the pendulum with less than 4 degrees", "swing up the pendulum in less than 2
seconds", and tolerance of its +-15.66 degree disturbance. Measured here on ``rotpen``,
``qube2`` and the ``thesis`` preset, 1 ms plant steps, controllers at 2 ms:

1. **Stabilized within 4 deg**: LQG from ``alpha = pi + 15.66 deg`` through encoders of
   2048 counts/rev with 1 mrad noise, 5 s: pass when it never diverges and stays inside
   4 deg over the last second; reported: settling time into 4 deg (last exit) and the
   largest error over the last second.
2. **Swing-up under 2 s**: from the hanging rest ``x(0) = 0`` (the thesis's initial
   condition), 10 s, noise-free: the Astrom-Furuta ``energy+lqg``; and, from
   ``alpha = 15.66 deg`` (PD does nothing from exact rest), ``pd+lqg`` and ``ebpd+lqg``
   with the thesis's reported gains. Pass when the stabilizer engages for good (for at
   least 1 s and the pendulum ends inside 4 deg) within 2 s.
3. **Robust to a +-15.66 deg disturbance**: LQG and L1-LQG from both ``pi + 15.66 deg`` and
   ``pi - 15.66 deg``, noisy encoders, 5 s: pass when both balance (criterion of 1).

Outputs (``docs/results/``): ``exp5_requirements.md`` (the checklist) and ``.json``;
``exp5_disturbance.png`` (item 3's responses) and ``exp5_swingup.png`` (item 2's), each
with its ``.csv``.

Run: ``python experiments/exp5_requirements.py`` (about 40 s on 2 cores). ``--quick --out
DIR`` (what the test suite runs): item 2's ``energy+lqg`` swing-up on ``rotpen`` only,
compared with the committed numbers.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import ripjax
from ripjax.closed_loop import build
from ripjax.batch import rollout_batch
from ripjax.engine import rollout
from ripjax.dynamics import wrap_angle
from ripjax.viz import as_trajectory
from ripjax.viz import figures as F
from _results import add_quick_args, out_dir, report, write_results  # experiments/_results.py

TILT = np.deg2rad(15.66)
TOL_DEG = 4.0
SWING_LIMIT = 2.0
SENSOR = {"noise_std": [1e-3, 1e-3], "counts_per_rev": 2048.0}
PRESETS = ("rotpen", "qube2", "thesis")


def _last_second_max_err_deg(tr) -> float:
    t = np.asarray(tr.t)
    sel = t >= t[-1] - 1.0
    return float(np.rad2deg(np.max(np.abs(wrap_angle(np.asarray(tr.x)[sel, 2] - np.pi)))))


def balance(preset: str, loop: str, signs=(1.0, -1.0)) -> tuple[list, object]:
    """``loop`` from pi + s * 15.66 deg for each sign, noisy encoders, 5 s."""
    p = ripjax.preset(preset)
    cl = build(loop, p, {"sensor": SENSOR}, preset_name=preset)
    x0 = jnp.asarray([[0.0, 0.0, np.pi + s * TILT, 0.0] for s in signs])
    cfg = cl.rollout_config(5.0, save_every=5)
    res = rollout_batch(p, cl.controller, cl.gains, x0, cfg, sensor=cl.sensor, key=jax.random.key(0))
    m = jax.tree_util.tree_map(np.asarray, res.metrics)
    tr = jax.tree_util.tree_map(np.asarray, res.trajectory)
    rows = []
    for i, s in enumerate(signs):
        one = ripjax.Trajectory(t=tr.t[i], x=tr.x[i], u=tr.u[i], extra={})
        rows.append({
            "tilt_deg": float(s * 15.66),
            "success": bool(m.success[i]),
            "diverged": bool(m.diverged[i]),
            "settle_4deg_s": float(m.t_last_out[i]) if m.success[i] else None,
            "max_err_last_1s_deg": _last_second_max_err_deg(one) if not m.diverged[i] else None,
            "u_max": float(m.u_max[i]),
            "theta_max_deg": float(np.rad2deg(m.theta_max[i])),
        })  # fmt: skip
    trajs = [{"t": tr.t[i], "x": tr.x[i], "u": tr.u[i]} for i in range(len(signs))]
    return rows, trajs


def swingup(preset: str, loop: str, alpha0: float, config: dict | None = None):
    p = ripjax.preset(preset)
    cl = build(loop, p, config, preset_name=preset)
    cfg = cl.rollout_config(10.0, save_every=1)
    res = rollout(p, cl.controller, cl.gains, jnp.asarray([0.0, 0.0, alpha0, 0.0]), cfg)
    m = res.metrics
    sw = float(m.swingup_time)
    tr = as_trajectory(res)
    row = {
        "alpha0_deg": float(np.rad2deg(alpha0)),
        "swingup_time_s": sw if np.isfinite(sw) else None,
        "upright_at_end": bool(m.success),
        "pass": bool(m.success) and np.isfinite(sw) and sw < SWING_LIMIT,
        "max_err_last_1s_deg": _last_second_max_err_deg(tr) if not bool(m.diverged) else None,
        "theta_max_deg": float(np.rad2deg(m.theta_max)),
    }
    return row, {"t": tr.t, "x": tr.x, "u": tr.u, "extra": tr.extra}


def main(argv=None) -> int:
    args = add_quick_args(argparse.ArgumentParser(description=__doc__.splitlines()[0])).parse_args(argv)
    out = out_dir(args)
    if args.quick:
        row, _ = swingup("rotpen", "energy+lqg", 0.0)
        fresh = {"swingup_2s": {"rotpen energy+lqg": row}}
        write_results("exp5_requirements", fresh, str(fresh) + "\n", out)
        return report("exp5_requirements", fresh)
    t0 = time.perf_counter()
    res = {"stabilize_4deg": {}, "swingup_2s": {}, "disturbance_15.66deg": {}}
    dist_runs, dist_styles, swing_runs = {}, {}, {}
    colors = {"rotpen": "tab:blue", "qube2": "tab:orange", "thesis": "tab:gray"}
    for preset in PRESETS:
        rows, trajs = balance(preset, "lqg")
        res["stabilize_4deg"][preset] = rows[0]
        res["disturbance_15.66deg"][f"{preset} LQG"] = rows
        for r, tr in zip(rows, trajs):
            k = f"{preset} LQG {r['tilt_deg']:+.2f}°"
            dist_runs[k] = tr
            dist_styles[k] = {"color": colors[preset], "linestyle": "-" if r["tilt_deg"] > 0 else "--"}
        if preset != "thesis":  # the thesis plant cannot be balanced at all (docs/controllers.md)
            rows, trajs = balance(preset, "l1-lqg")
            res["disturbance_15.66deg"][f"{preset} L1-LQG"] = rows
    sw = {
        ("energy+lqg", "x(0) = 0"): (0.0, None),
        ("pd+lqg", "α(0) = 15.66°"): (TILT, None),
        ("ebpd+lqg", "α(0) = 15.66°"): (TILT, None),
    }
    for preset in PRESETS:
        for (loop, start), (a0, conf) in sw.items():
            row, tr = swingup(preset, loop, a0, conf)
            row["start"] = start
            res["swingup_2s"][f"{preset} {loop}"] = row
            if loop == "energy+lqg" or preset == "rotpen":
                swing_runs[f"{preset} {loop}"] = tr
    F.time_responses(dist_runs, out / "exp5_disturbance", signals=("alpha_err", "theta", "u"), styles=dist_styles,
                     band_deg=TOL_DEG, title="LQG from ±15.66° (solid +, dashed −), 2048-count encoders + 1 mrad noise")  # fmt: skip
    F.plot_panels(
        [{"runs": swing_runs, "signal": "alpha", "title": "pendulum angle (180° upright)"},
         {"runs": swing_runs, "signal": "alpha_err", "legend": False, "ylim": (-30, 30),
          "title": "error from upright (zoom; ±4° shaded)"},
         {"runs": swing_runs, "signal": "u", "legend": False, "title": "motor voltage"}],
        out / "exp5_swingup", band_deg=TOL_DEG, t_max=5.0,
        title="Swing-up + LQG: the requirement is upright within 2 s",
    )  # fmt: skip
    res["wall_s"] = time.perf_counter() - t0
    write_results("exp5_requirements", res, checklist(res), out)
    print(f"experiment 5 done in {res['wall_s']:.1f} s")
    return 0


def _mark(ok: bool) -> str:
    return "✅ pass" if ok else "❌ fail"


def _num(v, fmt="{:.2f}"):
    return "—" if v is None else fmt.format(v)


def checklist(res: dict) -> str:
    lines = [
        "# Experiment 5: the thesis's requirements, measured",
        "",
        "Generated by `experiments/exp5_requirements.py`. Plant steps 1 ms, controllers at 2 ms, designed",
        "on the nominal preset. Noisy encoders: 2048 counts/rev + 1 mrad. \"Balanced\": never diverged and",
        "inside 4° over the last second of the run.",
        "",
        "## 1. Stabilized within 4° (LQG from π + 15.66°, noisy encoders, 5 s)",
        "",
        "| preset | result | settling into 4° [s] | largest error over the last 1 s [deg] | max \\|V\\| [V] |",
        "|---|---|---|---|---|",
    ]
    for preset, r in res["stabilize_4deg"].items():
        lines.append(f"| {preset} | {_mark(r['success'])} | {_num(r['settle_4deg_s'])} | "
                     f"{_num(r['max_err_last_1s_deg'], '{:.3g}')} | {r['u_max']:.3g} |")  # fmt: skip
    lines += [
        "",
        "## 2. Swing-up in under 2 s (10 s runs, noise-free)",
        "",
        "| preset | loop | start | result | swing-up time [s] | upright at 10 s | max \\|θ\\| [deg] |",
        "|---|---|---|---|---|---|---|",
    ]
    for key, r in res["swingup_2s"].items():
        preset, loop = key.split(" ", 1)
        lines.append(f"| {preset} | {loop} | {r['start']} | {_mark(r['pass'])} | {_num(r['swingup_time_s'])} | "
                     f"{'yes' if r['upright_at_end'] else 'no'} | {r['theta_max_deg']:.4g} |")  # fmt: skip
    lines += [
        "",
        "PD and EBPD use the thesis's reported gains (K_pθ = 100, K_dθ = 2.5, K_pα = 0.2, K_dα = 0.05);",
        "EBPD with E_r = E_up. See experiment 3 for their responses.",
        "",
        "## 3. Robust to a ±15.66° disturbance (from π ± 15.66°, noisy encoders, 5 s)",
        "",
        "| preset | loop | result | +15.66°: settling [s] | −15.66°: settling [s] | max \\|V\\| [V] |",
        "|---|---|---|---|---|---|",
    ]
    for key, rows in res["disturbance_15.66deg"].items():
        preset, loop = key.split(" ", 1)
        ok = all(r["success"] for r in rows)
        lines.append(f"| {preset} | {loop} | {_mark(ok)} | {_num(rows[0]['settle_4deg_s'])} | "
                     f"{_num(rows[1]['settle_4deg_s'])} | {max(r['u_max'] for r in rows):.3g} |")  # fmt: skip
    lines += ["", "Figures: `exp5_disturbance.png` (item 3, LQG), `exp5_swingup.png` (item 2).", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
