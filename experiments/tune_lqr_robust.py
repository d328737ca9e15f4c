"""LQR weights for robust balance: CMA-ES and the GA against the shipped default weights.

Problem (b) of issue 13: the ``lqg`` loop on ``rotpen``, the search space ``lqr-robust``
(``lqr.Q0`` .. ``Q3``, ``lqr.R``, log scale) and its robust fitness: 64 plants drawn from
the thesis's Table 7.1 mass and length ranges (distribution preset ``thesis``), each from
the thesis's 15.66 degree tilt (plus the default initial-state spread), 3 s, the mean over
the plants of ``IAE(alpha) + pi T [not success] + pi T [diverged]``: exactly what
``ripjax tune --controller lqg --space lqr-robust --method cmaes`` optimizes. The default
weights (``Q = diag(10, 0, 10, 0)``, ``R = 1``) are scored on the same 64 plants (a space
of ``lqr.R`` alone, evaluated at the default ``R``: the design is the default one).

Both methods get the same budget (``--pop`` candidates x ``--gens`` generations; the GA's
elites are not re-evaluated, so it evaluates slightly fewer) and ``--seeds`` seeds each.
Reported: the default's fitness and success rate, per method the median, min and max
final fitness over the seeds, the median success rate of the best, the median number of
rollouts to beat the default, and wall times. The gradient tuner is not compared here
(see docs/tuning.md).

``python experiments/tune_lqr_robust.py [--quick] [--out DIR]``: ``--quick`` (what the
test runs): 4 plants, 0.5 s, population 4 x 1 generation, 1 seed.
Writes ``docs/results/tune_lqr_robust.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import ripjax  # noqa: E402
from ripjax.closed_loop import build  # noqa: E402
from ripjax.distributions import dist_preset_text  # noqa: E402
from tuning.cmaes import CMAESConfig  # noqa: E402
from tuning.fitness import FitnessConfig, Problem  # noqa: E402
from tuning.ga import GAConfig  # noqa: E402
from tuning.runner import tune  # noqa: E402
from tuning.space import PRESET_FITNESS, SearchSpace, Setting, space_preset  # noqa: E402

PRESET, CONTROLLER = "rotpen", "lqg"


def problems(robust: int, duration: float):
    plant = ripjax.preset(PRESET)
    loop = build(CONTROLLER, plant, preset_name=PRESET)
    pf = PRESET_FITNESS["lqr-robust"]
    fc = FitnessConfig(robust=robust, duration=duration, x0=pf["x0"], scenario_dist=dist_preset_text(pf["dist_preset"]))
    tuned = Problem(loop, space_preset("lqr-robust", CONTROLLER, plant), plant, fc, preset_name=PRESET)
    r0 = loop.config["lqr"]["R"]
    default = Problem(loop, SearchSpace((Setting("lqr.R", r0 / 10, r0 * 10, "log"),)), plant, fc, preset_name=PRESET)
    z0 = default.space.to_normalized([r0])[None]
    return tuned, default, z0, loop


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seeds", type=int, default=None)
    ap.add_argument("--pop", type=int, default=None)
    ap.add_argument("--gens", type=int, default=None)
    ap.add_argument("--out", type=Path, default=None, help="folder for the results (default docs/results)")
    a = ap.parse_args(argv)
    q = a.quick
    robust, duration = (4, 0.5) if q else (64, 3.0)
    pop, gens, seeds = a.pop or (4 if q else 16), a.gens or (1 if q else 10), a.seeds or (1 if q else 10)
    tuned, default, z0, loop = problems(robust, duration)
    d = default.details(z0)
    base = {"fitness": float(d["fitness"][0]), "success_rate": float(d["success_rate"][0]),
            "Q": loop.config["lqr"]["Q"], "R": loop.config["lqr"]["R"]}  # fmt: skip
    runs = {"cmaes": [], "ga": []}
    for method in runs:
        for seed in range(seeds):
            t = time.perf_counter()
            if method == "cmaes":
                res = tune(tuned, method="cmaes", cmaes=CMAESConfig(pop_size=pop, generations=gens), seed=seed)
                per_gen = pop
            else:
                ga = GAConfig(pop_size=pop, generations=gens)
                res = tune(tuned, method="ga", ga=ga, seed=seed)
                per_gen = ga.n_children
            hist = np.asarray(res["history"]["best"], float)
            first = 1 if method == "cmaes" else pop  # generation 0: the mean (CMA-ES), the population (GA)
            beat = np.flatnonzero(hist < base["fitness"])
            runs[method].append({
                "seed": seed, "fitness": res["best_exact"]["fitness"], "success_rate": res["best_exact"]["success_rate"],
                "best": res["best"], "history": res["history"]["best"], "rollouts": res["rollouts"],
                "rollouts_to_beat_default": None if beat.size == 0 else int((first + beat[0] * per_gen) * robust),
                "wall_s": time.perf_counter() - t, "compute_s": res["timing"]["compute_s"],
            })  # fmt: skip
    summary = {}
    for method, rs in runs.items():
        f = np.array([r["fitness"] for r in rs])
        beat = [r["rollouts_to_beat_default"] for r in rs if r["rollouts_to_beat_default"] is not None]
        summary[method] = {"median": float(np.median(f)), "min": float(f.min()), "max": float(f.max()),
                           "success_median": float(np.median([r["success_rate"] for r in rs])),
                           "beats_default": int(np.sum(f < base["fitness"])), "seeds": len(rs),
                           "rollouts_to_beat_default_median": None if not beat else float(np.median(beat)),
                           "wall_s_median": float(np.median([r["wall_s"] for r in rs])),
                           "rollouts": rs[0]["rollouts"]}  # fmt: skip
    res = {"preset": PRESET, "controller": CONTROLLER, "robust": robust, "duration_s": duration, "pop": pop,
           "generations": gens, "seeds": seeds, "quick": q, "default": base, "summary": summary, "runs": runs,
           "device": str(__import__("jax").devices()[0])}  # fmt: skip
    lines = [f"# LQR weights for robust balance ({CONTROLLER} on {PRESET}, {robust} plants of the thesis's ranges, "
             f"15.66 deg tilt, {duration:g} s)", "",
             f"Default weights Q = diag{tuple(base['Q'])}, R = {base['R']:g}: robust fitness {base['fitness']:.4f}, "
             f"success rate {base['success_rate']:.3f}.", "",
             f"Budget per run: population {pop} x {gens} generations; {seeds} seed(s) per method.", "",
             "| method | median fitness | min | max | median success rate | runs beating the default | "
             "median rollouts to beat it | median wall [s] |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for m, s in summary.items():
        rb = "-" if s["rollouts_to_beat_default_median"] is None else f"{s['rollouts_to_beat_default_median']:.0f}"
        lines.append(f"| {m} | {s['median']:.4f} | {s['min']:.4f} | {s['max']:.4f} | {s['success_median']:.3f} | "
                     f"{s['beats_default']}/{s['seeds']} | {rb} | {s['wall_s_median']:.1f} |")  # fmt: skip
    text = "\n".join(lines) + "\n"
    if a.out is None:
        from _results import OUT, write_results

        write_results("tune_lqr_robust" + ("_quick" if q else ""), res, text)
        if not q:
            plot(res, OUT / "tune_lqr_robust.png")
    else:
        a.out.mkdir(parents=True, exist_ok=True)
        (a.out / "tune_lqr_robust.json").write_text(json.dumps(res, indent=1))
        print(text)
    return res


def plot(res: dict, path: Path) -> None:
    """Best-so-far robust fitness against rollouts: every seed (thin) and the median (thick)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4))
    m, pop = res["robust"], res["pop"]
    for method, color in (("cmaes", "tab:blue"), ("ga", "tab:orange")):
        hs = np.array([r["history"] for r in res["runs"][method]], float)
        if method == "cmaes":
            x = m * (1 + pop * np.arange(hs.shape[1]))
        else:
            x = m * (pop + GAConfig(pop_size=pop, generations=res["generations"]).n_children * np.arange(hs.shape[1]))
        for h in hs:
            ax.plot(x, h, color=color, lw=0.5, alpha=0.4)
        ax.plot(x, np.median(hs, axis=0), color=color, lw=2, label=f"{method} (median of {len(hs)} seeds)")
    ax.axhline(res["default"]["fitness"], color="k", ls="--", lw=1, label="default weights")
    ax.set_xlabel("rollouts")
    ax.set_ylabel("robust fitness (mean over 64 plants)")
    ax.set_yscale("log")
    ax.legend()
    ax.set_title("LQR weights, lqg on rotpen, thesis mass ranges")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
