"""Euler–Lagrange dynamics of N PCC sections in series (docs/model.md §9), compiled and exact.

Section j (0-based here) has its own parameters ``P[j] = Arm.vector`` and coordinates
z_j = (u_j, v_j, s_j) = A_j q_j + b_j. Its base frame is the end plate of section j-1, moving
with the body twist nu_j = (V_j, Omega_j) (linear, angular velocity of that frame, in that
frame). In its base frame the disk at xi has velocity V + Omega x P + Jp zd and body angular
velocity R^T Omega + Wb zd, so the kinetic energy of section j is

    2 T_j = nu^T Lam_j nu + 2 nu^T B_j zd + zd^T M_z,j zd,

- M_z,j: the one-section inertia (`dynamics`), unchanged;
- Lam_j: the 6x6 rigid-body inertia of the deformed section about its base (mass m, first
  moment m cbar, rotational inertia Ic);
- B_j: 6x3, the momentum of the section's own shape motion, [m dcbar/dz; beta_z],
  beta = int (m P x Pdot + R I Wb zd) dxi.

By the symmetry about the section axis each is a handful of scalar coefficients times
rho = (u, v, 0), w = (-v, u, 0) and e3 (see `_section_coupling`):

    cbar = s (F1 rho + F2 e3),
    Ic   = alpha I + beta_ rho rho^T + gamma (rho e3^T + e3 rho^T) + delta e3 e3^T,
    beta = b_w wdot + b_e kappa e3 + b_sig sigma w + b_rho kappa rho,
           sigma = rho . rhodot, kappa = (rho x rhodot)_z, wdot = (-vd, ud, 0),

with F1 = int f1, F2 = int f2, F3 = int f3, F11 = int f1^2, F12 = int f1 f2, F22 = int f2^2,
G = int (f2 f1' - f1 f2') (' = d/dx): exact xi-integrals, power series in x = phi^2 with
rational coefficients (`_MOM`, built like `_series`), so there is no quadrature anywhere.

Equations of motion, by a recursive (Newton–Euler / Hamel) algorithm, O(N) for the forces and
O(N^2) for the inertia (composite-inertia algorithm):

- forward: twist and bias acceleration (zdd = 0) of each base, nu_{j+1} = Ad nu_j + J_E zd_j,
  J_E the body Jacobian of section j's end plate; gravity g_j = R_<j^T g in each base;
- each section's own terms are exactly the one-section model (`dynamics.section_rhs` with
  g_j), and its coupling terms are the Hamel equations of T_j - (1/2) zd^T M_z zd:
  F_nu = d/dt dT/dnu - ad*_nu dT/dnu - (gravity wrench), F_z = d/dt dT/dzd - dT/dz;
- backward: the wrench W_j = F_nu,j + Ad^T W_{j+1} carried by each base, and the generalised
  force J_E^T W_{j+1} it puts on the inner section's coordinates;
- the inertia in z: M_jj = M_z,j + J_E^T Ic_{j+1} J_E, M_kj = J_E,k^T Ad^T...Ad^T U_j (k < j),
  U_j = B_j + Ad^T Ic_{j+1} J_E, Ic the composite rigid inertia of the sections outboard;
- zdd by block Gaussian elimination from the tip inwards (3x3 adjugate solves), then
  qdd_j = A_j^-1 zdd_j.

N = 1 goes through the same path: the coupling terms are then sums of exact zeros, so the
results are bit for bit those of `Arm` (tested with ``np.array_equal``).

Kernels take ``P`` (N, N_PARAMS) float64 (the stacked `Arm.vector` rows; every row must carry
the same gravity, which `MultiSectionArm` checks), stacked arrays of shape (3N,), and scratch
``work`` (N, NWORK) and ``mz`` (3N, 3N) from `workspace`; `forward_dynamics` allocates nothing.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from . import _series
from .dynamics import (_state_terms, coefficients_g, coriolis_matrix as _coriolis_one,
                       hysteresis_rate_into as _hysteresis_one, section_rhs, z_to_q_into)
from .kinematics import _COSB, _SINB, _SQ3, n_terms, shape_scalars, solve3_scalars, z_of_q
from .indices import P_G, P_IXX, P_IZZ, P_K, P_L0, P_M, P_R

__all__ = ["forward_dynamics", "forward_dynamics_alloc", "mass_matrix", "gravity_vector",
           "coriolis_matrix", "velocity_product", "hysteresis_rate", "potential_energy",
           "mass_gravity_into", "coupling_forces_into", "velocity_product_into",
           "hysteresis_rate_into", "workspace",
           "NWORK"]

jit = nb.njit(cache=True, error_model="numpy")
#: helpers inlined at numba-IR level: a njit-to-njit call with array arguments costs tens of
#: nanoseconds here, as much as the helper's arithmetic
jit_inline = nb.njit(cache=True, error_model="numpy", inline="always")
from softarm._jit import hot  # noqa: E402


# --------------------------------------------------------------------------- moment series
#: the moment series (`softarm.model._series.MOM`: F1, F2, F3, F11, F12, F22, G, their
#: x-derivatives, the second x-derivatives of F1, F2)
_MOM = _series.MOM
_DCUTS = _series.DYN_CUTS

#: per-section scratch row length (layout: the _W* offsets below)
NWORK = 91
_WR1, _WP1, _WJE, _WB = 0, 9, 12, 30          # R(1) 3x3, P(1), J_E 6x3, B 6x3 (row-major)
_WLM, _WLH, _WLI = 48, 49, 52                  # section inertia: m, m cbar, Ic 3x3
_WFV, _WFZ, _WZ, _WG, _WF = 61, 67, 70, 73, 76  # F_nu 6, F_z 3, z 3, gravity 3, tip force 3
_WST = 79      # 12: V, Om, aV, aO of the section's base (zdd = 0)


def workspace(n):
    """Scratch arrays (work (n, NWORK), mz (3n, 3n)) for the allocation-free kernels."""
    return np.zeros((n, NWORK)), np.zeros((3 * n, 3 * n))


@hot
def _moments(x):
    """The 16 moment series of `_series._moment_table` at x = phi^2 (Horner, scalars)."""
    n = n_terms(x, _DCUTS)
    k = n - 1
    t = _MOM
    c0, c1, c2, c3 = t[k, 0], t[k, 1], t[k, 2], t[k, 3]
    c4, c5, c6, c7 = t[k, 4], t[k, 5], t[k, 6], t[k, 7]
    c8, c9, c10, c11, c12, c13, c14, c15 = (t[k, 8], t[k, 9], t[k, 10], t[k, 11], t[k, 12],
                                            t[k, 13], t[k, 14], t[k, 15])
    for k in range(n - 2, -1, -1):
        c0 = c0 * x + t[k, 0]
        c1 = c1 * x + t[k, 1]
        c2 = c2 * x + t[k, 2]
        c3 = c3 * x + t[k, 3]
        c4 = c4 * x + t[k, 4]
        c5 = c5 * x + t[k, 5]
        c6 = c6 * x + t[k, 6]
        c7 = c7 * x + t[k, 7]
        c8 = c8 * x + t[k, 8]
        c9 = c9 * x + t[k, 9]
        c10 = c10 * x + t[k, 10]
        c11 = c11 * x + t[k, 11]
        c12 = c12 * x + t[k, 12]
        c13 = c13 * x + t[k, 13]
        c14 = c14 * x + t[k, 14]
        c15 = c15 * x + t[k, 15]
    return c0, c1, c2, c3, c4, c5, c6, c7, c8, c9, c10, c11, c12, c13, c14, c15


@hot
def _cross(a0, a1, a2, b0, b1, b2):
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


# --------------------------------------------------------------------------- one section
@hot
def _section_coupling(p, u, v, s, ud, vd, sd, work, j, gravity, end):
    """Coupling terms of section j, and (if `end`) the motion of the next section's base.

    Reads the base twist V, Om and bias acceleration aV, aO (zdd = 0) of the section, in its
    base frame, from work[j, _WST:_WST + 12] and gravity there from work[j, _WG:_WG + 3].
    Writes into row j: B, the section inertia (m, m cbar, Ic), the coupling forces F_nu (6)
    (with the gravity wrench if `gravity`) and F_z (3, z coordinates); if `end`, also R(1),
    P(1), J_E and the next base's motion (row j + 1, see `_end_plate`).
    """
    m, ixx, izz = p[P_M], p[P_IXX], p[P_IZZ]
    di = izz - ixx
    x = u * u + v * v
    (F1, F2, F3, F11, F12, F22, G, F1x, F2x, F3x, F11x, F12x, F22x, Gx, F1xx,
     F2xx) = _moments(x)
    ms = m * s
    ms2 = ms * s
    sig = u * ud + v * vd
    kap = u * vd - v * ud
    w2 = ud * ud + vd * vd
    xd = 2.0 * sig
    xdd = 2.0 * w2
    # ---- first moment cbar = s (F1 rho + F2 e3), its z-derivatives and time derivatives
    cb0, cb1, cb2 = s * F1 * u, s * F1 * v, s * F2
    dcu0, dcu1, dcu2 = s * (F1 + 2.0 * u * u * F1x), s * 2.0 * u * v * F1x, s * 2.0 * u * F2x
    dcv0, dcv1, dcv2 = s * 2.0 * u * v * F1x, s * (F1 + 2.0 * v * v * F1x), s * 2.0 * v * F2x
    dcs0, dcs1, dcs2 = F1 * u, F1 * v, F2
    cd0 = dcu0 * ud + dcv0 * vd + dcs0 * sd
    cd1 = dcu1 * ud + dcv1 * vd + dcs1 * sd
    cd2 = dcu2 * ud + dcv2 * vd + dcs2 * sd
    # d2/dt2 cbar at zdd = 0: 2 sd gdot + s gddot, g = F1 rho + F2 e3
    gd0, gd1, gd2 = F1 * ud + xd * F1x * u, F1 * vd + xd * F1x * v, xd * F2x
    k1 = xd * xd
    cdd0 = 2.0 * sd * gd0 + s * (2.0 * xd * F1x * ud + k1 * F1xx * u + xdd * F1x * u)
    cdd1 = 2.0 * sd * gd1 + s * (2.0 * xd * F1x * vd + k1 * F1xx * v + xdd * F1x * v)
    cdd2 = 2.0 * sd * gd2 + s * (k1 * F2xx + xdd * F2x)
    # ---- rotational inertia about the base origin: Ic = al I + be rr^T + ga (r e^T + e r^T)
    #      + de e e^T (r = rho, e = e3); the m-terms are m int (|P|^2 I - P P^T), the I-terms
    #      int R diag(Ixx, Ixx, Izz) R^T = Ixx I + (Izz - Ixx) int n n^T, n = R e3
    c2 = 1.0 - 2.0 * x * F1 + x * x * F11          # int cos^2(xi phi)
    cf = F2 - x * F12                               # int cos(xi phi) f2
    al = ms2 * (x * F11 + F22) + ixx
    be = -ms2 * F11 + di * F22
    ga = -ms2 * F12 + di * cf
    de = -ms2 * F22 + di * c2
    al_x = ms2 * (F11 + x * F11x + F22x)
    be_x = -ms2 * F11x + di * F22x
    ga_x = -ms2 * F12x + di * (F2x - F12 - x * F12x)
    de_x = -ms2 * F22x + di * (-2.0 * F1 - 2.0 * x * F1x + 2.0 * x * F11 + x * x * F11x)
    al_s = 2.0 * ms * (x * F11 + F22)
    be_s = -2.0 * ms * F11
    ga_s = -2.0 * ms * F12
    de_s = -2.0 * ms * F22
    # ---- shape momentum beta = B_ang zd (see the module docstring)
    bw = ms2 * F12 + ixx * cf
    bE = ms2 * F11 + ixx * (F22 - F1 + x * F11) - di * (F1 - x * F11)
    bS = 2.0 * ms2 * G + ixx * (F12 + F3)
    bR = -izz * F12
    bw_x = ms2 * F12x + ixx * (F2x - F12 - x * F12x)
    bE_x = ms2 * F11x + ixx * (F22x - F1x + F11 + x * F11x) - di * (F1x - F11 - x * F11x)
    bS_x = 2.0 * ms2 * Gx + ixx * (F12x + F3x)
    bR_x = -izz * F12x
    bw_s = 2.0 * ms * F12
    bE_s = 2.0 * ms * F11
    bS_s = 4.0 * ms * G
    # B columns (6x3, row-major at _WB): linear m dcbar/dz, angular beta of unit zd
    bu0, bu1, bu2 = -u * v * (bS + bR), bw + u * u * bS - v * v * bR, -v * bE
    bv0, bv1, bv2 = -bw - v * v * bS + u * u * bR, u * v * (bS + bR), u * bE
    o = _WB
    work[j, o + 0], work[j, o + 1], work[j, o + 2] = m * dcu0, m * dcv0, m * dcs0
    work[j, o + 3], work[j, o + 4], work[j, o + 5] = m * dcu1, m * dcv1, m * dcs1
    work[j, o + 6], work[j, o + 7], work[j, o + 8] = m * dcu2, m * dcv2, m * dcs2
    work[j, o + 9], work[j, o + 10], work[j, o + 11] = bu0, bv0, 0.0
    work[j, o + 12], work[j, o + 13], work[j, o + 14] = bu1, bv1, 0.0
    work[j, o + 15], work[j, o + 16], work[j, o + 17] = bu2, bv2, 0.0
    # section inertia
    work[j, _WLM] = m
    work[j, _WLH], work[j, _WLH + 1], work[j, _WLH + 2] = m * cb0, m * cb1, m * cb2
    o = _WLI
    work[j, o + 0], work[j, o + 1], work[j, o + 2] = al + be * u * u, be * u * v, ga * u
    work[j, o + 3], work[j, o + 4], work[j, o + 5] = be * u * v, al + be * v * v, ga * v
    work[j, o + 6], work[j, o + 7], work[j, o + 8] = ga * u, ga * v, al + de

    # ---- coupling forces of the section: Hamel equations of nu^T Lam nu / 2 + nu^T B zd
    V0, V1, V2 = work[j, _WST], work[j, _WST + 1], work[j, _WST + 2]
    O0, O1, O2 = work[j, _WST + 3], work[j, _WST + 4], work[j, _WST + 5]
    aV0, aV1, aV2 = work[j, _WST + 6], work[j, _WST + 7], work[j, _WST + 8]
    aO0, aO1, aO2 = work[j, _WST + 9], work[j, _WST + 10], work[j, _WST + 11]
    orho = u * O0 + v * O1
    ordot = ud * O0 + vd * O1
    dal = al_x * xd + al_s * sd
    dbe = be_x * xd + be_s * sd
    dga = ga_x * xd + ga_s * sd
    dde = de_x * xd + de_s * sd
    # Ic Om, d/dt(Ic) Om, Ic aO
    ic0 = al * O0 + be * u * orho + ga * u * O2
    ic1 = al * O1 + be * v * orho + ga * v * O2
    ic2 = al * O2 + ga * orho + de * O2
    dic0 = dal * O0 + dbe * u * orho + be * (ud * orho + u * ordot) + dga * u * O2 + ga * ud * O2
    dic1 = dal * O1 + dbe * v * orho + be * (vd * orho + v * ordot) + dga * v * O2 + ga * vd * O2
    dic2 = dal * O2 + dga * orho + ga * ordot + dde * O2
    arho = u * aO0 + v * aO1
    ia0 = al * aO0 + be * u * arho + ga * u * aO2
    ia1 = al * aO1 + be * v * arho + ga * v * aO2
    ia2 = al * aO2 + ga * arho + de * aO2
    # beta and its time derivative at zdd = 0 (kappa' = 0, sigma' = |rhodot|^2)
    wd0, wd1 = -vd, ud
    wu0, wu1 = -v, u
    be0 = bw * wd0 + bS * sig * wu0 + bR * kap * u
    be1 = bw * wd1 + bS * sig * wu1 + bR * kap * v
    be2 = bE * kap
    dbw = bw_x * xd + bw_s * sd
    dbE = bE_x * xd + bE_s * sd
    dbS = bS_x * xd + bS_s * sd
    dbR = bR_x * xd
    bd0 = dbw * wd0 + (dbS * sig + bS * w2) * wu0 + bS * sig * wd0 + dbR * kap * u + bR * kap * ud
    bd1 = dbw * wd1 + (dbS * sig + bS * w2) * wu1 + bS * sig * wd1 + dbR * kap * v + bR * kap * vd
    bd2 = dbE * kap
    # momentum (p, L) = dT/dnu and its rate
    t0, t1, t2 = _cross(O0, O1, O2, cb0, cb1, cb2)
    p0, p1, p2 = m * (V0 + t0 + cd0), m * (V1 + t1 + cd1), m * (V2 + t2 + cd2)
    t0, t1, t2 = _cross(cb0, cb1, cb2, V0, V1, V2)
    L0, L1, L2 = m * t0 + ic0 + be0, m * t1 + ic1 + be1, m * t2 + ic2 + be2
    t0, t1, t2 = _cross(aO0, aO1, aO2, cb0, cb1, cb2)
    r0, r1, r2 = _cross(O0, O1, O2, cd0, cd1, cd2)
    pd0 = m * (aV0 + t0 + r0 + cdd0)
    pd1 = m * (aV1 + t1 + r1 + cdd1)
    pd2 = m * (aV2 + t2 + r2 + cdd2)
    t0, t1, t2 = _cross(cd0, cd1, cd2, V0, V1, V2)
    r0, r1, r2 = _cross(cb0, cb1, cb2, aV0, aV1, aV2)
    Ld0 = m * (t0 + r0) + dic0 + ia0 + bd0
    Ld1 = m * (t1 + r1) + dic1 + ia1 + bd1
    Ld2 = m * (t2 + r2) + dic2 + ia2 + bd2
    # F_nu = d/dt (p, L) - ad*_nu (p, L) = (pdot + Om x p, Ldot + Om x L + V x p)
    t0, t1, t2 = _cross(O0, O1, O2, p0, p1, p2)
    o = _WFV
    work[j, o], work[j, o + 1], work[j, o + 2] = pd0 + t0, pd1 + t1, pd2 + t2
    t0, t1, t2 = _cross(O0, O1, O2, L0, L1, L2)
    r0, r1, r2 = _cross(V0, V1, V2, p0, p1, p2)
    work[j, o + 3], work[j, o + 4], work[j, o + 5] = Ld0 + t0 + r0, Ld1 + t1 + r1, Ld2 + t2 + r2
    if gravity:
        # gravity wrench (m g, m cbar x g) on the section, in its base frame
        t0, t1, t2 = _cross(cb0, cb1, cb2, work[j, _WG + 0], work[j, _WG + 1], work[j, _WG + 2])
        work[j, o] -= m * work[j, _WG + 0]
        work[j, o + 1] -= m * work[j, _WG + 1]
        work[j, o + 2] -= m * work[j, _WG + 2]
        work[j, o + 3] -= m * t0
        work[j, o + 4] -= m * t1
        work[j, o + 5] -= m * t2
    # F_z,j = (B^T a)_j - m dcbar_j . (V x Om) - Om^T dIc/dz_j Om / 2 + Om . K_j,
    # K_j = sum_k zd_k (dB_j/dz_k - dB_k/dz_j) (angular part; the linear part is a gradient)
    vo0, vo1, vo2 = _cross(V0, V1, V2, O0, O1, O2)
    oo = O0 * O0 + O1 * O1 + O2 * O2
    # column u
    dBu0 = (ud * bS + u * dbS) * wu0 + u * bS * wd0 - (vd * bR + v * dbR) * u - v * bR * ud
    dBu1 = dbw + (ud * bS + u * dbS) * wu1 + u * bS * wd1 - (vd * bR + v * dbR) * v - v * bR * vd
    dBu2 = -(vd * bE + v * dbE)
    kx = 2.0 * u
    cs, cr = kx * bS_x * sig + bS * ud, kx * bR_x * kap + bR * vd
    dub0 = kx * bw_x * wd0 + cs * wu0 + cr * u + bR * kap
    dub1 = kx * bw_x * wd1 + cs * wu1 + bS * sig + cr * v
    dub2 = kx * bE_x * kap + bE * vd
    qu = 0.5 * (kx * al_x * oo + kx * be_x * orho * orho) + be * orho * O0 \
        + kx * ga_x * orho * O2 + ga * O0 * O2 + 0.5 * kx * de_x * O2 * O2
    fzu = (m * (dcu0 * (aV0 - vo0) + dcu1 * (aV1 - vo1) + dcu2 * (aV2 - vo2))
           + bu0 * aO0 + bu1 * aO1 + bu2 * aO2 - qu
           + O0 * (dBu0 - dub0) + O1 * (dBu1 - dub1) + O2 * (dBu2 - dub2))
    # column v
    dBv0 = -dbw + (vd * bS + v * dbS) * wu0 + v * bS * wd0 + (ud * bR + u * dbR) * u + u * bR * ud
    dBv1 = (vd * bS + v * dbS) * wu1 + v * bS * wd1 + (ud * bR + u * dbR) * v + u * bR * vd
    dBv2 = ud * bE + u * dbE
    kx = 2.0 * v
    cs, cr = kx * bS_x * sig + bS * vd, kx * bR_x * kap - bR * ud
    dvb0 = kx * bw_x * wd0 + cs * wu0 - bS * sig + cr * u
    dvb1 = kx * bw_x * wd1 + cs * wu1 + cr * v + bR * kap
    dvb2 = kx * bE_x * kap - bE * ud
    qv = 0.5 * (kx * al_x * oo + kx * be_x * orho * orho) + be * orho * O1 \
        + kx * ga_x * orho * O2 + ga * O1 * O2 + 0.5 * kx * de_x * O2 * O2
    fzv = (m * (dcv0 * (aV0 - vo0) + dcv1 * (aV1 - vo1) + dcv2 * (aV2 - vo2))
           + bv0 * aO0 + bv1 * aO1 + bv2 * aO2 - qv
           + O0 * (dBv0 - dvb0) + O1 * (dBv1 - dvb1) + O2 * (dBv2 - dvb2))
    # column s (B_ang,s = 0; beta depends on s through s^2)
    qs = 0.5 * (al_s * oo + be_s * orho * orho + de_s * O2 * O2) + ga_s * orho * O2
    ks0 = -(bw_s * wd0 + bS_s * sig * wu0)
    ks1 = -(bw_s * wd1 + bS_s * sig * wu1)
    ks2 = -(bE_s * kap)
    fzs = (m * (dcs0 * (aV0 - vo0) + dcs1 * (aV1 - vo1) + dcs2 * (aV2 - vo2))
           - qs + O0 * ks0 + O1 * ks1 + O2 * ks2)
    work[j, _WFZ], work[j, _WFZ + 1], work[j, _WFZ + 2] = fzu, fzv, fzs
    if not end:
        return
    _end_plate(u, v, s, ud, vd, sd, work, j)


@hot
def _end_plate(u, v, s, ud, vd, sd, work, j):
    """End plate of section j: R(1), P(1), body Jacobian J_E into row j; the next base's
    twist and bias acceleration (V, Om, aV, aO) into work[j + 1, _WST:_WST + 12], and gravity
    and tip force rotated into it (rows _WG, _WF)."""
    x = u * u + v * v
    sig = u * ud + v * vd
    kap = u * vd - v * ud
    w2 = ud * ud + vd * vd
    xd = 2.0 * sig
    xdd = 2.0 * w2
    wd0, wd1 = -vd, ud
    wu0, wu1 = -v, u
    V0, V1, V2 = work[j, _WST], work[j, _WST + 1], work[j, _WST + 2]
    O0, O1, O2 = work[j, _WST + 3], work[j, _WST + 4], work[j, _WST + 5]
    aV0, aV1, aV2 = work[j, _WST + 6], work[j, _WST + 7], work[j, _WST + 8]
    aO0, aO1, aO2 = work[j, _WST + 9], work[j, _WST + 10], work[j, _WST + 11]
    S1, S2, S3, S1p, S2p, S3p, S1pp, S2pp = shape_scalars(x)
    r00, r01, r02 = 1.0 - S1 * u * u, -S1 * u * v, S2 * u
    r10, r11, r12 = -S1 * u * v, 1.0 - S1 * v * v, S2 * v
    r20, r21, r22 = -S2 * u, -S2 * v, 1.0 - S1 * x
    o = _WR1
    work[j, o], work[j, o + 1], work[j, o + 2] = r00, r01, r02
    work[j, o + 3], work[j, o + 4], work[j, o + 5] = r10, r11, r12
    work[j, o + 6], work[j, o + 7], work[j, o + 8] = r20, r21, r22
    P0, P1, P2 = s * S1 * u, s * S1 * v, s * S2
    work[j, _WP1], work[j, _WP1 + 1], work[j, _WP1 + 2] = P0, P1, P2
    # tip Jacobian in z (base frame of the section), columns u, v, s
    ju0, ju1, ju2 = s * (S1 + 2.0 * u * u * S1p), s * 2.0 * u * v * S1p, s * 2.0 * u * S2p
    jv0, jv1, jv2 = s * 2.0 * u * v * S1p, s * (S1 + 2.0 * v * v * S1p), s * 2.0 * v * S2p
    js0, js1, js2 = S1 * u, S1 * v, S2
    o = _WJE
    # linear rows R^T Jp
    work[j, o + 0] = r00 * ju0 + r10 * ju1 + r20 * ju2
    work[j, o + 1] = r00 * jv0 + r10 * jv1 + r20 * jv2
    work[j, o + 2] = r00 * js0 + r10 * js1 + r20 * js2
    work[j, o + 3] = r01 * ju0 + r11 * ju1 + r21 * ju2
    work[j, o + 4] = r01 * jv0 + r11 * jv1 + r21 * jv2
    work[j, o + 5] = r01 * js0 + r11 * js1 + r21 * js2
    work[j, o + 6] = r02 * ju0 + r12 * ju1 + r22 * ju2
    work[j, o + 7] = r02 * jv0 + r12 * jv1 + r22 * jv2
    work[j, o + 8] = r02 * js0 + r12 * js1 + r22 * js2
    # angular rows: Wb(1) = S2 wdot + S3 sigma w - S1 kappa e3 per unit zd
    work[j, o + 9], work[j, o + 10], work[j, o + 11] = -S3 * u * v, -S2 - S3 * v * v, 0.0
    work[j, o + 12], work[j, o + 13], work[j, o + 14] = S2 + S3 * u * u, S3 * u * v, 0.0
    work[j, o + 15], work[j, o + 16], work[j, o + 17] = S1 * v, -S1 * u, 0.0
    # relative twist of the end plate (v_r = R^T Pdot, w_r) and its bias rate
    pd0 = ju0 * ud + jv0 * vd + js0 * sd
    pd1 = ju1 * ud + jv1 * vd + js1 * sd
    pd2 = ju2 * ud + jv2 * vd + js2 * sd
    vr0 = r00 * pd0 + r10 * pd1 + r20 * pd2
    vr1 = r01 * pd0 + r11 * pd1 + r21 * pd2
    vr2 = r02 * pd0 + r12 * pd1 + r22 * pd2
    om0 = S2 * wd0 + S3 * sig * wu0
    om1 = S2 * wd1 + S3 * sig * wu1
    om2 = -S1 * kap
    g1d = S1p * xd
    g1dd = S1pp * xd * xd + S1p * xdd
    pb0 = 2.0 * sd * (ud * S1 + u * g1d) + s * (2.0 * ud * g1d + u * g1dd)
    pb1 = 2.0 * sd * (vd * S1 + v * g1d) + s * (2.0 * vd * g1d + v * g1dd)
    pb2 = 2.0 * sd * S2p * xd + s * (S2pp * xd * xd + S2p * xdd)
    c3 = S3p * xd * sig + S3 * w2
    omd0 = S2p * xd * wd0 + c3 * wu0 + S3 * sig * wd0
    omd1 = S2p * xd * wd1 + c3 * wu1 + S3 * sig * wd1
    omd2 = -S1p * xd * kap
    # next base: V' = R^T (V + Om x P + Pdot), Om' = R^T Om + w_r, and their bias rates
    t0, t1, t2 = _cross(O0, O1, O2, P0, P1, P2)
    e0, e1, e2 = V0 + t0, V1 + t1, V2 + t2
    vt0 = r00 * e0 + r10 * e1 + r20 * e2
    vt1 = r01 * e0 + r11 * e1 + r21 * e2
    vt2 = r02 * e0 + r12 * e1 + r22 * e2
    ot0 = r00 * O0 + r10 * O1 + r20 * O2
    ot1 = r01 * O0 + r11 * O1 + r21 * O2
    ot2 = r02 * O0 + r12 * O1 + r22 * O2
    nx = j + 1
    work[nx, _WST], work[nx, _WST + 1], work[nx, _WST + 2] = vt0 + vr0, vt1 + vr1, vt2 + vr2
    work[nx, _WST + 3], work[nx, _WST + 4], work[nx, _WST + 5] = ot0 + om0, ot1 + om1, ot2 + om2
    t0, t1, t2 = _cross(aO0, aO1, aO2, P0, P1, P2)
    e0, e1, e2 = aV0 + t0 + pb0, aV1 + t1 + pb1, aV2 + t2 + pb2
    a0 = r00 * e0 + r10 * e1 + r20 * e2
    a1 = r01 * e0 + r11 * e1 + r21 * e2
    a2 = r02 * e0 + r12 * e1 + r22 * e2
    # - w_r x v_r - w_r x Vt + Omt x v_r
    t0, t1, t2 = _cross(om0, om1, om2, vr0 + vt0, vr1 + vt1, vr2 + vt2)
    r0, r1, r2 = _cross(ot0, ot1, ot2, vr0, vr1, vr2)
    work[nx, _WST + 6] = a0 - t0 + r0
    work[nx, _WST + 7] = a1 - t1 + r1
    work[nx, _WST + 8] = a2 - t2 + r2
    a0 = r00 * aO0 + r10 * aO1 + r20 * aO2
    a1 = r01 * aO0 + r11 * aO1 + r21 * aO2
    a2 = r02 * aO0 + r12 * aO1 + r22 * aO2
    t0, t1, t2 = _cross(om0, om1, om2, ot0, ot1, ot2)
    work[nx, _WST + 9] = a0 + omd0 - t0
    work[nx, _WST + 10] = a1 + omd1 - t1
    work[nx, _WST + 11] = a2 + omd2 - t2
    # gravity and the tip force, rotated into the next base: R(1)^T x
    for b in (_WG, _WF):
        a0, a1, a2 = work[j, b], work[j, b + 1], work[j, b + 2]
        work[j + 1, b] = r00 * a0 + r10 * a1 + r20 * a2
        work[j + 1, b + 1] = r01 * a0 + r11 * a1 + r21 * a2
        work[j + 1, b + 2] = r02 * a0 + r12 * a1 + r22 * a2


@jit_inline
def _zstate(p, q, qd, j, work):
    """z_j and zd_j of section j from the stacked q, qd; z stored in row j."""
    ir = 1.0 / p[P_R]
    o = 3 * j
    u = (q[o + 1] + q[o + 2] - 2.0 * q[o]) * (ir / 3.0)
    v = (q[o + 2] - q[o + 1]) * (ir / _SQ3)
    s = p[P_L0] + (q[o] + q[o + 1] + q[o + 2]) * (1.0 / 3.0)
    ud = (qd[o + 1] + qd[o + 2] - 2.0 * qd[o]) * (ir / 3.0)
    vd = (qd[o + 2] - qd[o + 1]) * (ir / _SQ3)
    sd = (qd[o] + qd[o + 1] + qd[o + 2]) * (1.0 / 3.0)
    work[j, _WZ], work[j, _WZ + 1], work[j, _WZ + 2] = u, v, s
    return u, v, s, ud, vd, sd


@jit_inline
def _forward_pass(P, q, qd, work, gravity, moving):
    """Coupling terms of every section, base to tip, into `work` (see `_section_coupling`),
    with each section's base motion (rows _WST), gravity and tip force in its own base frame
    (rows _WG, _WF; row 0 of _WG, _WF must hold the base-frame values). qd is ignored (taken
    as zero) unless `moving`.

    The tip section's end plate carries nothing further, so only its P(1) is formed, and only
    if a tip force acts; a single section (base fixed) has no coupling terms at all.
    """
    n = P.shape[0]
    for i in range(12):
        work[0, _WST + i] = 0.0
    for j in range(n):
        p = P[j]
        u, v, s, ud, vd, sd = _zstate(p, q, qd, j, work)
        if not moving:
            ud = vd = sd = 0.0
        if j + 1 < n:
            _section_coupling(p, u, v, s, ud, vd, sd, work, j, gravity, True)
        elif n > 1:
            _section_coupling(p, u, v, s, ud, vd, sd, work, j, gravity, False)
            if work[j, _WF] != 0.0 or work[j, _WF + 1] != 0.0 or work[j, _WF + 2] != 0.0:
                S1, S2 = shape_scalars(u * u + v * v)[0:2]
                work[j, _WP1], work[j, _WP1 + 1], work[j, _WP1 + 2] = s * S1 * u, s * S1 * v, s * S2


@jit_inline
def _set_base(P, f_tip, work):
    for i in range(3):
        work[0, _WG + i] = P[0, P_G + i]
        work[0, _WF + i] = f_tip[i]


@jit_inline
def _backward_forces(work, n, tip, out):
    """Backward pass over the wrenches: out[3j:3j+3] = F_z,j + J_E,j^T W_{j+1} (z coordinates).

    W_{j+1} is the wrench that section j's end plate must carry (in that plate's frame). If
    `tip`, the tip force (rows _WF) enters the wrenches (its direct term on the tip section is
    part of `dynamics.section_rhs`). For n = 1 the coupling is zero.
    """
    if n == 1:
        out[0] = out[1] = out[2] = 0.0
        return
    # the tip section: nothing outboard, W_n = F_nu - (f, P(1) x f) if a tip force acts
    j = n - 1
    for k in range(3):
        out[3 * j + k] = work[j, _WFZ + k]
    w0, w1, w2 = work[j, _WFV], work[j, _WFV + 1], work[j, _WFV + 2]
    w3, w4, w5 = work[j, _WFV + 3], work[j, _WFV + 4], work[j, _WFV + 5]
    f0, f1, f2 = work[j, _WF], work[j, _WF + 1], work[j, _WF + 2]
    if tip and (f0 != 0.0 or f1 != 0.0 or f2 != 0.0):
        t0, t1, t2 = _cross(work[j, _WP1], work[j, _WP1 + 1], work[j, _WP1 + 2], f0, f1, f2)
        w0, w1, w2, w3, w4, w5 = w0 - f0, w1 - f1, w2 - f2, w3 - t0, w4 - t1, w5 - t2
    for j in range(n - 2, -1, -1):
        e = _WJE
        for k in range(3):
            out[3 * j + k] = work[j, _WFZ + k] + (
                work[j, e + k] * w0 + work[j, e + 3 + k] * w1 + work[j, e + 6 + k] * w2
                + work[j, e + 9 + k] * w3 + work[j, e + 12 + k] * w4 + work[j, e + 15 + k] * w5)
        # W_j = F_nu,j + Ad^T W_{j+1}, Ad^T (f, n) = (R f, P x R f + R n)
        w0, w1, w2, w3, w4, w5 = _ad_t(work, j, w0, w1, w2, w3, w4, w5)
        w0 += work[j, _WFV]
        w1 += work[j, _WFV + 1]
        w2 += work[j, _WFV + 2]
        w3 += work[j, _WFV + 3]
        w4 += work[j, _WFV + 4]
        w5 += work[j, _WFV + 5]


@jit_inline
def _ad_t(work, j, w0, w1, w2, w3, w4, w5):
    """Ad^T (f, n) = (R f, P x R f + R n): a wrench at section j's end plate (in its frame)
    as a wrench at the section's base, R = R(1), P = P(1) of section j."""
    r = _WR1
    f0 = work[j, r] * w0 + work[j, r + 1] * w1 + work[j, r + 2] * w2
    f1 = work[j, r + 3] * w0 + work[j, r + 4] * w1 + work[j, r + 5] * w2
    f2 = work[j, r + 6] * w0 + work[j, r + 7] * w1 + work[j, r + 8] * w2
    n0 = work[j, r] * w3 + work[j, r + 1] * w4 + work[j, r + 2] * w5
    n1 = work[j, r + 3] * w3 + work[j, r + 4] * w4 + work[j, r + 5] * w5
    n2 = work[j, r + 6] * w3 + work[j, r + 7] * w4 + work[j, r + 8] * w5
    t0, t1, t2 = _cross(work[j, _WP1], work[j, _WP1 + 1], work[j, _WP1 + 2], f0, f1, f2)
    return f0, f1, f2, n0 + t0, n1 + t1, n2 + t2


