"""Physical parameters of a rotary inverted (Furuta) pendulum driven by a DC motor.

All quantities are SI. :class:`PlantParams` is a ``NamedTuple`` and therefore a JAX
pytree: a single plant holds Python floats, a batch of plants holds arrays of equal
leading shape in every field (this is what robustness sweeps ``vmap`` over).

Fields
------
Pendulum (the passive link, rotating about the arm's axis):

``m_p``  mass [kg]
``l_p``  total length [m]
``l_1``  hinge-to-centre-of-mass distance [m], ``0 < l_1 <= l_p``
``J_p``  inertia about its centre of mass, axes perpendicular to the rod [kg m^2]
         (the inertia about the rod's own axis is taken as zero)
``b_p``  viscous friction at the hinge [N m s/rad]

Arm (the actuated link, rotating about the vertical motor shaft):

``m_a``  mass [kg] (only informative for the dynamics: ``J_a`` carries its inertia)
``l_a``  shaft-to-hinge length [m]
``J_a``  inertia of arm + hub (+ reflected rotor, if wanted) about the shaft [kg m^2],
         not counting the pendulum
``b_a``  viscous friction at the shaft [N m s/rad]

Motor and gearbox (armature inductance neglected):

``R_m`` armature resistance [ohm], ``k_t`` torque constant [N m/A], ``k_m`` back-EMF
constant [V s/rad], ``K_g`` gear ratio [-], ``eta_m`` motor and ``eta_g`` gearbox
efficiency [-], ``V_max`` amplifier limit [V]: the applied voltage is clipped to
``[-V_max, V_max]``.

``g`` gravitational acceleration [m/s^2].

Effects that real rigs show (all default to zero, which leaves the ideal model above
unchanged bit for bit):

``c_p``, ``c_a``  Coulomb friction torque at the hinge and at the shaft [N m], in the smooth
         form ``c tanh(omega / omega_c)`` so that gradients exist
``omega_c``  the Coulomb smoothing velocity [rad/s] (default 0.05: the friction torque is
         76 % of ``c`` at 0.05 rad/s and 99.9 % at 0.2 rad/s; a smaller value is closer to
         a true sign but stiffer: RK4 at step ``h`` needs ``c h / (omega_c J) < ~2``)
``V_off``  voltage offset [V] added to the commanded voltage before the amplifier's clip:
         the motor sees ``clip(u + V_off, -V_max, V_max)``
``delay``  input delay [s], ``0 <= delay <= one controller sample``: a new command reaches
         the motor ``delay`` seconds after its sample instant; until then the previous
         command is held (see :func:`ripjax.integrate.delayed_input`)
``residual``  a learned residual on the accelerations (:mod:`ripjax.residual`: a small
         MLP on the state and the voltage; ``None``, the default, is the physical model). It
         is not one of the numeric :data:`FIELDS`; a parameter file holds it as a table
``k_s``, ``theta_s``  a restoring torque on the arm, ``-k_s (theta - theta_s)`` [N m/rad,
         rad]: a cable or spring that pulls the arm back to ``theta_s`` (or a position loop
         the rig's software adds outside the logged voltage). The open-loop QUBE-Servo 2
         logs (``qube2_prbs_proffit_train``) show one; see ``docs/identification.md``

:func:`ripjax.linear.linearize` and the controller designs use the smooth model without
these (Coulomb friction's slope ``c / omega_c`` at zero velocity is an artefact of the
smoothing, an offset moves the equilibrium, a delay is not a finite-dimensional state).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Callable, Mapping, NamedTuple

from .errors import RipjaxError
from .io import read_table

__all__ = ["PlantParams", "PRESETS", "preset", "params_from_dict", "params_to_dict", "load_params",
           "validate_params", "ParamsError"]  # fmt: skip


class ParamsError(RipjaxError):
    """A parameter set was refused. The message names the field and the rule."""


class PlantParams(NamedTuple):
    """Physical parameters of the Furuta pendulum + DC motor (SI units).

    See the module docstring for the meaning of every field. Build one with
    :func:`preset`, :func:`params_from_dict` or :func:`load_params` (which validate),
    or directly (which does not). Replace fields with ``p._replace(m_p=0.03)``.
    """

    # pendulum
    m_p: Any
    l_p: Any
    l_1: Any
    J_p: Any
    b_p: Any
    # arm
    m_a: Any
    l_a: Any
    J_a: Any
    b_a: Any
    # motor
    R_m: Any
    k_t: Any
    k_m: Any
    K_g: Any
    eta_m: Any
    eta_g: Any
    V_max: Any
    # environment
    g: Any
    # effects of real rigs (defaults: the ideal model)
    c_p: Any = 0.0
    c_a: Any = 0.0
    omega_c: Any = 0.05
    V_off: Any = 0.0
    delay: Any = 0.0
    k_s: Any = 0.0
    theta_s: Any = 0.0
    # a learned residual on the accelerations (ripjax.residual; None: the physical model)
    residual: Any = None


# The physical fields (numbers); ``residual`` (an MLP, :mod:`ripjax.residual`) is not one.
FIELDS: tuple[str, ...] = tuple(f for f in PlantParams._fields if f != "residual")
# Fields that may be left out of a parameter file (then they take these defaults).
OPTIONAL: dict[str, float] = {f: v for f, v in PlantParams._field_defaults.items() if f != "residual"}

# Physical rules, one per field: (predicate on the value, text of the rule).
_POSITIVE = (lambda v: v > 0, "must be > 0")
_NONNEG = (lambda v: v >= 0, "must be >= 0")
_EFFICIENCY = (lambda v: 0 < v <= 1, "must be in (0, 1]")
_RULES: dict[str, tuple[Callable[[float], bool], str]] = {
    "m_p": _POSITIVE,
    "l_p": _POSITIVE,
    "l_1": _POSITIVE,
    "J_p": _NONNEG,
    "b_p": _NONNEG,
    "m_a": _NONNEG,
    "l_a": _POSITIVE,
    "J_a": _POSITIVE,
    "b_a": _NONNEG,
    "R_m": _POSITIVE,
    "k_t": _POSITIVE,
    "k_m": _NONNEG,
    "K_g": _POSITIVE,
    "eta_m": _EFFICIENCY,
    "eta_g": _EFFICIENCY,
    "V_max": _POSITIVE,
    "g": _POSITIVE,
    "c_p": _NONNEG,
    "c_a": _NONNEG,
    "omega_c": _POSITIVE,
    "V_off": (lambda v: abs(v) <= 1e3, "must be in [-1000, 1000] V"),
    "delay": (lambda v: 0 <= v <= 1.0, "must be in [0, 1] s"),
    "k_s": _NONNEG,
    "theta_s": (lambda v: abs(v) <= 100.0, "must be in [-100, 100] rad"),
}

# Magnitudes (SI) a nonzero field may have: the equations of motion multiply up to four
# fields (e.g. m_p^2 l_a^2 l_1^2 in the inertia determinant), which stays finite and
# normal in float64 inside this range; 1e300 kg does not.
MAGNITUDE = (1e-9, 1e6)


def validate_params(values: Mapping[str, Any], *, source: str = "parameters") -> PlantParams:
    """Check a mapping of field name -> number.

    Args:
      values: field name -> number [SI]; the fields with defaults (:data:`OPTIONAL`) may be left out;
        ``residual``: a table of a learned residual (:func:`ripjax.residual.residual_from_dict`).
      source: what the values came from, the start of every error message.

    Returns:
      a :class:`PlantParams` of Python floats (its ``residual`` float64 arrays, or ``None``).

    Raises:
      ParamsError: naming the field and the rule: a missing field, an unknown field, a value
        that is not a real number, a non-finite value, a value that breaks its physical rule
        (e.g. a negative mass) and ``l_1 > l_p``.
    """
    residual = None
    if "residual" in values:
        from .residual import ResidualError, residual_from_dict

        try:
            residual = residual_from_dict(values["residual"], source=source)
        except ResidualError as e:
            raise ParamsError(str(e)) from None
        values = {k: v for k, v in values.items() if k != "residual"}
    unknown = sorted(set(values) - set(FIELDS))
    if unknown:
        raise ParamsError(
            f"{source}: unknown field {unknown[0]!r}; allowed fields: {', '.join(FIELDS)}, residual"
        )
    values = {**OPTIONAL, **values}
    missing = [f for f in FIELDS if f not in values]
    if missing:
        raise ParamsError(f"{source}: missing field {missing[0]!r} (all of {', '.join(f for f in FIELDS if f not in OPTIONAL)} are required)")
    clean: dict[str, float] = {}
    for name in FIELDS:
        raw = values[name]
        if isinstance(raw, bool) or not isinstance(raw, (int, float)):
            raise ParamsError(f"{source}: field {name!r} must be a real number, got {raw!r}")
        v = float(raw)
        if not math.isfinite(v):
            raise ParamsError(f"{source}: field {name!r} must be finite, got {v}")
        ok, rule = _RULES[name]
        if not ok(v):
            raise ParamsError(f"{source}: field {name!r} {rule}, got {v}")
        if v != 0 and not MAGNITUDE[0] <= abs(v) <= MAGNITUDE[1]:
            raise ParamsError(f"{source}: field {name!r} must be 0 or of magnitude in [{MAGNITUDE[0]:g}, "
                              f"{MAGNITUDE[1]:g}] (SI units; beyond, the model's products overflow), got {v}")  # fmt: skip
        clean[name] = v
    if clean["l_1"] > clean["l_p"]:
        raise ParamsError(
            f"{source}: field 'l_1' must be <= l_p = {clean['l_p']} (the centre of mass lies on the rod), "
            f"got {clean['l_1']}"
        )
    return PlantParams(**clean, residual=residual)


def params_from_dict(values: Mapping[str, Any], *, source: str = "parameters") -> PlantParams:
    """A validated parameter set from a flat mapping (as read from JSON/TOML).

    Args:
      values, source: as for :func:`validate_params`.

    Returns:
      a :class:`PlantParams` (raises :class:`ParamsError` if the values are refused).
    """
    return validate_params(values, source=source)


def params_to_dict(p: PlantParams) -> dict[str, float]:
    """The inverse of :func:`params_from_dict`.

    Args:
      p: a single (unbatched) parameter set.

    Returns:
      a flat ``{field: float}`` dict [SI], in field order; a gray-box plant's residual
      (``p.residual`` not ``None``) follows as ``"residual"``, a table of nested lists.
    """
    out: dict = {k: float(getattr(p, k)) for k in FIELDS}
    if p.residual is not None:
        from .residual import residual_to_dict

        out["residual"] = residual_to_dict(p.residual)
    return out


def load_params(path: str | Path) -> PlantParams:
    """Read and validate a parameter file.

    Args:
      path: a flat JSON (``.json``) or TOML (``.toml``) file; another suffix is read as JSON.

    Returns:
      a :class:`PlantParams` (raises :class:`ParamsError`, naming the file, if it is refused).
    """
    data = read_table(path, "parameter", ParamsError, default="json")
    return validate_params(data, source=str(path))


# --------------------------------------------------------------------------- presets


def _thesis() -> PlantParams:
    """The thesis's appendix values mapped onto ripjax's fields.

    Source: the thesis's Appendix A/C MATLAB scripts: ``mp = ma = 5.38e-2``,
    ``Ja = 1.75e-2``, ``Jp = 1.98e-2``, ``la = 0.215``, ``l1 = 0.113``, ``b1 = 0.256``,
    ``b2 = 0.876``, ``Ku = 0.00698``, ``Kth = 0.0589``, and Table 7.3's motor (SRV02:
    ``K_t = 7.68e-3``, ``K_g = 70``, efficiencies 0.90/0.69). The mapping reproduces the
    scripts' lumped numbers exactly, so that ``docs/thesis-errata.md`` compares formulas,
    not parameter choices:

    - ``J_p``: about the centre of mass, as in the thesis's ``m22 = m_p l_1^2 + J_p``.
    - ``J_a = Ja + ma la^2 = 1.9987e-2``: the thesis's arm term ``b = ma la^2 + Ja +
      mp la^2`` treats the arm's mass as sitting at the hinge on top of ``Ja``; ripjax's
      ``J_a`` is the whole arm about the shaft.
    - ``l_p = 2 l_1`` (a uniform rod; the thesis gives no total length).
    - ``R_m = 47.83`` ohm and ``k_m = 0.12055`` V s/rad are what ``Ku = 0.00698`` and
      ``Kth = 0.0589`` imply with ``k_t = 7.68e-3``, ``K_g = 70``, ``eta_g = 0.90``,
      ``eta_m = 0.69``. They are not physical (the SRV02 has ``R_m = 2.6`` ohm and
      ``k_m = k_t``; the thesis's two constants imply two different resistances): use the
      ``rotpen`` preset for the real hardware.
    - ``V_max = 10`` V (the SRV02 amplifier's limit; the thesis gives none).

    With the scripts' friction (``b_p = 0.876``, a damping ratio of 12.5 for this pendulum)
    and ``J_p`` 86 times that of a uniform rod of this mass, this plant cannot be swung up
    within +-10 V; it is kept to reproduce and correct the thesis's linear analysis.
    """
    return PlantParams(
        m_p=0.0538, l_p=0.226, l_1=0.113, J_p=1.98e-2, b_p=0.876,
        m_a=0.0538, l_a=0.215, J_a=1.75e-2 + 0.0538 * 0.215**2, b_a=0.256,
        R_m=47.83, k_t=7.68e-3, k_m=0.12055, K_g=70.0, eta_m=0.69, eta_g=0.90, V_max=10.0,
        g=9.81,
    )  # fmt: skip


def _qube2_courseware() -> PlantParams:
    """Quanser QUBE-Servo 2 with its rotary pendulum module: the course-ware's values.

    Source: Quanser, *QUBE-Servo 2 User Manual* and the course-ware parameter script
    ``qube2_rotpen_param.m``: ``Rm = 8.4`` ohm, ``kt = km = 0.042``, arm ``mr = 0.095`` kg,
    ``Lr = 0.085`` m, ``Dr = 0.0015`` N m s/rad; pendulum ``mp = 0.024`` kg,
    ``Lp = 0.129`` m, ``Dp = 0.0005`` N m s/rad; direct drive (``K_g = 1``, efficiencies
    1); amplifier limit +-10 V as in the course-ware. Mapping: both links are uniform rods,
    ``l_1 = Lp/2``, ``J_p = mp Lp^2/12`` (about the centre of mass); the arm pivots at one
    end, so about the shaft ``mr Lr^2/3`` (Quanser's script writes ``Mr Lr^2/12`` and then
    applies the parallel-axis theorem in its equations), plus the rotor
    (``Jm = 4.0e-6``) and the hub (``mh = 0.0106`` kg, ``rh = 0.0111`` m, a disc:
    ``mh rh^2/2``), which the manual lists.
    """
    m_a, l_a = 0.095, 0.085
    m_p, l_p = 0.024, 0.129
    J_a = m_a * l_a**2 / 3.0 + 4.0e-6 + 0.5 * 0.0106 * 0.0111**2
    return PlantParams(
        m_p=m_p, l_p=l_p, l_1=l_p / 2.0, J_p=m_p * l_p**2 / 12.0, b_p=0.0005,
        m_a=m_a, l_a=l_a, J_a=J_a, b_a=0.0015,
        R_m=8.4, k_t=0.042, k_m=0.042, K_g=1.0, eta_m=1.0, eta_g=1.0, V_max=10.0,
        g=9.81,
    )  # fmt: skip


def _rotpen() -> PlantParams:
    """Quanser SRV02 rotary servo (high-gear configuration) with the ROTPEN pendulum.

    Source: Quanser, *SRV02 User Manual* (``Rm = 2.6`` ohm, ``kt = km = 7.68e-3``,
    ``Kg = 70`` high gear, ``eta_g = 0.90``, ``eta_m = 0.69``) and *Rotary Inverted
    Pendulum (ROTPEN) User Manual* (pendulum ``mp = 0.127`` kg, ``Lp = 0.337`` m,
    ``lp = 0.156`` m to the centre of mass, ``Jp = 1.20e-3`` kg m^2 about the centre of
    mass, ``Bp = 0.0024``; arm ``mr = 0.257`` kg, ``r = 0.216`` m pivot to hinge, arm
    inertia about the pivot ``Jr = 2.0e-3`` kg m^2, ``Br = 0.0024``). Amplifier limit
    +-10 V. The reflected rotor/gear inertia is not listed separately in the ROTPEN
    manual and is not added here.
    """
    return PlantParams(
        m_p=0.127, l_p=0.337, l_1=0.156, J_p=1.20e-3, b_p=0.0024,
        m_a=0.257, l_a=0.216, J_a=2.0e-3, b_a=0.0024,
        R_m=2.6, k_t=7.68e-3, k_m=7.68e-3, K_g=70.0, eta_m=0.69, eta_g=0.90, V_max=10.0,
        g=9.81,
    )  # fmt: skip


# Fitted on two QUBE-Servo 2 units at once by experiments/identify_units.py ("the preset
# fit"; docs/results/identify_units.md), 4 digits.
QUBE2_IDENTIFIED = {"J_p": 1.804e-05, "b_p": 3.937e-05, "k_t": 0.04273, "b_a": 0.0005898, "c_a": 0.0009904, "k_s": 0.006439, "J_a": 0.0002279, "delay": 0.002}


def _qube2() -> PlantParams:
    """The QUBE-Servo 2 as identified from two real units' logs (the default preset).

    Source: ``experiments/identify_units.py`` (results in ``docs/results/identify_units.md``):
    one fit, from the course-ware values (:func:`_qube2_courseware`, geometry and masses
    kept), of two units at once: 80 open-loop trajectories of one unit
    (``qube2_prbs_proffit_train``, 8 ms) and the three closed-loop swing-ups of another
    (``qube2_swingup_samir``, 2 ms), the swing-up unit weighted (its 297 segments against
    3 280), every field shared but the input delay, which belongs to a set-up's loop: the
    preset carries the swing-up unit's, one 2 ms sample (the 500 Hz loop ripjax's controllers
    assume). Fitted: ``J_p``, ``b_p``, ``k_t`` (it stands for the whole gain voltage ->
    arm acceleration, ``k_m`` keeps 0.042), ``b_a``, the shaft's dry friction ``c_a``, an
    arm spring ``k_s`` (towards ``theta_s = 0``) and the arm inertia ``J_a``. Judged on
    both units: it predicts the open-loop unit's held-out trajectories better than the
    course-ware values, and the swing-up unit's logs better than the preset it replaces
    (the fit of those logs alone); neither unit's own fit does both. The units themselves
    differ (the unit-to-unit table there; ``--dist-preset qube2-units``).
    """
    return _qube2_courseware()._replace(**QUBE2_IDENTIFIED)


PRESETS: dict[str, Callable[[], PlantParams]] = {
    "qube2": _qube2,
    "qube2-courseware": _qube2_courseware,
    "rotpen": _rotpen,
    "thesis": _thesis,
}
DEFAULT_PRESET = "qube2"


def preset(name: str = DEFAULT_PRESET) -> PlantParams:
    """A named, validated parameter set.

    Args:
      name: ``qube2`` (default), ``qube2-courseware``, ``rotpen`` or ``thesis`` (:data:`PRESETS`).

    Returns:
      a :class:`PlantParams` (raises :class:`ParamsError` for an unknown name).
    """
    try:
        factory = PRESETS[name]
    except KeyError:
        raise ParamsError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}") from None
    p = factory()
    return validate_params(params_to_dict(p), source=f"preset {name!r}")
