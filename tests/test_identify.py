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

pytestmark = pytest.mark.slow  # the whole module is left out of the quick tier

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
    """The recovery protocol recomputed on 6 seeds (the full 20-seed run is
    experiments/identify_synthetic.py): every fit converged, the truth inside the joint 95 %
    region in at least 5 of 6 and inside each field's interval in at least 5 of 6; seed 0
    reproduces the committed docs/results/identify_synthetic.json."""
    base = ripjax.preset("qube2-courseware")
    trials = [recovery_trial(s, base) for s in range(6)]
    assert all(t["converged"] for t in trials), [t["stopped"] for t in trials]
    assert sum(t["joint_inside"] for t in trials) >= 5
    for f in trials[0]["inside"]:
        assert sum(t["inside"][f] for t in trials) >= 5, f
    committed = json.loads((ROOT / "docs/results/identify_synthetic.json").read_text())
    c0 = committed["trials"][0]
    for f, v in trials[0]["fitted"].items():
        assert math.isclose(v, c0["fitted"][f], rel_tol=1e-6, abs_tol=1e-12), f
    assert committed["joint_inside"] >= 18 and min(committed["per_field_inside"].values()) >= 18
    assert committed["converged"] == committed["n_seeds"]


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


def test_identify_qube_committed_fits_converged():
    """docs/results/identify_qube.json: every fold, the all-logs fit and the v1 fit converged
    (a non-converged committed fit fails here)."""
    r = json.loads((ROOT / "docs/results/identify_qube.json").read_text())
    fits = [*r["qube2"]["folds"], r["qube2"]["all_logs"], r["qube1"]]
    assert len(fits) == 5 and all(f["converged"] for f in fits), [f["converged"] for f in fits]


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
    csv = (out / "heldout.csv").read_text().splitlines()  # promised in the docs and --help: written
    assert csv[0] == "t,theta,alpha,theta_start,alpha_start,theta_fit,alpha_fit" and len(csv) > 100
    md = (out / "report.md").read_text()
    assert ("**converged:" in md) == rep["fit"]["converged"] and "Newton decrement" in md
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
    """The default preset's fitted fields are the committed preset fit of two units (to its 4
    digits), which converged and predicts both units no worse than the references."""
    from ripjax.params import QUBE2_IDENTIFIED

    r = json.loads((ROOT / "docs/results/identify_units.json").read_text())
    pf = r["preset_fit"]
    chosen = [x for x in pf["scan"] if x["weight"] == pf["chosen"]][0]
    assert chosen["fit"]["converged"] and max(chosen["openloop"], chosen["swingup"]) <= 1.0
    assert set(QUBE2_IDENTIFIED) == set(pf["values"])
    p = ripjax.preset("qube2")
    for f, v in pf["values"].items():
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


# ------------------------------------------------------------------ the solver (issue 28)
def _random_lin(seed, n_seg=6, m=10, k=3):
    """A random linear least-squares problem in the solver's block layout."""
    rng = np.random.default_rng(seed)
    jz, jx, r = rng.normal(size=(n_seg, m, k)), rng.normal(size=(n_seg, m, 4)), rng.normal(size=(n_seg, m))
    from ripjax.identify.lm import _blocks

    return _blocks(r, jz, jx, np.ones_like(r)), (jz, jx, r)


