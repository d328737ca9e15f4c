r"""The sweep runner: sample, simulate and reduce in chunks, sharded over devices and processes.

Pipeline. The ``n`` samples are cut into chunks of ``L`` consecutive global indices. One
chunk is **one jitted call** that, for every index ``i`` in it, draws the sample
(:meth:`ripjax.distributions.ResolvedSpec.sample` with ``fold_in(key(seed), i)``), builds
and checks the plant, simulates the closed loop (:func:`ripjax.engine.simulate`) and
returns the sampled values and metrics. Nothing in a chunk depends on the chunk's size or
position, so neither does any sample.

Devices. The chunk runs on the local devices through :class:`ripjax.parallel.DeviceMap`
(bitwise the same on 1, 2 or 4 devices): device ``d`` simulates indices ``start + d P +
[0, P)``, ``P`` a multiple of :data:`ALIGN`, in blocks of at most ``block``.

Processes. With :func:`jax.distributed.initialize` run first, process ``q`` of ``Q``
simulates chunks ``q, q + Q, q + 2Q, ...`` on its own devices; after each round the
results are gathered with :func:`jax.experimental.multihost_utils.process_allgather`
and process 0 writes and reduces them in index order (the others return None). All
processes must have the same number of local devices.

Streaming. The next chunk is started before the current one is written and reduced, so
the host work overlaps the simulation; memory is
bounded by a few chunks plus the online summary (:mod:`ripjax.sweep.summary`).

Models. The controller keeps the nominal plant as its model (the closed loop is built
once); only the simulated plant varies. Gains are cast to the rollout's dtype.
"""

from __future__ import annotations

import json
import resource
import time
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ..closed_loop import ClosedLoop, parse_name
from ..distributions import Choice, DistSpec, ResolvedSpec, Uniform
from ..batch import cast_floats
from ..parallel import DeviceMap, device_mesh, plan
from ..params import FIELDS, PlantParams
from ..engine import Metrics, simulate
from ..sensors import Sensor
from .summary import OnlineSummary, jsonable
from ..io import atomic_savez, atomic_write_text
from .writer import SampleWriter, have_pyarrow

__all__ = ["run_sweep", "default_x0", "plan_chunks", "METRIC_COLUMNS", "THESIS_TILT"]

ALIGN = 64  # samples per device are a multiple of this (whole SIMD vectors)
BLOCK = 4096  # most samples a device simulates at once
THESIS_TILT = float(np.deg2rad(15.66))
METRIC_COLUMNS = Metrics._fields + ("settling_time",)


def default_x0(controller_name: str) -> dict:
    """Initial-state distributions used where the distribution file gives none:
    loops with a swing-up start hanging, ``alpha ~ U(-0.1, 0.1)`` rad, at rest; a
    stabilizer alone starts at the thesis's disturbance, ``tilt = +-15.66 deg`` (either
    sign, equally likely), at rest."""
    swing, _ = parse_name(controller_name)
    if swing is not None:
        return {"x0.alpha": Uniform(-0.1, 0.1)}
    return {"x0.tilt": Choice((-THESIS_TILT, THESIS_TILT))}


