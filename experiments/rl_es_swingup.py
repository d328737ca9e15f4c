"""Proof that learning works: an ES-trained swing-up + balance policy against energy+LQG.

1. Train: :func:`ripjax.env.train.train_es` (evosax OpenAI-ES, Adam step 0.03, centred
   ranks, search std 0.05) of an MLP (6 -> 16 -> 16 -> 1, tanh) on the JAX env, task ``swingup``, plant ``rotpen``
   (``--preset qube2``: the identified QUBE-Servo 2, with its 2 ms input delay and the
   shaft's dry friction; with this recipe the ES does not learn a swing-up there, see
   ``docs/rl.md``), 2048-count encoders,
   observation (cos, sin of both encoder angles, filtered finite-difference velocities),
   2 ms control period, 3 s episodes, 2 episodes per candidate, population 128, 300
   generations, seed 0. ``--randomize`` draws every episode's plant from the thesis's mass
   ranges (domain randomization).
2. Simulate: the learned policy as a ripjax controller
   (:func:`ripjax.env.policy_closed_loop`) in :func:`ripjax.rollout` (what ``ripjax
   simulate`` runs) from hanging on the nominal plant, 5 s, next to ``energy+lqg``.
3. Sweep: ``ripjax.sweep.run_sweep`` (what ``ripjax sweep`` runs) of both over 1000 plants
   with the thesis's mass ranges (``m_a ~ logU(0.06, 3)`` kg, ``m_p ~ logU(0.005, 2.5)`` kg,
   the ``thesis`` distribution preset's mass entries; inertias follow by the derived
   geometry rule), hanging starts ``alpha ~ U(-0.1, 0.1)``, 5 s, seed 1; both loops read the
   same 2048-count encoders. Success: the simulator's (within 4 deg of upright over the last
   second, never diverged), 95 % Wilson intervals.

Usage::

    python experiments/rl_es_swingup.py                 # ~3-6 minutes on 2 cores
    python experiments/rl_es_swingup.py --randomize     # trained with domain randomization
    python experiments/rl_es_swingup.py --quick --out /tmp/x   # smoke run (seconds)

Writes ``<out>/rl_es_swingup[_PRESET][_dr].{json,md}``, ``..._training.png``, ``..._swingup.png`` and the
policy's parameters ``..._policy.npz`` (default ``docs/results``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax.numpy as jnp  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import ripjax  # noqa: E402
from ripjax.closed_loop import build  # noqa: E402
from ripjax.distributions import DistSpec, dist_preset  # noqa: E402
from ripjax.env import EnvConfig, FurutaEnv, policy_closed_loop, randomizer, sweep_policy  # noqa: E402
from ripjax.env.policy import save_policy  # noqa: E402
from ripjax.env.train import train_es  # noqa: E402
from ripjax.sweep import run_sweep, wilson  # noqa: E402

DEFAULT_PRESET = "rotpen"  # the recipe's plant; its files have no preset suffix


def thesis_masses() -> DistSpec:
    """The ``thesis`` distribution preset's mass entries (m_a, m_p) only."""
    full = dist_preset("thesis")
    return DistSpec(tuple((n, d) for n, d in full.entries if n in ("plant.m_a", "plant.m_p")), "thesis masses")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--randomize", action="store_true", help="train with the thesis's mass ranges")
    ap.add_argument("--generations", type=int, default=300)
    ap.add_argument("--hidden", default="16,16", help="hidden layer sizes, comma-separated")
    ap.add_argument("--lr", type=float, default=0.03, help="Adam step of the ES mean")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--preset", default=DEFAULT_PRESET, help="the plant trained on and evaluated (default rotpen)")
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "docs" / "results")
    a = ap.parse_args(argv)
    PRESET = a.preset
    q = a.quick
    name = "rl_es_swingup" + ("" if PRESET == DEFAULT_PRESET else f"_{PRESET}") + ("_dr" if a.randomize else "")
    out = a.out
    out.mkdir(parents=True, exist_ok=True)
    t_all, c_all, load0 = time.perf_counter(), time.process_time(), os.getloadavg()

    cfg = EnvConfig(task="swingup", max_steps=20 if q else 1500)
    env = FurutaEnv(cfg)
    plant = ripjax.preset(PRESET)
    params = env.default_params(plant=plant)
    dist = thesis_masses()
    spec = randomizer(dist, plant) if a.randomize else None
    gens = 2 if q else a.generations
    popsize, episodes = (4, 1) if q else (128, 4 if a.randomize else 2)

    def progress(g, m):
        print(f"gen {g:4d}  mean fitness {m['mean_fitness']:8.1f}  population mean {m['pop_mean']:8.1f}  "
              f"success {m['mean_success']:.2f}", flush=True)  # fmt: skip

    hidden = tuple(int(h) for h in a.hidden.split(","))
    tr = train_es(env, params, generations=gens, popsize=popsize, episodes=episodes, hidden=hidden, lr=a.lr,
                  seed=a.seed, randomize=spec, chunk=20, progress_fn=progress)  # fmt: skip
    pol = tr.params
    save_policy(out / f"{name}_policy.npz", pol, cfg)

    # 2. simulate on the nominal plant, next to energy+lqg
    dur = 0.1 if q else 5.0
    enc = {"noise_std": [0.0, 0.0], "counts_per_rev": 2048.0}
    loop_p = policy_closed_loop(pol, cfg)
    loop_e = build("energy+lqg", plant, {"sensor": enc}, preset_name=PRESET)
    rc = ripjax.RolloutConfig(duration=dur, dt=cfg.dt, ctrl_every=cfg.ctrl_every, save_every=5)
    x0 = jnp.zeros(4)
    runs, nominal = {}, {}
    for label, loop in (("ES policy", loop_p), ("energy+lqg", loop_e)):
        res = ripjax.rollout(plant, loop.controller, loop.gains, x0, rc, sensor=loop.sensor)
        m = res.metrics
        nominal[label] = {"success": bool(m.success), "settling_time_s": float(m.t_last_out),
                          "swingup_time_s": float(m.swingup_time) if np.isfinite(m.swingup_time) else None,
                          "iae_alpha": float(m.iae_alpha), "u_energy_V2s": float(m.u_energy),
                          "theta_max_deg": float(np.rad2deg(m.theta_max))}  # fmt: skip
        runs[label] = res.trajectory

    # 3. the Monte Carlo sweep over the thesis's masses
    n = 16 if q else 1000
    sweeps = {}
    s_p = sweep_policy(pol, cfg, plant, dist, n=n, seed=1, duration=dur, chunk=n, plot=False)
    s_e = run_sweep(loop_e, plant, dist, n=n, seed=1, duration=dur, dt=cfg.dt, chunk=n, plot=False)
    for label, s in (("ES policy", s_p), ("energy+lqg", s_e)):
        k, acc = int(s["success"]), int(s["accepted"])
        lo, hi = wilson(k, acc)
        sweeps[label] = {"success": k, "accepted": acc, "rate": k / acc, "wilson95": [lo, hi]}

    res = {"preset": PRESET, "quick": q, "randomize": a.randomize, "env_config": {k: v for k, v in vars(cfg).items()},
           "training": {"generations": gens, "popsize": popsize, "episodes": episodes, "hidden": list(hidden), "lr": a.lr,
                        "seed": a.seed,
                        "wall_s": tr.wall_s, "compile_s": tr.compile_s, "env_steps": tr.env_steps,
                        "final_mean_fitness": tr.history["mean_fitness"][-1],
                        "final_mean_success": tr.history["mean_success"][-1], "history": tr.history},
           "nominal": nominal, "sweep": {"n": n, "dist": dist.names(), "seed": 1, "duration_s": dur, **sweeps},
           "wall_s": time.perf_counter() - t_all, "cpu_s": time.process_time() - c_all,
           "load_avg_before": load0, "load_avg_after": os.getloadavg()}  # fmt: skip
    (out / f"{name}.json").write_text(json.dumps(res, indent=1, default=float))

    fig, ax = plt.subplots(figsize=(6, 3.2))
    g = np.arange(1, gens + 1)
    ax.plot(g, tr.history["mean_fitness"], label="ES mean (the policy)")
    ax.plot(g, tr.history["pop_mean"], label="population mean", alpha=0.7)
    ax.plot(g, tr.history["pop_best"], label="population best", alpha=0.7)
    ax.set_xlabel("generation")
    ax.set_ylabel(f"episode return ({cfg.max_steps} steps)")
    ax.set_title(f"OpenAI-ES on the JAX env ({PRESET}{', randomized masses' if a.randomize else ''}): "
                 f"{tr.wall_s:.0f} s", fontsize=9)  # fmt: skip
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / f"{name}_training.png", dpi=110)
    plt.close(fig)

    fig, axs = plt.subplots(3, 1, figsize=(6.5, 6), sharex=True)
    for label, trj in runs.items():
        t, x, u = np.asarray(trj.t), np.asarray(trj.x), np.asarray(trj.u)
        ea = np.rad2deg((x[:, 2] - np.pi + np.pi) % (2 * np.pi) - np.pi)
        axs[0].plot(t, ea, label=label)
        axs[1].plot(t, np.rad2deg(x[:, 0]), label=label)
        axs[2].plot(t, u, label=label)
    axs[0].axhspan(-4, 4, color="0.85")
    axs[0].set_ylabel("wrap(α − π) [deg]")
    axs[1].set_ylabel("θ [deg]")
    axs[2].set_ylabel("V [V]")
    axs[2].set_xlabel("t [s]")
    axs[0].legend(fontsize=8)
    axs[0].set_title(f"Swing-up from hanging on {PRESET}, 2048-count encoders (ripjax.rollout)", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / f"{name}_swingup.png", dpi=110)
    plt.close(fig)

    pct = lambda v: f"{100 * v:.1f} %"  # noqa: E731
    lines = [f"# ES-trained swing-up + balance policy vs energy+LQG ({PRESET})", "",
             f"Generated by `experiments/rl_es_swingup.py{'' if PRESET == DEFAULT_PRESET else ' --preset ' + PRESET}"
             f"{' --randomize' if a.randomize else ''}`"
             + (" (--quick: not the documented numbers)" if q else "") + ". "
             f"Training: OpenAI-ES (evosax, Adam step {a.lr}, seed {a.seed}), MLP 6-{'-'.join(map(str, hidden))}-1, "
             f"population {popsize}, {episodes} episodes of "
             f"{cfg.duration:g} s per candidate, {gens} generations"
             + (", every episode's masses drawn from the thesis's ranges" if a.randomize else ", nominal plant")
             + f": {tr.wall_s:.0f} s wall ({tr.compile_s:.0f} s compile) on this machine, "
             f"{tr.env_steps / 1e6:.0f} M env steps. Final ES-mean return {tr.history['mean_fitness'][-1]:.0f}.", "",
             "## Nominal plant, from hanging, 5 s (`ripjax.rollout`)", "",
             "| controller | success | settled in band at [s] | swing-up time [s] | IAE α [rad s] | ∫V² [V² s] | max θ [deg] |",
             "|---|---|---|---|---|---|---|"]  # fmt: skip
    for label, r in nominal.items():
        sw = f"{r['swingup_time_s']:.2f}" if r["swingup_time_s"] is not None else "-"
        lines.append(f"| {label} | {r['success']} | {r['settling_time_s']:.2f} | {sw} | {r['iae_alpha']:.2f} | "
                     f"{r['u_energy_V2s']:.0f} | {r['theta_max_deg']:.0f} |")  # fmt: skip
    lines += ["", f"## Monte Carlo sweep: {n} plants, the thesis's mass ranges (`ripjax.sweep.run_sweep`)", "",
              "| controller | swing-up success | 95 % interval |", "|---|---|---|"]  # fmt: skip
    for label, r in sweeps.items():
        lines.append(f"| {label} | {pct(r['rate'])} ({r['success']}/{r['accepted']}) | "
                     f"[{pct(r['wilson95'][0])}, {pct(r['wilson95'][1])}] |")  # fmt: skip
    lines += ["", "Swing-up time: the start of the first 1 s stretch within 30 deg of upright (the policy's "
              "`mode`); energy+LQG: the supervisor's first 1 s engagement of the LQG.",
              f"Total: {res['wall_s']:.0f} s wall, {res['cpu_s']:.0f} s CPU (this process, all threads); "
              f"load average {load0[0]:.1f} before, {res['load_avg_after'][0]:.1f} after (2 cores shared with other jobs)."]  # fmt: skip
    text = "\n".join(lines) + "\n"
    (out / f"{name}.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
