"""Experiment 3: energy-based PD swing-up (EBPDSUC) against plain PD swing-up (PDSUC),
with E_r = E_p and E_r = 0 (thesis Sec. 7.3, Figs. 7.12-7.20).

The thesis reports that EBPD "have exact stable region" with E_r = E_p and is slower with
E_r = 0, and that plain PD "is not good and have no good stable region", with the PD
gains it says the GA found (pendulum K_p = 0.2, K_d = 0.05; arm K_p = 100, K_d = 2.5).
Here each swing-up hands over to LQG near the top (the supervisor of
``docs/controllers.md``: |wrap(alpha - pi)| < 30 deg and |E_r - E| <= E_r / 2), on
``rotpen`` and ``qube2``, 10 s at 1 ms (controllers at 2 ms), from the hanging pendulum
tilted by the thesis's 15.66 deg disturbance, ``x0 = (0, 0, 15.66 deg, 0)`` (PD does
nothing from exact rest). Loops:

- ``PD``: ``pd+lqg`` (PDSUC);
- ``EBPD, E_r = E_up``: ``ebpd+lqg`` with ``e_ref = 2 m_p g l_1`` (the thesis's
  "E_r = E_p": the upright energy);
- ``EBPD, E_r = 0``: ``ebpd+lqg`` with ``e_ref = 0`` (in ripjax's energy origin this
  asks for no energy: it brakes the swing; see docs/controllers.md);
- ``energy (reference)``: ``energy+lqg``, the Astrom-Furuta pump, for comparison.

Gains: the thesis's reported PD gains, unless a tuning result gives others: ``--gains
FILE.json`` (a JSON object with ``kp_theta``, ``kd_theta``, ``kp_alpha``, ``kd_alpha``
at the top level, under ``best_gains``, or a ``ripjax tune`` ``result.json`` whose
``best`` holds ``pd.kp_theta`` ...), else the first ``docs/results/**/result.json``
holding such gains. Tuned gains are used on the preset the result names (``preset``),
the thesis's elsewhere. The table says which, per preset.

Outputs (``docs/results/``): ``exp3_<preset>_responses.png`` (Figs. 7.12-7.20: energy,
theta, alpha, theta_dot, alpha_dot), ``exp3_<preset>_phase.png`` (with the heteroclinic
orbit), each with its ``.csv``; ``exp3_swingup_pd_vs_ebpd.md`` (table) and ``.json``.

Run: ``python experiments/exp3_swingup_pd_vs_ebpd.py [--gains FILE.json]`` (about 40 s
on 2 cores). ``--quick --out DIR``: the PD swing-up on ``rotpen`` only (no figures),
compared with the committed numbers (what the test suite runs).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

import ripjax
from ripjax.closed_loop import build
from ripjax.controllers.swingup import THESIS_PD
from ripjax.engine import rollout
from ripjax.dynamics import pendulum_energy, upright_energy, wrap_angle
from ripjax.viz import as_trajectory
from ripjax.viz import figures as F
from _results import OUT, add_quick_args, out_dir, report, write_results  # experiments/_results.py

ROOT = Path(__file__).resolve().parent.parent
PRESETS = ("rotpen", "qube2")
X0 = [0.0, 0.0, float(np.deg2rad(15.66)), 0.0]
DURATION = 10.0
PD_KEYS = ("kp_theta", "kd_theta", "kp_alpha", "kd_alpha")
STYLES = {
    "PD": {"color": "tab:purple"},
    "EBPD, E_r = E_up": {"color": "tab:red"},
    "EBPD, E_r = 0": {"color": "k", "linestyle": "--"},
    "energy (reference)": {"color": "tab:cyan", "linestyle": ":"},
}


def _pd_gains_in(d) -> dict | None:
    """PD gains in a JSON object: flat, under ``best_gains``, or a ``ripjax tune``
    ``result.json``'s ``best`` (names ``pd.kp_theta`` or ``ebpd.kp_theta``)."""
    if not isinstance(d, dict):
        return None
    for src in (d.get("best_gains"), d.get("best"), d):
        if not isinstance(src, dict):
            continue
        flat = {k.split(".", 1)[1] if k.split(".", 1)[0] in ("pd", "ebpd") else k: v for k, v in src.items()}
        if all(isinstance(flat.get(k), (int, float)) for k in PD_KEYS):
            return {k: float(flat[k]) for k in PD_KEYS}
    return None


