r"""Rerun recordings of rollouts, tuning runs and sweeps, written headless to ``.rrd``.

Open one with ``rerun FILE.rrd`` (the viewer ships with ``rerun-sdk``). Nothing here
spawns a viewer unless asked (``spawn=True``, or :func:`open_viewer`).

Entity layout of one rollout (``tag`` adds a level, see :func:`record_sweep`)
=============================================================================

==============================  ================================================================
entity                          content
==============================  ================================================================
``world``                       ``ViewCoordinates`` right-handed, z up (static)
``world/base``                  the motor housing, a box below the shaft (static)
``world/arm``                   ``Transform3D`` per sample: translation to the shaft top, rotation
                                by ``theta`` about z; a capsule of length ``l_a`` along its +x
``world/arm/pendulum``          ``Transform3D`` per sample: translation ``l_a`` along the arm,
                                rotation by ``alpha`` about the arm's axis (x); a capsule of
                                length ``l_p`` hanging along -z (``alpha = 0``) and a point at
                                the centre of mass ``l_1`` from the hinge
``plots/angles/theta``          ``theta`` [rad]
``plots/angles/alpha``          ``alpha`` [rad] (0 hanging, pi upright)
``plots/angles/alpha_err``      ``wrap(alpha - pi)`` [rad] (0 upright)
``plots/rates/theta_dot``       ``theta_dot`` [rad/s]
``plots/rates/alpha_dot``       ``alpha_dot`` [rad/s]
``plots/input/u``               applied voltage ``V`` [V]
``plots/energy/E``              pendulum energy [J]
``plots/energy/E_ref``          its reference (the swing-up's ``e_ref``; default ``E_up``)
``plots/mode``                  supervisor mode (0 swing-up, 1 stabilize), when recorded
``plots/l1/omega_hat`` ...      L1 estimates ``omega_hat``, ``theta_hat_0..3``, ``sigma_hat``
                                and ``u_ad``, when recorded
``plots/extra/NAME``            any other recorded controller value (e.g. LQG ``xhat_i``)
==============================  ================================================================

Geometry comes from the plant: arm length ``l_a``, pendulum length ``l_p``, centre of
mass ``l_1``; the shaft top stands ``1.2 l_p`` above the floor so the hanging pendulum
clears it. With ``alpha`` positive the bob moves towards +y at ``theta = 0``, as in
:mod:`ripjax.dynamics`.

Timelines: ``time`` (a duration, the simulated time [s]) for rollouts and ``generation``
(a sequence) for tuning. Everything is sent in bulk with ``send_columns``, once per
entity; no wall-clock timeline is logged and the recording id is derived from the
recording's name, so a recording is a function of its inputs. Static data (geometry,
series names, labels) is logged with ``static=True``.

Reading back: :func:`read_recording` (built on ``rerun.chunk.RrdReader``).
"""

from __future__ import annotations

import subprocess
import sys
import uuid
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ..dynamics import wrap_angle
from . import as_trajectory, energy_signals

__all__ = [
    "TIMELINE",
    "GENERATION",
    "new_recording",
    "log_rollout",
    "record_trajectory",
    "record_npz",
    "record_tune",
    "record_sweep",
    "record_identification",
    "fitness_history",
    "pick_best_median_worst",
    "open_viewer",
    "read_recording",
]

TIMELINE = "time"
GENERATION = "generation"
APPLICATION_ID = "ripjax"

# (entity under plots/, signal, series name)
_SERIES = (
    ("angles/theta", "theta", "θ [rad]"),
    ("angles/alpha", "alpha", "α [rad] (0 hanging)"),
    ("angles/alpha_err", "alpha_err", "wrap(α − π) [rad]"),
    ("rates/theta_dot", "theta_dot", "θ̇ [rad/s]"),
    ("rates/alpha_dot", "alpha_dot", "α̇ [rad/s]"),
    ("input/u", "u", "V [V]"),
    ("energy/E", "energy", "E [J]"),
    ("energy/E_ref", "energy_ref", "E_ref [J]"),
)
_L1 = ("omega_hat", "theta_hat_0", "theta_hat_1", "theta_hat_2", "theta_hat_3", "sigma_hat", "u_ad")
_L1_NAMES = {"omega_hat": "ω̂", "sigma_hat": "σ̂", "u_ad": "u_ad [V]", **{f"theta_hat_{i}": f"θ̂{i}" for i in range(4)}}


def _rr():
    import rerun as rr

    return rr


