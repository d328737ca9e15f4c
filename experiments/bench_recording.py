"""Benchmark: how long it takes to write the Rerun recording of a 10 s rollout at 1 ms.

The rollout: ``energy+l1-lqg`` on ``rotpen`` from hanging, the controller sampled every
plant step (``ctrl_dt = 1 ms``) and every sample kept: 10 001 samples of the state, the
input, the mode and the seven L1 estimates (every entity of a recording is present:
3-D transforms at full rate, 18 time series). Timed: :func:`ripjax.viz.record_trajectory`
from the trajectory in memory to the closed ``.rrd`` on disk (the rollout itself is not
timed). The first call includes importing ``rerun``; the next ones are repeated and the
median is reported. The requirement is under 1 s.

Run: ``python experiments/bench_recording.py [--repeat N]`` (prints the times).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp

import ripjax
from ripjax.closed_loop import build
from ripjax.engine import rollout


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args(argv)
    p = ripjax.preset("rotpen")
    cl = build("energy+l1-lqg", p, {"timing": {"ctrl_dt": 1e-3}}, preset_name="rotpen")
    cfg = cl.rollout_config(10.0, dt=1e-3, save_every=1)
    res = jax.block_until_ready(rollout(p, cl.controller, cl.gains, jnp.zeros(4), cfg))  # not timed
    tr = res.trajectory
    n = int(tr.t.shape[0])
    assert "rerun" not in sys.modules, "rerun must not be imported before the first recording"
    from ripjax.viz import record_trajectory

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "bench.rrd"
        t0 = time.perf_counter()
        import rerun  # noqa: F401  (timed apart: ripjax imports it on the first recording)

        t_import = time.perf_counter() - t0
        record_trajectory(path, tr, p, name="bench")
        first = time.perf_counter() - t0
        times = []
        for i in range(args.repeat):
            t0 = time.perf_counter()
            record_trajectory(Path(d) / f"bench{i}.rrd", tr, p, name="bench")
            times.append(time.perf_counter() - t0)
        size = path.stat().st_size
    med = statistics.median(times) if times else first
    print(f"rollout: 10 s at dt = 1 ms, {n} samples, {len(tr.extra)} recorded controller values")
    print(f"first recording: {first:.3f} s, of which importing rerun {t_import:.3f} s")
    print(f"next recordings: median {med:.3f} s over {len(times)} (min {min(times or [first]):.3f} s); "
          f"file {size / 1e6:.1f} MB")  # fmt: skip
    print("requirement: under 1 s ->", "met" if max(first, med) < 1.0 else "NOT met")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