def find_gains(path: str | None) -> tuple[dict, str, str | None]:
    """PD gains to use, where they come from, and the preset they were tuned for
    (``None``: use them on every preset)."""
    if path:
        d = json.loads(Path(path).read_text())
        g = _pd_gains_in(d)
        if g is None:
            raise SystemExit(f"{path}: no {', '.join(PD_KEYS)} (top level, under best_gains, or a tune result's best)")
        return g, f"`{path}`", d.get("preset") if isinstance(d.get("preset"), str) else None
    for f in sorted(OUT.glob("**/result.json")):
        try:
            d = json.loads(f.read_text())
        except (OSError, ValueError):
            continue
        g = _pd_gains_in(d)
        if g is not None:
            pre = d.get("preset") if isinstance(d.get("preset"), str) else None
            return g, f"tuned: `{f.relative_to(ROOT)}`", pre
    return dict(THESIS_PD), "the thesis's reported gains (no tuning result found under docs/results/)", None


def loops(p, preset: str, gains: dict) -> dict:
    e_up = upright_energy(p)
    return {
        "PD": build("pd+lqg", p, {"pd": gains}, preset_name=preset),
        "EBPD, E_r = E_up": build("ebpd+lqg", p, {"ebpd": {**gains, "e_ref": e_up}}, preset_name=preset),
        "EBPD, E_r = 0": build("ebpd+lqg", p, {"ebpd": {**gains, "e_ref": 0.0}}, preset_name=preset),
        "energy (reference)": build("energy+lqg", p, preset_name=preset),
    }


def simulate(p, cl):
    cfg = cl.rollout_config(DURATION, save_every=1)
    res = rollout(p, cl.controller, cl.gains, jnp.asarray(X0, jnp.float64), cfg)
    return res, as_trajectory(res)


def measures(p, res, tr) -> dict:
    m = res.metrics
    e = np.asarray(pendulum_energy(p, tr.x)) / upright_energy(p)
    sw = float(m.swingup_time)
    return {
        "success": bool(m.success),
        "diverged": bool(m.diverged),
        "swingup_time_s": sw if np.isfinite(sw) else None,
        "stabilizer_ever_engaged": bool(np.any(tr.extra.get("mode", np.zeros(1)) == 1)),
        "max_energy_over_E_up": float(np.max(e)),
        "final_alpha_err_deg": float(np.rad2deg(abs(float(wrap_angle(float(res.x_final[2]) - np.pi))))),
        "theta_max_deg": float(np.rad2deg(m.theta_max)),
        "u_saturated_share": float(np.mean(np.abs(tr.u) >= float(p.V_max) - 1e-9)),
        "full_turns_of_pendulum": int(np.floor(np.max(np.abs(tr.x[:, 2])) / (2 * np.pi))),
    }