def _geometry(params) -> dict:
    l_a, l_p, l_1 = float(params.l_a), float(params.l_p), float(params.l_1)
    h = 1.2 * l_p
    return {
        "shaft_height": h,
        "l_a": l_a,
        "l_p": l_p,
        "l_1": l_1,
        "arm_radius": 0.05 * l_a,
        "pend_radius": 0.025 * l_p,
        "base_half": (0.25 * l_a, 0.25 * l_a, 0.5 * h),
    }


def new_recording(path: str | Path, name: str, *, blueprint: bool = True, tune: bool = False):
    """A headless ``RecordingStream`` saving to ``path``, its id derived from ``name``.

    No recording properties with a wall-clock start time are sent (only the name), so
    the same inputs give the same recording. ``blueprint`` adds a default layout: the 3-D
    view beside the time-series views (plus the fitness view when ``tune``).
    """
    rr = _rr()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rid = str(uuid.uuid5(uuid.NAMESPACE_URL, f"ripjax:{name}"))
    # batch until the explicit flush: rerun's default flushes on a timer, so chunk
    # boundaries (and the file) would depend on how long the logging took
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=rid, send_properties=False,
                             batcher_config=rr.ChunkBatcherConfig.NEVER())  # fmt: skip
    rec.save(str(path), default_blueprint=_blueprint(tune) if blueprint else None)
    rec.send_recording_name(name)
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    return rec


def _blueprint(tune: bool):
    import rerun.blueprint as rrb

    plots = [
        rrb.TimeSeriesView(origin="/plots/angles", name="angles [rad]"),
        rrb.TimeSeriesView(origin="/plots/rates", name="rates [rad/s]"),
        rrb.TimeSeriesView(origin="/plots/input", name="input [V]"),
        rrb.TimeSeriesView(origin="/plots/energy", name="energy [J]"),
        rrb.TimeSeriesView(origin="/plots/mode", name="mode"),
        rrb.TimeSeriesView(origin="/plots/l1", name="L1 estimates"),
    ]
    if tune:
        plots.insert(0, rrb.TimeSeriesView(origin="/plots/fitness", name="fitness per generation"))
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Spatial3DView(origin="/world", name="pendulum"), rrb.Grid(*plots), column_shares=[2, 3]),
        collapse_panels=True,
    )


def _quat_z(a):
    a = np.asarray(a, dtype=np.float64)
    z = np.zeros_like(a)
    return np.stack([z, z, np.sin(0.5 * a), np.cos(0.5 * a)], axis=1)


def _quat_x(a):
    a = np.asarray(a, dtype=np.float64)
    z = np.zeros_like(a)
    return np.stack([np.sin(0.5 * a), z, z, np.cos(0.5 * a)], axis=1)


def _scalar_series(rec, entity: str, times, values, name: str, *, timeline: str = TIMELINE, sequence=False):
    rr = _rr()
    idx = rr.TimeColumn(timeline, sequence=times) if sequence else rr.TimeColumn(timeline, duration=times)
    rec.send_columns(entity, indexes=[idx], columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=np.float64)))
    rec.log(entity, rr.SeriesLines(names=name), static=True)


