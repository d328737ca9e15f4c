"""Closed loops by name, configured from one TOML table per component.

Names: a stabilizer (``lqr``, ``lqg``, ``l1-lqg``), a swing-up (``energy``, ``pd``, ``ebpd``),
``SWINGUP+STABILIZER`` (e.g. ``ebpd+l1-lqg``) for the switching supervisor, ``mpc``: model
predictive control (:mod:`ripjax.controllers.mpc`), which swings up and balances in one law,
or ``policy``: a
policy trained on :mod:`ripjax.env` (its ``.npz`` file in ``[policy] file``), which swings
up and balances by itself (it starts hanging where a start state is not given).

Configuration (``ripjax simulate --print-config NAME`` prints the defaults as TOML):

===============  ============================================================================
table            keys
===============  ============================================================================
``[timing]``     ``ctrl_dt`` controller sample time [s] (a multiple of the plant's ``dt``)
``[lqr]``        ``Q`` (4 diagonal weights on theta, theta_dot, alpha, alpha_dot), ``R``,
                 ``discrete`` (dlqr at ``ctrl_dt``; false: continuous lqr)
``[kalman]``     ``Vd`` (4 diagonal process-noise variances per sample), ``Vn`` (2, for
                 theta and alpha)
``[l1]``         ``law`` (``gradient``/``pwc``), ``gamma``, ``k``, ``omega_min``,
                 ``omega_max``, ``theta_max``, ``sigma_max``, ``Q`` (4 diagonal, Lyapunov)
``[energy]``     ``mu``, ``a_max`` [rad/s^2], ``e_ref`` [J], ``k_c``, ``k_cd``
``[pd]``         ``kp_theta`` [V/rad], ``kd_theta`` [V s/rad], ``kp_alpha``, ``kd_alpha`` [s]
``[ebpd]``       as ``[pd]`` plus ``e_ref`` [J]
``[supervisor]`` ``alpha_switch``, ``alpha_release`` [rad], ``energy_frac``
``[mpc]``        ``horizon`` (samples), ``iterations`` (iLQR per sample), ``substeps`` (RK4 per
                 sample) -- integers, static; weights ``w_theta``, ``w_theta_dot``,
                 ``w_alpha``, ``w_alpha_dot``, ``w_energy``, ``r``, ``w_terminal``;
                 ``u_seed`` [V], ``vel_cutoff_hz`` [Hz], ``v_max`` [V] (the constraint);
                 ``model``: the MPC's own plant model, a preset name (``""``: the nominal
                 model given alongside), apart from the simulated plant
``[sensor]``     ``noise_std`` (2, [rad]), ``counts_per_rev`` (0: no quantization)
``[policy]``     ``file``: a policy written by ``ripjax.env.policy.save_policy`` (a path,
                 relative to the working directory); its sample time is the file's
===============  ============================================================================

The controllers' nominal model is the plant preset or file given alongside; robustness
sweeps keep it fixed while the simulated plant varies. Defaults are per preset
(:func:`default_config`) and realizable: the thesis's LQR weights saturate the motor at
small errors and, designed in continuous time, are unstable when sampled at 2 ms (see
``docs/controllers.md``).
"""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from .controllers.base import Controller
from .controllers.l1 import THESIS_L1, l1_design, l1_gains, l1_lqg_controller
from .controllers.lqg import THESIS_Q, lqg_controller, lqg_gains, lqr_controller, lqr_design, lqr_gains
from .controllers.mpc import MPC_DEFAULTS, mpc_controller, mpc_gains
from .controllers.supervisor import supervisor, supervisor_gains
from .controllers.swingup import (
    THESIS_PD,
    ebpd_gains,
    ebpd_swingup,
    energy_gains,
    energy_swingup,
    pd_gains,
    pd_swingup,
    stall_acceleration,
)
from .dynamics import upright_energy
from .engine import RolloutConfig
from .errors import RipjaxError
from .io import read_table
from .params import PRESETS, PlantParams, preset
from .sensors import Sensor

