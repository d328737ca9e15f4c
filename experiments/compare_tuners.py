"""GA, CMA-ES and the gradient tuner at equal rollout budgets, 10 seeds each, on three problems.

Item 4 of issue 13. Five methods, all through ``tuning.runner.tune``:

- ``ga``: the GA (``tuning.ga``) with the whole budget;
- ``cmaes``: CMA-ES (``tuning.cmaes``, evosax) with the whole budget;
- ``grad``: the gradient tuner (``tuning.grad``, forward mode through the smooth surrogate
  loop, Adam) from ``starts`` random starts, the whole budget;
- ``ga+grad``, ``cmaes+grad``: the GA / CMA-ES with ``REFINE_SHARE`` (80 %) of the budget,
  then the gradient tuner from the best candidate found (one start) with the rest.

Problems (the closed loop, the search space, the fitness; ``PROBLEMS``):

- ``a``: the thesis's PD protocol: ``pd+lqr`` on ``rotpen``, space preset ``thesis``, the
  nominal plant from ``x0 = (0, 0, 0.05, 0)``, 5 s, IAE(alpha) + penalties (the fitness of
  ``ripjax tune``);
- ``b``: LQR weights for robust balance: ``lqg`` on ``rotpen``, space preset
  ``lqr-robust`` and the robust fitness it stands for (64 plants from the thesis's mass and
  length ranges, 15.66 deg tilt, 3 s; as ``experiments/tune_lqr_robust.py``);
- ``c``: the full swing-up + balance: ``energy+lqg`` on ``rotpen`` (the default preset of
  ``ripjax tune``), space preset ``swingup-balance`` (10 settings), nominal, 5 s.

Budgets are counted in rollouts (one closed-loop simulation of one scenario): the GA
evaluates ``P + G (P - E)`` candidates (elites are not re-evaluated), CMA-ES ``1 + G P``
(generation 0 is its mean), the gradient tuner ``S (1 + steps + chunks)`` (one surrogate
rollout with its tangents per start and step, plus an exact scoring of every start after
each chunk of ``eval_every`` steps), each times the problem's M scenarios. A forward-mode
gradient step costs several rollouts' worth of computation (one tangent per setting) but
counts as one: equal budgets are equal numbers of plant simulations, not equal CPU time
(the wall times are reported beside them).

Reported per problem and method, over the seeds: median, quartiles, min and max of the
final exact fitness (float64, exact controller, penalties), the success rate of the best,
the rollouts until the best-so-far first beats the problem's target (the shipped design's
fitness: the thesis's reported PD gains for ``a``, the default LQR weights for ``b``, the
default swing-up + balance settings for ``c``; scored here by an independent path, a loop
built with those settings and ``ripjax.engine.simulate``), how many seeds reach it, and the
median wall time per run (compilation included; the first run of each method compiles,
later seeds reuse the programs) and compute time. Convergence plot: best-so-far exact
fitness against rollouts, median and quartile band per method.

``python experiments/compare_tuners.py [--quick] [--problems a,b,c] [--seeds N] [--out DIR] [--merge JSON ...]``
writes ``docs/results/compare_tuners.{json,md,png}`` (``--out``: elsewhere; ``--quick``:
tiny budgets and horizons, 2 seeds, what ``tests/test_compare_tuners.py`` runs). The json
is rewritten after every problem; ``--problems`` reruns some problems into an existing json
of the same mode; ``--merge`` takes problems from other runs' json files (e.g. problems run
as separate processes) and runs only the rest.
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

import jax  # noqa: E402

import ripjax  # noqa: E402
from ripjax.closed_loop import build  # noqa: E402
from ripjax.controllers.swingup import THESIS_PD  # noqa: E402
from ripjax.distributions import dist_preset_text  # noqa: E402
from ripjax.engine import simulate  # noqa: E402
from tuning import CMAESConfig, FitnessConfig, GAConfig, GradConfig, Problem, space_preset, tune  # noqa: E402
from tuning.space import PRESET_FITNESS  # noqa: E402

PRESET = "rotpen"
METHODS = ("ga", "cmaes", "grad", "ga+grad", "cmaes+grad")
REFINE_SHARE = 0.8  # of the budget for the GA / CMA-ES before the gradient refinement

# Budgets (full mode), chosen to fit the shared 2-core machine (5 developers on it; load
# average 8-12 while this ran): the gradient tuner's rollouts are sequential simulations
# with one tangent per setting (4 in a, 5 in b, 10 in c), several times a plain rollout's
# cost, and compiling its programs takes ~1 min each under that load, so its share, not the
# GA's, sets the run time. Budgets (the GA's evaluations x M):
#   a: population 20 x 10 generations = 210 rollouts of 5 s (the thesis ran 30 x 20 = 590);
#   b: 64 plants x 26 candidates (GA 6 x 4, CMA-ES 6 x 4) = 1 664 rollouts of 3 s;
#   c: 122 rollouts of 5 s (GA 12 x 10, CMA-ES 8 x 15) for 10 settings.
PROBLEMS = {
    "a": {"title": "thesis PD protocol", "controller": "pd+lqr", "space": "thesis", "robust": 1, "duration": 5.0,
          "ga": (20, 10), "cmaes": (8, 26), "grad_starts": 5, "eval_every": 10,
          "target_label": "the thesis's reported PD gains"},
    "b": {"title": "LQR weights, robust balance (64 plants, thesis mass ranges)", "controller": "lqg",
          "space": "lqr-robust", "robust": 64, "duration": 3.0, "ga": (6, 4), "cmaes": (6, 4), "grad_starts": 1,
          "eval_every": 5, "target_label": "the default LQR weights"},
    "c": {"title": "swing-up + balance (swingup-balance space)", "controller": "energy+lqg",
          "space": "swingup-balance", "robust": 1, "duration": 5.0, "ga": (12, 10), "cmaes": (8, 15),
          "grad_starts": 2, "eval_every": 10, "target_label": "the default swing-up + balance settings"},
}  # fmt: skip
NOTES = {
    "a": "The gradient tuner differentiates the PD swing-up with soft saturations (`tuning.grad`).",
    "b": "The gradient runs through the Riccati solve (implicit differentiation, `ripjax.riccati`).",
    "c": "The supervisor's switch is not differentiable: the gradient tuner differentiates its smooth "
         "surrogate (a continuous mode with sigmoid indicators, `tuning.grad.smooth_controller`); every "
         "reported fitness is the exact loop's.",
}
QUICK = {"a": {"duration": 0.3, "ga": (8, 3), "cmaes": (4, 7), "grad_starts": 2, "eval_every": 2},
         "b": {"robust": 4, "duration": 0.3, "ga": (4, 3), "cmaes": (4, 3), "grad_starts": 1, "eval_every": 2},
         "c": {"duration": 0.3, "ga": (8, 3), "cmaes": (4, 7), "grad_starts": 2, "eval_every": 2}}  # fmt: skip


# ------------------------------------------------------------------ problems and budgets


def spec(name: str, quick: bool) -> dict:
    return {**PROBLEMS[name], **(QUICK[name] if quick else {})}


def make_problem(name: str, quick: bool):
    """``(problem, target_loop)``: the tuning problem and the loop of the shipped design
    whose fitness is the target."""
    s = spec(name, quick)
    plant = ripjax.preset(PRESET)
    loop = build(s["controller"], plant, preset_name=PRESET)
    kw = {"robust": s["robust"], "duration": s["duration"]}
    if s["space"] == "lqr-robust":
        pf = PRESET_FITNESS["lqr-robust"]
        kw.update(x0=pf["x0"], scenario_dist=dist_preset_text(pf["dist_preset"]))
    prob = Problem(loop, space_preset(s["space"], s["controller"], plant), plant, FitnessConfig(**kw),
                   preset_name=PRESET)  # fmt: skip
    target_loop = build("pd+lqr", plant, {"pd": dict(THESIS_PD)}, preset_name=PRESET) if name == "a" else loop
    return prob, target_loop


_TARGET_RUNS: dict = {}


def target_fitness(loop, prob: Problem) -> dict:
    """Fitness of ``loop``'s own gains on ``prob``'s scenarios, by plain rollouts:
    mean over scenarios of ``sum w_k m_k + P_fail [not success] + P_div [diverged]``."""
    rc = prob.rollout_cfg
    # the gains are an argument, not constants: every loop of one structure (controller,
    # sensor, horizon) runs the one jitted program
    key = (rc, loop.controller, json.dumps(loop.config.get("sensor"), sort_keys=True, default=str))
    if key not in _TARGET_RUNS:
        _TARGET_RUNS[key] = jax.jit(jax.vmap(
            lambda p, x, g: simulate(rc, loop.controller, p, g, x, None, loop.sensor).metrics, in_axes=(0, 0, None)))
    met = _TARGET_RUNS[key](prob.plants, prob.x0s, loop.gains)
    c = prob.cfg
    j = sum(w * np.asarray(getattr(met, k)) for k, w in c.weights)
    j = j + c.p_fail * (~np.asarray(met.success)) + c.p_div * np.asarray(met.diverged)
    return {"fitness": float(np.mean(j)), "success_rate": float(np.mean(np.asarray(met.success)))}


def grad_steps(budget_candidates: int, starts: int, eval_every: int) -> int:
    """The most gradient steps with ``starts * (1 + steps + ceil(steps / eval_every))`` <= budget."""
    steps = 0
    while starts * (2 + steps + -(-(steps + 1) // eval_every)) <= budget_candidates:
        steps += 1
    return steps


def ga_evals(pop: int, gens: int) -> int:
    return pop + gens * GAConfig(pop_size=pop, generations=gens).n_children


def plan(name: str, quick: bool) -> dict:
    """Every method's settings and its budget in candidates (times M = rollouts)."""
    s = spec(name, quick)
    (gp, gg), (cp, cg) = s["ga"], s["cmaes"]
    budget = ga_evals(gp, gg)  # the reference budget: the GA's
    sg, ev = s["grad_starts"], s["eval_every"]
    out = {"budget_candidates": budget,
           "ga": {"pop": gp, "gens": gg}, "cmaes": {"pop": cp, "gens": cg},
           "grad": {"starts": sg, "steps": grad_steps(budget, sg, ev), "eval_every": ev}}  # fmt: skip
    g_ref = max(1, round(REFINE_SHARE * gg))
    c_ref = max(1, round(REFINE_SHARE * cg))
    # one gradient setting for both refinements (the fewer steps of the two): one compiled program
    steps = min(grad_steps(budget - ga_evals(gp, g_ref), 1, ev), grad_steps(budget - (1 + c_ref * cp), 1, ev))
    out["ga+grad"] = {"pop": gp, "gens": g_ref, "steps": steps, "eval_every": ev}
    out["cmaes+grad"] = {"pop": cp, "gens": c_ref, "steps": steps, "eval_every": ev}
    return out


