"""``ripjax train``: train a policy on the JAX env (PPO or the evolution strategy) and write
it as a loop that ``ripjax simulate``, ``sweep`` and ``export`` run.

::

    ripjax train --algo ppo|es --task swingup|balance [--preset P | --params FILE] [--dist F ...] --out DIR

``--out DIR`` (a new or empty folder; ``--overwrite`` replaces a finished run) gets
``policy.npz`` (:func:`ripjax.env.policy.save_policy`), ``loop.toml`` (the loop
configuration: ``ripjax simulate --config DIR/loop.toml``, ``ripjax sweep --config ... --controller policy``,
``ripjax export DIR/loop.toml --controller policy``), ``curve.json`` and ``curve.png`` (the
learning curve), ``policy.rrd`` (a Rerun recording of the trained policy on the nominal plant,
from its task's start) and ``result.json`` (settings, timings, env steps per second). Every
file is written atomically after training: Ctrl-C leaves none half-written. One progress
line per chunk of updates (generations) on stderr. The recipe (env, distributions, PPO's
settings): :mod:`ripjax.env.recipe`, ``docs/rl.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from ._common import CliError, add_plant_args, check_interrupt, int_at_least, plant, positive_float, preset_name

ALGOS = ("ppo", "es")


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``train`` subcommand to ``ripjax``'s subparsers."""
    p = subparsers.add_parser("train", help="train a policy (PPO or ES) on the JAX env; write it as a loop")
    p.add_argument("--algo", choices=ALGOS, default="ppo", help="ppo (default) or es (evolution strategy)")
    p.add_argument("--task", choices=("swingup", "balance"), default="swingup")
    add_plant_args(p)
    p.add_argument("--dist", action="append", default=None, metavar="F",
                   help="training distribution (a preset name or a TOML file; repeat to mix; default: for qube2 its "
                        "posterior and qube2-units, otherwise the nominal plant); 'none': the nominal plant")  # fmt: skip
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (new or empty; see --overwrite)")
    p.add_argument("--overwrite", action="store_true", help="replace the files of a run already in --out")
    p.add_argument("--seed", type=int_at_least("--seed", 0), default=0, metavar="N")
    p.add_argument("--updates", type=int_at_least("--updates", 1), default=None, metavar="N",
                   help="PPO updates (default 2000) or ES generations (default 300)")  # fmt: skip
    p.add_argument("--envs", type=int_at_least("--envs", 1), default=None, metavar="N",
                   help="PPO: parallel envs (default 512); ES: population (default 128)")  # fmt: skip
    p.add_argument("--steps", type=int_at_least("--steps", 1), default=None, metavar="N",
                   help="PPO: samples per env and update (default 64)")  # fmt: skip
    p.add_argument("--chunk", type=int_at_least("--chunk", 1), default=None, metavar="N",
                   help="updates (generations) per jitted call: one progress line each (default: PPO 50, ES 20)")  # fmt: skip
    p.add_argument("--bank", type=int_at_least("--bank", 1), default=4096, metavar="N",
                   help="training plants drawn (default 4096)")  # fmt: skip
    p.add_argument("--duration", type=positive_float("--duration"), default=None, metavar="S",
                   help="episode length [s] (default 5 for swingup, 2 for balance)")  # fmt: skip
    p.add_argument("--eval", type=int_at_least("--eval", 0), default=64, metavar="N",
                   help="PPO: held-out plants of the deterministic evaluation after every chunk (default 64; 0: none)")
    p.add_argument("--no-recording", action="store_true", help="do not write policy.rrd")
    p.add_argument("--no-progress", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=run)
    return p


def _xla_defaults() -> None:
    """PPO's minibatch gradients are matrix products inside ``while`` loops, which ripjax's
    one-kernel loop option (:mod:`ripjax.xla_flags`) compiles without the fast matrix
    kernels (measured: 30 to 100 times slower training); where JAX has not started yet,
    this process runs with XLA's defaults."""
    from .. import xla_flags

    if not xla_flags.backend_started():
        flags = xla_flags.without_loop_kernels(os.environ.get("XLA_FLAGS", ""))
        if flags:
            os.environ["XLA_FLAGS"] = flags
        else:
            os.environ.pop("XLA_FLAGS", None)


