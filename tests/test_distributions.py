"""Distribution files: parsing, refusals, the draws against their closed forms, the derived
geometry rule, and the vectorized rejection rules against ripjax.params.validate_params."""

import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ripjax
from ripjax.distributions import (
    DIST_PRESETS,
    Choice,
    DistributionError,
    Grid,
    LogUniform,
    Normal,
    Uniform,
    dist_preset,
    load_dist,
    parse_dist,
    variable_key,
)
from ripjax.params import FIELDS, ParamsError, params_to_dict, validate_params


def draw(spec_dict, n=4000, base=None, seed=0):
    """``n`` samples of a spec (dict form), as {name: array}, plus the resolved spec."""
    base = base or ripjax.preset("qube2-courseware")
    rs = parse_dist(spec_dict).resolve(base)
    root = jax.random.key(seed)

    def one(i):
        return rs.sample(jax.random.fold_in(root, i), i)

    return jax.tree_util.tree_map(np.asarray, jax.jit(jax.vmap(one))(jnp.arange(n))), rs


# ------------------------------------------------------------------ parsing and refusals


@pytest.mark.parametrize(
    "data, match",
    [
        ({"plant": {"m_pp": 1.0}}, "unknown field 'plant.m_pp'"),
        ({"plant": {"m_p": {"dist": "normal", "mean": 0.02, "std": -0.01}}}, r"plant.m_p: std \(standard deviation\) must be > 0, got -0.01"),
        ({"plant": {"m_p": {"dist": "normal", "mean": 0.02, "std": 0.0}}}, "std"),
        ({"plant": {"m_p": {"dist": "lognormal", "median": 0.02, "sigma": -1}}}, "plant.m_p: sigma"),
        ({"x0": {"beta": 1.0}}, "unknown field 'x0.beta'"),
        ({"sensor": {"noise": 1.0}}, "unknown field 'sensor.noise'"),
        ({"plants": {"m_p": 1.0}}, r"unknown table \[plants\]"),
        ({"m_p": 1.0}, "unknown field 'm_p' at top level"),
        ({"plant": {"m_p": {"dist": "gauss", "mean": 1}}}, "unknown dist 'gauss'"),
        ({"plant": {"m_p": {"dist": "uniform", "low": 1}}}, "needs key 'high'"),
        ({"plant": {"m_p": {"dist": "uniform", "low": 1, "high": 2, "mean": 3}}}, "unknown key 'mean'"),
        ({"plant": {"m_p": {"dist": "uniform", "low": 2, "high": 1}}}, "low must be < high"),
        ({"plant": {"m_p": {"dist": "loguniform", "low": 0, "high": 1}}}, "loguniform needs low > 0"),
        ({"plant": {"m_p": {"low": 0, "high": 1}}}, "missing key 'dist'"),
        ({"plant": {"m_p": "heavy"}}, "must be a number"),
        ({"plant": {"m_p": {"dist": "choice", "values": []}}}, "non-empty list"),
        ({"plant": {"m_p": {"dist": "grid", "low": 1, "high": 2}}}, "missing 'num'"),
        ({"plant": {"m_p": {"dist": "grid", "low": 1, "high": 2, "num": 0}}}, "num must be an integer >= 1"),
        ({"plant": {"m_p": {"dist": "normal", "mean": 0, "std": 1, "low": 50}}}, "holds no probability"),
        ({"x0": {"alpha": {"dist": "relative", "pct": 10}}}, "only for plant fields"),
        ({"x0": {"alpha": 0.1, "tilt": 0.1}}, "not both"),
        ({"extends": "nope"}, "extends must name a preset"),
    ],
)
def test_bad_input_is_refused_with_a_message_that_names_it(data, match):
    with pytest.raises(DistributionError, match=match):
        parse_dist(data)


def test_disturbance_needs_an_amplitude():
    with pytest.raises(DistributionError, match="needs 'amplitude'"):
        parse_dist({"disturbance": {"start": 1.0}}).resolve(ripjax.preset("qube2"))


