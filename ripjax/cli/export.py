"""``ripjax export``: a tuned run or a loop configuration -> the controller as it runs on the rig.

::

    ripjax export RUN_DIR --lang c|python|matlab --out DIR [--name NAME] [--cutoff HZ] [--driver]
    ripjax export LOOP.toml --controller NAME [--preset NAME | --params FILE] --lang ... --out DIR

``RUN_DIR``: a ``ripjax tune`` output folder. Its ``run.json`` holds the plant, the
controller and the resolved closed-loop configuration, its ``result.json`` the tuned
settings (``best``), which are written into that configuration
(:func:`tuning.space.tuned_config`); the loop is rebuilt on the run's nominal plant.
``LOOP.toml``: a configuration in the ``ripjax simulate --print-config`` format, with
``--controller`` and the plant from ``--preset``/``--params``. What is written and how the
code is called: ``docs/export.md`` (:func:`ripjax.export.export_loop`). Refused with one
line (exit 2): a missing or unreadable source, an unknown language, a learned policy (no emitter yet).
"""

from __future__ import annotations

import math
from pathlib import Path

from ._common import CliError, add_plant_args, closed_loop, float_in, plant, read_json

LANGS = ("c", "python", "matlab")


def add_parser(subparsers):
    p = subparsers.add_parser("export", help="write a tuned or configured controller as C99, Python or MATLAB")
    p.add_argument("source", metavar="RUN_OR_CONFIG", help="a `ripjax tune` output folder, or a loop config TOML")
    p.add_argument("--lang", required=True, choices=LANGS, help="language of the generated code")
    p.add_argument("--out", required=True, metavar="DIR", help="folder the files are written to")
    p.add_argument("--name", default="ripjax_ctrl", help="file/function/type name (an identifier; default ripjax_ctrl)")
    p.add_argument("--controller", default=None, help="the closed loop of a config TOML (e.g. energy+lqg)")
    add_plant_args(p)
    p.add_argument("--cutoff", type=float_in("--cutoff", 0.0, 1e6, lo_open=True), default=None, metavar="HZ",
                   help="cutoff of the velocity filter (default 50 Hz)")
    p.add_argument("--driver", action="store_true", help="C only: also write NAME_driver.c (file in, voltages out)")
    p.set_defaults(func=run)
    return p


def loop_of_run(run_dir: Path):
    """``(loop, plant)`` of a ``ripjax tune`` output folder: the run's closed loop with its
    best settings, on the run's nominal plant."""
    from tuning.space import SpaceError, tuned_config

    from ..closed_loop import ConfigError, build
    from ..params import ParamsError, params_from_dict

    what = f"source {str(run_dir)!r}"
    for f in ("run.json", "result.json"):
        if not (run_dir / f).is_file():
            raise CliError(f"{what}: a tune run folder needs {f} (not a `ripjax tune` output folder)")
    run, result = read_json(run_dir / "run.json", what), read_json(run_dir / "result.json", what)
    problem = run.get("problem")
    best = result.get("best")
    if not isinstance(problem, dict) or not isinstance(best, dict):
        raise CliError(f"{what}: run.json has no 'problem' or result.json no 'best' (not a `ripjax tune` output)")
    try:
        plant = params_from_dict(problem["plant"], source=str(run_dir / "run.json"))
        config = tuned_config(problem["closed_loop_config"], best)
        loop = build(problem["controller"], plant, config, preset_name=problem.get("preset"),
                     source=str(run_dir / "result.json"))  # fmt: skip
    except (KeyError, TypeError) as e:
        raise CliError(f"{what}: run.json lacks {e} (not a `ripjax tune` output)") from None
    except (SpaceError, ConfigError, ParamsError, ValueError) as e:
        raise CliError(f"{what}: {e}") from None
    return loop, plant


def run(args) -> int:
    from ..export import export_loop

    src = Path(args.source)
    if not src.exists():
        raise CliError(f"source {str(src)!r}: no such file or folder (give a tune run folder or a loop config TOML)")
    if src.is_dir():
        given = [o for o in ("controller", "preset", "params") if getattr(args, o) is not None]
        if given:
            raise CliError(f"--{given[0]}: a tune run folder holds its own controller and plant; drop it")
        loop, p = loop_of_run(src)
    else:
        if src.suffix != ".toml":
            raise CliError(f"source {str(src)!r}: expected a tune run folder or a loop config .toml file")
        if args.controller is None:
            raise CliError("--controller NAME is required with a loop config TOML (e.g. --controller energy+lqg)")
        args.config = str(src)
        p = plant(args)
        loop = closed_loop(args, p)
    kw = {} if args.cutoff is None else {"cutoff_hz": args.cutoff}
    if args.driver and args.lang != "c":
        raise CliError("--driver is for --lang c only")
    if not math.isfinite(float(p.V_max)):
        raise CliError("the plant's V_max must be finite")
    if p.residual is not None:
        raise CliError("the plant is a gray-box one (a learned residual, simulation only): export designs on a "
                       "physical plant, e.g. identify's params.json rather than graybox.json")
    files = export_loop(loop, args.lang, args.out, args.name, v_max=float(p.V_max), driver=args.driver, **kw)
    print(f"exported {loop.name!r} ({args.lang}, sample time {loop.ctrl_dt:g} s): {', '.join(str(f) for f in files)}")
    return 0
