"""A controller leaderboard: every swing-up ripjax has, on each preset, against the physical
limit and on the robustness axes one at a time.

Rows: the committed loops (``ripjax simulate --print-config NAME`` settings; no per-axis
tuning): ``energy+lqg``, ``energy+l1-lqg``, ``pd+lqg``, ``ebpd+lqg``, ``ebpd+l1-lqg``, ``mpc``
and the learned policies whose files are committed (:data:`POLICIES`; a row is left out, and
said so, where its loop does not exist in this checkout).

Nominal columns, one rollout on the preset from 0.05 rad off hanging, 5 s, plant step 1 ms:
the swing-up time (the loop's hand-over: the stabilizer engaged for 1 s,
:class:`ripjax.engine.Metrics`), the time the pendulum is upright for good (inside the 4
degree band from then on) and its ratio to the minimum time of
``docs/results/trajopt_min_time.json`` (the least time a voltage within the limit brings the
pendulum upright at rest), the voltage energy
``int V^2 dt`` [V^2 s], ``max |V|`` [V], and the voltage's total variation
``sum |V_k - V_(k-1)|`` over the controller samples [V] (smoothness: chatter scores high).

Robustness columns: the success rate (swing-up and in the band over the last second, the
sweeps' criterion) of ``N`` sampled cases per axis, with its Wilson 95 % interval, one axis
at a time (the start ``alpha ~ U(-0.1, 0.1)`` rad everywhere):

- ``posterior``: the plant drawn from the identified preset's own posterior
  (``docs/results/identify_units_qube2_posterior.toml``; ``qube2`` only);
- ``model``: the plant drawn from the unit-to-unit spread of two real QUBE-Servo 2 units
  (``--dist-preset qube2-units``) on ``qube2``; on ``rotpen`` (no identified posterior) the
  masses and lengths within +-10 % and the dampings within +-20 %;
- ``noise``: encoder noise of 3 mrad std on both angles (about 1 count of 2048);
- ``delay``: an input delay of one 2 ms sample;
- ``torque``: a torque pulse on the hinge of up to 25 % of the pendulum's gravity torque
  ``m_p g l_1`` (uniform in sign and size) for 100 ms, at a time uniform in 2-3 s;
- ``vmax``: the amplifier limited to 70 % of the preset's ``V_max``.

Outputs: ``docs/results/leaderboard.{json,md}`` and ``leaderboard.png``.
Run: ``python experiments/leaderboard.py`` (N = 200; ``--resume`` reuses the committed rows
of the same settings and computes only the missing ones, e.g. a new controller's); ``--quick`` (qube2, energy+lqg and
ebpd+lqg, N = 16, two axes) recomputes a part of the full run exactly and is what the test
suite runs; ``--from-json`` rewrites the markdown and the figure from the committed JSON.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import ripjax  # noqa: E402
from ripjax.closed_loop import build  # noqa: E402
from ripjax.distributions import dist_preset, parse_dist  # noqa: E402
from ripjax.sweep.runner import run_sweep  # noqa: E402
from _results import OUT, committed, committed_run, differences, out_dir, write_results  # noqa: E402

PRESETS = ("qube2", "rotpen")
LOOPS = ("energy+lqg", "energy+l1-lqg", "pd+lqg", "ebpd+lqg", "ebpd+l1-lqg", "mpc")
# learned policies: (row label, preset, committed file)
POLICIES = (("policy (ES)", "qube2", "docs/results/rl_es_swingup_qube2_policy.npz"),
            ("policy (ES)", "rotpen", "docs/results/rl_es_swingup_policy.npz"),
            ("policy (PPO)", "qube2", "docs/results/rl_ppo_qube2_policy.npz"))  # fmt: skip
AXES = ("posterior", "model", "noise", "delay", "torque", "vmax")
POSTERIOR = ROOT / "docs" / "results" / "identify_units_qube2_posterior.toml"  # qube2's own fit's posterior
N, N_QUICK = 200, 16
QUICK = dict(presets=("qube2",), loops=("energy+lqg", "ebpd+lqg"), axes=("noise", "vmax"), n=N_QUICK, policies=False)
DURATION, DT, SEED = 5.0, 1e-3, 0
X0 = (0.0, 0.0, 0.05, 0.0)
ROTPEN_MODEL = """\
[plant]
m_p = { dist = "relative", pct = 10 }
l_p = { dist = "relative", pct = 10 }
m_a = { dist = "relative", pct = 10 }
l_a = { dist = "relative", pct = 10 }
b_p = { dist = "relative", pct = 20 }
b_a = { dist = "relative", pct = 20 }
"""


def axis_dist(axis: str, preset: str, p):
    """The distribution of one robustness axis (module docstring) around plant ``p``."""
    import tomllib

    start = '\n[x0]\nalpha = { dist = "uniform", low = -0.1, high = 0.1 }\n'
    if axis == "posterior":  # the identified preset's posterior: qube2 only
        return parse_dist(tomllib.loads(POSTERIOR.read_text() + start)) if preset == "qube2" else None
    if axis == "model":
        return dist_preset("qube2-units") if preset == "qube2" else parse_dist(tomllib.loads(ROTPEN_MODEL + start))
    text = {
        "noise": "[sensor]\nnoise_theta = 3e-3\nnoise_alpha = 3e-3\n",
        "delay": "[plant]\ndelay = 2e-3\n",
        "torque": (f"[disturbance]\namplitude = {{ dist = \"uniform\", low = {-0.25 * p.m_p * p.g * p.l_1:.6g}, "
                   f"high = {0.25 * p.m_p * p.g * p.l_1:.6g} }}\nstart = {{ dist = \"uniform\", low = 2.0, high = 3.0 }}\n"
                   "width = 0.1\n"),
        "vmax": f"[plant]\nV_max = {0.7 * float(p.V_max):.6g}\n",
    }[axis]
    return parse_dist(tomllib.loads(text + start))


def rows_for(preset: str, loops, policies: bool) -> list[tuple[str, str, dict | None]]:
    """``(label, loop name, config)`` of every row: the loops, and the policies whose files exist."""
    out = [(name, name, None) for name in loops]
    for label, pr, f in POLICIES if policies else ():
        if pr == preset and (ROOT / f).is_file():
            out.append((label, "policy", {"policy": {"file": str(ROOT / f)}}))
    return out


def nominal(loop, p) -> dict:
    """One rollout's swing-up time and voltage figures (module docstring)."""
    cfg = loop.rollout_config(DURATION, dt=DT, save_every=int(round(loop.ctrl_dt / DT)))  # every controller sample
    res = ripjax.rollout(p, loop.controller, loop.gains, jnp.asarray(X0), cfg, sensor=loop.sensor)
    m = res.metrics
    u = np.asarray(res.trajectory.u, np.float64)
    t_up = float(m.swingup_time)
    settled = float(m.t_last_out) if bool(m.success) else None  # into the 4 degree band for good
    return dict(success=bool(m.success), swingup_time=t_up if math.isfinite(t_up) else None, settled_time=settled,
                u_energy=float(m.u_energy), u_max=float(m.u_max), u_tv=float(np.sum(np.abs(np.diff(u)))))  # fmt: skip