@pytest.mark.parametrize("seed", range(6))
def test_projected_step_is_the_bounded_least_squares_solution(seed):
    """At no damping, the projected step of a linear problem is its box-constrained least-squares
    solution (scipy's lsq_linear on the full problem, the states unbounded): fields on a bound are
    held, the step is solved for what is taken."""
    from scipy.optimize import lsq_linear

    from ripjax.identify.lm import _solve_step

    lin, (jz, jx, r) = _random_lin(seed)
    s, m, k = jz.shape
    a = np.zeros((s * m, k + 4 * s))
    for i in range(s):
        a[i * m:(i + 1) * m, :k] = jz[i]
        a[i * m:(i + 1) * m, k + 4 * i:k + 4 * i + 4] = jx[i]
    free = lsq_linear(a, -r.reshape(-1), method="bvls")
    z = np.zeros(k)
    # a box that the unconstrained step leaves in one or two fields, one field starting on its bound
    dz_free = free.x[:k]
    lo, hi = np.full(k, -np.inf), np.full(k, np.inf)
    lo[0] = 0.0 if dz_free[0] < 0 else -np.inf  # field 0 on its lower bound, pushed outward
    hi[0] = np.inf if dz_free[0] < 0 else 0.0
    hi[1] = 0.5 * abs(dz_free[1]) if dz_free[1] > 0 else np.inf
    lo[1] = -0.5 * abs(dz_free[1]) if dz_free[1] < 0 else -np.inf
    want = lsq_linear(a, -r.reshape(-1), bounds=(np.r_[lo, np.full(4 * s, -np.inf)], np.r_[hi, np.full(4 * s, np.inf)]),
                      method="bvls", tol=1e-14)
    dz, dx, _ = _solve_step(lin, 0.0, False, z, lo, hi)
    np.testing.assert_allclose(dz, want.x[:k], atol=1e-8)
    np.testing.assert_allclose(dx.reshape(-1), want.x[k:], atol=1e-8)
    assert np.all(z + dz >= lo - 1e-12) and np.all(z + dz <= hi + 1e-12)


def test_a_failed_line_search_is_not_convergence(qube2):
    """A cost that never decreases stops the iterations, and the fit says it did not converge."""
    from ripjax.identify import lm

    truth = qube2._replace(b_p=2e-5)
    logs = [synthetic_log(truth, 3, duration=0.6)[0]]
    space = fit_space(qube2, ("b_p", "k_t"))
    seg = make_segments(logs, 50)
    (part,) = lm._make_parts([(space, seg, 2e-3, np.arange(space.n))], space.n, lm.FitConfig(n_sub=2))
    never = part._replace(progs=(lambda *a: jnp.inf,) + part.progs[1:])
    z, X, _, n, converged, reason = lm._lm([never], space, space.z0(), lm.initial_states(seg, 2e-3),
                                            [np.full(2, 1e-3)], 3.0, 10, 1e-8, False, [])
    assert not converged and "line search failed" in reason


def test_fit_converges_on_a_bound_and_says_so(qube2):
    """A truth that pushes the shaft (a negative, unphysical Coulomb torque: the data want c_a < 0)
    puts c_a on its lower bound 0; the fit still converges (the bound is held out of the step)
    and reports the field on its bound."""
    truth = qube2._replace(b_p=2e-5, c_a=-1e-3)
    logs = [synthetic_log(truth, 6, duration=1.0)[0]]  # 1 s: b_a ends on its lower bound too
    res = fit(fit_space(qube2._replace(c_a=2e-3), ("b_a", "c_a", "k_t")), make_segments(logs, 50), 2e-3)
    assert res.converged, res.reason
    assert res.at_bound()["c_a"] and res.values()["c_a"] == 0.0
    assert res.decrement < 1e-3


def test_sandwich_scores_are_psi_of_the_residual():
    """The sandwich's meat is built from psi(r) = clip(r, -kappa, kappa): an outlier adds +-kappa
    to its segment's score (an independent per-segment loop)."""
    from ripjax.identify.lm import _covariances, _profiled

    lin, (jz, jx, r) = _random_lin(11, n_seg=8)
    r = r.copy()
    r[2, 3], r[5, 0] = 40.0, -25.0  # outliers
    lin = dict(r=[r], jz=[jz], jx=[jx])
    c = 3.0
    _, _, cov_sw = _covariances(lin, c, n_unknowns=3 + 32)
    psi, dpsi = np.clip(r, -c, c), (np.abs(r) <= c).astype(float)
    bread = np.zeros((3, 3))
    u = []
    for s in range(r.shape[0]):
        hzz = jz[s].T @ (dpsi[s, :, None] * jz[s])
        hzx = jz[s].T @ (dpsi[s, :, None] * jx[s])
        hxx = jx[s].T @ (dpsi[s, :, None] * jx[s]) + 1e-12 * np.eye(4)
        bread += hzz - hzx @ np.linalg.solve(hxx, hzx.T)
        u.append(jz[s].T @ psi[s] - hzx @ np.linalg.solve(hxx, jx[s].T @ psi[s]))
    u = np.array(u)
    bi = np.linalg.inv(bread)
    want = bi @ (8 / 7 * u.T @ u) @ bi
    np.testing.assert_allclose(cov_sw, want, rtol=1e-8)