__all__ = [
    "STABILIZERS",
    "SWINGUPS",
    "PLANNERS",
    "ClosedLoop",
    "ConfigError",
    "build",
    "default_config",
    "parse_name",
    "load_config",
    "merge_config",
    "config_to_toml",
]

STABILIZERS = ("lqr", "lqg", "l1-lqg")
SWINGUPS = ("energy", "pd", "ebpd")
# Loops that swing up and balance in one law (both roles, as a learned policy), built here.
PLANNERS = ("mpc",)
# Closed loops built by a higher layer, looked up by name at build time ("module:function",
# imported only then, so that this module does not depend on it):
# ``function(model, cfg, source) -> (controller, gains, ctrl_dt)``.
LOOP_BUILDERS = {"policy": "ripjax.env.policy:policy_from_config"}
MPC_CTRL_DT = 0.01  # the MPC's default sample time [s]


class ConfigError(RipjaxError):
    """A closed-loop name or configuration was refused; the message names the key."""


class ClosedLoop(NamedTuple):
    name: str
    controller: Controller
    gains: Any
    ctrl_dt: float  # controller sample time [s]
    sensor: Sensor | None
    config: dict  # the resolved configuration

    def rollout_config(self, duration: float, dt: float = 1e-3, **fields) -> RolloutConfig:
        """The :class:`~ripjax.engine.RolloutConfig` that runs this loop for ``duration`` [s]
        at plant step ``dt`` [s]: ``ctrl_every = ctrl_dt / dt`` plant steps per controller
        sample, which must be an integer (the gains were designed at ``ctrl_dt``);
        ``fields``: the other :class:`~ripjax.engine.RolloutConfig` fields. Raises
        ``ValueError`` naming ``ctrl_dt`` and ``dt`` otherwise."""
        dt = float(dt)
        n = self.ctrl_dt / dt if math.isfinite(dt) and dt > 0 else math.nan
        if not (math.isfinite(n) and round(n) >= 1 and abs(n - round(n)) <= 1e-9 * n):
            raise ValueError(f"the controller sample time ctrl_dt = {self.ctrl_dt} s must be an integer multiple "
                             f"of the plant step dt = {dt} s")  # fmt: skip
        return RolloutConfig(duration=duration, dt=dt, ctrl_every=int(round(n)), **fields)


def parse_name(name: str) -> tuple[str | None, str | None]:
    """``(swingup, stabilizer)`` of a closed-loop name; either may be None."""
    if name in LOOP_BUILDERS or name in PLANNERS:  # a learned policy, an MPC: both roles
        return name, name
    parts = name.split("+")
    if len(parts) == 1:
        (p,) = parts
        if p in STABILIZERS:
            return None, p
        if p in SWINGUPS:
            return p, None
    elif len(parts) == 2 and parts[0] in SWINGUPS and parts[1] in STABILIZERS:
        return parts[0], parts[1]
    raise ConfigError(
        f"unknown controller {name!r}: use a stabilizer ({', '.join(STABILIZERS)}), a swing-up "
        f"({', '.join(SWINGUPS)}), SWINGUP+STABILIZER, e.g. ebpd+l1-lqg, {', '.join(PLANNERS)}, "
        f"or a trained {', '.join(LOOP_BUILDERS)}"
    )


def _tables_for(name: str) -> list[str]:
    if name in LOOP_BUILDERS or name in PLANNERS:
        return ["timing", name, "sensor"]
    sw, st = parse_name(name)
    t = ["timing"]
    if st is not None:
        t.append("lqr")
        if st in ("lqg", "l1-lqg"):
            t.append("kalman")
        if st == "l1-lqg":
            t.append("l1")
    if sw is not None:
        t.append(sw)
    if sw is not None and st is not None:
        t.append("supervisor")
    t.append("sensor")
    return t