def run(*, presets=PRESETS, loops=LOOPS, axes=AXES, n: int = N, policies: bool = True, keep: dict | None = None) -> dict:
    """The leaderboard (module docstring). ``keep``: an earlier run whose rows are reused where
    its settings are these (a row's numbers depend on its loop and these settings only), so
    that a new controller's row does not recompute the others."""
    t_min = {k: v["T"] for k, v in committed("trajopt_min_time")["presets"].items()}
    out: dict = {"n": n, "duration": DURATION, "dt": DT, "seed": SEED, "axes": list(axes), "presets": {}, "left_out": []}
    same = keep is not None and all(keep.get(k) == out[k] for k in ("n", "duration", "dt", "seed"))
    kept = {(pr, x["label"]): x for pr, v in (keep or {}).get("presets", {}).items() for x in v["rows"]} if same else {}
    for preset in presets:
        p = ripjax.preset(preset)
        rows = []
        for label, name, cfg in rows_for(preset, loops, policies):
            t0 = time.perf_counter()
            try:
                loop = build(name, p, cfg, preset_name=preset)
            except Exception as e:  # a loop this preset cannot build is left out, and said so
                out["left_out"].append(f"{preset} {label}: {e}")
                continue
            row = dict(label=label, loop=name, ctrl_dt=loop.ctrl_dt, nominal=nominal(loop, p), axes={})
            st = row["nominal"]["settled_time"]
            row["nominal"]["ratio_to_min_time"] = st / t_min[preset] if st is not None else None
            if (preset, label) in kept:  # its sweeps (the costly part) from the earlier run
                row["axes"] = kept[(preset, label)]["axes"]
                print(f"{preset} {label}: sweeps kept from the earlier run", flush=True)
            row["axes"] = {a: v for a, v in row["axes"].items() if a in axes}
            for axis in (a for a in axes if a not in row["axes"]):
                dist = axis_dist(axis, preset, p)
                if dist is None:  # not defined on this preset
                    row["axes"][axis] = None
                    continue
                s = run_sweep(loop, p, dist, n=n, seed=SEED, duration=DURATION, dt=DT, plot=False)
                row["axes"][axis] = dict(success=s["success"], accepted=s["accepted"], rate=s["success_rate"],
                                         wilson95=list(s["success_wilson95"]), diverged=s["diverged"])  # fmt: skip
            row["wall_s"] = time.perf_counter() - t0
            su = row["nominal"]["swingup_time"]
            print(f"{preset} {label}: swing-up {su} s, settled {st} s, " + ", ".join(
                f"{a} {row['axes'][a]['rate']:.0%}" for a in axes if row["axes"][a]) + f" ({row['wall_s']:.0f} s)", flush=True)
            rows.append(row)
        out["presets"][preset] = dict(min_time=t_min[preset], rows=rows)
    return out


