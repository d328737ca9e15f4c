"""PPO on the identified ``qube2``: a swing-up + balance policy trained with domain randomization
over what the rig leaves uncertain, scored against energy+LQG on plants it was not trained on.

1. Train (:func:`ripjax.env.ppo.train_ppo`, the recipe of :mod:`ripjax.env.recipe`, the one
   ``ripjax train --algo ppo --task swingup --preset qube2`` runs): 5 ms policy sample, the
   rig's observation (2048-count encoder angles as cos/sin, velocities from the 15 Hz filtered
   difference), encoder noise, a 20 Hz low-pass on the voltage, the voltage-rate penalty,
   5 s episodes, 4096 training plants
   (half from the identified posterior, half from the ``qube2-units`` spread with its input
   delay up to 2 ms), seed 0. Learning curve and env steps per second of training.
2. Score: ``ripjax.sweep.run_sweep`` (what ``ripjax sweep`` runs) of the deterministic policy
   and of ``energy+lqg`` over the same 1000 plants of ``--dist-preset qube2-units``, sweep seed
   1 (its keys are not the training bank's), hanging starts, 5 s, both loops reading 2048-count
   encoders; success (inside 4 deg of upright over the last second, never diverged) with 95 %
   Wilson intervals. The voltage's total variation ``sum_k |V_{k+1} - V_k|`` of every
   sample, re-simulated bit for bit (:func:`ripjax.sweep.replay.replay_samples`): over the
   whole 5 s and over the last second (the balance) of the successful samples.
   Scoring runs in a child process with ripjax's XLA options (``--score-only``), as the
   tests' quick mode does: training runs with XLA's defaults, and the sweep's last bits
   depend on the compile options.

Usage::

    python experiments/rl_ppo_qube2.py                     # train + score (~12 min on 2 cores)
    python experiments/rl_ppo_qube2.py --score-only        # re-score the committed policy (1000 plants)
    python experiments/rl_ppo_qube2.py --quick --out /tmp/x   # re-score it on the first 64 plants, compare

Writes ``<out>/rl_ppo_qube2.{json,md}``, ``..._training.png`` and ``..._training.json`` (the training record the scoring child reads), the policy
``..._policy.npz`` and its loop configuration ``..._loop.toml`` (default ``docs/results``).
The quick mode re-scores the committed policy on the sweep's first 64 plants (TV: the first
16) and compares with the full run's ``check64``, computed by the same function.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

if __name__ == "__main__" and not {"--quick", "--score-only"} & set(sys.argv):
    # training: XLA's defaults (PPO's gradients, ripjax.cli.train); scoring runs in a process with ripjax's
    # options, as the tests' quick mode does (the sweep's last bits depend on the compile options)
    os.environ.setdefault("RIPJAX_XLA_FLAGS", "off")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

import ripjax  # noqa: E402
from _results import OTHER_PLATFORM_RTOL, add_quick_args, committed, out_dir, report, write_results  # noqa: E402
from ripjax.closed_loop import build  # noqa: E402
from ripjax.distributions import dist_preset  # noqa: E402
from ripjax.env import FurutaEnv, policy_closed_loop  # noqa: E402
from ripjax.env.policy import read_policy, save_policy  # noqa: E402
from ripjax.sweep import run_sweep, wilson  # noqa: E402
from ripjax.sweep.replay import replay_samples  # noqa: E402

NAME = "rl_ppo_qube2"
PRESET = "qube2"
DIST = "qube2-units"
SEED_SWEEP = 1
COUNTS = 2048.0
ROOT = Path(__file__).resolve().parents[1]
POLICY = ROOT / "docs" / "results" / f"{NAME}_policy.npz"
N_FULL, N_QUICK, N_TV_QUICK = 1000, 64, 16


def loops(policy_file: Path):
    """``{label: closed loop}`` of the policy and energy+LQG, both on 2048-count encoders."""
    params, cfg = read_policy(policy_file, np.float64)
    plant = ripjax.preset(PRESET)
    enc = {"noise_std": [0.0, 0.0], "counts_per_rev": COUNTS}
    return {"PPO policy": policy_closed_loop(params, cfg, counts_per_rev=COUNTS),
            "energy+lqg": build("energy+lqg", plant, {"sensor": enc}, preset_name=PRESET)}, cfg  # fmt: skip


def total_variation(loop, n_tv: int, dt: float) -> dict:
    """Voltage total variation [V] of the sweep's first ``n_tv`` samples (bitwise the sweep's
    rollouts): medians over every sample (5 s) and over the successful ones' last second."""
    plant = ripjax.preset(PRESET)
    reps = replay_samples(loop, plant, dist_preset(DIST), list(range(n_tv)), seed=SEED_SWEEP, duration=5.0, dt=dt)
    whole, last, ok = [], [], []
    for r in reps:
        tr, m = r["result"].trajectory, r["result"].metrics
        u, t = np.asarray(tr.u, np.float64), np.asarray(tr.t, np.float64)
        du = np.abs(np.diff(u))
        whole.append(float(du.sum()))
        last.append(float(du[t[1:] > 4.0].sum()))
        ok.append(bool(m.success))
    last_ok = [v for v, s in zip(last, ok) if s]
    return {"n": n_tv, "median_tv_5s_V": float(np.median(whole)),
            "median_tv_last_1s_success_V": float(np.median(last_ok)) if last_ok else None,
            "successes": int(sum(ok))}  # fmt: skip


