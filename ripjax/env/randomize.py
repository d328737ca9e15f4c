r"""Domain randomization: per-env :class:`~ripjax.env.core.EnvParams` drawn from ripjax's
distributions (the presets of :mod:`ripjax.distributions`, or any distribution file).

The draws are the sweep's: env ``i`` of a batch drawn with ``key`` gets the plant (and
encoder settings) of sweep sample ``i`` under ``fold_in(key, i)``
(:meth:`ripjax.distributions.ResolvedSpec.sample` and ``.plant``, with the derived
geometry rule: a link keeps its shape when its mass or length is drawn). Draws that break
a physical rule (e.g. a mass <= 0 from a wide normal) are replaced by the nominal plant
and counted in ``accepted``; nothing is clipped. The ``[x0]`` and ``[disturbance]`` tables
of a distribution are ignored here: the task sets the start state.

::

    spec = randomizer("thesis", base=ripjax.preset("rotpen"))
    params, accepted = sample_params(key, spec, n=4096, base=env.default_params("rotpen"))
    jax.vmap(env.reset)(keys, params)
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp

from ..distributions import DIST_PRESETS, DistSpec, ResolvedSpec, dist_preset, load_dist
from ..params import FIELDS, PlantParams
from ..sensors import Sensor
from .core import EnvParams

__all__ = ["randomizer", "sample_params", "sample_one"]


def randomizer(dist: str | Path | DistSpec, base: PlantParams) -> ResolvedSpec:
    """A distribution (a preset name such as ``"thesis"`` or ``"qube2-tolerances"``, a TOML
    file, or a :class:`~ripjax.distributions.DistSpec`) bound to the nominal plant ``base``."""
    if isinstance(dist, DistSpec):
        spec = dist
    elif isinstance(dist, str) and dist in DIST_PRESETS:
        spec = dist_preset(dist)
    else:
        spec = load_dist(dist)
    return spec.resolve(base)


def sample_one(key, index, spec: ResolvedSpec, base: EnvParams):
    """``(EnvParams, accepted)`` of draw ``index`` (traced; ``key`` is the draw's own key)."""
    dtype = jnp.asarray(base.plant.g).dtype
    vals = spec.sample(key, index)
    plant = spec.plant(vals)
    nt = vals.get("sensor.noise_theta", base.sensor.noise_std[0])
    na = vals.get("sensor.noise_alpha", base.sensor.noise_std[1])
    cpr = vals.get("sensor.counts_per_rev", base.sensor.counts_per_rev)
    sens_vals = (nt, na, cpr) if spec.has_sensor else None
    x0 = jnp.zeros(4)
    ok, _ = spec.check(plant, x0, vals, sens_vals)
    nominal = spec.base_params()
    plant = PlantParams(*[jnp.where(ok, getattr(plant, f), getattr(nominal, f)).astype(dtype) for f in FIELDS],
                        residual=plant.residual)
    ns = jnp.where(ok, jnp.stack([jnp.asarray(nt, dtype), jnp.asarray(na, dtype)]), base.sensor.noise_std)
    cpr = jnp.where(ok, jnp.asarray(cpr, dtype), base.sensor.counts_per_rev)
    return EnvParams(plant=plant, sensor=Sensor(noise_std=ns.astype(dtype), counts_per_rev=cpr.astype(dtype))), ok


def sample_params(key, spec: ResolvedSpec, n: int, base: EnvParams):
    """``(params, accepted)``: ``n`` envs' :class:`EnvParams` (every leaf with a leading axis
    ``n``) and which draws were accepted (``(n,)`` bool); draw ``i`` uses ``fold_in(key, i)``."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"n (number of envs) must be an integer >= 1, got {n!r}")
    idx = jnp.arange(n)
    return jax.vmap(lambda i: sample_one(jax.random.fold_in(key, i), i, spec, base))(idx)
