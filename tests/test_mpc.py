"""The MPC (ripjax.controllers.mpc on ripjax.ilqr; docs/controllers.md, "MPC").

- iLQR: on a linear-quadratic problem one iteration is the finite-horizon LQR (the
  backward Riccati recursion), to round-off; with a box it never leaves the box and never
  raises the cost; the RK4 Jacobians the MPC passes it are ``jax.jacfwd``'s.
- iLQR agrees with the trajectory optimizer: on the fixed-time problem at trajopt's
  minimum time ``T`` (qube2, its committed solution, ``docs/results/trajopt_min_time.json``:
  the same 60 intervals of 4 RK4 substeps, upright at rest at ``T`` as a terminal penalty),
  started from ``u = 0``, 100 iterations of iLQR find trajopt's
  bang-bang voltage: the same number of switches, each within 0.1 of an interval
  (``0.1 T / n``, 0.74 ms: the tolerance of trajopt's own IPOPT cross-check of the switch
  times), and ends within 1e-3 rad of upright.
- The closed loop through ``ripjax simulate --json``: from the hanging rest it swings up
  and balances on qube2, with its own model the identified one and with the course-ware
  values (model mismatch); with ``[mpc] v_max = 6`` (below the plant's 10 V, so the
  engine's clip does not hide a violation) every applied command is within 6 V (the
  engine's ``u_max``: the largest ``|u|`` over every plant step).
- The configuration refuses bad values naming the key; the weights are tunable by name,
  the static settings are refused; the benchmark's quick mode runs (no timing asserted).
"""

import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ripjax
from ripjax.cli import main
from ripjax.closed_loop import ConfigError, build
from ripjax.controllers.mpc import mpc_gains, mpc_model_step, rk4_jacobians
from ripjax.ilqr import ilqr, rollout, total_cost
from ripjax.trajopt import switch_times

ROOT = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------- iLQR


def _lq_problem(n=12):
    rng = np.random.default_rng(3)
    A = np.eye(3) + 0.1 * rng.normal(size=(3, 3))
    b = rng.normal(size=3)
    q, r, qn = np.diag([1.0, 0.5, 2.0]), 0.3, np.diag([5.0, 1.0, 3.0])
    f = lambda x, u: jnp.asarray(A) @ x + jnp.asarray(b) * u  # noqa: E731
    running = lambda x, u: jnp.concatenate([jnp.sqrt(jnp.diag(jnp.asarray(q))) * x, jnp.sqrt(r) * u[None]])  # noqa: E731
    terminal = lambda x: jnp.sqrt(jnp.diag(jnp.asarray(qn))) * x  # noqa: E731
    return A, b, q, r, qn, f, running, terminal, n


