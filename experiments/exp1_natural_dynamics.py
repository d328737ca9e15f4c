"""Experiment 1: open-loop natural dynamics from a 15.66 degree tilt (thesis Sec. 7.1,
Figs. 7.2-7.6).

The thesis releases the pendulum 15.66 degrees from upright and shows it falling and
swinging about the hanging position "with decreasing swinging angle and amplitude", with
and without motor torque. Its figures have no axes we can read numbers from; what can be
compared is the behaviour. Here, on the ``thesis`` preset (the thesis's own parameters,
Appendix A/C) and on ``qube2`` (a real QUBE-Servo 2), at 1 ms from
``x0 = (0, 0, pi + 15.66 deg, 0)``, three inputs:

- ``no motor torque``: torque input 0 (motor disconnected: joint friction only);
- ``0 V``: voltage input 0 (motor shorted through the amplifier: back-EMF brakes the arm);
- ``2 V``: a constant 2 V (the thesis's "with the applied torque"; it gives no value).

Horizons: 10 s on ``qube2``, 60 s on ``thesis`` (its upright pole is +0.068 1/s: the
pendulum needs tens of seconds to fall).

Outputs (``docs/results/``): ``exp1_<preset>_responses.png`` (Figs. 7.2-7.6: alpha,
theta, alpha_dot, theta_dot), ``exp1_<preset>_phase.png`` (phase portrait with the
heteroclinic orbit), ``exp1_<preset>_energy.png``, each with its ``.csv``;
``exp1_natural_dynamics.md`` (table) and ``.json``.

Run: ``python experiments/exp1_natural_dynamics.py`` (about 15 s on 2 cores).
``--quick --out DIR``: ``qube2`` at 0 V only (its 10 s run and figures), compared with the
committed numbers (what the test suite runs).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

import ripjax
from ripjax.controllers import open_loop
from ripjax.engine import RolloutConfig, delay_ctrl_every, rollout
from ripjax.dynamics import pendulum_energy, upright_energy, wrap_angle
from ripjax.viz import as_trajectory
from ripjax.viz import figures as F
from _results import add_quick_args, out_dir, report, write_results  # experiments/_results.py

TILT = np.deg2rad(15.66)
X0 = [0.0, 0.0, np.pi + TILT, 0.0]
DURATIONS = {"thesis": 60.0, "qube2": 10.0}  # the thesis plant falls with a 15 s time constant
PRESETS = tuple(DURATIONS)
CASES = {  # label: (input kind, signal, gains)
    "no motor torque (τ = 0)": ("torque", "zero", {}),
    "motor at 0 V (back-EMF braking)": ("voltage", "zero", {}),
    "constant 2 V": ("voltage", "const", {"level": 2.0}),
}
STYLES = {
    "no motor torque (τ = 0)": {"color": "tab:pink"},
    "motor at 0 V (back-EMF braking)": {"color": "tab:green", "linestyle": "--"},
    "constant 2 V": {"color": "tab:blue"},
}


def simulate(p, duration: float, kind: str, signal: str, gains: dict):
    cfg = RolloutConfig(duration=duration, dt=1e-3, input=kind, save_every=1, ctrl_every=delay_ctrl_every(p, 1e-3))
    res = rollout(p, open_loop(signal), gains, jnp.asarray(X0, jnp.float64), cfg)
    tr = as_trajectory(res)
    # append the final state so t spans [0, T]
    t = np.append(tr.t, duration)
    x = np.vstack([tr.x, np.asarray(res.x_final)[None]])
    return {"t": t, "x": x, "u": np.append(tr.u, tr.u[-1])}


def measures(p, tr) -> dict:
    """Behaviour numbers of one free response."""
    t, x = tr["t"], tr["x"]
    a = np.asarray(wrap_angle(x[:, 2]))  # 0 hanging
    e = np.asarray(pendulum_energy(p, x))
    e_up = upright_energy(p)
    # swings: turning points (alpha_dot changes sign) more than 1 degree off hanging
    ad = x[:, 3]
    turn = np.nonzero(np.sign(ad[1:]) * np.sign(ad[:-1]) < 0)[0]
    swings = int(np.sum(np.abs(a[turn]) > np.deg2rad(1.0)))
    # first time within 15.66 deg of hanging
    near = np.abs(a) < TILT
    t_near = float(t[int(np.argmax(near))]) if near.any() else None
    # largest excursion past hanging after the first pass through the bottom
    cross = np.nonzero(np.sign(a[1:]) != np.sign(a[:-1]))[0]
    cross = [i for i in cross if abs(a[i]) < np.pi / 2]
    overshoot = float(np.max(np.abs(a[cross[0] + 1:])) * 180 / np.pi) if cross else 0.0
    i1 = int(np.searchsorted(t, 1.0))
    return {
        "time_to_within_15.66deg_of_hanging_s": t_near,
        "turning_points_beyond_1deg": swings,
        "max_swing_past_hanging_deg": overshoot,
        "alpha_final_deg_from_hanging": float(a[-1] * 180 / np.pi),
        "theta_final_deg": float(x[-1, 0] * 180 / np.pi),
        "theta_dot_final_rad_s": float(x[-1, 1]),
        "energy_at_1s_over_E_up": float(e[i1] / e_up),
        "energy_final_over_E_up": float(e[-1] / e_up),
    }


def hanging_modes(p) -> dict:
    """Eigenvalues of the hanging linearization (motor at 0 V) and the pendulum mode."""
    eig = ripjax.linearize(p, "down").eigenvalues
    cplx = [e for e in eig if abs(e.imag) > 1e-9]
    out = {"eigenvalues": [[float(e.real), float(e.imag)] for e in sorted(eig, key=lambda e: (e.real, e.imag))]}
    if cplx:
        w = abs(cplx[0])
        out.update(natural_freq_rad_s=float(w), damping_ratio=float(-cplx[0].real / w), oscillatory=True)
    else:
        out.update(oscillatory=False)
    return out


def main(argv=None) -> int:
    args = add_quick_args(argparse.ArgumentParser(description=__doc__.splitlines()[0])).parse_args(argv)
    out = out_dir(args)
    t_start = time.perf_counter()
    if args.quick:
        results = {"qube2": run("qube2", out, cases=("motor at 0 V (back-EMF braking)",))}
    else:
        results = {name: run(name, out) for name in PRESETS}
    results["wall_s"] = time.perf_counter() - t_start
    write_results("exp1_natural_dynamics", results, table(results), out)
    if args.quick:
        return report("exp1_natural_dynamics", results)
    print(f"experiment 1 done in {results['wall_s']:.1f} s")
    return 0


def run(name: str, out: Path, cases=tuple(CASES)) -> dict:
    """The free responses (``cases``: labels of :data:`CASES`) of preset ``name``: figures
    under ``out``, measures."""
    p = ripjax.preset(name)
    runs = {label: simulate(p, DURATIONS[name], *CASES[label]) for label in cases}
    title = f"{name}: natural dynamics from 15.66° past upright (thesis Figs. 7.2–7.6)"
    F.plot_panels(
        [
            {"runs": runs, "signal": "alpha", "styles": STYLES, "title": "pendulum angle (Fig. 7.2)"},
            {"runs": runs, "signal": "theta", "styles": STYLES, "title": "arm angle (Fig. 7.3)", "legend": False},
            {"runs": runs, "signal": "alpha_dot", "styles": STYLES, "title": "pendulum rate (Figs. 7.4, 7.6)",
             "legend": False},
            {"runs": runs, "signal": "theta_dot", "styles": STYLES, "title": "arm rate (Fig. 7.5)", "legend": False},
        ],
        out / f"exp1_{name}_responses",
        title=title,
        ncols=2,
    )  # fmt: skip
    F.phase_portrait(runs, p, out / f"exp1_{name}_phase", styles=STYLES,
                     title=f"{name}: phase portrait of the free pendulum")  # fmt: skip
    F.energy_plot(runs, p, out / f"exp1_{name}_energy", styles=STYLES, normalized=True,
                  title=f"{name}: pendulum energy (E_up = {upright_energy(p):.4g} J)")  # fmt: skip
    return {"hanging_linearization": hanging_modes(p),
            "runs": {label: measures(p, tr) for label, tr in runs.items()}}  # fmt: skip


def _f(v, fmt="{:.3g}"):
    return "—" if v is None else fmt.format(v)


def table(results: dict) -> str:
    lines = [
        "# Experiment 1: natural dynamics from a 15.66° tilt (thesis Figs. 7.2–7.6)",
        "",
        "Released at rest 15.66° past upright, open loop, 1 ms steps, over T = 60 s (`thesis`) and",
        "10 s (`qube2`). Generated by",
        "`experiments/exp1_natural_dynamics.py`. Angles from hanging; E_up = 2 m_p g l_1.",
        "",
    ]
    for name in (n for n in PRESETS if n in results):
        h = results[name]["hanging_linearization"]
        mode = (f"pendulum mode ω_n = {h['natural_freq_rad_s']:.3g} rad/s, ζ = {h['damping_ratio']:.3g}"
                if h["oscillatory"] else "no oscillatory mode: all hanging eigenvalues real (overdamped)")  # fmt: skip
        eig = ", ".join(f"{re:.3g}" + (f"{im:+.3g}j" if im else "") for re, im in h["eigenvalues"])
        lines += [
            f"## `{name}`",
            "",
            f"Hanging linearization (0 V): eigenvalues {eig}; {mode}.",
            "",
            "| input | reaches 15.66° of hanging [s] | swings (turning points > 1° off hanging) | largest swing past hanging [deg] "
            "| α(T) [deg] | θ(T) [deg] | θ̇(T) [rad/s] | E(1 s)/E_up | E(T)/E_up |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for label, m in results[name]["runs"].items():
            lines.append(
                f"| {label} | {_f(m['time_to_within_15.66deg_of_hanging_s'])} | {m['turning_points_beyond_1deg']} "
                f"| {m['max_swing_past_hanging_deg']:.3g} | {m['alpha_final_deg_from_hanging']:.3g} "
                f"| {m['theta_final_deg']:.4g} | {m['theta_dot_final_rad_s']:.3g} "
                f"| {m['energy_at_1s_over_E_up']:.3g} | {m['energy_final_over_E_up']:.3g} |"
            )
        lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
