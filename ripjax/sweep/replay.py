"""Samples of a sweep simulated again, one at a time, with their trajectories.

A sweep keeps no trajectories (:mod:`ripjax.sweep.runner`: only metrics leave a chunk).
A sample depends only on the seed, its global index and the sweep's setup, so any
sample, e.g. one of ``summary["best_median_worst"]``, can be drawn and simulated again
alone, this time saving its trajectory. ``ripjax sweep --rerun`` and ``--out`` use this
to record and save the best, median and worst samples.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ..closed_loop import ClosedLoop
from ..distributions import DistSpec
from ..params import FIELDS, PlantParams
from .. import programs
from ..parallel import DeviceMap, device_map
from .runner import ALIGN, _one_sample, _setup

__all__ = ["replay_samples", "prepare_replay", "ROLES", "save_best_median_worst"]

ROLES = ("best", "median", "worst")


def replay_samples(
    closed_loop: ClosedLoop,
    model: PlantParams,
    dist: DistSpec | None,
    indices,
    *,
    seed: int = 0,
    duration: float = 5.0,
    dt: float = 1e-3,
    dtype: str = "float32",
    save_every: int = 1,
) -> list[dict]:
    """Re-simulate samples of a sweep, with their trajectories.

    The sample ``index`` of ``run_sweep(closed_loop, model, dist, seed=seed,
    duration=duration, dt=dt, dtype=dtype, ...)`` is drawn again from ``(seed, index)``
    and simulated with its trajectory kept every ``save_every`` controller samples.
    The samples are simulated :data:`~ripjax.sweep.runner.ALIGN` at a time, in the same
    vectorized program the sweep runs (compiled with the same options), so a replayed
    sample's metrics are **bitwise** the sweep's, in float32 and float64, swing-ups
    (which amplify any round-off difference) included; a rollout compiled alone differs
    by round-off, which a 5 s swing-up amplifies to percents.

    Returns, per index, a dict: ``index``, ``values`` (the sampled entries and derived
    fields, floats), ``accepted``, ``plant`` (the simulated :class:`~ripjax.PlantParams`,
    floats), ``cfg`` (the :class:`~ripjax.engine.RolloutConfig`) and ``result`` (the
    :class:`~ripjax.engine.RolloutResult` on the host, trajectory included). A rejected
    sample is simulated on the nominal plant, as in the sweep.
    """
    if dtype not in ("float32", "float64"):
        raise ValueError(f"dtype must be 'float32' or 'float64', got {dtype!r}")
    idx = []
    for i in indices:
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)) or i < 0:
            raise ValueError(f"replay_samples: a sample index must be an integer >= 0, got {i!r}")
        idx.append(int(i))
    if not idx:
        return []
    programs.take(_prepared(closed_loop, model, dist, len(idx), duration, dt, dtype, save_every))  # see prepare_replay
    one, args, kw, cfg = _replay_map(closed_loop, model, dist, seed, duration, dt, dtype, save_every)
    o = device_map(one, np.asarray(idx, np.int64), args, **kw)
    vals, ok, plant, res = o["values"], o["accepted"], o["plant"], o["result"]
    out = []
    for j, i in enumerate(idx):
        out.append({
            "index": i,
            "values": {k: float(v[j]) for k, v in vals.items()},
            "accepted": bool(ok[j]),
            "plant": PlantParams(*(float(getattr(plant, f)[j]) for f in FIELDS), residual=_lane(plant.residual, j)),
            "cfg": cfg,
            "result": jax.tree_util.tree_map(lambda v, j=j: v[j], res),
        })  # fmt: skip
    return out


def _lane(residual, j: int):
    """Rollout ``j``'s residual of a replayed batch (its leaves batched or shared)."""
    if residual is None:
        return None
    from ..residual import Residual, residual_base_ndims

    return Residual(*(np.asarray(a)[j] if np.ndim(a) > nd else np.asarray(a) for a, nd in zip(residual, residual_base_ndims())))