def test_one_ilqr_iteration_on_a_linear_quadratic_problem_is_the_lqr():
    A, b, q, r, qn, f, running, terminal, n = _lq_problem()
    x0 = jnp.asarray([1.0, -2.0, 0.5])
    res = jax.jit(lambda x0: ilqr(f, running, terminal, x0, jnp.zeros(n), -1e9, 1e9, 1, mu=0.0))(x0)
    # the backward Riccati recursion of the same problem, u_k = -K_k x_k
    P, Ks = qn, []
    for _ in range(n):
        K = (b @ P @ A) / (r + b @ P @ b)
        P = q + A.T @ P @ A - np.outer(A.T @ P @ b, b @ P @ A) / (r + b @ P @ b)
        Ks.append(K)
    x, us = np.asarray(x0), []
    for K in reversed(Ks):
        us.append(-K @ x)
        x = A @ x + b * us[-1]
    np.testing.assert_allclose(np.asarray(res.U), us, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(float(res.J), 0.5 * float(np.asarray(x0) @ P @ np.asarray(x0)), rtol=1e-9)


def test_ilqr_stays_in_the_box_and_never_raises_the_cost():
    A, b, q, r, qn, f, running, terminal, n = _lq_problem()
    x0 = jnp.asarray([3.0, -4.0, 2.0])
    U0 = jnp.linspace(-2.0, 2.0, n)  # partly outside the box: clipped first
    res = jax.jit(lambda x0: ilqr(f, running, terminal, x0, U0, -0.5, 0.5, 6))(x0)
    U = np.asarray(res.U)
    assert np.all(np.abs(U) <= 0.5) and np.any(np.abs(U) == 0.5)  # the bound is active and holds
    j0 = float(total_cost(running, terminal, rollout(f, x0, jnp.clip(U0, -0.5, 0.5)), jnp.clip(U0, -0.5, 0.5)))
    costs = np.asarray(res.costs)
    assert costs[0] <= j0 and np.all(np.diff(costs) <= 0) and costs[-1] < j0


@pytest.mark.slow
def test_rk4_jacobians_are_jacfwd_of_the_model_step():
    g = mpc_gains(ripjax.preset("qube2"), 0.01)
    X = jnp.asarray(np.random.default_rng(0).normal(size=(3, 4)))
    U = jnp.asarray([1.0, -3.0, 9.0])
    sub = 2  # two substeps: the chain of one step's stages and of the steps

    @jax.jit
    def both(X, U):
        return rk4_jacobians(g, X, U, sub), jax.vmap(jax.jacfwd(lambda x, u: mpc_model_step(g, x, u, sub), argnums=(0, 1)))(X, U)

    (A, B), (A1, B1) = both(X, U)
    np.testing.assert_allclose(A, A1, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(B, B1, rtol=1e-12, atol=1e-12)


@pytest.mark.slow
def test_ilqr_finds_the_trajopt_minimum_time_voltage():
    saved = json.loads((ROOT / "docs/results/trajopt_min_time.json").read_text())
    n, sub, res_q = saved["n"], saved["substeps"], saved["presets"]["qube2"]
    T, sw = res_q["T"], np.asarray(res_q["switch_times"])
    p = ripjax.preset("qube2")
    g = mpc_gains(p, T / n)  # the model step over one interval T / n, in `sub` RK4 steps (trajopt's)
    w = 1e4  # terminal penalty on (theta_dot / 10, alpha - pi, alpha_dot / 10): theta is free, as in trajopt
    res = jax.jit(lambda U0: ilqr(
        lambda x, u: mpc_model_step(g, x, u, sub), lambda x, u: 1e-3 * u[None],
        lambda x: np.sqrt(w) * jnp.stack([x[1] / 10, x[2] - np.pi, x[3] / 10]), jnp.zeros(4), U0,
        -p.V_max, p.V_max, 100, linearize=lambda X, U: rk4_jacobians(g, X, U, sub)))(jnp.zeros(n))  # fmt: skip
    V = np.asarray(res.U)
    assert np.all(np.abs(V) <= p.V_max)
    s = switch_times(np.arange(n + 1) * T / n, V, p.V_max)["switch_times"]
    assert len(s) == len(sw) and np.allclose(s, sw, atol=0.1 * T / n), (s, sw)
    xn = np.asarray(res.X[-1])
    assert abs(xn[2] - np.pi) < 1e-3 and abs(xn[1]) < 1e-2 and abs(xn[3]) < 1e-2, xn


# ---------------------------------------------------------------- the closed loop


def _simulate(capsys, tmp_path, mpc_table: dict | None):
    args = ["simulate", "--controller", "mpc", "--preset", "qube2", "--json", "--x0", "0,0,0,0"]
    if mpc_table:
        toml = tmp_path / "mpc.toml"
        toml.write_text("[mpc]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in mpc_table.items()))
        args += ["--config", str(toml)]
    assert main(args) == 0
    return json.loads(capsys.readouterr().out)["metrics"]


@pytest.mark.slow
def test_mpc_swings_up_and_balances_with_its_model_and_under_mismatch_within_its_voltage(capsys, tmp_path):
    nominal = _simulate(capsys, tmp_path, None)
    assert nominal["success"] and not nominal["diverged"]
    assert abs(nominal["swingup_time"] - 0.45) <= 0.02  # docs/controllers.md, "MPC"
    mismatch = _simulate(capsys, tmp_path, {"model": "qube2-courseware"})  # the plant stays the identified qube2
    assert mismatch["success"] and abs(mismatch["swingup_time"] - 2.38) <= 0.1  # docs/controllers.md
    limited = _simulate(capsys, tmp_path, {"v_max": 6.0})
    assert limited["u_max"] <= 6.0 + 1e-12  # every applied command within the MPC's constraint (the plant allows 10 V)
    assert limited["u_max"] > 5.9 and not limited["diverged"]  # the constraint is active: a swing-up saturates


# ---------------------------------------------------------------- configuration and tuning


@pytest.mark.parametrize("key, value, words", [
    ("horizon", 1, "mpc.horizon must be an integer in [2, 400]"),
    ("iterations", 2.5, "mpc.iterations must be an integer"),
    ("model", "qube3", "mpc.model must be one of"),
    ("r", 0.0, "mpc.r must be > 0"),
    ("w_alpha", -1.0, "mpc.w_alpha must be >= 0"),
    ("vel_cutoff_hz", float("nan"), "mpc.vel_cutoff_hz must be finite"),
])  # fmt: skip
def test_bad_settings_are_refused_naming_the_key(key, value, words):
    with pytest.raises(ConfigError) as e:
        build("mpc", ripjax.preset("qube2"), {"mpc": {key: value}})
    assert words in str(e.value)


def test_the_mpc_model_is_settable_apart_from_the_plant():
    p = ripjax.preset("qube2")
    own = build("mpc", p).gains.model
    other = build("mpc", p, {"mpc": {"model": "qube2-courseware"}}).gains.model
    assert float(own.k_t) == float(p.k_t) and float(other.k_t) == float(ripjax.preset("qube2-courseware").k_t)
    assert float(own.k_t) != float(other.k_t)


def test_weights_are_tunable_by_name_and_the_static_settings_are_refused():
    from tuning.space import SearchSpace, Setting, SpaceError, gains_writer, setting_path

    assert setting_path("mpc.w_alpha", "mpc") == ("w_alpha",)
    loop = build("mpc", ripjax.preset("qube2"))
    space = SearchSpace((Setting("mpc.w_alpha", 1.0, 100.0, "log"), Setting("mpc.r", 1e-3, 1.0, "log")))
    g = gains_writer(space, loop)(jnp.asarray([20.0, 0.05]))
    assert float(g.w_alpha) == 20.0 and float(g.r) == 0.05
    for key in ("horizon", "iterations", "substeps", "model"):
        with pytest.raises(SpaceError, match="cannot be tuned"):
            setting_path(f"mpc.{key}", "mpc")


@pytest.mark.slow
def test_bench_quick_mode_runs(tmp_path):
    sys.path.insert(0, str(ROOT / "experiments"))
    import bench_mpc

    assert bench_mpc.main(["--quick", "--out", str(tmp_path)]) == 0
    res = json.loads((tmp_path / "bench_mpc.json").read_text())
    assert res["one_instance"]["samples"] == 50 and res["one_instance"]["median_us"] > 0
    assert res["one_instance"]["cpu_median_us"] > 0
    assert res["batched"][0]["B"] == 4 and res["batched"][0]["samples_per_s"] > 0
    assert res["sweep"]["n"] == 4 and res["sweep"]["chunks"] == 1  # one jitted call
    assert (tmp_path / "bench_mpc.md").read_text().startswith("# MPC compute")