@jit_inline
def _carry_inwards(work, j, c, u0, u1, u2, u3, u4, u5, mz):
    """M[k-block, 3j + c] = J_E,k^T F for k < j, carrying the wrench F = (u0..u5) from the
    base of section j inwards (F <- Ad_k^T F); the symmetric entries too."""
    e = _WJE
    for k in range(j - 1, -1, -1):
        for i in range(3):
            val = (work[k, e + i] * u0 + work[k, e + 3 + i] * u1 + work[k, e + 6 + i] * u2
                   + work[k, e + 9 + i] * u3 + work[k, e + 12 + i] * u4
                   + work[k, e + 15 + i] * u5)
            mz[3 * k + i, 3 * j + c] = val
            mz[3 * j + c, 3 * k + i] = val
        if k > 0:
            u0, u1, u2, u3, u4, u5 = _ad_t(work, k, u0, u1, u2, u3, u4, u5)


@hot
def _coupling_inertia(work, n, mz):
    """Add the coupling blocks to the z-space inertia mz (3n, 3n) (composite-inertia
    algorithm, O(n^2))."""
    if n == 1:
        return
    # the tip section: nothing outboard, U = B; the composite inertia is its own
    j = n - 1
    b = _WB
    for c in range(3):
        _carry_inwards(work, j, c, work[j, b + c], work[j, b + 3 + c], work[j, b + 6 + c],
                       work[j, b + 9 + c], work[j, b + 12 + c], work[j, b + 15 + c], mz)
    cm = work[j, _WLM]
    h0, h1, h2 = work[j, _WLH], work[j, _WLH + 1], work[j, _WLH + 2]
    li = _WLI
    i00, i01, i02 = work[j, li], work[j, li + 1], work[j, li + 2]
    i11, i12, i22 = work[j, li + 4], work[j, li + 5], work[j, li + 8]
    e = _WJE
    for j in range(n - 2, -1, -1):
        for c in range(3):
            # X = Ic_{j+1} J_E[:, c]: (m v + o x h, h x v + I o)
            v0, v1, v2 = work[j, e + c], work[j, e + 3 + c], work[j, e + 6 + c]
            o0, o1, o2 = work[j, e + 9 + c], work[j, e + 12 + c], work[j, e + 15 + c]
            t0, t1, t2 = _cross(o0, o1, o2, h0, h1, h2)
            x0, x1, x2 = cm * v0 + t0, cm * v1 + t1, cm * v2 + t2
            t0, t1, t2 = _cross(h0, h1, h2, v0, v1, v2)
            x3 = t0 + i00 * o0 + i01 * o1 + i02 * o2
            x4 = t1 + i01 * o0 + i11 * o1 + i12 * o2
            x5 = t2 + i02 * o0 + i12 * o1 + i22 * o2
            for k in range(c, 3):
                val = (work[j, e + k] * x0 + work[j, e + 3 + k] * x1 + work[j, e + 6 + k] * x2
                       + work[j, e + 9 + k] * x3 + work[j, e + 12 + k] * x4
                       + work[j, e + 15 + k] * x5)
                mz[3 * j + k, 3 * j + c] += val
                if k != c:
                    mz[3 * j + c, 3 * j + k] += val
            if j > 0:
                # U_j[:, c] = B_j[:, c] + Ad^T X[:, c], carried inwards
                y0, y1, y2, y3, y4, y5 = _ad_t(work, j, x0, x1, x2, x3, x4, x5)
                _carry_inwards(work, j, c, work[j, b + c] + y0, work[j, b + 3 + c] + y1,
                               work[j, b + 6 + c] + y2, work[j, b + 9 + c] + y3,
                               work[j, b + 12 + c] + y4, work[j, b + 15 + c] + y5, mz)
        if j == 0:
            break
        # composite inertia of sections j..n-1 about section j's base: its own plus
        # R Ic R^T + m (|P|^2 I - P P^T) + 2 (P . hr) I - P hr^T - hr P^T, hr = R h
        r = _WR1
        r00, r01, r02 = work[j, r], work[j, r + 1], work[j, r + 2]
        r10, r11, r12 = work[j, r + 3], work[j, r + 4], work[j, r + 5]
        r20, r21, r22 = work[j, r + 6], work[j, r + 7], work[j, r + 8]
        p0, p1, p2 = work[j, _WP1], work[j, _WP1 + 1], work[j, _WP1 + 2]
        hr0 = r00 * h0 + r01 * h1 + r02 * h2
        hr1 = r10 * h0 + r11 * h1 + r12 * h2
        hr2 = r20 * h0 + r21 * h1 + r22 * h2
        d = cm * (p0 * p0 + p1 * p1 + p2 * p2) + 2.0 * (p0 * hr0 + p1 * hr1 + p2 * hr2)
        # A = R Ic (rows), then A R^T
        a00 = r00 * i00 + r01 * i01 + r02 * i02
        a01 = r00 * i01 + r01 * i11 + r02 * i12
        a02 = r00 * i02 + r01 * i12 + r02 * i22
        a10 = r10 * i00 + r11 * i01 + r12 * i02
        a11 = r10 * i01 + r11 * i11 + r12 * i12
        a12 = r10 * i02 + r11 * i12 + r12 * i22
        a20 = r20 * i00 + r21 * i01 + r22 * i02
        a21 = r20 * i01 + r21 * i11 + r22 * i12
        a22 = r20 * i02 + r21 * i12 + r22 * i22
        n00 = a00 * r00 + a01 * r01 + a02 * r02 - cm * p0 * p0 - 2.0 * p0 * hr0 + d
        n01 = a00 * r10 + a01 * r11 + a02 * r12 - cm * p0 * p1 - p0 * hr1 - hr0 * p1
        n02 = a00 * r20 + a01 * r21 + a02 * r22 - cm * p0 * p2 - p0 * hr2 - hr0 * p2
        n11 = a10 * r10 + a11 * r11 + a12 * r12 - cm * p1 * p1 - 2.0 * p1 * hr1 + d
        n12 = a10 * r20 + a11 * r21 + a12 * r22 - cm * p1 * p2 - p1 * hr2 - hr1 * p2
        n22 = a20 * r20 + a21 * r21 + a22 * r22 - cm * p2 * p2 - 2.0 * p2 * hr2 + d
        i00, i01, i02 = n00 + work[j, li], n01 + work[j, li + 1], n02 + work[j, li + 2]
        i11, i12, i22 = n11 + work[j, li + 4], n12 + work[j, li + 5], n22 + work[j, li + 8]
        h0 = work[j, _WLH] + cm * p0 + hr0
        h1 = work[j, _WLH + 1] + cm * p1 + hr1
        h2 = work[j, _WLH + 2] + cm * p2 + hr2
        cm = cm + work[j, _WLM]


