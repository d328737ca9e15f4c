"""From the fit to robust design: identified plant -> sweep over its posterior -> robust tune.

The plant is the QUBE-Servo 2 swing-up unit as fitted to its three logs
(``experiments/identify_qube.py``, "all three logs", :func:`plant`); ``docs/results/identify_qube2_posterior.toml`` is what that fit leaves
uncertain (a joint normal over its fitted fields). (The ``qube2`` preset is now a fit of two
units, ``experiments/identify_units.py``; its spread between units is the ``qube2-units``
distribution preset.) Here, with the loops' ``qube2`` defaults:

1. the default ``energy+lqg`` loop on that plant is swept over 1000 plants drawn from that
   posterior (swing-up from hanging, ``alpha ~ U(-0.1, 0.1)``, 5 s);
2. the swing-up and switching settings (``energy.mu``, ``energy.a_max``, ``energy.e_ref``,
   ``supervisor.alpha_switch``) are tuned by the GA with a robust fitness: the mean over 32
   plants drawn from the same posterior (``ripjax tune --robust 32 --dist ...``);
3. the tuned loop is swept over the same 1000 plants (the same seed: the same draws).

Success = upright within 4 deg over the last second, never diverged. Outputs:
``docs/results/identify_robust.{json,md}``. Run: ``python experiments/identify_robust.py``
(about a minute and a half on 2 cores).

``--quick --out DIR`` (what the tests run) recomputes an exact slice of the committed run
and compares it with ``docs/results/identify_robust.json``: both loops (the default and the
committed tuned settings) swept over the first 100 of the same 1000 draws (a sample's plant
depends on its global index only, so these are the full sweep's first 100 plants; the full
run records their success counts as ``first_successes``), and the committed GA best
(``best_normalized``) re-scored by the same robust fitness (``fitness_best``). No GA runs.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import ripjax  # noqa: E402
from ripjax.closed_loop import build  # noqa: E402
from ripjax.distributions import load_dist  # noqa: E402
from ripjax.sweep import run_sweep  # noqa: E402
from ripjax.sweep.writer import read_samples  # noqa: E402
from tuning import FitnessConfig, GAConfig, Problem, tune  # noqa: E402
from tuning.space import SearchSpace, Setting  # noqa: E402
from _results import OUT, add_quick_args, committed, out_dir, report, write_results  # noqa: E402

POSTERIOR = OUT / "identify_qube2_posterior.toml"
LOOP = "energy+lqg"


def plant():
    """The swing-up unit's fit that :data:`POSTERIOR` describes (``identify_qube.json``, all logs, 4 digits)."""
    import json

    fit = json.loads((OUT / "identify_qube.json").read_text())["qube2"]["all_logs"]["values"]
    return ripjax.preset("qube2-courseware")._replace(**{f: float(f"{v:.4g}") for f, v in fit.items()})
N, POP, GENS, ROBUST = 1000, 32, 10, 32
N_FIRST = 100  # the quick run's slice: the first N_FIRST draws of the sweeps


def space(p) -> SearchSpace:
    e_up = float(ripjax.dynamics.upright_energy(p))
    return SearchSpace((
        Setting("energy.mu", 100.0, 1e6, "log"),
        Setting("energy.a_max", 10.0, 200.0, "log"),
        Setting("energy.e_ref", 0.8 * e_up, 1.2 * e_up, "lin"),
        Setting("supervisor.alpha_switch", 0.2, 0.8, "lin"),
    ))  # fmt: skip


def sweep_rate(loop, p, n: int) -> dict:
    """Success counts of ``loop`` over the first ``n`` posterior draws (seed 0), and among
    the first :data:`N_FIRST` of them (``first_successes``)."""
    with tempfile.TemporaryDirectory(prefix="identify-robust-") as tmp:
        s = run_sweep(loop, p, load_dist(POSTERIOR), n=n, seed=0, duration=5.0, dtype="float64", plot=False,
                      out=tmp, fmt="csv")  # fmt: skip
        rows = read_samples(Path(tmp) / "samples.csv")
    first = int(np.sum(rows["success"][rows["index"] < N_FIRST]))
    return dict(success=s["success"], accepted=s["accepted"], rejected=s["rejected"], rate=s["success_rate"],
                ci95=list(s["success_wilson95"]), first_successes=first)


