"""``ripjax simulate``: one rollout, open loop or closed loop.

::

    ripjax simulate [--preset NAME | --params FILE] --controller open-loop --input SPEC
                    [--x0 th,thd,al,ald] [--duration S] [--dt S] [--out FILE.npz] [--json]
    ripjax simulate [--preset NAME | --params FILE] --controller NAME [--config FILE.toml]
                    [--x0 ...] [--seed N] [--duration S] [--dt S] [--out FILE.npz] [--json]
    ripjax simulate --print-config NAME [--preset NAME | --params FILE]   # NAME: see --controller
"""

from __future__ import annotations

import json
import math

from ._common import (CliError, add_plant_args, add_recording_args, closed_loop, floats, plant, positive_float,
                      preset_name, recording_path)  # fmt: skip


def add_parser(subparsers):
    p = subparsers.add_parser("simulate", help="simulate one rollout")
    add_plant_args(p)
    p.add_argument("--controller", default="open-loop",
                   help="open-loop, lqr, lqg, l1-lqg, energy, pd, ebpd, or SWINGUP+STABILIZER (e.g. ebpd+l1-lqg)")
    p.add_argument("--config", default=None, metavar="FILE.toml", help="closed-loop settings (see --print-config)")
    p.add_argument("--print-config", default=None, metavar="NAME", help="print the default settings of NAME as TOML")
    p.add_argument("--seed", type=int, default=0, help="seed of the sensor noise")
    p.add_argument("--input", default=None, metavar="SPEC", help="zero | const:V | step:V@T0 | sine:A@F | chirp:A@F0-F1")
    p.add_argument("--x0", default=None, metavar="TH,THD,AL,ALD", help="initial state (alpha = 0 hanging down)")
    p.add_argument("--duration", type=positive_float("--duration"), default=5.0, metavar="S")
    p.add_argument("--dt", type=positive_float("--dt"), default=1e-3, metavar="S")
    p.add_argument("--out", default=None, metavar="FILE.npz")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    add_recording_args(p)
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from ..closed_loop import config_to_toml, default_config, parse_name
    from ..controllers.open_loop import parse_input_spec
    from ..engine import RolloutConfig, delay_ctrl_every, rollout

    p = plant(args)
    if args.print_config:
        parse_name(args.print_config)
        print(config_to_toml(default_config(p, args.print_config, preset_name(args))), end="")
        return 0
    sensor, key, cl = None, None, None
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
        cl = closed_loop(args, p)
        ctrl, gains, sensor = cl.controller, cl.gains, cl.sensor
        key = jax.random.key(args.seed)
        swing, _ = parse_name(args.controller)
        # a stabilizer alone starts from the thesis's 15.66 degree tilt; a swing-up hanging
        x0_default = [0.0, 0.0, 0.0, 0.0] if swing else [0.0, 0.0, float(np.pi + np.deg2rad(15.66)), 0.0]
    x0 = floats(args.x0, 4, "--x0") if args.x0 else x0_default
    try:
        kw = dict(duration=args.duration, dt=args.dt, save_every=1)
        if cl is None:
            # an open-loop input is sampled at the plant step, or at the plant's input delay
            # where that is longer (a rig's delay is one sample of its own loop)
            kw["ctrl_every"] = delay_ctrl_every(p, args.dt)
        cfg = RolloutConfig(**kw) if cl is None else cl.rollout_config(**kw)
    except ValueError as e:
        raise CliError(str(e)) from None
    res = rollout(p, ctrl, gains, jnp.asarray(x0, jnp.float64), cfg, sensor=sensor, key=key)
    from ..viz import from_rollout, save_npz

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
    path = recording_path(args)
    if path is not None:  # a Rerun recording of the run; the energy reference: the swing-up's e_ref, else E_up
        from ..viz.recording import record_trajectory

        config = {} if cl is None else cl.config
        e_ref = next((float(config[t]["e_ref"]) for t in ("ebpd", "energy") if "e_ref" in config.get(t, {})), None)
        record_trajectory(path, {"t": t, "x": x, "u": u, "extra": extra}, p, e_ref=e_ref,
                          name=f"simulate {args.controller}", spawn=args.spawn)  # fmt: skip
        if not args.json:
            print(f"recording written to {path} (open it with: rerun {path})")
    return 0