def test_load_dist_reads_toml_and_names_the_file(tmp_path):
    f = tmp_path / "d.toml"
    f.write_text('[plant]\nm_p = { dist = "uniform", low = 0.01, high = 0.03 }\n')
    spec = load_dist(f)
    assert spec.names() == ("plant.m_p",)
    f.write_text("[plant]\nm_p = [")
    with pytest.raises(DistributionError, match="not valid TOML"):
        load_dist(f)
    f.write_text("[plant]\nfoo = 1\n")
    with pytest.raises(DistributionError, match=f"{f}: unknown field 'plant.foo'"):
        load_dist(f)
    with pytest.raises(DistributionError, match="cannot read"):
        load_dist(tmp_path / "missing.toml")


def test_presets_parse_and_extend():
    for name in DIST_PRESETS:
        dist_preset(name)
    th = dist_preset("thesis").resolve(ripjax.preset("qube2")).dists
    assert th["plant.m_a"] == LogUniform(0.06, 3.0) and th["plant.m_p"] == LogUniform(0.005, 2.5)
    assert th["plant.l_a"] == Uniform(0.1, 0.4) and th["plant.l_p"] == Uniform(0.08, 0.35)
    q = ripjax.preset("qube2")
    tol = dist_preset("qube2-tolerances").resolve(q).dists
    assert tol["plant.R_m"] == Uniform(q.R_m * 0.8, q.R_m * 1.2)
    assert tol["plant.m_p"].low == pytest.approx(0.9 * q.m_p) and tol["plant.l_a"].high == pytest.approx(1.1 * q.l_a)
    assert tol["plant.b_p"] == LogUniform(1e-5, 5e-4)  # identified (literature) .. published
    ext = parse_dist({"extends": "thesis", "plant": {"m_a": 0.1}}).resolve(q).dists
    assert ext["plant.m_a"].value == 0.1 and ext["plant.m_p"] == LogUniform(0.005, 2.5)
    with pytest.raises(DistributionError, match="unknown distribution preset"):
        dist_preset("nope")


# ------------------------------------------------------------------ draws


def test_uniform_loguniform_choice_draws():
    v, _ = draw({
        "plant": {"m_p": {"dist": "uniform", "low": 0.01, "high": 0.05},
                  "m_a": {"dist": "loguniform", "low": 0.06, "high": 3.0}},
        "x0": {"tilt": {"dist": "choice", "values": [-0.2, 0.1, 0.3]}},
    })  # fmt: skip
    m = v["plant.m_p"]
    assert m.min() >= 0.01 and m.max() <= 0.05 and abs(m.mean() - 0.03) < 0.001
    la = np.log(v["plant.m_a"])
    assert la.min() >= math.log(0.06) - 1e-12 and la.max() <= math.log(3.0) + 1e-12
    assert abs(la.mean() - 0.5 * (math.log(0.06) + math.log(3.0))) < 0.05
    vals, counts = np.unique(v["x0.tilt"], return_counts=True)
    np.testing.assert_allclose(vals, [-0.2, 0.1, 0.3])
    assert np.all(np.abs(counts / counts.sum() - 1 / 3) < 0.03)


def test_truncated_normal_is_redrawn_not_clipped():
    v, _ = draw({"plant": {"b_p": {"dist": "normal", "mean": 0.0, "std": 1e-3, "low": 0.0}}})
    b = v["plant.b_p"]
    assert b.min() >= 0.0
    assert np.mean(b == 0.0) < 1e-3  # no mass piled up at the bound
    # half-normal: mean sigma sqrt(2/pi)
    assert abs(b.mean() - 1e-3 * math.sqrt(2 / math.pi)) < 4e-5


def test_lognormal_and_relative_normal():
    v, rs = draw({"plant": {"m_p": {"dist": "lognormal", "median": 0.02, "sigma": 0.5},
                            "R_m": {"dist": "relative", "pct": 10, "shape": "normal"}}})  # fmt: skip
    assert abs(np.median(v["plant.m_p"]) / 0.02 - 1) < 0.05
    assert abs(np.log(v["plant.m_p"]).std() - 0.5) < 0.03
    q = ripjax.preset("qube2")
    assert rs.dists["plant.R_m"] == Normal(q.R_m, 0.1 * q.R_m)
    assert abs(v["plant.R_m"].mean() / q.R_m - 1) < 0.01 and abs(v["plant.R_m"].std() / q.R_m - 0.1) < 0.01


