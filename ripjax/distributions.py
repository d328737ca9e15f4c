r"""Distributions of plants, initial states, sensor noise and disturbances for Monte Carlo sweeps.

A *distribution file* is TOML (examples: ``docs/sweeps.md``, "Distribution files"). Its
tables name what is sampled: ``[plant]`` (fields of :class:`ripjax.PlantParams`), ``[x0]``
(``theta``, ``theta_dot``, ``alpha`` or ``tilt = alpha - pi``, ``alpha_dot``), ``[sensor]``
(``noise_theta``, ``noise_alpha``, ``counts_per_rev``), ``[disturbance]`` (a torque pulse
on the hinge: ``amplitude`` [N m], ``start`` and ``width`` [s]) and ``[mvnormal]``; an
optional ``extends = "PRESET"`` starts from a preset. Each entry is a number (held fixed)
or an inline table with a ``dist`` key.

Kinds (``dist = ...``) and their keys:

=============  =====================================  =======================================
kind           keys                                   draw
=============  =====================================  =======================================
uniform        ``low``, ``high``                      :math:`U(low, high)`
loguniform     ``low``, ``high`` (> 0)                :math:`\exp U(\ln low, \ln high)`
normal         ``mean``, ``std`` (> 0), optional      :math:`N(mean, std^2)`, truncated to
               ``low``, ``high``                      ``[low, high]`` (re-drawn, not clipped)
lognormal      ``median`` (> 0), ``sigma`` (> 0)      :math:`median \cdot \exp N(0, sigma^2)`
relative       ``pct`` (> 0), optional ``shape``      ``uniform``: :math:`U(v(1-p), v(1+p))`;
               (``uniform``/``normal``); plant only   ``normal``: :math:`N(v, (p v)^2)`, with
                                                      ``v`` the preset's value, ``p = pct/100``
choice         ``values`` (list)                      one of the values, equally likely
grid           ``values`` (list), or ``low``,         full factorial over all grid entries
               ``high``, ``num`` [, ``log``]          (below)
=============  =====================================  =======================================

**Joint normal.** A ``[mvnormal]`` table (``fields``, ``log``, ``mean``, ``cov``) draws
several plant fields together, as ``ripjax identify`` leaves them uncertain:
``z = mean + L e`` with ``L L^T = cov`` (positive definite) and ``e ~ N(0, I)`` drawn once
per sample with the key of ``"mvnormal." + fields[0]`` (a ``log`` field's mean and cov
are of its logarithm); a field may not be given in ``[plant]`` as well. Draws that break
a field's rule (a negative friction) are rejected.

**Grids.** All ``grid`` entries together span ``G`` cells (the product of their sizes,
C order: the last entry in canonical order varies fastest). Sample ``i`` takes cell
``i mod G``; the other entries are drawn independently per sample. With only grid
entries, ``n = G`` runs the full factorial once.

**Determinism.** Sample ``i`` (the global index ``0 <= i < n``) uses the key
``k_i = fold_in(key(seed), i)``; entry ``NAME`` is drawn with
``fold_in(fold_in(k_i, 0), crc32(NAME))`` and the sensor noise uses ``fold_in(k_i, 1)``.
A sample is therefore the same whatever the chunking, the device count and the process
count, and adding an entry does not change the draws of the others.

**Derived geometry** (for fields that are not sampled themselves; ``^`` marks the preset's
value): ``l_1 = l_1^ l_p / l_p^`` (the centre of mass keeps its place along the rod),
``J_p = J_p^ (m_p / m_p^) (l_p / l_p^)^2`` and ``J_a = J_a^ (m_a / m_a^) (l_a / l_a^)^2``
(a link keeps its shape: scaling a body's length by ``s`` and mass by ``k`` scales its
inertia by ``k s^2``; on ``qube2`` this also scales the rotor and hub, 2 % of ``J_a``).
A mass ratio is 1 when the preset's mass is 0.

**Rejection.** A sample that breaks a rule of :func:`ripjax.params.validate_params`, or has
a non-finite initial state, negative sensor noise or counts, a non-finite disturbance or a
non-positive pulse width, is *rejected*: counted under the first rule it broke and not
simulated; nothing is clipped.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import zlib
from pathlib import Path
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from .errors import RipjaxError
from .io import read_table
from .params import _RULES, FIELDS, PlantParams
from .residual import freeze_residual, thaw_residual

__all__ = ["DistributionError", "SECTIONS", "VARIABLES", "DIST_PRESETS", "Fixed", "Uniform",
           "LogUniform", "Normal", "LogNormal", "Relative", "Choice", "Grid", "MVNormal", "Joint",
           "mvnormal_toml", "DistSpec", "ResolvedSpec", "parse_dist", "load_dist", "dist_preset",
           "dist_preset_text", "variable_key"]  # fmt: skip


class DistributionError(RipjaxError):
    """A distribution file or entry was refused; the message names the entry and the rule."""


X0_NAMES = ("theta", "theta_dot", "alpha", "alpha_dot", "tilt")
SECTIONS: dict[str, tuple[str, ...]] = {
    "plant": FIELDS,
    "x0": X0_NAMES,
    "sensor": ("noise_theta", "noise_alpha", "counts_per_rev"),
    "disturbance": ("amplitude", "start", "width"),
}
VARIABLES: tuple[str, ...] = tuple(f"{s}.{f}" for s, fs in SECTIONS.items() for f in fs)
_ORDER = {v: i for i, v in enumerate(VARIABLES)}
DISTURBANCE_DEFAULTS = {"disturbance.start": 1.0, "disturbance.width": 0.01}


def variable_key(name: str) -> int:
    """The stable 31-bit id that ``fold_in`` uses to draw entry ``name``: ``crc32(name)``."""
    return zlib.crc32(name.encode()) & 0x7FFFFFFF


# ----------------------------------------------------------------------- distributions


@dataclasses.dataclass(frozen=True)
class Fixed:
    value: float
    kind = "fixed"

    def sample(self, key):
        return jnp.asarray(self.value, jnp.float64)


@dataclasses.dataclass(frozen=True)
class Uniform:
    low: float
    high: float
    kind = "uniform"

    def sample(self, key):
        u = jax.random.uniform(key, (), jnp.float64)
        return self.low + (self.high - self.low) * u


@dataclasses.dataclass(frozen=True)
class LogUniform:
    low: float
    high: float
    kind = "loguniform"

    def sample(self, key):
        u = jax.random.uniform(key, (), jnp.float64)
        a, b = math.log(self.low), math.log(self.high)
        return jnp.exp(a + (b - a) * u)


@dataclasses.dataclass(frozen=True)
class Normal:
    mean: float
    std: float
    low: float = -math.inf
    high: float = math.inf
    kind = "normal"

    def sample(self, key):
        if math.isinf(self.low) and math.isinf(self.high):
            z = jax.random.normal(key, (), jnp.float64)
        else:
            lo, hi = (self.low - self.mean) / self.std, (self.high - self.mean) / self.std
            z = jax.random.truncated_normal(key, lo, hi, (), jnp.float64)
        return self.mean + self.std * z


@dataclasses.dataclass(frozen=True)
class LogNormal:
    median: float
    sigma: float
    kind = "lognormal"

    def sample(self, key):
        return self.median * jnp.exp(self.sigma * jax.random.normal(key, (), jnp.float64))


@dataclasses.dataclass(frozen=True)
class Relative:
    """Around the preset's value (resolved by :meth:`DistSpec.resolve`)."""

    pct: float
    shape: str = "uniform"
    kind = "relative"

    def around(self, v: float):
        p = self.pct / 100.0
        if self.shape == "normal":
            return Normal(v, abs(v) * p)
        lo, hi = v * (1 - p), v * (1 + p)
        return Uniform(min(lo, hi), max(lo, hi))