def log_rollout(
    rec,
    traj,
    params,
    *,
    tag: str | None = None,
    label: str | None = None,
    e_ref: float | None = None,
    offset: Sequence[float] = (0.0, 0.0, 0.0),
    transform_every: int = 1,
) -> None:
    """Log one rollout into ``rec``: the 3-D pendulum under ``world/`` and its time series
    under ``plots/`` (layout in the module docstring), on the ``time`` timeline.

    ``traj``: anything :func:`ripjax.viz.as_trajectory` reads; ``params``: the plant
    (:class:`~ripjax.PlantParams`) for the geometry and the energy; ``e_ref``: the energy
    reference [J] (default ``E_up = 2 m_p g l_1``). With ``tag``, the pendulum lives under
    ``world/TAG/`` (translated by ``offset`` [m]) and every series gets a last level
    ``/TAG``, so several rollouts share the views; ``label`` (default the tag) is shown on
    the base and in the series names. ``transform_every`` keeps every k-th sample of the
    3-D transforms (the plots stay at full rate).
    """
    rr = _rr()
    tr = as_trajectory(traj)
    e, ref = energy_signals(params, tr.x, e_ref)
    alpha_err = np.asarray(wrap_angle(tr.x[:, 2] - np.pi))
    g = _geometry(params)
    t = tr.t
    w = "world" if tag is None else f"world/{tag}"
    suffix = "" if tag is None else f"/{tag}"
    label = label if label is not None else tag
    name_sfx = "" if label is None else f" {label}"

    # --- 3-D pendulum
    if tag is not None:
        rec.log(w, rr.Transform3D(translation=np.asarray(offset, dtype=np.float64)), static=True)
    hx, hy, hz = g["base_half"]
    rec.log(
        f"{w}/base",
        rr.Boxes3D(half_sizes=[[hx, hy, hz]], centers=[[0.0, 0.0, hz - 0.02 * g["shaft_height"]]],
                   colors=[[90, 90, 100]], labels=None if label is None else [label]),  # fmt: skip
        static=True,
    )
    k = max(1, int(transform_every))
    sel = np.arange(0, t.shape[0], k)
    if sel[-1] != t.shape[0] - 1:
        sel = np.append(sel, t.shape[0] - 1)
    n = sel.shape[0]
    idx = [rr.TimeColumn(TIMELINE, duration=t[sel])]
    rec.send_columns(
        f"{w}/arm",
        indexes=idx,
        columns=rr.Transform3D.columns(translation=np.tile([0.0, 0.0, g["shaft_height"]], (n, 1)),
                                       quaternion=_quat_z(tr.x[sel, 0])),  # fmt: skip
    )
    s45 = np.sin(np.pi / 4)
    rec.log(
        f"{w}/arm",
        rr.Capsules3D(lengths=[g["l_a"]], radii=[g["arm_radius"]], quaternions=[[0.0, s45, 0.0, s45]],
                      colors=[[200, 60, 40]]),  # fmt: skip
        static=True,
    )
    rec.send_columns(
        f"{w}/arm/pendulum",
        indexes=idx,
        columns=rr.Transform3D.columns(translation=np.tile([g["l_a"], 0.0, 0.0], (n, 1)),
                                       quaternion=_quat_x(tr.x[sel, 2])),  # fmt: skip
    )
    rec.log(
        f"{w}/arm/pendulum",
        rr.Capsules3D(lengths=[g["l_p"]], radii=[g["pend_radius"]], translations=[[0.0, 0.0, -g["l_p"]]],
                      colors=[[40, 120, 220]]),  # fmt: skip
        static=True,
    )
    rec.log(
        f"{w}/arm/pendulum/com",
        rr.Points3D([[0.0, 0.0, -g["l_1"]]], radii=[1.6 * g["pend_radius"]], colors=[[250, 200, 40]]),
        static=True,
    )

    # --- time series, full rate
    values = {
        "theta": tr.x[:, 0],
        "alpha": tr.x[:, 2],
        "alpha_err": alpha_err,
        "theta_dot": tr.x[:, 1],
        "alpha_dot": tr.x[:, 3],
        "u": tr.u,
        "energy": e,
        "energy_ref": np.full_like(t, ref),
    }
    for ent, key, name in _SERIES:
        _scalar_series(rec, f"plots/{ent}{suffix}", t, values[key], name + name_sfx)
    for key, v in tr.extra.items():
        if key == "mode":
            ent, name = "mode", "mode (0 swing-up, 1 stabilize)"
        elif key in _L1:
            ent, name = f"l1/{key}", _L1_NAMES[key]
        else:
            ent, name = f"extra/{key}", key
        _scalar_series(rec, f"plots/{ent}{suffix}", t, v, name + name_sfx)


def _finish(rec, path: Path, spawn: bool) -> Path:
    rec.flush()
    rec.disconnect()
    if spawn:
        open_viewer(path)
    return path


def record_trajectory(
    path: str | Path,
    traj,
    params,
    *,
    e_ref: float | None = None,
    name: str | None = None,
    transform_every: int = 1,
    spawn: bool = False,
) -> Path:
    """Write one rollout to the recording ``path`` (``.rrd``) and return the path.

    ``traj``: a :class:`ripjax.Trajectory`, a ``RolloutResult``, a ``simulate --out``
    ``.npz`` or a mapping with ``t``, ``x``, ``u`` (and ``extra``); ``params``: the
    simulated plant; ``e_ref``: the energy reference [J]. ``spawn`` opens a viewer on the
    file afterwards. See the module docstring for what is logged.
    """
    path = Path(path)
    rec = new_recording(path, name or f"rollout {path.stem}")
    log_rollout(rec, traj, params, e_ref=e_ref, transform_every=transform_every)
    return _finish(rec, path, spawn)