def _ceil(a: int, b: int) -> int:
    return -(-a // b)


def plan_chunks(n: int, chunk: int, n_dev: int, block: int = BLOCK) -> tuple[int, int, int]:
    """``(chunk_len, per_device, blocks_per_device)`` for ``n`` samples, a requested chunk
    size and ``n_dev`` devices: :func:`ripjax.parallel.plan` of the chunk in whole
    :data:`ALIGN`-sample vectors."""
    per, n_blk = plan(min(chunk, n), n_dev, block, ALIGN)
    return per * n_dev, per, n_blk


def _sample_setup(spec: ResolvedSpec, dtype, with_sensor: bool):
    """``setup(idx, base_sensor, key) -> (vals, ok, code, simulate_args)``: the sample with
    global index ``idx``, drawn from ``fold_in(key, idx)``, and the arguments after
    ``(cfg, controller)`` that :func:`ripjax.engine.simulate` gets for it (``gains`` is
    left out: ``simulate_args`` is ``(plant, x0, key, sensor, disturbance)``)."""
    base = spec.base_params()

    def setup(idx, bsens, key):
        k = jax.random.fold_in(key, idx)
        vals = spec.sample(k, idx)
        plant = spec.plant(vals)
        x0 = spec.x0(vals)
        sens_vals = None
        if with_sensor:
            sens_vals = (
                vals.get("sensor.noise_theta", bsens[0]),
                vals.get("sensor.noise_alpha", bsens[1]),
                vals.get("sensor.counts_per_rev", bsens[2]),
            )
        ok, code = spec.check(plant, x0, vals, sens_vals if spec.has_sensor else None)
        # a rejected sample is not simulated: the nominal plant stands in, its metrics are dropped
        plant_sim = PlantParams(*[jnp.where(ok, getattr(plant, f), getattr(base, f)) for f in FIELDS],
                                residual=plant.residual)  # a gray-box plant's residual is the nominal's
        x0_sim = jnp.where(ok, x0, 0.0).astype(dtype)
        sensor = None
        if with_sensor:
            nt, na, cpr = (jnp.where(ok, v, 0.0) for v in sens_vals)
            sensor = Sensor(noise_std=jnp.stack([nt, na]), counts_per_rev=cpr)
        disturbance = None
        if spec.has_disturbance:
            amp = jnp.where(ok, vals["disturbance.amplitude"], 0.0).astype(dtype)
            t_a = vals["disturbance.start"]
            t_b = t_a + vals["disturbance.width"]
            zero = jnp.zeros((), dtype)

            def disturbance(t):
                return jnp.where((t >= t_a) & (t < t_b), amp, zero)

        return vals, ok, code, (plant_sim, x0_sim, jax.random.fold_in(k, 1), sensor, disturbance)

    return setup


def _one_sample(cfg, controller, spec: ResolvedSpec, dtype, with_sensor: bool):
    """``one(idx, (gains, base_sensor, key_data)) -> outputs`` of the sample with global index
    ``idx`` (with ``cfg.save_every`` set, also its simulated ``plant`` and its ``result``, the
    whole :class:`~ripjax.engine.RolloutResult`)."""
    setup = _sample_setup(spec, dtype, with_sensor)

    def one(idx, shared):
        gains, bsens, key_data = shared
        vals, ok, code, (plant, x0, k, sensor, disturbance) = setup(idx, bsens, jax.random.wrap_key_data(key_data))
        res = simulate(cfg, controller, plant, gains, x0, k, sensor, disturbance)
        out = {"values": vals, "accepted": ok, "code": code, "metrics": res.metrics._asdict()}
        if cfg.save_every is not None:
            out |= {"plant": plant, "result": res}
        return out

    return one


def _rows(out, spec: ResolvedSpec, first: int, valid: int) -> dict[str, np.ndarray]:
    """Host-side rows of one chunk's output (numpy), the first ``valid`` samples."""
    acc = np.asarray(out["accepted"])[:valid]
    code = np.asarray(out["code"])[:valid]
    rules = np.asarray(spec.rules() + ("",), dtype=object)
    rows = {
        "index": np.arange(first, first + valid, dtype=np.int64),
        "accepted": acc,
        "rejected_rule": rules[np.where(code < 0, len(rules) - 1, code)].astype(str),
        "rejected_code": code.astype(np.int32),
    }
    for c in spec.columns:
        rows[c] = np.asarray(out["values"][c], np.float64)[:valid]
    m = {k: np.asarray(v)[:valid] for k, v in out["metrics"].items()}
    for k, v in m.items():
        if v.dtype == bool:
            v = v & acc
        elif np.issubdtype(v.dtype, np.floating):
            v = np.where(acc, v, np.nan).astype(v.dtype)
        else:
            v = np.where(acc, v, -1).astype(v.dtype)
        rows[k] = v
    st = np.where(rows["success"], m["t_last_out"], np.inf).astype(m["t_last_out"].dtype)
    rows["settling_time"] = np.where(acc, st, np.nan).astype(st.dtype)
    return rows


def _setup(closed_loop: ClosedLoop, model: PlantParams, dist: DistSpec | None, duration, dt, jdtype, save_every=None):
    """What a sweep's samples share: ``(spec, cfg, with_sensor, base_sensor, gains)``."""
    spec = (dist or DistSpec(())).merged(default_x0(closed_loop.name)).resolve(model)
    cfg = closed_loop.rollout_config(duration, dt=dt, save_every=save_every)
    with_sensor = closed_loop.sensor is not None or spec.has_sensor
    if closed_loop.sensor is not None:
        ns = np.broadcast_to(np.asarray(closed_loop.sensor.noise_std, np.float64), (2,))
        bsens = np.array([ns[0], ns[1], float(np.asarray(closed_loop.sensor.counts_per_rev))])
    else:
        bsens = np.zeros(3)
    return spec, cfg, with_sensor, bsens, cast_floats(closed_loop.gains, jdtype)


def run_sweep(
    closed_loop: ClosedLoop,
    model: PlantParams,
    dist: DistSpec | None = None,
    *,
    n: int,
    chunk: int = 16384,
    seed: int = 0,
    duration: float = 5.0,
    dt: float = 1e-3,
    dtype: str = "float32",
    out: str | Path | None = None,
    fmt: str | None = None,
    progress: Callable[[int, int, float], None] | None = None,
    devices=None,
    bins: int = 10,
    worst: int = 10,
    fit_samples: int = 20000,
    plot: bool = True,
    block: int = BLOCK,
    meta: dict | None = None,
    resume: bool = False,
) -> dict | None:
    """Run a Monte Carlo sweep of ``closed_loop`` (built on the nominal ``model``) over
    ``dist`` and return the summary (see ``docs/sweeps.md``); None on processes other than 0.

    ``n`` samples (global indices ``0..n-1``) in chunks of about ``chunk``; ``dist`` gets
    :func:`default_x0` where it has no initial-state entry. ``dtype`` (``float32`` or
    ``float64``) is the rollouts' precision (sampling is float64). With ``out``, process 0
    writes ``out/summary.json``, ``out/samples.{parquet,csv}`` (``fmt``; default Parquet
    when pyarrow is installed) and ``out/sensitivity.png`` (``plot``). ``progress(done,
    total, elapsed_s)`` is called after every chunk (``elapsed_s``: since compilation
    ended). ``devices``: the local devices to shard over (default all). ``bins``,
    ``worst``, ``fit_samples``: sensitivity bins per entry, worst samples kept, samples for
    the logistic regression. ``block``: most samples a device simulates at once.

    Checkpoints and resume. With ``out`` (one process), every finished chunk's rows are
    also written, atomically, to ``out/.chunks/chunk-NNNNNN.npz`` (with the settings'
    fingerprint), removed when the sweep finishes; ``resume=True`` feeds them, in order, to
    a fresh summary and computes only the rest: bit for bit an uninterrupted run's (timing
    aside). ``KeyboardInterrupt`` writes ``summary.json`` of the finished chunks
    (``"interrupted": true``) and raises :class:`SweepInterrupted`.
    """
    t_start = time.perf_counter()
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n (number of rollouts) must be an integer >= 1, got {n!r}")
    if n > 2**32:
        raise ValueError(f"n must be <= 2**32 (sample indices are folded into 32-bit keys), got {n}")
    if isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)) or chunk < 1:
        raise ValueError(f"chunk must be an integer >= 1, got {chunk!r}")
    if dtype not in ("float32", "float64"):
        raise ValueError(f"dtype must be 'float32' or 'float64', got {dtype!r}")
    n, chunk, seed = int(n), int(chunk), int(seed)
    fmt = fmt or ("parquet" if have_pyarrow() else "csv")
    jdtype = jnp.dtype(dtype)

    spec, cfg, with_sensor, bsens, gains = _setup(closed_loop, model, dist, duration, dt, jdtype)

    mesh = device_mesh(devices)
    n_dev = int(mesh.devices.size)
    n_proc, pid = jax.process_count(), jax.process_index()
    chunk_len = plan_chunks(n, chunk, n_dev, block)[0]
    if n_proc > 1:
        from jax.experimental import multihost_utils as mh

        mh.assert_equal(np.asarray([chunk_len], np.int64), "sweep: processes disagree on the chunk length "
                        "(give every process the same number of local devices)")  # fmt: skip
    n_chunks = _ceil(n, chunk_len)
    n_rounds = _ceil(n_chunks, n_proc)

    key_data = jax.random.key_data(jax.random.key(seed))
    t_c = time.perf_counter()
    runner = DeviceMap(_one_sample(cfg, closed_loop.controller, spec, jdtype, with_sensor), np.arange(chunk_len),
                       (gains, jnp.asarray(bsens), key_data), devices=mesh.devices.flat, block=block, lanes=ALIGN,
                       key=("sweep", cfg, closed_loop.controller, spec, str(jdtype), with_sensor))  # fmt: skip
    compile_s = time.perf_counter() - t_c

    summary = writer = None
    if pid == 0:
        summary = OnlineSummary(spec, bins=bins, worst=worst, fit_samples=fit_samples)
        if out is not None:
            writer = SampleWriter(out, fmt)
    ck_dir = Path(out) / CHUNK_DIR if out is not None and n_proc == 1 else None
    if resume and ck_dir is None:
        raise ValueError("resume needs out (the folder of the interrupted sweep) and a single process")
    fp = _fingerprint({"controller": closed_loop.name, "n": n, "seed": seed, "chunk_len": chunk_len, "dtype": dtype,
                       "duration": duration, "dt": dt, "nominal": [float(v) for v in spec.base],
                       "dist": spec.describe(), "fmt": fmt, "bins": bins, "worst": worst, "fit_samples": fit_samples,
                       "gains": [np.asarray(v).tolist() for v in jax.tree_util.tree_leaves(closed_loop.gains)]})  # fmt: skip
    done, start = 0, 0
    if ck_dir is not None:
        if resume:
            start, done = _replay_chunks(ck_dir, fp, n_chunks, chunk_len, n, summary, writer)
        else:
            import shutil

            shutil.rmtree(ck_dir, ignore_errors=True)
        ck_dir.mkdir(exist_ok=True)

    def dispatch(r):
        """Start chunk ``r * n_proc + pid`` on every local device (asynchronously); a process
        with nothing left in the last round recomputes the last chunk (discarded)."""
        return runner.start(np.arange(chunk_len) + min(r * n_proc + pid, n_chunks - 1) * chunk_len)

    ru0 = resource.getrusage(resource.RUSAGE_SELF)
    t_run = time.perf_counter()
    current = None
    try:
        pending = dispatch(start) if start < n_rounds else None
        for r in range(start, n_rounds):
            current = pending
            if r + 1 < n_rounds:
                pending = dispatch(r + 1)  # runs while this round is written and reduced
            local = current.result()
            if n_proc > 1:
                gathered = mh.process_allgather(local)
                parts = [jax.tree_util.tree_map(lambda v, q=q: v[q], gathered) for q in range(n_proc)]
            else:
                parts = [local]
            if pid == 0:
                for q, part in enumerate(parts):
                    c = r * n_proc + q
                    if c >= n_chunks:
                        continue
                    first = c * chunk_len
                    valid = min(chunk_len, n - first)
                    rows = _rows(part, spec, first, valid)
                    if ck_dir is not None:
                        atomic_savez(ck_dir / f"chunk-{c:06d}.npz", fingerprint=np.array(fp), **rows)
                    summary.update(rows)
                    if writer is not None:
                        writer.write({k: v for k, v in rows.items() if k != "rejected_code"})
                    done += valid
                if progress is not None:
                    progress(done, n, time.perf_counter() - t_run)
    except KeyboardInterrupt:
        for p in (current, pending):
            if p is not None:
                p.cancel()
        if writer is not None:
            writer.abandon()
        partial = None
        if pid == 0 and out is not None:
            try:
                partial = summary.result()
            except Exception:  # nothing finished yet
                partial = {}
            partial = jsonable({**partial, "interrupted": True, "done": done, "n": n,
                                "resume": "ripjax sweep --resume " + str(out)})  # fmt: skip
            atomic_write_text(Path(out) / "summary.json", json.dumps(partial, indent=1))
        raise SweepInterrupted(done, n, partial) from None
    run_s = time.perf_counter() - t_run
    ru1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu_s = (ru1.ru_utime + ru1.ru_stime) - (ru0.ru_utime + ru0.ru_stime)
    if writer is not None:
        writer.close()
    if pid != 0:
        return None

    res = summary.result()
    wall = time.perf_counter() - t_start
    res["timing"] = {
        "wall_s": wall,
        "compile_s": compile_s,
        "run_s": run_s,
        "rollouts_per_s": n / run_s if run_s > 0 else None,
        "rollouts_per_s_wall": n / wall,
        "cpu_s": cpu_s,
        "cores_busy": cpu_s / run_s if run_s > 0 else None,  # CPU seconds per second of the run (all threads)
        "devices_per_process": n_dev,
        "processes": n_proc,
        "chunk_len": chunk_len,
        "chunks": n_chunks,
    }
    res["setup"] = {
        "controller": closed_loop.name,
        "n": n,
        "seed": seed,
        "duration_s": duration,
        "dt_s": dt,
        "ctrl_dt_s": closed_loop.ctrl_dt,
        "dtype": dtype,
        "nominal_plant": {f: float(v) for f, v in zip(FIELDS, spec.base)},
        "distributions": spec.describe(),
        "derived": list(spec.derived),
        "grid_cells": spec.n_cells,
        "rules": list(spec.rules()),
        "sensor": None if not with_sensor else {"base_noise_std": bsens[:2].tolist(), "base_counts_per_rev": bsens[2]},
        **(meta or {}),
    }
    res = jsonable(res)
    if out is not None:
        outp = Path(out)
        res["files"] = {"samples": str(writer.path.name)}
        if plot and summary.varied:
            from .plot import sensitivity_plot

            sensitivity_plot(res, outp / "sensitivity.png")
            res["files"]["sensitivity_plot"] = "sensitivity.png"
        atomic_write_text(outp / "summary.json", json.dumps(res, indent=1))
    if ck_dir is not None:
        import shutil

        shutil.rmtree(ck_dir, ignore_errors=True)
    return res


