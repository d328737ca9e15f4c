"""Identification: the replay is the simulator, the fit recovers known plants with honest
intervals, the data's blind spots are flagged, the real rigs' documented controller is
reproduced."""

import functools
import json
import math
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ripjax
from ripjax.controllers.base import Controller
from ripjax.data import shared_realdata_dir
from ripjax.identify import FitConfig, IdentifyError, fit_space
from ripjax.identify.lm import fit, loewner_max
from ripjax.identify.segments import make_segments, predict_segment
from ripjax.identify.synthetic import excitation, recovery_trial, synthetic_log
from ripjax.integrate import delayed_input

ROOT = Path(__file__).resolve().parent.parent


@functools.cache  # one Controller object: one compiled rollout for every test that uses it
def _sequence_controller():
    """Plays ``gains["v"][k]`` at sample k: the logged voltage as a ripjax controller."""

    def init(g, x0):
        return jnp.zeros((), jnp.int32)

    def step(g, k, obs, t):
        return g["v"][k], k + 1

    return Controller(init=init, step=step, name="sequence")


_PREDICT = jax.jit(predict_segment, static_argnums=(3, 4))  # the plant traced: one compilation for every delay


@pytest.mark.parametrize("delay", [0.0, 0.7e-3, 2e-3])
def test_segment_replay_is_the_rollout(qube2, delay):
    """The identifier's replay of a voltage sequence equals ripjax.rollout of the same
    voltages (same RK4, same zero-order hold, same input delay): the model fitted is the
    model simulated."""
    p = qube2._replace(c_a=1e-3, c_p=2e-5, V_off=0.1, delay=delay)
    ts, n_sub, n = 2e-3, 2, 200
    v = excitation(np.random.default_rng(0), n, ts)
    x0 = jnp.array([0.1, -0.5, 0.4, 2.0])
    cfg = ripjax.RolloutConfig(duration=n * ts, dt=ts / n_sub, ctrl_every=n_sub, save_every=1)
    res = ripjax.rollout(p, _sequence_controller(), {"v": jnp.asarray(v)}, x0, cfg)
    seg_v = jnp.asarray(np.concatenate([[0.0], v]))  # V[-1] (the rollout starts from u = 0), V[0..n-1]
    y = _PREDICT(jax.tree_util.tree_map(jnp.asarray, p), x0, seg_v, ts, n_sub)
    ref = np.concatenate([np.asarray(res.trajectory.x)[:, [0, 2]], np.asarray(res.x_final)[None, [0, 2]]])
    np.testing.assert_allclose(np.asarray(y), ref, rtol=0, atol=1e-12)


def test_a_delay_longer_than_the_sample_is_refused(qube2):
    cfg = ripjax.RolloutConfig(duration=0.01, dt=1e-3, ctrl_every=2)
    with pytest.raises(ValueError, match=r"'delay' must be <= the controller sample ctrl_dt = 0.002 s"):
        ripjax.rollout(qube2._replace(delay=3e-3), _sequence_controller(), {"v": jnp.zeros(5)}, jnp.zeros(4), cfg)
    # a delay of exactly one sample held in float32 rounds above 0.002: still one sample
    p32 = jax.tree_util.tree_map(lambda v: jnp.asarray(v, jnp.float32), qube2._replace(delay=2e-3))
    assert float(p32.delay) > 2e-3
    res = ripjax.rollout(p32, _sequence_controller(), {"v": jnp.zeros(5, jnp.float32)}, jnp.zeros(4, jnp.float32), cfg)
    assert bool(jnp.all(jnp.isfinite(res.x_final)))
    with pytest.raises(ValueError, match=r"'delay' must be <= the controller sample"):  # float32 of a longer one
        ripjax.rollout(p32._replace(delay=jnp.float32(2.001e-3)), _sequence_controller(), {"v": jnp.zeros(5)},
                       jnp.zeros(4), cfg)  # fmt: skip


def test_delayed_input_whole_steps_and_fractions():
    h = 1e-3
    # a whole number of steps: exactly the old input for those steps
    assert [float(delayed_input(1.0, 5.0, j, h, 2e-3)) for j in range(4)] == [1.0, 1.0, 5.0, 5.0]
    assert [float(delayed_input(1.0, 5.0, j, h, 0.0)) for j in range(3)] == [5.0, 5.0, 5.0]
    # a fraction: the step's time average, so the integral of the input is exact
    u = [float(delayed_input(1.0, 5.0, j, h, 1.3e-3)) for j in range(3)]
    np.testing.assert_allclose(u, [1.0, 0.3 * 1.0 + 0.7 * 5.0, 5.0], rtol=1e-12)
    np.testing.assert_allclose(sum(u) * h, 1.3e-3 * 1.0 + (3e-3 - 1.3e-3) * 5.0, rtol=1e-12)


