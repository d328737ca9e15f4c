"""``ripjax viz`` and the ``--rerun FILE.rrd`` / ``--spawn`` options of other subcommands.

::

    ripjax viz FILE.npz [--out FILE.rrd] [--preset NAME | --params FILE] [--e-ref J] [--spawn]
    ripjax viz DIR      [--out FILE.rrd] [--preset NAME | --params FILE] [--spawn]

``FILE.npz``: a trajectory saved by ``ripjax simulate --out``. The plant (for the drawn
geometry and the energy) is ``--preset``/``--params``, else the ``.npz``'s own ``params``
entry (a JSON object of :class:`~ripjax.PlantParams` fields) or ``preset`` entry if it has
one, else ``qube2``.

``DIR``, by what it holds:

- ``result.json`` (a ``ripjax tune`` output): the best and mean fitness per generation
  (see :func:`ripjax.viz.recording.fitness_history`) and the best candidate's rollout:
  ``best.npz`` if present, else re-simulated from the tuner's files (``result.json``'s
  ``controller``, ``preset`` and ``best`` settings over ``closed_loop.toml``, the nominal
  plant and the fitness horizon and ``x0`` of ``run.json``), else fitness only;
- ``summary.json`` (a ``ripjax sweep`` output): the samples ``best.npz``, ``median.npz``,
  ``worst.npz`` (those present), labelled with their rows of
  ``summary["best_median_worst"]`` (:func:`sweep_sample`);
- otherwise every ``*.npz`` trajectory in it, one entity tree each, named by file stem.

The plant of a DIR: ``--preset``/``--params``, else the sweep's nominal plant
(``summary["setup"]["nominal_plant"]``; each sample is drawn with its sampled fields over
it), or a ``preset`` name or a full ``params`` object in the JSON file, else ``qube2``. The recording goes to ``--out`` (default:
``FILE.rrd`` beside the ``.npz``, or ``DIR/recording.rrd``). No viewer is opened unless
``--spawn`` is given.

``--rerun``/``--spawn`` on other subcommands: :func:`add_recording_args` registers them;
after the run, :func:`record_simulation` (``simulate``), :func:`record_tune_output`
(``tune``: the output folder, as ``ripjax viz DIR`` records it) and
:func:`record_sweep_output` (``sweep``: the re-simulated best, median and worst samples,
:func:`ripjax.sweep.save_best_median_worst`) write the recording when one was asked for
(:func:`recording_path`).

Only the standard library is imported here at import time; rerun is imported when a
recording is written.
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
from pathlib import Path

from .cli import CliError, _add_plant_args

__all__ = ["add_recording_args", "add_viz_parser", "record_simulation", "record_sweep_output", "record_tune_output",
           "recording_path", "sweep_sample"]


def add_recording_args(p: argparse.ArgumentParser) -> None:
    """Add ``--rerun FILE.rrd`` and ``--spawn`` to a subcommand's parser."""
    p.add_argument("--rerun", default=None, metavar="FILE.rrd",
                   help="write a Rerun recording of the run (headless; open it with `rerun FILE.rrd`)")  # fmt: skip
    p.add_argument("--spawn", action="store_true", help="open the Rerun viewer on the recording afterwards")


def recording_path(args) -> Path | None:
    """Where ``--rerun``/``--spawn`` ask for a recording: ``--rerun`` itself, a temporary
    file with ``--spawn`` alone, ``None`` when neither was given."""
    if getattr(args, "rerun", None):
        path = Path(args.rerun)
        if path.suffix != ".rrd":
            raise CliError(f"--rerun: the recording must be a .rrd file, got {str(path)!r}")
        return path
    if getattr(args, "spawn", False):
        return Path(tempfile.mkdtemp(prefix="ripjax-")) / "recording.rrd"
    return None


def record_simulation(args, params, t, x, u, extra: dict, config: dict | None = None) -> Path | None:
    """Write the recording of one ``simulate`` run when ``--rerun``/``--spawn`` ask for one.

    ``config``: the closed loop's resolved configuration; the energy reference is its
    swing-up's ``e_ref`` when it has one (else ``E_up``). Returns the path written.
    """
    path = recording_path(args)
    if path is None:
        return None
    from .viz.recording import record_trajectory

    e_ref = None
    for table in ("energy", "ebpd"):
        if config and table in config and "e_ref" in config[table]:
            e_ref = float(config[table]["e_ref"])
    traj = {"t": t, "x": x, "u": u, "extra": extra}
    name = f"simulate {args.controller}"
    record_trajectory(path, traj, params, e_ref=e_ref, name=name, spawn=bool(getattr(args, "spawn", False)))
    if not getattr(args, "json", False):
        print(f"recording written to {path} (open it with: rerun {path})")
    return path