def _replay_map(closed_loop, model, dist, seed, duration, dt, dtype, save_every):
    """``(one, shared, device_map keywords, cfg)`` of :func:`replay_samples`."""
    jdtype = jnp.dtype(dtype)
    spec, cfg, with_sensor, bsens, gains = _setup(closed_loop, model, dist, duration, dt, jdtype, save_every)
    key_data = jax.random.key_data(jax.random.key(int(seed)))
    one = _one_sample(cfg, closed_loop.controller, spec, jdtype, with_sensor)
    kw = dict(devices=jax.local_devices()[:1], block=ALIGN, lanes=ALIGN,
              key=("replay", cfg, closed_loop.controller, spec, str(jdtype), with_sensor))  # fmt: skip
    return one, (gains, jnp.asarray(bsens), key_data), kw, cfg


def _prepared(closed_loop, model, dist, n, duration, dt, dtype, save_every):
    """The key of :func:`prepare_replay`'s job: the objects, the settings and the number of
    :data:`~ripjax.sweep.runner.ALIGN` blocks (a replay of fewer samples takes it too)."""
    blocks = -(-int(n) // ALIGN)
    return ("replay_samples", id(closed_loop), id(model), id(dist), blocks, float(duration), float(dt), dtype,
            save_every)


def _compile_replay(closed_loop, model, dist, n, duration, dt, dtype, save_every):
    one, args, kw, _ = _replay_map(closed_loop, model, dist, 0, duration, dt, dtype, save_every)
    DeviceMap(one, np.zeros(n, np.int64), args, **kw)  # compiled (or loaded) for the process: the replay finds it


def prepare_replay(closed_loop: ClosedLoop, model: PlantParams, dist: DistSpec | None, n: int, *,
                   duration: float = 5.0, dt: float = 1e-3, dtype: str = "float32", save_every: int = 1) -> bool:  # fmt: skip
    """Queue the program that :func:`replay_samples` of ``n`` indices with these objects and
    settings will run, to compile beside the sweep's own (:func:`ripjax.programs.prepare`);
    what the replay computes does not change. ``False`` where it is queued already."""
    if dtype not in ("float32", "float64"):
        raise ValueError(f"dtype must be 'float32' or 'float64', got {dtype!r}")
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"prepare_replay: n (the number of samples to replay) must be an integer >= 1, got {n!r}")
    what = (closed_loop, model, dist, int(n), duration, dt, dtype, save_every)
    return programs.prepare(_prepared(*what), functools.partial(_compile_replay, *what))


def save_best_median_worst(
    summary: dict,
    closed_loop: ClosedLoop,
    model: PlantParams,
    dist: DistSpec | None,
    out: str | Path | None = None,
) -> dict[str, dict]:
    """Re-simulate the best, median and worst samples of a sweep (``summary``, as
    :func:`ripjax.sweep.run_sweep` returned it for ``closed_loop``, ``model`` and ``dist``)
    and, with ``out``, save each as ``out/ROLE.npz`` (the trajectory with the final state
    appended, its metrics, the sample's ``index``, sampled ``values`` and simulated
    ``params`` as JSON; ``ripjax viz out`` records them).

    Returns ``{role: replay}`` (see :func:`replay_samples`) with ``trajectory``
    (a :class:`ripjax.viz.TrajectoryData`) and ``row`` (the summary's row) added, for the
    roles the summary has a sample for.
    """
    from ..viz import from_rollout, save_npz

    picks = summary.get("best_median_worst") or {}
    roles = [r for r in ROLES if isinstance(picks.get(r), dict)]
    setup = summary["setup"]
    reps = replay_samples(closed_loop, model, dist, [int(picks[r]["index"]) for r in roles], seed=setup["seed"],
                          duration=setup["duration_s"], dt=setup["dt_s"], dtype=setup["dtype"])  # fmt: skip
    out_dir = None if out is None else Path(out)
    res = {}
    for role, rep in zip(roles, reps):
        traj = from_rollout(rep["result"], rep["cfg"])
        rep = {**rep, "trajectory": traj, "row": picks[role]}
        if out_dir is not None:
            m = {k: np.asarray(v).item() for k, v in rep["result"].metrics._asdict().items()}
            params = {f: v for f, v in zip(FIELDS, rep["plant"])}
            save_npz(out_dir / f"{role}.npz", traj, metrics=m, role=role, index=rep["index"], controller=closed_loop.name,
                     values=json.dumps(rep["values"]), params=json.dumps(params))  # fmt: skip
        res[role] = rep
    return res
