"""Experiment 4: GA tuning convergence (thesis Sec. 7.3, Fig. 7.21).

The thesis tunes its four PD swing-up gains with MATLAB's ``ga`` (its Appendix D:
``x = (Kpal, Kdal, Kpth, Kdth)``, ``LB = 1e-4``, ``UB = (15, 15, 3, 3)``, population 30,
20 generations, IAE objective) and reports a final best fitness of 1.49034 and a mean of
1.65403 (Fig. 7.21). Here the same protocol runs through ripjax's tuner
(:mod:`tuning`): the ``thesis`` search space, ``GAConfig(pop_size=30, generations=20)``
(MATLAB ``ga``'s defaults otherwise: 5 % elites, crossover fraction 0.8, stochastic
uniform selection, scattered crossover), the default fitness (IAE of ``wrap(alpha - pi)``
over 5 s from ``alpha = 0.05 rad``, plus a penalty ``pi T`` when the pendulum is not
upright over the last second), seed 0, on ``rotpen`` and ``qube2`` with the ``pd+lqr``
loop.

The thesis's numbers cannot be compared one to one: its error signal ``e`` is not defined
(errata G2), its plant equations differ (errata K-L) and it penalizes nothing; the
comparison is the shape of the curves. The table reports the best candidate's exact
(float64) metrics, which say whether it swings up.

Outputs (``docs/results/``): ``exp4_<preset>_ga.png`` (Fig. 7.21) and ``.csv``,
``exp4_<preset>_best.png`` (the best candidate's rollout) and ``.csv``,
``exp4_ga_convergence.md`` (table) and ``.json`` (each run's ``tune`` result).

Run: ``python experiments/exp4_ga_convergence.py`` (about 30 s on 2 cores). ``--quick --out
DIR`` (what the test suite runs): on ``qube2``, the first 2 generations of the same GA
(the committed history's first entries) and the committed best candidate's exact metrics,
recomputed by a plain ``rollout`` of a loop built with its gains; compared with the
committed numbers.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # the tuning package of this checkout

import jax.numpy as jnp  # noqa: E402

import ripjax  # noqa: E402
from ripjax.closed_loop import build  # noqa: E402
from ripjax.engine import rollout  # noqa: E402
from ripjax.viz import figures as F  # noqa: E402
from tuning import FitnessConfig, GAConfig, Problem, space_preset, tune  # noqa: E402
from _results import add_quick_args, committed, out_dir, report, write_results  # noqa: E402  (experiments/_results.py)

PRESETS = ("rotpen", "qube2")
CONTROLLER = "pd+lqr"
THESIS_BEST, THESIS_MEAN = 1.49034, 1.65403
GA = GAConfig(pop_size=30, generations=20)
SEED = 0


def best_rollout(preset: str, best: dict, fit: FitnessConfig):
    """A plain rollout of the loop built with the candidate ``best`` (``{"pd.kp_theta": ...}``)."""
    p = ripjax.preset(preset)
    table = CONTROLLER.split("+")[0]
    gains = {k.split(".", 1)[1]: v for k, v in best.items() if k.startswith(f"{table}.")}
    loop = build(CONTROLLER, p, {table: gains}, preset_name=preset)
    cfg = loop.rollout_config(fit.duration, dt=fit.dt, save_every=1)
    return rollout(p, loop.controller, loop.gains, jnp.asarray(fit.x0, jnp.float64), cfg)


def run(preset: str, out, ga: GAConfig = GA) -> dict:
    p = ripjax.preset(preset)
    loop = build(CONTROLLER, p, preset_name=preset)
    fit = FitnessConfig()
    problem = Problem(loop, space_preset("thesis", CONTROLLER), p, fit, preset_name=preset)
    result = tune(problem, ga=ga, seed=SEED)
    if ga != GA:
        return result
    res = best_rollout(preset, result["best"], fit)  # for the figure
    h = result["history"]
    F.ga_convergence(h["best"], h["mean"], out / f"exp4_{preset}_ga", thesis_best=THESIS_BEST, thesis_mean=THESIS_MEAN,
                     title=f"{preset}, {CONTROLLER}: GA on the thesis's space, population 30 (thesis Fig. 7.21)",
                     ylabel="fitness: IAE α [rad s] + π T if not upright")  # fmt: skip
    label = ", ".join(f"{k.split('.', 1)[1]} = {v:.3g}" for k, v in result["best"].items())
    F.time_responses({f"best: {label}": res}, out / f"exp4_{preset}_best", signals=("alpha", "theta", "u"),
                     title=f"{preset}: rollout of the GA's best candidate (fitness {result['best_fitness']:.4g})")  # fmt: skip
    return result


def quick(out) -> int:
    """The committed run's first generations and its best candidate's metrics, recomputed."""
    preset, gens = "qube2", 2
    saved = committed("exp4_ga_convergence")["runs"][preset]
    r = run(preset, out, GAConfig(pop_size=GA.pop_size, generations=gens))
    m = best_rollout(preset, saved["best"], FitnessConfig()).metrics
    # the mutation scale shrinks over a run's G generations (MATLAB's shrink: generation g
    # mutates with 1 - g/G), so a shorter run equals the full one up to its generation 1
    h = {k: r["history"][k][:gens] for k in ("best", "mean")}
    fresh = {"history": h, "best_exact": {
        "iae_alpha": float(m.iae_alpha), "iae_theta": float(m.iae_theta), "u_energy": float(m.u_energy),
        "success_rate": float(m.success), "swingup_time": float(m.swingup_time)}}  # fmt: skip
    (out / "exp4_ga_convergence_quick.json").write_text(__import__("json").dumps(fresh, indent=1))
    want = {"history": {k: saved["history"][k][: len(v)] for k, v in h.items()}, "best_exact": saved["best_exact"]}
    return report("exp4_ga_convergence", fresh, want, rtol=1e-7)


def main(argv=None) -> int:
    args = add_quick_args(argparse.ArgumentParser(description=__doc__.splitlines()[0])).parse_args(argv)
    out = out_dir(args)
    if args.quick:
        return quick(out)
    t0 = time.perf_counter()
    results = {preset: run(preset, out) for preset in PRESETS}
    wall = time.perf_counter() - t0
    write_results("exp4_ga_convergence", {"runs": results, "wall_s": wall}, table(results), out)
    print(f"experiment 4 done in {wall:.1f} s")
    return 0


def table(results: dict) -> str:
    lines = [
        "# Experiment 4: GA tuning convergence (thesis Fig. 7.21)",
        "",
        f"`{CONTROLLER}`, the thesis's GA space (Appendix D bounds), population {GA.pop_size}, "
        f"{GA.generations} generations,",
        "seed 0, fitness = IAE of wrap(α − π) over 5 s from α = 0.05 rad + π·T when not upright over the",
        "last second. Generated by `experiments/exp4_ga_convergence.py` (ripjax's `tuning` package).",
        "",
        "| run | best fitness (final) | mean fitness (final) | best gains | swings up | IAE α [rad s] "
        "| rollouts | compute [s] | compile [s] |",
        "|---|---|---|---|---|---|---|---|---|",
        f"| thesis (MATLAB `ga`, its plant) | {THESIS_BEST} | {THESIS_MEAN} | K_pα = 0.2, K_dα = 0.05, K_pθ = 100, "
        "K_dθ = 2.5 (reported) | claimed | — | 600 | \"up to an hour\" | — |",
    ]
    for preset, r in results.items():
        h = r["history"]
        ex = r["best_exact"]
        gains = ", ".join(f"{k.split('.', 1)[1]} = {v:.3g}" for k, v in r["best"].items())
        sw = "yes" if ex.get("success_rate", 0) > 0 else "no"
        lines.append(
            f"| ripjax, `{preset}` | {h['best'][-1]:.5g} | {h['mean'][-1]:.5g} | {gains} | {sw} | {ex['iae_alpha']:.4g} "
            f"| {r['rollouts']} | {r['timing']['compute_s']:.2f} | {r['timing']['compile_s']:.1f} |"
        )
    lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
