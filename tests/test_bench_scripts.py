"""The engine and GPU benchmarks' quick modes run and write what the docs quote (no
timings asserted: those are the benchmarks' business). The NumPy and numba baselines are
checked against ripjax's trajectories by the benchmark itself before they are timed; here
the NumPy closed form is checked against ripjax's rollout directly, open loop and LQG."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))


def _run(script, *args, timeout=300):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("XLA_FLAGS", None)
    return subprocess.run([sys.executable, str(ROOT / "experiments" / script), *args], env=env,
                          capture_output=True, text=True, timeout=timeout)  # fmt: skip


@pytest.mark.parametrize("kind", ["lqg"])  # the open loop: test_bench_engine_quick (checked before timing)
def test_numpy_closed_form_is_ripjax_model(kind):
    import jax.numpy as jnp

    import _engine_baselines as eb
    import ripjax
    from bench_engine import make_loop

    p, ctrl, gains, cfg, x0_fn, g = make_loop(kind, 0.3)
    x0 = x0_fn(8, np.float64)
    ref = np.asarray(ripjax.rollout_batch(p, ctrl, gains, jnp.asarray(x0), cfg).x_final)
    lp = eb.loop_for(p, cfg, "lqg" if kind == "lqg" else "const", 1.0, g, np.float64)
    x = eb.numpy_rollout(lp, x0)
    assert np.max(np.abs(x - ref)) < 1e-10
    assert np.max(np.abs(x - x0)) > 1e-3  # it moved


def test_bench_engine_quick(tmp_path):
    p = _run("bench_engine.py", "--quick", "--loops", "open", "--dtypes", "float64", "--batches", "32",
             "--no-numba", "--no-hlo", "--no-plot", "--out", str(tmp_path))  # fmt: skip
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads((tmp_path / "bench_engine.json").read_text())
    engines = {r["engine"] for r in res["rows"]}
    assert {"sharded", "numpy-cf", "solve_ivp"} <= engines
    (q,) = res["ripjax_over_fastest_baseline"]
    assert q["loop"] == "open" and q["fastest"] == "numpy-cf" and q["ripjax_over_fastest_wall"] > 0
    base = [r for r in res["rows"] if r["engine"] == "numpy-cf"]
    assert base and all(r["max_rel_err_vs_ripjax"] <= res["config"]["tolerance_vs_ripjax"]["float64"] for r in base)


def test_bench_gpu_quick(tmp_path):
    # the engine part only: the sweep and GA parts are the CLI's sweep and tune (tested in
    # their own files; together ~40 s of compilation here); on a GPU all three run
    p = _run("bench_gpu.py", "--quick", "--parts", "engine", "--dtypes", "float32", "--out", str(tmp_path))
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
    res = json.loads((tmp_path / "bench_gpu.json").read_text())
    assert res["machine"]["backend"] == "cpu"
    assert len(res["engine"]["rows"]) == 2 and res["engine"]["best_steps_per_s"] > 0