@jit_inline
def _solve_blocks(n, mz, rhs, out):
    """Solve mz out = rhs (3n) by block Gaussian elimination from the tip inwards, with 3x3
    adjugate solves; mz and rhs are overwritten. For n = 1 this is one `solve3_scalars`."""
    for j in range(n - 1, 0, -1):
        o = 3 * j
        a00, a01, a02 = mz[o, o], mz[o, o + 1], mz[o, o + 2]
        a10, a11, a12 = mz[o + 1, o], mz[o + 1, o + 1], mz[o + 1, o + 2]
        a20, a21, a22 = mz[o + 2, o], mz[o + 2, o + 1], mz[o + 2, o + 2]
        # Y = M_jj^-1 [M_j,<j | rhs_j], stored in place of row block j
        for c in range(o):
            mz[o, c], mz[o + 1, c], mz[o + 2, c] = solve3_scalars(
                a00, a01, a02, a10, a11, a12, a20, a21, a22, mz[o, c], mz[o + 1, c], mz[o + 2, c])
        rhs[o], rhs[o + 1], rhs[o + 2] = solve3_scalars(
            a00, a01, a02, a10, a11, a12, a20, a21, a22, rhs[o], rhs[o + 1], rhs[o + 2])
        for k in range(o):
            m0, m1, m2 = mz[k, o], mz[k, o + 1], mz[k, o + 2]
            for c in range(o):
                mz[k, c] -= m0 * mz[o, c] + m1 * mz[o + 1, c] + m2 * mz[o + 2, c]
            rhs[k] -= m0 * rhs[o] + m1 * rhs[o + 1] + m2 * rhs[o + 2]
    out[0], out[1], out[2] = solve3_scalars(mz[0, 0], mz[0, 1], mz[0, 2], mz[1, 0], mz[1, 1],
                                            mz[1, 2], mz[2, 0], mz[2, 1], mz[2, 2],
                                            rhs[0], rhs[1], rhs[2])
    for j in range(1, n):
        o = 3 * j
        for i in range(3):
            acc = rhs[o + i]
            for c in range(o):
                acc -= mz[o + i, c] * out[c]
            out[o + i] = acc


