"""The gray-box option (ripjax/identify/graybox.py, ``ripjax identify --residual``) on
synthetic logs whose truth has a mechanism the fitted model lacks (an arm spring): the
residual learns that mechanism's acceleration, predicts a log it never saw better than the
physics alone, and its plant file is taken by simulate and refused by export."""

import json

import jax.numpy as jnp
import numpy as np
import pytest

import ripjax
from ripjax.data import load_log
from ripjax.identify.graybox import ResidualConfig, fit_residual
from ripjax.identify.space import IdentifyError
from ripjax.identify.synthetic import synthetic_log
from ripjax.identify.validate import prediction_errors, summarize_errors
from ripjax.integrate import derivative

TS = 8e-3
TRUTH = ripjax.preset("qube2-courseware")._replace(k_s=0.02)
START = TRUTH._replace(k_s=0.0)  # the model without the spring


@pytest.fixture(scope="module")
def csvs(tmp_path_factory):
    d = tmp_path_factory.mktemp("spring")
    paths = []
    for i in range(6):
        lg = synthetic_log(TRUTH, 70 + i, duration=3.0, ts=TS, amplitude=3.0, x0=(0.0, 0.0, 0.2, 0.0))[0]
        paths.append(d / f"run{i}.csv")
        np.savetxt(paths[-1], np.stack([lg.t, lg.theta, lg.alpha, lg.voltage], 1), delimiter=",",
                   header="t,theta,alpha,voltage", comments="")  # fmt: skip
    return paths


@pytest.fixture(scope="module")
def run(csvs, tmp_path_factory):
    """``ripjax identify --residual`` on 5 logs (the last of them the residual's early
    stopping), the sixth held out."""
    import contextlib
    import io

    from ripjax.cli import main

    out = tmp_path_factory.mktemp("id") / "id"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["identify", "--data", *map(str, csvs), "--holdout", "1", "--preset", "qube2-courseware",
                   "--fit", "b_p", "--residual", "8", "--residual-steps", "300", "--seed", "3", "--out", str(out)])
    assert rc == 0
    return out, buf.getvalue()


@pytest.mark.slow
def test_the_residual_learns_the_missing_spring_and_predicts_an_unseen_log_better(run, csvs):
    out, text = run
    rep = json.loads((out / "report.json").read_text())
    g = rep["graybox"]
    gray, phys = ripjax.load_params(out / "graybox.json"), ripjax.load_params(out / "params.json")
    assert g["kept"] and g["validation_cost"] < 0.5 * g["validation_cost_physics"]
    assert phys.residual is None and gray._replace(residual=None) == phys  # the residual sits on the physical fit
    assert rep["data"]["heldout"] == ["run5.csv"] and len(g["train"]) == 4 and g["validation"] == ["run4.csv"]
    held = [load_log(csvs[5])]
    e_phys = prediction_errors(phys, held, TS, horizons=(0.048, 0.096))
    e_gray = prediction_errors(gray, held, TS, horizons=(0.048, 0.096))
    for h in (0.048, 0.096):
        assert np.median(e_gray[h][:, 0]) < 0.6 * np.median(e_phys[h][:, 0])  # theta: where the spring acts
    # what the report says is what the file predicts
    e = summarize_errors(prediction_errors(gray, held, TS))
    assert e["50 ms"]["theta"]["median"] == pytest.approx(g["errors"]["50 ms"]["theta"]["median"], rel=1e-9)
    assert "gray-box" in text and "Gray-box" in (out / "report.md").read_text()
    # the learned arm acceleration is the missing spring's, state by state (physics against physics)
    rng = np.random.default_rng(0)
    xs = np.stack([rng.uniform(-0.6, 0.6, 200), rng.uniform(-3, 3, 200), rng.uniform(-0.5, 0.5, 200),
                   rng.uniform(-5, 5, 200)], axis=1)  # fmt: skip
    v = rng.uniform(-3, 3, 200)

    def arm_acc(p, x, u):
        return float(derivative(p, tuple(jnp.asarray(a) for a in x), u, 0.0)[1])

    true = [arm_acc(TRUTH, x, u) - arm_acc(phys, x, u) for x, u in zip(xs, v)]
    got = [arm_acc(gray, x, u) - arm_acc(phys, x, u) for x, u in zip(xs, v)]
    assert np.corrcoef(true, got)[0, 1] > 0.9


