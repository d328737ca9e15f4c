"""``ripjax sweep``: a Monte Carlo robustness sweep from the command line (the options:
``ripjax sweep --help``; ``--print-dist NAME`` prints a preset distribution).

``--out DIR`` gets ``summary.json``, ``samples.parquet`` (or ``.csv``), ``sensitivity.png`` and
the trajectories of the best, median and worst samples, ``best.npz``, ``median.npz`` and
``worst.npz`` (re-simulated after the sweep: :mod:`ripjax.sweep.replay`; not with
``--no-trajectories``), which ``ripjax viz DIR`` records. Without ``--out`` only the
summary is printed. ``--rerun FILE.rrd`` writes the Rerun recording of those three
samples (headless); ``--spawn`` opens the viewer on it. A multi-host run starts the same command on
every host with ``--coordinator`` (process 0's address), ``--num-processes`` and its own
``--process-id``; process 0 writes the files. See ``docs/sweeps.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

from ..io import atomic_write_text
from ._common import (CliError, add_plant_args, check_interrupt, raise_if_interrupted, add_recording_args, closed_loop, int_at_least, plant, positive_float,
                      preset_name, recording_path, sweep_sample)  # fmt: skip

# ``ripjax.distributions.DIST_PRESETS``, spelled out so that building the parser (``ripjax
# --help``) imports no JAX; tests/test_cli_imports.py checks that the two agree.
DIST_PRESET_NAMES = ("thesis", "qube2-tolerances", "qube2-units")


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``sweep`` subcommand to ``ripjax``'s subparsers."""
    p = subparsers.add_parser("sweep", help="Monte Carlo robustness sweep over plant distributions")
    add_plant_args(p)
    p.add_argument("--controller", default=None, help="closed loop: lqr, lqg, l1-lqg, SWINGUP+STABILIZER (energy+lqg), mpc, or policy (--config's [policy] file)")
    p.add_argument("--config", default=None, metavar="FILE.toml", help="closed-loop settings (ripjax simulate --print-config)")
    d = p.add_mutually_exclusive_group()
    d.add_argument("--dist", default=None, metavar="FILE.toml", help="distribution file (docs/sweeps.md)")
    d.add_argument("--dist-preset", default=None, metavar="NAME", help=f"distribution preset: {', '.join(DIST_PRESET_NAMES)}")
    d.add_argument("--print-dist", default=None, metavar="NAME", help="print a distribution preset as TOML")
    p.add_argument("--n", type=int_at_least("--n", 1), default=1000, metavar="N", help="number of rollouts (default 1000)")
    p.add_argument("--chunk", type=int_at_least("--chunk", 1), default=16384, metavar="N",
                   help="rollouts per jitted call (default 16384)")  # fmt: skip
    p.add_argument("--seed", type=int_at_least("--seed", 0), default=0, metavar="N")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="write summary.json, samples.*, sensitivity.png here (an empty or new folder; see --overwrite)")
    p.add_argument("--overwrite", action="store_true", help="replace the files of a run already in --out")
    p.add_argument("--resume", default=None, metavar="DIR",
                   help="continue the interrupted sweep in DIR with its own settings (same final summary)")
    p.add_argument("--duration", type=positive_float("--duration"), default=5.0, metavar="S",
                   help="simulated time per rollout [s] (default 5)")
    p.add_argument("--dt", type=positive_float("--dt"), default=1e-3, metavar="S",
                   help="plant (RK4) step [s] (default 0.001); the controller's sample time must be a multiple")
    p.add_argument("--dtype", choices=("float32", "float64"), default="float32", help="rollout precision (default float32)")
    p.add_argument("--format", choices=("parquet", "csv"), default=None, help="per-sample file (default parquet)")
    p.add_argument("--bins", type=int_at_least("--bins", 1), default=10, help="sensitivity bins per entry")
    p.add_argument("--worst", type=int_at_least("--worst", 0), default=10, metavar="K", help="worst samples kept")
    p.add_argument("--no-plot", action="store_true", help="do not write sensitivity.png")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument("--json", action="store_true", help="print the whole summary as JSON")
    p.add_argument("--devices", type=int_at_least("--devices", 1), default=None, metavar="N",
                   help="CPU devices to shard over (default: one per usable core)")  # fmt: skip
    add_recording_args(p)
    p.add_argument("--no-trajectories", action="store_true",
                   help="with --out: do not re-simulate and save best/median/worst.npz")  # fmt: skip
    p.add_argument("--coordinator", default=None, metavar="HOST:PORT", help="jax.distributed coordinator (process 0)")
    p.add_argument("--num-processes", type=int_at_least("--num-processes", 1), default=None, metavar="Q")
    p.add_argument("--process-id", type=int_at_least("--process-id", 0), default=None, metavar="I")
    p.set_defaults(func=run)
    return p