@dataclasses.dataclass(frozen=True)
class Choice:
    values: tuple[float, ...]
    kind = "choice"

    def sample(self, key):
        i = jax.random.randint(key, (), 0, len(self.values))
        return jnp.asarray(self.values, jnp.float64)[i]


@dataclasses.dataclass(frozen=True)
class Grid:
    values: tuple[float, ...]
    kind = "grid"


@dataclasses.dataclass(frozen=True)
class MVNormal:
    """A joint normal over plant fields (the ``[mvnormal]`` table): ``z = mean + L e``,
    ``e ~ N(0, I)``, ``L L^T = cov``; a field's value is ``exp(z)`` where ``log`` is true
    (a log-normal: ``mean`` and ``cov`` are of ``ln value``), else ``z``. ``ripjax identify``
    writes its fit's posterior in this form."""

    fields: tuple[str, ...]
    log: tuple[bool, ...]
    mean: tuple[float, ...]
    chol: tuple[tuple[float, ...], ...]
    kind = "mvnormal"

    def sample_all(self, key) -> dict:
        e = jax.random.normal(key, (len(self.fields),), jnp.float64)
        z = jnp.asarray(self.mean, jnp.float64) + jnp.asarray(self.chol, jnp.float64) @ e
        return {f"plant.{f}": (jnp.exp(z[i]) if lg else z[i]) for i, (f, lg) in enumerate(zip(self.fields, self.log))}


