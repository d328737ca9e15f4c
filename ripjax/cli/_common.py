"""What every ``ripjax`` subcommand shares: the user-error type and its one-line report,
the plant options ``--preset``/``--params``, argument parsers for numbers, and the
``--rerun``/``--spawn`` recording of an output (a trajectory or a tune/sweep folder).

Only the standard library is imported at import time; the library is imported where used.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

from ..errors import RipjaxError


class CliError(RipjaxError):
    """A user error of the command line (a :class:`ripjax.RipjaxError`: one line, exit status 2)."""


class Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump
        raise CliError(message)


def run_reporting_errors(func, args) -> int:
    """``func(args)``; a user error (a :class:`ripjax.RipjaxError`: a bad argument, setting or
    file, an output path that cannot be written; or a file-system error) is printed as ``ripjax: error: ...`` on
    stderr and gives exit status 2; Ctrl-C gives one line and exit status 130."""
    try:
        try:
            return func(args)
        except Exception:
            raise_if_interrupted()
            raise
    except KeyboardInterrupt:
        print("\nripjax: interrupted", file=sys.stderr)
        return 130
    except RipjaxError as e:
        print(f"ripjax: error: {e}", file=sys.stderr)
        return 2
    except Exception as e:
        if isinstance(e, OSError):
            from ..io import os_error_message

            print(f"ripjax: error: {os_error_message(e)}", file=sys.stderr)
            return 2
        raise


# ------------------------------------------------------------------ the plant


def add_plant_args(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--preset", default=None, help="parameter preset: qube2 (default), rotpen, thesis")
    g.add_argument("--params", default=None, metavar="FILE", help="flat JSON or TOML parameter file")


def plant(args):
    from ..params import DEFAULT_PRESET, load_params, preset

    if args.params is not None:
        return load_params(args.params)
    return preset(args.preset or DEFAULT_PRESET)


def preset_name(args):
    from ..params import DEFAULT_PRESET

    return None if args.params is not None else (args.preset or DEFAULT_PRESET)


RUN_KEYS = {"controller": str, "preset": str, "x0": list, "duration": float, "dt": float}


def split_run_table(config: dict, source: str) -> tuple[dict, dict]:
    """``(closed-loop tables, [run] table)`` of a loaded config: ``[run]`` (written by
    ``ripjax tune`` into ``closed_loop.toml``) holds the controller, preset, start state
    ``x0`` [rad, rad/s], horizon ``duration`` [s] and plant step ``dt`` [s] of the run that
    the settings come from; each key is checked."""
    from ..closed_loop import ConfigError

    config = dict(config)
    run = config.pop("run", {})
    if not isinstance(run, dict):
        raise ConfigError(f"{source}: [run] must be a table of key = value")
    for k, v in run.items():
        if k not in RUN_KEYS:
            raise ConfigError(f"{source}: run.{k} is not a setting; allowed in [run]: {', '.join(RUN_KEYS)}")
        want = RUN_KEYS[k]
        if want is str and not isinstance(v, str):
            raise ConfigError(f"{source}: run.{k} must be a string, got {v!r}")
        if want is float and (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0):
            raise ConfigError(f"{source}: run.{k} must be a finite number > 0, got {v!r}")
        if want is list and (not isinstance(v, list) or len(v) != 4 or not all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)):  # fmt: skip
            raise ConfigError(f"{source}: run.x0 must be a list of 4 finite numbers, got {v!r}")
    return config, run


def loop_config(args) -> tuple[dict | None, dict]:
    """``--config``'s closed-loop tables and its ``[run]`` table (empty without one)."""
    from ..closed_loop import load_config

    if not getattr(args, "config", None):
        return None, {}
    return split_run_table(load_config(args.config), args.config)


def closed_loop(args, p, config=None):
    """The closed loop ``--controller`` [``--config``] on plant ``p``."""
    from ..closed_loop import build

    if config is None:
        config, _ = loop_config(args)
    return build(args.controller, p, config, preset_name=preset_name(args), source=args.config or "config")


# ------------------------------------------------------------------ numbers