# --------------------------------------------------------------------------- public kernels
@jit_inline
def _self_blocks(P, q, qd, tau, h, work, mz, rhs, forces):
    """Each section's own (one-section) terms: the diagonal blocks of mz (the rest zeroed)
    and, if `forces`, rhs[3j:3j+3] = (one-section right-hand side) - rhs[3j:3j+3]."""
    n = P.shape[0]
    for i in range(3 * n):
        for k in range(3 * n):
            mz[i, k] = 0.0
    for j in range(n):
        o = 3 * j
        _, _, _, fu, fv, fs, m00, m01, m02, m11, m12, m22 = section_rhs(
            P[j], q, qd, tau, h, o, (work[j, _WF], work[j, _WF + 1], work[j, _WF + 2]),
            (work[j, _WG], work[j, _WG + 1], work[j, _WG + 2]), forces and j == n - 1)
        if forces:
            rhs[o] = fu - rhs[o]
            rhs[o + 1] = fv - rhs[o + 1]
            rhs[o + 2] = fs - rhs[o + 2]
        mz[o, o], mz[o, o + 1], mz[o, o + 2] = m00, m01, m02
        mz[o + 1, o], mz[o + 1, o + 1], mz[o + 1, o + 2] = m01, m11, m12
        mz[o + 2, o], mz[o + 2, o + 1], mz[o + 2, o + 2] = m02, m12, m22