@pytest.mark.slow
def test_gray_box_plant_files_simulate_and_are_refused_by_export(run, tmp_path, capsys):
    from ripjax.cli import main

    out, _ = run
    assert main(["simulate", "--params", str(out / "graybox.json"), "--controller", "lqr", "--duration", "0.3",
                 "--json"]) == 0  # fmt: skip
    capsys.readouterr()
    assert main(["simulate", "--print-config", "lqr"]) == 0
    (tmp_path / "lqr.toml").write_text(capsys.readouterr().out)
    assert main(["export", str(tmp_path / "lqr.toml"), "--controller", "lqr", "--params", str(out / "graybox.json"),
                 "--lang", "python", "--out", str(tmp_path / "ex")]) == 2  # fmt: skip
    err = capsys.readouterr().err
    assert "gray-box" in err and len(err.strip().splitlines()) == 1 and not (tmp_path / "ex").exists()


@pytest.mark.slow
def test_the_same_seed_gives_the_same_residual(run, csvs):
    logs = [load_log(p) for p in csvs[:5]]  # the run's windows: its programs, no compilation
    phys = ripjax.load_params(run[0] / "params.json")
    cfg = ResidualConfig(hidden=8, steps=40, eval_every=20, seed=3)
    a, b = fit_residual(logs, phys, cfg), fit_residual(logs, phys, cfg)
    for x, y in zip(a.residual, b.residual):
        np.testing.assert_array_equal(x, y)
    assert a.history == b.history
    other = fit_residual(logs, phys, cfg._replace(seed=4))
    assert not np.array_equal(other.residual.W1, a.residual.W1)


def test_refusals_name_the_setting(csvs):
    logs = [load_log(p) for p in csvs[:3]]
    cfg = ResidualConfig(steps=1)
    with pytest.raises(IdentifyError, match="at least 2 training logs"):
        fit_residual(logs[:1], START, cfg)
    with pytest.raises(IdentifyError, match="residual validation must be in"):
        fit_residual(logs, START, cfg._replace(validation=1.0))
    with pytest.raises(IdentifyError, match="residual steps must be an integer"):
        fit_residual(logs, START, cfg._replace(steps=-1))


# ------------------------------------------------------------------ on the real open-loop logs
ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]


def _experiment():
    import sys

    sys.path.insert(0, str(ROOT / "experiments"))
    import identify_graybox

    return identify_graybox


@pytest.mark.slow
def test_graybox_experiment_quick_mode_runs():
    from ripjax.data import shared_realdata_dir

    d = shared_realdata_dir()
    if d is None or not (d / "qube2_prbs_proffit_train").is_dir():
        pytest.skip("../shared/realdata/qube2_prbs_proffit_train is not here")
    ex = _experiment()
    r = ex.run(d, quick=True)
    assert [m["base"] for m in r["models"]] == [b for b, _ in ex.BASES]
    for m in r["models"]:
        assert np.isfinite(m["physics"]["score"]) and np.isfinite(m["graybox"]["score"])
        assert m["validation_cost"] <= m["validation_cost_physics"]  # early stopping keeps the best, physics included
    assert "| physical fit |" in ex.table(r)


def test_graybox_committed_results_are_the_plant_file_and_the_markdown():
    """docs/results/identify_graybox.json: trained on 0-79 (early stopping on 72-79), scored
    on 80-99; its markdown is what the script writes from it; the committed gray-box plant is
    the selected physical fit with the JSON's residual, and predicts as reported."""
    ex = _experiment()
    r = json.loads((ROOT / "docs/results/identify_graybox.json").read_text())
    assert not r["quick"] and len(r["train"]) == 80 and len(r["heldout"]) == 20 and not set(r["train"]) & set(r["heldout"])
    sel = [m for m in r["models"] if m["base"] == "selected"][0]
    assert sel["validation"] == r["train"][72:] and sel["train"] == r["train"][:72]
    assert (ROOT / "docs/results/identify_graybox.md").read_text() == ex.table(r)
    p = ripjax.load_params(ROOT / "docs/results/identify_qube2_openloop_graybox.json")
    assert p._replace(residual=None) == ex.ladder_fit(sel["rung"])
    if sel["kept"]:
        np.testing.assert_array_equal(np.asarray(p.residual.W1), np.asarray(sel["residual"]["W1"]))
    # the gray-box does not win by hiding the ladder's spring: on the selected fit (which has
    # the spring) its arm acceleration does not follow theta; on the viscous fit it does
    vis = [m for m in r["models"] if m["base"] == "viscous"][0]
    assert abs(sel["learned"]["arm"]["theta"]) < 0.3 < abs(vis["learned"]["arm"]["theta"])