def default_config(model: PlantParams, name: str, preset_name: str | None = None) -> dict:
    """Default settings of every table that ``name`` uses, for the nominal ``model``.

    LQR weights: ``thesis`` keeps the thesis's ``Q = diag(1, 1, 10, 100)``, ``R = 0.01``;
    other plants get ``Q = diag(10, 0, 10, 0)`` with ``R`` chosen so that a 15.66 degree
    tilt asks for about ``V_max`` (``qube2``: ``R = 3``, which lands next to Quanser's
    published balance gain; ``rotpen``: ``R = 1``). Energy swing-up: ``a_max`` half the
    stall acceleration, ``mu E_up = 10 a_max``, arm centring ``k_c = 0.3 a_max`` [1/s^2],
    ``k_cd = 0.1 a_max`` [1/s] (without it the arm wanders a full turn and the catch
    saturates the motor). PD gains: the thesis's reported values. MPC: a 10 ms sample,
    :data:`ripjax.controllers.mpc.MPC_DEFAULTS`, the voltage constraint the model's ``V_max``.
    """
    if preset_name == "thesis":
        q, r = list(np.diag(THESIS_Q)), 0.01
    else:
        q, r = [10.0, 0.0, 10.0, 0.0], (1.0 if preset_name == "rotpen" else 3.0)
    e_up = upright_energy(model)
    a_max = 0.5 * stall_acceleration(model)
    full = {
        "timing": {"ctrl_dt": 2e-3},
        "lqr": {"Q": q, "R": r, "discrete": True},
        "kalman": {"Vd": [1e-6, 1e-3, 1e-6, 1e-3], "Vn": [1e-6, 1e-6]},
        "l1": {"law": "gradient", **{k: float(v) for k, v in THESIS_L1.items() if k != "Q"},
               "Q": [float(v) for v in np.diag(THESIS_L1["Q"])]},  # fmt: skip
        "energy": {"mu": 10.0 * a_max / e_up, "a_max": a_max, "e_ref": e_up, "k_c": 0.3 * a_max, "k_cd": 0.1 * a_max},
        "pd": dict(THESIS_PD),
        "ebpd": {**THESIS_PD, "e_ref": e_up},
        "supervisor": {"alpha_switch": math.pi / 6, "alpha_release": math.pi / 4, "energy_frac": 0.5},
        "sensor": {"noise_std": [0.0, 0.0], "counts_per_rev": 0.0},
        "policy": {"file": ""},
        "mpc": {**MPC_DEFAULTS, "v_max": float(model.V_max), "model": ""},
    }
    if name in PLANNERS:
        full["timing"]["ctrl_dt"] = MPC_CTRL_DT
    if preset_name == "qube2":
        full["energy"].update(mu=3.0 * a_max / e_up, e_ref=1.03 * e_up)
        full["supervisor"].update(alpha_switch=math.radians(35.0), alpha_release=math.radians(50.0))
    return {t: copy.deepcopy(full[t]) for t in _tables_for(name)}


# ---------------------------------------------------------------- validation

_VECTORS = {("lqr", "Q"): 4, ("kalman", "Vd"): 4, ("kalman", "Vn"): 2, ("l1", "Q"): 4, ("sensor", "noise_std"): 2}
_BOOLS = {("lqr", "discrete")}
_STRINGS = {("l1", "law"): ("gradient", "pwc"), ("mpc", "model"): ("", *PRESETS)}
# integer settings: (low, high), both allowed
_INTS = {("mpc", "horizon"): (2, 400), ("mpc", "iterations"): (1, 20), ("mpc", "substeps"): (1, 20)}
_ANY_SIGN = {("energy", "mu"), ("mpc", "u_seed")}
_PATHS = {("policy", "file")}
_NONNEG = {("energy", "k_c"), ("energy", "k_cd"), ("sensor", "counts_per_rev"), ("energy", "e_ref"), ("ebpd", "e_ref"),
           *(("mpc", k) for k in ("w_theta", "w_theta_dot", "w_alpha", "w_alpha_dot", "w_energy", "w_terminal"))}