@hot
def forward_dynamics(P, q, qd, tau, h, f_tip, qdd, work, mz):
    """qdd (3N,) [m/s^2] of ``M qdd + C qd + D qd + K q + G + H = J^T f_tip + tau``.

    Parameters
    ----------
    P : (N, N_PARAMS) float
        Stacked `Arm.vector` rows, base section first (one gravity for all).
    q, qd, tau, h : (3N,) float
        Elongations [m], rates [m/s], actuator forces [N], Bouc–Wen forces [N].
    f_tip : (3,) float
        External force at the tip of the last section, base frame [N].
    qdd : (3N,) float
        Output.
    work, mz : float arrays
        Scratch from `workspace`: (N, NWORK) and (3N, 3N). Nothing is allocated.
    """
    n = P.shape[0]
    _set_base(P, f_tip, work)
    _forward_pass(P, q, qd, work, True, True)
    # coupling forces (with the tip force's wrench) into qdd, then rhs = own terms - them
    _backward_forces(work, n, True, qdd)
    _self_blocks(P, q, qd, tau, h, work, mz, qdd, True)
    _coupling_inertia(work, n, mz)
    _solve_blocks(n, mz, qdd, qdd)
    for j in range(n):
        r = P[j, P_R]
        o = 3 * j
        uu, vv, ss = qdd[o], qdd[o + 1], qdd[o + 2]
        for i in range(3):
            qdd[o + i] = ss - r * (uu * _COSB[i] + vv * _SINB[i])