@dataclasses.dataclass(frozen=True)
class Joint:
    """One field's share of a :class:`MVNormal` (the entry that the field's column names)."""

    joint: MVNormal
    index: int
    kind = "joint"

    def marginal(self):
        i = self.index
        sd = math.sqrt(sum(c * c for c in self.joint.chol[i]))
        m = self.joint.mean[i]
        return LogNormal(math.exp(m), sd) if self.joint.log[i] else Normal(m, sd)


def describe(d) -> dict:
    """The distribution as a plain dict (for summaries)."""
    if isinstance(d, Joint):
        return {"dist": "mvnormal", "marginal": describe(d.marginal()), "fields": list(d.joint.fields)}
    out = {"dist": d.kind}
    for f in dataclasses.fields(d):
        v = getattr(d, f.name)
        out[f.name] = list(v) if isinstance(v, tuple) else (None if isinstance(v, float) and math.isinf(v) else v)
    return out


def is_log_scale(d) -> bool:
    if isinstance(d, Joint):
        return d.joint.log[d.index]
    return isinstance(d, (LogUniform, LogNormal))


def support(d) -> tuple[float, float] | None:
    """Range used to bin a continuous distribution (None for discrete or fixed ones)."""
    if isinstance(d, Joint):
        d = d.marginal()
    if isinstance(d, (Uniform, LogUniform)):
        return d.low, d.high
    if isinstance(d, Normal):
        return max(d.low, d.mean - 3 * d.std), min(d.high, d.mean + 3 * d.std)
    if isinstance(d, LogNormal):
        return d.median * math.exp(-3 * d.sigma), d.median * math.exp(3 * d.sigma)
    return None


# ----------------------------------------------------------------------- parsing

_KEYS = {
    "uniform": ({"low", "high"}, set()),
    "loguniform": ({"low", "high"}, set()),
    "normal": ({"mean", "std"}, {"low", "high"}),
    "lognormal": ({"median", "sigma"}, set()),
    "relative": ({"pct"}, {"shape"}),
    "choice": ({"values"}, set()),
    "grid": (set(), {"values", "low", "high", "num", "log"}),
}
MAX_GRID_CELLS = 10_000_000


def _num(where: str, key: str, v) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise DistributionError(f"{where}: {key} must be a number, got {v!r}")
    v = float(v)
    if not math.isfinite(v):
        raise DistributionError(f"{where}: {key} must be finite, got {v}")
    return v


def _values(where: str, v) -> tuple[float, ...]:
    if not isinstance(v, list) or not v:
        raise DistributionError(f"{where}: values must be a non-empty list of numbers, got {v!r}")
    return tuple(_num(where, "values", x) for x in v)