def test_grid_is_full_factorial_in_c_order():
    v, rs = draw({"plant": {"m_p": {"dist": "grid", "values": [0.01, 0.02, 0.03]},
                            "m_a": {"dist": "grid", "low": 0.1, "high": 1.0, "num": 2, "log": True}}}, n=12)  # fmt: skip
    assert rs.n_cells == 6
    # canonical order: m_p before m_a, so m_a varies fastest; index i takes cell i mod 6
    np.testing.assert_allclose(v["plant.m_p"][:6], [0.01, 0.01, 0.02, 0.02, 0.03, 0.03])
    np.testing.assert_allclose(v["plant.m_a"][:6], [0.1, 1.0] * 3)
    np.testing.assert_array_equal(v["plant.m_p"][6:], v["plant.m_p"][:6])
    assert isinstance(rs.dists["plant.m_p"], Grid) and isinstance(parse_dist({"x0": {"alpha": {"dist": "choice", "values": [1]}}}).entries[0][1], Choice)


def test_an_entry_keeps_its_draws_when_others_are_added():
    a, _ = draw({"plant": {"m_p": {"dist": "uniform", "low": 0.01, "high": 0.05}}}, n=64)
    b, _ = draw({"plant": {"m_p": {"dist": "uniform", "low": 0.01, "high": 0.05},
                           "R_m": {"dist": "relative", "pct": 20}}, "x0": {"alpha": 0.1}}, n=64)  # fmt: skip
    np.testing.assert_array_equal(a["plant.m_p"], b["plant.m_p"])
    assert variable_key("plant.m_p") != variable_key("plant.m_a")


# ------------------------------------------------------------------ derived geometry


def test_derived_geometry_keeps_the_shape_of_each_link():
    q = ripjax.preset("qube2-courseware")
    v, rs = draw({"plant": {"l_p": {"dist": "uniform", "low": 0.1, "high": 0.2},
                            "m_p": {"dist": "uniform", "low": 0.01, "high": 0.05},
                            "m_a": {"dist": "uniform", "low": 0.05, "high": 0.2}}}, n=256)  # fmt: skip
    assert rs.derived == ("plant.l_1", "plant.J_p", "plant.J_a")
    lp, mp, ma = v["plant.l_p"], v["plant.m_p"], v["plant.m_a"]
    np.testing.assert_allclose(v["plant.l_1"], lp / 2, rtol=1e-14)  # qube2: uniform rod, l_1 = l_p / 2
    np.testing.assert_allclose(v["plant.J_p"], mp * lp**2 / 12, rtol=1e-12)  # and J_p = m l^2 / 12
    np.testing.assert_allclose(v["plant.J_a"], q.J_a * ma / q.m_a, rtol=1e-14)  # l_a unchanged


def test_sampled_inertia_and_l1_are_not_overridden():
    v, rs = draw({"plant": {"l_p": {"dist": "uniform", "low": 0.1, "high": 0.2}, "l_1": 0.05, "J_p": 1e-4}}, n=16)
    assert rs.derived == ()
    np.testing.assert_array_equal(v["plant.l_1"], 0.05)
    np.testing.assert_array_equal(v["plant.J_p"], 1e-4)


# ------------------------------------------------------------------ rejection rules


def _check(rs, values: dict):
    p = ripjax.PlantParams(**{f: jnp.asarray(values[f], jnp.float64) for f in FIELDS})
    ok, code = rs.check(p, jnp.zeros(4), {})
    return bool(ok), int(code)


@pytest.mark.parametrize("field", FIELDS)
@pytest.mark.parametrize("value", [-1.0, 0.0, 0.5, 1.0, 1.5, math.nan, math.inf])
def test_vectorized_rules_agree_with_validate_params(field, value):
    rs = parse_dist({}).resolve(ripjax.preset("qube2"))
    d = params_to_dict(ripjax.preset("qube2"))
    d[field] = value
    if field == "l_p" and 0 < value < d["l_1"]:
        d["l_1"] = value  # keep l_1 <= l_p apart from the rule tested
    try:
        validate_params(d)
        expected = True
    except ParamsError:
        expected = False
    ok, code = _check(rs, d)
    assert ok == expected
    if not ok:
        assert rs.rules()[code].startswith(f"plant.{field} ") or rs.rules()[code] == "plant.l_1 must be <= plant.l_p"