def main(argv=None) -> int:
    ap = add_quick_args(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    ap.add_argument("--gains", default=None, metavar="FILE.json", help="PD gains to use instead of the thesis's")
    args = ap.parse_args(argv)
    out = out_dir(args)
    t0 = time.perf_counter()
    tuned, tuned_source, tuned_for = find_gains(args.gains)
    results = {"gains": {}, "gains_source": {}, "presets": {}}
    for preset in ("rotpen",) if args.quick else PRESETS:
        p = ripjax.preset(preset)
        if tuned_for in (None, preset):
            gains, source = tuned, tuned_source
        else:
            gains, source = dict(THESIS_PD), f"the thesis's reported gains (the tuned ones are for {tuned_for})"
        results["gains"][preset], results["gains_source"][preset] = gains, source
        runs, rows = {}, {}
        for label, cl in loops(p, preset, gains).items():
            if args.quick and label != "PD":
                continue
            res, tr = simulate(p, cl)
            runs[label] = tr
            rows[label] = measures(p, res, tr)
        results["presets"][preset] = rows
        if args.quick:
            continue
        F.plot_panels(
            [
                {"runs": runs, "signal": "energy", "styles": STYLES, "title": "pendulum energy (Fig. 7.12)"},
                {"runs": runs, "signal": "theta", "styles": STYLES, "legend": False, "title": "arm angle (Figs. 7.13, 7.14)"},
                {"runs": runs, "signal": "alpha", "styles": STYLES, "legend": False,
                 "title": "pendulum angle, 0 hanging, ±180 upright (Figs. 7.15, 7.16)"},
                {"runs": runs, "signal": "theta_dot", "styles": STYLES, "legend": False,
                 "title": "arm rate (Figs. 7.17, 7.18)"},
                {"runs": runs, "signal": "alpha_dot", "styles": STYLES, "legend": False,
                 "title": "pendulum rate (Figs. 7.19, 7.20)"},
                {"runs": runs, "signal": "u", "styles": STYLES, "legend": False, "title": "motor voltage"},
            ],
            out / f"exp3_{preset}_responses",
            params=p,
            ncols=2,
            row_height=2.6,
            title=f"{preset}: PD vs energy-based PD swing-up (+LQG), PD gains: "
                  f"{'thesis' if source.startswith('the thesis') else 'tuned'}",
        )  # fmt: skip
        F.phase_portrait(runs, p, out / f"exp3_{preset}_phase", styles=STYLES,
                         title=f"{preset}: swing-up phase portraits, 10 s from α = 15.66°")  # fmt: skip
    results["wall_s"] = time.perf_counter() - t0
    write_results("exp3_swingup_pd_vs_ebpd", results, table(results), out)
    if args.quick:
        return report("exp3_swingup_pd_vs_ebpd", results)
    print(f"experiment 3 done in {results['wall_s']:.1f} s")
    return 0


def table(results: dict) -> str:
    lines = [
        "# Experiment 3: PD vs energy-based PD swing-up (thesis Figs. 7.12–7.20)",
        "",
        "Every swing-up hands over to LQG",
        "(supervisor: |wrap(α − π)| < 30° and |E_r − E| ≤ E_r/2; release beyond 45°). 10 s at 1 ms",
        "from α = 15.66° (hanging, tilted). Swing-up time: start of the first stabilizer engagement",
        "that lasts ≥ 1 s. Generated by `experiments/exp3_swingup_pd_vs_ebpd.py`.",
        "",
    ]
    for preset, rows in results["presets"].items():
        g = results["gains"][preset]
        lines += [
            f"## `{preset}`",
            "",
            f"PD gains: {results['gains_source'][preset]}: K_pθ = {g['kp_theta']:.4g}, K_dθ = {g['kd_theta']:.4g}, "
            f"K_pα = {g['kp_alpha']:.4g}, K_dα = {g['kd_alpha']:.4g}.",
            "",
            "| swing-up | upright at 10 s | swing-up time [s] | stabilizer ever engaged | max E/E_up "
            "| final \\|α − π\\| [deg] | max \\|θ\\| [deg] | time at ±V_max | pendulum full turns |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for label, m in rows.items():
            sw = "—" if m["swingup_time_s"] is None else f"{m['swingup_time_s']:.2f}"
            lines.append(
                f"| {label} | {'yes' if m['success'] else 'no'} | {sw} | {'yes' if m['stabilizer_ever_engaged'] else 'no'} "
                f"| {m['max_energy_over_E_up']:.3g} | {m['final_alpha_err_deg']:.3g} | {m['theta_max_deg']:.4g} "
                f"| {m['u_saturated_share']:.0%} | {m['full_turns_of_pendulum']} |"
            )
        lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
