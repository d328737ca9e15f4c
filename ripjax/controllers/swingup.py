r"""Swing-up controllers: energy (Astrom-Furuta), PD (thesis "PDSUC") and energy-based PD
(thesis "EBPDSUC").

All read the full state ``obs.x`` (in practice: encoder angles and filtered differences)
and return a motor voltage. Angles: ``alpha = 0`` hanging down; ``alpha_w = wrap(alpha)``
is the pendulum angle from hanging, in ``[-pi, pi)``.

Pendulum energy (zero hanging at rest, ``E_up = 2 m_p g l_1`` upright), with the
controller's *nominal* model:

.. math:: E = \tfrac12 \hat J_p \dot\alpha^2 + m_p g l_1 (1 - \cos\alpha).

Energy swing-up
    Ignoring friction and the centrifugal term, the pendulum equation gives
    :math:`\dot E = -m_p l_a l_1 \cos\alpha\,\dot\alpha\,\ddot\theta`, so the arm
    acceleration

    .. math:: a = \mathrm{sat}_{a_{max}}\big(-\mu (E_r - E)\,\mathrm{sgn}(\dot\alpha\cos\alpha)
              - k_c \theta - k_{cd}\dot\theta\big) \quad [rad/s^2]

    drives ``E`` to ``E_r`` (``sgn(0) = +1`` so a pendulum at rest gets a first kick; the
    optional centring term ``k_c, k_cd`` keeps the arm within its travel). The command is
    turned into a voltage by inverting the nominal arm/motor model (collocated partial
    feedback linearization): with :math:`\ddot\alpha` from the pendulum equation at
    :math:`\ddot\theta = a`, the torque :math:`\tau = M_{11} a + M_{12}\ddot\alpha - (r_1 - \tau)`
    and :math:`V = (\tau + K_\theta\dot\theta)/K_u`.

PD swing-up (thesis eqs. 5.12-5.13)
    Outer loop, positive feedback on the pendulum, written in the thesis's orientation of
    the pendulum angle, :math:`\phi = -\alpha_w` (its Chapter 3 angle is
    :math:`\pi - \alpha`, so a swing to ripjax's +alpha is a swing to its -phi):
    :math:`\theta_d = \mathrm{clip}(K_{p\alpha}\phi + K_{d\alpha}\dot\phi, \pm\pi)`;
    inner loop, arm position PD: :math:`V = K_{p\theta}(\theta_d - \theta) - K_{d\theta}\dot\theta`.
    With this orientation the thesis's positive gains (its GA bounds are positive) pump
    energy: with an inner loop of limited bandwidth the arm torque follows
    :math:`K_{p\theta}\theta_d \approx -K_{p\theta}K_{d\alpha}\dot\alpha`, so
    :math:`\dot E = -m_p l_a l_1\cos\alpha\,\dot\alpha\,\ddot\theta \propto K_{d\alpha}\dot\alpha^2 > 0`
    near hanging (measured on rotpen: 14 % of a gain grid swings up with this sign of the
    derivative gain, 0.3 % with the other). Nothing stops the pumping; the supervisor
    hands over to the stabilizer.

Energy-based PD swing-up (ripjax's reading of the thesis's EBPDSUC, described there only
in words: "the energy of the system is given to the outer loop PD controller")
    The outer loop is scaled by the normalized energy error, so the pumping fades as the
    energy reaches the reference and reverses (brakes) above it:

    .. math:: \theta_d = \mathrm{clip}\big(\tfrac{E_r - E}{E_{up}}(K_{p\alpha}\phi + K_{d\alpha}\dot\phi), \pm\pi\big),

    with the same inner loop. ``E_r = E_up`` is the thesis's "E_r = E_p" variant. The
    thesis's "E_r = 0" variant is ``E_r = 0`` here: in ripjax's energy origin (hanging at
    rest) it asks for *no* energy, so the law damps the swing instead of pumping it; the
    thesis's own energy origin is ambiguous (its eqs. 5.1-5.4 put zero at rest and at the
    upright on the same page), see ``docs/thesis-errata.md``.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax.numpy as jnp

from ..dynamics import motor_gains, pendulum_energy, pivot_inertia, upright_energy, wrap_angle
from ..kernels import sincos
from ..params import FIELDS, PlantParams
from .base import Controller, no_state

__all__ = [
    "energy_acceleration", "EnergyGains", "PdGains", "EbpdGains",
    "energy_gains",
    "energy_swingup",
    "nominal_model",
    "pd_gains",
    "pd_swingup",
    "ebpd_gains",
    "ebpd_swingup",
    "THESIS_PD",
    "stall_acceleration",
]

# The thesis's reported GA result (Sec. 7): pendulum Kp 0.2, Kd 0.05; arm Kp 100, Kd 2.5.
THESIS_PD = {"kp_theta": 100.0, "kd_theta": 2.5, "kp_alpha": 0.2, "kd_alpha": 0.05}


def _sgn(v):
    return jnp.where(v >= 0, 1.0, -1.0)


def energy_acceleration(e, e_ref, alpha, alpha_dot, mu, a_max):
    r"""Astrom-Furuta law :math:`\mathrm{sat}_{a_{max}}(-\mu (E_r - E)\,\mathrm{sgn}(\dot\alpha\cos\alpha))`.

    With ``alpha = 0`` hanging and a pivot acceleration that enters the pendulum equation as
    ``+cos(alpha) * a`` (ripjax's arm, and the ideal cart-pendulum of the tests).
    """
    _, c = sincos(alpha)
    return jnp.clip(-mu * (e_ref - e) * _sgn(alpha_dot * c), -a_max, a_max)


def stall_acceleration(p: PlantParams) -> float:
    """Arm acceleration [rad/s^2] at ``V_max`` from rest, pendulum hanging (an upper bound)."""
    k_u, _ = motor_gains(p)
    m11 = p.J_a + p.m_p * p.l_a**2
    j_hat = pivot_inertia(p)
    m_eff = m11 - (p.m_p * p.l_a * p.l_1) ** 2 / j_hat  # arm inertia with the pendulum free
    return float(k_u * p.V_max / m_eff)


class EnergyGains(NamedTuple):  # of energy_swingup (module docstring)
    mu: Any  # energy gain mu [rad/(s^2 J)]
    a_max: Any  # arm acceleration bound [rad/s^2]
    e_ref: Any  # target energy E_r [J]
    k_c: Any  # arm centring on theta [1/s^2]
    k_cd: Any  # arm centring on theta_dot [1/s]
    model: PlantParams  # the nominal model (float64)


class PdGains(NamedTuple):  # of pd_swingup (thesis eqs. 5.12-5.13)
    kp_theta: Any  # arm position gain [V/rad]
    kd_theta: Any  # arm rate gain [V s/rad]
    kp_alpha: Any  # pendulum angle to arm reference [rad/rad]
    kd_alpha: Any  # pendulum rate to arm reference [s]


class EbpdGains(NamedTuple):  # of ebpd_swingup: PdGains' fields and the energy scaling
    kp_theta: Any  # [V/rad]
    kd_theta: Any  # [V s/rad]
    kp_alpha: Any  # [rad/rad]
    kd_alpha: Any  # [s]
    e_ref: Any  # reference energy E_r [J]
    model: PlantParams  # the nominal model (float64)


def energy_gains(model: PlantParams, *, mu=None, a_max=None, e_ref=None, k_c=0.0, k_cd=0.0) -> EnergyGains:
    """Defaults: ``E_r = E_up``; ``a_max`` half the stall acceleration; ``mu`` such that
    ``mu E_up = 10 a_max`` (close to bang-bang far from the target energy)."""
    e_up = upright_energy(model)
    a_max = 0.5 * stall_acceleration(model) if a_max is None else a_max
    mu = 10.0 * a_max / e_up if mu is None else mu
    return EnergyGains(mu=jnp.asarray(mu), a_max=jnp.asarray(a_max), e_ref=jnp.asarray(e_up if e_ref is None else e_ref),
                       k_c=jnp.asarray(k_c), k_cd=jnp.asarray(k_cd), model=nominal_model(model))  # fmt: skip


def nominal_model(model: PlantParams) -> PlantParams:
    """``model`` as the float64 ``PlantParams`` pytree that the controllers' gains carry: its
    physical fields (a gray-box plant's learned residual is the simulation's, not the design's)."""
    return PlantParams(*(jnp.asarray(getattr(model, f), dtype=jnp.float64) for f in FIELDS))


def arm_acceleration_to_voltage(p: PlantParams, x, a):
    """Voltage that produces arm acceleration ``a`` on the nominal model ``p`` (see module)."""
    th_d, al, al_d = x[1], x[2], x[3]
    s, c = sincos(al)
    j_hat = pivot_inertia(p)
    k = p.m_p * p.l_a * p.l_1
    s2 = 2.0 * s * c
    r2 = -p.b_p * al_d + 0.5 * j_hat * s2 * th_d**2 - p.m_p * p.g * p.l_1 * s
    al_dd = (r2 - k * c * a) / j_hat
    m11 = p.J_a + p.m_p * p.l_a**2 + j_hat * s * s
    tau = m11 * a + k * c * al_dd + p.b_a * th_d + j_hat * s2 * th_d * al_d - k * s * al_d**2
    k_u, k_th = motor_gains(p)
    return (tau + k_th * th_d) / k_u


@functools.cache
def energy_swingup() -> Controller:
    def step(gains, cstate, obs, t):
        del t
        p, x = gains.model, obs.x
        e = pendulum_energy(p, x)
        a = energy_acceleration(e, gains.e_ref, x[2], x[3], gains.mu, jnp.inf)
        a = jnp.clip(a - gains.k_c * x[0] - gains.k_cd * x[1], -gains.a_max, gains.a_max)
        return arm_acceleration_to_voltage(p, x, a), cstate

    return Controller(init=no_state, step=step, name="energy")


def pd_gains(**pd) -> PdGains:
    """The thesis's reported gains (``THESIS_PD``), those in ``pd`` (``PdGains``' fields) replaced."""
    return PdGains(**{k: jnp.asarray(v) for k, v in {**THESIS_PD, **pd}.items()})


def _pd_voltage(gains, x, scale):
    # phi = -wrap(alpha): the thesis's orientation of the pendulum angle (module docstring)
    th_ref = -scale * (gains.kp_alpha * wrap_angle(x[2]) + gains.kd_alpha * x[3])
    th_ref = jnp.clip(th_ref, -jnp.pi, jnp.pi)
    return gains.kp_theta * (th_ref - x[0]) - gains.kd_theta * x[1]


@functools.cache
def pd_swingup() -> Controller:
    def step(gains, cstate, obs, t):
        del t
        return _pd_voltage(gains, obs.x, 1.0), cstate

    return Controller(init=no_state, step=step, name="pd")


def ebpd_gains(model: PlantParams, *, e_ref=None, **pd) -> EbpdGains:
    return EbpdGains(*pd_gains(**pd), jnp.asarray(upright_energy(model) if e_ref is None else e_ref), nominal_model(model))


@functools.cache
def ebpd_swingup() -> Controller:
    def step(gains, cstate, obs, t):
        del t
        scale = (gains.e_ref - pendulum_energy(gains.model, obs.x)) / upright_energy(gains.model)
        return _pd_voltage(gains, obs.x, scale), cstate

    return Controller(init=no_state, step=step, name="ebpd")