def forward_dynamics_alloc(P, q, qd, tau, h, f_tip):
    """Allocating form of `forward_dynamics` (plain Python around the kernel); qdd (3N,)."""
    work, mz = workspace(P.shape[0])
    qdd = np.empty(3 * P.shape[0])
    forward_dynamics(P, q, qd, tau, h, f_tip, qdd, work, mz)
    return qdd


@hot
def _z_to_q_force(p, fu, fv, fs, out, o):
    """out[o:o+3] = A^T (fu, fv, fs) (generalised forces pull back by A^T)."""
    ir = 1.0 / p[P_R]
    ku, kv = ir / 3.0, ir / _SQ3
    out[o] = -2.0 * ku * fu + fs / 3.0
    out[o + 1] = ku * fu - kv * fv + fs / 3.0
    out[o + 2] = ku * fu + kv * fv + fs / 3.0


@hot
def mass_gravity_into(P, q, work, mz, mq, gq):
    """M(q) (3N, 3N) [kg] and G(q) (3N,) [N] into mq, gq; scratch work, mz from `workspace`.

    Allocation-free (the controllers' model terms). Diagonal blocks go through
    `dynamics.z_to_q_into`, so N = 1 reproduces `Arm.mass_matrix` bit for bit.
    """
    n = P.shape[0]
    for i in range(3):
        work[0, _WG + i] = P[0, P_G + i]
        work[0, _WF + i] = 0.0
    _forward_pass(P, q, q, work, True, False)
    _backward_forces(work, n, False, gq)      # coupling gravity, z coordinates
    _self_blocks(P, q, q, q, q, work, mz, gq, False)
    _coupling_inertia(work, n, mz)
    for j in range(n):
        p = P[j]
        o = 3 * j
        u, v, s = work[j, _WZ], work[j, _WZ + 1], work[j, _WZ + 2]
        gx, gy, gz = work[j, _WG], work[j, _WG + 1], work[j, _WG + 2]
        gu, gv, gs = _self_gravity(p, u, v, s, gx, gy, gz)
        z_to_q_into(p, (mz[o, o], mz[o, o + 1], mz[o, o + 2], mz[o + 1, o + 1], mz[o + 1, o + 2],
                        mz[o + 2, o + 2]), (gu + gq[o], gv + gq[o + 1], gs + gq[o + 2]), mq, gq, o)
    for k in range(n):
        ok = 3 * k
        irk = 1.0 / P[k, P_R]
        for j in range(n):
            if j == k:
                continue
            oj = 3 * j
            irj = 1.0 / P[j, P_R]
            for a in range(3):
                # column a of A_k: (du/dq_a, dv/dq_a, 1/3)
                ka0 = (-2.0 if a == 0 else 1.0) * irk / 3.0
                ka1 = (0.0 if a == 0 else (-1.0 if a == 1 else 1.0)) * irk / _SQ3
                for b in range(3):
                    kb0 = (-2.0 if b == 0 else 1.0) * irj / 3.0
                    kb1 = (0.0 if b == 0 else (-1.0 if b == 1 else 1.0)) * irj / _SQ3
                    acc = 0.0
                    for c in range(3):
                        ac = ka0 if c == 0 else (ka1 if c == 1 else 1.0 / 3.0)
                        for d in range(3):
                            bd = kb0 if d == 0 else (kb1 if d == 1 else 1.0 / 3.0)
                            acc += ac * mz[ok + c, oj + d] * bd
                    mq[ok + a, oj + b] = acc