def _pct(a: dict | None) -> str:
    if a is None:
        return "—"
    lo, hi = a["wilson95"]
    return f"{a['rate']:.0%} [{lo:.0%}, {hi:.0%}]"


def table(r: dict) -> str:
    axes = r["axes"]
    lines = ["# Controller leaderboard (`experiments/leaderboard.py`)", "",
             "Every swing-up loop with its committed settings (no per-axis tuning), on each preset. Nominal: one "
             f"rollout from 0.05 rad off hanging, {r['duration']:g} s: the swing-up time (the loop's own hand-over: "
             "the stabilizer, or the policy's or MPC's balance mode, engaged for 1 s: it can come before the "
             "pendulum is upright), the time it is upright for good (inside 4° of upright from then on) and its "
             "ratio to the minimum time to upright at rest of `ripjax trajopt` (`results/trajopt_min_time.md`; the "
             "band is entered before the pendulum is at rest, so a ratio a little under 1 is not a contradiction), "
             "the voltage energy ∫V² dt, max |V| and the voltage's total variation Σ|ΔV| (smoothness). The PD and "
             "EBPD swing-ups run with their defaults (the thesis's gains), which do not swing these presets up; "
             "their tuned variants (`ripjax tune`) are not rows here. Robustness: the success rate of "
             f"{r['n']} cases per axis, one axis at a time, with Wilson 95 % intervals (the axes: "
             "`experiments/leaderboard.py`'s docstring).", ""]
    for preset, pr in r["presets"].items():
        lines += [f"## `{preset}` (minimum swing-up time {pr['min_time']:.3f} s)", "",
                  "| controller | swing-up [s] | upright [s] | × min time | ∫V² dt [V² s] | max \\|V\\| [V] | "
                  "Σ\\|ΔV\\| [V] | " + " | ".join(axes) + " |", "|---|" + "---|" * (6 + len(axes))]
        for x in pr["rows"]:
            nm = x["nominal"]
            su = f"{nm['swingup_time']:.3f}" if nm["swingup_time"] is not None else "none"
            up = f"{nm['settled_time']:.3f}" if nm["settled_time"] is not None else "none"
            ratio = f"{nm['ratio_to_min_time']:.2f}" if nm["ratio_to_min_time"] is not None else "—"
            lines.append(f"| {x['label']} | {su} | {up} | {ratio} | {nm['u_energy']:.1f} | {nm['u_max']:.2f} | {nm['u_tv']:.1f} | "
                         + " | ".join(_pct(x["axes"][a]) for a in axes) + " |")
        lines.append("")
    if r["left_out"]:
        lines += ["Left out (the loop could not be built):", ""] + [f"- {s}" for s in r["left_out"]] + [""]
    lines += ["![leaderboard](leaderboard.png)", ""]
    return "\n".join(lines)


