"""``ripjax simulate``: one rollout, open loop (``--controller open-loop --input SPEC``) or
closed loop (``--controller NAME [--config FILE.toml]``); ``--print-config NAME`` prints a
loop's configuration. The options: ``ripjax simulate --help``.

Long runs: the trajectory is kept only where it is written (``--out``, ``--rerun``); its
memory is estimated before anything runs, and one that would not fit is decimated (every
k-th controller sample, said on stderr) or, with an explicit ``--save-every``, refused
with one line saying what fits. A run of more than :data:`PROGRESS_STEPS` plant steps
reports its progress on stderr and stops at Ctrl-C within one report (exit 130, nothing
written).
"""

from __future__ import annotations

import json

from ._common import (CliError, add_plant_args, add_recording_args, applicable_metrics, closed_loop, floats,
                      fmt_bytes, int_at_least, loop_config, memory_budget, plant, positive_float, preset_name,
                      recording_path)  # fmt: skip

# bytes held per saved controller sample (t, x, u and the controller's values, float64, in
# the rollout's output, its host copy and the trajectory with the final state appended)
BYTES_PER_SAMPLE = 320
MAX_STEPS = 2**31 - 1  # plant steps of one rollout (the scan's step counter is int32)
PROGRESS_STEPS = 2_000_000  # plant steps from which a run reports progress (seconds of compute)


def add_parser(subparsers):
    p = subparsers.add_parser("simulate", help="simulate one rollout")
    add_plant_args(p)
    p.add_argument("--controller", default=None,
                   help="open-loop (default), lqr, lqg, l1-lqg, energy, pd, ebpd, or SWINGUP+STABILIZER (e.g. "
                        "ebpd+l1-lqg), mpc (model predictive control), or policy (a learned policy, [policy] file in --config); default: the [run] table's of "
                        "--config, else open-loop")  # fmt: skip
    p.add_argument("--config", default=None, metavar="FILE.toml",
                   help="closed-loop settings (see --print-config); a [run] table (tune's closed_loop.toml) gives "
                        "the controller, preset, x0, duration and dt that are not given here")  # fmt: skip
    p.add_argument("--print-config", default=None, metavar="NAME", help="print the default settings of NAME as TOML")
    p.add_argument("--seed", type=int_at_least("--seed", 0), default=0, help="seed of the sensor noise (>= 0)")
    p.add_argument("--input", default=None, metavar="SPEC", help="zero | const:V | step:V@T0 | sine:A@F | chirp:A@F0-F1 | file:PATH.npz (a t, V table)")
    p.add_argument("--x0", default=None, metavar="TH,THD,AL,ALD",
                   help="initial state [rad, rad/s] (alpha = 0 hanging down). Default: a stabilizer starts 15.66 deg "
                        "off upright; a swing-up 0.05 rad off hanging (as tune does: from exact rest a PD swing-up "
                        "does nothing); open loop at rest")  # fmt: skip
    p.add_argument("--duration", type=positive_float("--duration"), default=None, metavar="S",
                   help="simulated time [s] (default 5)")
    p.add_argument("--dt", type=positive_float("--dt"), default=None, metavar="S",
                   help="plant (RK4) step [s] (default 0.001); the controller's sample time must be a multiple")
    p.add_argument("--save-every", type=int_at_least("--save-every", 1), default=None, metavar="K",
                   help="keep every K-th controller sample of the trajectory (default 1: all, or the fewest that "
                        "fit in memory)")  # fmt: skip
    p.add_argument("--out", default=None, metavar="FILE.npz",
                   help="write the trajectory, the plant parameters and the loop settings to this .npz file")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    add_recording_args(p)
    p.set_defaults(func=run)
    return p


SWINGUP_X0 = [0.0, 0.0, 0.05, 0.0]  # tune's default start: a PD swing-up does nothing from exact rest


