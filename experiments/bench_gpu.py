"""One short run that measures ripjax on whatever accelerator is present (a GPU the first
time one is available), and writes ``docs/results/bench_gpu.json``.

Three parts, in one process, on ``jax.default_backend()`` (``cuda`` with ``pip install
".[cuda12]"``; on a CPU it runs the same code, sharded over the cores):

1. **engine**: rollout-steps/s of ``rollout_batch`` (one GPU; on a CPU the sharded
   runner) at batch 1 000 / 10 000 / 100 000 / 1 000 000, float32 and float64, the open
   loop (1 V) and the LQG closed loop of ``bench_engine.py`` (5 s at 1 ms, metrics on).
   The issue's target on one H100: >= 1e10 rollout-steps/s (the arithmetic ceiling is
   about 2e10 at ~360 flop per step);
2. **sweep**: ``ripjax sweep --controller l1-lqg --preset rotpen --dist-preset thesis
   --n 1000000`` (the README's sweep, 100 x larger), whole command in-process;
3. **GA**: ``ripjax tune --pop 4096 --gens 100`` (the thesis protocol's GA, population
   4096, 100 generations), whole command in-process.

Each part records wall time, compile time (``jax.monitoring``) and its own rate; a part
that fails is recorded with its error and the others still run.

Usage::

    python experiments/bench_gpu.py            # on the GPU machine (minutes)
    python experiments/bench_gpu.py --quick    # tiny sizes on any backend (a test runs it)
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import platform
import sys
import tempfile
import time
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

FULL = {"batches": (1000, 10_000, 100_000, 1_000_000), "sweep_n": 1_000_000, "pop": 4096, "gens": 100,
        "duration": 5.0}  # fmt: skip
QUICK = {"batches": (64,), "sweep_n": 64, "pop": 8, "gens": 2, "duration": 0.2}
TARGET_STEPS_PER_S = 1e10  # one H100, the target


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes (seconds)")
    ap.add_argument("--out", type=Path, default=None, help="output folder (default docs/results; quick: a temp folder)")
    ap.add_argument("--parts", nargs="+", choices=("engine", "sweep", "ga"), default=("engine", "sweep", "ga"))
    ap.add_argument("--dtypes", nargs="+", choices=("float32", "float64"), default=("float32", "float64"))
    return ap.parse_args(argv)


def engine_part(sizes, dtypes, timer):
    import jax

    import ripjax
    from bench_engine import bench_ripjax
    from ripjax.parallel import sharded_rollout_batch

    on_cpu = jax.default_backend() == "cpu"
    runner, label = (sharded_rollout_batch, "sharded") if on_cpu else (ripjax.rollout_batch, "rollout_batch")
    rows = []
    for loop in ("open", "lqg"):
        for dt in dtypes:
            for b in sizes["batches"]:
                r = bench_ripjax(runner, loop, b, dt, timer, 0.3 if b < 100_000 else 1.0, label, sizes["duration"])
                r.pop("x_final")
                rows.append(r)
                print(f"  engine {loop:<4} {dt} B={b:>8}: {r['steps_per_s']:.3e} steps/s (compile {r['compile_s']:.2f} s)",
                      flush=True)  # fmt: skip
    return {"runner": label, "rows": rows, "best_steps_per_s": max(r["steps_per_s"] for r in rows),
            "target_steps_per_s": TARGET_STEPS_PER_S}  # fmt: skip


def _cli(argv, timer):
    from ripjax.cli import main

    buf = io.StringIO()
    t0 = time.perf_counter()
    with timer, contextlib.redirect_stdout(buf), contextlib.redirect_stderr(io.StringIO()):
        rc = main(argv)
    wall = time.perf_counter() - t0
    if rc != 0:
        raise RuntimeError(f"ripjax {' '.join(argv)} exited {rc}")
    return wall, buf.getvalue()


def sweep_part(sizes, timer, tmp):
    argv = ["sweep", "--controller", "l1-lqg", "--preset", "rotpen", "--dist-preset", "thesis", "--n",
            str(sizes["sweep_n"]), "--duration", str(sizes["duration"]), "--out", str(tmp / "sweep")]  # fmt: skip
    wall, out = _cli(argv, timer)
    summary = json.loads((tmp / "sweep" / "summary.json").read_text())
    steps = sizes["sweep_n"] * round(sizes["duration"] / 1e-3)
    return {"argv": argv, "wall_s": wall, "compile_s": timer.total, "rollouts_per_s": sizes["sweep_n"] / wall,
            "steps_per_s_whole_command": steps / wall, "success_rate": summary.get("success_rate"),
            "own_timing": [l for l in out.splitlines() if l.startswith("time:")]}  # fmt: skip


def ga_part(sizes, timer, tmp):
    argv = ["tune", "--pop", str(sizes["pop"]), "--gens", str(sizes["gens"]), "--duration", str(sizes["duration"]),
            "--no-cache", "--out", str(tmp / "tune"), "--json"]  # fmt: skip
    wall, out = _cli(argv, timer)
    res = json.loads((tmp / "tune" / "result.json").read_text())
    return {"argv": argv, "wall_s": wall, "compile_s": timer.total, "best_fitness": res.get("best_fitness"),
            "timing": res.get("timing")}  # fmt: skip


def main(argv=None) -> int:
    args = parse_args(argv)
    from ripjax.parallel import set_host_device_count

    set_host_device_count()  # CPU: one device per core (no effect on a GPU backend)
    import jax

    from bench_engine import CompileTimer, _cpu_model, _loadavg

    sizes = QUICK if args.quick else FULL
    timer = CompileTimer()
    dev = jax.devices()[0]
    res = {
        "description": "ripjax on the present accelerator; see experiments/bench_gpu.py",
        "quick": args.quick,
        "sizes": {k: list(v) if isinstance(v, tuple) else v for k, v in sizes.items()},
        "machine": {"backend": jax.default_backend(), "device_kind": dev.device_kind, "devices": len(jax.devices()),
                    "cpu": _cpu_model(), "jax": jax.__version__, "platform": platform.platform(),
                    "load_avg_before": _loadavg()},  # fmt: skip
    }
    print(f"backend {jax.default_backend()}: {len(jax.devices())} x {dev.device_kind}", flush=True)
    with tempfile.TemporaryDirectory(prefix="ripjax-bench-gpu-") as t:
        tmp = Path(t)
        for part in args.parts:
            t0 = time.perf_counter()
            try:
                if part == "engine":
                    res[part] = engine_part(sizes, args.dtypes, timer)
                elif part == "sweep":
                    res[part] = sweep_part(sizes, timer, tmp)
                else:
                    res[part] = ga_part(sizes, timer, tmp)
            except Exception as e:  # record and go on: one short run should bring back what it can
                res[part] = {"error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc(limit=5)}
            res[part]["part_wall_s"] = time.perf_counter() - t0
            print(f"{part}: {json.dumps({k: v for k, v in res[part].items() if k not in ('rows', 'traceback')}, default=str)[:400]}",
                  flush=True)  # fmt: skip
    res["machine"]["load_avg_after"] = _loadavg()
    out = args.out or (Path(tempfile.mkdtemp(prefix="bench-gpu-")) if args.quick else ROOT / "docs" / "results")
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_gpu.json").write_text(json.dumps(res, indent=2, default=str))
    print(f"wrote {out / 'bench_gpu.json'}")
    return 1 if any("error" in res[p] for p in args.parts) else 0


if __name__ == "__main__":
    sys.exit(main())
