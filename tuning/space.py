r"""Search spaces: which closed-loop settings a tuner may change, within which bounds.

A search space is an ordered list of :class:`Setting`\ s. Each names one numeric setting
of a closed-loop configuration as ``table.key`` (the tables of
:mod:`ripjax.closed_loop`, e.g. ``pd.kp_theta``, ``supervisor.alpha_switch``), its
bounds ``[low, high]`` in the setting's physical unit, and a scale:

- ``lin``: :math:`v = l + z (h - l)`;
- ``log``: :math:`v = l (h / l)^z` (needs ``l > 0``; for bounds spanning decades).

Tuners search the normalized cube :math:`z \in [0, 1]^d` (so that a mutation step or a
gradient step means the same for a gain of 1e-4 and one of 1e3) and report physical
values. The map is applied inside ``jit`` (:meth:`SearchSpace.to_physical`), and
:func:`gains_writer` writes the values into a closed loop's gains pytree, so a whole
population of candidates is one ``vmap``.

Tunable inside ``jit``: the leaves of the gains pytree -- the swing-up gains (``[pd]``,
``[ebpd]``, ``[energy]``), the supervisor's windows (``[supervisor]``), the L1 settings
(``[l1]``, numeric keys), the MPC's weights, ``u_seed``, ``v_max`` and ``vel_cutoff_hz``
(``[mpc]``; its horizon, iteration count and substeps shape the program and are set per
configuration; its terminal matrix stays the one designed at build) -- and the LQR and Kalman weights, entry by entry on the diagonal
(``lqr.Q0`` .. ``lqr.Q3``, ``lqr.R``, ``kalman.Vd0`` .. ``Vd3``, ``kalman.Vn0``, ``Vn1``),
which :func:`design_writer` turns into gains with a Riccati solve per candidate
(:mod:`ripjax.riccati`). Refused: ``[l1].Q`` and the LQR weights of an L1 loop (a Lyapunov
solve outside ``jit``), ``[timing]`` and ``[sensor]`` (they change the compiled program).

TOML form: one table per closed-loop table, a value ``[low, high]`` (linear),
``[low, high, "log"]`` or ``{low = .., high = .., scale = ".."}``. Presets
(:data:`SPACE_PRESETS`): ``thesis``, the thesis's GA space (its Appendix D,
``Tune_ModelPD_RIP``: ``x = (Kpal, Kdal, Kpth, Kdth)`` = ``(kp_alpha, kd_alpha, kp_theta,
kd_theta)``, ``LB = 1e-4``, ``UB = (15, 15, 3, 3)``, linear, as MATLAB's ``ga`` searches),
and ``wide``, the same four gains over decades on a log scale; both apply to the
swing-up table (``[pd]`` or ``[ebpd]``). Examples and the thesis's table: ``docs/tuning.md``.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, Callable

import jax.numpy as jnp
import numpy as np

from ripjax.closed_loop import ConfigError, ClosedLoop, default_config, merge_config, parse_name
from ripjax.errors import RipjaxError
from ripjax.params import PlantParams

__all__ = [
    "SCALES",
    "SPACE_PRESETS",
    "SpaceError",
    "Setting",
    "SearchSpace",
    "space_preset",
    "space_from_dict",
    "load_space",
    "space_to_toml",
    "setting_path",
    "gains_writer",
    "tuned_config",
]

SCALES = ("lin", "log")


class SpaceError(RipjaxError):
    """A search space was refused; the message names the setting and the rule."""


@dataclasses.dataclass(frozen=True)
class Setting:
    """One tunable setting: ``name = "table.key"``, bounds ``low < high`` [the setting's
    unit], ``scale`` ``"lin"`` or ``"log"``."""

    name: str
    low: float
    high: float
    scale: str = "lin"

    def __post_init__(self):
        where = f"setting {self.name!r}"
        if not isinstance(self.name, str) or self.name.count(".") != 1 or not all(self.name.split(".")):
            raise SpaceError(f"{where}: a setting is named 'table.key' (e.g. 'pd.kp_theta')")
        for f in ("low", "high"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise SpaceError(f"{where}: {f} must be a finite number, got {v!r}")
        if not self.low < self.high:
            raise SpaceError(f"{where}: bounds must satisfy low < high, got low = {self.low}, high = {self.high}")
        if self.scale not in SCALES:
            raise SpaceError(f"{where}: scale must be one of {', '.join(SCALES)}, got {self.scale!r}")
        if self.scale == "log" and not self.low > 0:
            raise SpaceError(f"{where}: a log scale needs low > 0, got low = {self.low}")

    @property
    def table(self) -> str:
        return self.name.split(".")[0]

    @property
    def key(self) -> str:
        return self.name.split(".")[1]


@dataclasses.dataclass(frozen=True)
class SearchSpace:
    """An ordered tuple of :class:`Setting` (hashable: usable as a static jit argument)."""

    settings: tuple[Setting, ...]

    def __post_init__(self):
        if not self.settings:
            raise SpaceError("a search space needs at least one setting")
        names = [s.name for s in self.settings]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise SpaceError(f"setting {dup[0]!r} appears more than once in the search space")

    @property
    def dim(self) -> int:
        return len(self.settings)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.settings)

    def _arrays(self, dtype):
        lo = np.array([s.low for s in self.settings])
        hi = np.array([s.high for s in self.settings])
        log = np.array([s.scale == "log" for s in self.settings])
        a = np.where(log, np.log(np.where(log, lo, 1.0)), lo)
        b = np.where(log, np.log(np.where(log, hi, 1.0)), hi)
        return jnp.asarray(a, dtype), jnp.asarray(b - a, dtype), jnp.asarray(log)

    def to_physical(self, z):
        """Physical values of normalized ``z`` (shape ``(..., dim)``, in ``[0, 1]``); traceable."""
        z = jnp.asarray(z)
        a, w, log = self._arrays(z.dtype)
        v = a + z * w
        return jnp.where(log, jnp.exp(v), v)

    def to_normalized(self, v):
        """Inverse of :meth:`to_physical` (NumPy, float64); values outside the bounds give
        ``z`` outside ``[0, 1]``."""
        v = np.asarray(v, np.float64)
        a, w, log = (np.asarray(t) for t in self._arrays(jnp.float64))
        return (np.where(log, np.log(np.where(log, np.maximum(v, 1e-300), 1.0)), v) - a) / w

    def as_dict(self, values) -> dict[str, float]:
        """``{name: value}`` of one physical vector (floats, for JSON)."""
        return {n: float(x) for n, x in zip(self.names, np.asarray(values).tolist())}

    def to_dict(self) -> dict:
        """Nested ``{table: {key: [low, high, scale]}}`` (the TOML form)."""
        out: dict = {}
        for s in self.settings:
            out.setdefault(s.table, {})[s.key] = [s.low, s.high, s.scale]
        return out


# ---------------------------------------------------------------- which settings are tunable

# Tables whose numeric keys are gains leaves (written inside jit) and where they live.
_SWINGUP_TABLES = ("pd", "ebpd", "energy")
_REFUSED = {
    "timing": "the controller sample time changes the compiled rollout",
    "sensor": "sensor settings change the compiled rollout",
}
_REFUSED_KEYS = {("l1", "Q"): "the L1 Lyapunov weight goes through a solve outside jit",
                 ("l1", "law"): "the L1 adaptation law is a choice, not a number",
                 ("lqr", "discrete"): "the design method is a choice, not a number",
                 ("mpc", "horizon"): "the MPC's horizon shapes the compiled program (tune one per configuration)",
                 ("mpc", "iterations"): "the MPC's iteration count shapes the compiled program",
                 ("mpc", "substeps"): "the MPC's RK4 substeps shape the compiled program",
                 ("mpc", "model"): "the MPC's model is a preset's name, not a number"}  # fmt: skip
RICCATI = "@riccati"  # first element of the path of an LQR/Kalman weight (solved inside jit)


def setting_path(name: str, controller: str) -> tuple[str, ...]:
    """Path of ``name`` (``table.key``) in the gains of the closed loop ``controller``, as field names.

    ``pd.kp_theta`` is ``("swing", "kp_theta")`` in a ``pd+lqr`` loop and ``("kp_theta",)``
    in a ``pd`` loop; ``supervisor.*`` sits at the top of a ``SWING+STAB`` loop; ``l1.*``
    under ``"stab"`` there. Refuses (:class:`SpaceError`, naming the setting) a table the
    loop does not have, a key that is not a setting of its table, and settings that cannot
    be tuned inside ``jit`` (see the module docstring).
    """
    table, key = name.split(".") if name.count(".") == 1 else (name, "")
    try:
        sw, st = parse_name(controller)
    except ConfigError as e:
        raise SpaceError(str(e)) from None
    where = f"setting {name!r}"
    config = default_config(_DUMMY_MODEL, controller)
    tables = list(config)
    if table not in tables:
        raise SpaceError(f"{where} is not a setting of controller {controller!r}: no table [{table}] "
                         f"(its tables: {', '.join(tables)})")  # fmt: skip
    keys = config[table]
    base, i = split_vector_key(table, key)
    if base not in keys:
        raise SpaceError(f"{where} is not a setting: [{table}] has {', '.join(keys)}")
    if table in _REFUSED:
        raise SpaceError(f"{where} cannot be tuned inside jit: {_REFUSED[table]}")
    if (table, key) in _REFUSED_KEYS:
        raise SpaceError(f"{where} cannot be tuned inside jit: {_REFUSED_KEYS[(table, key)]}")
    if (table, base) in VECTOR_KEYS and i is None:
        n = VECTOR_KEYS[(table, base)]
        raise SpaceError(f"{where} is a vector: tune its diagonal entries {table}.{base}0 .. {table}.{base}{n - 1}")
    if table in ("lqr", "kalman"):
        if table == "lqr" and st == "l1-lqg":
            raise SpaceError(f"{where} cannot be tuned inside jit: the L1 design's Lyapunov solve depends on the LQR gain")
        return (RICCATI, table, base, -1 if i is None else i)
    if table == "mpc":  # its gains are the table's numeric keys, at the top (one law, no parts)
        return (key,)
    if table not in (*_SWINGUP_TABLES, "supervisor", "l1"):
        raise SpaceError(f"{where} cannot be tuned")
    part = {"supervisor": (), "l1": ("stab",)}.get(table, ("swing",)) if sw is not None and st is not None else ()
    return (*part, key)  # field names: SupervisorGains.swing / .stab, then the part's own field


def _dummy_model() -> PlantParams:
    from ripjax.params import preset

    return preset("qube2")


_DUMMY_MODEL = _dummy_model()  # default_config needs a model only for numeric defaults


def check_space(space: SearchSpace, controller: str, model: PlantParams | None = None,
                preset_name: str | None = None) -> None:  # fmt: skip
    """Refuse a space that does not fit the closed loop ``controller``: unknown or
    untunable settings (see :func:`setting_path`) and bounds the configuration itself
    would refuse (e.g. a negative gain: both bounds are checked with
    :func:`ripjax.closed_loop.merge_config`)."""
    model = _DUMMY_MODEL if model is None else model
    base = default_config(model, controller, preset_name)
    for s in space.settings:
        setting_path(s.name, controller)
        key, i = split_vector_key(s.table, s.key)
        for bound in ("low", "high"):
            v = float(getattr(s, bound))
            if i is not None:
                v = [*base[s.table][key][:i], v, *base[s.table][key][i + 1:]]
            try:
                merge_config(base, {s.table: {key: v}}, source="search space")
            except ConfigError as e:
                raise SpaceError(f"setting {s.name!r}: {bound} = {getattr(s, bound)} is not allowed ({e})") from None


def gains_writer(space: SearchSpace, loop: ClosedLoop, model: PlantParams | None = None) -> Callable[[Any], Any]:
    """``values (dim,) -> gains``: the loop's gains with the space's settings replaced.

    Traceable (use under ``vmap``); the other leaves are the loop's own (shared). Extra
    settings that a controller derives from a tuned one are *not* re-derived (e.g. the
    supervisor's ``alpha_release`` stays as configured when ``alpha_switch`` is tuned):
    tune both when they must move together. LQR and Kalman weights are re-designed inside
    the trace (see :func:`design_writer`, which also returns the design's ``ok`` flag).
    """
    write = design_writer(space, loop, model)
    return lambda values: write(values)[0]


def design_writer(space: SearchSpace, loop: ClosedLoop, model: PlantParams | None = None):
    r"""``values (dim,) -> (gains, ok)``: as :func:`gains_writer`, and where the space holds
    LQR weights (``lqr.Q0`` .. ``lqr.Q3``, ``lqr.R``: :math:`Q = \mathrm{diag}(Q_0..Q_3)`,
    :math:`R`) or Kalman weights (``kalman.Vd0`` .. ``Vd3``, ``kalman.Vn0``, ``Vn1``), the
    gains ``K = dlqr(A_d, B_d, Q, R)`` and ``L = dlqe(A_d, I, C, V_d, V_n)`` solved per call
    with :mod:`ripjax.riccati` (in float64, then cast to the gains' dtype) on the ZOH model
    ``(A_d, B_d)`` of ``model`` (the loop's nominal plant; required then) at the loop's
    ``ctrl_dt``. ``ok`` is False when a design fails (not stabilizable / detectable, not
    converged); the fitness scores such a candidate as failed and diverged. The untuned
    entries keep the loop's configured values. Only the discrete design
    (``lqr.discrete = true``) is re-designed inside jit.
    """
    from ripjax import riccati

    paths = [setting_path(s.name, loop.name) for s in space.settings]
    base = loop.gains
    ric = [i for i, p in enumerate(paths) if p[0] == RICCATI]
    plain = [i for i, p in enumerate(paths) if p[0] != RICCATI]
    if ric:
        if model is None:
            raise SpaceError(f"setting {space.names[ric[0]]!r}: LQR/Kalman weights need the loop's nominal model")
        cfg = loop.config
        if not cfg["lqr"]["discrete"]:
            raise SpaceError(f"setting {space.names[ric[0]]!r}: LQR weights are tuned on the discrete design only "
                             "(lqr.discrete = true)")  # fmt: skip
        from ripjax.controllers.lqg import lqr_design
        from ripjax.linear import C_ANGLES

        d = lqr_design(model, np.diag(cfg["lqr"]["Q"]), [[cfg["lqr"]["R"]]], Ts=loop.ctrl_dt, discrete=True)
        ad, bd = jnp.asarray(d.Ad, jnp.float64), jnp.asarray(d.Bd, jnp.float64)
        sw, st = parse_name(loop.name)
        prefix = (("stab",) if sw is not None else ()) + (("lqg",) if st == "l1-lqg" else ())
        tables = {paths[i][1] for i in ric}
        w0 = {"Q": cfg["lqr"]["Q"], "R": [cfg["lqr"]["R"]]}
        if "kalman" in cfg:
            w0.update(Vd=cfg["kalman"]["Vd"], Vn=cfg["kalman"]["Vn"])

    for i in plain:  # a field the gains do not have is refused now, not in the trace
        _set(base, paths[i], lambda old: old, space.names[i])

    def write(values):
        g = base
        for i in plain:
            g = _set(g, paths[i], lambda old: jnp.asarray(values[i], dtype=jnp.result_type(old, values)))
        ok = jnp.asarray(True)
        if not ric:
            return g, ok
        v64 = jnp.asarray(values).astype(jnp.float64)
        w = {k: jnp.asarray(v, jnp.float64) for k, v in w0.items()}
        for i in ric:
            _, _, key, j = paths[i]
            w[key] = w[key].at[max(j, 0)].set(v64[i])
        if "lqr" in tables:
            K, _, ok_k = riccati.dlqr(ad, bd, jnp.diag(w["Q"]), w["R"][None, :])
            g = _set(g, (*prefix, "K"), lambda old: K[0].astype(jnp.result_type(old)))
            ok = ok & ok_k
        if "kalman" in tables:
            L, _, ok_l = riccati.dlqe(ad, jnp.eye(4), jnp.asarray(C_ANGLES, jnp.float64), jnp.diag(w["Vd"]),
                                      jnp.diag(w["Vn"]))  # fmt: skip
            g = _set(g, (*prefix, "L"), lambda old: L.astype(jnp.result_type(old)))
            ok = ok & ok_l
        return g, ok

    return write


# Vector settings of the configuration, tuned entry by entry as ``table.KEYi`` (``lqr.Q2``:
# the third diagonal entry of the LQR state weight).
VECTOR_KEYS = {("lqr", "Q"): 4, ("kalman", "Vd"): 4, ("kalman", "Vn"): 2}


def split_vector_key(table: str, key: str) -> tuple[str, int | None]:
    """``("Q", 2)`` for ``lqr.Q2``; ``(key, None)`` for a scalar setting."""
    for (t, k), n in VECTOR_KEYS.items():
        if t == table and key.startswith(k) and key[len(k):].isdigit() and int(key[len(k):]) < n:
            return k, int(key[len(k):])
    return key, None


def tuned_config(config: dict, values: dict) -> dict:
    """``config`` (a resolved closed-loop configuration, ``{table: {key: value}}``) with the
    tuned ``values`` (``{"table.key": value}``, as ``result.json``'s ``best``) written in;
    vector entries (``lqr.Q2``) replace one entry of their list. Refuses a name that is not a
    setting of ``config``."""
    out = {t: dict(v) if isinstance(v, dict) else v for t, v in config.items()}
    for name, v in values.items():
        if not isinstance(name, str) or name.count(".") != 1:
            raise SpaceError(f"tuned setting {name!r}: a setting is named 'table.key'")
        table, key = name.split(".")
        base, i = split_vector_key(table, key)
        if table not in out or base not in out[table]:
            raise SpaceError(f"tuned setting {name!r} is not a setting of this closed loop (tables: {', '.join(out)})")
        if i is None:
            out[table][base] = float(v)
        else:
            vec = list(out[table][base])
            vec[i] = float(v)
            out[table][base] = vec
    return out


def _set(tree, path, new, name=""):
    """``tree`` with the field at ``path`` (nested named tuples) set to ``new(old)`` by ``_replace``."""
    if path[0] not in getattr(tree, "_fields", ()):  # one line naming the fields there are
        raise SpaceError(f"setting {name!r}: {type(tree).__name__} has no field {path[0]!r}; its fields: {', '.join(getattr(tree, '_fields', ()))}")
    old = getattr(tree, path[0])
    return tree._replace(**{path[0]: _set(old, path[1:], new, name) if path[1:] else new(old)})


# ---------------------------------------------------------------- presets and TOML

_THESIS_PD = (("kp_alpha", 1e-4, 15.0), ("kd_alpha", 1e-4, 15.0), ("kp_theta", 1e-4, 3.0), ("kd_theta", 1e-4, 3.0))
_WIDE_PD = (("kp_alpha", 1e-4, 30.0), ("kd_alpha", 1e-4, 30.0), ("kp_theta", 1e-2, 1000.0), ("kd_theta", 1e-4, 30.0))
SPACE_PRESETS = ("thesis", "wide", "lqr-robust", "swingup-balance")
# LQR weights, log scale: the defaults (Q = diag(10, 0, 10, 0), R = 1 or 3) lie inside.
_LQR_WEIGHTS = (("Q0", 0.1, 1000.0), ("Q1", 1e-3, 100.0), ("Q2", 0.1, 1000.0), ("Q3", 1e-3, 100.0), ("R", 0.01, 100.0))
THESIS_TILT = math.radians(15.66)  # the thesis's balance disturbance [rad]
# Fitness defaults that a space preset stands for (the CLI applies them unless given):
# ``lqr-robust``: balance from the thesis's 15.66 degree tilt for 3 s, 64 plants drawn from
# the thesis's Table 7.1 mass and length ranges (distribution preset ``thesis``).
PRESET_FITNESS = {
    "lqr-robust": {"robust": 64, "dist_preset": "thesis", "duration": 3.0, "x0": (0.0, 0.0, math.pi - THESIS_TILT, 0.0)},
}


def _swing_table(controller: str) -> str:
    sw, _ = parse_name(controller)
    if sw not in ("pd", "ebpd"):
        raise SpaceError(f"the space presets tune PD swing-up gains; controller {controller!r} has no [pd] or [ebpd] "
                         "table (give a --space FILE)")  # fmt: skip
    return sw


def space_preset(name: str, controller: str = "pd+lqr", model: PlantParams | None = None) -> SearchSpace:
    """A named space (:data:`SPACE_PRESETS`) for ``controller``.

    ``thesis``, ``wide``: the PD swing-up gains (module docstring). ``lqr-robust``: the LQR
    weights ``lqr.Q0`` .. ``lqr.Q3`` (1e-1 .. 1e3 on the angles, 1e-3 .. 1e2 on the rates)
    and ``lqr.R`` (1e-2 .. 1e2), log scale, for a loop with an LQR/LQG stabilizer.
    ``swingup-balance`` (``energy+lqr`` / ``energy+lqg``): the energy swing-up's ``mu`` and
    ``a_max`` (0.2 to 5 times their defaults for ``model``, log), ``e_ref`` (0.8 to 1.5
    ``E_up``), the supervisor's ``alpha_switch`` (0.1 .. 0.6 rad) and ``alpha_release``
    (0.6 .. 1.5 rad), and the LQR weights as in ``lqr-robust``.
    """
    if name not in SPACE_PRESETS:
        raise SpaceError(f"unknown space preset {name!r}; choose one of {', '.join(SPACE_PRESETS)}")
    if name in ("thesis", "wide"):
        t = _swing_table(controller)
        if name == "thesis":
            return SearchSpace(tuple(Setting(f"{t}.{k}", lo, hi, "lin") for k, lo, hi in _THESIS_PD))
        return SearchSpace(tuple(Setting(f"{t}.{k}", lo, hi, "log") for k, lo, hi in _WIDE_PD))
    sw, st = parse_name(controller)
    lqr = tuple(Setting(f"lqr.{k}", lo, hi, "log") for k, lo, hi in _LQR_WEIGHTS)
    if st not in ("lqr", "lqg"):
        raise SpaceError(f"space preset {name!r} tunes LQR weights; controller {controller!r} needs an lqr or lqg "
                         "stabilizer")  # fmt: skip
    if name == "lqr-robust":
        return SearchSpace(lqr)
    if sw != "energy":
        raise SpaceError(f"space preset {name!r} is for energy+lqr or energy+lqg, got {controller!r}")
    cfg = default_config(_DUMMY_MODEL if model is None else model, controller)
    mu, a_max, e_up = cfg["energy"]["mu"], cfg["energy"]["a_max"], cfg["energy"]["e_ref"]
    return SearchSpace((Setting("energy.mu", 0.2 * mu, 5.0 * mu, "log"), Setting("energy.a_max", 0.2 * a_max, 5.0 * a_max, "log"),
                        Setting("energy.e_ref", 0.8 * e_up, 1.5 * e_up), Setting("supervisor.alpha_switch", 0.1, 0.6),
                        Setting("supervisor.alpha_release", 0.6, 1.5), *lqr))  # fmt: skip


def space_from_dict(d: dict, *, source: str = "search space") -> SearchSpace:
    """A :class:`SearchSpace` from the TOML form (see the module docstring)."""
    if not isinstance(d, dict) or not d:
        raise SpaceError(f"{source}: expected tables of setting = [low, high] or [low, high, scale]")
    out = []
    for table, keys in d.items():
        if not isinstance(keys, dict):
            raise SpaceError(f"{source}: [{table}] must be a table of setting = [low, high(, scale)]")
        for key, v in keys.items():
            name = f"{table}.{key}"
            if isinstance(v, dict):
                unknown = set(v) - {"low", "high", "scale"}
                if unknown or not {"low", "high"} <= set(v):
                    raise SpaceError(f"{source}: setting {name!r} needs keys low, high (and optionally scale), "
                                     f"got {sorted(v)}")  # fmt: skip
                low, high, scale = v["low"], v["high"], v.get("scale", "lin")
            elif isinstance(v, list) and len(v) in (2, 3):
                low, high = v[0], v[1]
                scale = v[2] if len(v) == 3 else "lin"
            else:
                raise SpaceError(f"{source}: setting {name!r} must be [low, high] or [low, high, scale], got {v!r}")
            try:
                out.append(Setting(name, low, high, scale))
            except SpaceError as e:
                raise SpaceError(f"{source}: {e}") from None
    return SearchSpace(tuple(out))


def load_space(path: str | Path) -> SearchSpace:
    """Read a search space from a TOML file (see the module docstring)."""
    from ripjax.io import read_table

    return space_from_dict(read_table(path, "search space", SpaceError, default="toml"), source=str(path))


def space_to_toml(space: SearchSpace) -> str:
    """TOML text of ``space`` that :func:`load_space` reads back to an equal space."""
    lines = []
    for table, keys in space.to_dict().items():
        lines.append(f"[{table}]")
        lines += [f'{k} = [{lo!r}, {hi!r}, "{sc}"]' for k, (lo, hi, sc) in keys.items()]
        lines.append("")
    return "\n".join(lines)