def problem(p, loop0) -> Problem:
    """The robust fitness: the mean cost over ``ROBUST`` plants drawn from the posterior."""
    fit = FitnessConfig(robust=ROBUST, scenario_dist=POSTERIOR.read_text(), x0=(0.0, 0.0, 0.05, 0.0))
    return Problem(loop0, space(p), p, fit, preset_name="qube2")


def settings(best: dict) -> dict:
    """``{"table.key": value}`` -> ``{table: {key: value}}`` (the loop's override tables)."""
    over: dict = {}
    for k, v in best.items():
        t, key = k.split(".", 1)
        over.setdefault(t, {})[key] = float(v)
    return over


def run(n: int = N, pop: int = POP, gens: int = GENS) -> dict:
    p = plant()
    loop0 = build(LOOP, p, preset_name="qube2")
    t0 = time.perf_counter()
    untuned = sweep_rate(loop0, p, n)
    result = tune(problem(p, loop0), ga=GAConfig(pop_size=pop, generations=gens), seed=0)
    over = settings(result["best"])
    tuned = sweep_rate(build(LOOP, p, over, preset_name="qube2"), p, n)
    return dict(loop=LOOP, n=n, n_first=N_FIRST, ga={"pop": pop, "generations": gens, "robust": ROBUST},
                default=loop0.config, tuned_settings=over, best_normalized=[float(v) for v in result["best_normalized"]],
                fitness_best=float(result["best_fitness"]), untuned=untuned, tuned=tuned,
                wall_s=time.perf_counter() - t0)  # fmt: skip


def quick(out: Path) -> int:
    """The committed run's slice (module docstring), recomputed and compared."""
    import json

    import jax.numpy as jnp

    saved = committed("identify_robust")
    p = plant()
    loop0 = build(LOOP, p, preset_name="qube2")
    first = {}
    for label, loop in (("untuned", loop0), ("tuned", build(LOOP, p, saved["tuned_settings"], preset_name="qube2"))):
        s = run_sweep(loop, p, load_dist(POSTERIOR), n=N_FIRST, seed=0, duration=5.0, dtype="float64", plot=False)
        first[label] = {"first_successes": int(s["success"])}
    z = jnp.asarray([saved["best_normalized"]], jnp.float64)
    f = float(np.asarray(problem(p, loop0).fitness(z))[0])
    fresh = {"n_first": N_FIRST, "default": loop0.config, **first, "fitness_best": f}
    (out / "identify_robust_quick.json").write_text(json.dumps(fresh, indent=1))
    return report("identify_robust", fresh)


def table(r: dict) -> str:
    u, t = r["untuned"], r["tuned"]
    lines = ["# Identified plant -> posterior sweep -> robust tune (`experiments/identify_robust.py`)", "",
             f"`{r['loop']}` on the QUBE-Servo 2 swing-up unit's fit (`identify_qube.md`, all three logs), swing-up from hanging, over {r['n']} plants drawn from "
             "the identification's posterior (`identify_qube2_posterior.toml`).", "",
             "| loop | success | rate | 95 % interval (Wilson) |", "|---|---|---|---|",
             f"| default settings | {u['success']} / {u['accepted']} | {u['rate']:.1%} | "
             f"[{u['ci95'][0]:.1%}, {u['ci95'][1]:.1%}] |",
             f"| robust-tuned (GA {r['ga']['pop']} x {r['ga']['generations']}, M = {r['ga']['robust']}) | "
             f"{t['success']} / {t['accepted']} | {t['rate']:.1%} | [{t['ci95'][0]:.1%}, {t['ci95'][1]:.1%}] |", "",
             "Tuned settings: " + ", ".join(f"`{tb}.{k}` = {v:.4g}" for tb, kv in r["tuned_settings"].items()
                                            for k, v in kv.items()) + ".", "",
             f"Rejected draws (a fitted field outside its rule, e.g. negative friction): {u['rejected']}. "
             f"Wall time {r['wall_s']:.0f} s.", "",
             f"What `--quick` recomputes (the tests): of the first {r['n_first']} draws, {u['first_successes']} "
             f"(default) and {t['first_successes']} (tuned) succeed; the GA's best re-scored gives the fitness "
             f"{r['fitness_best']:.6g}."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    args = add_quick_args(argparse.ArgumentParser(description=__doc__.splitlines()[0])).parse_args(argv)
    out = out_dir(args)
    if args.quick:
        return quick(out)
    r = run()
    write_results("identify_robust", r, table(r), out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