def _parse_entry(name: str, raw, source: str):
    where = f"{source}: {name}"
    if not isinstance(raw, dict):
        return Fixed(_num(source, name, raw))
    if "dist" not in raw:
        raise DistributionError(f"{where}: missing key 'dist' (one of {', '.join(_KEYS)})")
    kind = raw["dist"]
    if kind not in _KEYS:
        raise DistributionError(f"{where}: unknown dist {kind!r}; use one of {', '.join(_KEYS)}")
    required, optional = _KEYS[kind]
    keys = set(raw) - {"dist"}
    unknown = sorted(keys - required - optional)
    if unknown:
        allowed = ", ".join(sorted(required | optional))
        raise DistributionError(f"{where}: unknown key {unknown[0]!r} for dist {kind!r}; allowed: {allowed}")
    missing = sorted(required - keys)
    if missing:
        raise DistributionError(f"{where}: dist {kind!r} needs key {missing[0]!r}")
    if kind in ("uniform", "loguniform"):
        lo, hi = _num(where, "low", raw["low"]), _num(where, "high", raw["high"])
        if not lo < hi:
            raise DistributionError(f"{where}: low must be < high, got low = {lo}, high = {hi} (a number fixes a value)")
        if kind == "loguniform":
            if lo <= 0:
                raise DistributionError(f"{where}: loguniform needs low > 0, got {lo}")
            return LogUniform(lo, hi)
        return Uniform(lo, hi)
    if kind == "normal":
        mean, std = _num(where, "mean", raw["mean"]), _num(where, "std", raw["std"])
        if not std > 0:
            raise DistributionError(f"{where}: std (standard deviation) must be > 0, got {std}")
        lo = _num(where, "low", raw["low"]) if "low" in raw else -math.inf
        hi = _num(where, "high", raw["high"]) if "high" in raw else math.inf
        if not lo < hi:
            raise DistributionError(f"{where}: truncation low must be < high, got low = {lo}, high = {hi}")
        za, zb = (lo - mean) / std, (hi - mean) / std
        mass = 0.5 * (math.erfc(-zb / math.sqrt(2)) - math.erfc(-za / math.sqrt(2)))
        if not mass > 1e-9:
            raise DistributionError(
                f"{where}: truncation window [{lo}, {hi}] holds no probability of N({mean}, {std}^2)"
            )
        return Normal(mean, std, lo, hi)
    if kind == "lognormal":
        med, sig = _num(where, "median", raw["median"]), _num(where, "sigma", raw["sigma"])
        if not med > 0:
            raise DistributionError(f"{where}: median must be > 0, got {med}")
        if not sig > 0:
            raise DistributionError(f"{where}: sigma (standard deviation of ln x) must be > 0, got {sig}")
        return LogNormal(med, sig)
    if kind == "relative":
        if not name.startswith("plant."):
            raise DistributionError(f"{where}: dist 'relative' is only for plant fields (it needs the preset's value)")
        pct = _num(where, "pct", raw["pct"])
        if not pct > 0:
            raise DistributionError(f"{where}: pct must be > 0, got {pct}")
        shape = raw.get("shape", "uniform")
        if shape not in ("uniform", "normal"):
            raise DistributionError(f"{where}: shape must be 'uniform' or 'normal', got {shape!r}")
        return Relative(pct, shape)
    if kind == "choice":
        return Choice(_values(where, raw["values"]))
    # grid
    if "values" in raw:
        extra = sorted(keys & {"low", "high", "num", "log"})
        if extra:
            raise DistributionError(f"{where}: grid takes either values or low/high/num, not both (got {extra[0]!r})")
        return Grid(_values(where, raw["values"]))
    for k in ("low", "high", "num"):
        if k not in raw:
            raise DistributionError(f"{where}: grid needs values, or low, high and num (missing {k!r})")
    lo, hi = _num(where, "low", raw["low"]), _num(where, "high", raw["high"])
    num = raw["num"]
    if isinstance(num, bool) or not isinstance(num, int) or num < 1:
        raise DistributionError(f"{where}: num must be an integer >= 1, got {num!r}")
    log = raw.get("log", False)
    if not isinstance(log, bool):
        raise DistributionError(f"{where}: log must be true or false, got {log!r}")
    if num > 1 and not lo < hi:
        raise DistributionError(f"{where}: low must be < high, got low = {lo}, high = {hi}")
    if log:
        if lo <= 0:
            raise DistributionError(f"{where}: a log grid needs low > 0, got {lo}")
        vals = np.geomspace(lo, hi, num)
    else:
        vals = np.linspace(lo, hi, num)
    return Grid(tuple(float(v) for v in vals))


def _parse_mvnormal(table, source: str) -> MVNormal:
    where = f"{source}: [mvnormal]"
    if not isinstance(table, Mapping):
        raise DistributionError(f"{where} must be a table with fields, log, mean, cov")
    keys = {"fields", "log", "mean", "cov"}
    unknown = sorted(set(table) - keys)
    if unknown:
        raise DistributionError(f"{where}: unknown key {unknown[0]!r}; allowed: {', '.join(sorted(keys))}")
    missing = sorted(keys - set(table))
    if missing:
        raise DistributionError(f"{where}: missing key {missing[0]!r}")
    fields = table["fields"]
    if not isinstance(fields, list) or not fields or not all(isinstance(f, str) for f in fields):
        raise DistributionError(f"{where}: fields must be a non-empty list of plant field names")
    for f in fields:
        if f not in FIELDS:
            raise DistributionError(f"{where}: unknown plant field {f!r}; allowed: {', '.join(FIELDS)}")
    if len(set(fields)) != len(fields):
        raise DistributionError(f"{where}: a field is listed twice")
    n = len(fields)
    log = table["log"]
    if not isinstance(log, list) or len(log) != n or not all(isinstance(v, bool) for v in log):
        raise DistributionError(f"{where}: log must be a list of {n} true/false values, one per field")
    mean = table["mean"]
    if not isinstance(mean, list) or len(mean) != n:
        raise DistributionError(f"{where}: mean must be a list of {n} numbers, one per field")
    mean = [_num(where, "mean", v) for v in mean]
    cov = table["cov"]
    if not isinstance(cov, list) or len(cov) != n or not all(isinstance(r, list) and len(r) == n for r in cov):
        raise DistributionError(f"{where}: cov must be a {n} x {n} list of lists")
    c = np.array([[_num(where, "cov", v) for v in r] for r in cov])
    if not np.allclose(c, c.T, rtol=1e-9, atol=0):
        raise DistributionError(f"{where}: cov must be symmetric")
    try:
        chol = np.linalg.cholesky(c)
    except np.linalg.LinAlgError:
        raise DistributionError(f"{where}: cov must be positive definite") from None
    return MVNormal(tuple(fields), tuple(log), tuple(mean), tuple(tuple(float(v) for v in r) for r in chol))