# ------------------------------------------------------------------ runs


def _curve_ga(res: dict, pop: int, n_children: int, m: int):
    h = res["history"]["best"]
    return [m * (pop + g * n_children) for g in range(len(h))], h


def _curve_cmaes(res: dict, pop: int, m: int):
    h = res["history"]["best"]
    return [m * (1 + g * pop) for g in range(len(h))], h


def _curve_grad(res: dict, starts: int, m: int):
    steps = res["history"]["steps"]
    return [m * starts * (1 + s + i) for i, s in enumerate(steps)], res["history"]["best"]


def run_one(prob: Problem, method: str, p: dict, seed: int) -> dict:
    m = prob.m
    t0 = time.perf_counter()
    parts = []
    if method in ("ga", "ga+grad"):
        pp = p[method]
        cfg = GAConfig(pop_size=pp["pop"], generations=pp["gens"])
        r = tune(prob, method="ga", ga=cfg, seed=seed)
        parts.append(r)
        xs, ys = _curve_ga(r, cfg.pop_size, cfg.n_children, m)
    elif method in ("cmaes", "cmaes+grad"):
        pp = p[method]
        r = tune(prob, method="cmaes", cmaes=CMAESConfig(pop_size=pp["pop"], generations=pp["gens"]), seed=seed)
        parts.append(r)
        xs, ys = _curve_cmaes(r, pp["pop"], m)
    else:
        pp = p["grad"]
        g = GradConfig(starts=pp["starts"], steps=pp["steps"], eval_every=pp["eval_every"])
        r = tune(prob, method="grad", grad=g, seed=seed)
        parts.append(r)
        xs, ys = _curve_grad(r, g.starts, m)
    if method.endswith("+grad"):
        g = GradConfig(starts=1, steps=pp["steps"], eval_every=pp["eval_every"])
        r2 = tune(prob, method="grad", grad=g, seed=seed, initial_population=[parts[0]["best_normalized"]])
        parts.append(r2)
        x2, y2 = _curve_grad(r2, 1, m)
        off = parts[0]["rollouts"]
        xs = xs + [off + x for x in x2]
        ys = ys + [min(ys[-1], y) for y in y2]
    last = min(parts, key=lambda r: r["best_exact"]["fitness"])  # the refinement keeps the better of the two
    return {
        "seed": seed, "fitness": last["best_exact"]["fitness"], "success_rate": last["best_exact"]["success_rate"],
        "best": last["best"], "rollouts": int(sum(r["rollouts"] for r in parts)), "curve_rollouts": xs,
        "curve_best": ys, "wall_s": time.perf_counter() - t0,
        "compute_s": float(sum(r["timing"]["compute_s"] for r in parts)),
        "compile_s": float(sum(r["timing"]["compile_s_this_process"] for r in parts)),
        "stage_fitness": [r["best_exact"]["fitness"] for r in parts],
    }  # fmt: skip