def merge_config(base: dict, override: dict, *, source: str = "config") -> dict:
    """``base`` with the tables/keys of ``override`` replaced, each value checked.

    Unknown tables or keys, wrong types, non-finite numbers, wrong vector lengths and
    out-of-range values are refused with a :class:`ConfigError` naming ``table.key``.
    """
    out = copy.deepcopy(base)
    for table, values in override.items():
        if table not in out:
            raise ConfigError(f"{source}: unknown table [{table}] for this controller; allowed: {', '.join(out)}")
        if not isinstance(values, dict):
            raise ConfigError(f"{source}: [{table}] must be a table of key = value")
        for key, v in values.items():
            where = f"{source}: {table}.{key}"
            if key not in out[table]:
                raise ConfigError(f"{where} is not a setting; allowed in [{table}]: {', '.join(out[table])}")
            out[table][key] = _check_value(where, (table, key), v)
    return out


def _check_value(where: str, tk: tuple[str, str], v):
    if tk in _PATHS:
        if not isinstance(v, str) or not v:
            raise ConfigError(f"{where} must be a file path (a non-empty string), got {v!r}")
        return v
    if tk in _BOOLS:
        if not isinstance(v, bool):
            raise ConfigError(f"{where} must be true or false, got {v!r}")
        return v
    if tk in _STRINGS:
        if v not in _STRINGS[tk]:
            raise ConfigError(f"{where} must be one of {', '.join(_STRINGS[tk])}, got {v!r}")
        return v
    if tk in _INTS:
        lo, hi = _INTS[tk]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or v != int(v) or not lo <= v <= hi:
            raise ConfigError(f"{where} must be an integer in [{lo}, {hi}], got {v!r}")
        return int(v)
    if tk in _VECTORS:
        n = _VECTORS[tk]
        if not isinstance(v, list) or len(v) != n:
            raise ConfigError(f"{where} must be a list of {n} numbers, got {v!r}")
        vals = [_number(where, x) for x in v]
        if any(x < 0 for x in vals):
            raise ConfigError(f"{where} entries must be >= 0 (diagonal of a covariance/weight), got {v!r}")
        return vals
    x = _number(where, v)
    if tk in _NONNEG:
        if x < 0:
            raise ConfigError(f"{where} must be >= 0, got {x}")
    elif x <= 0 and tk not in _ANY_SIGN:
        raise ConfigError(f"{where} must be > 0, got {x}")
    return x


def _number(where: str, v) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(f"{where} must be a number, got {v!r}")
    if not math.isfinite(v):
        raise ConfigError(f"{where} must be finite, got {v!r}")
    return float(v)


def load_config(path: str | Path) -> dict:
    """The tables of a TOML loop configuration file (JSON with a ``.json`` suffix)."""
    return read_table(path, "config", ConfigError)