def _loop_toml(policy_file: str, ctrl_dt: float, preset: str | None, counts: float) -> str:
    run = f'[run]\ncontroller = "policy"\n' + (f'preset = "{preset}"\n' if preset else "")
    return (f"# the trained policy as a closed loop: ripjax simulate --config THIS,\n"
            f"# ripjax sweep --config THIS --controller policy --dist-preset ..., ripjax export THIS --controller policy ...\n{run}\n[timing]\nctrl_dt = {ctrl_dt!r}\n\n"
            f'[policy]\nfile = "{policy_file}"   # relative to the working directory\n\n'
            f"[sensor]\ncounts_per_rev = {counts!r}   # the encoders it was trained with\nnoise_std = [0.0, 0.0]\n")  # fmt: skip


def run(args) -> int:
    _xla_defaults()
    import jax.numpy as jnp
    import numpy as np

    from ..closed_loop import ConfigError
    from ..distributions import DistributionError
    from ..io import OutputDir, atomic_savez, atomic_write_bytes, atomic_write_text
    from ..params import ParamsError

    try:
        p = plant(args)
    except (ParamsError, OSError, ValueError) as e:
        raise CliError(str(e)) from None
    pname = preset_name(args)
    from ..env import FurutaEnv
    from ..env.recipe import config_fields, default_dists, recipe_env_config, recipe_ppo_config, training_bank

    overrides = {}
    if args.duration is not None:
        overrides["max_steps"] = max(1, int(round(args.duration / 0.005)))
    cfg = recipe_env_config(args.task, **overrides)
    env = FurutaEnv(cfg)
    dists = default_dists(pname) if args.dist is None else [d for d in args.dist if d != "none"]
    for d in dists:
        if not (d in ("thesis", "qube2-tolerances", "qube2-units") or Path(d).is_file()):
            raise CliError(f"--dist: {d!r} is neither a distribution preset (thesis, qube2-tolerances, qube2-units) nor a file")
    out = Path(args.out)
    guard = OutputDir(out, "train")
    with guard.claim(overwrite=args.overwrite):
        try:
            bank = training_bank(env, p, dists, n=args.bank, seed=args.seed)
        except (DistributionError, ConfigError, ParamsError, ValueError) as e:
            raise CliError(f"--dist: {e}") from None
        t_start = time.perf_counter()

        def say(line):
            check_interrupt()
            if not args.no_progress:
                print(line, file=sys.stderr, flush=True)

        if args.algo == "ppo":
            from ..env.ppo import train_ppo

            pc = recipe_ppo_config(seed=args.seed, **{k: v for k, v in (("num_updates", args.updates),
                                   ("num_envs", args.envs), ("num_steps", args.steps), ("chunk", args.chunk)) if v is not None})  # fmt: skip
            if (pc.num_envs * pc.num_steps) % pc.minibatches:
                raise CliError(f"--envs x --steps must be a multiple of {pc.minibatches} (the minibatches)")

            def progress(u, m):
                say(f"update {u:5d}/{pc.num_updates}  {m['env_steps'] / 1e6:7.1f} M steps  {m['elapsed_s']:6.0f} s  "
                    f"episode return {m['return']:8.2f}  success {m['success']:.2f}  eval success "
                    f"{m.get('eval_success', float('nan')):.2f}  std {m['std']:.3f}")  # fmt: skip

            eval_bank = training_bank(env, p, dists, n=args.eval, seed=args.seed + 1_000_003) if args.eval else None
            tr = train_ppo(env, bank, pc, eval_bank=eval_bank, eval_episodes=args.eval, progress_fn=progress)
            pol, hist, wall, compile_s, steps = tr.params, tr.history, tr.wall_s, tr.compile_s, tr.env_steps
            settings = config_fields(pc)
            x_key, curves = "update", {"episode return (training)": hist["return"]}
        else:
            from ..env.train import train_es

            gens = args.updates or 300
            pop = args.envs or 128
            if pop % 2:
                raise CliError(f"--envs (the ES population) must be even, got {pop}")
            from ..env.randomize import randomizer

            spec = randomizer(dists[0], p) if dists else None
            base = env.default_params(plant=p)

            def progress(g, m):
                say(f"generation {g:5d}/{gens}  {time.perf_counter() - t_start:6.0f} s  mean fitness "
                    f"{m['mean_fitness']:8.1f}  success {m['mean_success']:.2f}")  # fmt: skip

            tr = train_es(env, base, generations=gens, popsize=pop, episodes=2, hidden=(16, 16), lr=0.03,
                          seed=args.seed, randomize=spec, chunk=args.chunk or 20, progress_fn=progress)  # fmt: skip
            pol, hist, wall, compile_s, steps = tr.params, tr.history, tr.wall_s, tr.compile_s, tr.env_steps
            settings = {"generations": gens, "popsize": pop, "episodes": 2, "hidden": [16, 16], "lr": 0.03,
                        "seed": args.seed, "dist": dists[:1]}  # fmt: skip
            x_key, curves = "generation", {"fitness of the ES mean": hist["mean_fitness"]}

        # ---- every file after training, each atomically
        import io

        from ..env.policy import save_policy

        buf = io.BytesIO()
        save_policy(buf, pol, cfg)
        atomic_write_bytes(out / "policy.npz", buf.getvalue())
        counts = float(np.asarray(bank.sensor.counts_per_rev)[0])
        atomic_write_text(out / "loop.toml", _loop_toml((out / "policy.npz").as_posix(), cfg.ctrl_dt, pname, counts))
        atomic_write_text(out / "curve.json", json.dumps({"x": x_key, "history": hist}, default=float))
        _curve_png(out / "curve.png", hist, x_key, curves, f"{args.algo.upper()} on {pname or 'the given plant'}, "
                   f"task {args.task}: {wall:.0f} s")  # fmt: skip
        rec = None
        if not args.no_recording:
            rec = _recording(out, pol, cfg, p, counts)
        res = {"algo": args.algo, "task": args.task, "preset": pname, "dists": dists, "seed": args.seed,
               "env_config": dataclasses_asdict(cfg), "settings": settings, "wall_s": wall, "compile_s": compile_s,
               "env_steps": steps, "env_steps_per_s": steps / max(wall, 1e-9), "bank": args.bank,
               "load_avg": os.getloadavg(), "files": ["policy.npz", "loop.toml", "curve.json", "curve.png"] +
               (["policy.rrd"] if rec else []) + ["result.json"], "nominal": rec}  # fmt: skip
        atomic_write_text(out / "result.json", json.dumps(res, indent=1, default=float))
    del jnp, atomic_savez
    print(f"trained {args.algo} ({args.task}, {pname or 'the given plant'}): {steps / 1e6:.1f} M env steps in {wall:.0f} s "
          f"({steps / max(wall, 1e-9) / 1e3:.0f} k steps/s, compile {compile_s:.0f} s)")  # fmt: skip
    if rec:
        print(f"nominal plant from the task's start: success {rec['success']}")
    print(f"replay: ripjax simulate --config {out}/loop.toml")
    print(f"results in {out}/result.json")
    return 0


