"""The gray-box option on the open-loop QUBE-Servo 2 logs: does a learned residual predict
trajectories it never saw better than the physics, and does it hide a mechanism the model
ladder can name?

Data: ``../shared/realdata/qube2_prbs_proffit_train`` (read at run time, never copied), the
model ladder's protocol (``experiments/identify_ladder.py``): trained on trajectories 0-79
(the residual on 0-71, early-stopped on 72-79), scored on 80-99, median k-step errors at
48 ms (theta) and 96 ms (alpha) against the course-ware values.

Models: two physical fits of the ladder (``docs/results/identify_ladder.json``, from the
course-ware values on 0-79) and each with a residual trained on top
(:func:`ripjax.identify.graybox.fit_residual`, 16 hidden units, seed 0):

- the **selected** fit (``ripjax identify``'s default fields: arm spring, arm inertia, input
  delay): the gray-box candidate;
- the **viscous** fit (no spring): the check that a residual does not hide a mechanism. If
  it learns the arm spring that the ladder names, its arm acceleration correlates with
  ``-theta``, the spring's signature; on top of the selected fit it should not.

What the residual learned: the correlation of its added arm and pendulum accelerations,
over the held-out windows' initial states, with each mechanism's signature (``theta``: a
spring; ``sign(theta_dot)``, ``sign(alpha_dot)``: Coulomb friction; ``theta_dot``,
``alpha_dot``: viscous friction and the couplings; ``V``: the motor gain), and its size
against the physical accelerations (RMS).

Outputs: ``docs/results/identify_graybox.{json,md}`` and the gray-box plant of the selected
fit, ``docs/results/identify_qube2_openloop_graybox.json`` (``--params`` of simulate, sweep
and tune; its 3.7 ms delay needs a controller sample of at least 4 ms).
Run: ``python experiments/identify_graybox.py`` (two trainings of 1500 steps: 10-15 min on
2 busy cores); ``--quick`` (6 trajectories trained, 3 scored, 30 steps; not written) is
what the test suite runs; ``--from-json`` rewrites the markdown from the committed JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import ripjax  # noqa: E402
from ripjax.identify.graybox import ResidualConfig, fit_residual  # noqa: E402
from ripjax.identify.segments import sample_time  # noqa: E402
from ripjax.identify.validate import causal_states, prediction_errors, summarize_errors  # noqa: E402
from ripjax.residual import residual_accelerations  # noqa: E402
from _results import OUT, committed_run, write_results  # noqa: E402  (experiments/_results.py)
from identify_ladder import H_ALPHA, H_THETA, START, prbs_logs, realdata_main  # noqa: E402

CFG = ResidualConfig(hidden=16, steps=1500, seed=0)
QUICK_CFG = CFG._replace(steps=30, eval_every=10)
BASES = (("selected", "viscous + k_s + J_a + delay (no Coulomb)"), ("viscous", "viscous"))
SIGNATURES = ("theta", "theta_dot", "sign(theta_dot)", "alpha_dot", "sign(alpha_dot)", "sin(alpha)", "V")


def ladder_fit(name: str) -> ripjax.PlantParams:
    """A rung's fitted plant from the committed ladder (course-ware values + its fit)."""
    r = json.loads((OUT / "identify_ladder.json").read_text())
    row = [x for x in r["rungs"] if x["name"] == name][0]
    if not row["converged"]:
        raise SystemExit(f"identify_ladder.json: the rung {name!r} did not converge")
    return ripjax.preset(START)._replace(**row["values"])


def _score(p, held, ts, base) -> dict:
    e = summarize_errors(prediction_errors(p, held, ts))
    th, al = e[H_THETA]["theta"]["median"], e[H_ALPHA]["alpha"]["median"]
    return dict(theta_48ms=th, alpha_96ms=al, ratio_theta=th / base[0], ratio_alpha=al / base[1],
                score=0.5 * (th / base[0] + al / base[1]), errors=e)  # fmt: skip


def learned(p, held, ts) -> dict:
    """What the residual adds at the held-out windows' initial states: its correlation with
    each mechanism's signature, and its RMS against the physical accelerations'."""
    from ripjax.integrate import derivative

    raw = prediction_errors(p, held, ts)
    seg = raw["_segments"]
    y = [np.stack([lg.theta, lg.alpha], 1) for lg in held]
    x0 = causal_states(np.stack([y[i][k - 2 : k + 1] for i, k in zip(seg.log, seg.start)]), ts)
    v = seg.v[:, 1]  # the voltage applied from the window's instant
    xs = tuple(jnp.asarray(x0[:, i]) for i in range(4))
    vm = jnp.clip(jnp.asarray(v) + p.V_off, -p.V_max, p.V_max)
    d_th, d_al = (np.asarray(a) for a in residual_accelerations(p.residual, xs, vm))
    phys = np.asarray(derivative(p._replace(residual=None), xs, jnp.asarray(v), 0.0))
    sig = dict(zip(SIGNATURES, (x0[:, 0], x0[:, 1], np.sign(x0[:, 1]), x0[:, 3], np.sign(x0[:, 3]), np.sin(x0[:, 2]), v)))

    def corr(a, b):
        return float(np.corrcoef(a, b)[0, 1]) if np.std(a) > 0 and np.std(b) > 0 else 0.0

    return {
        "arm": {s: corr(d_th, f) for s, f in sig.items()},
        "pendulum": {s: corr(d_al, f) for s, f in sig.items()},
        "rms_residual": [float(np.sqrt(np.mean(d_th**2))), float(np.sqrt(np.mean(d_al**2)))],
        "rms_physics": [float(np.sqrt(np.mean(phys[1] ** 2))), float(np.sqrt(np.mean(phys[3] ** 2)))],
    }


