"""The learned residual in the plant (ripjax/residual.py): off is the physics bit for bit,
a zero residual changes nothing, a residual acts in every path that steps the plant, and
its file table is validated."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ripjax
from ripjax.batch import rollout_batch
from ripjax.controllers.feedforward import parse_input_spec
from ripjax.dynamics import vector_field
from ripjax.integrate import derivative
from ripjax.params import ParamsError, load_params, params_to_dict
from ripjax.residual import (
    Residual,
    ResidualError,
    init_residual,
    residual_accelerations,
    residual_from_dict,
    residual_to_dict,
)

P = ripjax.preset("qube2")
X = (0.3, -1.2, 2.5, 4.0)


def _live(hidden=8, seed=1):
    """A residual with a non-zero output layer."""
    r = init_residual(jax.random.key(seed), hidden)
    k = jax.random.key(seed + 100)
    return r._replace(W2=0.3 * jax.random.normal(k, r.W2.shape, jnp.float64), b2=jnp.array([0.05, -0.1]))


def test_accelerations_are_the_mlp_written_out():
    r = _live()
    v = 3.0
    f = np.array([X[0], X[1], np.sin(X[2]), np.cos(X[2]), X[3], v]) / np.asarray(r.feature_scale)
    h = np.tanh(np.asarray(r.W1) @ f + np.asarray(r.b1))
    want = (np.asarray(r.W2) @ h + np.asarray(r.b2)) * np.asarray(r.accel_scale)
    got = residual_accelerations(r, tuple(jnp.float64(x) for x in X), jnp.float64(v))
    np.testing.assert_allclose(np.array(got), want, rtol=1e-12)


def test_zero_residual_changes_nothing_and_a_live_one_adds_its_accelerations():
    x = tuple(jnp.float64(a) for a in X)
    phys = derivative(P, x, 2.0, 0.0)
    zero = derivative(P._replace(residual=init_residual(jax.random.key(0), 8)), x, 2.0, 0.0)
    assert all(float(a) == float(b) for a, b in zip(phys, zero))  # exactly: + 0.0
    r = _live()
    live = derivative(P._replace(residual=r), x, 2.0, 0.0)
    d1, d2 = residual_accelerations(r, x, jnp.clip(2.0 + P.V_off, -P.V_max, P.V_max))
    np.testing.assert_allclose([live[1] - phys[1], live[3] - phys[3]], [d1, d2], rtol=1e-12, atol=1e-12)
    assert live[0] == phys[0] and live[2] == phys[2]
    # the vector field (linearization, trajopt) sees the same plant, batched states too
    xb = jnp.array([X, X])
    vf = vector_field(P._replace(residual=r), xb, 2.0)
    np.testing.assert_allclose(vf[0], np.array(live), rtol=1e-12)
    np.testing.assert_allclose(vf[1], vf[0], rtol=0)


@pytest.mark.slow
def test_batched_rollouts_of_gray_box_plants_equal_single_ones():
    r = _live()
    cfg = ripjax.RolloutConfig(duration=0.3, dt=2e-3, ctrl_every=1, save_every=5)
    ctrl, g = parse_input_spec("sine:3@2", 0.3)
    masses = np.array([0.02, 0.024, 0.03])
    plants = P._replace(m_p=masses, residual=r)  # the residual shared by the batch
    x0 = jnp.array([0.0, 0.0, 0.4, 0.0])
    res = rollout_batch(plants, ctrl, g, x0, cfg)
    phys = rollout_batch(P._replace(m_p=masses), ctrl, g, x0, cfg)
    assert not np.allclose(res.trajectory.x, phys.trajectory.x, atol=1e-6)  # the residual acted
    for i, m in enumerate(masses):
        one = ripjax.rollout(P._replace(m_p=float(m), residual=r), ctrl, g, x0, cfg)
        np.testing.assert_allclose(res.trajectory.x[i], one.trajectory.x, rtol=1e-10, atol=1e-12)


def test_parameter_file_round_trip_and_refusals(tmp_path):
    r = _live()
    d = params_to_dict(P._replace(residual=r))
    assert set(d) == set(ripjax.params.FIELDS) | {"residual"}
    f = tmp_path / "gray.json"
    f.write_text(json.dumps(d))
    back = load_params(f)
    for a, b in zip(back.residual, r):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert back._replace(residual=None) == P._replace(residual=None)
    assert "residual" not in params_to_dict(P)  # a physical plant's file is unchanged
    bad = dict(d, residual={**d["residual"], "W1": d["residual"]["W1"][:-1]})
    f.write_text(json.dumps(bad))
    with pytest.raises(ParamsError) as e:
        load_params(f)
    assert "residual.W1" in str(e.value) and "shape" in str(e.value)
    with pytest.raises(ResidualError, match="unknown residual entry 'W3'"):
        residual_from_dict({**d["residual"], "W3": [1.0]})
    with pytest.raises(ResidualError, match="residual.b2 must be finite"):
        residual_from_dict({**d["residual"], "b2": [float("nan"), 0.0]})
    with pytest.raises(ResidualError, match="accel_scale must be > 0"):
        residual_from_dict({**d["residual"], "accel_scale": [1.0, 0.0]})
    assert isinstance(residual_from_dict(residual_to_dict(r)), Residual)


@pytest.mark.slow
def test_a_sweep_over_a_gray_box_nominal_plant_carries_the_residual():
    from ripjax.closed_loop import build
    from ripjax.distributions import parse_dist
    from ripjax.sweep.runner import run_sweep

    r = _live()
    dist = parse_dist({"plant": {"m_p": {"dist": "uniform", "low": 0.022, "high": 0.026}}})
    spec = dist.resolve(P._replace(residual=r))
    hash(spec)  # a static argument of the jitted sweep
    p0 = spec.plant(spec.sample(jax.random.key(0), 0))
    np.testing.assert_array_equal(np.asarray(p0.residual.W2), np.asarray(r.W2))
    loop = build("lqg", P)
    kw = dict(n=8, duration=0.5, dt=2e-3, plot=False)
    gray = run_sweep(loop, P._replace(residual=r), dist, **kw)
    phys = run_sweep(loop, P, dist, **kw)
    assert gray["accepted"] == phys["accepted"] == 8
    assert gray["quantiles"]["completed"]["iae_theta"] != phys["quantiles"]["completed"]["iae_theta"]


@pytest.mark.slow
def test_tuning_on_a_gray_box_plant_sees_the_residual():
    from ripjax.closed_loop import build
    from tuning.fitness import FitnessConfig, Problem, draw_scenarios
    from tuning.space import space_preset

    plant = ripjax.preset("rotpen")
    loop = build("pd+lqr", plant, preset_name="rotpen")
    gray = plant._replace(residual=_live())
    cfg = FitnessConfig(duration=0.5)
    z = np.array([[0.2, 0.4, 0.6, 0.8]])
    f_gray = np.asarray(Problem(loop, space_preset("thesis"), gray, cfg, preset_name="rotpen").fitness(z))
    f_phys = np.asarray(Problem(loop, space_preset("thesis"), plant, cfg, preset_name="rotpen").fitness(z))
    assert np.all(np.isfinite(f_gray)) and not np.array_equal(f_gray, f_phys)
    plants, _ = draw_scenarios(gray, FitnessConfig(robust=4, param_spread=0.1, perturb_fields=("m_p",)))
    assert plants.residual is not None and plants.m_p.shape == (4,)