def figure(r: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    axes = r["axes"]
    fig, axs = plt.subplots(1, len(r["presets"]), figsize=(6.5 * len(r["presets"]), 4.2), squeeze=False)
    for ax, (preset, pr) in zip(axs[0], r["presets"].items()):
        w = 0.8 / max(len(pr["rows"]), 1)
        for i, x in enumerate(pr["rows"]):
            ax_ = [x["axes"][a] or {"rate": np.nan, "wilson95": [np.nan, np.nan]} for a in axes]
            rate = np.array([a["rate"] for a in ax_])
            lo = rate - np.array([a["wilson95"][0] for a in ax_])
            hi = np.array([a["wilson95"][1] for a in ax_]) - rate
            ax.bar(np.arange(len(axes)) + i * w, rate, w, yerr=[lo, hi], capsize=2, label=x["label"])
        ax.set_xticks(np.arange(len(axes)) + 0.4 - w / 2, axes)
        ax.set_ylim(0, 1.05)
        ax.set_ylabel("success rate")
        ax.set_title(f"{preset}: {r['n']} cases per axis")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="qube2, 2 loops, 2 axes, 16 cases: checked against the committed run")
    ap.add_argument("--from-json", action="store_true", help="rewrite the markdown and the figure from the committed JSON")
    ap.add_argument("--out", type=Path, default=None, help="output folder (default: docs/results; --quick: required)")
    ap.add_argument("--resume", action="store_true",
                    help="reuse the rows of the committed run (same settings) and compute the missing ones")
    args = ap.parse_args(argv)
    if args.from_json:
        r = committed_run("leaderboard")
        out = args.out or OUT
        write_results("leaderboard", r, table(r), out)
        figure(r, out / "leaderboard.png")
        return 0
    if args.quick:
        out = out_dir(args)
        r = run(**QUICK)
        write_results("leaderboard_quick", r, table(r), out)
        return check_quick(r)
    r = run(keep=committed_run("leaderboard") if args.resume and (OUT / "leaderboard.json").is_file() else None)
    out = args.out or OUT
    write_results("leaderboard", r, table(r), out)
    figure(r, out / "leaderboard.png")
    return 0


def check_quick(r: dict) -> int:
    """The quick run against the committed full run: the same rows' nominal figures exactly
    (to 1e-9), and success counts of the first ``N_QUICK`` cases: the full run's first 16
    samples are the quick run's (the same seed and indices), but the committed numbers are
    of all ``N``, so the counts are checked for consistency, not equality."""
    full = committed("leaderboard")["presets"]
    bad = []
    for preset, pr in r["presets"].items():
        ref = {x["label"]: x for x in full[preset]["rows"]}
        for x in pr["rows"]:
            if x["label"] not in ref:
                bad.append(f"{preset} {x['label']}: not in the committed leaderboard")
                continue
            bad += differences(x["nominal"], ref[x["label"]]["nominal"], path=f"{preset}/{x['label']}/nominal")
            for a, v in x["axes"].items():
                c = ref[x["label"]]["axes"].get(a)
                if v is None or c is None:
                    if (v is None) != (c is None):
                        bad.append(f"{preset}/{x['label']}/{a}: defined in one run only")
                    continue
                if not v["success"] <= c["success"] <= v["success"] + (c["accepted"] - v["accepted"]):
                    bad.append(f"{preset}/{x['label']}/{a}: {v['success']} of the first {v['accepted']} succeed, "
                               f"the committed {c['success']} of {c['accepted']} cannot hold them")
    for line in bad:
        print(line)
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