def floats(text: str, n: int, what: str) -> list[float]:
    parts = text.split(",")
    if len(parts) != n:
        raise CliError(f"{what} needs {n} comma-separated numbers, got {text!r}")
    out = []
    for s in parts:
        try:
            v = float(s)
        except ValueError:
            raise CliError(f"{what}: {s!r} is not a number") from None
        if not math.isfinite(v):
            raise CliError(f"{what}: values must be finite, got {s!r}")
        out.append(v)
    return out


def _number(what: str, s: str) -> float:
    try:
        return float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what} must be a number, got {s!r}") from None


def positive_float(what: str):
    def conv(s: str) -> float:
        v = _number(what, s)
        if not (math.isfinite(v) and v > 0):
            raise argparse.ArgumentTypeError(f"{what} must be a finite number > 0, got {s!r}")
        return v

    return conv


def float_in(what: str, lo: float, hi: float, lo_open: bool = False):
    """argparse type: a number in ``[lo, hi]`` (``(lo, hi]`` with ``lo_open``)."""

    def conv(s: str) -> float:
        v = _number(what, s)
        ok = math.isfinite(v) and (v > lo if lo_open else v >= lo) and v <= hi
        if not ok:
            raise argparse.ArgumentTypeError(f"{what} must be in {'(' if lo_open else '['}{lo}, {hi}], got {s!r}")
        return v

    return conv


