"""Benchmark the rollout engine: rollout-steps per second, against NumPy and SciPy baselines.

What is timed
-------------
*ripjax*: :func:`ripjax.parallel.sharded_rollout_batch` (``rollout_batch``'s computation,
the batch split over one XLA CPU device per core): a 5 s horizon at ``dt = 1 ms``
(5000 RK4 steps per rollout), the open-loop constant input ``const:1`` (1 V), the
per-rollout metrics accumulated in the scan carry (divergence check included), for each
batch size and dtype. ``rollout-steps/s = batch * 5000 / run time``. The first call's
tracing + lowering + XLA compilation is reported apart ("compile", summed from JAX's
compile-time events); the run time is the best of a few further calls (the machine may
be shared: the best is the least disturbed). At batch 10 000 the unsharded
``rollout_batch`` (one XLA device, XLA's own intra-op threading) is timed as well.

Baselines, measured in the same run, on the same model (float64 only):

* ``numpy-rk4``: :func:`ripjax.reference.rk4_rollout_numpy`, the same RK4 vectorized over
  the batch with NumPy (2x2 ``linalg.solve`` per stage, ``np.sin``/``np.cos``), final
  state only (no metrics: that is in its favour). Run over a shorter horizon (as many
  steps as fit in ~1 s) and reported per step;
* ``solve_ivp``: :func:`ripjax.reference.solve_ivp_rollout` (SciPy DOP853, rtol 1e-11,
  atol 1e-12: the accuracy reference of the tests) in a Python loop over a few rollouts of
  a 1 s horizon, reported as *equivalent 1 ms steps* per second (adaptive steps differ).

A consistency check compares ripjax's float64 final states with ``numpy-rk4``'s over the
full horizon for the first 30 samples of the batch (same RK4, same step: round-off only).

Shared machines. Each rate is reported twice: ``wall`` (measured: what the table is about)
and ``cpu`` = steps / (the process's CPU time / threads used), i.e. the rate the run would
have on an otherwise idle machine. On an idle machine the two agree; when other processes
share the cores (the load average is recorded before and after, and a warning printed),
``wall`` drops and ``cpu`` stays roughly put, so it tells contention from regressions.
Threads used: one per core for ripjax (sharded or not), one for the baselines.

Usage::

    python experiments/bench_engine.py            # full run (~2-3 minutes on 2 cores)
    python experiments/bench_engine.py --quick    # smoke run (seconds)
    python experiments/bench_engine.py --batches 1000 10000 --dtypes float32

Results: a table on stdout, ``<out>/bench_engine.json`` and ``<out>/bench_engine.png``
(default ``docs/results``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_BATCHES = (1, 30, 1000, 10_000, 100_000)
QUICK_BATCHES = (30, 1000)
DURATION, DT = 5.0, 1e-3
LEVEL = 1.0  # [V] the constant open-loop input


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="small subset for a smoke run")
    ap.add_argument("--batches", type=int, nargs="+", help=f"batch sizes (default {list(DEFAULT_BATCHES)})")
    ap.add_argument("--dtypes", nargs="+", choices=("float32", "float64"), default=None)
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "results", help="output folder")
    ap.add_argument("--devices", type=int, default=None, help="XLA CPU devices (default: one per core)")
    ap.add_argument("--no-plot", action="store_true", help="skip the PNG")
    ap.add_argument(
        "--wait-idle",
        type=float,
        default=0.0,
        metavar="S",
        help="before each measurement, wait up to S seconds for idle CPUs (Linux; default 0: no wait)",
    )
    return ap.parse_args(argv)


# ---- helpers -----------------------------------------------------------------------------


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _cores() -> int:
    from ripjax.parallel import usable_cores

    return usable_cores()


def _cpu_busy(interval: float = 1.0) -> float | None:
    """Fraction of all CPU time spent busy over ``interval`` seconds (Linux /proc/stat)."""

    def read():
        v = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
        return sum(v), v[3] + v[4]  # total, idle + iowait

    try:
        t0, i0 = read()
        time.sleep(interval)
        t1, i1 = read()
    except (OSError, ValueError, IndexError):
        return None
    return 1.0 - (i1 - i0) / max(1, t1 - t0)


def wait_idle(max_s: float, threshold: float = 0.1) -> float | None:
    """Wait (at most ``max_s``) until the CPUs are idle; returns the last busy fraction seen."""
    busy, t_end = None, time.perf_counter() + max_s
    while max_s > 0 and time.perf_counter() < t_end:
        busy = _cpu_busy()
        if busy is None or busy < threshold:
            break
    return busy


def _loadavg():
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:
        return None


class CompileTimer:
    """Sums JAX's trace / lower / XLA-compile durations reported while it is active."""

    EVENTS = ("jaxpr_trace_duration", "jaxpr_to_mlir_module_duration", "backend_compile_duration")

    def __init__(self):
        import jax.monitoring

        self.total = 0.0
        self.active = False
        jax.monitoring.register_event_duration_secs_listener(self._listen)

    def _listen(self, event, duration, **kw):
        if self.active and event.rsplit("/", 1)[-1] in self.EVENTS:
            self.total += duration

    def __enter__(self):
        self.total, self.active = 0.0, True
        return self

    def __exit__(self, *exc):
        self.active = False


