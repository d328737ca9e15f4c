"""The MPC's compute: one instance per sample against the 2 ms sample, batched throughput,
and a sweep over perturbed plants in one jitted call.

The loop is ``ripjax simulate --controller mpc``'s (``closed_loop.build("mpc", qube2)``,
the default ``[mpc]`` table: horizon 50 samples of 10 ms, 2 iLQR iterations per sample).

1. One instance: the controller's ``step`` jitted alone (the MPC's whole work per sample:
   the velocity filter, the warm start, the iLQR iterations), called from Python once per
   sample with a fresh observation each time (the states of a nominal swing-up, so the
   solver sees what it sees in the loop), synchronized after each call, after a warm-up:
   median, 90th and 99th percentile and max per sample [us] of the wall time, against the
   2 ms sample of the other loops and the MPC's own 10 ms, and the same of the process's
   CPU time per call (``time.process_time``: what the call computed, without the time the
   process waited for a core on a shared machine). CPU, this process's one device (XLA's
   CPU client may use more than one thread inside a call). ``--passes`` passes over the
   samples (each from a fresh controller state): on a shared machine the least disturbed
   pass's median is the closest to the cost on a core of one's own.
2. Batched: ``vmap`` of the step over ``B`` instances (each its own state and
   observation), one jitted call per sample: samples per second.
3. A sweep: ``ripjax.sweep.run_sweep`` over ``--sweep-n`` plants drawn from the
   ``qube2-tolerances`` distribution (start hanging, ``alpha ~ U(-0.1, 0.1)``), float32,
   ``--duration`` s each, chunk = n (one jitted call): wall, compile and run time, the
   success count and the swing-up time quantiles.

``python experiments/bench_mpc.py [--quick] [--out DIR]``; writes
``docs/results/bench_mpc.{json,md}``. ``--quick``: synthetic states instead of the
nominal run's, 50 timed samples, B = 4, a sweep of 4 plants over 0.5 s (what
``tests/test_mpc.py`` runs; no timing is asserted).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import ripjax  # noqa: E402
from ripjax.closed_loop import build  # noqa: E402
from ripjax.controllers.base import Observation  # noqa: E402

PRESET = "qube2"
SAMPLE_2MS = 2e-3


def loop_and_states(n: int, quick: bool = False):
    """The MPC loop and ``n`` observations: the states of a nominal swing-up from hanging,
    every 10 ms sample (repeated when ``n`` is longer than the 5 s run); ``quick``: no run
    (it would compile one more program), the pendulum angle from 0 to pi at 2 rad/s."""
    p = ripjax.preset(PRESET)
    loop = build("mpc", p, preset_name=PRESET)
    if quick:
        al = np.linspace(0.0, np.pi, n)
        return loop, np.stack([0 * al, 0 * al, al, 0 * al + 2.0], axis=1), None, None
    cfg = loop.rollout_config(5.0, dt=1e-3, save_every=1)
    res = ripjax.rollout(p, loop.controller, loop.gains, jnp.asarray([0.0, 0.0, 0.05, 0.0]), cfg)
    x = np.asarray(res.trajectory.x)
    x = np.concatenate([x] * (1 + n // len(x)))[:n]
    return loop, x, bool(res.metrics.success), float(res.metrics.swingup_time)


def one_instance(loop, xs, passes: int, warmup: int = 5) -> dict:
    step = jax.jit(loop.controller.step)
    g = loop.gains
    c = loop.controller.init(g, jnp.asarray(xs[0]))
    obs = [Observation(x=jnp.asarray(x), y=jnp.asarray(x[::2]), u_prev=jnp.asarray(0.0)) for x in xs]
    t0 = time.perf_counter()
    u, c = step(g, c, obs[0], jnp.asarray(0.0))
    jax.block_until_ready(u)
    compile_s = time.perf_counter() - t0
    for o in obs[:warmup]:
        u, c = step(g, c, o, jnp.asarray(0.0))
    jax.block_until_ready(u)
    ts, cpu, medians = [], [], []
    for _ in range(passes):
        c = loop.controller.init(g, jnp.asarray(xs[0]))
        t_pass = []
        for o in obs:
            t0, c0 = time.perf_counter(), time.process_time()
            u, c = step(g, c, o, jnp.asarray(0.0))
            jax.block_until_ready(u)
            t_pass.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
        ts += t_pass
        medians.append(1e6 * float(np.median(t_pass)))
    us, cus = 1e6 * np.asarray(ts), 1e6 * np.asarray(cpu)
    return {"samples": len(ts), "passes": passes, "pass_medians_us": medians, "best_pass_median_us": min(medians),
            "compile_s": compile_s, "median_us": float(np.median(us)),
            "p90_us": float(np.percentile(us, 90)), "p99_us": float(np.percentile(us, 99)), "max_us": float(us.max()),
            "cpu_median_us": float(np.median(cus)), "cpu_p99_us": float(np.percentile(cus, 99)),
            "cpu_max_us": float(cus.max()),
            "share_of_2ms_median": float(np.median(us)) / (1e6 * SAMPLE_2MS),
            "share_of_ctrl_dt_median": float(np.median(us)) / (1e6 * loop.ctrl_dt)}  # fmt: skip


def batched(loop, xs, B: int, repeats: int) -> dict:
    g = loop.gains
    step = jax.jit(jax.vmap(loop.controller.step, in_axes=(None, 0, 0, None)))
    x = jnp.asarray(np.stack([xs[(7 * i) % len(xs)] for i in range(B)]))
    c = jax.vmap(loop.controller.init, in_axes=(None, 0))(g, x)
    obs = Observation(x=x, y=x[:, ::2], u_prev=jnp.zeros(B), active=jnp.ones(B, bool))
    t0 = time.perf_counter()
    u, c = step(g, c, obs, jnp.asarray(0.0))
    jax.block_until_ready(u)
    compile_s = time.perf_counter() - t0
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        u, c = step(g, c, obs, jnp.asarray(0.0))
        jax.block_until_ready(u)
        ts.append(time.perf_counter() - t0)
    t, t_min = statistics.median(ts), min(ts)
    return {"B": B, "compile_s": compile_s, "call_s_median": t, "samples_per_s": B / t, "us_per_instance": 1e6 * t / B,
            "call_s_min": t_min, "samples_per_s_best": B / t_min}  # fmt: skip


def sweep(n: int, duration: float) -> dict:
    from ripjax.distributions import dist_preset
    from ripjax.sweep.runner import run_sweep

    p = ripjax.preset(PRESET)
    loop = build("mpc", p, preset_name=PRESET)
    t0 = time.perf_counter()
    res = run_sweep(loop, p, dist_preset("qube2-tolerances"), n=n, chunk=n, duration=duration, plot=False)
    wall = time.perf_counter() - t0
    q = res["quantiles"]["success"].get("swingup_time", {})
    return {"n": n, "duration_s": duration, "dtype": "float32", "chunks": res["timing"]["chunks"], "wall_s": wall,
            "timing": res["timing"], "success": res["success"], "diverged": res["diverged"],
            "swingup_time_p5_p50_p95": [q.get("p5"), q.get("p50"), q.get("p95")],
            "sensitivity_ranking": res["sensitivity"]["ranking_by_mutual_information"]}  # fmt: skip


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="50 samples, B = 4, a 4-plant 0.5 s sweep")
    ap.add_argument("--out", type=Path, default=None, help="folder for bench_mpc.{json,md} (default docs/results)")
    ap.add_argument("--samples", type=int, default=None)
    ap.add_argument("--passes", type=int, default=None, help="passes over the samples (default 5; quick 1)")
    ap.add_argument("--batches", default=None, help="comma-separated B (default 16,256,1024)")
    ap.add_argument("--sweep-n", type=int, default=None)
    ap.add_argument("--duration", type=float, default=None)
    a = ap.parse_args(argv)
    q = a.quick
    n_samples = a.samples or (50 if q else 500)
    bs = [int(b) for b in (a.batches or ("4" if q else "16,256,1024")).split(",")]
    sweep_n, dur = a.sweep_n or (4 if q else 1000), a.duration or (0.5 if q else 5.0)
    loop, xs, ok, t_up = loop_and_states(n_samples, q)
    cfg = loop.config["mpc"]
    res = {"preset": PRESET, "quick": q, "device": str(jax.devices()[0]), "cpu_count": os.cpu_count(),
           "load": list(os.getloadavg()), "ctrl_dt": loop.ctrl_dt, "mpc": cfg,
           "nominal_swingup": {"success": ok, "swingup_time_s": t_up},
           "one_instance": one_instance(loop, xs, a.passes or (1 if q else 5)),
           "batched": [batched(loop, xs, B, 3 if q else 10) for B in bs],
           "sweep": sweep(sweep_n, dur)}  # fmt: skip
    o, s = res["one_instance"], res["sweep"]
    rows = "\n".join(f"| {b['B']} | {b['call_s_median'] * 1e3:.2f} | {b['samples_per_s']:.0f} | {b['us_per_instance']:.0f} "
                     f"| {b['samples_per_s_best']:.0f} |" for b in res["batched"])  # fmt: skip
    sq = s["swingup_time_p5_p50_p95"]
    fmt = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
    nominal = "" if q else f"Nominal swing-up from 0.05 rad: success {ok}, swing-up time {t_up:.2f} s.\n\n"
    text = (
        f"# MPC compute ({res['device']}, {res['cpu_count']} cores, load {res['load'][0]:.1f})\n\n"
        f"`mpc` on {PRESET}: horizon {cfg['horizon']} samples of {loop.ctrl_dt * 1e3:.0f} ms, "
        f"{cfg['iterations']} iLQR iterations per sample.\n\n{nominal}"
        f"One instance, jitted step, after compile ({o['compile_s']:.1f} s), {o['passes']} pass(es) of "
        f"{o['samples'] // o['passes']} samples: median of the least disturbed pass {o['best_pass_median_us']:.0f} us "
        f"(pass medians {', '.join(f'{m:.0f}' for m in o['pass_medians_us'])}); all samples: "
        f"median {o['median_us']:.0f} us, p90 {o['p90_us']:.0f}, p99 {o['p99_us']:.0f}, max {o['max_us']:.0f} us "
        f"per sample = {100 * o['share_of_2ms_median']:.0f} % of a 2 ms sample, "
        f"{100 * o['share_of_ctrl_dt_median']:.0f} % of the MPC's {loop.ctrl_dt * 1e3:.0f} ms sample. "
        f"CPU time per sample: median {o['cpu_median_us']:.0f} us, p99 {o['cpu_p99_us']:.0f}, max {o['cpu_max_us']:.0f} us.\n\n"
        f"Batched (vmap of the step, one call per sample; medians, and the fastest call's rate):\n\n"
        f"| B | call [ms] | samples/s | us per instance | samples/s, fastest call |\n"
        f"|---|---|---|---|---|\n{rows}\n\n"
        f"Sweep: {s['n']} plants (qube2-tolerances, from hanging), {s['duration_s']} s each, float32, "
        f"{s['chunks']} jitted call(s): wall {s['wall_s']:.1f} s (compile {s['timing']['compile_s']:.1f} s, "
        f"run {s['timing']['run_s']:.1f} s); success {s['success']} of {s['n']}, diverged {s['diverged']}; "
        f"swing-up time p5/p50/p95 {fmt(sq[0])} / {fmt(sq[1])} / {fmt(sq[2])} s; "
        f"success by mutual information: {', '.join(s['sensitivity_ranking'][:3]) or '-'}.\n"
    )
    if a.out is None:
        from _results import write_results

        write_results("bench_mpc", res, text)
    else:
        a.out.mkdir(parents=True, exist_ok=True)
        (a.out / "bench_mpc.json").write_text(json.dumps(res, indent=1))
        (a.out / "bench_mpc.md").write_text(text)
        print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
