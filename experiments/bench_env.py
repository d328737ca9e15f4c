"""Benchmark the RL envs: env-steps per second at 1, 64 and 4096 envs, in one run.

An env step is one controller sample: 2 RK4 plant steps at 1 ms (ZOH), the encoders
(2048 counts, no noise: the nominal set-up of the Python simulators), the velocity
estimate, reward, termination and the auto-reset. The policy is a fixed linear feedback
on the observation (``u = clip(-k . obs)``), the same in every engine. Plant: ``qube2``
(``rotpen`` with ``--preset``); float32 for the JAX engines, float64 for NumPy.

Engines:

* ``jax-env``: :class:`ripjax.env.FurutaEnv`, ``T`` steps of ``vmap(step_autoreset)`` in one
  jitted ``lax.scan`` (policy inside), the envs split over one XLA CPU device per core
  (``ripjax.parallel.set_host_device_count``) when there are at least 128 of them, one
  host thread per device;
* ``gym-vector``: :class:`ripjax.env.gym.FurutaVectorEnv` stepped from a Python loop
  (``venv.step(numpy actions)``; the policy in NumPy), the way a Gymnasium user drives it;
* ``gym-single``: ``gymnasium.make("ripjax/FurutaSwingUp-v0")`` (one env; a jitted step per call);
* ``numpy-loop``: a plain Python loop over the same model, one env in Python floats and
  ``math`` (the gym-brt / quanser_robots style), and the same code vectorized with NumPy
  arrays for 64 and 4096 envs.

``--baseline REV`` adds ``jax-env@REV``: the same program on the env of git revision
``REV`` (its ``ripjax/env/core.py``, loaded beside the current one), timed in the same
run, so that a change to the env is measured before/after under the same load.

A consistency check steps ``numpy-loop`` and ``jax-env`` (float64) side by side for 500
steps under the same actions: states agree to round-off (printed, and asserted < 1e-8).

``rate = envs * T / wall time`` (best of 3 calls after a warm-up); ``cpu`` is the same
rate per CPU-second of this process times the threads used (what an idle machine
gives; the load average is recorded). Usage::

    python experiments/bench_env.py            # full run (~1 minute)
    python experiments/bench_env.py --quick    # smoke run (seconds)
    python experiments/bench_env.py --baseline 030833d   # and the env of that revision

Writes ``<out>/bench_env.json`` and ``bench_env.md`` (default ``docs/results``).
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import subprocess
import tempfile
import os
import platform
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from ripjax.parallel import set_host_device_count  # noqa: E402  (before JAX starts)

N_DEV = set_host_device_count()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import ripjax  # noqa: E402
from ripjax.env import EnvConfig, FurutaEnv  # noqa: E402

K_POL = np.array([0.0, 0.0, 0.0, 0.0, 0.3, 0.2])  # a fixed linear policy on the sincos observation


# ----------------------------------------------------------------------------- NumPy/Python


def _numpy_model(p, c: EnvConfig, xp=math):
    """``step(state, u) -> (state, obs, reward, end)`` of the env in plain Python/NumPy.

    ``state = [theta, theta_dot, alpha, alpha_dot, y_theta, y_alpha, w_theta, w_alpha, k]``,
    scalars (``xp = math``) or arrays (``xp = numpy``). Written from ``docs/model.md``'s
    equations (Cramer's rule on the 2x2 mass matrix), not from ripjax's code.
    """
    sin, cos = xp.sin, xp.cos
    jh = p.J_p + p.m_p * p.l_1**2
    ml = p.m_p * p.l_a * p.l_1
    ja = p.J_a + p.m_p * p.l_a**2
    kv = p.eta_g * p.K_g * p.eta_m * p.k_t / p.R_m
    kb = p.K_g * p.k_m
    mgl = p.m_p * p.g * p.l_1
    h = c.dt
    q = 2 * math.pi / 2048.0
    a = math.exp(-2 * math.pi * c.vel_cutoff_hz * c.ctrl_dt)
    T = c.ctrl_dt
    rnd = round if xp is math else np.round

    def f(thd, al, ald, v):
        s, co = sin(al), cos(al)
        tau = kv * (v - kb * thd)
        m11 = ja + jh * s * s
        m12 = ml * co
        r1 = tau - p.b_a * thd - 2.0 * jh * s * co * thd * ald + ml * s * ald * ald
        r2 = -p.b_p * ald + jh * s * co * thd * thd - mgl * s
        det = m11 * jh - m12 * m12
        return (r1 * jh - m12 * r2) / det, (m11 * r2 - m12 * r1) / det

    def step(st, u):
        th, thd, al, ald, yt, ya, wt, wa, k = st
        v = min(max(u, -p.V_max), p.V_max) if xp is math else np.clip(u, -p.V_max, p.V_max)
        for _ in range(c.ctrl_every):
            a1, b1 = f(thd, al, ald, v)
            a2, b2 = f(thd + 0.5 * h * a1, al + 0.5 * h * ald, ald + 0.5 * h * b1, v)
            a3, b3 = f(thd + 0.5 * h * a2, al + 0.5 * h * (ald + 0.5 * h * b1), ald + 0.5 * h * b2, v)
            a4, b4 = f(thd + h * a3, al + h * (ald + 0.5 * h * b2), ald + h * b3, v)
            th, al, thd_n, ald_n = (th + h / 6 * (thd + 2 * (thd + 0.5 * h * a1) + 2 * (thd + 0.5 * h * a2) + (thd + h * a3)),
                                    al + h / 6 * (ald + 2 * (ald + 0.5 * h * b1) + 2 * (ald + 0.5 * h * b2) + (ald + h * b3)),
                                    thd + h / 6 * (a1 + 2 * a2 + 2 * a3 + a4), ald + h / 6 * (b1 + 2 * b2 + 2 * b3 + b4))  # fmt: skip
            thd, ald = thd_n, ald_n
        yt_n, ya_n = q * rnd(th / q), q * rnd(al / q)
        wt = a * wt + (1 - a) * (yt_n - yt) / T
        wa = a * wa + (1 - a) * (ya_n - ya) / T
        k = k + 1
        obs = (cos(yt_n), sin(yt_n), cos(ya_n), sin(ya_n), wt, wa)
        e = (al - 2 * math.pi * (al // (2 * math.pi)) if xp is math else al - 2 * np.pi * np.floor(al / (2 * np.pi))) - math.pi
        r = (1 - c.c_band) * 0.5 * (1 - cos(al)) + c.c_band * xp.exp(-((e / c.band) ** 2)) - c.c_theta * (th / c.theta_limit) ** 2 - c.c_u * (v / p.V_max) ** 2 \
            - c.c_omega * (ald / c.omega_ref) ** 2
        end = (abs(th) > c.theta_limit) | (k >= c.max_steps)
        return [th, thd, al, ald, yt_n, ya_n, wt, wa, k], obs, r, end

    return step


def numpy_rate(p, c, n_env, T):
    xp = math if n_env == 1 else np
    step = _numpy_model(p, c, xp)
    z = 0.0 if n_env == 1 else np.zeros(n_env)
    st0 = [z, z, z + 0.05, z, z, z + 0.05, z, z, z]
    st, obs = list(st0), (1.0, 0.0, 1.0, 0.0, 0.0, 0.0)
    k_pol = K_POL
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(T):
        u = -(k_pol[4] * obs[4] + k_pol[5] * obs[5])
        st, obs, r, end = step(st, u)
        if n_env == 1:
            if end:
                st = list(st0)
        elif np.any(end):
            for i, s0 in enumerate(st0):
                st[i] = np.where(end, s0, st[i])
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return wall, cpu


def consistency(p, c, n=500):
    """Max |x_numpy - x_jax| over ``n`` steps under the same actions (float64)."""
    env = FurutaEnv(c)
    prm = env.default_params(plant=p, dtype=jnp.float64)
    step = _numpy_model(p, c, math)
    st = [0.0, 0.0, 0.3, 0.0, 0.0, 2 * math.pi / 2048 * round(0.3 / (2 * math.pi / 2048)), 0.0, 0.0, 0]
    _, js = env.reset_to(jax.random.key(0), prm, jnp.array([0.0, 0.0, 0.3, 0.0]))
    jstep = jax.jit(env.step)
    err = 0.0
    for k in range(n):
        u = 8.0 * math.copysign(1.0, math.sin(2 * math.pi * 1.5 * k * c.ctrl_dt))
        st, *_ = step(st, u)
        _, js, *_ = jstep(jax.random.key(k), js, u, prm)
        err = max(err, float(np.max(np.abs(np.asarray(js.x) - np.array(st[:4])))))
    return err


# ----------------------------------------------------------------------------- JAX


def baseline_env_class(rev: str):
    """``FurutaEnv`` and ``EnvConfig`` of ``ripjax/env/core.py`` at git revision ``rev``."""
    root = Path(__file__).resolve().parents[1]
    try:
        src = subprocess.run(["git", "show", f"{rev}:ripjax/env/core.py"], cwd=root, check=True, capture_output=True,
                             text=True).stdout  # fmt: skip
    except subprocess.CalledProcessError as e:
        raise SystemExit(f"--baseline {rev}: no ripjax/env/core.py at that revision ({e.stderr.strip()})") from None
    path = Path(tempfile.mkdtemp()) / "core_baseline.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("ripjax.env._core_baseline", path)
    mod = importlib.util.module_from_spec(spec)
    mod.__package__ = "ripjax.env"  # its relative imports resolve to the current ripjax
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod.FurutaEnv, mod.EnvConfig


def jax_program(env: FurutaEnv, T: int):
    def run(keys, state, params):
        def body(carry, i):
            st, obs = carry
            u = -(obs[:, 4] * K_POL[4] + obs[:, 5] * K_POL[5])
            ks = jax.vmap(lambda k: jax.random.fold_in(k, i))(keys)
            obs, st, r, te, tr, _ = jax.vmap(env.step_autoreset, in_axes=(0, 0, 0, None))(ks, st, u, params)
            return (st, obs), jnp.sum(r)

        obs0 = jax.vmap(lambda s: env.observation(s))(state)
        (st, _), rs = jax.lax.scan(body, (state, obs0), jnp.arange(T))
        return st, jnp.sum(rs)

    return run


def jax_rate(env, params, n_env, T, reps=3):
    devs = jax.local_devices()
    nd = len(devs) if n_env >= 128 else 1
    per = n_env // nd
    keys = jax.random.split(jax.random.key(0), n_env)
    _, st = jax.vmap(env.reset, in_axes=(0, None))(keys, params)
    prog = jax_program(env, T)
    calls = []
    for d in range(nd):
        sl = slice(d * per, (d + 1) * per)
        args = jax.device_put((keys[sl], jax.tree_util.tree_map(lambda v: v[sl], st), params), devs[d])
        opts = {"xla_cpu_prefer_vector_width": 512}
        f = jax.jit(prog).lower(*args).compile(compiler_options=opts)
        calls.append((f, args))
    pool = ThreadPoolExecutor(nd)

    def once():
        futs = [pool.submit(lambda fa: jax.block_until_ready(fa[0](*fa[1])), fa) for fa in calls]
        return [fu.result() for fu in futs]

    once()
    best = (math.inf, math.inf)
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.process_time()
        once()
        w, c = time.perf_counter() - t0, time.process_time() - c0
        best = min(best, (w, c))
    return best[0], best[1], nd


def gym_vector_rate(preset, n_env, T):
    from ripjax.env.gym import FurutaVectorEnv

    venv = FurutaVectorEnv(n_env, "swingup", preset)
    obs, _ = venv.reset(seed=0)
    for _ in range(3):
        obs, *_ = venv.step(-(obs[:, 4:5] * K_POL[4] + obs[:, 5:6] * K_POL[5]))
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(T):
        obs, *_ = venv.step(-(obs[:, 4:5] * K_POL[4] + obs[:, 5:6] * K_POL[5]))
    return time.perf_counter() - t0, time.process_time() - c0


def gym_single_rate(preset, T):
    import gymnasium

    import ripjax.env  # noqa: F401

    e = gymnasium.make("ripjax/FurutaSwingUp-v0", preset=preset, dtype="float32")
    obs, _ = e.reset(seed=0)
    for _ in range(3):
        e.step(np.array([0.0]))
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(T):
        obs, r, te, tr, _ = e.step(np.array([-(obs[4] * K_POL[4] + obs[5] * K_POL[5])]))
        if te or tr:
            obs, _ = e.reset()
    return time.perf_counter() - t0, time.process_time() - c0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a smoke run with few steps (seconds)")
    ap.add_argument("--baseline", metavar="REV", help="also time the env of this git revision (before/after)")
    ap.add_argument("--preset", default="qube2-courseware")  # the NumPy loop has no dry friction or delay
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "docs" / "results")
    a = ap.parse_args(argv)
    p = ripjax.preset(a.preset)
    c = EnvConfig()
    env = FurutaEnv(c)
    params = env.default_params(plant=p)
    sizes = (1, 128) if a.quick else (1, 64, 4096)  # quick: fewer compilations (128 still splits over devices)
    jax_sizes = (128,) if a.quick else sizes  # quick: the JAX engines' 1-env compilations left out
    scale = 0.002 if a.quick else 1.0
    T_jax = {1: 20000, 64: 20000, 128: 20000, 4096: 2000}
    T_gym = {1: 3000, 64: 2000, 128: 2000, 4096: 300}
    T_np = {1: 20000, 64: 3000, 128: 3000, 4096: 300}
    la0 = os.getloadavg()
    import dataclasses

    err = consistency(p, dataclasses.replace(c, theta_limit=1e3), 50 if a.quick else 500)  # no arm-limit stop
    assert err < 1e-8, f"numpy-loop and jax-env disagree by {err}"
    rows = []

    def row(engine, n, steps, wall, cpu, threads):
        rows.append({"engine": engine, "envs": n, "steps": steps, "wall_s": wall, "cpu_s": cpu, "threads": threads,
                     "steps_per_s": steps / wall, "steps_per_s_cpu": steps / (cpu / threads) if cpu > 0 else None})  # fmt: skip
        print(f"{engine:11s} {n:5d} envs  {steps / wall:14,.0f} env-steps/s", flush=True)

    base_env = None
    if a.baseline:
        Env0, Cfg0 = baseline_env_class(a.baseline)
        base_env = Env0(Cfg0())
    for n in jax_sizes:
        T = max(10, int(T_jax[n] * scale))
        w, cp, nd = jax_rate(env, params, n, T)
        row("jax-env", n, n * T, w, cp, nd)
        if base_env is not None:  # the same program on the baseline's env, right after
            w, cp, nd = jax_rate(base_env, params, n, T)
            row(f"jax-env@{a.baseline}", n, n * T, w, cp, nd)
    for n in jax_sizes:
        T = max(5, int(T_gym[n] * scale))
        w, cp = gym_vector_rate(a.preset, n, T)
        row("gym-vector", n, n * T, w, cp, 1)
    T = max(10, int(3000 * scale))
    w, cp = gym_single_rate(a.preset, T)
    row("gym-single", 1, T, w, cp, 1)
    for n in sizes:
        T = max(5, int(T_np[n] * scale))
        w, cp = numpy_rate(p, c, n, T)
        row("numpy-loop", n, n * T, w, cp, 1)
    la1 = os.getloadavg()
    res = {"description": "env-steps per second (one step = one 2 ms controller sample: 2 RK4 steps at 1 ms); "
                          "see experiments/bench_env.py", "preset": a.preset, "quick": a.quick, "baseline": a.baseline,
           "consistency_max_abs_state_diff": err,
           "machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(), "devices": N_DEV,
                       "jax": jax.__version__, "numpy": np.__version__, "load_avg_before": la0, "load_avg_after": la1},
           "rows": rows}  # fmt: skip
    jx = {r["envs"]: r for r in rows if r["engine"] == "jax-env"}
    npl = {r["envs"]: r for r in rows if r["engine"] == "numpy-loop"}
    lines = ["# Env-steps per second", "",
             f"One env step = one 2 ms controller sample (2 RK4 plant steps at 1 ms, 2048-count encoders, velocity "
             f"estimate, reward, auto-reset); {a.preset}; a fixed linear policy; {os.cpu_count()} CPU cores "
             f"({N_DEV} XLA devices); load average {la0[0]:.1f} before, {la1[0]:.1f} after. `cpu`: the rate per "
             "CPU-second of this process x threads (an idle machine's rate). Generated by "
             "`experiments/bench_env.py`" + (" (--quick: not the documented numbers)" if a.quick else "") + ".", "",
             "| engine | envs | env-steps/s (wall) | env-steps/s (cpu) | vs numpy-loop at 1 env |", "|---|---|---|---|---|"]  # fmt: skip
    base = npl[1]["steps_per_s"]
    for r in rows:
        cpu = f"{r['steps_per_s_cpu']:,.0f}" if r["steps_per_s_cpu"] else "-"
        lines.append(f"| {r['engine']} | {r['envs']} | {r['steps_per_s']:,.0f} | {cpu} | {r['steps_per_s'] / base:,.1f}x |")
    lines += ["", f"numpy-loop vs jax-env (float64), 500 steps of a bang-bang input: max state difference {err:.1e}.",
              f"Target: >= 20 M env-steps/s for the JAX env at 4096 envs: "
              f"{jx[sizes[-1]]['steps_per_s'] / 1e6:.1f} M (wall), "
              f"{(jx[sizes[-1]]['steps_per_s_cpu'] or 0) / 1e6:.1f} M (cpu) at {sizes[-1]} envs."]  # fmt: skip
    if a.baseline:
        b0 = {r["envs"]: r for r in rows if r["engine"] == f"jax-env@{a.baseline}"}
        lines.append(f"Before/after in this run (`--baseline {a.baseline}`): " + "; ".join(
            f"{n} envs {b0[n]['steps_per_s'] / 1e6:.2f} -> {jx[n]['steps_per_s'] / 1e6:.2f} M/s wall, "
            f"{(b0[n]['steps_per_s_cpu'] or 0) / 1e6:.2f} -> {(jx[n]['steps_per_s_cpu'] or 0) / 1e6:.2f} M/s cpu"
            for n in jax_sizes) + ".")  # fmt: skip
    text = "\n".join(lines) + "\n"
    a.out.mkdir(parents=True, exist_ok=True)
    import json

    (a.out / "bench_env.json").write_text(json.dumps(res, indent=1))
    (a.out / "bench_env.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