@hot
def _self_gravity(p, u, v, s, gx, gy, gz):
    from_coeffs = coefficients_g(p, u, v, s, gx, gy, gz)
    return from_coeffs[11], from_coeffs[12], from_coeffs[13]


# The allocating conveniences below are plain Python around the allocation-free kernels: each
# extra compiled entry point would re-optimise the whole inlined recursion (tens of seconds of
# cold compilation apiece) for functions that are not on any hot path.
def _mass_gravity(P, q):
    """(M(q) (3N, 3N) [kg], G(q) (3N,) [N]): one pass of `mass_gravity_into` gives both."""
    n = P.shape[0]
    work, mz = workspace(n)
    mq, gq = np.empty((3 * n, 3 * n)), np.empty(3 * n)
    mass_gravity_into(P, q, work, mz, mq, gq)
    return mq, gq


def mass_matrix(P, q):
    """M(q) (3N, 3N) [kg]."""
    return _mass_gravity(P, q)[0]


def gravity_vector(P, q):
    """G(q) = dV/dq (3N,) [N]."""
    return _mass_gravity(P, q)[1]


@hot
def coupling_forces_into(P, q, qd, work, out):
    """The coupling part of C(q, qd) qd (3N,) [N]: what the sections' motion relative to each
    other adds to their one-section velocity products (no gravity, in q coordinates)."""
    n = P.shape[0]
    for i in range(3):
        work[0, _WG + i] = 0.0
        work[0, _WF + i] = 0.0
    _forward_pass(P, q, qd, work, False, True)
    _backward_forces(work, n, False, out)
    for j in range(n):
        o = 3 * j
        _z_to_q_force(P[j], out[o], out[o + 1], out[o + 2], out, o)