def int_at_least(what: str, low: int):
    """argparse type: an integer >= ``low``, refused with a message naming ``what``."""

    def conv(s: str) -> int:
        try:
            v = int(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{what} must be an integer, got {s!r}") from None
        if v < low:
            raise argparse.ArgumentTypeError(f"{what} must be an integer >= {low}, got {v}")
        return v

    return conv


def int_in(what: str, lo: int, hi: int):
    """argparse type: an integer in ``[lo, hi]``, refused with a message naming ``what``."""

    def conv(s: str) -> int:
        v = int_at_least(what, lo)(s)
        if v > hi:
            raise argparse.ArgumentTypeError(f"{what} must be an integer in [{lo}, {hi}], got {v}")
        return v

    return conv


# ------------------------------------------------------------------ recordings


def add_recording_args(p: argparse.ArgumentParser) -> None:
    """Add ``--rerun FILE.rrd`` and ``--spawn`` to a subcommand's parser."""
    p.add_argument("--rerun", default=None, metavar="FILE.rrd",
                   help="write a Rerun recording of the run (headless; open it with `rerun FILE.rrd`)")  # fmt: skip
    p.add_argument("--spawn", action="store_true", help="open the Rerun viewer on the recording afterwards")


def recording_path(args) -> Path | None:
    """Where ``--rerun``/``--spawn`` ask for a recording: ``--rerun`` itself, a temporary
    file with ``--spawn`` alone, ``None`` when neither was given. Checked (suffix, folder
    writable, not under a file) so that a bad path is refused before any work."""
    from ..io import check_output_file

    if getattr(args, "rerun", None):
        path = Path(args.rerun)
        if path.suffix != ".rrd":
            raise CliError(f"--rerun: the recording must be a .rrd file, got {str(path)!r}")
        return check_output_file(path, "--rerun", ".rrd")
    if getattr(args, "spawn", False):
        return Path(tempfile.mkdtemp(prefix="ripjax-")) / "recording.rrd"
    return None


def _plant_for(args, meta: dict | None):
    from ..params import DEFAULT_PRESET, load_params, params_from_dict, preset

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


def read_json(path: Path, what: str = "result") -> dict:
    """The JSON object in ``path`` (:func:`ripjax.io.read_table`); one-line CliError otherwise."""
    from ..io import read_table

    return read_table(path, what, CliError, default="json")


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


def record_source(args) -> int:
    """``ripjax viz``: the recording of ``args.source`` (a trajectory or a tune/sweep folder)."""
    from ..viz import as_trajectory

    src = Path(args.source)
    if not src.exists():
        raise CliError(f"no such file or folder: {str(src)!r}")
    if args.out is not None and Path(args.out).suffix != ".rrd":
        raise CliError(f"--out: the recording must be a .rrd file, got {args.out!r}")
    e_ref = args.e_ref
    if e_ref is not None and not math.isfinite(e_ref):
        raise CliError("--e-ref must be finite")

    from ..viz import recording as R

    if args.out is not None:
        from ..io import check_output_file

        check_output_file(args.out, "--out", ".rrd")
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
        result = read_json(src / "result.json")
        run = read_json(src / "run.json") if (src / "run.json").is_file() else {}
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
        summary = read_json(src / "summary.json") if (src / "summary.json").is_file() else None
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


def _best_rollout(src: Path, result: dict, problem: dict, plant):
    """The best candidate of a ``ripjax tune`` output, simulated on the nominal plant."""
    import jax
    import jax.numpy as jnp

    from ..closed_loop import build, default_config, load_config
    from ..engine import rollout

    from tuning.space import tuned_config

    if (src / "closed_loop.toml").is_file():
        config, _ = split_run_table(load_config(src / "closed_loop.toml"), str(src / "closed_loop.toml"))
    else:
        config = default_config(plant, result["controller"], result.get("preset"))
    config = tuned_config(config, dict(result["best"]))
    fit = problem.get("fitness") or {}
    dt = float(fit.get("dt", 1e-3))
    duration = float(fit.get("duration", 5.0))
    x0 = [float(v) for v in fit.get("x0", (0.0, 0.0, 0.05, 0.0))]
    cl = build(result["controller"], plant, config, preset_name=result.get("preset"), source="closed_loop.toml")
    cfg = cl.rollout_config(duration, dt=dt, save_every=1)
    res = rollout(plant, cl.controller, cl.gains, jnp.asarray(x0, jnp.float64), cfg, sensor=cl.sensor,
                  key=jax.random.key(0))  # fmt: skip
    return res


# ------------------------------------------------------------------ metrics and memory


def applicable_metrics(controller: str, metrics: dict) -> dict:
    """The metrics that mean something for the loop ``controller``: an open loop has no
    success, swing-up or mode; a loop without both a swing-up and a stabilizer has no
    swing-up time (a lone stabilizer counts as engaged from t = 0, a lone swing-up never
    hands over) and no mode; an infinite time (never) is ``None``."""
    drop: set[str] = set()
    if controller == "open-loop":
        drop = {"success", "swingup_time", "mode_final", "t_last_out"}
    else:
        from ..closed_loop import parse_name

        sw, st = parse_name(controller)
        if sw is None or st is None:
            drop = {"swingup_time", "mode_final"}
    out = {}
    for k, v in metrics.items():
        if k in drop:
            continue
        if isinstance(v, float) and not math.isfinite(v):
            v = None
        out[k] = v
    return out


def memory_budget() -> int:
    """Bytes a run may plan to hold: half the machine's physical memory (at least 1 GiB)."""
    import os

    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        total = 8 << 30
    return max(1 << 30, total // 2)


def fmt_bytes(b: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if b < 1024 or unit == "TB":
            return f"{b:.3g} {unit}"
        b /= 1024
    return f"{b:.3g} TB"


# ------------------------------------------------------------------ Ctrl-C

_INTERRUPTED = [False]


def install_interrupt_handling() -> None:
    """For the command itself (not for ``main([...])`` in tests): Ctrl-C raises
    ``KeyboardInterrupt`` as usual and is also remembered, so that one that lands where
    Python swallows exceptions (a garbage-collector callback of JAX: "Exception ignored
    in ...") is still honoured at the next progress report (:func:`check_interrupt`)
    instead of being printed as a traceback and lost."""
    import signal

    def handler(signum, frame):
        _INTERRUPTED[0] = True
        raise KeyboardInterrupt

    signal.signal(signal.SIGINT, handler)
    previous = sys.unraisablehook

    def hook(u):
        if isinstance(u.exc_value, KeyboardInterrupt):
            _INTERRUPTED[0] = True
            return
        previous(u)

    sys.unraisablehook = hook


def raise_if_interrupted() -> None:
    """In an ``except Exception`` clause: an error that a Ctrl-C caused (seen in the fault
    test: a SIGINT that lands while XLA runs a program can make that run fail with a
    ``JaxRuntimeError`` before Python raises ``KeyboardInterrupt``) is the interrupt, so
    raise ``KeyboardInterrupt`` instead (one line and exit 130, not a traceback)."""
    if _INTERRUPTED[0]:
        raise KeyboardInterrupt from None


def check_interrupt() -> None:
    """Raise ``KeyboardInterrupt`` if a Ctrl-C was swallowed since (see above)."""
    if _INTERRUPTED[0]:
        raise KeyboardInterrupt