def test_multistart_counts_the_starts_that_reach_the_best(qube2):
    from ripjax.identify.lm import fit_multistart, spread_starts

    truth = qube2._replace(b_p=2e-5)
    logs = [synthetic_log(truth, 9, duration=1.0)[0]]
    space = fit_space(qube2, ("J_p", "b_p"))
    starts = spread_starts(space, 3, seed=1)
    lo, hi = space.z_bounds()
    assert np.all(starts >= lo) and np.all(starts <= hi) and np.array_equal(starts[0], space.z0())
    res = fit_multistart(space, make_segments(logs, 50), 2e-3, n_starts=3, seed=1, explore_every=2)
    st = res.starts
    assert st["n"] == 3 and 1 <= st["reached_best"] <= 3 and st["distinct_optima"] >= 1 and res.converged


# ------------------------------------------------------------------ bad input (issue 28)
def test_cli_identify_refuses_the_same_log_as_training_and_heldout(synthetic_csvs, tmp_path, capsys):
    from ripjax.cli import main

    p = str(synthetic_csvs[0][0])
    assert main(["identify", "--data", p, "--heldout", p, "--fit", "b_p", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert "also given as --data" in err and len(err.splitlines()) == 1, err
    # a copy under another name is the same log too
    q = tmp_path / "copy.csv"
    q.write_bytes(Path(p).read_bytes())
    assert main(["identify", "--data", p, "--heldout", str(q), "--fit", "b_p", "--out", str(tmp_path / "o2")]) == 2
    err = capsys.readouterr().err.strip()
    assert "the same log as the training log" in err and len(err.splitlines()) == 1, err


def test_cli_identify_refuses_a_log_too_still_to_identify_a_field(tmp_path, capsys):
    """A pendulum that never moves (no voltage: the rig at rest) cannot identify J_p."""
    from ripjax.cli import main

    truth = ripjax.preset("qube2-courseware")
    lg, _ = synthetic_log(truth, 1, duration=1.5)
    lg = lg._replace(voltage=np.zeros_like(lg.voltage), theta=np.zeros_like(lg.theta), alpha=np.zeros_like(lg.alpha))
    _write_csv(tmp_path / "still.csv", lg)
    assert main(["identify", "--data", str(tmp_path / "still.csv"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert "--fit J_p: the logs are too still" in err and "encoder counts" in err and len(err.splitlines()) == 1, err


def test_an_interval_that_overflows_is_refused_in_one_line(qube2):
    """An unidentified log field's interval exp(z +- 1.96 se) overflows: refused, naming the field
    and the allowed standard error, not an OverflowError traceback."""
    from ripjax.identify import _check_intervals

    logs = [synthetic_log(qube2, 2, duration=0.6)[0]]
    res = fit(fit_space(qube2, ("b_p",)), make_segments(logs, 50), 2e-3, FitConfig(max_iter=3, rounds=1))
    bad = res._replace(cov_z=np.array([[1e6]]))
    assert math.isinf(bad.intervals()["b_p"][1])  # no OverflowError
    with pytest.raises(IdentifyError, match=r"--fit b_p: the logs do not identify it: its 95 % interval overflows") as e:
        _check_intervals(bad)
    assert len(str(e.value).splitlines()) == 1
    _check_intervals(res)  # an identified field passes
    lo, _ = res.space.z_bounds()
    _check_intervals(bad._replace(z=lo.copy()))  # one held on its bound is reported there, not refused


# ------------------------------------------------------------------ the model ladder (issue 28)
def test_ladder_committed_selection_is_the_default_fit():
    """docs/results/identify_ladder.json: the selected rung is DEFAULT_FIT, it converged, it is
    within the tolerance of the best converged rung, and it predicts the held-out trajectories at
    most 0.85 x the course-ware errors (the issue's target)."""
    from ripjax.identify import DEFAULT_FIT

    r = json.loads((ROOT / "docs/results/identify_ladder.json").read_text())
    assert not r["quick"] and len(r["train"]) == 80 and len(r["heldout"]) == 20
    assert not set(r["train"]) & set(r["heldout"])
    chosen = [x for x in r["rungs"] if x["name"] == r["selected"]][0]
    assert all(x["converged"] for x in r["rungs"]), [x["name"] for x in r["rungs"] if not x["converged"]]
    assert tuple(r["selected_fields"]) == tuple(DEFAULT_FIT) == tuple(chosen["fields"])
    assert chosen["converged"] and chosen["score"] <= 0.85
    best = min(x["score"] for x in r["rungs"])
    assert chosen["score"] <= best * (1 + r["tolerance"])
    assert all(len(x["fields"]) >= len(chosen["fields"]) for x in r["rungs"] if x["score"] <= best * (1 + r["tolerance"]))


@needs_data
def test_ladder_quick_mode_runs():
    sys.path.insert(0, str(ROOT / "experiments"))
    import identify_ladder

    r = identify_ladder.run(REAL, quick=True)
    assert [x["name"] for x in r["rungs"]] == [identify_ladder.RUNGS[i][0] for i in identify_ladder.QUICK]
    assert r["rungs"][0]["score"] == 1.0 and all(np.isfinite(x["score"]) for x in r["rungs"])
    assert "| model |" in identify_ladder.table(r)


def test_openloop_params_file_is_the_selected_fit():
    """docs/results/identify_qube2_openloop_params.json (the open-loop unit's candidate preset)
    is the ladder's selected fit on top of the course-ware values, and a valid --params file."""
    r = json.loads((ROOT / "docs/results/identify_ladder.json").read_text())
    chosen = [x for x in r["rungs"] if x["name"] == r["selected"]][0]
    p = ripjax.load_params(ROOT / "docs/results/identify_qube2_openloop_params.json")
    assert p == ripjax.preset("qube2-courseware")._replace(**chosen["values"])
    assert p.k_s > 0 and 0 < p.delay < 8e-3


def test_simulate_refuses_the_openloop_delay_in_one_line(capsys):
    """The open-loop unit's 3.7 ms delay is longer than the default 2 ms controller sample: the
    engine holds one previous command only (engine.check_delay), said in one line."""
    from ripjax.cli import main

    path = ROOT / "docs/results/identify_qube2_openloop_params.json"
    assert main(["simulate", "--params", str(path), "--controller", "lqr", "--duration", "0.5", "--json"]) == 2
    err = capsys.readouterr().err.strip()
    assert "'delay' must be <= the controller sample" in err and len(err.splitlines()) == 1, err


@needs_data
def test_multistart_quick_mode_runs():
    sys.path.insert(0, str(ROOT / "experiments"))
    import identify_multistart

    r = identify_multistart.run(REAL, quick=True)
    st = r["starts"]
    assert st["n"] == 3 and 1 <= st["reached_best"] <= 3 and 1 <= st["distinct_optima"] <= 3
    assert "starts reached the best cost" in identify_multistart.table(r)


def test_multistart_committed_result_converged():
    """docs/results/identify_multistart.json: the default fit from spread starts, the best refitted
    on all 80 trajectories converged, and every start's count is consistent."""
    r = json.loads((ROOT / "docs/results/identify_multistart.json").read_text())
    st = r["starts"]
    assert not r["quick"] and len(r["train"]) == 80 and r["final"]["converged"]
    assert 1 <= st["reached_best"] <= st["n"] == len(st["costs"]) and st["distinct_optima"] >= 1
    assert min(st["costs"]) == st["costs"][st["best"]]


def test_a_joint_fit_recovers_the_shared_fields_and_each_groups_own_delay(qube2):
    """Two 'set-ups' of one plant: logs at 2 ms with a 1.2 ms input delay and at 4 ms with
    3 ms. One joint fit (shared J_p, b_p, k_t; a delay per group) recovers the truth of both
    within its 95 % intervals, and each group's plant carries its own delay; a fit of one
    group alone cannot tell the two delays apart (it has one)."""
    from ripjax.identify import identify_joint

    truth = qube2._replace(b_p=2e-5, J_p=2.0e-5, k_t=0.034)
    a = [synthetic_log(truth._replace(delay=1.2e-3), 20 + i, duration=1.0, ts=2e-3)[0] for i in range(2)]
    b = [synthetic_log(truth._replace(delay=3e-3), 30 + i, duration=2.0, ts=4e-3)[0] for i in range(2)]
    r = identify_joint([a, b], qube2, labels=["fast", "slow"], fields=("J_p", "b_p", "k_t", "delay"))
    assert r.fit.converged, r.fit.reason
    assert r.fit.space.fields == ("J_p", "b_p", "k_t", "delay@fast", "delay@slow")
    assert r.fit.sigma.shape == (2, 2)
    ci = r.fit.intervals()
    for f in ("J_p", "b_p", "k_t"):
        assert ci[f][0] <= getattr(truth, f) <= ci[f][1], (f, ci[f], getattr(truth, f))
        assert getattr(r.params[0], f) == getattr(r.params[1], f) == getattr(r.shared, f)
    assert ci["delay@fast"][0] <= 1.2e-3 <= ci["delay@fast"][1], ci["delay@fast"]
    assert ci["delay@slow"][0] <= 3e-3 <= ci["delay@slow"][1], ci["delay@slow"]
    assert r.params[0].delay == pytest.approx(r.fit.values()["delay@fast"], rel=1e-12)
    assert r.params[1].delay == pytest.approx(r.fit.values()["delay@slow"], rel=1e-12)
    for lab in r.labels:  # scored per group: the fit predicts each better than the start
        assert r.errors_fit[lab]["100 ms"]["alpha"]["median"] < r.errors_start[lab]["100 ms"]["alpha"]["median"]


def test_a_joint_fit_of_one_group_is_the_fit(qube2):
    """fit_joint with one group whose fields are all shared is fit(), to round-off."""
    from ripjax.identify.lm import fit_joint

    logs = [synthetic_log(qube2._replace(b_p=2e-5), 7, duration=0.8)[0]]
    space = fit_space(qube2, ("b_p", "k_t"))
    seg = make_segments(logs, 50)
    cfg = FitConfig(max_iter=10, rounds=1)
    one, joint = fit(space, seg, 2e-3, cfg), fit_joint(space, [(space, seg, 2e-3, np.arange(2))], cfg)
    np.testing.assert_array_equal(one.z, joint.z)
    np.testing.assert_array_equal(one.cov_z, joint.cov_z)


def test_identify_joint_refusals_name_the_option(qube2):
    from ripjax.identify import identify_joint

    logs = [synthetic_log(qube2, 1, duration=0.5)[0]]
    for kw, words in [(dict(labels=["a", "b"]), "one label per group"), (dict(labels=["a@b"]), "free of '@'"),
                      (dict(labels=["a"], own=("c_a",)), "own field 'c_a'")]:
        with pytest.raises(IdentifyError, match=words):
            identify_joint([logs], qube2, fields=("b_p", "k_t"), **kw)


# ------------------------------------------------------------------ unit-to-unit (issue 28, item 4)
@needs_data
def test_units_quick_mode_runs():
    sys.path.insert(0, str(ROOT / "experiments"))
    import identify_units

    r = identify_units.run(REAL, quick=True)
    assert set(r["units"]) == set(identify_units.UNITS)
    assert r["scores"]["qube2-courseware"]["openloop"] == 1.0 and r["scores"][identify_units.REFERENCE]["swingup"] == 1.0
    assert all(np.isfinite([s["openloop"], s["swingup"]]).all() for s in r["scores"].values())
    assert {f for f in r["joint"]["values"] if "@" in f} == {f"{f}@{u}" for u in identify_units.UNITS
                                                             for f in identify_units.OWN}  # fmt: skip
    assert "| field |" in identify_units.markdown(r)


def test_units_committed_fits_converged_and_the_dist_preset_is_theirs():
    """docs/results/identify_units.json: both units' fits and the joint fit converged (a
    non-converged fit fails here), the ``qube2-units`` preset is the TOML the script derives
    from the committed intervals, and each range spans both units' values."""
    sys.path.insert(0, str(ROOT / "experiments"))
    import identify_units
    from ripjax.distributions import dist_preset, dist_preset_text

    r = json.loads((ROOT / "docs/results/identify_units.json").read_text())
    assert not r["quick"] and len(r["train_openloop"]) == 80 and len(r["swingup"]) == 3
    for fit in (*r["units"].values(), r["joint"], r["joint_shared_spring"], *(x["fit"] for x in r["preset_fit"]["scan"])):
        assert fit["converged"], fit["stopped"]
    assert dist_preset_text("qube2-units") == r["dist_toml"] == identify_units.dist_toml(r["units"])
    d = dist_preset("qube2-units").resolve(ripjax.preset("qube2")).dists
    for f in identify_units.DIST_FIELDS:
        lo, hi = d[f"plant.{f}"].low, d[f"plant.{f}"].high
        for u in identify_units.UNITS:
            assert lo <= r["units"][u]["values"][f] * (1 + 1e-2) and r["units"][u]["values"][f] <= hi * (1 + 1e-2), (f, u)


def test_a_group_weighted_2_counts_as_its_logs_given_twice(qube2):
    """fit_joint's weights: weight 2 on a group is the same fit as that group's segments
    entered twice (the same cost for every z and states), to the solver's tolerance."""
    from ripjax.identify.lm import fit_joint

    truth = qube2._replace(b_p=2e-5, k_t=0.035)
    a = make_segments([synthetic_log(truth, 11, duration=0.6)[0]], 50)
    b = make_segments([synthetic_log(truth._replace(k_t=0.040), 12, duration=0.6)[0]], 50)  # a different unit
    space = fit_space(qube2, ("b_p", "k_t"))
    cfg = FitConfig(max_iter=30, rounds=2)
    grp = lambda seg: (space, seg, 2e-3, np.arange(2))  # noqa: E731
    weighted = fit_joint(space, [grp(a), grp(b)], cfg, weights=[1.0, 2.0])
    twice = fit_joint(space, [grp(a), grp(b), grp(b)], cfg)
    plain = fit_joint(space, [grp(a), grp(b)], cfg)
    assert weighted.converged and twice.converged
    np.testing.assert_allclose(weighted.z, twice.z, rtol=0, atol=1e-6)
    # and the weight matters: k_t moves towards group b's 0.040
    assert weighted.values()["k_t"] > plain.values()["k_t"] + 1e-4
    with pytest.raises(ValueError, match="one positive, finite weight per group"):
        fit_joint(space, [grp(a), grp(b)], cfg, weights=[1.0, 0.0])


def test_a_joint_fits_group_view_is_that_groups_plant_and_covariance_block(qube2):
    """JointIdentification.group_fit: the shared fields and the group's own, named as plant
    fields, the covariance block of exactly those, and a posterior file that parses."""
    from ripjax.distributions import parse_dist
    from ripjax.identify import identify_joint
    from ripjax.identify.report import posterior_toml
    import tomllib

    a = [synthetic_log(qube2._replace(delay=1e-3), 41, duration=0.8)[0]]
    b = [synthetic_log(qube2._replace(delay=1.5e-3), 42, duration=0.8)[0]]
    r = identify_joint([a, b], qube2, labels=["x", "y"], fields=("b_p", "k_t", "delay"), cfg=FitConfig(max_iter=20))
    g = r.group_fit("y")
    assert g.space.fields == ("b_p", "k_t", "delay") and g.params == r.params[1]
    j = [r.fit.space.fields.index(f) for f in ("b_p", "k_t", "delay@y")]
    np.testing.assert_array_equal(g.cov_z, r.fit.cov_z[np.ix_(j, j)])
    assert g.values()["delay"] == pytest.approx(r.params[1].delay, rel=1e-12)
    parse_dist(tomllib.loads(posterior_toml(g)))
    with pytest.raises(IdentifyError, match="no group 'z'"):
        r.group_fit("z")


def test_the_qube2_posterior_is_the_preset_fits_and_centred_on_the_preset():
    """docs/results/identify_units_qube2_posterior.toml is the text the full run wrote from the
    preset fit, parses as a distribution, and its mean is the qube2 preset (to its 4 digits)."""
    import tomllib

    from ripjax.distributions import parse_dist

    r = json.loads((ROOT / "docs/results/identify_units.json").read_text())
    text = (ROOT / "docs/results/identify_units_qube2_posterior.toml").read_text()
    assert text == r["preset_fit"]["posterior_toml"]
    table = tomllib.loads(text)
    parse_dist(table).resolve(ripjax.preset("qube2"))
    mv, p = table["mvnormal"], ripjax.preset("qube2")
    assert set(mv["fields"]) <= set(r["preset_fit"]["values"]) and len(mv["fields"]) >= 5
    for f, lg, m in zip(mv["fields"], mv["log"], mv["mean"]):
        v = math.exp(m) if lg else m
        assert v == pytest.approx(getattr(p, f), rel=1e-3), f
