"""From the fit to robust design: identified plant -> sweep over its posterior -> robust tune.

The ``qube2`` preset is the QUBE-Servo 2 identified from real logs
(``experiments/identify_qube.py``); ``docs/results/identify_qube2_posterior.toml`` is what
that fit leaves uncertain (a joint normal over the seven fitted fields). Here:

1. the default ``energy+lqg`` loop on ``qube2`` is swept over 1000 plants drawn from that
   posterior (swing-up from hanging, ``alpha ~ U(-0.1, 0.1)``, 5 s);
2. the swing-up and switching settings (``energy.mu``, ``energy.a_max``, ``energy.e_ref``,
   ``supervisor.alpha_switch``) are tuned by the GA with a robust fitness: the mean over 32
   plants drawn from the same posterior (``ripjax tune --robust 32 --dist ...``);
3. the tuned loop is swept over the same 1000 plants (the same seed: the same draws).

Success = upright within 4 deg over the last second, never diverged. Outputs:
``docs/results/identify_robust.{json,md}``. Run: ``python experiments/identify_robust.py``
(about a minute on 2 cores); ``--quick`` (100 plants, a 2-generation GA) is what the tests run.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import ripjax  # noqa: E402
from ripjax.closed_loop import build  # noqa: E402
from ripjax.distributions import load_dist  # noqa: E402
from ripjax.sweep import run_sweep  # noqa: E402
from tuning import FitnessConfig, GAConfig, Problem, tune  # noqa: E402
from tuning.space import SearchSpace, Setting  # noqa: E402
from _results import OUT, write_results  # noqa: E402

POSTERIOR = OUT / "identify_qube2_posterior.toml"
LOOP = "energy+lqg"


def space(p) -> SearchSpace:
    e_up = float(ripjax.dynamics.upright_energy(p))
    return SearchSpace((
        Setting("energy.mu", 100.0, 1e6, "log"),
        Setting("energy.a_max", 10.0, 200.0, "log"),
        Setting("energy.e_ref", 0.8 * e_up, 1.2 * e_up, "lin"),
        Setting("supervisor.alpha_switch", 0.2, 0.8, "lin"),
    ))  # fmt: skip


def sweep_rate(loop, p, n: int) -> dict:
    s = run_sweep(loop, p, load_dist(POSTERIOR), n=n, seed=0, duration=5.0, dtype="float64", plot=False)
    return dict(success=s["success"], accepted=s["accepted"], rejected=s["rejected"], rate=s["success_rate"],
                ci95=list(s["success_wilson95"]))


def run(n: int, pop: int, gens: int) -> dict:
    p = ripjax.preset("qube2")
    loop0 = build(LOOP, p, preset_name="qube2")
    t0 = time.perf_counter()
    untuned = sweep_rate(loop0, p, n)
    fit = FitnessConfig(robust=32, scenario_dist=POSTERIOR.read_text(), x0=(0.0, 0.0, 0.05, 0.0))
    problem = Problem(loop0, space(p), p, fit, preset_name="qube2")
    result = tune(problem, ga=GAConfig(pop_size=pop, generations=gens), seed=0)
    over: dict = {}
    for k, v in result["best"].items():
        t, key = k.split(".", 1)
        over.setdefault(t, {})[key] = float(v)
    tuned = sweep_rate(build(LOOP, p, over, preset_name="qube2"), p, n)
    return dict(loop=LOOP, n=n, ga={"pop": pop, "generations": gens, "robust": 32}, default=loop0.config,
                tuned_settings=over, fitness_best=float(result["best_fitness"]), untuned=untuned, tuned=tuned, wall_s=time.perf_counter() - t0)  # fmt: skip


def table(r: dict) -> str:
    u, t = r["untuned"], r["tuned"]
    lines = ["# Identified plant -> posterior sweep -> robust tune (`experiments/identify_robust.py`)", "",
             f"`{r['loop']}` on the identified `qube2`, swing-up from hanging, over {r['n']} plants drawn from "
             "the identification's posterior (`identify_qube2_posterior.toml`).", "",
             "| loop | success | rate | 95 % interval (Wilson) |", "|---|---|---|---|",
             f"| default settings | {u['success']} / {u['accepted']} | {u['rate']:.1%} | "
             f"[{u['ci95'][0]:.1%}, {u['ci95'][1]:.1%}] |",
             f"| robust-tuned (GA {r['ga']['pop']} x {r['ga']['generations']}, M = {r['ga']['robust']}) | "
             f"{t['success']} / {t['accepted']} | {t['rate']:.1%} | [{t['ci95'][0]:.1%}, {t['ci95'][1]:.1%}] |", "",
             "Tuned settings: " + ", ".join(f"`{tb}.{k}` = {v:.4g}" for tb, kv in r["tuned_settings"].items()
                                            for k, v in kv.items()) + ".", "",
             f"Rejected draws (a fitted field outside its rule, e.g. negative friction): {u['rejected']}. "
             f"Wall time {r['wall_s']:.0f} s."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="100 plants, GA 8 x 2; results not written")
    args = ap.parse_args(argv)
    r = run(100, 8, 2) if args.quick else run(1000, 32, 10)
    if args.quick:
        print(table(r))
    else:
        write_results("identify_robust", r, table(r))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
