"""Experiment 2: L1-LQG (the thesis's ALQG) against LQG under pendulum and arm mass
changes (thesis Sec. 7.2, Figs. 7.8-7.11).

The thesis shows the pendulum and arm angles of its ALQG for four pendulum masses at a
fixed arm mass (Figs. 7.8, 7.9) and four arm masses at a fixed pendulum mass (Figs.
7.10, 7.11), from its 15.66 degree disturbance, and claims "similar settling time
approximately from t = 0 to t = 1.85" for all of them. It does not say which masses; its
Table 7.1 gives the ranges (arm 0.06-3 kg, pendulum 0.005-2.5 kg). Here, on ``rotpen``
and ``qube2``, four pendulum masses at the nominal arm and four arm masses at the nominal
pendulum, chosen inside Table 7.1's ranges around each plant's nominal values (below).
Each link keeps its shape (inertia scales with its mass). Both controllers keep the
nominal preset as their model; only the simulated plant changes. 5 s at 1 ms, controller
at 2 ms, from ``alpha = pi + 15.66 deg``, through encoders of 2048 counts/rev with
1 mrad noise (as ``experiments/l1_vs_lqg_masses.py``). L1-LQG is ripjax's default
(gradient law, the thesis's Gamma = 1.5, k = 100).

The full grid (81 plants x both tilts) is ``experiments/l1_vs_lqg_masses.py``; its table
is ``docs/results/l1_vs_lqg_masses.md``. This script draws that grid's success maps from
the committed ``l1_vs_lqg_masses.json`` (it does not rerun it).

Outputs (``docs/results/``): ``exp2_<preset>_responses.png`` (Figs. 7.8-7.11),
``exp2_<preset>_l1_estimates.png``, ``exp2_<preset>_success_map.png`` (from the grid),
each with its ``.csv``; ``exp2_alqg_vs_lqg.md`` (table) and ``.json``.

Run: ``python experiments/exp2_alqg_vs_lqg.py`` (about 40 s on 2 cores). ``--quick --out
DIR``: L1-LQG on ``rotpen`` only (no figures), compared with the committed numbers (what
the test suite runs).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import ripjax
from ripjax.closed_loop import build
from ripjax.batch import rollout_batch
from ripjax.viz import figures as F
from _results import NOT_COMPARED, OTHER_PLATFORM_RTOL, OUT, add_quick_args, out_dir, report, write_results  # experiments/_results.py

TILT = np.deg2rad(15.66)
SENSOR = {"noise_std": [1e-3, 1e-3], "counts_per_rev": 2048.0}
# four pendulum masses (at the nominal arm) and four arm masses (at the nominal pendulum) [kg]
MASSES = {
    "rotpen": {"m_p": [0.011, 0.059, 0.25, 0.5], "m_a": [0.06, 0.257, 1.0, 3.0]},
    "qube2": {"m_p": [0.005, 0.024, 0.05, 0.1], "m_a": [0.06, 0.095, 0.2, 0.4]},
}
LOOPS = {"LQG": "lqg", "L1-LQG": "l1-lqg"}
COLORS = ["tab:blue", "tab:orange", "tab:green", "tab:red"]
DURATION = 5.0
SAVE_EVERY = 5  # controller samples (2 ms) -> 10 ms between saved samples


def plants(p: ripjax.PlantParams, masses: dict):
    """Batched plants: the pendulum-mass set, then the arm-mass set."""
    mp = np.array(masses["m_p"] + [p.m_p] * len(masses["m_a"]))
    ma = np.array([p.m_a] * len(masses["m_p"]) + masses["m_a"])
    batch = p._replace(m_p=jnp.asarray(mp), J_p=jnp.asarray(p.J_p * mp / p.m_p),
                       m_a=jnp.asarray(ma), J_a=jnp.asarray(p.J_a * ma / p.m_a))  # fmt: skip
    return batch, mp, ma


def run(preset: str, fig_dir: Path | None = OUT, loops=tuple(LOOPS)) -> dict:
    p = ripjax.preset(preset)
    masses = MASSES[preset]
    batch, mp, ma = plants(p, masses)
    n = mp.shape[0]
    x0 = jnp.tile(jnp.asarray([0.0, 0.0, np.pi + TILT, 0.0]), (n, 1))
    out = {"masses": masses, "nominal": {"m_p": float(p.m_p), "m_a": float(p.m_a)}, "loops": {}}
    trajs = {}
    for label in loops:
        name = LOOPS[label]
        cl = build(name, p, {"sensor": SENSOR}, preset_name=preset)
        res = rollout_batch(batch, cl.controller, cl.gains, x0, cl.rollout_config(DURATION, save_every=SAVE_EVERY), sensor=cl.sensor, key=jax.random.key(0))
        m = jax.tree_util.tree_map(np.asarray, res.metrics)
        tr = jax.tree_util.tree_map(np.asarray, res.trajectory)
        trajs[label] = tr
        rows = []
        for i in range(n):
            rows.append({
                "m_p": float(mp[i]), "m_a": float(ma[i]), "success": bool(m.success[i]), "diverged": bool(m.diverged[i]),
                "settle_4deg_s": float(m.t_last_out[i]) if m.success[i] else None,
                "iae_alpha": float(m.iae_alpha[i]), "iae_theta": float(m.iae_theta[i]),
                "theta_max_deg": float(np.rad2deg(m.theta_max[i])), "u_max": float(m.u_max[i]),
            })  # fmt: skip
        out["loops"][label] = rows
    if fig_dir is not None:
        figures(preset, p, masses, mp, ma, trajs, fig_dir)
    return out


def _one(tr, i):
    return {"t": tr.t[i], "x": tr.x[i], "u": tr.u[i], "extra": {k: v[i] for k, v in tr.extra.items()}}


def figures(preset, p, masses, mp, ma, trajs, out: Path):
    k = len(masses["m_p"])
    sets = {
        "pendulum": [(i, f"m_p = {mp[i]:.3g} kg") for i in range(k)],
        "arm": [(k + j, f"m_a = {ma[k + j]:.3g} kg") for j in range(len(masses["m_a"]))],
    }
    panels = []
    for which, fig_a, fig_t in (("pendulum", "7.8", "7.9"), ("arm", "7.10", "7.11")):
        runs, styles = {}, {}
        for c, (i, lab) in enumerate(sets[which]):
            for loop, ls in (("LQG", "--"), ("L1-LQG", "-")):
                key = f"{lab}, {loop}"
                runs[key] = _one(trajs[loop], i)
                styles[key] = {"color": COLORS[c], "linestyle": ls, "linewidth": 1.4 if ls == "-" else 1.1}
        fixed = f"m_a = {p.m_a:.3g} kg" if which == "pendulum" else f"m_p = {p.m_p:.3g} kg"
        panels.append({"runs": runs, "signal": "alpha_err", "styles": styles, "ylim": (-25, 25), "legend": False,
                       "title": f"pendulum, 4 {which} masses at {fixed} (Fig. {fig_a})"})
        panels.append({"runs": runs, "signal": "theta", "styles": styles, "ylim": (-180, 180), "legend_ncols": 2,
                       "legend_loc": "upper right", "legend_fontsize": 6.5,
                       "title": f"arm, 4 {which} masses at {fixed} (Fig. {fig_t}); runs that fall leave the scale"})  # fmt: skip
    # row-major 2 columns: (pend alpha, pend theta), (arm alpha, arm theta)
    F.plot_panels(panels, out / f"exp2_{preset}_responses", ncols=2, band_deg=4.0, row_height=3.2,
                  title=f"{preset}: LQG (dashed) vs L1-LQG (solid) from a 15.66° tilt, noisy encoders")  # fmt: skip
    runs = {lab: _one(trajs["L1-LQG"], i) for i, lab in sets["pendulum"] + sets["arm"]}
    styles = {lab: {"color": COLORS[c % 4], "linestyle": "-" if c < 4 else ":"} for c, (_, lab) in
              enumerate(sets["pendulum"] + sets["arm"])}  # fmt: skip
    F.time_responses(runs, out / f"exp2_{preset}_l1_estimates", signals=("omega_hat", "sigma_hat", "u_ad"),
                     styles=styles, title=f"{preset}: L1-LQG estimates (solid: pendulum masses, dotted: arm masses)")  # fmt: skip


def success_maps(out: Path) -> dict:
    """Success maps of the committed grid (``l1_vs_lqg_masses.json``), if present."""
    f = OUT / "l1_vs_lqg_masses.json"
    if not f.is_file():
        return {}
    grid = json.loads(f.read_text())
    maps = {}
    for preset, res in grid.items():
        if preset in NOT_COMPARED:  # the platform it was computed on
            continue
        p = ripjax.preset(preset)
        for label, key in (("LQG", "lqg"), ("L1-LQG", "l1-lqg (gradient, thesis Γ = 1.5)")):
            if key not in res:
                continue
            pp = res[key]["per_plant"]
            ma, mp, ok = np.array(pp["m_a"]), np.array(pp["m_p"]), np.array(pp["success"], float)
            xs, ys = np.unique(ma), np.unique(mp)
            z = np.array([[ok[(ma == a) & (mp == b)].mean() for a in xs] for b in ys])
            name = f"exp2_{preset}_success_map_{'lqg' if label == 'LQG' else 'l1lqg'}"
            F.success_map(xs, ys, z, out / name, xlabel="arm mass m_a [kg]", ylabel="pendulum mass m_p [kg]",
                          zlabel="share of ±15.66° tilts balanced", marker=(float(p.m_a), float(p.m_p)),
                          title=f"{preset}, {label}: balanced from ±15.66° (grid of l1_vs_lqg_masses.py)")  # fmt: skip
            maps[f"{preset} {label}"] = f"{name}.png ({res[key]['success_rate']:.1%} of {res[key]['n']})"
    return maps


def table(results: dict, maps: dict) -> str:
    lines = [
        "# Experiment 2: L1-LQG (ALQG) vs LQG under mass changes (thesis Figs. 7.8–7.11)",
        "",
        "From α = π + 15.66°, 5 s at 1 ms (controllers at 2 ms, designed on the nominal preset),",
        "encoders 2048 counts/rev + 1 mrad noise. Success: never diverged and within 4° over the",
        "last second; settling: last time outside 4°. Generated by `experiments/exp2_alqg_vs_lqg.py`.",
        "",
    ]
    for preset, r in results.items():
        if preset == "wall_s":
            continue
        lines += [
            f"## `{preset}` (nominal m_p = {r['nominal']['m_p']:.3g} kg, m_a = {r['nominal']['m_a']:.3g} kg)",
            "",
            "| plant | LQG | settle [s] | IAE α [rad s] | IAE θ [rad s] | max θ [deg] "
            "| L1-LQG | settle [s] | IAE α [rad s] | IAE θ [rad s] | max θ [deg] |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        k = len(r["masses"]["m_p"])
        for i, (a, b) in enumerate(zip(r["loops"]["LQG"], r["loops"]["L1-LQG"])):
            plant = f"m_p = {a['m_p']:.3g} kg" if i < k else f"m_a = {a['m_a']:.3g} kg"
            cells = []
            for m in (a, b):
                ok = "balances" if m["success"] else ("diverged" if m["diverged"] else "falls")
                st = "—" if m["settle_4deg_s"] is None else f"{m['settle_4deg_s']:.2f}"
                cells.append(f"{ok} | {st} | {m['iae_alpha']:.3g} | {m['iae_theta']:.3g} | {m['theta_max_deg']:.3g}")
            lines.append(f"| {plant} | " + " | ".join(cells) + " |")
        lines.append("")
    if maps:
        lines += ["## The full grid (success maps of `l1_vs_lqg_masses.json`)", ""]
        lines += [f"- {k}: `{v}`" for k, v in maps.items()]
        lines += ["", "Table: `l1_vs_lqg_masses.md`.", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    args = add_quick_args(argparse.ArgumentParser(description=__doc__.splitlines()[0])).parse_args(argv)
    out = out_dir(args)
    t0 = time.perf_counter()
    if args.quick:
        results = {"rotpen": run("rotpen", None, ("L1-LQG",))}
    else:
        results = {preset: run(preset, out) for preset in MASSES}
    maps = {} if args.quick else success_maps(out)
    results["wall_s"] = time.perf_counter() - t0
    if args.quick:  # one loop: no table
        write_results("exp2_alqg_vs_lqg", results, json.dumps(results, indent=1) + "\n", out)
        return report("exp2_alqg_vs_lqg", results, other_platform_rtol=OTHER_PLATFORM_RTOL)  # noisy encoders: see _results
    write_results("exp2_alqg_vs_lqg", results, table(results, maps), out)
    print(f"experiment 2 done in {results['wall_s']:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