def _rollouts_to(run: dict, target: float):
    for x, y in zip(run["curve_rollouts"], run["curve_best"]):
        if y is not None and y < target:
            return int(x)
    return None


def summarize(runs: list[dict], target: float) -> dict:
    f = np.array([r["fitness"] for r in runs], float)
    reach = [_rollouts_to(r, target) for r in runs]
    hit = [v for v in reach if v is not None]
    q1, med, q3 = np.percentile(f, [25, 50, 75])
    return {"median": float(med), "q1": float(q1), "q3": float(q3), "min": float(f.min()), "max": float(f.max()),
            "success_median": float(np.median([r["success_rate"] for r in runs])),
            "reached_target": len(hit), "seeds": len(runs),
            "rollouts_to_target_median": float(np.median(hit)) if hit else None,
            "rollouts": int(np.median([r["rollouts"] for r in runs])),
            "wall_s_median": float(np.median([r["wall_s"] for r in runs])),
            "compute_s_median": float(np.median([r["compute_s"] for r in runs]))}  # fmt: skip


def run_problem(name: str, quick: bool, seeds: int, log=print) -> dict:
    prob, tloop = make_problem(name, quick)
    s, p = spec(name, quick), plan(name, quick)
    target = target_fitness(tloop, prob)
    out = {"title": s["title"], "controller": s["controller"], "space": s["space"], "settings": prob.space.names,
           "robust": prob.m, "duration_s": s["duration"], "plan": p, "budget_rollouts": p["budget_candidates"] * prob.m,
           "target": {**target, "label": s["target_label"]}, "runs": {}, "summary": {}}  # fmt: skip
    for method in METHODS:
        runs = []
        for seed in range(seeds):
            try:
                runs.append(run_one(prob, method, p, seed))
            except Exception as e:  # a method that cannot run on this problem is reported, not dropped
                out["summary"][method] = {"error": f"{type(e).__name__}: {e}".splitlines()[0][:300]}
                break
            log(f"[{name}] {method} seed {seed}: fitness {runs[-1]['fitness']:.4f} ({runs[-1]['wall_s']:.1f} s)")
        if method in out["summary"]:
            continue
        out["runs"][method] = runs
        out["summary"][method] = summarize(runs, target["fitness"])
    return out


