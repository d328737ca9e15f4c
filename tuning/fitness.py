r"""The tuning objective: a batch fitness of candidates, one ``vmap``-ed, jitted call.

A candidate is a normalized vector ``z`` in :math:`[0, 1]^d` of a
:class:`~tuning.space.SearchSpace`. Its fitness (lower is better) is a reduction over a
fixed set of M *scenarios* (plant, initial state) of a per-rollout cost

.. math::
    J = \sum_k w_k\, m_k + P_{fail}\,[\text{not success}] + P_{div}\,[\text{diverged}],

where the :math:`m_k` are :class:`ripjax.engine.Metrics` fields over the horizon
(default: only ``iae_alpha = \int_0^T |\mathrm{wrap}(\alpha - \pi)|\,dt``, by trapezoidal
integration as the thesis does; also available ``iae_theta``, ``ise_alpha``,
``itae_alpha``, ``u_energy``, ...).

Penalty (finite, documented). ``success`` means: not diverged and inside the thesis's
4 degree band around the upright over the last ``success_window`` (1 s) of the horizon
(:class:`ripjax.engine.Metrics`). Defaults: :math:`P_{fail} = \pi T` and
:math:`P_{div} = \pi T` (``T`` the horizon). Since :math:`|\mathrm{wrap}(\alpha-\pi)| \le \pi`,
``iae_alpha <= pi T`` for every rollout; with the default weights every successful
rollout therefore scores below every failed one, and every failed one at most
:math:`2\pi T`, below every diverged one (at least :math:`2\pi T`). A diverged rollout is
frozen at its last good state and its integrals stop (``ripjax.engine``), so its IAE is
finite and the penalty is what ranks it last. All costs stay finite: the GA's averages
and the CVaR are well defined.

Scenarios. Nominal (``robust = 1``, the thesis's protocol): the nominal plant from
``x0``. Robust (``robust = M > 1``): M plants whose fields ``perturb_fields`` are scaled
by independent factors :math:`1 + U(-s, s)` (``s = param_spread``) and initial states
``x0 + U(-x0_spread, x0_spread)`` per component, drawn once from ``scenario_seed``. The
controllers' nominal model (the LQR design, the energy law's model) is *not*
perturbed: the tuned gains must cope with a plant they do not know exactly. The scenario
set is fixed for a whole run (common random numbers), so a candidate's fitness is
deterministic and elitism makes the best fitness monotone.

Reduction over the M costs: ``mean``, or ``cvar`` -- the conditional value at risk
:math:`\mathrm{CVaR}_\beta`, the mean of the worst :math:`\lceil \beta M \rceil` costs
(``cvar_beta``, default 0.2).

Speed. :meth:`Problem.fitness` designs the N candidates' gains (one jitted ``vmap``) and
runs the N*M rollouts through :class:`ripjax.parallel.DeviceMap` (bitwise the same on 1,
2 or 4 devices; inside a trace, inline). ``dtype = "float32"`` runs the rollouts in single precision (faster:
``docs/speed.md``); reported results are always rescored in float64 (:meth:`Problem.details`).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from ripjax import programs
from ripjax.batch import cast_floats
from ripjax.closed_loop import ClosedLoop
from ripjax.engine import Metrics, simulate
from ripjax.errors import RipjaxError
from ripjax.parallel import device_map, layout
from ripjax.params import FIELDS, OPTIONAL, PlantParams
from ripjax.residual import tile_residual

from .space import SearchSpace, check_space, design_writer

__all__ = ["FitnessConfig", "FitnessError", "Problem", "METRIC_NAMES", "DEFAULT_PERTURB"]

METRIC_NAMES = ("iae_alpha", "ise_alpha", "itae_alpha", "iae_theta", "ise_theta", "itae_theta", "u_energy")
DEFAULT_PERTURB = ("m_p", "l_1", "J_p", "b_p", "J_a", "b_a", "R_m", "k_t", "k_m")


class FitnessError(RipjaxError):
    """A fitness configuration was refused; the message names the field."""


@dataclasses.dataclass(frozen=True)
class FitnessConfig:
    """Settings of the tuning objective (hashable; see the module docstring).

    duration [s], dt [s]: horizon and plant step (the controller runs at the closed loop's
    ``ctrl_dt``); x0: nominal initial state (theta, theta_dot, alpha, alpha_dot) [rad,
    rad/s] (default: pendulum 0.05 rad off hanging: a PD swing-up does nothing from exact
    rest); weights: ``((metric, weight), ...)`` over :data:`METRIC_NAMES`; fail_penalty,
    diverge_penalty: ``None`` for ``pi * duration``; robust: the number M of scenarios (1:
    the nominal plant only); reduce: ``"mean"`` or ``"cvar"``; cvar_beta: the CVaR's tail
    fraction in (0, 1]; param_spread: relative half-width of the plant perturbations;
    perturb_fields: the :class:`~ripjax.params.PlantParams` fields perturbed; x0_spread:
    half-widths of the initial-state perturbations; dtype: ``"float64"`` or ``"float32"``
    for the search (reports are rescored in float64); scenario_seed: seed of the scenario
    draw; success_window [s]: see :class:`ripjax.engine.RolloutConfig`; scenario_dist: the
    text of a distribution file (``ripjax sweep --dist`` format, e.g. the
    ``posterior.toml`` of ``ripjax identify``): with ``robust > 1`` the M plants are drawn
    from its ``[plant]``/``[mvnormal]`` entries instead of the ``param_spread`` box (its
    other tables are not used), rejected draws skipped.
    """

    duration: float = 5.0
    dt: float = 1e-3
    x0: tuple[float, ...] = (0.0, 0.0, 0.05, 0.0)
    weights: tuple[tuple[str, float], ...] = (("iae_alpha", 1.0),)
    fail_penalty: float | None = None
    diverge_penalty: float | None = None
    robust: int = 1
    reduce: str = "mean"
    cvar_beta: float = 0.2
    param_spread: float = 0.1
    perturb_fields: tuple[str, ...] = DEFAULT_PERTURB
    x0_spread: tuple[float, ...] = (0.05, 0.0, 0.03, 0.1)
    dtype: str = "float64"
    scenario_seed: int = 0
    success_window: float = 1.0
    scenario_dist: str | None = None

    def __post_init__(self):
        def bad(field, rule, value):
            raise FitnessError(f"fitness.{field} {rule}, got {value!r}")

        for f in ("duration", "dt"):
            v = getattr(self, f)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                bad(f, "must be a finite number > 0 [s]", v)
        if len(self.x0) != 4 or not all(math.isfinite(float(v)) for v in self.x0):
            bad("x0", "must be 4 finite numbers (theta, theta_dot, alpha, alpha_dot)", self.x0)
        if len(self.x0_spread) != 4 or not all(float(v) >= 0 for v in self.x0_spread):
            bad("x0_spread", "must be 4 numbers >= 0", self.x0_spread)
        if not self.weights:
            bad("weights", "must name at least one metric", self.weights)
        for m, w in self.weights:
            if m not in METRIC_NAMES:
                bad("weights", f"names an unknown metric {m!r} (allowed: {', '.join(METRIC_NAMES)})", m)
            if not (math.isfinite(w) and w >= 0):
                bad(f"weights[{m}]", "must be a finite number >= 0", w)
        for f in ("fail_penalty", "diverge_penalty"):
            v = getattr(self, f)
            if v is not None and not (math.isfinite(v) and v >= 0):
                bad(f, "must be a finite number >= 0 (or None for pi * duration)", v)
        if isinstance(self.robust, bool) or not isinstance(self.robust, int) or self.robust < 1:
            bad("robust", "must be an integer >= 1 (the number of scenarios M)", self.robust)
        if self.reduce not in ("mean", "cvar"):
            bad("reduce", "must be 'mean' or 'cvar'", self.reduce)
        if not 0 < self.cvar_beta <= 1:
            bad("cvar_beta", "must be in (0, 1]", self.cvar_beta)
        if not (math.isfinite(self.param_spread) and 0 <= self.param_spread < 1):
            bad("param_spread", "must be in [0, 1)", self.param_spread)
        unknown = set(self.perturb_fields) - set(FIELDS)
        if unknown:
            bad("perturb_fields", f"names unknown plant fields (allowed: {', '.join(FIELDS)})",
                sorted(unknown)[0])  # fmt: skip
        if self.dtype not in ("float64", "float32"):
            bad("dtype", "must be 'float64' or 'float32'", self.dtype)
        if self.scenario_dist is not None:
            _dist_spec(self.scenario_dist)  # refuse a bad file now, naming the entry

    @property
    def p_fail(self) -> float:
        return math.pi * self.duration if self.fail_penalty is None else float(self.fail_penalty)

    @property
    def p_div(self) -> float:
        return math.pi * self.duration if self.diverge_penalty is None else float(self.diverge_penalty)

    @property
    def n_tail(self) -> int:
        """How many of the M costs the CVaR averages."""
        return max(1, math.ceil(self.cvar_beta * self.robust - 1e-9))

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["weights"] = {m: w for m, w in self.weights}
        d["fail_penalty"], d["diverge_penalty"] = self.p_fail, self.p_div
        return d


def _dist_spec(text: str):
    from ripjax.distributions import DistributionError, parse_dist
    from ripjax.io import parse_table

    data = parse_table(text, "toml", "fitness.scenario_dist", FitnessError)
    try:
        return parse_dist(data, source="fitness.scenario_dist")
    except DistributionError as e:
        raise FitnessError(str(e)) from None


def _dist_plants(plant: PlantParams, cfg: FitnessConfig) -> dict:
    """M accepted plants of ``cfg.scenario_dist``: samples ``0, 1, ...`` of the seed
    ``scenario_seed`` (the sweep's draw), skipping rejected ones."""
    spec = _dist_spec(cfg.scenario_dist).resolve(plant)
    spec = type(spec)(entries=tuple((n, d) for n, d in spec.entries if n.startswith("plant.")),
                      base=spec.base, source=spec.source, residual=spec.residual)
    m, key = cfg.robust, jax.random.key(int(cfg.scenario_seed))
    zero = np.zeros(4)

    def one(i):
        vals = spec.sample(jax.random.fold_in(key, i), i)
        p = spec.plant(vals)
        return p, spec.check(p, zero, vals)[0]

    draw = jax.jit(jax.vmap(one))
    n = 4 * m
    while True:
        plants, ok = draw(np.arange(n))
        idx = np.flatnonzero(np.asarray(ok))
        if idx.size >= m or n >= 64 * m:
            break
        n *= 4
    if idx.size < m:
        raise FitnessError(f"fitness.scenario_dist: only {idx.size} of {n} draws are valid plants (need {m})")
    idx = idx[:m]
    return {k: np.asarray(getattr(plants, k), np.float64)[idx] for k in FIELDS}


def draw_scenarios(plant: PlantParams, cfg: FitnessConfig):
    """The M scenarios: ``(plants, x0s)`` with a leading axis M (NumPy float64).

    ``robust = 1`` gives the nominal plant and ``cfg.x0``; otherwise plants and initial
    states perturbed as in the module docstring, from ``cfg.scenario_seed``.
    """
    m = cfg.robust
    base = {k: float(getattr(plant, k)) for k in FIELDS}
    x0 = np.asarray(cfg.x0, np.float64)
    if m == 1:
        one = PlantParams(**{k: np.array([v]) for k, v in base.items()}, residual=tile_residual(plant.residual, 1))
        return one, x0[None]
    rng = np.random.default_rng(np.random.SeedSequence([int(cfg.scenario_seed), 0x5CE7]))
    s = cfg.param_spread
    fields = {}

    def draw(names):
        for k in names:  # draw every field, in field order, so that the draw is stable
            u = rng.uniform(-s, s, m)
            fields[k] = base[k] * (1.0 + u) if k in cfg.perturb_fields else np.full(m, base[k])

    draw([k for k in base if k not in OPTIONAL])
    x0s = x0 + rng.uniform(-1.0, 1.0, (m, 4)) * np.asarray(cfg.x0_spread)
    draw([k for k in base if k in OPTIONAL])  # fields added later draw after x0: old draws stay
    if cfg.scenario_dist is not None:
        fields = _dist_plants(plant, cfg)
    return PlantParams(**fields, residual=tile_residual(plant.residual, m)), x0s  # every leaf batched


_ROLLOUTS: dict = {}


def _exact_rollout(rc, controller, sensor):
    """``one(sample, shared)``: the metrics of one exact rollout, ``sample = (gains, ok,
    plant, x0)``, a failed design (``ok`` False) counted failed and diverged.

    Its program depends on the rollout settings, the controller and the sensor only (the
    gains, plant and state are inputs), so one function object serves every problem of
    the same loop structure and horizon: the device runner, which keys its compiled
    programs by this function, compiles it once per process, not once per problem."""
    skey = None if sensor is None else tuple(
        (np.asarray(v).dtype.str, np.shape(v), np.asarray(v).tobytes()) for v in sensor)
    try:
        key = (rc, controller, skey)
        hash(key)
    except TypeError:  # an unhashable setting: a fresh function, compiled for this problem
        key = None
    if key is None or key not in _ROLLOUTS:

        def one(sample, shared=()):
            gains, ok, plant, x0 = sample
            m = simulate(rc, controller, plant, gains, x0, None, sensor).metrics
            return m._replace(success=m.success & ok, diverged=m.diverged | ~ok)  # a failed design: failed, diverged

        if key is None:
            return one
        _ROLLOUTS[key] = one
    return _ROLLOUTS[key]


class Problem:
    """A closed loop, a search space, a plant and a :class:`FitnessConfig`, bound together.

    ``loop`` is built on the nominal ``plant`` (:func:`ripjax.closed_loop.build`); its
    ``ctrl_dt`` sets the controller sample. :meth:`fitness` maps normalized candidates
    ``(N, dim)`` to fitness ``(N,)`` and is pure and traceable (call it inside ``jit``);
    :meth:`costs` gives the ``(N, M)`` per-rollout costs and :meth:`metrics` the
    :class:`~ripjax.engine.Metrics` with axes ``(N, M)``.

    ``devices``: the devices the rollouts are spread over when a batch has at least
    ``shard_min`` rollouts (default: all local devices); smaller batches run on the first
    one, where the split's overhead would outweigh it (the same results either way).
    """

    def __init__(self, loop: ClosedLoop, space: SearchSpace, plant: PlantParams, cfg: FitnessConfig = FitnessConfig(),
                 *, preset_name: str | None = None, devices=None, shard_min: int = 256):  # fmt: skip
        check_space(space, loop.name, plant, preset_name)
        try:
            self.rollout_cfg = loop.rollout_config(cfg.duration, dt=cfg.dt, success_window=cfg.success_window)
        except ValueError as e:
            raise FitnessError(f"fitness: {e}") from None
        self.loop, self.space, self.plant, self.cfg = loop, space, plant, cfg
        self.dtype = jnp.dtype(cfg.dtype)
        self.controller = loop.controller
        plants, x0s = draw_scenarios(plant, cfg)
        self.plants = jax.tree_util.tree_map(lambda v: jnp.asarray(v, self.dtype), plants)
        self.x0s = jnp.asarray(x0s, self.dtype)
        # host copies (the same values): a batch is gathered on the host, not by one small
        # XLA program per leaf and shape
        self._scen = jax.tree_util.tree_map(np.asarray, (self.plants, self.x0s))
        self.sensor = loop.sensor
        self._write = design_writer(space, loop._replace(gains=cast_floats(loop.gains, self.dtype)), plant)
        self.devices = list(jax.local_devices() if devices is None else devices)
        self.shard_min = int(shard_min)
        self.preset_name = preset_name
        self._twins: dict = {}
        self._programs: dict = {}  # compiled programs of this problem that tuners share (tuning.grad)

        def design(z):
            return jax.vmap(self.gains_ok)(z)

        def score(met):
            return self.reduce(self.cost_of(met)).astype(jnp.float64)

        # stored programs (ripjax.programs): a warm `ripjax tune` loads them, untraced
        self._design, self._score = programs.jit(design), programs.jit(score)

    _NOT_IN_PROGRAMS = frozenset({"devices", "shard_min", "preset_name", "_twins", "_programs", "_design", "_score"})

    def _stable_key(self):
        """What the problem's programs are built from (:mod:`ripjax.programs`): every attribute, so that
        one added later is in the key, but :data:`_NOT_IN_PROGRAMS` (where rollouts run, a name, caches)."""
        return {k: v for k, v in vars(self).items() if k not in self._NOT_IN_PROGRAMS}

    @property
    def m(self) -> int:
        return self.cfg.robust

    @property
    def dim(self) -> int:
        return self.space.dim

    def with_dtype(self, dtype: str) -> "Problem":
        """The same problem with rollouts in ``dtype`` (e.g. float64 for exact rescoring)."""
        if jnp.dtype(dtype) == self.dtype:
            return self
        if dtype not in self._twins:
            self._twins[dtype] = Problem(self.loop, self.space, self.plant, dataclasses.replace(self.cfg, dtype=dtype),
                       preset_name=self.preset_name, devices=self.devices, shard_min=self.shard_min)  # fmt: skip
        return self._twins[dtype]

    def prepare(self, n: int) -> None:
        """Queue the design program of ``n`` candidates (``programs.StoredJit.prepare``)."""
        self._design.prepare(np.zeros((n, self.dim), self.dtype))

    def describe(self) -> dict:
        """JSON description of everything that determines the fitness (for result files
        and the resume check)."""
        from ripjax.params import params_to_dict

        return {
            "controller": self.loop.name,
            "closed_loop_config": self.loop.config,
            "plant": params_to_dict(self.plant),
            "preset": self.preset_name,
            "space": self.space.to_dict(),
            "fitness": self.cfg.to_dict(),
        }

    # ---- one rollout and its cost

    def gains(self, z):
        """Gains pytree of one normalized candidate ``z`` (dim,)."""
        return self.gains_ok(z)[0]

    def gains_ok(self, z):
        """``(gains, ok)`` of one candidate: ``ok`` False where an LQR/Kalman design failed."""
        return self._write(self.space.to_physical(jnp.asarray(z, self.dtype)))

    @property
    def _one(self):
        """The exact rollout of one (candidate, scenario) sample: :func:`_exact_rollout`."""
        return _exact_rollout(self.rollout_cfg, self.controller, self.sensor)

    def run_flat(self, fn, batched, min_devices: int | None = None):
        """``fn(sample, ())`` over a flat batch of (candidate, scenario) rollouts on the
        problem's devices (:func:`ripjax.parallel.device_map`; one device below
        ``min_devices``, default ``shard_min``)."""
        b = int(np.shape(jax.tree_util.tree_leaves(batched)[0])[0])
        devs = self.devices if b >= (self.shard_min if min_devices is None else min_devices) else self.devices[:1]
        return device_map(fn, batched, devices=devs)

    def cost_of(self, m: Metrics):
        """Per-rollout cost ``J`` of metrics ``m`` (any shape; see the module docstring)."""
        c = self.cfg
        j = sum(w * getattr(m, k) for k, w in c.weights)
        j = j + c.p_fail * (1.0 - m.success.astype(j.dtype)) + c.p_div * m.diverged.astype(j.dtype)
        return j

    def reduce(self, costs):
        """Fitness of ``(..., M)`` costs: their mean or CVaR (module docstring)."""
        if self.cfg.reduce == "mean" or self.m == 1:
            return jnp.mean(costs, axis=-1)
        worst = jax.lax.top_k(costs, self.cfg.n_tail)[0]  # the n_tail largest costs
        return jnp.mean(worst, axis=-1)

    # ---- batches

    def metrics(self, z) -> Metrics:
        """Metrics of every (candidate, scenario) pair: leaves of shape ``(N, M)``."""
        z = jnp.asarray(z, self.dtype)
        n, m = z.shape[0], self.m
        design = self._design(z)  # one design per candidate, shared by its M scenarios
        if not any(isinstance(v, jax.core.Tracer) for v in jax.tree_util.tree_leaves(design)):  # on the host
            design = jax.tree_util.tree_map(np.asarray, design)
        cidx, sidx = np.repeat(np.arange(n), m), np.tile(np.arange(m), n)
        batched = jax.tree_util.tree_map(lambda a: a[cidx], design) + self.scenarios(sidx)
        return jax.tree_util.tree_map(lambda v: v.reshape((n, m)), self.run_flat(self._one, batched))

    def computed(self, n: int) -> int:
        """Rollouts the device runner simulates for ``n`` candidates, padding included."""
        b = n * self.m
        return int(np.prod(layout(b, len(self.devices) if b >= self.shard_min else 1)[:2]))

    def scenarios(self, sidx):
        """``(plants, x0s)`` of the scenarios ``sidx`` (a leading axis)."""
        plants, x0s = self._scen
        return jax.tree_util.tree_map(lambda a: a[sidx], plants), x0s[sidx]

    def costs(self, z):
        """Per-rollout costs ``(N, M)``."""
        return self.cost_of(self.metrics(z))

    def evaluate(self, z):
        """``(metrics (N, M), fitness (N,))`` of normalized candidates ``z`` ``(N, dim)``
        (traceable: inside a trace the rollouts run inline)."""
        met = self.metrics(z)
        return met, self._score(met)

    def fitness(self, z):
        """Fitness ``(N,)`` of normalized candidates ``z`` ``(N, dim)``; traceable."""
        return self.evaluate(z)[1]

    def details(self, z) -> dict:
        """Exact (float64) scores of candidates ``z`` ``(N, dim)`` as NumPy, for reports:
        ``fitness``, ``success_rate``, ``diverged_rate``, the mean over scenarios of every
        metric in :data:`METRIC_NAMES` and of ``swingup_time`` (inf where it never
        engaged), and ``values``, the physical settings."""
        exact = self.with_dtype("float64")
        z = jnp.asarray(z, jnp.float64)
        return exact.summarize(z, *exact.evaluate(z))

    def summarize(self, z, met: Metrics, fit) -> dict:
        """The :meth:`details` dict of candidates ``z`` (N, dim) from their metrics and
        fitness (leading axis >= N; extra padding rows are dropped)."""
        n = np.asarray(z).shape[0]
        met = jax.tree_util.tree_map(lambda v: np.asarray(v)[:n], met)
        out = {"fitness": np.asarray(fit)[:n], "values": np.asarray(self.space.to_physical(jnp.asarray(z, jnp.float64)))}
        out["success_rate"] = np.asarray(met.success).mean(axis=1)
        out["diverged_rate"] = np.asarray(met.diverged).mean(axis=1)
        for k in METRIC_NAMES + ("swingup_time",):
            out[k] = np.asarray(getattr(met, k)).mean(axis=1)
        return out


def metrics_to_json(d: dict, i: int) -> dict:
    """One candidate's entries of :meth:`Problem.details` as JSON-friendly floats."""
    out = {}
    for k, v in d.items():
        if k == "values":
            continue
        x = float(np.asarray(v)[i])
        out[k] = x if math.isfinite(x) else None
    return out