def record_npz(npz_path: str | Path, path: str | Path, params, *, e_ref: float | None = None, spawn=False) -> Path:
    """Recording of a trajectory saved by ``ripjax simulate --out FILE.npz``."""
    npz_path = Path(npz_path)
    return record_trajectory(path, npz_path, params, e_ref=e_ref, name=f"rollout {npz_path.stem}", spawn=spawn)


# ------------------------------------------------------------------------------ tuning


def fitness_history(result: Mapping) -> tuple[np.ndarray, np.ndarray]:
    """``(best, mean)`` fitness per generation, each (G,), from a tuning result.

    Accepted shapes of ``result`` (a ``result.json`` read as a dict): top-level or under
    ``"history"``, either the pair of lists ``best_fitness``/``mean_fitness`` (also
    ``best``/``mean``), or a list of per-generation records each with ``best`` (or
    ``best_fitness``) and ``mean`` (or ``mean_fitness``).
    """
    def pick(d, names):
        for n in names:
            if isinstance(d, Mapping) and n in d:
                return d[n]
        return None

    bests, means = ("best_fitness", "best"), ("mean_fitness", "mean")
    for src in (result, result.get("history") if isinstance(result, Mapping) else None):
        if src is None:
            continue
        if isinstance(src, Sequence) and not isinstance(src, (str, bytes)) and src and isinstance(src[0], Mapping):
            b = [pick(r, bests) for r in src]
            m = [pick(r, means) for r in src]
            if None not in b and None not in m:
                return np.asarray(b, dtype=np.float64), np.asarray(m, dtype=np.float64)
            continue
        b, m = pick(src, bests), pick(src, means)
        if b is not None and m is not None and np.ndim(b) == 1 and np.ndim(m) == 1:
            b, m = np.asarray(b, dtype=np.float64), np.asarray(m, dtype=np.float64)
            if b.shape != m.shape:
                raise ValueError(f"best ({b.shape[0]}) and mean ({m.shape[0]}) fitness differ in length")
            return b, m
    raise ValueError(
        "no fitness history found: expected 'best_fitness' and 'mean_fitness' lists (top level or under "
        "'history'), or 'history' as a list of {'best': ..., 'mean': ...} per generation"
    )


def record_tune(
    result: Mapping,
    best_trajectory,
    path: str | Path,
    *,
    params=None,
    e_ref: float | None = None,
    name: str | None = None,
    spawn: bool = False,
) -> Path:
    """Recording of a tuning run: fitness per generation and the best candidate's rollout.

    ``result``: a dict as in ``result.json`` (what :func:`tuning.tune` returns: its
    ``history`` holds ``best`` and ``mean`` lists, index 0 the initial population, and its
    ``best`` the best settings by name); the fitness history is read by
    :func:`fitness_history` (best and mean fitness per generation, lower is better).
    Logged on the ``generation`` timeline (sequence 0, 1, ...) as ``plots/fitness/best``
    and ``plots/fitness/mean``. Shown as text under ``tune/summary``: the best settings
    (``best_gains``, ``best_params`` or ``best``, a mapping of name -> value) and the
    scalars ``controller``, ``preset``, ``method``, ``seed``, ``best_fitness`` when
    present. ``best_trajectory``: the best
    candidate's rollout (anything :func:`ripjax.viz.as_trajectory` reads) or ``None``;
    logged like :func:`record_trajectory` (needs ``params``, the plant).
    """
    rr = _rr()
    path = Path(path)
    best, mean = fitness_history(result)
    rec = new_recording(path, name or f"tune {path.stem}", tune=True)
    gens = np.arange(best.shape[0], dtype=np.int64)
    _scalar_series(rec, "plots/fitness/best", gens, best, "best fitness", timeline=GENERATION, sequence=True)
    _scalar_series(rec, "plots/fitness/mean", gens, mean, "mean fitness", timeline=GENERATION, sequence=True)
    rec.log("tune/summary", rr.TextDocument(_tune_text(result, best, mean), media_type="text/markdown"), static=True)
    if best_trajectory is not None:
        if params is None:
            raise ValueError("record_tune: params (the plant) is needed to draw the best rollout")
        log_rollout(rec, best_trajectory, params, e_ref=e_ref)
    return _finish(rec, path, spawn)


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def _tune_text(result: Mapping, best, mean) -> str:
    lines = ["# Tuning run", "", f"history: {best.shape[0]} points (0: the initial population)",
             f"final best fitness: {best[-1]:.6g}",
             f"final mean fitness: {mean[-1]:.6g}", ""]  # fmt: skip
    gains = next((result[k] for k in ("best_gains", "best_params", "best") if isinstance(result.get(k), Mapping)), None)
    for k in ("controller", "preset", "method", "seed", "best_fitness"):
        if k in result and not isinstance(result[k], (Mapping, list)):
            lines.insert(-1, f"{k}: {_fmt(result[k])}")
    if isinstance(gains, Mapping):
        lines += ["| gain | value |", "|---|---|"] + [f"| {k} | {_fmt(v)} |" for k, v in gains.items()]
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------- sweep