def mvnormal_toml(fields, log, mean, cov) -> str:
    """The ``[mvnormal]`` table as TOML text (numbers to 17 significant digits)."""
    f = lambda v: repr(float(v))  # noqa: E731
    rows = ",\n  ".join("[" + ", ".join(f(v) for v in r) + "]" for r in np.asarray(cov))
    return (
        "[mvnormal]\n"
        f"fields = [{', '.join(repr(str(x)).replace(chr(39), chr(34)) for x in fields)}]\n"
        f"log = [{', '.join('true' if x else 'false' for x in log)}]\n"
        f"mean = [{', '.join(f(v) for v in mean)}]\n"
        f"cov = [\n  {rows},\n]\n"
    )


def parse_dist(data: Mapping[str, Any], *, source: str = "distributions", _depth: int = 0) -> DistSpec:
    """A :class:`DistSpec` from a parsed TOML mapping (see the module docstring)."""
    if not isinstance(data, Mapping):
        raise DistributionError(f"{source}: expected tables [plant], [x0], [sensor], [disturbance]")
    entries: dict[str, Any] = {}
    if "extends" in data:
        base = data["extends"]
        if not isinstance(base, str) or base not in DIST_PRESETS:
            raise DistributionError(f"{source}: extends must name a preset ({', '.join(DIST_PRESETS)}), got {base!r}")
        if _depth > 4:
            raise DistributionError(f"{source}: extends nests too deep")
        entries.update(dict(dist_preset(base, _depth=_depth + 1).entries))
    for section, table in data.items():
        if section == "extends":
            continue
        if section == "mvnormal":
            mv = _parse_mvnormal(table, source)
            for i, f in enumerate(mv.fields):
                if f"plant.{f}" in entries and not isinstance(entries[f"plant.{f}"], Joint):
                    raise DistributionError(f"{source}: plant.{f} is given in [plant] and in [mvnormal]; give it once")
                entries[f"plant.{f}"] = Joint(mv, i)
            continue
        if section not in SECTIONS:
            if section in FIELDS:
                raise DistributionError(
                    f"{source}: unknown field {section!r} at top level; plant fields go in the [plant] table"
                )
            raise DistributionError(
                f"{source}: unknown table [{section}]; allowed: {', '.join(SECTIONS)} (and extends = NAME)"
            )
        if not isinstance(table, Mapping):
            raise DistributionError(f"{source}: [{section}] must be a table of NAME = number or {{ dist = ... }}")
        for field, raw in table.items():
            name = f"{section}.{field}"
            if isinstance(entries.get(name), Joint):
                raise DistributionError(f"{source}: {name} is given in [plant] and in [mvnormal]; give it once")
            if field not in SECTIONS[section]:
                raise DistributionError(
                    f"{source}: unknown field {name!r}; allowed in [{section}]: {', '.join(SECTIONS[section])}"
                )
            entries[name] = _parse_entry(name, raw, source)
    if "x0.alpha" in entries and "x0.tilt" in entries:
        raise DistributionError(f"{source}: give x0.alpha or x0.tilt (alpha = pi + tilt), not both")
    return DistSpec(tuple(sorted(entries.items(), key=lambda kv: _ORDER[kv[0]])), source)


def load_dist(path: str | Path) -> DistSpec:
    """Read and check a TOML distribution file (JSON with a ``.json`` suffix)."""
    data = read_table(path, "distribution", DistributionError)
    return parse_dist(data, source=str(path))


