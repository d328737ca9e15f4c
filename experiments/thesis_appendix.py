"""Reproduce the thesis's printed MATLAB appendix scripts, errors included.

Source: M. L. Yitayih, *Adaptive LQG Based Stabilization and Energy Based GA
Tuned PD Swing-up Controller Design for Rotary Inverted Pendulum*, MSc thesis,
Adama Science and Technology University (text copy in
``shared/thesis/rip_thesis.txt``).

This module is the numerical backing of ``docs/thesis-errata.md``.  It does
**not** model the pendulum correctly.  It copies what the thesis prints, line by
line, so that every number the thesis prints can be checked against what its own
scripts produce:

* Appendix A: ``A``, ``B``, ``C`` from the parameters ``mp, ma, Ja, Jp, la, l1,
  g, b1, b2, Kth, Ku`` through the thesis's ``a, b, c, d, e, f`` shorthands
  (eq. 6.26).  The script's ``d = mp^2 l1^2 la`` has no ``g`` in it, and the
  ``A`` matrix keeps the sign and coefficient errors of eq. 6.26.  Also the
  controllability rank test and ``idss(A,B,C,D,'Ts',0.1)``, which makes the
  model a *discrete-time* one.
* Appendix C: ``K = lqr(A,B,Q,R)`` with ``Q = diag(1,1,10,100)``, ``R = 0.01``;
  ``Am = A - B K``; ``Kg = -1/C'*(Am)^(-1)*B`` evaluated with MATLAB's operator
  precedence; ``P = -Q/(Am'+Am)`` (a right matrix division, *not* a Lyapunov
  solve), next to the real solution of ``Am' P + P Am = -Q`` from
  :func:`scipy.linalg.solve_continuous_lyapunov`.
* Appendix B: the same script with ``mp = 0.67`` and ``Ja = 5.38e-2``, the
  Kalman filter ``[L,P,E] = lqe(A,Vd,C,Vd,Vn)`` and its dual
  ``lqr(A',C',Vd,Vn)``, the hard-coded ``P``, ``Bm``, ``Am`` and ``Kg`` in the
  ``AdaptiveLaw``, ``predictor`` and ``ControlLaw`` functions, and those three
  functions copied literally.  As printed they cannot run (see
  :func:`run_appendix_b_functions`).
* Section 7.2: the printed ``P`` matrix and its printed eigenvalues.  The
  matrix is not symmetric and not positive definite.

Conventions are the thesis's own.  State ``x = (theta, theta_dot, alpha,
alpha_dot)``.  In Chapter 6 the linear model is written about "alpha = pi
upright", with the coupling term ``-m_p l_1 l_a`` of eq. 6.16.  That sign
agrees with ripjax's convention (alpha = pi upright, phi = alpha - pi).

:func:`corrected_linear_model` is the one part of this file that is not
copied.  It is the correct Jacobian linearization of the same parameters.  The
errata quotes it, and it is kept apart from the transcription.  ripjax's own
numbers come from ``experiments/thesis_errata_compare.py``, not from here.

Run::

    /tmp/venv/bin/python experiments/thesis_appendix.py

The transcriptions need only NumPy and SciPy; :func:`energy_pumping_check` runs the
plant of :mod:`ripjax.reference` with the energy of :mod:`ripjax.dynamics`.  ``lqr`` and ``lqe`` are written with
:func:`scipy.linalg.solve_continuous_are` and return what MATLAB's functions of
the same names return.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import scipy.linalg as sla

__all__ = [
    "APPENDIX_A_PARAMS",
    "APPENDIX_B_PARAMS",
    "TABLE_7_2_FRICTION",
    "TABLE_7_3_MOTOR",
    "P_THESIS_SECTION_7",
    "P_THESIS_SECTION_7_EIG_PRINTED",
    "P_APPENDIX_B",
    "lqr",
    "lqe",
    "thesis_coefficients",
    "thesis_state_space",
    "corrected_linear_model",
    "motor_constant_check",
    "energy_pumping_check",
    "thesis_appendix_model",
    "run_appendix_b_functions",
    "main",
]

# --------------------------------------------------------------------------
# Parameters exactly as printed
# --------------------------------------------------------------------------

#: Appendix A and Appendix C (identical).  Symbols as in the scripts.
#: The thesis gives no units here.  SI units are assumed: kg, m, kg m^2, N m s/rad,
#: N m s/rad (Kth, back-EMF damping seen at the arm) and N m/V (Ku).
APPENDIX_A_PARAMS: dict[str, float] = dict(
    mp=5.38e-2,
    ma=5.38e-2,
    Ja=1.75e-2,
    Jp=1.98e-2,
    la=0.215,
    l1=0.113,
    g=9.81,
    b1=0.256,
    b2=0.876,
    Kth=0.0589,
    Ku=0.00698,
)

#: Appendix B changes two values: ``mp=0.67`` and ``Ja=5.38*10^(-2)``.
APPENDIX_B_PARAMS: dict[str, float] = dict(APPENDIX_A_PARAMS, mp=0.67, Ja=5.38e-2)

#: Table 7.2 "Physical parameter constraints" (printed unit "rad/sec").
TABLE_7_2_FRICTION: dict[str, float] = dict(b1=0.0865, b2=0.0529)

#: Table 7.3 "Motor parameter constraints".  The K_m value is blank in the
#: thesis.  The thesis labels 0.69 "gear efficiency" and 0.9 "motor
#: efficiency".  The Quanser SRV02 datasheet has eta_g = 0.90 and eta_m = 0.69.
TABLE_7_3_MOTOR: dict[str, float] = dict(Kt=0.00768, Kg=70.0, eta_gear_printed=0.69, eta_motor_printed=0.9)

#: Table 7.1 "Time-varying parameters": (initial, min, max).
TABLE_7_1: dict[str, tuple[float, float, float]] = {
    "mass of arm [kg]": (0.059, 0.06, 3.0),
    "length of arm [m]": (0.215, 0.1, 0.4),
    "mass of pendulum [kg]": (0.059, 0.005, 2.5),
    "length of pendulum [m]": (0.113, 0.08, 0.35),
}

#: LQR weights (Section 7.2, Appendices B and C).
Q_LQR = np.diag([1.0, 1.0, 10.0, 100.0])
R_LQR = np.array([[0.01]])
#: Kalman design (Appendix B): ``Vd = 0.1*eye(4)``, ``Vn = 1``.
VD = 0.1 * np.eye(4)
VN = np.array([[1.0]])

#: The "P" printed in Section 7.2 ("P is determined by solving the Lyapunov
#: equation").
P_THESIS_SECTION_7 = np.array(
    [
        [245.98, -0.27, -65.93, 0.67],
        [-0.25, 0.0, 0.01, 0.0],
        [-659.36, 0.12, 99.59, -2.61],
        [67.7, 0.0, -26.12, 0.0],
    ]
)
#: The eigenvalues the thesis prints for that P.
P_THESIS_SECTION_7_EIG_PRINTED = np.array([394.05, -48.05, -0.10, 0.02])

#: The P hard-coded in Appendix B's ``AdaptiveLaw``.
P_APPENDIX_B = np.array(
    [
        [245.9896, -0.2756, -65.9342, 0.6771],
        [-0.2756, -0.0000, 0.0126, 0.0000],
        [-65.93417, 0.1262, 99.5960, -2.6124],
        [67.7142, 0.0000, -26.1243, -0.0000],
    ]
)
#: ``Bm`` hard-coded in ``AdaptiveLaw`` (the ``predictor`` repeats it rounded).
BM_ADAPTIVE_LAW = np.array([[0.0], [0.311740485235922], [0.0], [0.019889076033295]])
#: ``Am``, ``Bm``, ``Cm`` hard-coded in Appendix B's ``predictor``.
AM_PREDICTOR = np.array(
    [
        [0.0, 1.0, 0.0, 0.0],
        [3.1174, -244.9716, 10.6723, 45.2462],
        [0.0, 0.0, 0.0, 1.0],
        [0.1988, -701.2194, 3.34338, 41.8513],
    ]
)
BM_PREDICTOR = np.array([[0.0], [0.3117], [0.0], [0.01988]])
CM_PREDICTOR = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
#: ``ControlLaw``: ``K=100; D=[-1 1; -1000 0]; Kg=-0.1``.
K_CONTROL_LAW = 100.0
D_CONTROL_LAW = np.array([[-1.0, 1.0], [-1000.0, 0.0]])
KG_CONTROL_LAW = -0.1
#: Projection bounds in ``AdaptiveLaw``.
ADAPTIVE_BOUNDS = dict(theta=(0.0, 10.0), sigma=(0.0, 40.0), omega=(0.0, 0.95))

#: Reference model printed in Section 6.4 (it differs from the predictor's Am).
AM_REFERENCE_6_4 = np.array(
    [[-2.0, -1.0, 0.0, 0.0], [-1.0, -1.0, 0.0, 0.0], [-1.0, 0.0, -2.0, 1.0], [0.0, 0.0, 1.0, -1.0]]
)
BM_REFERENCE_6_4 = np.array([[1.0], [0.0], [1.0], [0.0]])

#: Appendix D GA: ``x = [Kpal Kdal Kpth Kdth]`` with these bounds.
GA_LB = np.array([1e-4, 1e-4, 1e-4, 1e-4])
GA_UB = np.array([15.0, 15.0, 3.0, 3.0])
GA_NAMES = ("Kpal", "Kdal", "Kpth", "Kdth")
#: Section 7.3: "for the pendulum Kp = 0.2, Kd = 0.05 and for arm Kp = 100, Kd = 2.5".
GA_REPORTED = np.array([0.2, 0.05, 100.0, 2.5])

# --------------------------------------------------------------------------
# MATLAB look-alikes (SciPy only)
# --------------------------------------------------------------------------


def lqr(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray):
    """MATLAB ``[K,S,E] = lqr(A,B,Q,R)`` for ``u = -K x``.

    ``S`` solves ``A'S + SA - S B R^-1 B' S + Q = 0``, ``K = R^-1 B' S`` and
    ``E = eig(A - B K)``.
    """
    R = np.atleast_2d(R)
    S = sla.solve_continuous_are(A, B, Q, R)
    K = np.linalg.solve(R, B.T @ S)
    E = np.linalg.eigvals(A - B @ K)
    return K, S, E


def lqe(A: np.ndarray, G: np.ndarray, C: np.ndarray, Qn: np.ndarray, Rn: np.ndarray):
    """MATLAB ``[L,P,E] = lqe(A,G,C,Qn,Rn)``, the continuous Kalman filter.

    The process noise ``w`` enters as ``G w`` with ``E[w w'] = Qn``.  ``P`` is
    the steady error covariance, ``L = P C' Rn^-1`` and ``E = eig(A - L C)``.
    """
    Rn = np.atleast_2d(Rn)
    P = sla.solve_continuous_are(A.T, C.T, G @ Qn @ G.T, Rn)
    L = P @ C.T @ np.linalg.inv(Rn)
    E = np.linalg.eigvals(A - L @ C)
    return L, P, E


def _ctrb(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    return np.hstack([np.linalg.matrix_power(A, k) @ B for k in range(A.shape[0])])


def _obsv(A: np.ndarray, C: np.ndarray) -> np.ndarray:
    return np.vstack([C @ np.linalg.matrix_power(A, k) for k in range(A.shape[0])])


def _matlab_mrdivide(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """MATLAB ``X / Y``, a least-squares solution ``Z`` of ``Z Y = X``."""
    X = np.atleast_2d(X)
    Y = np.atleast_2d(Y)
    Zt, *_ = np.linalg.lstsq(Y.T, X.T, rcond=None)
    return Zt.T


def _siso_zeros(A: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Finite invariant zeros of a SISO (A, b, c, 0), from the Rosenbrock pencil."""
    n = A.shape[0]
    M = np.block([[A, b], [c, np.zeros((1, 1))]])
    N = np.block([[np.eye(n), np.zeros((n, 1))], [np.zeros((1, n + 1))]])
    w = sla.eigvals(M, N)
    return np.sort_complex(w[np.isfinite(w)])


# --------------------------------------------------------------------------
# Appendix A / C: the linear model exactly as scripted
# --------------------------------------------------------------------------


def thesis_coefficients(p: dict[str, float]) -> dict[str, float]:
    """The shorthands of eq. 6.25 as the scripts compute them.

    ``a = mp l1^2 + Jp``, ``b = ma la^2 + Ja + mp la^2``, ``c = mp^2 l1^2 la^2``,
    ``d = mp^2 l1^2 la`` (the script has no ``g`` here; eq. 6.25 prints
    ``d = mp^2 l1^2 la g``), ``e = mp la l1``, ``f = mp l1 g``.  The key
    ``d_with_g`` holds ``e*f``, the value eq. 6.25 prints.
    """
    mp, ma, Ja, Jp, la, l1, g = (p[k] for k in ("mp", "ma", "Ja", "Jp", "la", "l1", "g"))
    a = mp * l1**2 + Jp
    b = ma * la**2 + Ja + mp * la**2
    c = mp**2 * l1**2 * la**2
    d = mp**2 * l1**2 * la
    e = mp * la * l1
    f = mp * l1 * g
    return dict(a=a, b=b, c=c, d=d, e=e, f=f, det=a * b - c, d_with_g=e * f)


def thesis_state_space(p: dict[str, float]):
    """``A``, ``B`` exactly as in Appendix A/B/C (eq. 6.26, with the script's ``d``)::

        A=[0 1 0 0;0 -(b1+Kth)*a/(a*b-c) d/(a*b-c) e*b2/(a*b-c);
           0 0 0 1;0 -(b1+Kth)/(a*b-c) a*f/(a*b-c) a*b2/(a*b-c)];
        B=[0;Ku*a/(a*b-c);0;Ku*e/(a*b-c)];
    """
    k = thesis_coefficients(p)
    a, d, e, f, D = k["a"], k["d"], k["e"], k["f"], k["det"]
    b1, b2, Kth, Ku = p["b1"], p["b2"], p["Kth"], p["Ku"]
    A = np.array(
        [
            [0.0, 1.0, 0.0, 0.0],
            [0.0, -(b1 + Kth) * a / D, d / D, e * b2 / D],
            [0.0, 0.0, 0.0, 1.0],
            [0.0, -(b1 + Kth) / D, a * f / D, a * b2 / D],
        ]
    )
    B = np.array([[0.0], [Ku * a / D], [0.0], [Ku * e / D]])
    return A, B


# --------------------------------------------------------------------------
# Not a transcription: the correct linearization with the same parameters
# --------------------------------------------------------------------------


def corrected_linear_model(p: dict[str, float], upright: bool = True):
    """The correct Jacobian linearization of the thesis's model (errata reference).

    The parameters mean what they mean in the scripts.  The arm's inertia about
    the shaft, pendulum excluded, is ``Ja + ma la^2`` (the thesis's ``b`` minus
    ``mp la^2``).  The pendulum's inertia about its hinge is
    ``Jhat = Jp + mp l1^2 = a``.  With ``beta = b1 + Kth``, ``e = mp la l1``,
    ``f = mp l1 g`` and ``D = a b - e^2``, the upright model (phi = alpha - pi,
    the sign of eq. 6.16 and of ripjax) is::

        [b  -e] [th'']   [beta 0 ] [th']   [0  0] [th ]   [Ku]
        [-e  a] [ph''] + [0    b2] [ph'] + [0 -f] [phi] = [0 ] u

        A = [[0, 1, 0, 0],
             [0, -a beta, +e f, -e b2] / D,
             [0, 0, 0, 1],
             [0, -e beta, +b f, -b b2] / D],   B = [0, a Ku, 0, e Ku]' / D

    At the hanging equilibrium (``upright=False``, alpha about 0) the signs of
    ``e`` and ``f`` both flip.  Row 2 becomes ``[0, -a beta, +e f, +e b2]/D``,
    row 4 becomes ``[0, +e beta, -b f, -b b2]/D`` and ``B = [0, a Ku, 0, -e Ku]'/D``.
    """
    k = thesis_coefficients(p)
    a, b, e, f = k["a"], k["b"], k["e"], k["f"]
    D = a * b - e * e
    beta, b2, Ku = p["b1"] + p["Kth"], p["b2"], p["Ku"]
    s = 1.0 if upright else -1.0
    A = np.array(
        [
            [0.0, 1.0, 0.0, 0.0],
            [0.0, -a * beta / D, e * f / D, -s * e * b2 / D],
            [0.0, 0.0, 0.0, 1.0],
            [0.0, -s * e * beta / D, s * b * f / D, -b * b2 / D],
        ]
    )
    B = np.array([[0.0], [a * Ku / D], [0.0], [s * e * Ku / D]])
    return A, B


def motor_constant_check(R_m_datasheet: float = 2.6) -> dict[str, float]:
    """Check the scripts' ``Ku``, ``Kth`` against eq. 6.6 and Table 7.3.

    Eq. 6.6 gives ``Ku = eta_m eta_g K_g K_t / R_m`` and
    ``K_theta = eta_m eta_g K_g^2 K_t K_m / R_m = Ku K_g K_m``.  R_m is not
    printed anywhere in the thesis.  This function returns

    * ``R_m_from_Ku``: the R_m for which ``Ku = 0.00698``;
    * ``R_m_from_Kth``: the R_m for which ``K_theta = 0.0589`` when
      ``K_m = K_t = 0.00768`` (SI units, ideal DC motor);
    * ``k_m_from_ratio``: the ``K_m = Kth / (Ku K_g)`` that makes both script
      values hold together;
    * ``Ku_datasheet``, ``Kth_datasheet``: the values for the Quanser SRV02
      datasheet R_m = 2.6 ohm.
    """
    Kt, Kg = TABLE_7_3_MOTOR["Kt"], TABLE_7_3_MOTOR["Kg"]
    eta = TABLE_7_3_MOTOR["eta_gear_printed"] * TABLE_7_3_MOTOR["eta_motor_printed"]
    Ku, Kth = APPENDIX_A_PARAMS["Ku"], APPENDIX_A_PARAMS["Kth"]
    Ku_ds = eta * Kg * Kt / R_m_datasheet
    return dict(
        eta_product=eta,
        R_m_from_Ku=eta * Kg * Kt / Ku,
        R_m_from_Kth=eta * Kg**2 * Kt * Kt / Kth,
        k_m_from_ratio=Kth / (Ku * Kg),
        Kth_over_Ku=Kth / Ku,
        Kg_times_Kt=Kg * Kt,
        Ku_datasheet=Ku_ds,
        Kth_datasheet=Ku_ds * Kg * Kt,
        R_m_datasheet=R_m_datasheet,
    )


def energy_pumping_check(horizon: float = 10.0, V_max: float = 10.0) -> dict[str, tuple[float, float | None]]:
    """Can the thesis's plant be swung up at all?  (Not a transcription.)

    The correct nonlinear model (ripjax convention: alpha = 0 hanging) is
    driven by the most aggressive energy pump, bang-bang at +-V_max::

        V = -V_max sign(alpha_dot cos alpha)   while E < E_r,   else V = 0,
        E = 1/2 Jhat alpha_dot^2 + m_p g l_1 (1 - cos alpha),   E_r = 2 m_p g l_1,

    from alpha(0) = 0.05 rad.  The run is done for four combinations of
    friction (script vs Table 7.2) and motor (script Ku, Kth vs SRV02 datasheet
    R_m = 2.6 ohm).  For each case it returns ``(max E/E_r, first time E >=
    0.95 E_r or None)``.
    """
    import jax
    from scipy.integrate import solve_ivp

    from ripjax.dynamics import pendulum_energy, upright_energy
    from ripjax.params import PlantParams
    from ripjax.reference import deriv_numpy

    p = APPENDIX_A_PARAMS
    mot = motor_constant_check()
    cases = {
        "script friction + script motor": (p["b1"], p["b2"], p["Ku"], p["Kth"]),
        "Table 7.2 friction + script motor": (0.0865, 0.0529, p["Ku"], p["Kth"]),
        "script friction + datasheet motor": (p["b1"], p["b2"], mot["Ku_datasheet"], mot["Kth_datasheet"]),
        "Table 7.2 friction + datasheet motor": (0.0865, 0.0529, mot["Ku_datasheet"], mot["Kth_datasheet"]),
    }
    out = {}
    for name, (ba, bp, Ku, Kth) in cases.items():
        # the script's arm inertia is J_a + m_a l_a^2; a unit motor chain gives K_u, K_theta
        plant = PlantParams(m_p=p["mp"], l_p=2 * p["l1"], l_1=p["l1"], J_p=p["Jp"], b_p=bp, m_a=p["ma"],
                            l_a=p["la"], J_a=p["Ja"] + p["ma"] * p["la"] ** 2, b_a=ba, R_m=1.0, k_t=Ku,
                            k_m=Kth / Ku, K_g=1.0, eta_m=1.0, eta_g=1.0, V_max=V_max, g=p["g"])  # fmt: skip
        Er = float(upright_energy(plant))
        energy = jax.jit(lambda x, plant=plant: pendulum_energy(plant, x))

        def rhs(t, x, plant=plant, Er=Er, energy=energy):
            V = -V_max * np.sign(x[3] * np.cos(x[2])) if float(energy(x)) < Er else 0.0
            return deriv_numpy(plant, x, V)

        sol = solve_ivp(rhs, (0.0, horizon), [0.0, 0.0, 0.05, 0.0], max_step=2e-3)
        E = np.asarray(pendulum_energy(plant, sol.y.T))
        hit = np.nonzero(E >= 0.95 * Er)[0]
        out[name] = (float(E.max() / Er), float(sol.t[hit[0]]) if hit.size else None)
    return out


# --------------------------------------------------------------------------
# The whole appendix
# --------------------------------------------------------------------------


def _appendix_c(p: dict[str, float]) -> dict[str, Any]:
    """Appendix C on parameters ``p``: LQR, Am, Kg and the two "P" matrices."""
    A, B = thesis_state_space(p)
    C = np.array([[1.0, 0.0, 0.0, 0.0]])
    K, S, E = lqr(A, B, Q_LQR, R_LQR)
    Am = A - B @ K
    # Kg=-1/C'*(Am)^(-1)*B parses as ((-1)/C') * inv(Am) * B; -1/C' = -[1 0 0 0].
    Kg_script = (_matlab_mrdivide(np.array([[-1.0]]), C.T) @ np.linalg.inv(Am) @ B).item()
    Kg_intended = (-1.0 / (C @ np.linalg.inv(Am) @ B)).item()
    P_script = _matlab_mrdivide(-Q_LQR, Am.T + Am)  # P=-Q/(Am'+Am)
    P_lyap = sla.solve_continuous_lyapunov(Am.T, -Q_LQR)  # Am'P + P Am = -Q
    return dict(A=A, B=B, C=C, K=K, S=S, E=E, Am=Am, Kg_script=Kg_script, Kg_intended=Kg_intended,
                P_script=P_script, P_lyap=P_lyap)


def thesis_appendix_model() -> dict[str, Any]:
    """Run the appendix scripts and collect every matrix and number (NumPy arrays).

    Keys without a prefix come from Appendix A/C, whose parameters are the same.
    ``B_*`` keys come from Appendix B (``mp=0.67``, ``Ja=5.38e-2``).
    ``corr_*`` keys are the correct linearization from
    :func:`corrected_linear_model` and are not a transcription.
    """
    p = APPENDIX_A_PARAMS
    out: dict[str, Any] = {"params": dict(p), "coefficients": thesis_coefficients(p)}

    # ---- Appendix A -----------------------------------------------------
    A, B = thesis_state_space(p)
    C_A = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    Co = _ctrb(A, B)
    out.update(
        A=A,
        B=B,
        C=C_A,
        D=np.zeros((2, 1)),
        eigenvalues=np.linalg.eigvals(A),
        ctrb_rank=int(np.linalg.matrix_rank(Co)),
        ctrb_cond=float(np.linalg.cond(Co)),
        # idss(A,B,C,D,'Ts',0.1) reads A as a discrete-time matrix:
        # the pzmap shows eig(A) in the z-plane, where |z| < 1 means stable.
        pzmap_discrete_abs=np.abs(np.linalg.eigvals(A)),
        zeros_theta=_siso_zeros(A, B, C_A[:1]),
        zeros_alpha=_siso_zeros(A, B, C_A[1:]),
    )

    # ---- Appendix C -----------------------------------------------------
    c = _appendix_c(p)
    out.update(
        C_appC=c["C"],
        K=c["K"],
        riccati_S=c["S"],
        lqr_closed_loop_eigenvalues=c["E"],
        Am=c["Am"],
        Kg_script=c["Kg_script"],
        Kg_intended=c["Kg_intended"],
        P_script=c["P_script"],
        P_script_eigenvalues=np.linalg.eigvals(c["P_script"]),
        P_lyapunov=c["P_lyap"],
        P_lyapunov_eigenvalues=np.linalg.eigvalsh(c["P_lyap"]),
        P_lyapunov_residual=float(np.abs(c["Am"].T @ c["P_lyap"] + c["P_lyap"] @ c["Am"] + Q_LQR).max()),
        P_script_lyapunov_residual=float(
            np.abs(c["Am"].T @ c["P_script"] + c["P_script"] @ c["Am"] + Q_LQR).max()
        ),
        # Section 6.4 claims k_lqr = R^-1 B' P with P from Appendix C:
        K_from_P_script=np.linalg.solve(R_LQR, c["B"].T @ c["P_script"]),
        PB=c["P_script"] @ c["B"],
    )

    # ---- Printed P (Section 7.2 and Appendix B) ----------------------------
    for key, P in (("P_thesis_printed", P_THESIS_SECTION_7), ("P_appendix_b", P_APPENDIX_B)):
        out[key] = P
        out[key + "_eigenvalues"] = np.linalg.eigvals(P)
        out[key + "_asymmetry"] = float(np.abs(P - P.T).max() / np.abs(P).max())
    out["P_thesis_printed_eig_claimed"] = P_THESIS_SECTION_7_EIG_PRINTED
    out["P_thesis_printed_vs_script"] = float(np.abs(P_THESIS_SECTION_7 - c["P_script"]).max())
    out["P_appendix_b_vs_script"] = float(np.abs(P_APPENDIX_B - c["P_script"]).max())

    # ---- Appendix B predictor constants vs A - B K -------------------------
    out.update(
        Am_predictor_printed=AM_PREDICTOR,
        Bm_predictor_printed=BM_PREDICTOR,
        Am_predictor_vs_appC=float(np.abs(AM_PREDICTOR - c["Am"]).max()),
        Bm_adaptive_law_vs_appC=float(np.abs(BM_ADAPTIVE_LAW - c["B"]).max()),
    )
    cb = _appendix_c(APPENDIX_B_PARAMS)
    out.update(
        B_A=cb["A"],
        B_B=cb["B"],
        B_eigenvalues=np.linalg.eigvals(cb["A"]),
        B_K=cb["K"],
        B_Am=cb["Am"],
        Am_predictor_vs_appB=float(np.abs(AM_PREDICTOR - cb["Am"]).max()),
        Bm_predictor_vs_appB=float(np.abs(BM_PREDICTOR - cb["B"]).max()),
    )
    # Kalman filter of Appendix B: [L,P,E]=lqe(A,Vd,C,Vd,Vn) and Kf=lqr(A',C',Vd,Vn)
    L, Pk, Ek = lqe(cb["A"], VD, cb["C"], VD, VN)
    Kf, _, _ = lqr(cb["A"].T, cb["C"].T, VD, VN)
    out.update(B_L=L, B_kalman_P=Pk, B_kalman_E=Ek, B_Kf_dual=Kf)
    # The same Kalman design on the Appendix C model, for reference:
    L_c, _, E_c = lqe(A, VD, c["C"], VD, VN)
    out.update(L=L_c, kalman_E=E_c)

    # ---- Section 6.4 reference model ----------------------------------------
    out.update(
        Am_ref_6_4_eigenvalues=np.linalg.eigvals(AM_REFERENCE_6_4),
        Am_ref_6_4_ctrb_rank=int(np.linalg.matrix_rank(_ctrb(AM_REFERENCE_6_4, BM_REFERENCE_6_4))),
    )

    # ---- Correct model, same parameters (NOT a transcription) ---------------
    Ac, Bc = corrected_linear_model(p, upright=True)
    Ad, Bd = corrected_linear_model(p, upright=False)
    Kc, _, Ec = lqr(Ac, Bc, Q_LQR, R_LQR)
    p72 = dict(p, **TABLE_7_2_FRICTION)
    A72, B72 = corrected_linear_model(p72, upright=True)
    wl, W = np.linalg.eig(Ac.T)
    i_unst = int(np.argmax(wl.real))
    w = W[:, i_unst]
    out.update(
        corr_A=Ac,
        corr_B=Bc,
        corr_eigenvalues=np.linalg.eigvals(Ac),
        corr_A_down=Ad,
        corr_B_down=Bd,
        corr_eigenvalues_down=np.linalg.eigvals(Ad),
        corr_eigenvalues_down_table72=np.linalg.eigvals(corrected_linear_model(p72, upright=False)[0]),
        corr_K=Kc,
        corr_lqr_eigenvalues=Ec,
        thesis_K_on_corr_plant_eigenvalues=np.linalg.eigvals(Ac - Bc @ c["K"]),
        corr_unstable_mode_input_cosine=float(abs(w @ Bc[:, 0]) / np.linalg.norm(w) / np.linalg.norm(Bc)),
        corr_A_table72=A72,
        corr_eigenvalues_table72=np.linalg.eigvals(A72),
        corr_zeros_theta=_siso_zeros(Ac, Bc, C_A[:1]),
        corr_zeros_alpha=_siso_zeros(Ac, Bc, C_A[1:]),
        thesis_downward_A_6_42=_thesis_downward_6_42(p),
    )
    out["thesis_downward_6_42_eigenvalues"] = np.linalg.eigvals(out["thesis_downward_A_6_42"])

    # ---- Pendulum-only numbers --------------------------------------------
    Jhat = p["Jp"] + p["mp"] * p["l1"] ** 2
    w0 = math.sqrt(p["mp"] * p["g"] * p["l1"] / Jhat)
    out.update(
        Jhat=Jhat,
        pendulum_w0=w0,
        pendulum_zeta_script=p["b2"] / (2 * Jhat * w0),
        pendulum_zeta_table72=TABLE_7_2_FRICTION["b2"] / (2 * Jhat * w0),
        Jp_uniform_rod_cm=p["mp"] * (2 * p["l1"]) ** 2 / 12,
        Ja_uniform_rod_shaft=p["ma"] * p["la"] ** 2 / 3,
        E_r=2 * p["mp"] * p["g"] * p["l1"],
    )

    out["motor"] = motor_constant_check()
    out["ga_reported_within_bounds"] = (GA_REPORTED >= GA_LB) & (GA_REPORTED <= GA_UB)
    return out


def _thesis_downward_6_42(p: dict[str, float]) -> np.ndarray:
    """Eq. 6.42 (downward) as printed, with the script's ``d``."""
    k = thesis_coefficients(p)
    a, d, e, f, D = k["a"], k["d"], k["e"], k["f"], k["det"]
    beta, b2 = p["b1"] + p["Kth"], p["b2"]
    return np.array(
        [
            [0.0, 1.0, 0.0, 0.0],
            [0.0, -beta * a / D, d / D, e * b2 / D],
            [0.0, 0.0, 0.0, 1.0],
            [0.0, -beta / (-D), a * f / (-D), a * b2 / (-D)],
        ]
    )


# --------------------------------------------------------------------------
# Appendix B functions, copied literally (they do not run)
# --------------------------------------------------------------------------


def adaptive_law_as_printed(x, x_hat, u):
    """Literal copy of ``function [theta,sigma,omega] = AdaptiveLaw(x, x_hat,u)``.

    The bugs are kept.  The state is reset to 0 on every call.
    ``g2 = P*Bm*x`` multiplies a 4x1 by a 4x1.  The ``&&`` operands are
    vectors.  The sigma and omega branches assign ``theta``.  The same ``g1``
    is tested in all three blocks.  There is no ``Gamma``, no integration and
    no minus sign.
    """
    P = P_APPENDIX_B
    Bm = BM_ADAPTIVE_LAW
    theta = 0.0
    sigma = 0.0
    omega = 0.0
    theta_min, theta_max = 0.0, 10.0
    sigma_min, sigma_max = 0.0, 40.0
    omega_min, omega_max = 0.0, 0.95
    g1 = P @ Bm * u
    g2 = P @ Bm @ x  # MATLAB: "Incorrect dimensions for matrix multiplication"
    g3 = P @ Bm
    if theta > theta_min and theta < theta_max:
        theta = 0.0
    elif theta == theta_min and bool(g1 >= 0):  # vector in && -> MATLAB error
        theta = 0.0
    elif theta == theta_max and bool(g1 <= 0):
        theta = 0.0
    else:
        theta = (x_hat - x) * g1
    if sigma > sigma_min and sigma < sigma_max:
        sigma = 0.0
    elif sigma == sigma_min and bool(g1 >= 0):
        sigma = 0.0
    elif sigma == sigma_max and bool(g1 <= 0):
        sigma = 0.0
    else:
        theta = (x_hat - x) * g2  # assigns theta, not sigma
    if omega > omega_min and omega < omega_max:
        sigma = 0.0  # assigns sigma, not omega
    elif omega == omega_min and bool(g1 >= 0):
        sigma = 0.0
    elif omega == omega_max and bool(g1 <= 0):
        omega = 0.0
    else:
        theta = (x_hat - x) * g3  # assigns theta, not omega
    return theta, sigma, omega


def predictor_as_printed(u, x_hat, theta, sigma, omega):
    """Literal copy of ``function [dx_hat,y] = predictor(u, x_hat, theta,sigma,omega)``.

    ``x`` is used but is not an argument.  ``y = Cm'*x_hat`` multiplies a 4x2
    by a 4x1.
    """
    Am, Bm, Cm = AM_PREDICTOR, BM_PREDICTOR, CM_PREDICTOR
    dx_hat = Am @ x_hat + Bm * (omega * u + theta.T @ x + sigma)  # noqa: F821  (x undefined)
    y = Cm.T @ x_hat
    return dx_hat, y


def control_law_as_printed(u, x, theta, sigma, omega, r):
    """Literal copy of ``function u = ControlLaw(u, x, theta, sigma, omega, r)``.

    ``D`` is a static 2x2 matrix and not the filter ``D(s)``, so ``u`` comes
    out 2x2.
    """
    K = K_CONTROL_LAW
    D = D_CONTROL_LAW
    Kg = KG_CONTROL_LAW
    return K * D * ((theta.T @ x + omega * u + sigma) - Kg * r)


def run_appendix_b_functions() -> dict[str, str]:
    """Call the three literal copies on a small state and report what happens."""
    x = np.array([[0.01], [0.0], [0.05], [0.0]])
    x_hat = np.zeros((4, 1))
    theta = np.zeros((4, 1))
    report = {}
    for name, call in (
        ("AdaptiveLaw", lambda: adaptive_law_as_printed(x, x_hat, 1.0)),
        ("predictor", lambda: predictor_as_printed(1.0, x_hat, theta, 0.0, 1.0)),
        ("ControlLaw", lambda: control_law_as_printed(1.0, x, theta, 0.0, 1.0, 0.0)),
    ):
        try:
            res = call()
            report[name] = f"returns shape {np.shape(res)}: {np.array2string(np.asarray(res), precision=3)}"
        except Exception as exc:  # the printed code is broken; report the failure
            report[name] = f"fails: {type(exc).__name__}: {exc}"
    return report


# --------------------------------------------------------------------------
# Report
# --------------------------------------------------------------------------


def _fmt(M: Any, prec: int = 5) -> str:
    return np.array2string(np.asarray(M), precision=prec, suppress_small=False, max_line_width=120)


def main(argv: list[str] | None = None) -> int:
    """Print a readable report of the thesis's appendix numbers, with checks."""
    del argv
    r = thesis_appendix_model()
    k = r["coefficients"]
    m = r["motor"]
    line = "-" * 78
    print(line)
    print("Thesis appendix scripts reproduced (errors included)")
    print(line)
    print("Appendix A/C parameters:", r["params"])
    print(
        "a=%.6g  b=%.6g  c=%.6g  d(script, no g)=%.6g  d(eq 6.25, e*f)=%.6g  e=%.6g  f=%.6g  ab-c=%.6g"
        % (k["a"], k["b"], k["c"], k["d"], k["d_with_g"], k["e"], k["f"], k["det"])
    )
    print("\n[Appendix A] A =\n" + _fmt(r["A"]))
    print("B' =", _fmt(r["B"].T))
    print("C  =\n" + _fmt(r["C"]))
    print("eig(A) =", _fmt(r["eigenvalues"]))
    print("rank(Co) = %d  ->  'system is controllable'   (cond(Co) = %.3g)" % (r["ctrb_rank"], r["ctrb_cond"]))
    print("idss(...,'Ts',0.1): eig(A) read as z-plane poles, |z| =", _fmt(r["pzmap_discrete_abs"], 4))
    print("SISO zeros  theta/u:", _fmt(r["zeros_theta"], 4), "  alpha/u:", _fmt(r["zeros_alpha"], 4))

    print("\n[Appendix C] K = lqr(A,B,Q,R) =", _fmt(r["K"]))
    print("eig(A-BK) =", _fmt(r["lqr_closed_loop_eigenvalues"]))
    print("Am = A-BK =\n" + _fmt(r["Am"]))
    print("Kg = -1/C'*(Am)^(-1)*B (MATLAB precedence) = %.6g ; intended -1/(C Am^-1 B) = %.6g"
          % (r["Kg_script"], r["Kg_intended"]))
    print("P = -Q/(Am'+Am) =\n" + _fmt(r["P_script"], 4))
    print("eig(P_script) =", _fmt(r["P_script_eigenvalues"], 4),
          " residual |Am'P+PAm+Q|max = %.3g" % r["P_script_lyapunov_residual"])
    print("Correct Lyapunov P (Am'P + P Am = -Q) =\n" + _fmt(r["P_lyapunov"], 4))
    print("eig(P_lyap) =", _fmt(r["P_lyapunov_eigenvalues"], 4), " residual = %.1e" % r["P_lyapunov_residual"])
    print("Riccati S of lqr (what k_lqr = R^-1 B'P needs) =\n" + _fmt(r["riccati_S"], 4))
    print("R^-1 B' P_script =", _fmt(r["K_from_P_script"], 4), " (is not K)")

    print("\n[Section 7.2] printed P =\n" + _fmt(r["P_thesis_printed"], 4))
    print("printed eig(P) =", _fmt(r["P_thesis_printed_eig_claimed"], 4))
    print("actual  eig(printed P) =", _fmt(r["P_thesis_printed_eigenvalues"], 4))
    print("max|P - P'|/max|P| = %.3g ; max|printed - (-Q/(Am'+Am))| = %.3g"
          % (r["P_thesis_printed_asymmetry"], r["P_thesis_printed_vs_script"]))
    print("[Appendix B] AdaptiveLaw P: eig =", _fmt(r["P_appendix_b_eigenvalues"], 4),
          " max|P_B - P_script| = %.3g (entry (3,1) = -65.934 should be -659.34)" % r["P_appendix_b_vs_script"])

    print("\n[Appendix B] predictor Am vs A-BK of Appendix C params: max diff = %.3g" % r["Am_predictor_vs_appC"])
    print("             predictor Am vs A-BK of Appendix B params (mp=0.67, Ja=0.0538): max diff = %.3g"
          % r["Am_predictor_vs_appB"])
    print("             AdaptiveLaw Bm vs B (App. C): %.2g ; predictor Bm vs B (App. B): %.3g"
          % (r["Bm_adaptive_law_vs_appC"], r["Bm_predictor_vs_appB"]))
    print("App. B A =\n" + _fmt(r["B_A"]))
    print("App. B eig(A) =", _fmt(r["B_eigenvalues"]), " K =", _fmt(r["B_K"]))
    print("App. B lqe L' =", _fmt(r["B_L"].T, 4), " lqr(A',C',Vd,Vn) =", _fmt(r["B_Kf_dual"], 4))
    print("App. B eig(A-LC) =", _fmt(r["B_kalman_E"], 4))
    for name, msg in run_appendix_b_functions().items():
        print(f"  {name} as printed: {msg}")
    print("Section 6.4 reference Am: eig =", _fmt(r["Am_ref_6_4_eigenvalues"], 4),
          " ctrb rank =", r["Am_ref_6_4_ctrb_rank"])

    print("\n" + line)
    print("Checks against the correct linearization (same parameters; not a transcription)")
    print(line)
    print("correct upright A =\n" + _fmt(r["corr_A"]))
    print("correct upright B' =", _fmt(r["corr_B"].T))
    print("eig(correct A) =", _fmt(r["corr_eigenvalues"]))
    print("thesis K on correct plant: eig(A_c - B_c K) =", _fmt(r["thesis_K_on_corr_plant_eigenvalues"]))
    print("LQR on correct plant, same Q,R: K =", _fmt(r["corr_K"], 4), " eig =", _fmt(r["corr_lqr_eigenvalues"]))
    print("input-direction cosine of the unstable mode (PBH): %.2e" % r["corr_unstable_mode_input_cosine"])
    print("SISO zeros correct theta/u:", _fmt(r["corr_zeros_theta"], 4), " alpha/u:", _fmt(r["corr_zeros_alpha"], 4))
    print("correct upright A with Table 7.2 friction =\n" + _fmt(r["corr_A_table72"]))
    print("eig =", _fmt(r["corr_eigenvalues_table72"]))
    print("correct downward A =\n" + _fmt(r["corr_A_down"]))
    print("eig(correct downward, script friction) =", _fmt(r["corr_eigenvalues_down"]))
    print("eig(correct downward, Table 7.2 friction) =", _fmt(r["corr_eigenvalues_down_table72"]))
    print("thesis eq 6.42 downward A =\n" + _fmt(r["thesis_downward_A_6_42"]))
    print("eig(6.42) =", _fmt(r["thesis_downward_6_42_eigenvalues"]))
    print("Jhat = Jp + mp l1^2 = %.6g ; w0 = %.4f rad/s ; zeta(b2=0.876) = %.3g ; zeta(b2=0.0529) = %.3g"
          % (r["Jhat"], r["pendulum_w0"], r["pendulum_zeta_script"], r["pendulum_zeta_table72"]))
    print("uniform-rod check: Jp_cm(2*l1 rod) = %.3g (thesis 1.98e-2), Ja(rod about end) = %.3g (thesis 1.75e-2)"
          % (r["Jp_uniform_rod_cm"], r["Ja_uniform_rod_shaft"]))
    print("E_r = 2 mp g l1 = %.5f J" % r["E_r"])

    print("\nMotor: eta_m*eta_g = %.3f ; R_m from Ku = %.2f ohm ; R_m from Kth (K_m=K_t) = %.3f ohm"
          % (m["eta_product"], m["R_m_from_Ku"], m["R_m_from_Kth"]))
    print("       Kth/Ku = %.3f should be K_g K_m = %.4f ; K_m making both hold = %.5f V s/rad"
          % (m["Kth_over_Ku"], m["Kg_times_Kt"], m["k_m_from_ratio"]))
    print("       datasheet R_m = %.1f ohm -> Ku = %.4f N m/V, Kth = %.4f N m s/rad"
          % (m["R_m_datasheet"], m["Ku_datasheet"], m["Kth_datasheet"]))
    print("\nEnergy pumping (bang-bang +-10 V, correct nonlinear model, 10 s): (max E/E_r, t(E>=0.95E_r))")
    for name, res in energy_pumping_check().items():
        print("   %-40s %s" % (name, res))
    print("\nGA (App. D) x=[Kpal Kdal Kpth Kdth], LB =", GA_LB, " UB =", GA_UB)
    print("   reported", dict(zip(GA_NAMES, GA_REPORTED)), "within bounds:", r["ga_reported_within_bounds"])
    print("Table 7.1: arm mass initial 0.059 kg < minimum 0.06 kg:", TABLE_7_1["mass of arm [kg]"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