def pick_best_median_worst(scores, *, higher_is_better: bool = False) -> dict[str, int]:
    """Indices of the best, median and worst finite ``scores`` (lower is better by default).

    The median sample is the one whose score is the lower median of the finite scores.
    Non-finite scores (diverged samples) count as the worst. Returns
    ``{"best": i, "median": j, "worst": k}``.
    """
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    if s.size == 0:
        raise ValueError("pick_best_median_worst: no scores")
    key = -s if higher_is_better else s
    key = np.where(np.isfinite(key), key, np.inf)
    order = np.argsort(key, kind="stable")
    finite = order[np.isfinite(key[order])]
    if finite.size == 0:
        return {"best": int(order[0]), "median": int(order[0]), "worst": int(order[-1])}
    return {"best": int(finite[0]), "median": int(finite[(finite.size - 1) // 2]), "worst": int(order[-1])}


def _sample_label(role: str, sample: Mapping) -> str:
    parts = [role]
    pv = sample.get("params") or {}
    if pv:
        parts.append(", ".join(f"{k}={_fmt(float(v)) if np.isscalar(v) else v}" for k, v in pv.items()))
    if "score" in sample and sample["score"] is not None:
        parts.append(f"score={_fmt(float(sample['score']))}")
    return ": ".join(parts[:2]) + ("" if len(parts) < 3 else f" ({parts[2]})")


def record_sweep(
    samples: Mapping[str, Mapping],
    path: str | Path,
    *,
    params,
    e_ref: float | None = None,
    name: str | None = None,
    spacing: float | None = None,
    spawn: bool = False,
) -> Path:
    """One recording holding several samples of a sweep (e.g. the best, median and worst).

    ``samples``: ``{role: sample}``, roles in display order (e.g. ``"best"``, ``"median"``,
    ``"worst"``: see :func:`pick_best_median_worst`); each sample a mapping with

    - ``trajectory``: the sample's rollout (anything :func:`ripjax.viz.as_trajectory`
      reads);
    - ``params`` (optional): the sample's varied parameters, ``{name: value}``; plant
      fields among them (``m_p``, ``l_p``, ...) also set that sample's drawn geometry and
      energy (over the nominal ``params``);
    - ``score`` (optional): its figure of merit; ``metrics`` (optional): a flat mapping
      shown in the text summary.

    Each sample is an entity tree: ``world/ROLE/...`` (placed side by side, ``spacing``
    [m] apart, default ``3 l_a``) and ``plots/.../ROLE``, labelled
    ``"ROLE: name=value, ..."``; ``sweep/summary`` holds the table of labels and metrics.
    """
    rr = _rr()
    path = Path(path)
    rec = new_recording(path, name or f"sweep {path.stem}")
    fields = type(params)._fields
    gap = 3.0 * float(params.l_a) if spacing is None else float(spacing)
    lines = ["# Sweep samples", "", "| sample | parameters | score | metrics |", "|---|---|---|---|"]
    for i, (role, s) in enumerate(samples.items()):
        if "trajectory" not in s:
            raise ValueError(f"record_sweep: sample {role!r} has no 'trajectory'")
        pv = dict(s.get("params") or {})
        plant = params._replace(**{k: float(v) for k, v in pv.items() if k in fields})
        label = _sample_label(role, s)
        log_rollout(rec, s["trajectory"], plant, tag=str(role), label=label, e_ref=e_ref, offset=(0.0, i * gap, 0.0))
        met = s.get("metrics") or {}
        lines.append(
            f"| {role} | {', '.join(f'{k}={_fmt(v)}' for k, v in pv.items())} | "
            f"{'' if s.get('score') is None else _fmt(float(s['score']))} | "
            f"{', '.join(f'{k}={_fmt(v)}' for k, v in met.items())} |"
        )
    rec.log("sweep/summary", rr.TextDocument("\n".join(lines) + "\n", media_type="text/markdown"), static=True)
    return _finish(rec, path, spawn)


# ------------------------------------------------------------------------------ viewer


def open_viewer(path: str | Path) -> subprocess.Popen:
    """Open the Rerun viewer on a saved recording (``rerun FILE.rrd``), detached."""
    return subprocess.Popen([sys.executable, "-m", "rerun", str(path)], start_new_session=True)


def read_recording(path: str | Path) -> dict[str, dict[str, Any]]:
    """The recording's data by entity, read back with ``rerun.chunk.RrdReader``.

    Returns ``{entity_path: {"static": {component: value}, "timelines": {name: array},
    component: array}}``, where an entity's temporal chunks are concatenated in time
    order: ``"timelines"`` maps each timeline to its int64 values (durations in ns,
    sequences as-is), and each temporal component (e.g. ``"Scalars:scalars"``) to a
    NumPy array with one row per time point. Entity paths start with ``/``.
    """
    rr = _rr()
    out: dict[str, dict[str, Any]] = {}
    temporal: dict[str, list] = {}
    for chunk in rr.chunk.RrdReader(str(path)).stream():
        rb = chunk.to_record_batch()
        ent = chunk.entity_path
        d = out.setdefault(ent, {"static": {}, "timelines": {}})
        cols = {n: rb.column(n) for n in rb.schema.names if not n.startswith("rerun.controls")}
        if chunk.is_static:
            for n, c in cols.items():
                d["static"][n] = c.to_pylist()[-1]
            continue
        temporal.setdefault(ent, []).append((chunk.timeline_names, cols))
    for ent, parts in temporal.items():
        d = out[ent]
        merged: dict[str, list] = {}
        for tl_names, cols in parts:
            for n, c in cols.items():
                if n in tl_names:
                    merged.setdefault(("tl", n), []).append(np.asarray(c.cast(_int64()).to_numpy(zero_copy_only=False)))
                else:
                    merged.setdefault(("c", n), []).append(_component_array(c))
        tls = {n: np.concatenate(v) for (kind, n), v in merged.items() if kind == "tl"}
        order = np.argsort(next(iter(tls.values())), kind="stable") if tls else None
        for (kind, n), v in merged.items():
            a = np.concatenate(v)
            if order is not None and a.shape[0] == order.shape[0]:
                a = a[order]
            (d["timelines"] if kind == "tl" else d)[n] = a
    return out


def _int64():
    import pyarrow as pa

    return pa.int64()


def _component_array(col) -> np.ndarray:
    vals = col.to_pylist()
    # each row is a list (a batch of instances); rows of one instance are flattened
    if all(isinstance(v, list) and len(v) == 1 for v in vals):
        vals = [v[0] for v in vals]
    try:
        return np.asarray(vals, dtype=np.float64)
    except (TypeError, ValueError):
        return np.asarray(vals, dtype=object)


def record_identification(path: str | Path, log, params, predictions: Mapping[str, tuple], *, rates=None,
                          name: str | None = None, spawn: bool = False) -> Path:
    """A recording of ``ripjax identify``: a held-out log and the models' predictions of it.

    ``log``: a :class:`ripjax.data.Log`; ``rates``: ``(theta_dot, alpha_dot)`` estimated
    from it (:func:`ripjax.data.estimate_velocity`; zeros if None); ``params``: the fitted
    plant (geometry of the 3-D view, which replays the measured angles); ``predictions``: label -> ``(t_windows (W, K),
    y_windows (W, K, 2))``. Series: the measured log as a rollout (``plots/angles/theta``,
    ``alpha``, rates from :func:`ripjax.data.estimate_velocity`, the logged voltage under
    ``plots/input/u``) and ``plots/angles/{theta,alpha}_predicted/LABEL`` (each prediction
    window's samples, windows back to back).
    """
    path = Path(path)
    rec = new_recording(path, name or f"identify {path.stem}")
    t = np.asarray(log.t, np.float64) - float(log.t[0])
    rd = (np.zeros_like(t), np.zeros_like(t)) if rates is None else rates
    x = np.stack([log.theta, rd[0], log.alpha, rd[1]], 1)
    log_rollout(rec, {"t": t, "x": x, "u": np.asarray(log.voltage)}, params)
    for i, ch in enumerate(("theta", "alpha")):
        for label, (tw, yw) in predictions.items():
            order = np.argsort(tw.ravel(), kind="stable")
            _scalar_series(rec, f"plots/angles/{ch}_predicted/{label}", tw.ravel()[order] - float(log.t[0]),
                           yw[:, :, i].ravel()[order], f"{ch} predicted ({label})")
    return _finish(rec, path, spawn)
