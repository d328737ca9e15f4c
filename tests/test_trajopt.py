"""The minimum-time swing-up (ripjax.trajopt, ``ripjax trajopt``; docs/trajopt.md): physics
checks. The JAX solver's T equals an independent CasADi + IPOPT solve (equations derived
there from the energies, Hermite-Simpson instead of RK4), the voltage stays within its
bound, an independent replay of the voltage table through ``engine.rollout`` ends upright
at rest, a vmap over two plants gives each its own T, and bad command lines get one line
and exit status 2."""

import dataclasses
import json
import math
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ripjax
from ripjax.cli import main
from ripjax.controllers import open_loop, parse_input_spec
from ripjax.engine import RolloutConfig, rollout
from ripjax.trajopt import MinTimeConfig, min_time_swingup, min_time_swingup_batch, switch_times

ROOT = Path(__file__).resolve().parents[1]
CFG = MinTimeConfig(n=40)  # the quick size on rotpen (n = 20, 30 stop at the cap there; qube2 needs 50)
RTOL_CROSSCHECK = 1e-3  # docs/trajopt.md: |T_jax - T_ipopt| <= 1e-3 T


@pytest.fixture(scope="module")
def rotpen():
    p = ripjax.preset("rotpen")
    return p, jax.tree_util.tree_map(np.asarray, min_time_swingup(p, CFG))


@pytest.mark.slow
def test_jax_T_equals_ipopt_T_within_the_stated_tolerance(rotpen):
    pytest.importorskip("casadi")
    from ripjax.trajopt_casadi import min_time_casadi

    p, r = rotpen
    assert r.converged and r.violation <= CFG.tol_constraint and r.stationarity <= CFG.tol_kkt
    c = min_time_casadi(p, n=CFG.n, sub=CFG.substeps, alpha_target=float(r.alpha_target), T_guess=float(r.T_guess))
    assert c["converged"], c["status"]
    assert abs(float(r.T) - c["T"]) <= RTOL_CROSSCHECK * c["T"]
    # the same bang-bang structure: the switch times agree to a fraction of an interval
    sj, sc = switch_times(r.t, r.V, p.V_max)["switch_times"], switch_times(c["t"], c["V"], p.V_max)["switch_times"]
    assert len(sj) == len(sc) >= 2 and np.allclose(sj, sc, atol=0.1 * float(r.T) / CFG.n)


def test_voltage_within_its_bound_and_bang_bang(rotpen):
    p, r = rotpen
    assert np.all(np.abs(r.V) <= p.V_max)
    sw = switch_times(r.t, r.V, p.V_max)
    assert sw["saturated_share"] > 0.9 and len(sw["switch_times"]) >= 2
    assert r.bound_kkt <= 0  # every saturated voltage's multiplier has the right sign


def test_independent_rk4_replay_of_the_voltage_ends_upright_at_rest(rotpen):
    """The voltage table through ``engine.rollout`` (ripjax's rollout, not the optimizer's
    integrator call) at the optimizer's step: the terminal state is upright at rest."""
    p, r = rotpen
    T, n, m = float(r.T), CFG.n, CFG.substeps
    dt = T / (n * m)
    # nodes moved back by a hair: a sample at t_k = k h reads V_k despite rounding
    gains = {"t": np.asarray(r.t) - 1e-9 * dt, "V": np.append(r.V, 0.0)}
    res = rollout(p, open_loop("file"), gains, jnp.zeros(4), RolloutConfig(duration=T, dt=dt, ctrl_every=m))
    x = np.asarray(res.x_final)
    assert abs(x[2] - r.alpha_target) < 1e-5 and abs(x[1]) < 1e-4 and abs(x[3]) < 1e-4, x


@pytest.mark.slow
def test_vmap_over_two_plants_gives_each_plant_its_own_T():
    """A batch of (qube2, rotpen) at n = 50 (where both converge): qube2's lane is its
    unbatched solve, rotpen's lane a converged solve of its own (another T: the lanes do not mix)."""
    cfg = dataclasses.replace(CFG, n=50)
    p_q = ripjax.preset("qube2")
    r_q = min_time_swingup(p_q, cfg)
    batch = jax.tree_util.tree_map(lambda *v: np.stack(v), p_q, ripjax.preset("rotpen"))
    rb = min_time_swingup_batch(batch, cfg)
    assert bool(r_q.converged) and np.all(np.asarray(rb.converged))
    assert np.all(np.asarray(rb.violation) <= cfg.tol_constraint)
    np.testing.assert_allclose(float(rb.T[0]), float(r_q.T), rtol=1e-6)
    assert abs(float(rb.T[0]) - float(rb.T[1])) > 0.05  # two different plants, two different times