def score(policy_file: Path, n: int, n_tv: int, labels=("PPO policy", "energy+lqg")) -> dict:
    """Sweep success (Wilson 95 %) and voltage TV of the loops ``labels`` on the sweep's first ``n`` plants."""
    ls, cfg = loops(policy_file)
    plant = ripjax.preset(PRESET)
    out = {}
    for label in labels:
        loop = ls[label]
        s = run_sweep(loop, plant, dist_preset(DIST), n=n, seed=SEED_SWEEP, duration=5.0, dt=cfg.dt, chunk=n, plot=False)
        k, acc = int(s["success"]), int(s["accepted"])
        lo, hi = wilson(k, acc)
        out[label] = {"success": k, "accepted": acc, "rate": k / acc, "wilson95": [lo, hi],
                      "tv": total_variation(loop, n_tv, cfg.dt)}  # fmt: skip
    return out


def train(seed: int, updates: int | None):
    from ripjax.env.ppo import train_ppo
    from ripjax.env.recipe import config_fields, default_dists, recipe_env_config, recipe_ppo_config, training_bank

    cfg = recipe_env_config("swingup")
    env = FurutaEnv(cfg)
    plant = ripjax.preset(PRESET)
    pc = recipe_ppo_config(seed=seed, **({} if updates is None else {"num_updates": updates}))
    dists = default_dists(PRESET)
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    bank = training_bank(env, plant, dists, n=4096, seed=seed)
    eval_bank = training_bank(env, plant, dists, n=64, seed=seed + 1_000_003)

    def progress(u, m):
        print(f"update {u:4d}  {m['env_steps'] / 1e6:6.1f} M steps  {m['elapsed_s']:5.0f} s  return {m['return']:8.1f}  "
              f"success {m['success']:.2f}  eval success {m['eval_success']:.2f}  eval TV {m['eval_tv']:.0f} V  "
              f"std {m['std']:.3f}", flush=True)  # fmt: skip

    tr = train_ppo(env, bank, pc, eval_bank=eval_bank, eval_episodes=64, progress_fn=progress)
    wall = time.perf_counter() - t0
    info = {"env_config": config_fields(cfg), "ppo": config_fields(pc), "dists": [Path(d).name for d in dists],
            "bank": 4096, "seed": seed, "load_avg_before": load0, "train_wall_s": tr.wall_s, "bank_and_train_wall_s": wall,
            "compile_s": tr.compile_s, "env_steps": tr.env_steps,
            "env_steps_per_s": tr.env_steps / tr.wall_s, "final_log_std": tr.log_std, "history": tr.history}  # fmt: skip
    return tr.params, cfg, info