def dataclasses_asdict(cfg) -> dict:
    import dataclasses

    return dataclasses.asdict(cfg)


def _curve_png(path: Path, hist: dict, x_key: str, curves: dict, title: str) -> None:
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from ..io import atomic_write_bytes

    fig, ax = plt.subplots(figsize=(6, 3.2))
    for label, ys in curves.items():
        ax.plot(np.arange(1, len(ys) + 1), ys, label=label)
    ax.set_xlabel(x_key)
    ax.set_ylabel("episode return")
    if "eval_success" in hist:
        ax2 = ax.twinx()
        ax2.plot(hist["eval_update"], hist["eval_success"], "C1.-", label="success (deterministic, 64 plants)")
        ax2.set_ylim(-0.02, 1.02)
        ax2.set_ylabel("success")
        ax2.legend(loc="lower right", fontsize=8)
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def _recording(out: Path, pol, cfg, p, counts: float) -> dict:
    """Simulate the trained policy on the nominal plant (5 s from its task's start) and
    record it (``policy.rrd``, written beside and renamed into place)."""
    import jax.numpy as jnp
    import numpy as np

    from ..engine import RolloutConfig, rollout
    from ..env.core import THESIS_TILT
    from ..env.policy import policy_closed_loop
    from ..viz import record_trajectory

    loop = policy_closed_loop(pol, cfg, counts_per_rev=counts)
    x0 = jnp.zeros(4) if cfg.task == "swingup" else jnp.array([0.0, 0.0, np.pi + THESIS_TILT, 0.0])
    rc = RolloutConfig(duration=5.0, dt=cfg.dt, ctrl_every=cfg.ctrl_every, save_every=1)
    res = rollout(p, loop.controller, loop.gains, x0, rc, sensor=loop.sensor)
    tmp = out / ".policy.part.rrd"
    record_trajectory(tmp, res, p, name="trained policy")
    os.replace(tmp, out / "policy.rrd")
    m = res.metrics
    return {"success": bool(m.success), "theta_max_deg": float(np.rad2deg(m.theta_max)),
            "u_energy_V2s": float(m.u_energy), "settling_time_s": float(m.t_last_out)}  # fmt: skip