# ----------------------------------------------------------------------- presets

_PRESET_TEXT = {
    "thesis": """\
# The thesis's Table 7.1 ranges (arm and pendulum mass and length).
# Masses span 50:1 and 500:1: drawn log-uniformly, so that each decade gets its share
# (a uniform draw over 0.005-2.5 kg would put 80 % of pendulums above 0.5 kg).
# Lengths (4:1) are uniform. l_1, J_p and J_a follow by the derived-geometry rule.
[plant]
m_a = { dist = "loguniform", low = 0.06, high = 3.0 }
l_a = { dist = "uniform", low = 0.1, high = 0.4 }
m_p = { dist = "loguniform", low = 0.005, high = 2.5 }
l_p = { dist = "uniform", low = 0.08, high = 0.35 }
""",
    "qube2-tolerances": """\
# Manufacturing and identification tolerances of a QUBE-Servo 2 (absolute damping values:
# meant for the qube2 preset). Masses and lengths +-10 %, motor resistance +-20 %
# (temperature), pendulum damping log-uniform from identified values in the literature
# (1e-5) to Quanser's published 5e-4 N m s/rad, arm damping +-20 % (no identified value
# known to ripjax: an assumption).
[plant]
m_p = { dist = "relative", pct = 10 }
l_p = { dist = "relative", pct = 10 }
m_a = { dist = "relative", pct = 10 }
l_a = { dist = "relative", pct = 10 }
b_p = { dist = "loguniform", low = 1e-5, high = 5e-4 }
b_a = { dist = "relative", pct = 20 }
R_m = { dist = "relative", pct = 20 }
""",
    "qube2-units": """\
# Unit-to-unit spread of the QUBE-Servo 2 (experiments/identify_units.py,
# docs/results/identify_units.md): each field between the 95 % intervals of two units'
# fits (an open-loop unit and a swing-up unit; a field a unit's logs do not identify:
# its value), the input delay uniform up to one 2 ms controller sample (the longest
# the engine simulates). Two units only: a spread measured on two samples, not a population's.
[plant]
J_p = { dist = "loguniform", low = 1.15e-05, high = 2.48e-05 }
b_p = { dist = "loguniform", low = 5e-07, high = 0.0003 }
k_t = { dist = "loguniform", low = 0.0189, high = 0.0444 }
b_a = { dist = "loguniform", low = 1.91e-05, high = 0.00108 }
k_s = { dist = "loguniform", low = 0.000247, high = 0.0247 }
J_a = { dist = "loguniform", low = 6.62e-05, high = 0.000278 }
delay = { dist = "uniform", low = 0, high = 0.002 }
""",
}


def dist_preset_text(name: str) -> str:
    """The TOML text of a distribution preset."""
    try:
        return _PRESET_TEXT[name]
    except KeyError:
        raise DistributionError(f"unknown distribution preset {name!r}; choose one of {', '.join(_PRESET_TEXT)}") from None


def dist_preset(name: str, *, _depth: int = 0) -> DistSpec:
    """A named :class:`DistSpec`: ``thesis``, ``qube2-tolerances`` or ``qube2-units``."""
    return parse_dist(tomllib.loads(dist_preset_text(name)), source=f"distribution preset {name!r}", _depth=_depth)


DIST_PRESETS = tuple(_PRESET_TEXT)


# ----------------------------------------------------------------------- spec


@dataclasses.dataclass(frozen=True)
class DistSpec:
    """The entries of a distribution file, in canonical order; relative entries unresolved."""

    entries: tuple[tuple[str, Any], ...]
    source: str = "distributions"

    def names(self) -> tuple[str, ...]:
        return tuple(n for n, _ in self.entries)

    def merged(self, defaults: Mapping[str, Any]) -> DistSpec:
        """This spec with ``defaults`` added where it has no entry (``x0.alpha`` and
        ``x0.tilt`` count as one)."""
        own = dict(self.entries)
        out = dict(own)
        for k, v in defaults.items():
            if k in own or (k in ("x0.alpha", "x0.tilt") and ({"x0.alpha", "x0.tilt"} & set(own))):
                continue
            out[k] = v
        return DistSpec(tuple(sorted(out.items(), key=lambda kv: _ORDER[kv[0]])), self.source)

    def resolve(self, base: PlantParams) -> ResolvedSpec:
        """Relative entries turned absolute around ``base``; disturbance defaults filled in."""
        out = {}
        for name, d in self.entries:
            if isinstance(d, Relative):
                d = d.around(float(getattr(base, name.split(".", 1)[1])))
            out[name] = d
        if any(n.startswith("disturbance.") for n in out):
            if "disturbance.amplitude" not in out:
                raise DistributionError(f"{self.source}: a [disturbance] table needs 'amplitude' [N m]")
            for k, v in DISTURBANCE_DEFAULTS.items():
                out.setdefault(k, Fixed(v))
        entries = tuple(sorted(out.items(), key=lambda kv: _ORDER[kv[0]]))
        rs = ResolvedSpec(entries=entries, base=tuple(float(getattr(base, f)) for f in FIELDS), source=self.source,
                          residual=freeze_residual(base.residual))
        if rs.n_cells > MAX_GRID_CELLS:
            raise DistributionError(f"{self.source}: the grid has {rs.n_cells} cells, more than {MAX_GRID_CELLS}")
        return rs


