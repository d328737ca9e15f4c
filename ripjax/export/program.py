r"""A closed loop as a straight-line program that the emitters (:mod:`ripjax.export.emit`) print.

A :class:`Program` is language-neutral: named constants (the gains, as float64 arrays),
state variables with their initial values, and a list of assignments ``target = expr``
run once per sample. Expressions use ``+ - * /``, comparisons (as 0/1 numbers; a product
is a logical and), numbers, locals, constants indexed ``NAME[i]`` (flat, row-major), state
``S.name``, the inputs ``theta``/``alpha`` and the helpers ``sin cos exp tanh fabs wrap clip sel sgn``
(``wrap(a)`` to ``[-pi, pi)``, ``sel(c, a, b)`` = ``c ? a : b``, ``sgn(0) = +1``). Every
local is assigned once; the last statement assigns ``u``.

Each builder follows its JAX controller step statement by statement (see
:mod:`ripjax.controllers.lqg`, ``l1``, ``swingup``, ``supervisor``, :mod:`ripjax.export.rig`,
:func:`ripjax.env.policy.policy_controller`);
the export tests run both over the same observations.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..closed_loop import LOOP_BUILDERS, PLANNERS, ClosedLoop, parse_name
from ..dynamics import motor_gains, pivot_inertia, upright_energy
from ..errors import RipjaxError
from ..params import FIELDS, PlantParams

__all__ = ["Program", "ExportError", "build_program", "PROGRAM_BUILDERS", "velocity_estimate"]


class ExportError(RipjaxError):
    """A closed loop that cannot be exported; the message says why."""


@dataclass
class Program:
    ts: float
    v_max: float
    consts: dict = field(default_factory=dict)  # name -> float64 array (flat) or float
    state: dict = field(default_factory=dict)  # name -> initial value
    body: list = field(default_factory=list)  # (target, expr); target "S.name" or a local
    notes: list = field(default_factory=list)  # lines for the generated header comment

    def const(self, name, value):
        v = np.asarray(value, dtype=np.float64)
        self.consts[name] = float(v) if v.ndim == 0 else v.reshape(-1)
        return name

    def let(self, target, expr):
        self.body.append((target, expr))
        return target


def _dot(cname, row, ncols, vec):
    """``sum_j C[row * ncols + j] * vec[j]`` in the order of a matrix-vector product."""
    return "(" + " + ".join(f"{cname}[{row * ncols + j}] * {v}" for j, v in enumerate(vec)) + ")"


def velocity_estimate(prog: Program, a: float, ts: float) -> list[str]:
    """Filtered differences of the angles, ``v_k = a v_{k-1} + (1 - a) (y_k - y_{k-1}) / ts``,
    ``v_0 = 0`` (:func:`ripjax.export.rig.with_velocity_estimate`, and the policies' own
    filter): the locals ``[theta, vel0, alpha, vel1]``."""
    prog.const("VEL_A", a)
    prog.const("VEL_TS", ts)
    for n in ("y0_prev", "y1_prev", "v0", "v1", "v_started"):
        prog.state[n] = 0.0
    for i, y in enumerate(("theta", "alpha")):
        prog.let(f"vn{i}", f"VEL_A * S.v{i} + (1.0 - VEL_A) * ({y} - S.y{i}_prev) / VEL_TS")
        prog.let(f"vel{i}", f"sel(S.v_started, vn{i}, 0.0)")
    prog.let("S.v0", "vel0")
    prog.let("S.v1", "vel1")
    prog.let("S.y0_prev", "theta")
    prog.let("S.y1_prev", "alpha")
    prog.let("S.v_started", "1.0")
    return ["theta", "vel0", "alpha", "vel1"]


def _consts(prog: Program, p: str, g) -> None:
    """Every array field of the gains ``g`` as the constant ``{p}FIELD`` (emitted where used)."""
    for nm, v in g._asdict().items():
        if not isinstance(v, tuple):  # not a part (stab, lqg) or the nominal model
            prog.const(f"{p}{nm.upper()}", v)


def _lqr(prog: Program, g, x, p: str) -> str:
    _consts(prog, p, g)
    e = [f"({x[0]} - {p}THETA_REF)", x[1], f"wrap({x[2]} - PI)", x[3]]
    return prog.let(f"{p.lower()}u", "-" + _dot(f"{p}K", 0, 4, e))


def _lqg_estimate(prog: Program, g, p: str) -> list[str]:
    """The Kalman filter sample (:func:`ripjax.controllers.lqg.lqg_estimate`); returns the
    locals holding the updated estimate (also stored in the state)."""
    l_ = p.lower()
    _consts(prog, p, g)
    for i in range(4):
        prog.state[f"{l_}e{i}"] = 0.0
    prog.state[f"{l_}started"] = 0.0
    prog.let(f"{l_}y0", f"theta - {p}THETA_REF")
    prog.let(f"{l_}y1", "wrap(alpha - PI)")
    e = [f"S.{l_}e{i}" for i in range(4)]
    for i in range(4):
        prog.let(f"{l_}pr{i}", f"{_dot(p + 'AD', i, 4, e)} + {p}BD[{i}] * S.u_prev")
    pr = [f"{l_}pr{i}" for i in range(4)]
    prog.let(f"{l_}in0", f"{l_}y0 - {_dot(p + 'C', 0, 4, pr)}")
    prog.let(f"{l_}in1", f"wrap({l_}y1 - {_dot(p + 'C', 1, 4, pr)})")
    inn = [f"{l_}in0", f"{l_}in1"]
    first = [f"{l_}y0", "0.0", f"{l_}y1", "0.0"]
    for i in range(4):
        prog.let(f"{l_}po{i}", f"{pr[i]} + {_dot(p + 'L', i, 2, inn)}")
        prog.let(f"{l_}eh{i}", f"sel(S.{l_}started, {l_}po{i}, {first[i]})")
    eh = [f"{l_}eh{i}" for i in range(4)]
    for i in range(4):
        prog.let(f"S.{l_}e{i}", eh[i])
    prog.let(f"S.{l_}started", "1.0")
    return eh


def _lqg(prog: Program, g, p: str) -> str:
    eh = _lqg_estimate(prog, g, p)
    return prog.let(f"{p.lower()}u", "-" + _dot(p + "K", 0, 4, eh))


def _l1(prog: Program, g, p: str, active: str) -> str:
    """The L1-adaptive augmentation of LQG (:func:`ripjax.controllers.l1.l1_lqg_controller`),
    statement by statement; the law (gradient or piecewise constant) is fixed at export.
    ``active``: the expression of ``obs.active`` (1 without a supervisor)."""
    l_ = p.lower()
    pwc = bool(np.asarray(g.pwc))
    _consts(prog, f"{p}L1_", g)
    c = f"{p}L1_"
    prog.state.update({f"{l_}xp{i}": 0.0 for i in range(4)})
    prog.state[f"{l_}omega"] = 1.0
    if not pwc:
        prog.state.update({f"{l_}th{i}": 0.0 for i in range(4)})
    prog.state[f"{l_}sigma"] = 0.0
    prog.state[f"{l_}uad"] = 0.0
    prog.let(f"{l_}was", f"S.{l_}started")  # the estimate's started flag before this sample
    x = _lqg_estimate(prog, g.lqg, p)
    for i in range(4):  # first sample: start the predictor on the estimate
        prog.let(f"{l_}xp{i}", f"sel({l_}was, S.{l_}xp{i}, {x[i]})")
        prog.let(f"{l_}xt{i}", f"{l_}xp{i} - {x[i]}")
    xp, xt = [f"{l_}xp{i}" for i in range(4)], [f"{l_}xt{i}" for i in range(4)]
    if pwc:
        for i in range(4):
            prog.let(f"{l_}sv{i}", _dot(c + "PWC_GAIN", i, 4, xt))
        sv = [f"{l_}sv{i}" for i in range(4)]
        prog.let(f"{l_}om", "1.0")
        prog.let(f"{l_}sg", f"clip({_dot(c + 'B_PINV', 0, 4, sv)}, -{c}SIGMA_MAX, {c}SIGMA_MAX)")
        prog.let(f"{l_}forcing", f"0.0 + {l_}sg")
    else:
        prog.let(f"{l_}s", "(" + " + ".join(f"{xt[i]} * {c}PB[{i}]" for i in range(4)) + ")")  # x_tilde^T P b
        prog.let(f"{l_}om", f"clip(S.{l_}omega - {c}TS * {c}GAMMA * {l_}s * S.{l_}uad, {c}OMEGA_MIN, {c}OMEGA_MAX)")
        for i in range(4):
            prog.let(f"{l_}th{i}", f"clip(S.{l_}th{i} - {c}TS * {c}GAMMA * {l_}s * {x[i]}, -{c}THETA_MAX, {c}THETA_MAX)")
        prog.let(f"{l_}sg", f"clip(S.{l_}sigma - {c}TS * {c}GAMMA * {l_}s, -{c}SIGMA_MAX, {c}SIGMA_MAX)")
        prog.let(f"{l_}thx", "(" + " + ".join(f"{l_}th{i} * {x[i]}" for i in range(4)) + ")")
        prog.let(f"{l_}forcing", f"{l_}thx + {l_}sg")
    # the filter D(s) = 1/s with gain k, exact for omega held over the sample
    prog.let(f"{l_}decay", f"exp(-{c}K * {l_}om * {c}TS)")
    prog.let(f"{l_}uadn", f"{l_}decay * S.{l_}uad + (1.0 - {l_}decay) * (-{l_}forcing / {l_}om)")
    for i in range(4):  # the predictor, exact ZOH
        if pwc:
            rhs = f"{_dot(c + 'PHI', i, 4, xp)} + {c}GD[{i}] * {l_}uadn + {_dot(c + 'PHI_INT', i, 4, sv)}"
        else:
            rhs = f"{_dot(c + 'PHI', i, 4, xp)} + {c}GD[{i}] * ({l_}om * {l_}uadn + {l_}thx + {l_}sg)"
        prog.let(f"{l_}xpn{i}", rhs)
    # not driving the plant: adaptation held at its initial values, predictor on the estimate
    prog.let(f"{l_}act", active)
    prog.let(f"S.{l_}omega", f"sel({l_}act, {l_}om, 1.0)")
    if not pwc:
        for i in range(4):
            prog.let(f"S.{l_}th{i}", f"sel({l_}act, {l_}th{i}, 0.0)")
    prog.let(f"S.{l_}sigma", f"sel({l_}act, {l_}sg, 0.0)")
    prog.let(f"{l_}uad", f"sel({l_}act, {l_}uadn, 0.0)")
    prog.let(f"S.{l_}uad", f"{l_}uad")
    for i in range(4):
        prog.let(f"S.{l_}xp{i}", f"sel({l_}act, {l_}xpn{i}, {x[i]})")
    return prog.let(f"{l_}u", f"-{_dot(p + 'K', 0, 4, x)} + {l_}uad")


def _energy_terms(prog, p, model, x):
    prog.const(f"{p}J_HAT", pivot_inertia(model))
    prog.const(f"{p}MGL", model.m_p * model.g * model.l_1)
    l_ = p.lower()
    return prog.let(f"{l_}en", f"0.5 * {p}J_HAT * {x[3]} * {x[3]} + {p}MGL * (1.0 - cos({x[2]}))")


def _energy(prog: Program, g, x, p: str) -> str:
    l_ = p.lower()
    m = PlantParams(*(float(v) for v in g.model[: len(FIELDS)]))
    k_u, k_th = motor_gains(m)
    _consts(prog, p, g)
    prog.const(f"{p}KMC", m.m_p * m.l_a * m.l_1)  # k = m_p l_a l_1
    prog.const(f"{p}M11", m.J_a + m.m_p * m.l_a**2)
    prog.const(f"{p}B_P", m.b_p)
    prog.const(f"{p}B_A", m.b_a)
    prog.const(f"{p}K_U", k_u)
    prog.const(f"{p}K_TH", k_th)
    en = _energy_terms(prog, p, m, x)
    th, thd, al, ald = x
    prog.let(f"{l_}a0", f"-{p}MU * ({p}E_REF - {en}) * sgn({ald} * cos({al}))")
    prog.let(f"{l_}a", f"clip({l_}a0 - {p}K_C * {th} - {p}K_CD * {thd}, -{p}A_MAX, {p}A_MAX)")
    # arm_acceleration_to_voltage
    prog.let(f"{l_}s", f"sin({al})")
    prog.let(f"{l_}c", f"cos({al})")
    prog.let(f"{l_}s2", f"2.0 * {l_}s * {l_}c")
    prog.let(f"{l_}r2", f"-{p}B_P * {ald} + 0.5 * {p}J_HAT * {l_}s2 * {thd} * {thd} - {p}MGL * {l_}s")
    prog.let(f"{l_}aldd", f"({l_}r2 - {p}KMC * {l_}c * {l_}a) / {p}J_HAT")
    prog.let(f"{l_}m11", f"{p}M11 + {p}J_HAT * {l_}s * {l_}s")
    prog.let(f"{l_}tau", f"{l_}m11 * {l_}a + {p}KMC * {l_}c * {l_}aldd + {p}B_A * {thd} "
                         f"+ {p}J_HAT * {l_}s2 * {thd} * {ald} - {p}KMC * {l_}s * {ald} * {ald}")  # fmt: skip
    return prog.let(f"{l_}u", f"({l_}tau + {p}K_TH * {thd}) / {p}K_U")


def _pd(prog: Program, g, x, p: str, scale: str) -> str:
    l_ = p.lower()
    _consts(prog, p, g)
    prog.let(f"{l_}thr", f"clip(-{scale} * ({p}KP_ALPHA * wrap({x[2]}) + {p}KD_ALPHA * {x[3]}), -PI, PI)")
    return prog.let(f"{l_}u", f"{p}KP_THETA * ({l_}thr - {x[0]}) - {p}KD_THETA * {x[1]}")


def _ebpd(prog: Program, g, x, p: str) -> str:
    l_ = p.lower()
    en = _energy_terms(prog, p, g.model, x)
    prog.const(f"{p}E_UP", upright_energy(g.model))
    prog.let(f"{l_}scale", f"({p}E_REF - {en}) / {p}E_UP")
    return _pd(prog, g, x, p, f"{l_}scale")


def _swing(prog, kind, g, x, p):
    if kind == "energy":
        return _energy(prog, g, x, p)
    if kind == "pd":
        return _pd(prog, g, x, p, "1.0")
    return _ebpd(prog, g, x, p)


def _stab(prog, kind, g, x, p, active="1.0"):
    if kind == "lqr":
        return _lqr(prog, g, x, p)
    if kind == "l1-lqg":
        return _l1(prog, g, p, active)
    return _lqg(prog, g, p)


PROGRAM_BUILDERS: dict = {}
"""``name -> builder(prog, loop) -> u`` for the closed loops of :data:`ripjax.closed_loop.LOOP_BUILDERS`
(defined above this layer), registered by the modules that define them (``ripjax.env.policy``:
``policy``); the builder adds its constants, state and statements and returns the local that holds u."""


def build_program(loop: ClosedLoop, v_max: float, rig_gains=None) -> Program:
    """The program of ``loop`` (as wrapped by :func:`ripjax.export.rig.rig_loop`: ``rig_gains``
    are the wrapped gains, or None for a loop that reads only the angles)."""
    if not (np.isfinite(v_max) and v_max > 0):
        raise ExportError(f"v_max must be a finite number > 0 [V], got {v_max}")
    prog = Program(ts=float(loop.ctrl_dt), v_max=float(v_max))
    prog.const("PI", np.pi)
    prog.const("V_MAX", v_max)
    prog.state["u_prev"] = 0.0
    if loop.name in PLANNERS:
        raise ExportError(f"closed loop {loop.name!r} has no code emitter (an online optimizer: its solver would have "
                          "to be written out)")  # fmt: skip
    if loop.name in LOOP_BUILDERS:
        if loop.name not in PROGRAM_BUILDERS:
            raise ExportError(f"closed loop {loop.name!r} has no code emitter")
        u = PROGRAM_BUILDERS[loop.name](prog, loop)
        prog.let("u", f"clip({u}, -V_MAX, V_MAX)")
        prog.let("S.u_prev", "u")
        return prog
    sw, st = parse_name(loop.name)
    gains = loop.gains if rig_gains is None else rig_gains.ctrl
    x = velocity_estimate(prog, rig_gains.vel_a, rig_gains.ts) if rig_gains is not None else None
    if sw is None:
        u = _stab(prog, st, gains, x, "ST_")
    elif st is None:
        u = _swing(prog, sw, gains, x, "SW_")
    else:
        _consts(prog, "SUP_", gains)
        en = _energy_terms(prog, "SUP_", gains.model, x)
        prog.state["mode"] = 0.0
        prog.let("sup_err", f"fabs(wrap({x[2]} - PI))")
        prog.let("sup_near", f"(sup_err < SUP_ALPHA_SWITCH) * (fabs(SUP_E_REF - {en}) <= SUP_ENERGY_FRAC * fabs(SUP_E_REF))")
        prog.let("sup_fallen", "(sup_err > SUP_ALPHA_RELEASE)")
        prog.let("sup_mode", "sel(S.mode == 0.0, sup_near, 1.0 - sup_fallen)")
        u_sw = _swing(prog, sw, gains.swing, x, "SW_")
        u_st = _stab(prog, st, gains.stab, x, "ST_", "(sup_mode == 1.0)")
        prog.let("S.mode", "sup_mode")
        u = prog.let("sup_u", f"sel(sup_mode == 1.0, {u_st}, {u_sw})")
    prog.let("u", f"clip({u}, -V_MAX, V_MAX)")
    prog.let("S.u_prev", "u")
    return prog