def nominal(policy_file: Path, labels=("PPO policy", "energy+lqg")) -> dict:
    """Each loop on the nominal ``qube2`` from hanging (5 s, ``ripjax.rollout``, what ``ripjax simulate`` runs)."""
    import jax.numpy as jnp

    ls, cfg = loops(policy_file)
    plant = ripjax.preset(PRESET)
    out = {}
    for label in labels:
        loop = ls[label]
        rc = ripjax.RolloutConfig(duration=5.0, dt=cfg.dt, ctrl_every=int(round(loop.ctrl_dt / cfg.dt)))
        m = ripjax.rollout(plant, loop.controller, loop.gains, jnp.zeros(4), rc, sensor=loop.sensor).metrics
        out[label] = {"success": bool(m.success), "theta_max_deg": float(np.rad2deg(m.theta_max)),
                      "settling_time_s": float(m.t_last_out)}  # fmt: skip
    return out


def doc_table(res: dict) -> str:
    """The table of docs/rl.md (tests/test_train_ppo.py checks that the page holds it)."""
    pct = lambda v: f"{100 * v:.1f} %"  # noqa: E731
    s = res["sweep"]
    lines = [f"| {s['n']} plants, `qube2-units`, seed {SEED_SWEEP} | success | 95 % interval | median voltage TV, 5 s [V] | "
             "median voltage TV, last 1 s, successes [V] | nominal plant: success, max arm angle |",
             "|---|---|---|---|---|---|"]  # fmt: skip
    for label, r in s["loops"].items():
        tv, nm = r["tv"], res["nominal"][label]
        tl = "-" if tv["median_tv_last_1s_success_V"] is None else f"{tv['median_tv_last_1s_success_V']:.1f}"
        lines.append(f"| {label} | {pct(r['rate'])} ({r['success']}/{r['accepted']}) | [{pct(r['wilson95'][0])}, "
                     f"{pct(r['wilson95'][1])}] | {tv['median_tv_5s_V']:.1f} | {tl} | "
                     f"{'yes' if nm['success'] else 'no'}, {nm['theta_max_deg']:.0f}° |")  # fmt: skip
    return "\n".join(lines)


def doc_training(res: dict) -> str:
    """The training sentence of docs/rl.md."""
    t = res["training"]
    return (f"Training took {t['train_wall_s']:.0f} s wall ({t['compile_s']:.0f} s of it compiling the first chunk) for "
            f"{t['env_steps'] / 1e6:.1f} M env steps, {t['env_steps_per_s'] / 1e3:.0f} k env steps/s, on the 2 CPU cores "
            f"shared with other jobs (load average {t['load_avg_before'][0]:.1f} before it).")  # fmt: skip