def run(args) -> int:
    import numpy as np

    from ..closed_loop import config_to_toml, default_config, parse_name
    from ..controllers import parse_input_spec
    from ..engine import RolloutConfig, check_delay, delay_ctrl_every
    from ..io import check_output_file

    config, run_table = loop_config(args)
    if args.controller is None:
        args.controller = run_table.get("controller", "open-loop")
    if args.preset is None and args.params is None and "preset" in run_table:
        args.preset = run_table["preset"]
    p = plant(args)
    if args.print_config:
        parse_name(args.print_config)
        print(config_to_toml(default_config(p, args.print_config, preset_name(args))), end="")
        return 0
    duration = args.duration if args.duration is not None else run_table.get("duration", 5.0)
    dt = args.dt if args.dt is not None else run_table.get("dt", 1e-3)
    # every output path is checked before any work
    out = None if args.out is None else check_output_file(args.out, "--out", ".npz")
    rec_path = recording_path(args)
    sensor, cl = None, None
    if args.controller == "open-loop":
        if args.config is not None:
            raise CliError("--config sets a closed loop; it does nothing with --controller open-loop")
        if args.input is None:
            raise CliError("--input SPEC is required with --controller open-loop (e.g. zero, const:1, sine:2@1)")
        try:
            ctrl, gains = parse_input_spec(args.input, duration)
        except ValueError as e:
            raise CliError(f"--input: {e}") from None
        x0_default = [0.0, 0.0, 0.0, 0.0]
    else:
        if args.input is not None:
            raise CliError("--input is only for --controller open-loop")
        cl = closed_loop(args, p, config)
        ctrl, gains, sensor = cl.controller, cl.gains, cl.sensor
        swing, _ = parse_name(args.controller)
        # a stabilizer alone starts from the thesis's 15.66 degree tilt; a swing-up 0.05 rad off hanging
        x0_default = list(SWINGUP_X0) if swing else [0.0, 0.0, float(np.pi + np.deg2rad(15.66)), 0.0]
        x0_default = run_table.get("x0", x0_default)
    x0 = floats(args.x0, 4, "--x0") if args.x0 else [float(v) for v in x0_default]
    try:
        kw = dict(duration=duration, dt=dt)
        if cl is None:
            # an open-loop input is sampled at the plant step, or at the plant's input delay
            # where that is longer (a rig's delay is one sample of its own loop)
            kw["ctrl_every"] = delay_ctrl_every(p, dt)
        probe = RolloutConfig(**kw) if cl is None else cl.rollout_config(**kw)
        check_delay(p, probe)  # a delay beyond the controller sample: one line, not a traceback
    except ValueError as e:
        raise CliError(str(e)) from None
    if probe.n_steps > MAX_STEPS:
        raise CliError(f"--duration {duration} at --dt {dt} is {probe.n_steps:.3g} RK4 steps; one rollout takes at "
                       f"most {MAX_STEPS} (--duration <= {MAX_STEPS * dt:.4g} s at this dt)")  # fmt: skip
    k = save_every(args.save_every, probe, duration, out is not None or rec_path is not None)
    cfg = RolloutConfig(**kw, save_every=k) if cl is None else cl.rollout_config(**kw, save_every=k)
    return _simulate(args, p, cl, ctrl, gains, sensor, x0, cfg, out, rec_path)