def add_viz_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``ripjax viz SOURCE`` on the CLI's subparsers."""
    p = subparsers.add_parser("viz", help="turn a saved trajectory (.npz) or a tune/sweep output into a Rerun recording")
    p.add_argument("source", metavar="FILE.npz|DIR", help="a simulate --out trajectory, or a tune/sweep output folder")
    _add_plant_args(p)
    p.add_argument("--out", default=None, metavar="FILE.rrd", help="recording to write (default beside the source)")
    p.add_argument("--e-ref", type=float, default=None, metavar="J", help="energy reference to draw [J] (default E_up)")
    p.add_argument("--spawn", action="store_true", help="open the Rerun viewer on the recording afterwards")
    p.set_defaults(func=_cmd_viz)
    return p


def record_tune_output(out_dir, args) -> Path | None:
    """After ``ripjax tune``: the recording ``--rerun``/``--spawn`` ask for, of the output
    folder ``out_dir`` (as ``ripjax viz out_dir`` makes it: fitness per generation and the
    best candidate's rollout). ``args`` carries ``rerun``, ``spawn``, ``preset``, ``params``."""
    path = recording_path(args)
    if path is None:
        return None
    ns = argparse.Namespace(source=str(out_dir), out=str(path), e_ref=None, spawn=bool(getattr(args, "spawn", False)),
                            preset=getattr(args, "preset", None), params=getattr(args, "params", None))  # fmt: skip
    _cmd_viz(ns)
    return path


def _plant_for(args, meta: dict | None):
    from .params import DEFAULT_PRESET, load_params, params_from_dict, preset

    if args.params is not None:
        return load_params(args.params)
    if args.preset is not None:
        return preset(args.preset)
    meta = meta or {}
    if isinstance(meta.get("params"), dict):
        try:
            return params_from_dict(meta["params"], source="params in the source")
        except ValueError:
            pass
    if isinstance(meta.get("preset"), str):
        return preset(meta["preset"])
    return preset(DEFAULT_PRESET)


def _read_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except OSError as e:
        raise CliError(f"cannot read {str(path)!r}: {e.strerror}") from None
    except json.JSONDecodeError as e:
        raise CliError(f"{path}: not valid JSON: {e}") from None
    if not isinstance(data, dict):
        raise CliError(f"{path}: expected a JSON object")
    return data


def _npz_meta(path: Path) -> dict:
    import numpy as np

    try:
        with np.load(path, allow_pickle=False) as d:
            meta = {}
            if "params" in d.files:
                meta["params"] = json.loads(str(d["params"]))
            if "preset" in d.files:
                meta["preset"] = str(d["preset"])
            return meta
    except (OSError, ValueError) as e:
        raise CliError(f"cannot read trajectory {str(path)!r}: {e}") from None


def _finite(v):
    return v is not None and isinstance(v, (int, float)) and math.isfinite(v)


def _cmd_viz(args) -> int:
    from .viz import as_trajectory

    src = Path(args.source)
    if not src.exists():
        raise CliError(f"no such file or folder: {str(src)!r}")
    if args.out is not None and Path(args.out).suffix != ".rrd":
        raise CliError(f"--out: the recording must be a .rrd file, got {args.out!r}")
    e_ref = args.e_ref
    if e_ref is not None and not math.isfinite(e_ref):
        raise CliError("--e-ref must be finite")

    from .viz import recording as R

    if src.is_file():
        if src.suffix != ".npz":
            raise CliError(f"expected a .npz trajectory or a folder, got {str(src)!r}")
        out = Path(args.out) if args.out else src.with_suffix(".rrd")
        p = _plant_for(args, _npz_meta(src))
        try:
            R.record_npz(src, out, p, e_ref=e_ref, spawn=args.spawn)
        except (ValueError, TypeError) as e:
            raise CliError(f"{src}: {e}") from None
        print(f"recording written to {out} (open it with: rerun {out})")
        return 0

    out = Path(args.out) if args.out else src / "recording.rrd"

    def load(path: Path):
        try:
            return as_trajectory(path)
        except (OSError, ValueError, TypeError) as e:
            raise CliError(f"cannot read trajectory {str(path)!r}: {e}") from None

    if (src / "result.json").is_file():
        result = _read_json(src / "result.json")
        run = _read_json(src / "run.json") if (src / "run.json").is_file() else {}
        problem = run.get("problem") if isinstance(run.get("problem"), dict) else {}
        p = _plant_for(args, {"params": problem.get("plant"), "preset": result.get("preset")})
        best = src / "best.npz"
        traj, how = None, "fitness only: no best.npz, and the best rollout could not be re-simulated"
        if best.is_file():
            traj, how = load(best), "with its best rollout (best.npz)"
        else:
            try:
                traj = _best_rollout(src, result, problem, p)
                how = "with its best rollout (re-simulated)"
            except Exception as e:  # the tuner's files are optional here: fall back to the fitness
                how += f" ({type(e).__name__}: {e})"
        try:
            R.record_tune(result, traj, out, params=p, e_ref=e_ref, name=f"tune {src.name}", spawn=args.spawn)
        except ValueError as e:
            raise CliError(f"{src / 'result.json'}: {e}") from None
        what = f"tuning run {how}"
    else:
        summary = _read_json(src / "summary.json") if (src / "summary.json").is_file() else None
        setup = (summary or {}).get("setup")
        nominal = setup.get("nominal_plant") if isinstance(setup, dict) else None
        p = _plant_for(args, {"params": nominal} if isinstance(nominal, dict) else summary)
        if summary is not None:
            files = [(role, src / f"{role}.npz") for role in ("best", "median", "worst") if (src / f"{role}.npz").is_file()]
        else:
            files = [(f.stem, f) for f in sorted(src.glob("*.npz"))]
        if not files:
            raise CliError(f"{src}: no result.json, and no trajectories (best/median/worst.npz or *.npz) to record")
        picks = (summary or {}).get("best_median_worst") or {}
        samples = {role: sweep_sample(load(f), picks.get(role)) for role, f in files}
        R.record_sweep(samples, out, params=p, e_ref=e_ref, name=f"sweep {src.name}", spawn=args.spawn)
        what = f"{len(samples)} trajectories ({', '.join(samples)})"
    print(f"recording of {what} written to {out} (open it with: rerun {out})")
    return 0