class _Bar:
    """The progress bar on stderr: tqdm (in place on a terminal, a widget in a notebook,
    plain updates in a log file), made at the first report so a resumed sweep starts at
    its samples already done."""

    def __init__(self):
        self.bar = None

    def __call__(self, done: int, total: int, elapsed: float) -> None:
        check_interrupt()  # a Ctrl-C that Python swallowed (see ripjax.cli._common)
        if self.bar is None:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=total, initial=done, desc="sweep", unit=" rollouts", file=sys.stderr, unit_scale=True)
        self.bar.update(done - self.bar.n)
        if done >= total:
            self.bar.close()


def _no_bar(done: int, total: int, elapsed: float) -> None:
    check_interrupt()


def _start_jax(args) -> None:
    """Device count and jax.distributed: both must precede any JAX computation."""
    from ..parallel import set_host_device_count

    dist = (args.coordinator, args.num_processes, args.process_id)
    if any(v is not None for v in dist) and not all(v is not None for v in dist):
        raise CliError("--coordinator, --num-processes and --process-id go together")
    if args.process_id is not None and args.process_id >= args.num_processes:
        raise CliError(f"--process-id must be < --num-processes = {args.num_processes}, got {args.process_id}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # JAX already running (e.g. under main() in a test): keep its devices
        n_dev = set_host_device_count(args.devices)
    if args.devices is not None and n_dev is None:
        raise CliError("--devices: JAX's backend is already running in this process; set it before JAX starts")
    if args.coordinator is not None:
        import jax

        jax.distributed.initialize(
            coordinator_address=args.coordinator, num_processes=args.num_processes, process_id=args.process_id
        )


# options that define a sweep; --resume takes them from DIR/sweep.json
_RUN_OPTIONS = ("preset", "params", "controller", "config", "dist", "dist_preset", "n", "chunk", "seed", "out",
                "duration", "dt", "dtype", "format", "bins", "worst", "no_plot", "no_trajectories", "devices")  # fmt: skip
RUN_FILE = "sweep.json"


def _resume_args(args) -> None:
    """Fill ``args`` from the sweep stored in ``args.resume``; refuse run options given with it."""
    import argparse

    defaults = vars(add_parser(argparse.ArgumentParser().add_subparsers()).parse_args([]))
    given = [o for o in _RUN_OPTIONS if getattr(args, o) != defaults[o]]
    if given:
        raise CliError(f"--resume DIR continues the sweep stored in DIR with its own settings; drop "
                       f"--{given[0].replace('_', '-')}")  # fmt: skip
    f = Path(args.resume) / RUN_FILE
    try:
        stored = json.loads(f.read_text())
    except OSError:
        raise CliError(f"--resume: {args.resume!r} has no {RUN_FILE} (not a sweep folder)") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CliError(f"--resume: {str(f)!r} is not valid JSON ({e})") from None
    if not isinstance(stored, dict) or set(stored) != set(_RUN_OPTIONS):
        raise CliError(f"--resume: {str(f)!r} does not hold a sweep's settings")
    for k, v in stored.items():
        setattr(args, k, v)
    args.out = args.resume


def run(args) -> int:
    from ..distributions import dist_preset, dist_preset_text, load_dist

    if args.resume is not None:
        _resume_args(args)
    if args.print_dist:
        print(dist_preset_text(args.print_dist), end="")
        return 0
    if args.controller is None:
        raise CliError("--controller NAME is required (e.g. lqg, energy+lqg)")
    dist = None
    if args.dist is not None:
        dist = load_dist(args.dist)
    elif args.dist_preset is not None:
        dist = dist_preset(args.dist_preset)
    rec_path = recording_path(args)  # a bad --rerun is refused before the sweep runs
    import os

    cores = os.cpu_count() or 1
    if args.devices is not None and args.devices > cores:
        raise CliError(f"--devices must be <= {cores} (the CPU cores of this machine), got {args.devices}")
    if args.config is not None:
        from ._common import loop_config

        loop_config(args)  # a bad --config is refused before JAX starts
    _check_horizon(args)
    _start_jax(args)

    from ..io import OutputDir
    from ..sweep import run_sweep

    model = plant(args)
    cl = closed_loop(args, model)
    try:
        cl.rollout_config(args.duration, dt=args.dt)
    except ValueError as e:
        raise CliError(str(e)) from None
    guard = None
    if args.out is not None and (args.process_id or 0) == 0:
        resume = args.resume is not None
        guard = OutputDir(args.out, "sweep", what="--resume" if resume else "--out").claim(overwrite=args.overwrite,
                                                                                            resume=resume)  # fmt: skip
        if not resume:
            atomic_write_text(Path(args.out) / RUN_FILE, json.dumps({o: getattr(args, o) for o in _RUN_OPTIONS}))
    try:
        try:
            return _run(args, model, cl, dist, rec_path, run_sweep)
        except Exception:
            raise_if_interrupted()  # an error a Ctrl-C caused is the Ctrl-C (the finished chunks are kept)
            raise
    except KeyboardInterrupt:  # before the first chunk (compiling) or after the last (trajectories)
        hint = f"continue with: ripjax sweep --resume {args.out}" if args.out else "nothing was written (no --out)"
        print(f"\nripjax: interrupted; {hint}", file=sys.stderr)
        return 130
    finally:
        if guard is not None:
            guard.release()


MAX_STEPS = 2**31 - 1  # plant steps of one rollout (the scan's step counter is int32)
BYTES_PER_SAMPLE = 320  # a re-simulated best/median/worst trajectory, per kept controller sample


def _check_horizon(args) -> None:
    """Refuse, before any work, a horizon that one rollout cannot run or whose three
    re-simulated trajectories (best, median, worst) cannot be held in memory."""
    from ._common import fmt_bytes, memory_budget

    steps = args.duration / args.dt
    if steps > MAX_STEPS:
        raise CliError(f"--duration {args.duration} at --dt {args.dt} is {steps:.3g} RK4 steps; a rollout takes at most "
                       f"{MAX_STEPS} (--duration <= {MAX_STEPS * args.dt:.4g} s at this dt)")  # fmt: skip
    if args.no_trajectories or (args.out is None and args.rerun is None):
        return
    need, budget = 3 * steps * BYTES_PER_SAMPLE, memory_budget()
    if need > budget:
        fit = budget / (3 * BYTES_PER_SAMPLE) * args.dt
        raise CliError(f"--duration {args.duration} s: the best/median/worst trajectories would take {fmt_bytes(need)}, "
                       f"more than the {fmt_bytes(budget)} this run may use: use --duration <= {fit:.4g} s or "
                       f"--no-trajectories")  # fmt: skip


def _run(args, model, cl, dist, rec_path, run_sweep) -> int:
    job = None  # the sensitivity plot's child process: started now, so that it imports matplotlib meanwhile
    if args.out is not None and not args.no_plot and (args.process_id or 0) == 0:
        from ..sweep.plot import PlotJob

        job = PlotJob(None, Path(args.out, "sensitivity.png"))
    try:
        return _sweep_replay_write(args, model, cl, dist, rec_path, run_sweep, job)
    finally:
        if job is not None:
            job.cancel()  # after an error or Ctrl-C, or when there was nothing to plot; nothing to do once it finished


def _sweep_replay_write(args, model, cl, dist, rec_path, run_sweep, job) -> int:
    from ..sweep import SweepInterrupted

    if (_wants_npz(args) or rec_path is not None) and (args.process_id or 0) == 0:
        from ..sweep.replay import ROLES, prepare_replay

        # the best/median/worst replay's program compiles beside the sweep's (_replay_and_record)
        prepare_replay(cl, model, dist, len(ROLES), duration=args.duration, dt=args.dt, dtype=args.dtype)
    try:
        res = run_sweep(
            cl, model, dist, n=args.n, chunk=args.chunk, seed=args.seed, duration=args.duration, dt=args.dt,
            dtype=args.dtype, out=args.out, fmt=args.format, progress=_no_bar if args.no_progress else _Bar(),
            bins=args.bins, worst=args.worst, plot=False,  # drawn below, by a child process
            meta={"preset": preset_name(args), "params_file": args.params, "config_file": args.config,
                  "dist_file": args.dist, "dist_preset": args.dist_preset,
                  "started": time.strftime("%Y-%m-%dT%H:%M:%S")},
            resume=args.resume is not None,
        )  # fmt: skip
    except SweepInterrupted as e:
        where = (f"the summary of those is in {args.out}/summary.json; continue with: ripjax sweep --resume {args.out}"
                 if args.out else "nothing was written (no --out)")  # fmt: skip
        print(f"\nripjax: interrupted after {e.done} of {e.n} samples; {where}", file=sys.stderr)
        return 130
    except ValueError as e:
        raise CliError(str(e)) from None
    if res is None:  # not process 0
        return 0
    plot = job is not None and bool((res.get("sensitivity") or {}).get("ranking_by_mutual_information"))
    if plot:
        job.draw(Path(args.out, "summary.json"))  # drawn meanwhile: the replay
    _replay_and_record(args, res, cl, model, dist, rec_path)
    if plot:
        try:
            job.wait()
        except RuntimeError as e:
            raise CliError(str(e)) from None
        res.setdefault("files", {})["sensitivity_plot"] = "sensitivity.png"
    if args.out is not None:
        atomic_write_text(Path(args.out, "summary.json"), json.dumps(res, indent=1))
    if args.json:
        print(json.dumps(res))
        return 0
    _print_summary(res, args.out)
    return 0


def _wants_npz(args) -> bool:
    """Whether the best, median and worst trajectories are saved (``--out``, not ``--no-trajectories``)."""
    return args.out is not None and not args.no_trajectories


def _replay_and_record(args, res, cl, model, dist, rec_path) -> None:
    """The best, median and worst samples re-simulated with their trajectories: saved as
    ``.npz`` in ``--out`` and recorded for Rerun (``--rerun``)."""
    want_npz = _wants_npz(args)
    if want_npz or rec_path is not None:
        from ..sweep import save_best_median_worst

        reps = save_best_median_worst(res, cl, model, dist, args.out if want_npz else None)
        if want_npz:
            res.setdefault("files", {})["trajectories"] = [f"{r}.npz" for r in reps]
        if rec_path is not None:  # the best, median and worst samples, labelled with their rows
            from ..viz.recording import record_sweep

            if not reps:
                raise CliError("--rerun: no sample completed, so there is no best, median or worst rollout to record")
            picks = res.get("best_median_worst") or {}
            samples = {role: sweep_sample(rep["trajectory"], picks.get(role)) for role, rep in reps.items()}
            record_sweep(samples, rec_path, params=model, name=f"sweep {res['setup']['controller']}", spawn=args.spawn)
            res["recording"] = str(rec_path)


def _fmt(v, unit=""):
    return "never" if v is None else f"{v:.4g}{unit}"


def _print_summary(res: dict, out) -> None:
    lo, hi = res["success_wilson95"]
    rate = res["success_rate"]
    t = res["timing"]
    print(f"{res['setup']['controller']}: {res['n']} rollouts of {res['setup']['duration_s']} s, "
          f"{res['rejected']} rejected, {res['diverged']} diverged")  # fmt: skip
    for rule, k in res["rejected_by_rule"].items():
        print(f"  rejected: {k} x {rule}")
    print(f"success: {'-' if rate is None else f'{100 * rate:.2f} %'} of {res['accepted']} "
          f"(95 % Wilson [{100 * lo:.2f}, {100 * hi:.2f}] %)")  # fmt: skip
    qs = res["quantiles"]["success"]
    from ..closed_loop import parse_name

    sw, st = parse_name(res["setup"]["controller"])
    if sw is None or st is None:  # a lone stabilizer or swing-up has no swing-up time
        qs = {m: q for m, q in qs.items() if m != "swingup_time"}
    if res["success"]:
        print("quantiles over successful rollouts (5 / 50 / 95 %):")
        for m, q in qs.items():
            print(f"  {m:>14}: {_fmt(q['p5'])} / {_fmt(q['p50'])} / {_fmt(q['p95'])}")
    s = res["sensitivity"]
    if s["ranking_by_mutual_information"] and 0 < res["success"] < res["accepted"]:
        mi = s["mutual_information_bits"]
        print("sensitivity (mutual information with success): "
              + ", ".join(f"{v} {mi[v]:.3f} bit" for v in s["ranking_by_mutual_information"][:5]))  # fmt: skip
    print(f"time: {t['wall_s']:.1f} s wall ({t['compile_s']:.1f} s compile), {t['rollouts_per_s']:,.0f} rollouts/s "
          f"on {t['devices_per_process']} device(s) x {t['processes']} process(es)")  # fmt: skip
    if out:
        files = [res["files"]["samples"]] + [res["files"][k] for k in ("sensitivity_plot",) if k in res["files"]]
        files += res["files"].get("trajectories", [])
        print(f"written: {out}/summary.json, " + ", ".join(f"{out}/{f}" for f in files))
    if "recording" in res:
        rec = res["recording"]
        print(f"recording of the best, median and worst samples written to {rec} (open it with: rerun {rec})")