def render(res: dict) -> str:
    t = res.get("training")
    lines = ["# PPO on the identified qube2 vs energy+LQG", "",
             "Generated by `experiments/rl_ppo_qube2.py`. " + (doc_training(res) if t else ""),
             f"Training plants: {', '.join(t['dists'])} (seed {t['seed']}); PPO {t['ppo']['num_updates']} updates of "
             f"{t['ppo']['num_envs']} envs x {t['ppo']['num_steps']} samples." if t else "", "",
             doc_table(res), "",
             f"TV over all {res['sweep']['loops']['PPO policy']['tv']['n']} samples of the sweep (re-simulated bit for bit). "
             f"Quick check (`--quick`): the first {N_QUICK} plants: " +
             ", ".join(f"{lab} {r['success']}/{r['accepted']}" for lab, r in res["check64"].items()) + "."]  # fmt: skip
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = add_quick_args(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    ap.add_argument("--score-only", action="store_true", help="re-score the committed policy (no training)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--updates", type=int, default=None)
    a = ap.parse_args(argv)
    out = out_dir(a)
    if a.quick:
        fresh = {"check64": score(POLICY, N_QUICK, N_TV_QUICK, labels=("PPO policy",)),
                 "nominal": nominal(POLICY, labels=("PPO policy",))}
        write_results(f"{NAME}_quick", fresh, render_quick(fresh), out)
        saved = committed(NAME)
        saved = {"check64": {"PPO policy": saved["check64"]["PPO policy"]}, "nominal": saved["nominal"],
                 "platform": saved.get("platform")}
        return report(NAME, fresh, saved, other_platform_rtol=OTHER_PLATFORM_RTOL)
    load0, t_all = os.getloadavg(), time.perf_counter()
    res = {}
    if a.score_only:  # the policy of --out's training (written by the full run), else the committed one
        fresh_train = out / f"{NAME}_training.json"
        if fresh_train.is_file():
            policy_file, res["training"] = out / f"{NAME}_policy.npz", json.loads(fresh_train.read_text())
        else:
            old = committed(NAME)
            policy_file, res["training"] = POLICY, old["training"]
            res["training"].setdefault("load_avg_before", old.get("load_avg_before"))  # committed before it was kept there
    else:
        params, cfg, info = train(a.seed, a.updates)
        policy_file = out / f"{NAME}_policy.npz"
        save_policy(policy_file, params, cfg)
        rel = policy_file.resolve().relative_to(ROOT).as_posix() if policy_file.resolve().is_relative_to(ROOT) else str(policy_file)
        (out / f"{NAME}_loop.toml").write_text(
            f'# ripjax simulate --config {rel.replace("_policy.npz", "_loop.toml")} (from the repository root);\n'
            f"# ripjax sweep --config ... --controller policy --dist-preset {DIST} --n 1000 --seed {SEED_SWEEP}; ripjax export ... --controller policy\n"
            f"[run]\ncontroller = \"policy\"\npreset = \"{PRESET}\"\n\n"
            f"[timing]\nctrl_dt = {cfg.ctrl_dt!r}\n\n[policy]\nfile = \"{rel}\"\n\n"
            f"[sensor]\ncounts_per_rev = {COUNTS!r}\nnoise_std = [0.0, 0.0]\n")  # fmt: skip
        (out / f"{NAME}_training.json").write_text(json.dumps(info))
        _plot(out / f"{NAME}_training.png", info)
        env = {k: v for k, v in os.environ.items() if k != "RIPJAX_XLA_FLAGS"}
        env["XLA_FLAGS"] = " ".join(f for f in env.get("XLA_FLAGS", "").split() if not f.startswith(("--xla_cpu_", "--xla_backend")))
        return subprocess.run([sys.executable, __file__, "--score-only", "--out", str(out)], env=env).returncode
    res["sweep"] = {"n": N_FULL, "dist": DIST, "seed": SEED_SWEEP, "loops": score(policy_file, N_FULL, N_FULL)}
    res["check64"] = score(policy_file, N_QUICK, N_TV_QUICK)
    res["nominal"] = nominal(policy_file)
    res |= {"wall_s": time.perf_counter() - t_all, "load_avg_before": load0, "load_avg_after": os.getloadavg()}
    write_results(NAME, res, render(res), out)
    return 0


def render_quick(fresh: dict) -> str:
    r = fresh["check64"]["PPO policy"]
    return (f"# {NAME} --quick: the committed policy on the first {N_QUICK} plants\n\n"
            f"success {r['success']}/{r['accepted']}; median TV (first {r['tv']['n']}) {r['tv']['median_tv_5s_V']:.1f} V\n")


def _plot(path: Path, info: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = info["history"]
    steps = np.arange(1, len(h["return"]) + 1) * info["ppo"]["num_envs"] * info["ppo"]["num_steps"] / 1e6
    fig, ax = plt.subplots(figsize=(6.5, 3.4))
    ax.plot(steps, h["return"], label="episode return (training, stochastic)", lw=0.8)
    ax.set_xlabel("env steps [M]")
    ax.set_ylabel("episode return")
    ax2 = ax.twinx()
    es = np.asarray(h["eval_update"]) * info["ppo"]["num_envs"] * info["ppo"]["num_steps"] / 1e6
    ax2.plot(es, h["eval_success"], "C1.-", label="success, deterministic, 64 held-out plants")
    ax2.set_ylim(-0.02, 1.02)
    ax2.set_ylabel("success")
    ax.legend(loc="upper left", fontsize=7)
    ax2.legend(loc="lower right", fontsize=7)
    ax.set_title(f"PPO on qube2 (domain-randomized): {info['train_wall_s']:.0f} s, "
                 f"{info['env_steps_per_s'] / 1e3:.0f} k env steps/s", fontsize=9)  # fmt: skip
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