# ------------------------------------------------------------------ report


def _fmt(v, nd=3):
    return "-" if v is None else f"{v:.{nd}f}"


def markdown(res: dict) -> str:
    lines = ["# GA, CMA-ES and the gradient tuner at equal rollout budgets", "",
             f"{res['seeds']} seeds per method; exact final fitness (float64, penalties included), lower is better. "
             "`+grad`: the method with 80 % of the budget, then the gradient tuner from its best (1 start) with the rest. "
             "Wall: per run, compilation included (the first seed compiles); machine: "
             f"{res['machine']}{' (quick mode: tiny budgets, not results)' if res['quick'] else ''}.", ""]  # fmt: skip
    for name, pr in res["problems"].items():
        t = pr["target"]
        lines += [f"## ({name}) {pr['title']}: `{pr['controller']}` on {PRESET}, space `{pr['space']}`, "
                  f"M = {pr['robust']}, {pr['duration_s']:g} s", "",
                  f"Budget {pr['budget_rollouts']} rollouts. Target: {t['label']}, fitness {t['fitness']:.4f} "
                  f"(success rate {t['success_rate']:.3f}). {NOTES[name]}", "",
                  "| method | rollouts | median fitness | quartiles | min | max | median success | seeds reaching "
                  "target | median rollouts to target | median wall [s] | median compute [s] |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for m in METHODS:
            s = pr["summary"].get(m)
            if s is None:
                continue
            if "error" in s:
                lines.append(f"| {m} | cannot run: {s['error']} |" + " |" * 9)
                continue
            lines.append(f"| {m} | {s['rollouts']} | {_fmt(s['median'])} | {_fmt(s['q1'])} … {_fmt(s['q3'])} | "
                         f"{_fmt(s['min'])} | {_fmt(s['max'])} | {_fmt(s['success_median'])} | "
                         f"{s['reached_target']}/{s['seeds']} | {_fmt(s['rollouts_to_target_median'], 0)} | "
                         f"{_fmt(s['wall_s_median'], 1)} | {_fmt(s['compute_s_median'], 1)} |")  # fmt: skip
        lines.append("")
    return "\n".join(lines)


COLORS = {"ga": "tab:orange", "cmaes": "tab:blue", "grad": "tab:green", "ga+grad": "tab:red", "cmaes+grad": "tab:purple"}


def band(runs: list[dict], grid: np.ndarray) -> np.ndarray:
    """Best-so-far fitness of every run on a common rollout grid (step function; NaN before
    a run's first evaluation), shape (runs, len(grid))."""
    out = np.full((len(runs), grid.size), np.nan)
    for i, r in enumerate(runs):
        x = np.asarray(r["curve_rollouts"], float)
        y = np.minimum.accumulate(np.asarray([np.inf if v is None else v for v in r["curve_best"]], float))
        k = np.searchsorted(x, grid, side="right") - 1
        out[i] = np.where(k >= 0, y[np.clip(k, 0, None)], np.nan)
    return out


def plot(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    probs = res["problems"]
    fig, axes = plt.subplots(1, len(probs), figsize=(5.2 * len(probs), 4), squeeze=False)
    for ax, (name, pr) in zip(axes[0], probs.items()):
        grid = np.linspace(0, pr["budget_rollouts"], 200)
        for m, runs in pr["runs"].items():
            b = band(runs, grid)
            ok = np.all(np.isfinite(b), axis=0)
            q1, med, q3 = np.percentile(b[:, ok], [25, 50, 75], axis=0)
            ax.plot(grid[ok], med, color=COLORS[m], lw=1.8, label=m)
            ax.fill_between(grid[ok], q1, q3, color=COLORS[m], alpha=0.18, lw=0)
        ax.axhline(pr["target"]["fitness"], color="k", ls="--", lw=1, label="target")
        ax.set_yscale("log")
        ax.set_xlabel("rollouts")
        ax.set_ylabel("best exact fitness so far")
        ax.set_title(f"({name}) {pr['controller']}, {pr['space']}", fontsize=10)
        ax.legend(fontsize=7)
    fig.suptitle(f"median and quartiles over {res['seeds']} seeds", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------ main


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--problems", default="a,b,c")
    ap.add_argument("--seeds", type=int, default=None)
    ap.add_argument("--out", type=Path, default=None, help="folder for the results (default docs/results)")
    ap.add_argument("--merge", type=Path, nargs="*", default=[], metavar="JSON",
                    help="take these problems from other runs' json (same mode and seeds) instead of running them")
    a = ap.parse_args(argv)
    names = [n.strip() for n in a.problems.split(",") if n.strip()]
    bad = [n for n in names if n not in PROBLEMS]
    if bad:
        ap.error(f"--problems: unknown problem {bad[0]!r}; choose from {', '.join(PROBLEMS)}")
    seeds = a.seeds or (2 if a.quick else 10)
    from ripjax.cli.tune import enable_compilation_cache

    enable_compilation_cache()  # as ripjax tune does: a rerun loads its programs from disk
    from _results import OUT

    out_dir = a.out or OUT
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = "compare_tuners" + ("_quick" if a.quick and a.out is None else "")
    jpath = out_dir / f"{stem}.json"
    res = {"quick": a.quick, "seeds": seeds, "preset": PRESET, "refine_share": REFINE_SHARE,
           "machine": f"{jax.devices()[0].platform}, {len(jax.devices())} device(s), shared 2-core host",
           "problems": {}}  # fmt: skip
    if jpath.exists():
        old = json.loads(jpath.read_text())
        if old.get("quick") == a.quick and old.get("seeds") == seeds:
            res["problems"] = {k: v for k, v in old["problems"].items() if k not in names}
    for path in a.merge:
        other = json.loads(path.read_text())
        if other.get("quick") != a.quick or other.get("seeds") != seeds:
            ap.error(f"--merge {path}: made in another mode or with other seeds")
        res["problems"].update(other["problems"])
        names = [n for n in names if n not in other["problems"]]
    t0 = time.perf_counter()
    for n in names:
        res["problems"][n] = run_problem(n, a.quick, seeds)
        res["problems"] = dict(sorted(res["problems"].items()))
        jpath.write_text(json.dumps(res, indent=1))
    res["problems"] = dict(sorted(res["problems"].items()))
    res["wall_s_this_process"] = time.perf_counter() - t0
    jpath.write_text(json.dumps(res, indent=1))
    text = markdown(res)
    (out_dir / f"{stem}.md").write_text(text)
    plot(res, out_dir / f"{stem}.png")
    print(text)
    return res


if __name__ == "__main__":
    main()
