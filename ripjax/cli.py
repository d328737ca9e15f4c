"""The ``ripjax`` command line.

::

    ripjax params   --preset NAME
    ripjax model    [--preset NAME | --params FILE] [--json]
    ripjax simulate [--preset NAME | --params FILE] --controller open-loop --input SPEC
                    [--x0 th,thd,al,ald] [--duration S] [--dt S] [--out FILE.npz] [--json]
    ripjax simulate [--preset NAME | --params FILE] --controller NAME [--config FILE.toml]
                    [--x0 ...] [--seed N] [--duration S] [--dt S] [--out FILE.npz] [--json]
    ripjax simulate --print-config NAME [--preset NAME | --params FILE]

Closed-loop NAMEs: lqr, lqg, l1-lqg, energy, pd, ebpd, or SWINGUP+STABILIZER (ebpd+l1-lqg).

Every subcommand is a function of ``argv``; :func:`main` returns the exit status, so the
CLI is testable without a subprocess. Bad arguments exit with status 2 and a one-line
``ripjax: error: ...`` message naming what is wrong.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Sequence

__all__ = ["main"]


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump
        raise CliError(message)


def _add_plant_args(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--preset", default=None, help="parameter preset: qube2 (default), rotpen, thesis")
    g.add_argument("--params", default=None, metavar="FILE", help="flat JSON or TOML parameter file")


def _plant(args):
    from .params import DEFAULT_PRESET, load_params, preset

    if args.params is not None:
        return load_params(args.params)
    return preset(args.preset or DEFAULT_PRESET)


def _floats(text: str, n: int, what: str) -> list[float]:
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


def _positive_float(what: str):
    def conv(s: str) -> float:
        try:
            v = float(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{what} must be a number, got {s!r}") from None
        if not (math.isfinite(v) and v > 0):
            raise argparse.ArgumentTypeError(f"{what} must be a finite number > 0, got {s!r}")
        return v

    return conv


def _int_at_least(what: str, low: int):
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


# ------------------------------------------------------------------ subcommands


def _cmd_params(args) -> int:
    from .params import params_to_dict

    print(json.dumps(params_to_dict(_plant(args)), indent=2))
    return 0


def _model_dict(p) -> dict:
    from .linear import ctrb_rank, linearize, obsv_rank

    out = {}
    for at in ("upright", "down"):
        m = linearize(p, at)
        eig = m.eigenvalues
        order = sorted(range(4), key=lambda i: (eig[i].real, eig[i].imag))
        eig = eig[order]
        out[at] = {
            "A": m.A.tolist(),
            "B": m.B.tolist(),
            "C": m.C.tolist(),
            "D": m.D.tolist(),
            "eig_real": [float(e.real) for e in eig],
            "eig_imag": [float(e.imag) for e in eig],
            "ctrb_rank": ctrb_rank(m),
            "obsv_rank": obsv_rank(m),
        }
    return out


def _fmt_matrix(name: str, rows) -> str:
    lines = [f"  {name} ="]
    for r in rows:
        lines.append("    [" + "  ".join(f"{v: .6g}".rjust(13) for v in r) + " ]")
    return "\n".join(lines)


def _cmd_model(args) -> int:
    d = _model_dict(_plant(args))
    if args.json:
        print(json.dumps(d))
        return 0
    print("state x = (theta, theta_dot, alpha, alpha_dot); alpha = 0 down, pi upright; u = V [volt]")
    for at, m in d.items():
        print(f"\n{at} equilibrium:")
        for k in ("A", "B", "C", "D"):
            print(_fmt_matrix(k, m[k]))
        eig = ", ".join(
            f"{re:.6g}" + (f"{im:+.6g}j" if im else "") for re, im in zip(m["eig_real"], m["eig_imag"])
        )
        print(f"  eigenvalues: {eig}")
        print(f"  controllability rank: {m['ctrb_rank']}, observability rank (theta, alpha): {m['obsv_rank']}")
    return 0


def _closed_loop(args, p):
    from .closed_loop import build, load_config

    config = load_config(args.config) if args.config else None
    return build(args.controller, p, config, preset_name=_preset_name(args), dt=args.dt, source=args.config or "config")


def _preset_name(args):
    from .params import DEFAULT_PRESET

    return None if args.params is not None else (args.preset or DEFAULT_PRESET)


def _cmd_simulate(args) -> int:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from .closed_loop import config_to_toml, default_config, parse_name
    from .controllers.open_loop import parse_input_spec
    from .rollout import RolloutConfig, rollout

    p = _plant(args)
    if args.print_config:
        parse_name(args.print_config)
        print(config_to_toml(default_config(p, args.print_config, _preset_name(args))), end="")
        return 0
    sensor, key, ctrl_every = None, None, 1
    if args.controller == "open-loop":
        if args.input is None:
            raise CliError("--input SPEC is required with --controller open-loop (e.g. zero, const:1, sine:2@1)")
        try:
            ctrl, gains = parse_input_spec(args.input, args.duration)
        except ValueError as e:
            raise CliError(f"--input: {e}") from None
        x0_default = [0.0, 0.0, 0.0, 0.0]
    else:
        if args.input is not None:
            raise CliError("--input is only for --controller open-loop")
        cl = _closed_loop(args, p)
        ctrl, gains, sensor = cl.controller, cl.gains, cl.sensor
        ctrl_every = int(round(cl.ctrl_dt / args.dt))
        key = jax.random.key(args.seed)
        swing, _ = parse_name(args.controller)
        # a stabilizer alone starts from the thesis's 15.66 degree tilt; a swing-up hanging
        x0_default = [0.0, 0.0, 0.0, 0.0] if swing else [0.0, 0.0, float(np.pi + np.deg2rad(15.66)), 0.0]
    x0 = _floats(args.x0, 4, "--x0") if args.x0 else x0_default
    try:
        cfg = RolloutConfig(duration=args.duration, dt=args.dt, ctrl_every=ctrl_every, save_every=1)
    except ValueError as e:
        raise CliError(str(e)) from None
    res = rollout(p, ctrl, gains, jnp.asarray(x0, jnp.float64), cfg, sensor=sensor, key=key)
    from .viz import from_rollout, save_npz

    traj = from_rollout(res, cfg)
    t, x, u, extra = traj
    m = {k: (bool(v) if np.asarray(v).dtype == bool else float(v)) for k, v in res.metrics._asdict().items()}
    if args.out:
        save_npz(args.out, traj, metrics=m, controller=args.controller, input=args.input or "", dt=cfg.dt)
    summary = {
        "controller": args.controller,
        "input": args.input,
        "duration": cfg.duration,
        "dt": cfg.dt,
        "n_steps": cfg.n_steps,
        "x0": x0,
        "x_final": [float(v) for v in x[-1]],
        "metrics": {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in m.items()},
        "out": args.out,
    }
    if args.json:
        print(json.dumps(summary))
    else:
        what = f"input {args.input}" if args.input else f"controller {args.controller}"
        print(f"simulated {cfg.duration} s at dt = {cfg.dt} s ({cfg.n_steps} RK4 steps), {what}")
        print("final state: " + ", ".join(f"{k} = {v:.6g}" for k, v in zip(("theta", "theta_dot", "alpha", "alpha_dot"), x[-1])))
        for k, v in summary["metrics"].items():
            print(f"  {k}: {v}")
        if args.out:
            print(f"trajectory written to {args.out}")
    if args.rerun or args.spawn:  # a Rerun recording of the run (ripjax.viz_cli)
        from .viz_cli import record_simulation

        record_simulation(args, p, t, x, u, extra, None if args.controller == "open-loop" else cl.config)
    return 0


def _build_parser() -> argparse.ArgumentParser:
    from .viz_cli import add_recording_args, add_viz_parser
    from .sweep_cli import add_sweep_parser
    from tuning.cli import add_tune_parser

    parser = _Parser(prog="ripjax", description="Rotary inverted (Furuta) pendulum: model, simulate, tune.")
    sub = parser.add_subparsers(dest="command", parser_class=_Parser)

    p = sub.add_parser("params", help="print a parameter preset as JSON")
    _add_plant_args(p)
    p.set_defaults(func=_cmd_params)

    p = sub.add_parser("model", help="linear models at the upright and down equilibria")
    _add_plant_args(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_model)

    p = sub.add_parser("simulate", help="simulate one rollout")
    _add_plant_args(p)
    p.add_argument("--controller", default="open-loop",
                   help="open-loop, lqr, lqg, l1-lqg, energy, pd, ebpd, or SWINGUP+STABILIZER (e.g. ebpd+l1-lqg)")
    p.add_argument("--config", default=None, metavar="FILE.toml", help="closed-loop settings (see --print-config)")
    p.add_argument("--print-config", default=None, metavar="NAME", help="print the default settings of NAME as TOML")
    p.add_argument("--seed", type=int, default=0, help="seed of the sensor noise")
    p.add_argument("--input", default=None, metavar="SPEC", help="zero | const:V | step:V@T0 | sine:A@F | chirp:A@F0-F1")
    p.add_argument("--x0", default=None, metavar="TH,THD,AL,ALD", help="initial state (alpha = 0 hanging down)")
    p.add_argument("--duration", type=_positive_float("--duration"), default=5.0, metavar="S")
    p.add_argument("--dt", type=_positive_float("--dt"), default=1e-3, metavar="S")
    p.add_argument("--out", default=None, metavar="FILE.npz")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    add_recording_args(p)
    p.set_defaults(func=_cmd_simulate)
    add_viz_parser(sub)
    add_sweep_parser(sub)
    add_tune_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from .closed_loop import ConfigError
    from .params import ParamsError

    parser = _build_parser()
    try:
        args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
        if args.command is None:
            parser.print_help()
            return 0
        return args.func(args)
    except (CliError, ParamsError, ConfigError) as e:
        print(f"ripjax: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