def save_every(asked: int | None, probe, duration: float, keep: bool) -> int | None:
    """Controller samples per kept trajectory sample: ``None`` (keep none) when nothing is
    written; ``asked`` when its trajectory fits in :func:`memory_budget` (else a one-line
    refusal saying what fits); without ``asked``, 1 or the smallest divisor of the sample
    count whose trajectory fits (said on stderr)."""
    import sys

    n = probe.n_ticks
    if asked is not None and n % asked:
        raise CliError(f"--save-every {asked} must divide the number of controller samples {n}")
    if not keep:
        return None  # only the final state and the metrics are reported: constant memory
    budget = memory_budget()
    k = 1 if asked is None else asked
    need = (n // k + 2) * BYTES_PER_SAMPLE
    if need <= budget:
        return k
    k_fit = -(-(n * BYTES_PER_SAMPLE) // max(1, budget - 2 * BYTES_PER_SAMPLE))
    k_div = _smallest_divisor_at_least(n, k_fit)
    if asked is not None:
        fit_s = (budget // BYTES_PER_SAMPLE - 2) * k * probe.ctrl_dt
        raise CliError(f"--duration {duration} s would keep {n // k:.3g} samples ({fmt_bytes(need)}, more than the "
                       f"{fmt_bytes(budget)} this run may use): use --duration <= {fit_s:.4g} s or --save-every "
                       f"{k_div} (or leave --save-every out)")  # fmt: skip
    kept = n // k_div
    print(f"ripjax: note: keeping every {k_div}-th controller sample ({kept} samples, "
          f"{fmt_bytes((kept + 2) * BYTES_PER_SAMPLE)}): all {n} would need {fmt_bytes(need)}, more than the "
          f"{fmt_bytes(budget)} this run may use (--save-every K sets it)", file=sys.stderr)  # fmt: skip
    return k_div


def _smallest_divisor_at_least(n: int, k: int) -> int:
    """The smallest divisor of ``n`` that is ``>= k`` (``n`` itself at worst)."""
    if k <= 1:
        return 1
    best = n
    i = 1
    while i * i <= n:
        if n % i == 0:
            for d in (i, n // i):
                if k <= d < best:
                    best = d
        i += 1
    return best


def _simulate(args, p, cl, ctrl, gains, sensor, x0, cfg, out, rec_path) -> int:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from ..params import params_to_dict

    key = None if cl is None else jax.random.key(args.seed)
    res = _rollout_with_progress(p, ctrl, gains, jnp.asarray(x0, jnp.float64), cfg, sensor, key)
    from ..viz import from_rollout, save_npz

    x_final = np.asarray(res.x_final, np.float64)
    if cfg.save_every is not None:
        traj = from_rollout(res, cfg)
        t, x, u, extra = traj
    m = {k: (bool(v) if np.asarray(v).dtype == bool else float(v)) for k, v in res.metrics._asdict().items()}
    shown = applicable_metrics(args.controller, m)
    if out is not None:
        meta = {"controller": args.controller, "input": args.input or "", "dt": cfg.dt,
                "params": json.dumps(params_to_dict(p)), "x0": np.asarray(x0, np.float64),
                "config": json.dumps({} if cl is None else cl.config)}  # fmt: skip
        if preset_name(args):
            meta["preset"] = preset_name(args)
        save_npz(out, traj, metrics=m, **meta)
    summary = {
        "controller": args.controller,
        "input": args.input,
        "duration": cfg.duration,
        "dt": cfg.dt,
        "n_steps": cfg.n_steps,
        "x0": x0,
        "x_final": [float(v) for v in x_final],
        "metrics": shown,
        "out": None if out is None else str(out),
    }
    if args.json:
        print(json.dumps(summary))
    else:
        what = f"input {args.input}" if args.input else f"controller {args.controller}"
        print(f"simulated {cfg.duration} s at dt = {cfg.dt} s ({cfg.n_steps} RK4 steps), {what}, "
              f"from x0 = {', '.join(f'{v:.6g}' for v in x0)}")  # fmt: skip
        print("final state: " + ", ".join(f"{k} = {v:.6g}" for k, v in zip(("theta", "theta_dot", "alpha", "alpha_dot"), x_final)))
        for k, v in shown.items():
            print(f"  {k}: {'never' if v is None and k in ('swingup_time', 't_diverged') else v}")
        if out is not None:
            print(f"trajectory written to {out}")
    if rec_path is not None:  # a Rerun recording of the run; the energy reference: the swing-up's e_ref, else E_up
        from ..viz.recording import record_trajectory

        config = {} if cl is None else cl.config
        e_ref = next((float(config[t]["e_ref"]) for t in ("ebpd", "energy") if "e_ref" in config.get(t, {})), None)
        record_trajectory(rec_path, {"t": t, "x": x, "u": u, "extra": extra}, p, e_ref=e_ref,
                          name=f"simulate {args.controller}", spawn=args.spawn)  # fmt: skip
        if not args.json:
            print(f"recording written to {rec_path} (open it with: rerun {rec_path})")
    return 0


class _Stopped(Exception):
    """Raised by the progress report after a Ctrl-C: it ends the running computation."""


def _rollout_with_progress(p, ctrl, gains, x0, cfg, sensor, key):
    """``engine.rollout``; one of more than :data:`PROGRESS_STEPS` plant steps reports its
    progress on stderr and can be interrupted.

    The report is a ``jax.debug.callback`` every ``every`` controller samples, made by the
    controller's step (a wrapper that leaves its outputs untouched: the run is the same
    rollout). The rollout runs in a worker thread so that the main thread can take a
    Ctrl-C while XLA computes; the next report then raises inside the computation, which
    ends it. Nothing has been written by then (outputs are written after the run)."""
    import sys
    import threading
    import time

    import jax
    import jax.numpy as jnp

    from ..engine import rollout

    if cfg.n_steps <= PROGRESS_STEPS:
        return rollout(p, ctrl, gains, x0, cfg, sensor=sensor, key=key)
    every = max(1, min(cfg.n_ticks // 100, 20_000))
    stop = threading.Event()
    first = []  # (wall time, simulated share) of the first report: the computation's start
    last = [0.0]
    tty = sys.stderr.isatty()

    def report(t):
        if stop.is_set():
            raise _Stopped()
        now, done = time.perf_counter(), float(t) / cfg.duration
        if not first:
            first.append((now, done))
        if now - last[0] < (0.5 if tty else 5.0):
            return
        last[0] = now
        t0, d0 = first[0]
        left = "" if done <= d0 else f", ~{(now - t0) * (1 - done) / (done - d0):.0f} s left"
        msg = f"simulate: {100 * done:5.1f} % of {cfg.duration:g} s simulated{left} (Ctrl-C stops it)"  # noqa: E501
        print(("\r" + msg) if tty else msg, end="" if tty else "\n", file=sys.stderr, flush=True)

    def step(g, s, obs, t):
        u, s = ctrl.step(g, s, obs, t)
        i = jnp.round(t / cfg.ctrl_dt).astype(jnp.int64)
        jax.lax.cond(i % every == 0, lambda: jax.debug.callback(report, t), lambda: None)
        return u, s

    box = {}

    def work():
        try:
            res = rollout(p, ctrl._replace(step=step), gains, x0, cfg, sensor=sensor, key=key)
            box["res"] = jax.block_until_ready(res)
        except BaseException as e:  # noqa: BLE001  (handed to the main thread)
            box["err"] = e

    th = threading.Thread(target=work, name="ripjax-simulate", daemon=True)
    th.start()
    try:
        while th.is_alive():
            th.join(0.1)
    except KeyboardInterrupt:
        stop.set()  # the next report ends the computation
        th.join()
        print(("\n" if tty else "") + "simulate: stopped, nothing written", file=sys.stderr)
        raise
    if tty:
        print(file=sys.stderr)
    if "err" in box:
        raise box["err"]
    return box["res"]