@dataclasses.dataclass(frozen=True)
class ResolvedSpec:
    """Absolute distributions bound to a nominal plant: hashable, a static argument of the
    jitted sweep. ``base`` is the nominal :class:`PlantParams` as a tuple of floats."""

    entries: tuple[tuple[str, Any], ...]
    base: tuple[float, ...]
    source: str = "distributions"
    residual: Any = None  # a gray-box nominal plant's residual, frozen (ripjax.residual.freeze_residual)

    # -- structure ---------------------------------------------------------------
    @property
    def dists(self) -> dict[str, Any]:
        return dict(self.entries)

    @property
    def grid_entries(self) -> tuple[tuple[str, Grid], ...]:
        return tuple((n, d) for n, d in self.entries if isinstance(d, Grid))

    @property
    def n_cells(self) -> int:
        return int(np.prod([len(d.values) for _, d in self.grid_entries], dtype=np.int64)) if self.grid_entries else 1

    @property
    def sampled(self) -> tuple[str, ...]:
        """Entries that vary (not fixed)."""
        return tuple(n for n, d in self.entries if not isinstance(d, Fixed))

    @property
    def derived(self) -> tuple[str, ...]:
        """Plant fields not in the file whose value follows from sampled ones."""
        s = {n.split(".", 1)[1] for n in self.sampled if n.startswith("plant.")}
        given = {n.split(".", 1)[1] for n, _ in self.entries if n.startswith("plant.")}
        out = []
        if "l_p" in s and "l_1" not in given:
            out.append("plant.l_1")
        if s & {"m_p", "l_p"} and "J_p" not in given:
            out.append("plant.J_p")
        if s & {"m_a", "l_a"} and "J_a" not in given:
            out.append("plant.J_a")
        return tuple(out)

    @property
    def columns(self) -> tuple[str, ...]:
        """Names of the per-sample values a sweep records: entries, then derived fields."""
        return tuple(n for n, _ in self.entries) + self.derived

    @property
    def has_sensor(self) -> bool:
        return any(n.startswith("sensor.") for n, _ in self.entries)

    @property
    def has_disturbance(self) -> bool:
        return any(n.startswith("disturbance.") for n, _ in self.entries)

    def base_params(self) -> PlantParams:
        return PlantParams(*self.base, residual=thaw_residual(self.residual))

    def describe(self) -> dict:
        return {n: describe(d) for n, d in self.entries}

    # -- sampling (traced, one sample) -------------------------------------------
    def sample(self, key, index) -> dict:
        """Values of every entry for the sample with global ``index`` (float64 scalars),
        plus the derived plant fields. ``key``: the sample's key ``fold_in(root, index)``."""
        k = jax.random.fold_in(key, 0)
        vals = {}
        grid = self.grid_entries
        if grid:
            cell = jnp.asarray(index) % self.n_cells
            for name, d in reversed(grid):  # C order: the last entry varies fastest
                m = len(d.values)
                vals[name] = jnp.asarray(d.values, jnp.float64)[cell % m]
                cell = cell // m
        joints = {}
        for name, d in self.entries:
            if isinstance(d, Joint):
                joints.setdefault(d.joint, None)
            elif not isinstance(d, Grid):
                vals[name] = d.sample(jax.random.fold_in(k, variable_key(name)))
        for mv in joints:  # one draw per joint normal, keyed by its first field
            vals.update(mv.sample_all(jax.random.fold_in(k, variable_key("mvnormal." + mv.fields[0]))))
        plant = self.plant(vals)
        for name in self.derived:
            vals[name] = getattr(plant, name.split(".", 1)[1])
        return {n: vals[n] for n in self.columns}

    def plant(self, vals: Mapping[str, Any]) -> PlantParams:
        """The simulated plant: the nominal one with sampled fields replaced and the derived
        geometry rule applied (module docstring)."""
        base = self.base_params()
        p = {f: vals.get(f"plant.{f}", jnp.asarray(getattr(base, f), jnp.float64)) for f in FIELDS}
        given = {n.split(".", 1)[1] for n, _ in self.entries if n.startswith("plant.")}

        def ratio(f):
            b = getattr(base, f)
            return p[f] / b if (f in given and b != 0) else 1.0

        if "l_1" not in given and "l_p" in given:
            p["l_1"] = base.l_1 * ratio("l_p")
        if "J_p" not in given:
            p["J_p"] = base.J_p * ratio("m_p") * ratio("l_p") ** 2
        if "J_a" not in given:
            p["J_a"] = base.J_a * ratio("m_a") * ratio("l_a") ** 2
        return PlantParams(**{f: jnp.asarray(p[f], jnp.float64) for f in FIELDS}, residual=base.residual)

    def x0(self, vals: Mapping[str, Any]):
        """Initial state ``(theta, theta_dot, alpha, alpha_dot)``; ``alpha = pi + tilt`` if
        ``x0.tilt`` is given; components not given are 0."""
        z = jnp.zeros((), jnp.float64)
        g = lambda n: vals.get(f"x0.{n}", z)  # noqa: E731
        alpha = jnp.pi + vals["x0.tilt"] if "x0.tilt" in vals else g("alpha")
        return jnp.stack([g("theta"), g("theta_dot"), alpha, g("alpha_dot")])

    # -- rejection rules -------------------------------------------------------------
    def rules(self) -> tuple[str, ...]:
        """Texts of the rejection rules, in the order they are checked (code = position)."""
        out = [f"plant.{f} {_RULES[f][1]}" for f in FIELDS]
        out.append("plant.l_1 must be <= plant.l_p")
        out.append("x0 must be finite")
        if self.has_sensor:
            out += ["sensor.noise_theta must be >= 0", "sensor.noise_alpha must be >= 0", "sensor.counts_per_rev must be >= 0"]
        if self.has_disturbance:
            out += ["disturbance.amplitude must be finite", "disturbance.start must be finite", "disturbance.width must be > 0"]
        return tuple(out)

    def check(self, plant: PlantParams, x0, vals: Mapping[str, Any], sensor_vals=None):
        """``(accepted, code)``: code = index in :meth:`rules` of the first broken rule, -1 if none."""
        conds = []
        for f in FIELDS:
            v = getattr(plant, f)
            conds.append(jnp.isfinite(v) & _VECTOR_RULES[_RULES[f][1]](v))
        conds.append(plant.l_1 <= plant.l_p)
        conds.append(jnp.all(jnp.isfinite(x0)))
        if self.has_sensor:
            nt, na, cpr = sensor_vals
            conds += [jnp.isfinite(nt) & (nt >= 0), jnp.isfinite(na) & (na >= 0), jnp.isfinite(cpr) & (cpr >= 0)]
        if self.has_disturbance:
            w = vals["disturbance.width"]
            conds += [
                jnp.isfinite(vals["disturbance.amplitude"]),
                jnp.isfinite(vals["disturbance.start"]),
                jnp.isfinite(w) & (w > 0),
            ]
        ok = jnp.stack(conds)
        accepted = jnp.all(ok)
        code = jnp.where(accepted, -1, jnp.argmin(ok)).astype(jnp.int32)  # first False
        return accepted, code


# The rules of ripjax.params, vectorized (keyed by their text, so that both stay in step;
# tests/test_distributions.py checks them against validate_params).
_VECTOR_RULES = {
    "must be > 0": lambda v: v > 0,
    "must be >= 0": lambda v: v >= 0,
    "must be in (0, 1]": lambda v: (v > 0) & (v <= 1),
    "must be in [-1000, 1000] V": lambda v: jnp.abs(v) <= 1e3,
    "must be in [0, 1] s": lambda v: (v >= 0) & (v <= 1),
    "must be in [-100, 100] rad": lambda v: jnp.abs(v) <= 100.0,
}
assert {r for _, r in _RULES.values()} <= set(_VECTOR_RULES), "a params rule has no vectorized form"