CHUNK_DIR = ".chunks"


class SweepInterrupted(KeyboardInterrupt):
    """A sweep stopped by Ctrl-C: ``done`` of ``n`` samples finished; ``summary``: what
    was written to ``summary.json`` for them (None without ``out``)."""

    def __init__(self, done: int, n: int, summary: dict | None):
        super().__init__(f"sweep interrupted after {done} of {n} samples")
        self.done, self.n, self.summary = done, n, summary


def _fingerprint(d: dict) -> str:
    import hashlib

    return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _replay_chunks(ck_dir: Path, fp: str, n_chunks: int, chunk_len: int, n: int, summary, writer) -> tuple[int, int]:
    """Feed the checkpointed chunks ``0, 1, ...`` of ``ck_dir`` to ``summary`` and
    ``writer``; returns (first chunk to compute, samples done). A chunk made with other
    settings is refused; an unreadable one (it cannot be half-written: writes are atomic)
    ends the replay there and is recomputed."""
    c, done = 0, 0
    while c < n_chunks:
        f = ck_dir / f"chunk-{c:06d}.npz"
        if not f.is_file():
            break
        try:
            with np.load(f, allow_pickle=False) as d:
                rows = {k: d[k] for k in d.files}
        except Exception:
            break
        if str(rows.pop("fingerprint", "")) != fp:
            raise ValueError(f"resume: the checkpoint {str(f)!r} was made with other settings (controller, plant, "
                             "distribution, n, seed, chunk, duration, dt, dtype or devices differ)")  # fmt: skip
        valid = min(chunk_len, n - c * chunk_len)
        if len(rows.get("index", ())) != valid:
            break
        summary.update(rows)
        if writer is not None:
            writer.write({k: v for k, v in rows.items() if k != "rejected_code"})
        done += valid
        c += 1
    return c, done
