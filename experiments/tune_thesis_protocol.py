"""The thesis's GA tuning protocol in ripjax, a large protocol, and GA against gradient tuning.

Run::

    python experiments/tune_thesis_protocol.py [--small] [--quick --out DIR]

``--small``: every part at small sizes, to check the script (numbers not for the docs).
``--quick`` (what the test suite runs): the committed tuned and thesis gains re-scored on
the nominal plant by the independent path of 3., compared with the committed numbers.

What it measures (printed, and saved to ``docs/results/tuning.json``; the convergence
figure goes to ``docs/results/ga_convergence.png``):

1. **Thesis protocol** (``ripjax tune`` with no arguments: PD swing-up gains of
   ``pd+lqr`` on rotpen, thesis bounds, GA population 30 x 20 generations, IAE over 5 s
   at 1 ms, nominal plant), run twice as a subprocess: the first run fills JAX's
   persistent compilation cache, the second is the "repeated run". Reported: compute
   time excluding compilation (from ``result.json``) and the whole command's wall time
   (measured here around the subprocess, and by the command itself since its process
   started).
2. **Large protocol**: population 4096 x 100 generations (~400 000 rollouts of 5 s at
   1 ms), float32 search, sharded over one XLA host device per core; compute time and
   rollout steps per second.
3. **Tuned versus the thesis's reported gains** (pendulum K_p 0.2, K_d 0.05; arm K_p 100,
   K_d 2.5), scored by an independent path (``ripjax.rollout`` of a loop built with
   those settings) on the nominal plant and on 64 perturbed plants.
4. **Wide space**: the same protocol over decades of every gain (space preset ``wide``).
5. **GA against gradient tuning**, same plant, same fitness, same budget of rollouts, for
   the nominal fitness and for a robust fitness (M = 64 perturbed plants and initial
   states, mean): final exact fitness, IAE, success rate, wall time, rollouts used; plus
   a hybrid (the GA for half the budget, the gradient from its best for the rest).
6. **The landscape**: the exact fitness along the smooth surrogate's steepest descent
   direction from the GA's best (why gradient steps help only within tiny neighbourhoods).

Timings depend on what else runs on the machine: the load average at each measurement is
recorded next to it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ripjax.parallel import set_host_device_count  # noqa: E402  (before JAX starts)

N_DEV = set_host_device_count()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import ripjax  # noqa: E402
from ripjax.closed_loop import build  # noqa: E402
from ripjax.controllers.swingup import THESIS_PD  # noqa: E402
from ripjax.batch import rollout_batch  # noqa: E402
from ripjax.cli.tune import enable_compilation_cache  # noqa: E402
from tuning.fitness import FitnessConfig, Problem, draw_scenarios  # noqa: E402
from tuning.ga import GAConfig  # noqa: E402
from tuning.grad import GradConfig, smooth_cost  # noqa: E402
from tuning.runner import device_info, tune, versions  # noqa: E402
from tuning.space import space_preset  # noqa: E402

sys.path.insert(0, str(ROOT / "experiments"))
from _results import add_quick_args, committed, out_dir, report  # noqa: E402

OUT = ROOT / "docs" / "results"
PRESET = "rotpen"


def load() -> float:
    return round(os.getloadavg()[0], 2)


def cli_run(out_dir: Path) -> dict:
    """``ripjax tune --out DIR`` (otherwise no arguments) as a subprocess, timed from outside."""
    t = time.perf_counter()
    cmd = [sys.executable, "-c", "import sys; from ripjax.cli import main; sys.exit(main())", "tune", "--out", str(out_dir)]
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    wall = time.perf_counter() - t
    if p.returncode:
        raise RuntimeError(p.stderr)
    res = json.loads((out_dir / "result.json").read_text())
    return {"wall_s_outside": wall, "result": res, "stdout": p.stdout}


def thesis_gains_scores(plant, cfg: FitnessConfig, values: dict, label: str) -> dict:
    """Exact scores of PD gains ``values`` (kp_theta, kd_theta, kp_alpha, kd_alpha) by an
    independent path: a loop built with those settings, ``rollout_batch`` over the
    scenarios, the penalty applied here."""
    loop = build("pd+lqr", plant, {"pd": values}, preset_name=PRESET)
    plants, x0s = draw_scenarios(plant, cfg)
    rc = loop.rollout_config(cfg.duration, dt=cfg.dt)
    m = rollout_batch(plants, loop.controller, loop.gains, jnp.asarray(x0s), rc).metrics
    iae = np.asarray(m.iae_alpha)
    succ = np.asarray(m.success)
    div = np.asarray(m.diverged)
    cost = iae + math.pi * cfg.duration * (1.0 - succ) + math.pi * cfg.duration * div
    sw = np.asarray(m.swingup_time)
    return {
        "label": label,
        "gains": {k: float(v) for k, v in values.items()},
        "fitness": float(cost.mean()),
        "iae_alpha": float(iae.mean()),
        "success_rate": float(succ.mean()),
        "diverged_rate": float(div.mean()),
        "swingup_time_median": float(np.median(sw)) if np.isfinite(np.median(sw)) else None,
        "scenarios": int(cfg.robust),
    }


def pd_values(best: dict) -> dict:
    return {k.split(".")[1]: v for k, v in best.items()}


def grad_steps_for_budget(budget: int, starts: int, m: int, eval_every: int) -> int:
    """The most steps whose rollouts (initial scoring, steps, exact scoring per chunk)
    fit in ``budget``."""
    k = 0
    while True:
        n = k + 1
        used = starts * m + n * starts * m + math.ceil(n / eval_every) * starts * m
        if used > budget:
            return k
        k = n


def summary_row(method: str, fitness: str, res: dict) -> dict:
    ex = res["best_exact"]
    return {
        "method": method,
        "fitness": fitness,
        "exact_fitness": ex["fitness"],
        "iae_alpha": ex["iae_alpha"],
        "success_rate": ex["success_rate"],
        "swingup_time": ex["swingup_time"],
        "wall_s": res["timing"]["wall_s"],
        "compute_s": res["timing"]["compute_s"],
        "compile_s": res["timing"]["compile_s_this_process"],
        "rollouts": res["rollouts"],
        "best": res["best"],
        "load": load(),
    }


def main(argv=None) -> int:
    ap = add_quick_args(argparse.ArgumentParser(description=__doc__.split("\n")[0]))
    ap.add_argument("--small", action="store_true", help="small sizes, to check the script (numbers not for the docs)")
    ap.add_argument("--skip-large", action="store_true")
    ap.add_argument("--timing-only", action="store_true",
                    help="rerun only the timings (1 and 2: the thesis protocol three times, the large protocol) and "
                         "update them in an existing tuning.json")  # fmt: skip
    args = ap.parse_args(argv)
    out = out_dir(args)
    if args.quick:
        return quick()
    enable_compilation_cache()
    if args.timing_only:
        return timing_only(out)
    results: dict = {"versions": versions(), "device": device_info(), "n_host_devices": N_DEV, "preset": PRESET}
    plant = ripjax.preset(PRESET)
    loop = build("pd+lqr", plant, preset_name=PRESET)
    nominal = FitnessConfig()
    robust = FitnessConfig(robust=64)

    # 1. the thesis protocol, via the command line, twice ------------------------------
    with tempfile.TemporaryDirectory() as tmp:
        first = cli_run(Path(tmp) / "first")
        rep = cli_run(Path(tmp) / "repeat")
    r = rep["result"]
    results["thesis_protocol"] = {
        "command": "ripjax tune",
        "first_run": {"wall_s_outside": first["wall_s_outside"], "timing": first["result"]["timing"]},
        "repeated_run": {"wall_s_outside": rep["wall_s_outside"], "timing": r["timing"], "load": load()},
        "best": r["best"],
        "best_exact": r["best_exact"],
        "history": r["history"],
        "rollouts": r["rollouts"],
    }
    print(f"[thesis protocol] repeated run: compute {r['timing']['compute_s']:.3f} s excluding compilation, "
          f"compile/load {r['timing']['compile_s']:.2f} s, whole command {rep['wall_s_outside']:.2f} s "
          f"(first run {first['wall_s_outside']:.2f} s); best IAE {r['best_exact']['iae_alpha']:.4g}, "
          f"success {r['best_exact']['success_rate']}")  # fmt: skip
    print(rep["stdout"])

    # 3. tuned versus the thesis's reported gains --------------------------------------
    tuned = pd_values(r["best"])
    comp = []
    for cfg, tag in ((nominal, "nominal"), (robust, "robust M=64")):
        comp.append({**thesis_gains_scores(plant, cfg, dict(THESIS_PD), "thesis reported"), "fitness_kind": tag})
        comp.append({**thesis_gains_scores(plant, cfg, tuned, "GA thesis protocol"), "fitness_kind": tag})
    results["thesis_vs_tuned"] = comp
    for c in comp:
        print(f"[gains] {c['label']:>20} {c['fitness_kind']:>12}: fitness {c['fitness']:.4g} IAE {c['iae_alpha']:.4g} "
              f"success {c['success_rate']:.3g} swing-up {c['swingup_time_median']}")  # fmt: skip

    # 6. why gradients struggle: the exact fitness along the surrogate's descent direction
    prob = Problem(loop, space_preset("thesis"), plant, nominal, preset_name=PRESET)
    z_best = np.asarray(prob.space.to_normalized(np.array([r["best"][n] for n in prob.space.names])))
    one = jax.tree_util.tree_map(lambda a: a[0], prob.plants)
    vg = jax.jit(jax.value_and_grad(lambda z: smooth_cost(prob, z, one, prob.x0s[0], segment=None)))
    exact = jax.jit(prob.fitness)
    _, g = vg(z_best)
    d = -np.asarray(g) / np.linalg.norm(np.asarray(g))
    line = []
    for t in (0.0, 1e-4, 3e-4, 1e-3, 3e-3, 1e-2, 3e-2):
        zz = np.clip(z_best + t * d, 0.0, 1.0)
        line.append({"step": t, "surrogate": float(vg(zz)[0]), "exact_fitness": float(exact(zz[None])[0])})
    results["line_search_from_ga_best"] = line
    print("[line search along -grad(surrogate) from the GA's best] " +
          ", ".join(f"{p['step']:g}: {p['exact_fitness']:.3f}" for p in line))  # fmt: skip

    # 2. the large protocol --------------------------------------------------------------
    if not args.skip_large:
        pop, gens = (512, 10) if args.small else (4096, 100)
        prob32 = Problem(loop, space_preset("thesis"), plant, FitnessConfig(dtype="float32"), preset_name=PRESET)
        res = tune(prob32, ga=GAConfig(pop_size=pop, generations=gens), seed=0, chunk=10)
        t = res["timing"]
        results["large_protocol"] = {
            "population": pop, "generations": gens, "search_dtype": "float32", "rollouts": res["rollouts"],
            "rollouts_computed": res["rollouts_computed"], "rollout_steps": res["rollout_steps"], "timing": t,
            "best": res["best"], "best_exact": res["best_exact"], "history": res["history"], "load": load(),
        }  # fmt: skip
        print(f"[large protocol] {pop} x {gens}: {res['rollouts']} rollouts, compute {t['compute_s']:.2f} s excluding "
              f"compilation (compile {t['compile_s_this_process']:.2f} s), {t['rollout_steps_per_s'] / 1e6:.1f} M "
              f"rollout steps/s; best IAE {res['best_exact']['iae_alpha']:.4g}")  # fmt: skip

    # 4. wide space ----------------------------------------------------------------------
    wide = Problem(loop, space_preset("wide"), plant, nominal, preset_name=PRESET)
    res = tune(wide, ga=GAConfig(), seed=0)
    results["wide_space"] = {"space": wide.space.to_dict(), "best": res["best"], "best_exact": res["best_exact"],
                             "history": res["history"], "rollouts": res["rollouts"]}  # fmt: skip
    print(f"[wide space] best IAE {res['best_exact']['iae_alpha']:.4g} success {res['best_exact']['success_rate']} "
          f"{res['best']}")  # fmt: skip

    # 5. GA against gradient, same budget ---------------------------------------------
    table = []
    curves = {}
    starts, every = 5, 10
    for cfg, tag in ((nominal, "nominal"), (robust, "robust M=64 (mean)")):
        prob = Problem(loop, space_preset("thesis"), plant, cfg, preset_name=PRESET)
        gcfg = GAConfig(generations=4 if args.small else 20)
        budget = gcfg.rollouts() * cfg.robust
        ga_res = tune(prob, ga=gcfg, seed=0)
        k = grad_steps_for_budget(budget, starts, cfg.robust, every)
        gr_res = tune(prob, method="grad", grad=GradConfig(starts=starts, steps=k, eval_every=every, learning_rate=0.1),
                      seed=0)  # fmt: skip
        table.append(summary_row("GA (pop 30, MATLAB defaults)", tag, ga_res))
        table.append({**summary_row(f"gradient (Adam, {starts} starts x {k} steps)", tag, gr_res), "steps": k})
        # hybrid: the GA for half the budget, then the gradient from the GA's best for the rest
        half = GAConfig(generations=max(1, gcfg.generations // 2))
        h_ga = tune(prob, ga=half, seed=0)
        k2 = grad_steps_for_budget(budget - half.rollouts() * cfg.robust, 1, cfg.robust, every)
        h_gr = tune(prob, method="grad", grad=GradConfig(starts=1, steps=k2, eval_every=every, learning_rate=0.01),
                    seed=0, initial_population=np.array([h_ga["best_normalized"]]))  # fmt: skip
        better = h_gr if h_gr["best_exact"]["fitness"] < h_ga["best_exact"]["fitness"] else h_ga
        row = summary_row(f"GA {half.generations} gens, then gradient 1 start x {k2} steps", tag, better)
        row.update(wall_s=h_ga["timing"]["wall_s"] + h_gr["timing"]["wall_s"],
                   compute_s=h_ga["timing"]["compute_s"] + h_gr["timing"]["compute_s"],
                   compile_s=h_ga["timing"]["compile_s_this_process"] + h_gr["timing"]["compile_s_this_process"],
                   rollouts=h_ga["rollouts"] + h_gr["rollouts"],
                   ga_half_exact_fitness=h_ga["best_exact"]["fitness"])  # fmt: skip
        table.append(row)
        per_gen = gcfg.n_children * cfg.robust
        curves[tag] = {
            "ga": {"rollouts": [cfg.robust * gcfg.pop_size + i * per_gen for i in range(len(ga_res["history"]["best"]))],
                   "best": ga_res["history"]["best"], "mean": ga_res["history"]["mean"]},
            "grad": {"rollouts": [starts * cfg.robust * (1 + s + (i if i else 0)) for i, s in
                                  enumerate(gr_res["history"]["steps"])],
                     "best": gr_res["history"]["best"], "mean": gr_res["history"]["mean"]},
        }  # fmt: skip
        for row in table[-3:]:
            print(f"[GA vs grad] {row['fitness']:>20} {row['method']:>36}: exact fitness {row['exact_fitness']:.4g} "
                  f"IAE {row['iae_alpha']:.4g} success {row['success_rate']:.3g} wall {row['wall_s']:.1f} s "
                  f"(compute {row['compute_s']:.1f} s) rollouts {row['rollouts']}")  # fmt: skip
        if cfg.robust > 1:  # the robust GA's gains, scored by the independent path
            vals = pd_values(ga_res["best"])
            for c2, t2 in ((nominal, "nominal"), (robust, "robust M=64")):
                results["thesis_vs_tuned"].append({**thesis_gains_scores(plant, c2, vals, "GA robust M=64"),
                                                   "fitness_kind": t2})  # fmt: skip
                c = results["thesis_vs_tuned"][-1]
                print(f"[gains] {c['label']:>20} {t2:>12}: fitness {c['fitness']:.4g} IAE {c['iae_alpha']:.4g} "
                      f"success {c['success_rate']:.3g}")  # fmt: skip
    results["ga_vs_grad"] = table
    results["curves"] = curves

    (out / "tuning.json").write_text(json.dumps(results, indent=2))
    figure(results, out / "ga_convergence.png")
    print(f"wrote {out / 'tuning.json'} and {out / 'ga_convergence.png'}")
    return 0


def quick() -> int:
    """Re-score the committed nominal rows of 3. (the thesis's and the GA's gains)."""
    saved = [c for c in committed("tuning")["thesis_vs_tuned"] if c["fitness_kind"] == "nominal"]
    plant = ripjax.preset(PRESET)
    fresh = [{**thesis_gains_scores(plant, FitnessConfig(), c["gains"], c["label"]), "fitness_kind": "nominal"}
             for c in saved]  # fmt: skip
    return report("tuning", {"thesis_vs_tuned": fresh}, {"thesis_vs_tuned": saved})


def timing_only(out: Path) -> int:
    """Rerun the timings on a quiet machine: the thesis protocol (one run to fill the
    cache, then three repeated runs: median), and the large protocol."""
    path = out / "tuning.json"
    results = json.loads(path.read_text())
    with tempfile.TemporaryDirectory() as tmp:
        cli_run(Path(tmp) / "warm")
        reps = [cli_run(Path(tmp) / f"r{i}") for i in range(3)]
    walls = sorted(r["wall_s_outside"] for r in reps)
    comp = sorted(r["result"]["timing"]["compute_s"] for r in reps)
    inside = sorted(r["result"]["timing"]["command_wall_s"] for r in reps)
    results["thesis_protocol"]["repeated_runs_quiet"] = {
        "wall_s_outside": walls, "compute_s": comp, "command_wall_s": inside, "load": load(),
        "median_wall_s_outside": walls[1], "median_compute_s": comp[1],
    }  # fmt: skip
    print(f"[thesis protocol, 3 repeated runs] compute {comp} s, whole command {walls} s (load {load()})")
    plant = ripjax.preset(PRESET)
    loop = build("pd+lqr", plant, preset_name=PRESET)
    prob32 = Problem(loop, space_preset("thesis"), plant, FitnessConfig(dtype="float32"), preset_name=PRESET)
    res = tune(prob32, ga=GAConfig(pop_size=4096, generations=100), seed=0, chunk=10)
    t = res["timing"]
    results["large_protocol_quiet"] = {"timing": t, "rollouts": res["rollouts"], "load": load(),
                                       "best_exact": res["best_exact"]}  # fmt: skip
    print(f"[large protocol] compute {t['compute_s']:.2f} s (compile {t['compile_s_this_process']:.2f} s), "
          f"{t['rollout_steps_per_s'] / 1e6:.1f} M steps/s (load {load()})")  # fmt: skip
    path.write_text(json.dumps(results, indent=2))
    return 0


def figure(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    ax = axes[0]
    h = results["thesis_protocol"]["history"]
    ax.plot(h["best"], "k-", label="best")
    ax.plot(h["mean"], "r:", label="mean")
    thesis = [c for c in results["thesis_vs_tuned"] if c["label"] == "thesis reported" and c["fitness_kind"] == "nominal"]
    if thesis:
        ax.axhline(thesis[0]["fitness"], color="tab:blue", ls="--", label="thesis's reported gains")
    ax.set(xlabel="generation", ylabel="fitness (IAE + penalty)", title="thesis protocol: GA 30 x 20 (rotpen)")
    ax.legend()
    ax = axes[1]
    if "large_protocol" in results:
        h = results["large_protocol"]["history"]
        ax.plot(h["best"], "k-", label="best")
        ax.plot(h["mean"], "r:", label="mean")
        lp = results["large_protocol"]
        ax.set(title=f"large protocol: GA {lp['population']} x {lp['generations']}", xlabel="generation")
        ax.set_yscale("log")
        ax.legend()
    ax = axes[2]
    for tag, c in results["curves"].items():
        ax.plot(c["ga"]["rollouts"], c["ga"]["best"], "-", label=f"GA, {tag}")
        ax.plot(c["grad"]["rollouts"], c["grad"]["best"], "--", label=f"gradient, {tag}")
    ax.set(xlabel="rollouts", ylabel="best exact fitness", title="GA vs gradient, same budget")
    ax.set_xscale("log")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    raise SystemExit(main())
