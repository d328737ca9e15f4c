"""The tuning objective against independent rollouts, the penalty ordering, CVaR, scenarios."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ripjax
from ripjax.closed_loop import build
from ripjax.engine import RolloutConfig, rollout
from tuning.fitness import FitnessConfig, FitnessError, Problem, draw_scenarios
from tuning.space import space_preset

T = 1.0  # short horizons keep the tests fast


@pytest.fixture(scope="module")
def plant():
    return ripjax.preset("rotpen")


@pytest.fixture(scope="module")
def loop(plant):
    return build("pd+lqr", plant, preset_name="rotpen")


_ROLLOUT = {}


def _exact_cost(plant, gains_cfg, x0, cfg):
    """Cost by hand: build the loop with these settings, roll it out, apply the penalty."""
    cl = build("pd+lqr", plant, {"pd": gains_cfg}, preset_name="rotpen")
    rc = RolloutConfig(duration=cfg.duration, dt=cfg.dt, ctrl_every=2)
    key = (plant, rc, cl.controller)  # one jitted rollout per loop structure: the gains are its argument
    if key not in _ROLLOUT:
        _ROLLOUT[key] = jax.jit(lambda g, x: rollout(plant, cl.controller, g, x, rc).metrics)
    m = _ROLLOUT[key](cl.gains, jnp.asarray(x0))
    j = float(m.iae_alpha) + (0.0 if bool(m.success) else math.pi * cfg.duration)
    return j + (math.pi * cfg.duration if bool(m.diverged) else 0.0), m


@pytest.mark.slow
def test_fitness_is_the_penalized_iae_of_an_independent_rollout(plant, loop):
    sp = space_preset("thesis")
    cfg = FitnessConfig(duration=T)
    prob = Problem(loop, sp, plant, cfg, preset_name="rotpen")
    z = np.array([[0.2, 0.4, 0.6, 0.8], [0.9, 0.1, 0.5, 0.5]])
    f = np.asarray(jax.jit(prob.fitness)(z))
    for zi, fi in zip(z, f):
        vals = sp.as_dict(np.asarray(sp.to_physical(zi)))
        want, _ = _exact_cost(plant, {k.split(".")[1]: v for k, v in vals.items()}, cfg.x0, cfg)
        assert fi == pytest.approx(want, rel=1e-12)


@pytest.mark.slow
def test_penalties_rank_success_failure_divergence(plant, loop):
    """Three rollouts of one batch: from a small tilt the loop hands over to LQR at once and
    succeeds; from near hanging the PD cannot swing up in 1 s and fails; a plant without
    back-EMF and with a tiny resistance spins the arm past the divergence bound."""
    prob = Problem(loop, space_preset("thesis"), plant, FitnessConfig(duration=T), preset_name="rotpen")
    wild = plant._replace(k_m=1e-6, R_m=1e-3)
    plants = jax.tree_util.tree_map(lambda a, b: np.array([a, a, b]), plant, wild)
    x0 = np.array([[0.0, 0.0, math.pi + 0.03, 0.0], [0.0, 0.0, 0.05, 0.0], [0.0, 0.0, 0.05, 0.0]])
    m = ripjax.rollout_batch(plants, loop.controller, loop.gains, x0, prob.rollout_cfg).metrics
    assert [bool(v) for v in m.success] == [True, False, False]
    assert [bool(v) for v in m.diverged] == [False, False, True]
    j = np.asarray(prob.cost_of(m))
    assert np.all(np.isfinite(j))
    assert j[0] == pytest.approx(float(m.iae_alpha[0]), rel=1e-15)  # success: the IAE alone
    assert j[0] < math.pi * T <= j[1] <= 2 * math.pi * T <= j[2]  # the documented ordering
    np.testing.assert_allclose(j[1:], np.asarray(m.iae_alpha[1:]) + math.pi * T * np.array([1.0, 2.0]), rtol=1e-15)


def test_cvar_is_the_mean_of_the_worst_tail(plant, loop):
    cfg = FitnessConfig(duration=0.5, robust=10, reduce="cvar", cvar_beta=0.25)
    prob = Problem(loop, space_preset("thesis"), plant, cfg, preset_name="rotpen")
    z = np.array([[0.3, 0.6, 0.9, 0.2]])
    costs = np.asarray(prob.costs(z))[0]
    assert costs.shape == (10,) and len(np.unique(costs)) == 10  # the scenarios differ
    want = np.sort(costs)[-3:].mean()  # ceil(0.25 * 10) = 3 worst
    assert float(prob.fitness(z)[0]) == pytest.approx(want, rel=1e-12)
    mean = Problem(loop, space_preset("thesis"), plant, FitnessConfig(duration=0.5, robust=10), preset_name="rotpen")
    assert float(mean.reduce(jnp.asarray(costs))) == pytest.approx(costs.mean(), rel=1e-12)


def test_scenarios_are_seeded_and_perturb_only_the_named_fields(plant):
    cfg = FitnessConfig(robust=64, param_spread=0.2, perturb_fields=("m_p", "b_p"), scenario_seed=5)
    a, xa = draw_scenarios(plant, cfg)
    b, xb = draw_scenarios(plant, cfg)
    np.testing.assert_array_equal(a.m_p, b.m_p)
    np.testing.assert_array_equal(xa, xb)
    assert a.m_p.shape == (64,) and np.all(np.abs(a.m_p / plant.m_p - 1) <= 0.2) and a.m_p.std() > 0
    np.testing.assert_array_equal(a.J_a, np.full(64, plant.J_a))
    c, _ = draw_scenarios(plant, FitnessConfig(robust=64, param_spread=0.2, perturb_fields=("m_p", "b_p"), scenario_seed=6))
    assert not np.array_equal(a.m_p, c.m_p)
    assert np.all(np.abs(xa - np.asarray(cfg.x0)) <= np.asarray(cfg.x0_spread) + 1e-15)
    n, xn = draw_scenarios(plant, FitnessConfig())
    assert n.m_p.shape == (1,) and xn.tolist() == [[0.0, 0.0, 0.05, 0.0]]


@pytest.mark.slow
def test_float32_search_tracks_float64(plant, loop):
    z = np.array([[0.2, 0.4, 0.6, 0.8], [0.5, 0.5, 0.5, 0.5]])
    f64 = Problem(loop, space_preset("thesis"), plant, FitnessConfig(duration=0.5), preset_name="rotpen")
    f32 = f64.with_dtype("float32")
    a, b = np.asarray(f64.fitness(z)), np.asarray(f32.fitness(z))
    np.testing.assert_allclose(b, a, rtol=1e-3)
    d = f32.details(z)
    np.testing.assert_allclose(d["fitness"], a, rtol=1e-12)  # reports are rescored in float64


@pytest.mark.parametrize(
    "kw, words",
    [
        ({"robust": 0}, ["fitness.robust", ">= 1"]),
        ({"robust": -3}, ["fitness.robust"]),
        ({"reduce": "max"}, ["fitness.reduce"]),
        ({"cvar_beta": 0.0}, ["fitness.cvar_beta", "(0, 1]"]),
        ({"weights": (("iae_beta", 1.0),)}, ["unknown metric 'iae_beta'"]),
        ({"weights": (("iae_alpha", -1.0),)}, ["weights[iae_alpha]"]),
        ({"fail_penalty": float("inf")}, ["fitness.fail_penalty", "finite"]),
        ({"duration": -1.0}, ["fitness.duration"]),
        ({"perturb_fields": ("mass",)}, ["fitness.perturb_fields", "mass"]),
        ({"dtype": "float16"}, ["fitness.dtype"]),
    ],
)
def test_bad_fitness_settings(kw, words):
    with pytest.raises(FitnessError) as e:
        FitnessConfig(**kw)
    for w in words:
        assert w in str(e.value)


def test_horizon_must_fit_the_controller_sample(plant, loop):
    with pytest.raises(FitnessError, match="duration"):
        Problem(loop, space_preset("thesis"), plant, FitnessConfig(duration=0.0105), preset_name="rotpen")


def test_scenario_draw_is_unchanged_by_the_rig_effect_fields(plant):
    """The robust scenarios drawn before the plant got its optional fields (Coulomb, offset,
    delay) are drawn the same now: the old 17 fields, then x0, in the old order."""
    from ripjax.params import FIELDS, OPTIONAL

    cfg = FitnessConfig(robust=8, param_spread=0.2, perturb_fields=("m_p", "b_p"), scenario_seed=3)
    plants, x0s = draw_scenarios(plant, cfg)
    rng = np.random.default_rng(np.random.SeedSequence([3, 0x5CE7]))
    old = [f for f in FIELDS if f not in OPTIONAL]
    assert len(old) == 17
    u = {f: rng.uniform(-0.2, 0.2, 8) for f in old}
    x0_expected = np.asarray(cfg.x0) + rng.uniform(-1.0, 1.0, (8, 4)) * np.asarray(cfg.x0_spread)
    np.testing.assert_array_equal(x0s, x0_expected)
    np.testing.assert_array_equal(plants.m_p, plant.m_p * (1 + u["m_p"]))


def test_scenarios_from_a_posterior_distribution(plant):
    from ripjax.distributions import mvnormal_toml

    text = mvnormal_toml(["b_p", "c_a"], [True, False], [np.log(2e-4), 1e-3], [[0.04, 0.0], [0.0, 1e-8]])
    cfg = FitnessConfig(robust=256, scenario_dist=text, scenario_seed=1)
    plants, _ = draw_scenarios(plant, cfg)
    assert plants.b_p.shape == (256,)
    assert abs(np.mean(np.log(plants.b_p)) - np.log(2e-4)) < 4 * 0.2 / 16
    assert abs(np.std(plants.c_a) - 1e-4) < 2e-5 and np.all(plants.c_a >= 0)  # negative draws rejected
    np.testing.assert_array_equal(plants.m_p, np.full(256, plant.m_p))
    with pytest.raises(FitnessError, match="unknown table"):
        FitnessConfig(robust=4, scenario_dist="[plants]\nm_p = 1\n")
    with pytest.raises(FitnessError, match=r"fitness.scenario_dist: not valid TOML: .*line 1, column"):
        FitnessConfig(robust=4, scenario_dist="[plant\nm_p = 1\n")


class _Unread:
    """A value that refuses every use: a program that reads it cannot be traced."""

    def _refuse(self, *args, **kwargs):
        raise AssertionError("a program of the problem read an attribute that its key leaves out")

    __getattr__ = __bool__ = __eq__ = __hash__ = __iter__ = __len__ = __index__ = __getitem__ = __call__ = _refuse


@pytest.mark.slow
def test_a_problems_program_key_is_derived_so_it_cannot_go_stale(plant, loop):
    """The key of a problem's programs (``Problem._stable_key``) is every attribute it holds,
    not a list kept by hand: an attribute a later edit adds changes it. The attributes it
    leaves out (``Problem._NOT_IN_PROGRAMS``) are read by none of the programs: the
    design, one exact rollout, the score and the gradient tuner's two programs trace with
    them replaced by a value that refuses any use."""
    from ripjax import programs
    from tuning.grad import GradConfig, Tuner

    a = Problem(loop, space_preset("lqr-robust", "pd+lqr", plant), plant, FitnessConfig(duration=0.5, robust=2),
                preset_name="rotpen")  # fmt: skip
    design, score = a._design.fun, a._score.fun
    before = programs.stable(design), programs.stable(score)  # canonical: stored (the LQR writer holds a module)
    a.added_later = 1.0
    assert programs.stable(design) != before[0] and programs.stable(score) != before[1]
    del a.added_later
    assert (programs.stable(design), programs.stable(score)) == before

    tuner = Tuner(a, GradConfig(starts=2))
    for k in Problem._NOT_IN_PROGRAMS:
        assert k in vars(a), k  # the list names attributes the problem has
        setattr(a, k, _Unread())
    n, dim = 3, a.dim
    gains, ok = jax.eval_shape(design, jax.ShapeDtypeStruct((n, dim), a.dtype))
    scen = a.scenarios(np.arange(1))
    one = jax.tree_util.tree_map(lambda t: jax.ShapeDtypeStruct(t.shape[1:], t.dtype), (gains, ok) + scen)
    met = jax.eval_shape(a._one, one)
    fit = jax.eval_shape(score, jax.tree_util.tree_map(lambda t: jax.ShapeDtypeStruct((n, a.m) + t.shape, t.dtype), met))
    assert fit.shape == (n,)
    cost, gz = jax.eval_shape(tuner._one, (jax.ShapeDtypeStruct((dim,), a.dtype),) + one[2:])
    assert gz.shape == (dim,)
    costs, gzs = (jax.ShapeDtypeStruct((n * a.m,) + t.shape, t.dtype) for t in (cost, gz))
    loss, grad = jax.eval_shape(tuner._reduce, jax.ShapeDtypeStruct((n, dim), jnp.float64), costs, gzs)
    assert grad.shape == (n, dim)


def test_a_problems_stored_programs_are_keyed_by_what_it_is_built_from(plant, loop):
    """The candidate design and the score are stored programs (ripjax.programs): equal
    problems share a key, and the fitness settings, the space and the precision each
    change it. Loaded or traced, the score is jax.jit's own bits."""
    from ripjax import programs

    def key(p, name):
        return programs.digest(("jit", getattr(p, name).fun), jax.devices()[0])

    cfg = FitnessConfig(duration=0.5)
    a = Problem(loop, space_preset("thesis"), plant, cfg, preset_name="rotpen")
    b = Problem(loop, space_preset("thesis"), plant, FitnessConfig(duration=0.5), preset_name="rotpen")
    assert key(a, "_design") is not None and key(a, "_score") is not None
    assert (key(a, "_design"), key(a, "_score")) == (key(b, "_design"), key(b, "_score"))
    other_cfg = Problem(loop, space_preset("thesis"), plant, FitnessConfig(duration=0.5, fail_penalty=1.0),
                        preset_name="rotpen")  # fmt: skip
    assert key(other_cfg, "_score") != key(a, "_score")
    lqr_space = Problem(loop, space_preset("lqr-robust", "pd+lqr", plant), plant, cfg, preset_name="rotpen")
    assert key(lqr_space, "_design") != key(a, "_design")
    assert key(a.with_dtype("float32"), "_design") != key(a, "_design")
    z = jnp.asarray([[0.2, 0.4, 0.6, 0.8], [0.9, 0.1, 0.5, 0.5]])
    met = a.metrics(z)
    np.testing.assert_array_equal(np.asarray(a._score(met)), np.asarray(jax.jit(a._score.fun)(met)))
    np.testing.assert_array_equal(np.asarray(b._score(met)), np.asarray(a._score(met)))
