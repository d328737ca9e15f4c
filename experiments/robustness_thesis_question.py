"""The thesis's robustness question, answered by Monte Carlo sweeps with confidence intervals.

The thesis judges its controllers by hand, with four pendulum masses and four arm masses.
Here: for which share of plausible plants does each controller balance (LQG against
L1-LQG, from the thesis's 15.66 degree tilt), or swing up and balance (the thesis's PD
swing-up against its energy-based PD, both handing over to LQG; ripjax's Astrom-Furuta
energy swing-up as a reference)?

Plants: ``thesis`` (Table 7.1 ranges of arm and pendulum mass and length) and
``qube2-tolerances`` (see ``ripjax sweep --print-dist``), around the ``qube2`` preset, and
the thesis ranges around ``rotpen`` (the qube2's published pendulum damping forbids a
swing-up within 10 V, ``docs/controllers.md``; ``qube2-tolerances`` draws the damping
down to identified values, where it becomes possible). Controllers keep the nominal preset
as their model. Encoders: 2048 counts/rev + 1 mrad noise. 5 s at 1 ms, controllers at
2 ms, float32. Success: never diverged and within 4 degrees of upright over the last second.

Writes ``docs/results/robustness_thesis_question.{md,json}`` and the sensitivity plots of
two sweeps. Run: ``python experiments/robustness_thesis_question.py [--n N]`` (about 5
minutes on 2 cores at the default N = 5000). ``--quick --out DIR`` (what the test suite
runs): the committed table rewritten from the committed JSON (it must equal the committed
``.md``), and one row (LQG on rotpen, thesis ranges) with 64 plants, whose 95 % interval
must hold the committed 5000-plant success rate.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

from ripjax.parallel import set_host_device_count

set_host_device_count()

import ripjax  # noqa: E402
from ripjax.closed_loop import build  # noqa: E402
from ripjax.distributions import dist_preset  # noqa: E402
from ripjax.sweep import run_sweep  # noqa: E402
from _results import add_quick_args, out_dir  # noqa: E402  (experiments/_results.py)

OUT = Path(__file__).resolve().parent.parent / "docs" / "results"
SENSOR = {"sensor": {"noise_std": [1e-3, 1e-3], "counts_per_rev": 2048.0}}
CASES = [  # (question, plant preset, distribution preset)
    ("stabilize", "qube2", "thesis"),
    ("stabilize", "qube2", "qube2-tolerances"),
    ("stabilize", "rotpen", "thesis"),
    ("swing-up", "qube2", "thesis"),
    ("swing-up", "qube2", "qube2-tolerances"),
    ("swing-up", "rotpen", "thesis"),
]
LOOPS = {
    "stabilize": ["lqg", "l1-lqg"],
    "swing-up": ["pd+lqg", "ebpd+lqg", "energy+lqg"],
}
PLOTS = {("stabilize", "rotpen", "thesis", "l1-lqg"), ("swing-up", "qube2", "qube2-tolerances", "energy+lqg")}


def _q(r, m, p):
    v = r["quantiles_success"][m][p]
    return "-" if v is None else f"{v:.3g}"


def main(argv=None) -> int:
    ap = add_quick_args(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    ap.add_argument("--n", type=int, default=5000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--table-only", action="store_true", help="rewrite the table from the JSON")
    args = ap.parse_args(argv)
    out = out_dir(args)
    if args.table_only or args.quick:
        d = json.loads((OUT / "robustness_thesis_question.json").read_text())
        text = write_table(d["n"], d["seed"], d["wall_s"], d["results"], out)
        if not args.quick:
            return 0
        if text != (OUT / "robustness_thesis_question.md").read_text():
            print("robustness_thesis_question.md is not the table of robustness_thesis_question.json")
            return 1
        row = sweep_rows([("stabilize", "rotpen", "thesis")], ["lqg"], 64, args.seed, out)[0]
        want = next(r for r in d["results"] if (r["question"], r["preset"], r["distribution"], r["controller"])
                    == ("stabilize", "rotpen", "thesis", "lqg"))  # fmt: skip
        lo, hi = row["wilson95"]
        if not lo <= want["success_rate"] <= hi:
            print(f"the committed success rate {want['success_rate']:.3f} is outside [{lo:.3f}, {hi:.3f}] of 64 plants")
            return 1
        print(f"robustness_thesis_question: the committed table is its JSON's; 64 plants give [{lo:.3f}, {hi:.3f}], "
              f"holding the committed {want['success_rate']:.3f}")  # fmt: skip
        return 0
    t_all = time.perf_counter()
    results = sweep_rows(CASES, None, args.n, args.seed, out)
    wall = time.perf_counter() - t_all
    out.mkdir(parents=True, exist_ok=True)
    (out / "robustness_thesis_question.json").write_text(json.dumps({"n": args.n, "seed": args.seed, "wall_s": wall,
                                                                     "results": results}, indent=1))  # fmt: skip
    write_table(args.n, args.seed, wall, results, out)
    return 0


def sweep_rows(cases, loops, n: int, seed: int, out: Path) -> list[dict]:
    """One sweep per (question, preset, distribution) of ``cases`` and loop (``loops``, else
    :data:`LOOPS` of the question); the sensitivity plots of :data:`PLOTS` go to ``out``."""
    results = []
    for question, preset, dname in cases:
        p = ripjax.preset(preset)
        for loop in loops or LOOPS[question]:
            cl = build(loop, p, SENSOR, preset_name=preset)
            with tempfile.TemporaryDirectory() as d:
                want_plot = (question, preset, dname, loop) in PLOTS
                s = run_sweep(cl, p, dist_preset(dname), n=n, seed=seed, out=d if want_plot else None,
                              plot=want_plot, meta={"preset": preset, "dist_preset": dname})  # fmt: skip
                if want_plot:
                    shutil.copy(Path(d) / "sensitivity.png", out / f"sensitivity_{loop}_{preset}_{dname}.png")
            lo, hi = s["success_wilson95"]
            row = {
                "question": question, "preset": preset, "distribution": dname, "controller": loop,
                "n": s["n"], "rejected": s["rejected"], "diverged": s["diverged"], "success": s["success"],
                "success_rate": s["success_rate"], "wilson95": [lo, hi],
                "quantiles_success": s["quantiles"]["success"],
                "ranking_by_mutual_information": s["sensitivity"]["ranking_by_mutual_information"],
                "mutual_information_bits": s["sensitivity"]["mutual_information_bits"],
                "logistic_coef": s["sensitivity"]["logistic_regression"].get("coef"),
                "bins": {k: {kk: v[kk] for kk in ("edges", "values", "n", "success_rate") if kk in v}
                         for k, v in s["sensitivity"]["bins"].items()},
                "timing": s["timing"],
            }  # fmt: skip
            results.append(row)
            print(f"{question:<9} {preset:<6} {dname:<16} {loop:<10} success {100 * s['success_rate']:5.1f} % "
                  f"[{100 * lo:.1f}, {100 * hi:.1f}]  ({s['timing']['wall_s']:.0f} s)", flush=True)  # fmt: skip
    return results


def write_table(n, seed, wall, results, out: Path = OUT) -> str:
    lines = [
        "# The thesis's robustness question, by Monte Carlo",
        "",
        f"{n} plants per row (seed {seed}); encoders 2048 counts/rev + 1 mrad noise; 5 s at 1 ms,",
        "controllers at 2 ms designed on the nominal preset; float32. Success: never diverged and",
        "within 4 deg of upright over the last second. Stabilizers start at +-15.66 deg from upright,",
        "swing-ups hanging (alpha ~ U(-0.1, 0.1) rad), at rest. 95 % Wilson intervals. Medians are",
        "over the successful rollouts. MI: mutual information between success and the binned",
        "parameter (none when every plant fails or every plant succeeds).",
        "Generated by `experiments/robustness_thesis_question.py`.",
        "",
        "| question | plants | controller | success | 95 % interval | median IAE α [rad s] | median swing-up time [s] | most informative parameter (MI, bit) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        lo, hi = r["wilson95"]
        acc = r["n"] - r["rejected"]
        top = r["ranking_by_mutual_information"][0]
        top = f"{top} ({r['mutual_information_bits'][top]:.3f})" if 0 < r["success"] < acc else "-"
        lines.append(
            f"| {r['question']} | {r['preset']} × {r['distribution']} | {r['controller']} | "
            f"{100 * r['success_rate']:.1f} % ({r['success']}/{acc}) | [{100 * lo:.1f}, {100 * hi:.1f}] % | "
            f"{_q(r, 'iae_alpha', 'p50')} | {_q(r, 'swingup_time', 'p50') if r['question'] == 'swing-up' else '-'} | "
            f"{top} |"
        )
    lines.append("")
    lines.append(f"Total wall time {wall:.0f} s.")
    text = "\n".join(lines) + "\n"
    (out / "robustness_thesis_question.md").write_text(text)
    print(text)
    return text


if __name__ == "__main__":
    raise SystemExit(main())