@hot
def velocity_product_into(P, q, qd, work, out):
    """C(q, qd) qd (3N,) [N] into out; allocation-free (scratch work from `workspace`).

    Each section's one-section closed form (as `dynamics.velocity_product_into`) plus the
    coupling (`coupling_forces_into`); N = 1 is bit for bit the one-section result. C(q, qd) v
    for another vector v (the AP law's C v) is (c(qd + v) - c(qd - v)) / 4, c = this.
    """
    coupling_forces_into(P, q, qd, work, out)
    for j in range(P.shape[0]):
        p = P[j]
        o = 3 * j
        hu, hv, hs = _state_terms(p, q, qd, o, 0.0, 0.0, 0.0)[10:13]
        ir = 1.0 / p[P_R]
        ku, kv = ir / 3.0, ir / _SQ3
        out[o] = (-2.0 * ku * hu + hs / 3.0) + out[o]
        out[o + 1] = (ku * hu - kv * hv + hs / 3.0) + out[o + 1]
        out[o + 2] = (ku * hu + kv * hv + hs / 3.0) + out[o + 2]


def velocity_product(P, q, qd):
    """C(q, qd) qd (3N,) [N] (Coriolis and centrifugal forces)."""
    work, _ = workspace(P.shape[0])
    out = np.empty(3 * P.shape[0])
    velocity_product_into(P, q, qd, work, out)
    return out


def coriolis_matrix(P, q, qd):
    """Full Christoffel matrix C(q, qd) (3N, 3N) [kg/s] (paper Eq. 8 with 3N coordinates).

    Diagonal blocks: each section's one-section Christoffel matrix (`dynamics.coriolis_matrix`,
    so N = 1 is bit for bit `Arm.coriolis_matrix`). Coupling: the Christoffel symbols are
    symmetric in their velocity indices and c(qd) = C_c(q, qd) qd is quadratic, so by
    polarisation C_c[:, k] = (c(qd + t e_k) - c(qd - t e_k)) / (4 t) exactly for any t > 0
    (t = |qd|; rounding only, no truncation).
    """
    n = P.shape[0]
    m = 3 * n
    out = np.zeros((m, m))
    for j in range(n):
        o = 3 * j
        out[o:o + 3, o:o + 3] = _coriolis_one(P[j], np.ascontiguousarray(q[o:o + 3]),
                                              np.ascontiguousarray(qd[o:o + 3]))
    t = float(np.sqrt(qd @ qd))
    if n == 1 or t == 0.0:
        return out
    work, _ = workspace(n)
    cp, cm = np.empty(m), np.empty(m)
    x = np.array(qd, dtype=np.float64)
    for k in range(m):
        x[k] = qd[k] + t
        coupling_forces_into(P, q, x, work, cp)
        x[k] = qd[k] - t
        coupling_forces_into(P, q, x, work, cm)
        x[k] = qd[k]
        out[:, k] += (cp - cm) / (4.0 * t)
    return out


@hot
def hysteresis_rate_into(P, qd, h, out):
    """Bouc–Wen hdot (3N,) [N/s] into out, each section with its own alpha_h, beta_h, gamma_h
    (`dynamics.hysteresis_rate_into` per section)."""
    for j in range(P.shape[0]):
        o = 3 * j
        _hysteresis_one(P[j], qd[o:o + 3], h[o:o + 3], out[o:o + 3])


def hysteresis_rate(P, qd, h):
    """Bouc–Wen hdot (3N,) [N/s]."""
    out = np.empty(3 * P.shape[0])
    hysteresis_rate_into(P, qd, h, out)
    return out


@jit
def potential_energy(P, q):
    """Gravitational plus elastic potential energy V(q) [J]:
    V = sum_j (-m_j g . (P_<j + R_<j cbar_j) + sum_i k_i q_i^2 / 2)."""
    n = P.shape[0]
    g0, g1, g2 = P[0, P_G], P[0, P_G + 1], P[0, P_G + 2]
    gp = 0.0           # g . P_<j
    out = 0.0
    z = np.empty(3)
    for j in range(n):
        p = P[j]
        z_of_q(p, q[3 * j:3 * j + 3], z)
        u, v, s = z[0], z[1], z[2]
        x = u * u + v * v
        mom = _moments(x)
        F1, F2 = mom[0], mom[1]
        out -= p[P_M] * (gp + s * (F1 * (g0 * u + g1 * v) + F2 * g2))
        for i in range(3):
            out += 0.5 * p[P_K + i] * q[3 * j + i] * q[3 * j + i]
        S1, S2 = shape_scalars(x)[0:2]
        gp += s * (S1 * (g0 * u + g1 * v) + S2 * g2)
        # g <- R(1)^T g
        r00, r01, r02 = 1.0 - S1 * u * u, -S1 * u * v, S2 * u
        r10, r11, r12 = -S1 * u * v, 1.0 - S1 * v * v, S2 * v
        r20, r21, r22 = -S2 * u, -S2 * v, 1.0 - S1 * x
        g0, g1, g2 = (r00 * g0 + r10 * g1 + r20 * g2, r01 * g0 + r11 * g1 + r21 * g2,
                      r02 * g0 + r12 * g1 + r22 * g2)
    return out