_SWEEP_METRICS = ("success", "diverged", "iae_theta", "swingup_time", "settling_time", "u_max", "theta_max")


def sweep_sample(trajectory, row: dict | None) -> dict:
    """A sample for :func:`ripjax.viz.record_sweep` from its trajectory and its row of
    ``summary["best_median_worst"]``: the sampled values (``plant.m_p`` as ``m_p``, so
    that the drawing uses it; ``x0.tilt`` etc. as they are) label it, ``iae_alpha`` is
    its score, and the other metrics go to the summary table."""
    s = {"trajectory": trajectory}
    if isinstance(row, dict):
        s["params"] = {k.removeprefix("plant."): v for k, v in row.items() if "." in k and _finite(v)}
        if _finite(row.get("iae_alpha")):
            s["score"] = row["iae_alpha"]
        s["metrics"] = {k: row[k] for k in _SWEEP_METRICS if isinstance(row.get(k), (bool, int, float))}
        if "index" in row:
            s["metrics"] = {"index": row["index"], **s["metrics"]}
    return s


def record_sweep_output(args, summary: dict, trajectories: dict, plant) -> Path | None:
    """After ``ripjax sweep``: the recording ``--rerun``/``--spawn`` ask for, of the
    re-simulated best, median and worst samples (``trajectories``: ``{role: trajectory}``),
    labelled from ``summary["best_median_worst"]``. Returns the path written."""
    path = recording_path(args)
    if path is None:
        return None
    from .viz.recording import record_sweep

    if not trajectories:
        raise CliError("--rerun: no sample completed, so there is no best, median or worst rollout to record")
    picks = summary.get("best_median_worst") or {}
    samples = {role: sweep_sample(tr, picks.get(role)) for role, tr in trajectories.items()}
    record_sweep(samples, path, params=plant, name=f"sweep {summary['setup']['controller']}",
                 spawn=bool(getattr(args, "spawn", False)))  # fmt: skip
    return path


def _best_rollout(src: Path, result: dict, problem: dict, plant):
    """The best candidate of a ``ripjax tune`` output, simulated on the nominal plant."""
    import jax
    import jax.numpy as jnp

    from .closed_loop import build, load_config
    from .rollout import RolloutConfig, rollout

    config = load_config(src / "closed_loop.toml") if (src / "closed_loop.toml").is_file() else {}
    for name, value in dict(result["best"]).items():
        table, key = name.split(".", 1)
        config.setdefault(table, {})[key] = float(value)
    fit = problem.get("fitness") or {}
    dt = float(fit.get("dt", 1e-3))
    duration = float(fit.get("duration", 5.0))
    x0 = [float(v) for v in fit.get("x0", (0.0, 0.0, 0.05, 0.0))]
    cl = build(result["controller"], plant, config, preset_name=result.get("preset"), dt=dt, source="closed_loop.toml")
    cfg = RolloutConfig(duration=duration, dt=dt, ctrl_every=int(round(cl.ctrl_dt / dt)), save_every=1)
    res = rollout(plant, cl.controller, cl.gains, jnp.asarray(x0, jnp.float64), cfg, sensor=cl.sensor,
                  key=jax.random.key(0))  # fmt: skip
    return res
