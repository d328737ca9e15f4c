"""Compile time of the device runner (:class:`ripjax.parallel.DeviceMap`) on N CPU devices:
one compilation loaded for every other device (``retarget``) against one compilation per
device (``per_device``, what the runner did before, and still does where loading fails).

``python experiments/bench_device_compile.py [--devices N] [--repeats R] [--out DIR]``

Each measurement builds the :class:`DeviceMap` of a batch of closed-loop rollouts (LQR on
qube2, 0.2 s, ``16 N`` samples: every device gets a block) with a fresh program key, so
that nothing is reused from an earlier measurement (JAX's persistent compilation cache is
not turned on here); the two ways alternate ``R`` times. Also checked: both give bitwise
the same results. Prints the medians and writes ``bench_device_compile.json`` (timings
only: nothing for the suite to compare; the machine's load is recorded with them).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--devices", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent.parent / "docs" / "results")
    args = ap.parse_args(argv)

    from ripjax.parallel import set_host_device_count

    if set_host_device_count(args.devices) is None:
        print("JAX started before this script could set the device count", file=sys.stderr)
        return 1
    import jax
    import numpy as np

    import ripjax
    from ripjax import parallel
    from ripjax.closed_loop import build
    from ripjax.engine import simulate

    assert jax.device_count() == args.devices, jax.devices()
    p = ripjax.preset("qube2")
    cl = build("lqr", p, preset_name="qube2")
    cfg = cl.rollout_config(0.2)
    b = 16 * args.devices
    x0 = np.zeros((b, 4))
    x0[:, 2] = np.pi + np.linspace(-0.2, 0.2, b)

    def one(x, gains):
        return simulate(cfg, cl.controller, p, gains, x).metrics

    keep = parallel._load  # how the device runner loads the first device's executable for the others
    times = {"retarget": [], "per_device": []}
    results = {}
    for r in range(args.repeats):
        for way in times:
            parallel._load = keep if way == "retarget" else (lambda blob, device: None)
            t = time.perf_counter()
            m = parallel.DeviceMap(one, x0, cl.gains, key=("bench_device_compile", way, r))
            times[way].append(time.perf_counter() - t)
            results[way] = m.start(x0).result()
    parallel._load = keep
    same = all(np.array_equal(u, v, equal_nan=True) for u, v in
               zip(jax.tree_util.tree_leaves(results["retarget"]), jax.tree_util.tree_leaves(results["per_device"])))  # fmt: skip
    med = {k: float(np.median(v)) for k, v in times.items()}
    res = {"devices": args.devices, "samples": b, "repeats": args.repeats, "bitwise_same": bool(same),
           "compile_s": {k: [round(x, 3) for x in v] for k, v in times.items()},
           "median_s": {k: round(v, 3) for k, v in med.items()}, "speedup": round(med["per_device"] / med["retarget"], 2),
           "load": os.getloadavg()[0], "cores": os.cpu_count(), "jax": jax.__version__}  # fmt: skip
    print(f"DeviceMap on {args.devices} devices: compile once + load {med['retarget']:.2f} s, "
          f"compile per device {med['per_device']:.2f} s ({res['speedup']}x), bitwise same: {same}, "
          f"load {res['load']:.1f} on {res['cores']} cores")  # fmt: skip
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_device_compile.json").write_text(json.dumps(res, indent=1) + "\n")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