def test_l1_longer_than_the_rod_is_rejected_and_named():
    rs = parse_dist({}).resolve(ripjax.preset("qube2"))
    d = params_to_dict(ripjax.preset("qube2"))
    d["l_1"] = d["l_p"] * 1.01
    ok, code = _check(rs, d)
    assert not ok and rs.rules()[code] == "plant.l_1 must be <= plant.l_p"


def test_negative_masses_are_rejected_not_clipped():
    v, rs = draw({"plant": {"m_p": {"dist": "normal", "mean": 0.01, "std": 0.01}}}, n=2000)
    ok, code = jax.vmap(lambda m: rs.check(rs.plant({"plant.m_p": m}), jnp.zeros(4), {}))(v["plant.m_p"])
    ok, code = np.asarray(ok), np.asarray(code)
    neg = v["plant.m_p"] <= 0
    assert 0.1 < neg.mean() < 0.2  # P(N(1, 1) <= 0) = 0.159
    np.testing.assert_array_equal(ok, ~neg)
    assert set(np.asarray(rs.rules(), dtype=object)[code[~ok]]) == {"plant.m_p must be > 0"}
    assert v["plant.m_p"].min() < 0  # the values are kept as drawn


def test_mvnormal_draws_have_the_file_s_mean_and_covariance(tmp_path):
    """Samples of a [mvnormal] table: ln of log fields and the linear fields jointly normal
    with the given mean and covariance (checked on 20 000 draws), other entries untouched."""
    from ripjax.distributions import load_dist, mvnormal_toml

    mean = [np.log(4e-5), np.log(2e-5), 3e-5]
    sd = np.array([0.02, 0.3, 1e-5])
    corr = np.array([[1.0, 0.6, -0.3], [0.6, 1.0, 0.2], [-0.3, 0.2, 1.0]])
    cov = corr * np.outer(sd, sd)
    f = tmp_path / "post.toml"
    f.write_text(mvnormal_toml(["J_p", "b_p", "c_p"], [True, True, False], mean, cov)
                 + '\n[plant]\nm_p = { dist = "uniform", low = 0.02, high = 0.03 }\n')
    spec = load_dist(f).resolve(ripjax.preset("qube2"))
    n = 20000
    key = jax.random.key(3)
    vals = jax.jit(jax.vmap(lambda i: spec.sample(jax.random.fold_in(key, i), i)))(jnp.arange(n))
    z = np.stack([np.log(vals["plant.J_p"]), np.log(vals["plant.b_p"]), np.asarray(vals["plant.c_p"])], axis=1)
    se = sd / np.sqrt(n)
    assert np.all(np.abs(z.mean(0) - mean) < 5 * se)
    np.testing.assert_allclose(np.corrcoef(z.T), corr, atol=0.03)
    np.testing.assert_allclose(z.std(0), sd, rtol=0.03)
    assert abs(np.corrcoef(z[:, 0], np.asarray(vals["plant.m_p"]))[0, 1]) < 0.03  # independent entry


@pytest.mark.parametrize("table, words", [
    ('fields = ["J_p"]\nlog = [true]\nmean = [1.0]\ncov = [[-1.0]]', "positive definite"),
    ('fields = ["J_q"]\nlog = [true]\nmean = [1.0]\ncov = [[1.0]]', "unknown plant field 'J_q'"),
    ('fields = ["J_p", "b_p"]\nlog = [true]\nmean = [1.0, 1.0]\ncov = [[1.0, 0], [0, 1.0]]', "log must be a list of 2"),
    ('fields = ["J_p"]\nlog = [true]\nmean = [1.0]', "missing key 'cov'"),
])
def test_mvnormal_refusals_name_the_key(tmp_path, table, words):
    from ripjax.distributions import DistributionError, load_dist

    f = tmp_path / "bad.toml"
    f.write_text("[mvnormal]\n" + table + "\n")
    with pytest.raises(DistributionError, match=re.escape(words)):
        load_dist(f)