def test_fit_space_refusals_name_the_option(qube2):
    for kwargs, words in [
        ({"fields": "b_p,masss"}, "'masss' is not a fittable plant field"),
        ({"fields": "V_max"}, "'V_max' is not a fittable"),
        ({"fields": "b_p,b_p"}, "named twice"),
        ({"fields": "b_p", "bounds": "b_p=1e-6"}, "FIELD=LOW:HIGH"),
        ({"fields": "b_p", "bounds": "b_p=0:1e-3"}, "lower bound must be > 0"),
        ({"fields": "b_p", "bounds": "c_p=0:1"}, "not among the fitted fields"),
        ({"fields": "b_p", "bounds": "b_p=1e-3:1e-4"}, "LOW < HIGH"),
    ]:
        with pytest.raises(IdentifyError, match=words):
            fit_space(qube2, **kwargs)


def test_loewner_max_bounds_both():
    rng = np.random.default_rng(0)
    for _ in range(20):
        a_, b_ = rng.normal(size=(2, 5, 5))
        a, b = a_ @ a_.T + 1e-3 * np.eye(5), b_ @ b_.T + 1e-3 * np.eye(5)
        c = loewner_max(a, b)
        assert np.linalg.eigvalsh(c - a).min() > -1e-9 * np.abs(c).max()
        assert np.linalg.eigvalsh(c - b).min() > -1e-9 * np.abs(c).max()
        assert np.trace(c) <= np.trace(a) + np.trace(b) + 1e-9  # not a wasteful bound


def test_confounded_fields_are_flagged(qube2):
    """Viscous shaft friction b_a and the back-EMF constant k_m both brake the arm in
    proportion to its speed: a log cannot tell them apart, and the fit must say so."""
    truth = qube2._replace(b_p=2e-5)
    logs = [synthetic_log(truth, 7, duration=1.0)[0]]
    res = fit(fit_space(qube2, ("b_a", "k_m")), make_segments(logs, 50), 2e-3, FitConfig(max_iter=20, rounds=1))
    assert abs(res.corr[0, 1]) > 0.95
    assert any("b_a and k_m are strongly correlated" in w for w in res.warnings())


def test_synthetic_recovery_quick_and_committed_numbers():
    """The recovery protocol on 4 seeds (the full 20-seed run is experiments/identify_synthetic.py):
    the truth inside the joint 95 % region in at least 3 of 4, and seed 0 reproduces the
    committed docs/results/identify_synthetic.json."""
    base = ripjax.preset("qube2-courseware")
    trials = [recovery_trial(s, base) for s in range(4)]
    assert sum(t["joint_inside"] for t in trials) >= 3
    committed = json.loads((ROOT / "docs/results/identify_synthetic.json").read_text())
    c0 = committed["trials"][0]
    for f, v in trials[0]["fitted"].items():
        assert math.isclose(v, c0["fitted"][f], rel_tol=1e-6, abs_tol=1e-12), f
    assert committed["joint_inside"] >= 18 and min(committed["per_field_inside"].values()) >= 18


# ------------------------------------------------------------------ real rigs (skip without data)
REAL = shared_realdata_dir()
needs_data = pytest.mark.skipif(REAL is None, reason="../shared/realdata is not here")


@needs_data
def test_decar_controller_reproduces_the_logged_voltage():
    from ripjax.data import load_qube1_balance
    from ripjax.identify.replay import logged_pd_controller, pd_gains_from_log, pd_outputs

    f = sorted((REAL / "qube1_balance_decar/controller_20230828").glob("*.csv"))[0]
    lg = load_qube1_balance(f)
    u, _ = pd_outputs(lg)
    assert np.abs(u - lg.voltage).max() < 1e-9
    # the jnp controller (what the closed-loop replay runs) agrees with the numpy loop
    g = pd_gains_from_log(lg)
    ctrl = logged_pd_controller()
    s = ctrl.init(g, None)
    step = jax.jit(ctrl.step)
    for k in range(300):
        obs = ripjax.Observation(x=jnp.zeros(4), y=jnp.array([lg.theta[k], lg.alpha[k]]))
        uk, s = step(g, s, obs, k * 0.002)
        assert abs(float(uk) - u[k]) < 1e-9