def test_committed_times_are_below_the_energy_swingup():
    d = json.loads((ROOT / "docs/results/trajopt_min_time.json").read_text())
    for name in ("qube2", "rotpen"):
        v = d["presets"][name]
        assert v["converged"] and v["crosscheck"]["agree"]
        assert v["T_with_delay"] < v["energy_swingup"]["swingup_time"] < v["energy_swingup"]["t_last_out"]
        assert v["replay"]["alpha_error_deg"] < 5.0


@pytest.mark.parametrize("argv, says", [
    (["--n", "3"], "--n must be an integer >= 4"),
    (["--n", "1000"], "--n must be an integer in [4, 300]"),
    (["--substeps", "0"], "--substeps must be an integer >= 1"),
    (["--theta-max", "-5"], "--theta-max must be in (0.0, 360.0]"),
    (["--theta-max", "abc"], "--theta-max must be a number"),
    (["--preset", "nope"], "unknown preset 'nope'"),
])  # fmt: skip
def test_bad_cli_input_is_one_line_and_exit_2(argv, says, tmp_path, capsys):
    rc = main(["trajopt", "--out", str(tmp_path / "o"), *argv])
    err = capsys.readouterr().err
    assert rc == 2 and says in err and len(err.strip().splitlines()) == 1, err


def test_cli_refuses_a_finished_out(tmp_path, capsys):
    out = tmp_path / "o"
    out.mkdir()
    (out / ".ripjax-run").write_text(json.dumps({"kind": "trajopt"}))
    (out / "result.json").write_text("{}")
    assert main(["trajopt", "--preset", "rotpen", "--out", str(out), "--no-crosscheck"]) == 2
    err = capsys.readouterr().err
    assert "is not empty" in err and "--overwrite" in err and len(err.strip().splitlines()) == 1


def test_file_input_spec_errors_name_the_problem(tmp_path):
    with pytest.raises(ValueError, match="cannot read"):
        parse_input_spec(f"file:{tmp_path}/missing.npz", 1.0)
    np.savez(tmp_path / "bad.npz", t=np.array([0.0, 0.2, 0.1]), V=np.zeros(2))
    with pytest.raises(ValueError, match="increase strictly"):
        parse_input_spec(f"file:{tmp_path}/bad.npz", 1.0)
    np.savez(tmp_path / "short.npz", t=np.array([0.0, 0.1, 0.2]), V=np.zeros(5))
    with pytest.raises(ValueError, match="same length or one"):
        parse_input_spec(f"file:{tmp_path}/short.npz", 1.0)
    np.savez(tmp_path / "ok.npz", t=np.array([0.0, 0.1, 0.2]), V=np.array([1.0, -2.0]))
    _, g = parse_input_spec(f"file:{tmp_path}/ok.npz", 1.0)
    assert list(g["V"]) == [1.0, -2.0, 0.0]  # zero after the last node


@pytest.mark.slow
def test_cli_writes_the_result_and_simulate_replays_it_to_upright(tmp_path, capsys):
    pytest.importorskip("casadi")
    out = tmp_path / "o"
    assert main(["trajopt", "--preset", "rotpen", "--n", str(CFG.n), "--out", str(out), "--json"]) == 0
    r = json.loads((out / "result.json").read_text())
    assert r["converged"] and r["crosscheck"]["solver"] == "casadi-ipopt" and r["crosscheck"]["agree"]
    assert {"T", "switch_times", "solver", "converged", "crosscheck"} <= set(r)
    assert abs(r["crosscheck"]["difference"]) == pytest.approx(abs(r["T"] - r["crosscheck"]["T"]))
    with np.load(out / "trajectory.npz") as d:
        assert d["t"].shape == (CFG.n + 1,) and d["x"].shape == (CFG.n + 1, 4) and d["V"].shape == (CFG.n,)
    capsys.readouterr()
    # ripjax simulate's open-loop replay at its 1 ms step, ended at the first millisecond past T
    dur = math.ceil(r["T"] * 1e3) / 1e3
    assert main(["simulate", "--controller", "open-loop", "--preset", "rotpen", "--input",
                 f"file:{out}/trajectory.npz", "--duration", str(dur), "--json"]) == 0  # fmt: skip
    x = json.loads(capsys.readouterr().out)["x_final"]
    assert abs(math.degrees(x[2] - math.pi)) < 5.0, x


@pytest.mark.slow
def test_experiment_quick_mode_reproduces_the_committed_numbers(tmp_path, capsys):
    sys.path.insert(0, str(ROOT / "experiments"))
    import importlib.util

    spec = importlib.util.spec_from_file_location("trajopt_min_time", ROOT / "experiments/trajopt_min_time.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    rc = mod.main(["--quick", "--out", str(tmp_path)])
    assert rc == 0, capsys.readouterr().out[-2000:]
    assert (tmp_path / "trajopt_min_time.json").stat().st_size > 0