def _initial_states(b: int, dtype, seed: int = 0):
    """Arm at rest at 0, pendulum anywhere with a small speed: a spread of motions."""
    import numpy as np

    u = np.random.default_rng(seed).uniform(-1.0, 1.0, (b, 2))  # row i does not depend on b
    x0 = np.zeros((b, 4))
    x0[:, 2] = np.pi * u[:, 0]
    x0[:, 3] = u[:, 1]
    return x0.astype(dtype)


def hlo_step_counts(compiled_text: str) -> dict:
    """Op counts of an optimized HLO module: per-step kernels and the step's hot ops.

    Every ``sincos`` evaluation has exactly one ``round-nearest-even`` (its range
    reduction); nothing else in a rollout rounds. The time step is the ``while`` body
    with the most fusions; its kernels are its ``fusion`` instructions.
    """
    comps, cur = {}, None
    for line in compiled_text.splitlines():
        m = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{$", line)
        if m and not line.startswith(" "):
            cur = m.group(1)
            comps[cur] = []
        elif cur is not None and line.startswith("  "):
            comps[cur].append(line)

    def count(name, op, seen=()):
        n = 0
        for l in comps.get(name, []):
            if re.search(rf"= \S+ {op}\(", l):
                n += 1
            for sub in re.findall(r"calls=%([\w.\-]+)", l):
                if sub not in seen:
                    n += count(sub, op, seen + (sub,))
        return n

    whiles = [l for ls in comps.values() for l in ls if " while(" in l]
    bodies = [re.search(r"body=%([\w.\-]+)", l).group(1) for l in whiles]
    if not bodies:
        return {}
    body = max(bodies, key=lambda b: sum(" fusion(" in l for l in comps[b]))
    return {
        "kernels_per_step": sum(" fusion(" in l for l in comps[body]),
        "copies_per_step": sum(" copy(" in l for l in comps[body]),
        "sincos_per_step": count(body, "round-nearest-even"),
        "divides_per_step": count(body, "divide"),
        "remainders_per_step": count(body, "remainder"),
        "mul_add_sub_per_step": sum(count(body, op) for op in ("multiply", "add", "subtract")),
    }


# ---- the measurements ---------------------------------------------------------------------


def bench_ripjax(runner, b, dtype_name, timer, budget_s, label, idle_s=0.0):
    """Time one (batch, dtype): first call (compile), then runs until ``budget_s`` is spent
    (2 to 10 of them); the rate is from the fastest (least disturbed) run."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import ripjax

    p = ripjax.preset("qube2")
    ctrl, gains = ripjax.parse_input_spec(f"const:{LEVEL}", DURATION)
    cfg = ripjax.RolloutConfig(duration=DURATION, dt=DT)
    x0 = jnp.asarray(_initial_states(b, np.dtype(dtype_name)))

    def call():
        return jax.block_until_ready(runner(p, ctrl, gains, x0, cfg))

    t0 = time.perf_counter()
    with timer:
        res = call()
    first = time.perf_counter() - t0
    compile_s = timer.total
    busy = wait_idle(idle_s)
    runs, cpus = [], []
    while len(runs) < 2 or (sum(runs) < budget_s and len(runs) < 10):
        t0, c0 = time.perf_counter(), time.process_time()
        res = call()
        runs.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    reps = len(runs)
    best = min(runs)
    steps = b * cfg.n_steps
    cores = min(len(jax.devices()), _cores()) if label == "sharded" else _cores()
    return {
        "engine": label,
        "batch": b,
        "dtype": dtype_name,
        "steps_per_rollout": cfg.n_steps,
        "compile_s": compile_s,
        "first_call_s": first,
        "run_s_best": best,
        "run_s_median": float(np.median(runs)),
        "reps": reps,
        "steps_per_s": steps / best,
        "steps_per_s_median": steps / float(np.median(runs)),
        "cpu_s_best": min(cpus),
        "threads": cores,
        "steps_per_s_cpu": steps / (min(cpus) / cores),
        "cpu_busy_before": busy,
        "diverged": int(np.sum(np.asarray(res.metrics.diverged))),
        "x_final": np.asarray(res.x_final[:30], np.float64),
    }


def bench_numpy(b, budget_s, idle_s=0.0):
    """numpy-rk4 over as many steps as fit in ~budget_s (at least 3), per-step rate."""
    import numpy as np

    import ripjax
    from ripjax.reference import rk4_rollout_numpy

    p = ripjax.preset("qube2")
    x0 = _initial_states(b, np.float64)
    t0 = time.perf_counter()
    rk4_rollout_numpy(p, x0, LEVEL, 3, DT)
    per_step = (time.perf_counter() - t0) / 3
    n = int(min(int(DURATION / DT), max(3, budget_s / per_step)))
    busy = wait_idle(idle_s)
    t0, c0 = time.perf_counter(), time.process_time()
    rk4_rollout_numpy(p, x0, LEVEL, n, DT)
    t, c = time.perf_counter() - t0, time.process_time() - c0
    return {
        "engine": "numpy-rk4",
        "batch": b,
        "dtype": "float64",
        "steps_timed": n,
        "run_s": t,
        "steps_per_s": b * n / t,
        "cpu_s_best": c,
        "threads": 1,
        "steps_per_s_cpu": b * n / c,
        "cpu_busy_before": busy,
    }


def bench_solve_ivp(n_rollouts, horizon, idle_s=0.0):
    import numpy as np

    import ripjax
    from ripjax.reference import solve_ivp_rollout

    p = ripjax.preset("qube2")
    x0 = _initial_states(n_rollouts, np.float64)
    t_eval = np.array([0.0, horizon])
    busy = wait_idle(idle_s)
    t0, c0 = time.perf_counter(), time.process_time()
    for i in range(n_rollouts):
        solve_ivp_rollout(p, x0[i], t_eval, v=lambda t: LEVEL)
    t, c = time.perf_counter() - t0, time.process_time() - c0
    steps = n_rollouts * round(horizon / DT)
    return {
        "engine": "solve_ivp",
        "batch": n_rollouts,
        "dtype": "float64",
        "horizon_s": horizon,
        "method": "DOP853 rtol=1e-11 atol=1e-12",
        "run_s": t,
        "steps_per_s": steps / t,
        "cpu_s_best": c,
        "threads": 1,
        "steps_per_s_cpu": steps / c,
        "cpu_busy_before": busy,
    }


def consistency(x_final_ripjax64, n=30):
    """Max |x_final(ripjax f64) - x_final(numpy-rk4)| over the first n samples, full horizon."""
    import numpy as np

    import ripjax
    from ripjax.reference import rk4_rollout_numpy

    x0 = _initial_states(n, np.float64)
    ref = rk4_rollout_numpy(ripjax.preset("qube2"), x0, LEVEL, int(round(DURATION / DT)), DT)
    return float(np.max(np.abs(ref - x_final_ripjax64[:n])))


def plot(results, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    style = {
        ("sharded", "float32"): dict(marker="o", color="C0", label="ripjax sharded, float32"),
        ("sharded", "float64"): dict(marker="s", color="C1", label="ripjax sharded, float64"),
        ("rollout_batch", "float32"): dict(
            marker="o", color="C0", mfc="none", ls="none", label="rollout_batch (1 device), float32"
        ),
        ("rollout_batch", "float64"): dict(
            marker="s", color="C1", mfc="none", ls="none", label="rollout_batch (1 device), float64"
        ),
        ("numpy-rk4", "float64"): dict(marker="^", color="C2", label="NumPy vectorized RK4, float64"),
    }
    for (eng, dt), st in style.items():
        rows = [r for r in results["rows"] if r["engine"] == eng and r["dtype"] == dt]
        rows.sort(key=lambda r: r["batch"])
        if rows:
            ax.plot([r["batch"] for r in rows], [r["steps_per_s"] / 1e6 for r in rows], **st)
    for r in results["rows"]:
        if r["engine"] == "solve_ivp":
            label = "solve_ivp loop (DOP853), equiv. 1 ms steps"
            ax.axhline(r["steps_per_s"] / 1e6, color="C3", ls="--", label=label)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("batch size (rollouts)")
    ax.set_ylabel("rollout-steps / s  [millions]")
    m = results["machine"]
    title = f"5 s rollouts at dt = 1 ms, RK4, metrics on; {m['cores']} cores, {m['devices']} XLA devices"
    ax.set_title(title, fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    fig.text(
        0.01, 0.005,
        f"{m['cpu']}; jax {m['jax']}; load avg before/after {m['load_avg_before']} / {m['load_avg_after']}",
        fontsize=6, color="0.4",
    )
    fig.tight_layout(rect=(0, 0.02, 1, 1))
    fig.savefig(path, dpi=130)
    plt.close(fig)


def main(argv=None):
    args = parse_args(argv)
    # One XLA CPU device per core: must happen before JAX creates its backend.
    from ripjax.parallel import set_host_device_count

    n_dev = set_host_device_count(args.devices)

    import jax
    import numpy as np

    import ripjax
    from ripjax.parallel import sharded_rollout_batch, usable_cores

    batches = tuple(args.batches or (QUICK_BATCHES if args.quick else DEFAULT_BATCHES))
    dtypes = tuple(args.dtypes or ("float32", "float64"))
    budget = 0.5 if args.quick else 3.0  # seconds of timed runs per measurement
    load0 = _loadavg()
    timer = CompileTimer()
    t_start = time.perf_counter()

    print(f"devices: {jax.devices()} (requested {n_dev}); usable cores: {usable_cores()}; load avg: {load0}")
    rows = []
    for dt in dtypes:
        for b in batches:
            r = bench_ripjax(sharded_rollout_batch, b, dt, timer, budget, "sharded", args.wait_idle)
            rows.append(r)
            print(
                f"  sharded       {dt} B={b:>6}: {r['steps_per_s'] / 1e6:8.2f} M steps/s  "
                f"(compile {r['compile_s']:.2f} s, run {r['run_s_best']:.3f} s x{r['reps']})"
            )
        if 10_000 in batches and not args.quick:
            r = bench_ripjax(ripjax.rollout_batch, 10_000, dt, timer, budget, "rollout_batch", args.wait_idle)
            rows.append(r)
            print(
                f"  rollout_batch {dt} B= 10000: {r['steps_per_s'] / 1e6:8.2f} M steps/s  "
                f"(compile {r['compile_s']:.2f} s, unsharded: one XLA device)"
            )

    np_budget = 0.3 if args.quick else 1.0
    for b in batches:
        r = bench_numpy(b, np_budget, args.wait_idle)
        rows.append(r)
        rate = r["steps_per_s"] / 1e6
        print(f"  numpy-rk4     float64 B={b:>6}: {rate:8.3f} M steps/s  ({r['steps_timed']} steps timed)")
    r = bench_solve_ivp(2 if args.quick else 10, 0.2 if args.quick else 1.0, args.wait_idle)
    rows.append(r)
    print(f"  solve_ivp     float64 x{r['batch']}: {r['steps_per_s'] / 1e6:8.4f} M equiv. steps/s")

    # HLO of the sharded step at the largest batch <= 10 000 (diagnostic).
    hlo = {}
    b_h = max([b for b in batches if b <= 10_000] or [min(batches)])
    for dt in dtypes:
        try:
            hlo[dt] = _hlo_counts(b_h, dt)
        except Exception as e:  # internal API: never fail the benchmark over it
            hlo[dt] = {"error": repr(e)}

    check = None
    r64 = [r for r in rows if r["engine"] == "sharded" and r["dtype"] == "float64" and r["batch"] >= 30]
    if r64:
        check = consistency(r64[0]["x_final"])

    # ---- report ----------------------------------------------------------------------------
    npy = {r["batch"]: r for r in rows if r["engine"] == "numpy-rk4"}
    print()
    print("Rollout-steps per second (5 s horizon, dt = 1 ms, RK4, open-loop 1 V, metrics on).")
    print("ripjax: best of the timed runs after the first call; compile = trace + lower + XLA")
    print("compile of the first call. Baselines (float64): numpy-rk4 timed over a shorter")
    print("horizon, solve_ivp over a few 1 s rollouts; both reported per (equivalent 1 ms) step.")
    print("'wall' is the measured rate. 'cpu' = steps / (process CPU time / threads used), the")
    print("rate on an otherwise idle machine (a diagnostic where the cores are shared; equal")
    print("to 'wall' when they are not); threads = cores for ripjax, 1 for the baselines.")
    print("busy%: CPU use by other processes just before the timed runs (with --wait-idle).")
    hdr = (
        f"{'engine':<14} {'dtype':<8} {'batch':>7} {'wall M/s':>9} {'cpu M/s':>9} {'compile s':>9} "
        f"{'run s':>8} {'reps':>4} {'x numpy':>8} {'(cpu)':>6} {'busy%':>5}"
    )
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        ref = npy.get(r["batch"]) if r["engine"] != "numpy-rk4" else None
        rat = "%.0fx" % (r["steps_per_s"] / ref["steps_per_s"]) if ref else "-"
        rat_c = "%.0fx" % (r["steps_per_s_cpu"] / ref["steps_per_s_cpu"]) if ref else "-"
        comp = "%.2f" % r["compile_s"] if "compile_s" in r else "-"
        run_s = r.get("run_s_best", r.get("run_s"))
        busy = "-" if r.get("cpu_busy_before") is None else "%.0f" % (100 * r["cpu_busy_before"])
        print(
            f"{r['engine']:<14} {r['dtype']:<8} {r['batch']:>7} {r['steps_per_s'] / 1e6:>9.3f} "
            f"{r['steps_per_s_cpu'] / 1e6:>9.3f} {comp:>9} {run_s:>8.3f} {r.get('reps', 1):>4} "
            f"{rat:>8} {rat_c:>6} {busy:>5}"
        )
    ratios = {}
    if 10_000 in npy:
        for dt in dtypes:
            rr = [r for r in rows if r["engine"] == "sharded" and r["dtype"] == dt and r["batch"] == 10_000]
            if rr:
                ratios[dt] = {
                    "wall": rr[0]["steps_per_s"] / npy[10_000]["steps_per_s"],
                    "cpu": rr[0]["steps_per_s_cpu"] / npy[10_000]["steps_per_s_cpu"],
                }
                w, c = ratios[dt]["wall"], ratios[dt]["cpu"]
                print(f"ratio vs numpy-rk4 at batch 10 000, {dt}: {w:.1f}x wall, {c:.1f}x cpu")
    for dt, h in hlo.items():
        print(f"optimized HLO of the step ({dt}, batch {b_h}): {h}")
    if check is not None:
        print(f"consistency: max |x_final ripjax f64 - numpy-rk4| over 30 samples, 5 s: {check:.2e}")
    load1 = _loadavg()
    total = time.perf_counter() - t_start
    print(f"load average before/after: {load0} / {load1}; total benchmark time {total:.0f} s")
    busy = bool(load0 and load1 and max(load0[0], load1[0]) > 1.5 * usable_cores())
    if busy:
        print("WARNING: other processes were using the cores (load average well above the core count):")
        print("         the wall-clock rates above are depressed; see the 'cpu' column.")

    out = {
        "description": "rollout-steps per second; see experiments/bench_engine.py docstring",
        "config": {
            "duration_s": DURATION,
            "dt_s": DT,
            "input": f"const:{LEVEL}",
            "preset": "qube2",
            "metrics": True,
        },
        "machine": {
            "cpu": _cpu_model(),
            "cores": usable_cores(),
            "devices": len(jax.devices()),
            "platform": platform.platform(),
            "python": platform.python_version(),
            "jax": jax.__version__,
            "numpy": np.__version__,
            "XLA_FLAGS": os.environ.get("XLA_FLAGS", ""),
            "load_avg_before": load0,
            "load_avg_after": load1,
            "busy": busy,
        },
        "quick": args.quick,
        "wait_idle_s": args.wait_idle,
        "rows": [{k: v for k, v in r.items() if k != "x_final"} for r in rows],
        "ratio_vs_numpy_at_10000": ratios,
        "hlo_step": {"batch": b_h, **hlo},
        "consistency_max_abs_vs_numpy": check,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_engine.json").write_text(json.dumps(out, indent=2))
    if not args.no_plot:
        plot(out, args.out / "bench_engine.png")
    png = "" if args.no_plot else f" and {args.out / 'bench_engine.png'}"
    print(f"wrote {args.out / 'bench_engine.json'}{png}")
    return 0


def _hlo_counts(b, dtype_name):
    """Compile the sharded step as the benchmark runs it and count its per-step ops."""
    import jax.numpy as jnp
    import numpy as np

    import ripjax
    from ripjax import parallel

    p = ripjax.preset("qube2")
    ctrl, gains = ripjax.parse_input_spec(f"const:{LEVEL}", DURATION)
    cfg = ripjax.RolloutConfig(duration=DURATION, dt=DT)
    x0 = jnp.asarray(_initial_states(b, np.dtype(dtype_name)))
    text = parallel.compiled_text(p, ctrl, gains, x0, cfg)
    return hlo_step_counts(text)


if __name__ == "__main__":
    sys.exit(main())