@needs_data
def test_identify_qube_committed_numbers_reproduce():
    sys.path.insert(0, str(ROOT / "experiments"))
    import identify_qube

    committed = json.loads((ROOT / "docs/results/identify_qube.json").read_text())
    for name, (got, want) in identify_qube.check_committed(REAL, committed).items():
        np.testing.assert_allclose(np.array(_flat(got)), np.array(_flat(want)), rtol=1e-6, err_msg=name)


def _flat(v):
    if isinstance(v, dict):
        return [x for k in sorted(v) for x in _flat(v[k])]
    return [float(v)]


# ------------------------------------------------------------------ the command line
def _write_csv(path, log):
    np.savetxt(path, np.stack([log.t, log.theta, log.alpha, log.voltage], 1), delimiter=",",
               header="t,theta,alpha,voltage", comments="")


@pytest.fixture(scope="module")
def synthetic_csvs(tmp_path_factory):
    d = tmp_path_factory.mktemp("logs")
    truth = ripjax.preset("qube2-courseware")._replace(b_p=2e-5, c_a=1e-3)
    paths = []
    for i in range(2):
        lg, _ = synthetic_log(truth, 40 + i, duration=1.5)
        paths.append(d / f"run{i}.csv")
        _write_csv(paths[-1], lg)
    return paths, truth


def test_cli_identify_writes_what_it_reports(synthetic_csvs, tmp_path, capsys):
    from ripjax.cli import main
    from ripjax.distributions import load_dist

    paths, truth = synthetic_csvs
    out = tmp_path / "id"
    rc = main(["identify", "--data", *map(str, paths), "--preset", "qube2-courseware", "--fit", "b_p,c_a,k_t",
               "--out", str(out), "--rerun", str(tmp_path / "id.rrd")])
    assert rc == 0
    text = capsys.readouterr().out
    rep = json.loads((out / "report.json").read_text())
    p = ripjax.load_params(out / "params.json")  # what every command takes with --params
    for f in ("b_p", "c_a", "k_t"):
        assert getattr(p, f) == rep["fit"]["values"][f]
        lo, hi = rep["fit"]["ci95"][f]
        assert lo <= getattr(truth, f) <= hi, f
        assert f"{f}" in text
    assert rep["data"]["heldout"] == ["run1.csv"] and rep["data"]["train"] == ["run0.csv"]
    spec = load_dist(out / "posterior.toml").resolve(p)
    assert set(spec.sampled) == {"plant.b_p", "plant.c_a", "plant.k_t"}
    assert (out / "heldout.png").stat().st_size > 0 and (tmp_path / "id.rrd").stat().st_size > 0
    # a second run into the same folder is refused, unless asked
    assert main(["identify", "--data", *map(str, paths), "--fit", "b_p", "--out", str(out)]) == 2
    assert "holds the results of an earlier identify" in capsys.readouterr().err


@pytest.mark.parametrize("args, words", [
    (["--data", "nope.csv"], "nope.csv"),
    (["--data", "{csv}", "--fit", "mass"], "'mass' is not a fittable plant field"),
    (["--data", "{csv}", "--bounds", "b_p=1"], "FIELD=LOW:HIGH"),
    (["--data", "{csv}", "--holdout", "3"], "--holdout must be in [0, 0]"),
])
def test_cli_identify_refusals_are_one_line(synthetic_csvs, tmp_path, capsys, args, words):
    from ripjax.cli import main

    args = [a.replace("{csv}", str(synthetic_csvs[0][0])) for a in args]
    assert main(["identify", *args, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert words in err and len(err.splitlines()) == 1, err


def test_qube2_preset_carries_the_committed_identification():
    """The default preset's fitted fields are the committed all-logs fit (to its 4 digits)."""
    from ripjax.params import QUBE2_IDENTIFIED

    fit = json.loads((ROOT / "docs/results/identify_qube.json").read_text())["qube2"]["all_logs"]["values"]
    assert set(QUBE2_IDENTIFIED) == set(fit)
    p = ripjax.preset("qube2")
    for f, v in fit.items():
        assert getattr(p, f) == float(f"{v:.4g}"), f
    assert ripjax.preset("qube2-courseware").b_p == 5e-4


def test_default_qube2_swings_up_with_energy_lqg_from_rest(capsys):
    """The thesis's job on the default plant, as the real rig does it: from rest, upright
    within 2 s at |V| <= 10 V (the command a user types first)."""
    from ripjax.cli import main

    for start in (["--x0", "0,0,0,0"], []):  # from rest, and from simulate's default start
        assert main(["simulate", "--controller", "energy+lqg", "--json", *start]) == 0
        m = json.loads(capsys.readouterr().out)["metrics"]
        assert m["success"] is True and m["swingup_time"] < 2.0 and m["u_max"] <= 10.0