def config_to_toml(config: dict) -> str:
    """TOML text of a resolved configuration (flat tables of numbers, lists, bools, strings)."""

    def fmt(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return f'"{v}"'
        if isinstance(v, list):
            return "[" + ", ".join(fmt(x) for x in v) + "]"
        if isinstance(v, int):
            return str(v)
        return repr(float(v))

    lines = []
    for table, values in config.items():
        lines.append(f"[{table}]")
        lines += [f"{k} = {fmt(v)}" for k, v in values.items()]
        lines.append("")
    return "\n".join(lines)


# ---------------------------------------------------------------- building


def _stabilizer(name: str, model: PlantParams, cfg: dict, ts: float):
    lq = cfg["lqr"]
    try:
        design = lqr_design(model, np.diag(lq["Q"]), [[lq["R"]]], Ts=ts, discrete=lq["discrete"])
    except ValueError as e:
        raise ConfigError(f"[lqr]: {e}") from None
    if name == "lqr":
        return lqr_controller(), lqr_gains(design)
    kf = cfg["kalman"]
    try:
        g = lqg_gains(design, np.diag(kf["Vd"]), np.diag(kf["Vn"]))
    except ValueError as e:
        raise ConfigError(f"[kalman]: {e}") from None
    if name == "lqg":
        return lqg_controller(), g
    l1 = dict(cfg["l1"])
    law, q = l1.pop("law"), l1.pop("Q")
    try:
        d = l1_design(design, np.diag(q))
        return l1_lqg_controller(), l1_gains(g, d, Ts=ts, law=law, **l1)
    except ValueError as e:
        raise ConfigError(f"[l1]: {e}") from None


def _swingup(name: str, model: PlantParams, cfg: dict):
    if name == "energy":
        return energy_swingup(), energy_gains(model, **cfg["energy"])
    if name == "pd":
        return pd_swingup(), pd_gains(**cfg["pd"])
    return ebpd_swingup(), ebpd_gains(model, **cfg["ebpd"])


def build(name: str, model: PlantParams, config: dict | None = None, *, preset_name: str | None = None,
          source: str = "config") -> ClosedLoop:  # fmt: skip
    """The controller and gains of the closed loop ``name`` for the nominal ``model``.

    ``config`` overrides the defaults (:func:`default_config`) table by table; ``source``
    names it in error messages (e.g. the TOML file's path). The loop's
    :meth:`ClosedLoop.rollout_config` gives the rollout settings that keep its sample time.
    """
    cfg = default_config(model, name, preset_name)
    if config:
        cfg = merge_config(cfg, config, source=source)
    ts = cfg["timing"]["ctrl_dt"]
    if name in LOOP_BUILDERS:
        import importlib

        mod, fn = LOOP_BUILDERS[name].split(":")
        ctrl, g, ts_own = getattr(importlib.import_module(mod), fn)(model, cfg, source)
        asked = (config or {}).get("timing", {}).get("ctrl_dt")
        if asked is not None and abs(float(asked) - ts_own) > 1e-12 * ts_own:
            raise ConfigError(f"{source}: timing.ctrl_dt = {asked} s, but the {name} runs at its own sample time "
                              f"{ts_own} s (leave timing.ctrl_dt out)")  # fmt: skip
        cfg["timing"]["ctrl_dt"] = ts = ts_own
        return ClosedLoop(name=name, controller=ctrl, gains=g, ctrl_dt=ts, sensor=_sensor(cfg), config=cfg)
    if name in PLANNERS:
        return ClosedLoop(name=name, controller=_mpc_controller(cfg), gains=_mpc_gains(model, cfg, ts), ctrl_dt=ts,
                          sensor=_sensor(cfg), config=cfg)  # fmt: skip
    sw, st = parse_name(name)
    if st is not None:
        c_st, g_st = _stabilizer(st, model, cfg, ts)
    if sw is not None:
        c_sw, g_sw = _swingup(sw, model, cfg)
    if sw is not None and st is not None:
        s = cfg["supervisor"]
        try:
            g = supervisor_gains(model, g_sw, g_st, alpha_switch=s["alpha_switch"],
                                 alpha_release=s["alpha_release"], energy_frac=s["energy_frac"])  # fmt: skip
        except ValueError as e:
            raise ConfigError(f"[supervisor]: {e}") from None
        ctrl = supervisor(c_sw, c_st)
    elif st is not None:
        ctrl, g = c_st, g_st
    else:
        ctrl, g = c_sw, g_sw
    return ClosedLoop(name=name, controller=ctrl, gains=g, ctrl_dt=ts, sensor=_sensor(cfg), config=cfg)


_MPC_STATIC = ("horizon", "iterations", "substeps")


def _mpc_controller(cfg: dict) -> Controller:
    return mpc_controller(*(int(cfg["mpc"][k]) for k in _MPC_STATIC))


def _mpc_gains(model: PlantParams, cfg: dict, ts: float):
    """The MPC's gains: its model is ``[mpc] model`` (a preset) where given, else ``model``."""
    m = dict(cfg["mpc"])
    name = m.pop("model")
    own = preset(name) if name else model
    for k in _MPC_STATIC:
        m.pop(k)
    try:
        return mpc_gains(own, ts, v_max=m.pop("v_max"), **m)
    except ValueError as e:
        raise ConfigError(f"[mpc]: {e}") from None


def _sensor(cfg: dict) -> Sensor | None:
    sc = cfg["sensor"]
    if any(v > 0 for v in sc["noise_std"]) or sc["counts_per_rev"] > 0:
        return Sensor(noise_std=jnp.asarray(sc["noise_std"]), counts_per_rev=jnp.asarray(sc["counts_per_rev"]))
    return None
