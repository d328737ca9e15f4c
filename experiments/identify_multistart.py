"""Multi-start on the open-loop QUBE-Servo 2 logs: does the default fit have one optimum?

``ripjax.identify.lm.fit_multistart`` with the default fields (``DEFAULT_FIT``) from
``qube2-courseware`` on trajectories 0-79 of ``../shared/realdata/qube2_prbs_proffit_train``
(read at run time): ``N`` seeded starts (the course-ware values, then log fields within a
factor 3, linear fields uniform over their bounds), each fitted on a quarter of the
segments; the best refitted on all. Reported: how many starts reach the best cost, how
many distinct optima, each start's final cost and fields.

Outputs: ``docs/results/identify_multistart.{json,md}``. Run:
``python experiments/identify_multistart.py`` (6 starts: a few minutes on 2 cores);
``--quick`` (3 starts, 6 trajectories, results not written) is what the test suite runs.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import ripjax  # noqa: E402
from ripjax.identify import DEFAULT_FIT, FitConfig, fit_space  # noqa: E402
from ripjax.identify.lm import fit_multistart  # noqa: E402
from ripjax.identify.segments import make_segments, sample_time  # noqa: E402
from identify_ladder import START, prbs_logs, realdata_main  # noqa: E402
from _results import OUT  # noqa: E402


def run(d: Path, *, quick: bool = False, seed: int = 0) -> dict:
    logs = prbs_logs(d)
    train = logs[:6] if quick else logs[:80]
    ts = sample_time(train)
    cfg = FitConfig(max_iter=8, rounds=1) if quick else FitConfig()
    space = fit_space(ripjax.preset(START), DEFAULT_FIT, sample_time=ts)
    t0 = time.perf_counter()
    res = fit_multistart(space, make_segments(train, int(round(cfg.horizon / ts))), ts, cfg,
                         n_starts=3 if quick else 6, seed=seed)
    return dict(start=START, fields=list(DEFAULT_FIT), train=[lg.source for lg in train], quick=quick,
                starts=res.starts, final=dict(values=res.values(), converged=res.converged, stopped=res.reason,
                                              cost=res.cost, iterations=res.n_iter), wall_s=time.perf_counter() - t0)


def table(r: dict) -> str:
    st = r["starts"]
    lines = ["# Multi-start of the default fit (`experiments/identify_multistart.py`)", "",
             f"`{', '.join(r['fields'])}` from `{r['start']}` on {len(r['train'])} open-loop trajectories; "
             f"{st['n']} starts (seed {st['seed']}), each fitted on {st['explored_on_segments']} segments (a quarter).", "",
             f"**{st['reached_best']} of {st['n']} starts reached the best cost; {st['distinct_optima']} distinct "
             f"optim{'um' if st['distinct_optima'] == 1 else 'a'}.** The best, refitted on all segments: "
             f"{'converged' if r['final']['converged'] else 'NOT converged'} ({r['final']['stopped']}).", "",
             "| start | final cost (quarter, first start's noise scale) | converged | " + " | ".join(f"`{f}`" for f in r["fields"]) + " |",
             "|---|---|---|" + "---|" * len(r["fields"])]
    for i, (c, ok, v) in enumerate(zip(st["costs"], st["converged"], st["values"])):
        lines.append(f"| {i} | {c:.6g} | {'yes' if ok else 'NO'} | " + " | ".join(f"{v[f]:.4g}" for f in r["fields"]) + " |")
    lines += ["", f"Wall time {r['wall_s']:.0f} s."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="3 starts on 6 trajectories, results not written")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    return realdata_main("identify_multistart", run, table, args)


if __name__ == "__main__":
    raise SystemExit(main())