def run(d: Path, *, quick: bool = False) -> dict:
    logs = prbs_logs(d)
    train, held = (logs[:6], logs[80:83]) if quick else (logs[:80], logs[80:100])
    cfg = QUICK_CFG if quick else CFG
    ts = sample_time(train + held)
    cw = summarize_errors(prediction_errors(ripjax.preset(START), held, ts))
    base = (cw[H_THETA]["theta"]["median"], cw[H_ALPHA]["alpha"]["median"])
    rows = []
    for label, rung in BASES:
        phys = ladder_fit(rung)
        t0 = time.perf_counter()
        rf = fit_residual(train, phys, cfg, progress=lambda i, c, v: print(f"  {label} step {i}: cost {c:.4g}, "
                                                                             f"validation {v:.4g}", flush=True))
        row = dict(base=label, rung=rung, physics=_score(phys, held, ts, base), kept=rf.residual is not None,
                   best_step=rf.best_step, validation_cost_physics=rf.validation_cost_physics,
                   validation_cost=rf.validation_cost, sigma=list(rf.sigma), train=list(rf.train),
                   validation=list(rf.validation), history=[list(h) for h in rf.history],
                   fit_s=time.perf_counter() - t0)  # fmt: skip
        row["graybox"] = _score(rf.params, held, ts, base) if rf.residual is not None else row["physics"]
        row["learned"] = learned(rf.params, held, ts) if rf.residual is not None else None
        row["residual"] = ripjax.params.params_to_dict(rf.params).get("residual")
        print(f"{label}: physics score {row['physics']['score']:.3f} -> gray-box {row['graybox']['score']:.3f} "
              f"(kept step {rf.best_step}, {row['fit_s']:.0f} s)", flush=True)
        rows.append(row)
    return dict(start=START, train=[lg.source for lg in train], heldout=[lg.source for lg in held], quick=quick,
                config=cfg._asdict(), courseware=dict(theta_48ms=base[0], alpha_96ms=base[1]), models=rows)


def table(r: dict) -> str:
    c = r["config"]
    lines = ["# Gray-box models on the open-loop QUBE-Servo 2 logs (`experiments/identify_graybox.py`)", "",
             f"Physical fits of the model ladder (from `{r['start']}` on {len(r['train'])} trajectories), each with a "
             f"learned residual (`ripjax identify --residual`: an MLP of {c['hidden']} tanh units on "
             "(θ, θ̇, sin α, cos α, α̇, V) adding to both accelerations; Adam, "
             f"{c['steps']} steps of {c['batch']} windows, seed {c['seed']}; trained on "
             f"{len(r['models'][0]['train'])} trajectories, early-stopped on {len(r['models'][0]['validation'])}). "
             f"Scored on {len(r['heldout'])} trajectories none of them saw ({r['heldout'][0]} … {r['heldout'][-1]}): "
             "median k-step errors, θ at 48 ms and α at 96 ms, and the mean of their ratios to the course-ware "
             f"values ({r['courseware']['theta_48ms'] * 1e3:.1f} and {r['courseware']['alpha_96ms'] * 1e3:.1f} mrad).", "",
             "| physical fit | model | θ @ 48 ms [mrad] | α @ 96 ms [mrad] | score | residual kept (step) |",
             "|---|---|---|---|---|---|"]
    for m in r["models"]:
        p, g = m["physics"], m["graybox"]
        lines.append(f"| {m['rung']} | physics | {p['theta_48ms'] * 1e3:.1f} | {p['alpha_96ms'] * 1e3:.1f} | "
                     f"**{p['score']:.3f}** | — |")
        lines.append(f"| {m['rung']} | + residual | {g['theta_48ms'] * 1e3:.1f} | {g['alpha_96ms'] * 1e3:.1f} | "
                     f"**{g['score']:.3f}** | {'yes (%d)' % m['best_step'] if m['kept'] else 'no'} |")
    lines += ["", "What each residual learned: the correlation of its added accelerations, at the held-out windows' "
              "initial states, with the signature of each mechanism, and its RMS against the physics' [rad/s²]:", "",
              "| physical fit | acceleration | " + " | ".join(SIGNATURES) + " | RMS residual / physics |",
              "|---|---|" + "---|" * (len(SIGNATURES) + 1)]
    for m in r["models"]:
        if not m["learned"]:
            continue
        lr = m["learned"]
        for i, part in enumerate(("arm", "pendulum")):
            lines.append(f"| {m['base']} | {part} | " + " | ".join(f"{lr[part][s]:+.2f}" for s in SIGNATURES)
                         + f" | {lr['rms_residual'][i]:.1f} / {lr['rms_physics'][i]:.1f} |")
    lines.append("")
    return "\n".join(lines) + "\n"


def write_plant(r: dict, out: Path = OUT) -> Path:
    """The selected fit with its residual as a parameter file (if a residual was kept)."""
    m = [x for x in r["models"] if x["base"] == "selected"][0]
    p = ripjax.params.params_to_dict(ladder_fit(m["rung"]))
    if m["residual"] is not None:
        p["residual"] = m["residual"]
    path = Path(out) / "identify_qube2_openloop_graybox.json"
    path.write_text(json.dumps(p, indent=1) + "\n")
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="6 + 3 trajectories, 30 steps, results not written")
    ap.add_argument("--from-json", action="store_true", help="rewrite the markdown from the committed JSON")
    ap.add_argument("--out", type=Path, default=OUT, help="folder for the full run's outputs (default: docs/results)")
    args = ap.parse_args(argv)
    if args.from_json:
        r = committed_run("identify_graybox")
        write_results("identify_graybox", r, table(r), args.out)
        return 0
    return realdata_main("identify_graybox", run, table, args, after=write_plant)


if __name__ == "__main__":
    raise SystemExit(main())
