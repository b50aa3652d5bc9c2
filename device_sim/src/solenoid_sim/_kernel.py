"""Numba kernel of the plant: one call advances a whole block of ADC ticks.

:mod:`solenoid_sim.plant` packs the profile into a float64 parameter vector (indices ``P_*``) and
keeps the integrator state in a small float64 vector (``S_*``); :func:`run_block` then steps the
DAC, output filter, amplifier, coil, mover, coil temperature and ADCs. The continuous dynamics are
in :func:`_derivs`, shared by the block integrator and by :func:`plant_rhs`, which Python (the
reference test, via ``scipy.integrate.solve_ivp``) calls with the same equations.

Continuous state ``y = (Psi_a, Psi_b, x, v, T)``::

    L(x)    = L_leak - s*x + L_m*g_c*(w + x) / (g_c*w + (g_c + w)*x)
    lam_a   = Psi_a / ((1 - beta)*L),  i   = lam_a*(1 + lam_a^2/I_s^2)    (terminal current)
    lam_b   = Psi_b / (beta*L),        i_b = lam_b*(1 + lam_b^2/I_s^2)    (eddy magnetising current)
    dPsi_b/dt = R_e*(i - i_b)
    dPsi_a/dt = v_coil - R(T)*i - R_e*(i - i_b)         (so v = R*i + d(Psi_a + Psi_b)/dt)
    F_mag   = -alpha*dL/dx*[(1-beta)*e(lam_a) + beta*e(lam_b)],  e(l) = l^2/2 + 3*l^4/(4*I_s^2)
    m_tot*dv/dt = k*(x0 - x) - F_mag - F_ext - c*v - F_c*sgn,     dx/dt = v
    C_th*dT/dt  = R(T)*i^2 - (T - T_amb)/R_th,    R(T) = R_ref*(1 + tc*(T - T_ref))

``e(lam)*L`` is the coenergy density of the cubic magnetisation curve, so ``F_mag = -alpha*dW'/dx``
at constant current, which is ``(alpha/2)*|dL/dx|*i^2`` at small current (paper Eq. 2). Saturation
off sets ``1/I_s^2 = 0``; eddy currents off sets ``beta = 0`` (``Psi_b`` stays 0). Because the
state is the flux linkage, ``L*di/dt`` and the motional term ``(dL/dx)*v*i`` are both implied.

Integration scheme. The coil voltage enters ``dPsi_a/dt`` additively, so over a step from ``t0``
``Psi_a(t) = phi(t) + W(t)`` with ``W(t) = int_t0^t v_coil``; ``W`` comes from the exact solution
of the output filter (matrix exponential of the filter augmented with its integral, the DAC input
being constant or linear within a DAC period), and classical RK4 integrates the smooth remainder
``phi' = dPsi_a/dt - v_coil`` together with ``Psi_b, x, v, T``. The step is one DAC period (20 µs)
divided by ``P_NSUB``; samples inside a step come from RK4's continuous extension (third order).
Steps that would cross an end stop are redone tick by tick (5 µs), the impact then resolved by
interpolation. If the amplifier clips within a step, ``W`` is the trapezoidal integral of the
clipped voltage at half-tick spacing. The mover's mode (free, stuck by static friction, held on a
stop, prescribed) is decided at the start of every step.
"""

from __future__ import annotations

import numpy as np
from numba import int64, njit, uint64

# error_model='numpy': no zero-division checks in the hot loop (inputs are validated in Python);
# fastmath lets LLVM contract a*b + c into FMAs and reassociate.
_JIT = dict(cache=True, error_model="numpy", fastmath=True)

# ---------------------------------------------------------------- parameter vector layout
P_M = 0  # mover mass (kg)
P_K = 1  # spring (N/m)
P_X0 = 2  # rest gap (m)
P_C = 3  # viscous damping (N s/m), 0 when off
P_FC = 4  # Coulomb friction (N), 0 when off
P_FS = 5  # static friction (N)
P_COULOMB = 6  # 1.0: Coulomb/static friction on
P_REST = 7  # restitution at the end stops
P_XMIN = 8
P_XMAX = 9
P_VREST = 10  # rebound speed below which the mover rests on a stop (m/s)
P_ALPHA = 11
P_LLEAK = 12
P_LM = 13
P_GC = 14
P_W = 15
P_S = 16
P_ISINV2 = 17  # 1/I_s^2, 0 when saturation is off
P_BETA = 18  # eddy fraction, 0 when off
P_RE = 19
P_INV_1MB = 20  # 1/(1 - beta)
P_INV_B = 21  # 1/beta (0 when beta = 0)
P_RREF = 22
P_TREF = 23
P_TC = 24
P_TAMB = 25
P_INV_RTH = 26  # 1/R_th
P_INV_CTH = 27  # 1/C_th
P_HEAT = 28  # 1.0: self-heating on
P_H = 29  # ADC tick (s)
P_NSUB = 30  # integration steps per DAC period (divides P_OVS)
P_OVS = 31  # ADC ticks per DAC update
P_VLSB = 32
P_ILSB = 33
P_ADC_OFF = 34  # offset code (2048)
P_ADC_MAX = 35  # largest code (4095)
P_QUANT = 36  # 1.0: the reported ADC reading is the quantised code
P_NOISE = 37  # ADC noise RMS in LSB (0 when off)
P_DAC_LSB = 38
P_DAC_CMIN = 39  # DAC code range relative to mid code (-2048, 2047)
P_DAC_CMAX = 40
P_STAIR = 41  # 1.0: 12-bit ZOH DAC; 0.0: unquantised, first-order hold delayed by one DAC period
P_LPF = 42  # 1.0: output low-pass filter on
P_SUPPLY = 43  # 1.0: amplifier clips at +-P_VLIM
P_VLIM = 44
P_DAC_T = 45  # DAC period (s)
P_LPF_HALF = 46  # 15 entries over h/2: Phi (3x3 row-major, the filter augmented with its
# integral), G0 (3, constant input), G1 (3, unit-slope ramp input)
P_LPF_TICK = 61  # the same 15 entries over one tick h
N_LPF = 15
N_PARAMS = 76

# ---------------------------------------------------------------- state vector layout
S_PSI_A = 0  # flux linkage of the main part (Wb)
S_PSI_B = 1  # flux linkage of the eddy-linked part (Wb)
S_X = 2  # gap (m)
S_V = 3  # velocity (m/s)
S_T = 4  # coil temperature (degC)
S_LPF_Y = 5  # output filter output (V)
S_LPF_D = 6  # its time derivative (V/s)
S_DAC_PREV = 7  # DAC output of the previous update (V)
S_DAC_CUR = 8  # DAC output of the current update (V)
N_STATE = 9

# ---------------------------------------------------------------- truth rows written per tick
R_POS, R_VEL, R_FEXT, R_FMAG, R_CUR, R_VOLT, R_IND, R_TEMP, R_RES, R_FFRIC, R_PSI, R_ACC, R_VADC, R_IADC = range(14)
N_ROWS = 14
#: Names of rows 0 .. len - 1 (the ground truth); rows R_VADC, R_IADC hold the ADC readings.
TRUTH_ROWS = (
    "position_m",
    "velocity_m_s",
    "force_ext_n",
    "force_mag_n",
    "current_a",
    "voltage_v",
    "inductance_h",
    "temperature_c",
    "resistance_ohm",
    "force_friction_n",
    "flux_linkage_wb",
    "acceleration_m_s2",
)

# ---------------------------------------------------------------- counters
C_SUPPLY, C_SAT_V, C_SAT_I, C_IMPACT, C_BAD_INPUT = range(5)
#: The block's code extremes and current-code sum, which the firmware checks every block (fault
#: thresholds, the current loop's mean): here in the pass that makes the codes, rather than five
#: numpy reductions per block. Set by :func:`_adc_pass`, not incremented.
C_VMAX, C_IMAX, C_VMIN, C_IMIN, C_ISUM = range(5, 10)
N_COUNTERS = 10

# ---------------------------------------------------------------- inputs of plant_rhs
U_VCOIL, U_FEXT, U_MADD, U_FRIC_SIGN, U_HOLD, U_CONTACT, U_KE, U_DE, U_XE = range(9)
N_INPUTS = 9


@njit(inline="always", **_JIT)
def _em(psi_a, psi_b, x, temp, p):
    """Electromagnetics at one instant: (L, dL/dx, i, i_b, R(T), F_mag, lam_a^2).

    ``L = N/D`` with ``D = g_c*w + (g_c + w)*x`` and ``N = (L_leak - s*x)*D + L_m*g_c*(w + x)``;
    one division ``r = 1/(N*D)`` gives both ``1/D = N*r`` and ``1/L = D^2*r``.
    """
    gc = p[P_GC]
    w = p[P_W]
    den = gc * w + (gc + w) * x
    lm_gc = p[P_LM] * gc
    num = (p[P_LLEAK] - p[P_S] * x) * den + lm_gc * (w + x)
    r = 1.0 / (num * den)
    inv_d = num * r
    ind = num * inv_d
    inv_l = den * den * r
    dind = -p[P_S] - lm_gc * w * w * inv_d * inv_d
    isat = p[P_ISINV2]
    beta = p[P_BETA]
    lam_a = psi_a * inv_l * p[P_INV_1MB]
    la2 = lam_a * lam_a
    cur = lam_a + lam_a * la2 * isat
    energy = (1.0 - beta) * la2 * (0.5 + 0.75 * la2 * isat)
    if beta > 0.0:
        lam_b = psi_b * inv_l * p[P_INV_B]
        lb2 = lam_b * lam_b
        cur_b = lam_b + lam_b * lb2 * isat
        energy += beta * lb2 * (0.5 + 0.75 * lb2 * isat)
    else:
        cur_b = cur
    fmag = -p[P_ALPHA] * dind * energy
    res = p[P_RREF] * (1.0 + p[P_TC] * (temp - p[P_TREF]))
    return ind, dind, cur, cur_b, res, fmag, la2


@njit(inline="always", **_JIT)
def _contact_force(x, v, c_on, ke, de, xe):
    """Contribution of the spring-damper object to F_ext (+ toward x = 0); unilateral.

    ``c_on > 0``: an object below the mover, ``F = -max(0, K_e*(x_e - x) - D_e*v)`` for
    ``x < x_e`` (paper Eq. 24, made unilateral: it only ever pushes the mover up).
    ``c_on < 0``: a stop above the mover, ``F = +max(0, K_e*(x - x_e) + D_e*v)`` for ``x > x_e``
    (it only ever pushes the mover down). ``c_on = 0``: no object.
    """
    if c_on > 0.0 and x < xe:
        f = ke * (xe - x) - de * v
        if f > 0.0:
            return -f
    elif c_on < 0.0 and x > xe:
        f = ke * (x - xe) + de * v
        if f > 0.0:
            return f
    return 0.0


@njit(inline="always", **_JIT)
def _derivs(psi_a, psi_b, x, v, temp, vcoil, fapp, inv_m, fsign, hold, c_on, ke, de, xe, p):
    """Time derivatives of (Psi_a, Psi_b, x, v, T) plus the quantities the outputs need.

    ``hold`` > 0 freezes the mover (stuck by static friction, resting on a stop, or prescribed);
    ``fsign`` is the direction of Coulomb friction over the step (-1, 0, +1); ``inv_m`` is
    1/(mover mass + riding mass).
    Returns (dPsi_a, dPsi_b, dx, dv, dT, i, F_mag, F_net, R, L, lam_a^2, F_contact), where F_net
    is the force along +x without Coulomb friction.
    """
    ind, dind, cur, cur_b, res, fmag, la2 = _em(psi_a, psi_b, x, temp, p)
    if p[P_BETA] > 0.0:
        dpb = p[P_RE] * (cur - cur_b)
    else:
        dpb = 0.0
    dpa = vcoil - res * cur - dpb
    fcon = _contact_force(x, v, c_on, ke, de, xe)
    fnet = p[P_K] * (p[P_X0] - x) - fmag - fapp - fcon - p[P_C] * v
    if hold > 0.0:
        dx = 0.0
        dv = 0.0
    else:
        dx = v
        dv = (fnet - p[P_FC] * fsign) * inv_m
    dtemp = p[P_HEAT] * (res * cur * cur - (temp - p[P_TAMB]) * p[P_INV_RTH]) * p[P_INV_CTH]
    return dpa, dpb, dx, dv, dtemp, cur, fmag, fnet, res, ind, la2, fcon


@njit(**_JIT)
def plant_rhs(y, u, p):
    """The plant's ODE right-hand side for Python callers (e.g. ``solve_ivp``).

    Parameters
    ----------
    y : float64[5]
        (Psi_a Wb, Psi_b Wb, x m, v m/s, T degC).
    u : float64[N_INPUTS]
        Inputs (``U_*``): coil voltage V, applied F_ext N, added mass kg, Coulomb sign, hold flag,
        contact flag (1 below the mover, -1 above it, 0 none), K_e N/m, D_e N s/m, x_e m.
    p : float64[N_PARAMS]
        Parameter vector from :func:`solenoid_sim.plant.pack_params`.

    Returns
    -------
    float64[5]
        dy/dt, computed by the same function the block integrator uses.
    """
    out = np.empty(5)
    d = _derivs(
        y[0],
        y[1],
        y[2],
        y[3],
        y[4],
        u[U_VCOIL],
        u[U_FEXT],
        1.0 / (p[P_M] + u[U_MADD]),
        u[U_FRIC_SIGN],
        u[U_HOLD],
        u[U_CONTACT],
        u[U_KE],
        u[U_DE],
        u[U_XE],
        p,
    )
    for k in range(5):
        out[k] = d[k]
    return out


@njit(inline="always", **_JIT)
def _clip(v, lo, hi):
    if v < lo:
        return lo
    if v > hi:
        return hi
    return v


@njit(inline="always", **_JIT)
def _at(a, hq, n):
    """Value of a per-tick array at half-tick ``hq`` (from the block start): linear between
    samples, the last sample held."""
    k = hq >> 1
    if k >= n - 1:
        return a[n - 1]
    if hq & 1:
        return 0.5 * (a[k] + a[k + 1])
    return a[k]


@njit(inline="always", **_JIT)
def _mode(x, v, fnet, coulomb, fs, xmin, xmax):
    """Mover mode at a step start: (hold, fsign, stuck, x, v).

    Held on a stop while pressed against it; stuck while at rest and |F_net| <= static friction;
    otherwise Coulomb friction opposes the velocity (or, from rest, the net force).
    """
    if x <= xmin and v <= 0.0 and fnet <= 0.0:
        return 1.0, 0.0, False, xmin, 0.0
    if x >= xmax and v >= 0.0 and fnet >= 0.0:
        return 1.0, 0.0, False, xmax, 0.0
    if coulomb:
        if v == 0.0:
            if abs(fnet) <= fs:
                return 1.0, 0.0, True, x, v
            return 0.0, (1.0 if fnet > 0.0 else -1.0), False, x, v
        return 0.0, (1.0 if v > 0.0 else -1.0), False, x, v
    return 0.0, 0.0, False, x, v


@njit(inline="always", **_JIT)
def _stops(x_old, v_old, x, v, xmin, xmax, rest, vrest):
    """End stops after a step: (x, v, impacted). Impact speed interpolated linearly in the step,
    rebound ``-e*v_impact`` (zero below ``vrest``): energy never increases."""
    if x < xmin:
        frac = (x_old - xmin) / (x_old - x)
        v_imp = v_old + frac * (v - v_old)
        if v_imp > 0.0:
            v_imp = 0.0
        v = -rest * v_imp
        if v < vrest:
            v = 0.0
        return xmin, v, True
    if x > xmax:
        frac = (xmax - x_old) / (x - x_old)
        v_imp = v_old + frac * (v - v_old)
        if v_imp < 0.0:
            v_imp = 0.0
        v = -rest * v_imp
        if v > -vrest:
            v = 0.0
        return xmax, v, True
    return x, v, False


@njit(inline="always", **_JIT)
def _write(out, j, d, vcl, x, vel, acc, ffric, fext_tot, temp, psi, isinv2):
    """Truth rows of tick ``j`` from a ``_derivs`` result ``d`` at that instant."""
    out[R_POS, j] = x
    out[R_VEL, j] = vel
    out[R_ACC, j] = acc
    out[R_FEXT, j] = fext_tot
    out[R_FMAG, j] = d[6]
    out[R_CUR, j] = d[5]
    out[R_VOLT, j] = vcl
    out[R_IND, j] = d[9] / (1.0 + 3.0 * d[10] * isinv2)
    out[R_TEMP, j] = temp
    out[R_RES, j] = d[8]
    out[R_FFRIC, j] = ffric
    out[R_PSI, j] = psi


@njit(inline="always", **_JIT)
def _has_nonfinite(a):
    """True if any element is inf or NaN, tested on the exponent bits (fastmath may assume no NaNs)."""
    bits = a.view(np.uint64)
    expo = uint64(0x7FF0000000000000)
    for k in range(bits.shape[0]):
        if bits[k] & expo == expo:
            return True
    return False


@njit(inline="always", **_JIT)
def _fill_filter(ly, ld, ua, ramp, npts, dt, lpf_on, supply, vlim, p, base, yh, wh):
    """Coil voltage before clipping (``yh``) and its integral from the start (``wh``) at ``npts + 1``
    points spaced ``dt`` (filter solved exactly; DAC input ``ua + ramp*t``); returns the filter
    state at the end. Where the amplifier clips, ``wh`` integrates the clipped voltage by the
    trapezoidal rule instead."""
    f00 = p[base]
    f01 = p[base + 1]
    f10 = p[base + 3]
    f11 = p[base + 4]
    f20 = p[base + 6]
    f21 = p[base + 7]
    g00 = p[base + 9]
    g01 = p[base + 10]
    g02 = p[base + 11]
    g10 = p[base + 12]
    g11 = p[base + 13]
    g12 = p[base + 14]
    wsum = 0.0
    if lpf_on:
        yh[0] = ly
        wh[0] = 0.0
        for q in range(npts):
            ly_n = f00 * ly + f01 * ld + g00 * ua + g10 * ramp
            ld_n = f10 * ly + f11 * ld + g01 * ua + g11 * ramp
            wsum += f20 * ly + f21 * ld + g02 * ua + g12 * ramp
            ly = ly_n
            ld = ld_n
            ua += ramp * dt
            yh[q + 1] = ly
            wh[q + 1] = wsum
    else:
        yh[0] = ua
        wh[0] = 0.0
        for q in range(npts):
            wsum += dt * (ua + 0.5 * ramp * dt)
            ua += ramp * dt
            yh[q + 1] = ua
            wh[q + 1] = wsum
    clipped = False
    if supply:
        for q in range(npts + 1):
            if abs(yh[q]) > vlim:
                clipped = True
        if clipped:
            wsum = 0.0
            prev = _clip(yh[0], -vlim, vlim)
            for q in range(npts):
                nxt = _clip(yh[q + 1], -vlim, vlim)
                wsum += 0.5 * dt * (prev + nxt)
                wh[q + 1] = wsum
                prev = nxt
    return ly, ld


@njit(**_JIT)
def _adc_noise(rng, out, n, noise):
    """The block's ADC noise (``noise`` LSB RMS) into rows ``R_VADC``, ``R_IADC`` of ``out``.

    Generated first, in a tight loop of its own; the ADC pass adds it and overwrites the rows.
    ``rng`` (xoshiro256+ state) is advanced in place.
    """
    s0 = rng[0]
    s1 = rng[1]
    s2 = rng[2]
    s3 = rng[3]
    if noise > 0.0:
        # All the block's ADC noise first (a tight loop), parked in the ADC-reading rows that the
        # output pass overwrites: Irwin-Hall(4), the sum of four 16-bit uniforms from xoshiro256+,
        # centred and scaled to unit variance (near-Gaussian, bounded at +-3.46 sigma).
        nscale = noise * 1.7320508075688772 / 65536.0
        mask16 = uint64(0xFFFF)
        for j in range(n):
            r = s0 + s3
            t = s1 << uint64(17)
            s2 ^= s0
            s3 ^= s1
            s1 ^= s2
            s0 ^= s3
            s2 ^= t
            s3 = (s3 << uint64(45)) | (s3 >> uint64(19))
            r2 = s0 + s3
            t = s1 << uint64(17)
            s2 ^= s0
            s3 ^= s1
            s1 ^= s2
            s0 ^= s3
            s2 ^= t
            s3 = (s3 << uint64(45)) | (s3 >> uint64(19))
            out[R_VADC, j] = (
                int64(r & mask16)
                + int64((r >> uint64(16)) & mask16)
                + int64(r2 & mask16)
                + int64((r2 >> uint64(16)) & mask16)
                - 131070
            ) * nscale
            out[R_IADC, j] = (
                int64((r >> uint64(32)) & mask16)
                + int64(r >> uint64(48))
                + int64((r2 >> uint64(32)) & mask16)
                + int64(r2 >> uint64(48))
                - 131070
            ) * nscale
    rng[0] = s0
    rng[1] = s1
    rng[2] = s2
    rng[3] = s3


@njit(**_JIT)
def _adc_pass(out, codes, n, p, counters):
    """Quantise the analog readings of ``out`` into ``codes``; the readings become the ADC's view.

    Adds the noise :func:`_adc_noise` left in rows ``R_VADC``, ``R_IADC``, rounds half up, clips
    to the code range (counted in ``C_SAT_V``, ``C_SAT_I``) and writes back what the converter
    reports: the quantised code in volts and amperes, or the unquantised value when
    quantisation is off.
    """
    vlsb = p[P_VLSB]
    ilsb = p[P_ILSB]
    inv_vlsb = 1.0 / vlsb
    inv_ilsb = 1.0 / ilsb
    off = p[P_ADC_OFF]
    cmax = p[P_ADC_MAX]
    quant = p[P_QUANT] > 0.0
    noise = p[P_NOISE]
    # Vectorisable: analog value in LSB plus the pre-generated noise, round half up, clip.
    nsv = 0
    nsi = 0
    vmax = 0.0
    imax = 0.0
    vmin = cmax
    imin = cmax
    isum = 0.0  # whole numbers below 2^53: exact in float64
    for j in range(n):
        av = out[R_VOLT, j] * inv_vlsb
        ai = out[R_CUR, j] * inv_ilsb
        if noise > 0.0:
            av += out[R_VADC, j]
            ai += out[R_IADC, j]
        cv = np.floor(av + 0.5) + off
        ci = np.floor(ai + 0.5) + off
        nsv += (cv < 0.0) | (cv > cmax)
        nsi += (ci < 0.0) | (ci > cmax)
        cv = min(max(cv, 0.0), cmax)
        ci = min(max(ci, 0.0), cmax)
        vmax = max(vmax, cv)
        imax = max(imax, ci)
        vmin = min(vmin, cv)
        imin = min(imin, ci)
        isum += ci
        codes[0, j] = np.uint16(cv)
        codes[1, j] = np.uint16(ci)
        if quant:
            out[R_VADC, j] = (cv - off) * vlsb
            out[R_IADC, j] = (ci - off) * ilsb
        else:
            out[R_VADC, j] = min(max(av, -off), cmax - off) * vlsb
            out[R_IADC, j] = min(max(ai, -off), cmax - off) * ilsb
    counters[C_SAT_V] += nsv
    counters[C_SAT_I] += nsi
    counters[C_VMAX] = int64(vmax)
    counters[C_IMAX] = int64(imax)
    counters[C_VMIN] = int64(vmin)
    counters[C_IMIN] = int64(imin)
    counters[C_ISUM] = int64(isum)


@njit(**_JIT)
def run_block(st, p, dac_v, fext, madd, contact, xp, vp, ap, rng, scratch, out, codes, counters):
    """Advance ``len(fext)`` ADC ticks (``len(dac_v)`` DAC updates) in place.

    Tick ``j`` of the block (time ``t_j``) is described by column ``j`` of ``out``/``codes``; the
    DAC value ``m`` is output from tick ``m*P_OVS`` on. See the module docstring for the scheme.

    Parameters
    ----------
    st : float64[N_STATE]          state, updated
    p : float64[N_PARAMS]          parameters
    dac_v : float64[n_dac]         requested DAC output (V)
    fext : float64[n]              applied external force at t_j (N, + toward x = 0)
    madd : float64[n] or [0]       mass riding on the mover at t_j (kg), empty for none
    contact : float64[4]           (flag: 1 below / -1 above / 0 none, K_e, D_e, x_e)
    xp : float64[n + 1] or [0]     prescribed gap at t_0..t_n, empty for free motion
    vp, ap : float64[n] or [0]     prescribed velocity and acceleration at t_j
    rng : uint64[4]                xoshiro256+ state of the ADC noise, updated
    scratch : float64[2, >= 2*P_OVS/P_NSUB + 1]   work space
    out : float64[N_ROWS, n]       truth rows (``R_*``)
    codes : uint16[2, n]           voltage and current ADC codes
    counters : int64[N_COUNTERS]   incremented (``C_*``); ``C_BAD_INPUT`` set (and nothing done)
                                   if an input value is not finite

    Notes
    -----
    The time-stepping loop (DAC update, integration steps, the ticks' outputs) stays one kernel
    on purpose, because splitting it costs speed. Its ~40 loop-carried scalars stay in registers
    and its counters in locals only while it is one function. Measured on identical 10 ms blocks
    (DS-05A, every non-ideality, DC + 3 V carrier), minimum CPU time of 300 calls: moving the
    ticks' output loop into an ``@njit`` function of its own (45 arguments) took 63-68 ns per ADC
    tick to 76-82 ns (+20-25 %), and numba cannot inline it (``inline="always"`` fails: "Calling
    a closure with *args is unsupported"). The two block-wide passes that share none of that
    state, the ADC noise (:func:`_adc_noise`) and the quantisation (:func:`_adc_pass`), are
    separate at no measurable cost (62-64 ns per tick) and bit-identical results.
    """
    if _has_nonfinite(dac_v) or _has_nonfinite(fext) or _has_nonfinite(madd) or _has_nonfinite(xp):
        counters[C_BAD_INPUT] = 1
        return
    n = fext.shape[0]
    n_dac = dac_v.shape[0]
    ovs = int64(p[P_OVS])
    nsub = int64(p[P_NSUB])
    tps = ovs // nsub  # ticks per integration step
    h = p[P_H]
    hstep = tps * h
    lpf_on = p[P_LPF] > 0.0
    stair = p[P_STAIR] > 0.0
    supply = p[P_SUPPLY] > 0.0
    vlim = p[P_VLIM]
    coulomb = p[P_COULOMB] > 0.0
    fc = p[P_FC]
    fs = p[P_FS]
    cvisc = p[P_C]
    kspr = p[P_K]
    x0 = p[P_X0]
    xmin = p[P_XMIN]
    xmax = p[P_XMAX]
    rest = p[P_REST]
    vrest = p[P_VREST]
    mass = p[P_M]
    isinv2 = p[P_ISINV2]
    dlsb = p[P_DAC_LSB]
    inv_dlsb = 1.0 / dlsb
    dcmin = p[P_DAC_CMIN]
    dcmax = p[P_DAC_CMAX]
    tdac = p[P_DAC_T]
    c_on = contact[0]
    ke = contact[1]
    de = contact[2]
    xe = contact[3]
    presc = xp.shape[0] > 0
    has_madd = madd.shape[0] > 0
    # Filter points per tick: 1 when the step midpoint is a tick, else 2 (half ticks).
    res0 = 1 if tps % 2 == 0 else 2
    yh = scratch[0]  # coil voltage (before clipping) at the step's filter points
    wh = scratch[1]  # its integral from the step start

    _adc_noise(rng, out, n, p[P_NOISE])

    # Counters stay in locals: stores to arrays inside the loop would force reloads of everything
    # the compiler cannot prove they do not alias (this alone halves the loop's time).
    n_supply = 0
    n_impact = 0
    pa = st[S_PSI_A]
    pb = st[S_PSI_B]
    x = st[S_X]
    v = st[S_V]
    temp = st[S_T]
    ly = st[S_LPF_Y]
    ld = st[S_LPF_D]
    u_prev = st[S_DAC_PREV]
    u_cur = st[S_DAC_CUR]

    for m in range(n_dac):
        req = dac_v[m]
        if stair:
            u_new = _clip(np.floor(req * inv_dlsb + 0.5), dcmin, dcmax) * dlsb
        else:
            u_new = _clip(req, dcmin * dlsb, dcmax * dlsb)
        u_prev = u_cur
        u_cur = u_new
        if stair:
            u_start = u_cur
            ramp = 0.0
        else:
            u_start = u_prev
            ramp = (u_cur - u_prev) / tdac
        for sidx in range(nsub):
            j0 = m * ovs + sidx * tps
            ua0 = u_start + ramp * (sidx * hstep)
            ly0 = ly
            ld0 = ld
            res = res0
            ly, ld = _fill_filter(
                ly0,
                ld0,
                ua0,
                ramp,
                tps * res,
                h / res,
                lpf_on,
                supply,
                vlim,
                p,
                P_LPF_TICK if res == 1 else P_LPF_HALF,
                yh,
                wh,
            )
            # One RK4 step over the whole step; redone tick by tick if it crosses an end stop.
            nfine = 1
            done = False
            while not done:
                tpf = tps // nfine  # ticks per (fine) step
                hs = tpf * h
                hs2 = 0.5 * hs
                h6 = hs / 6.0
                for k in range(nfine):
                    jk = j0 + k * tpf
                    q0 = k * tpf * res
                    qm = q0 + (tpf * res) // 2
                    qe = q0 + tpf * res
                    w_half = wh[qm] - wh[q0]
                    w_full = wh[qe] - wh[q0]
                    hq0 = 2 * jk
                    f1 = fext[jk]
                    fm = _at(fext, hq0 + tpf, n)
                    f4 = _at(fext, hq0 + 2 * tpf, n)
                    if has_madd:
                        im1 = 1.0 / (mass + madd[jk])
                        imm = 1.0 / (mass + _at(madd, hq0 + tpf, n))
                        im4 = 1.0 / (mass + _at(madd, hq0 + 2 * tpf, n))
                    else:
                        im1 = 1.0 / mass
                        imm = im1
                        im4 = im1
                    if presc:
                        x = xp[jk]
                        xs1 = _at(xp, hq0 + tpf, n + 1)
                        xs2 = xp[jk + tpf]
                        v = vp[jk]
                        vs = (xs2 - x) / hs
                    else:
                        xs1 = 0.0
                        xs2 = 0.0
                        vs = 0.0
                    d1 = _derivs(pa, pb, x, v, temp, 0.0, f1, im1, 0.0, 1.0, c_on, ke, de, xe, p)
                    fnet = d1[7]
                    if presc:
                        hold = 1.0
                        fsign = 0.0
                        stuck = False
                    else:
                        hold, fsign, stuck, x, v = _mode(x, v, fnet, coulomb, fs, xmin, xmax)
                    if hold > 0.0:
                        k1x = 0.0
                        k1v = 0.0
                    else:
                        k1x = v
                        k1v = (fnet - fc * fsign) * im1
                    vst = vs if presc else v
                    # RK4 stages 2-4 in a loop: one call site keeps the compiled code (and the compile
                    # time) small. g_*: the previous stage's derivatives; sum_*: k1 + 2k2 + 2k3 + k4;
                    # mid_*: k2 + k3 and end_*: k4, for the continuous extension.
                    g_pa, g_pb, g_x, g_v, g_t = d1[0], d1[1], k1x, k1v, d1[4]
                    sum_pa = g_pa
                    sum_pb = g_pb
                    sum_x = g_x
                    sum_v = g_v
                    sum_t = g_t
                    mid_pa = 0.0
                    mid_pb = 0.0
                    mid_x = 0.0
                    mid_v = 0.0
                    mid_t = 0.0
                    for sg in range(3):
                        c = hs2 if sg < 2 else hs
                        wadd = w_half if sg < 2 else w_full
                        xst = (xs1 if sg < 2 else xs2) if presc else x + c * g_x
                        dk = _derivs(
                            pa + c * g_pa + wadd,
                            pb + c * g_pb,
                            xst,
                            vst + c * g_v,
                            temp + c * g_t,
                            0.0,
                            fm if sg < 2 else f4,
                            imm if sg < 2 else im4,
                            fsign,
                            hold,
                            c_on,
                            ke,
                            de,
                            xe,
                            p,
                        )
                        g_pa, g_pb, g_x, g_v, g_t = dk[0], dk[1], dk[2], dk[3], dk[4]
                        wgt = 2.0 if sg < 2 else 1.0
                        sum_pa += wgt * g_pa
                        sum_pb += wgt * g_pb
                        sum_x += wgt * g_x
                        sum_v += wgt * g_v
                        sum_t += wgt * g_t
                        if sg < 2:
                            mid_pa += g_pa
                            mid_pb += g_pb
                            mid_x += g_x
                            mid_v += g_v
                            mid_t += g_t
                    end_pa, end_pb, end_x, end_v, end_t = g_pa, g_pb, g_x, g_v, g_t
                    pa_n = pa + h6 * sum_pa + w_full
                    pb_n = pb + h6 * sum_pb
                    t_n = temp + h6 * sum_t
                    if presc:
                        x_n = xs2
                        v_n = vs
                        hit = False
                    elif hold > 0.0:
                        x_n = x
                        v_n = v
                        hit = False
                    else:
                        x_n = x + h6 * sum_x
                        v_n = v + h6 * sum_v
                        if fsign != 0.0 and v_n * fsign < 0.0:
                            v_n = 0.0  # friction brought the mover to rest within the step
                        hit = x_n < xmin or x_n > xmax
                        if hit and tpf > 1:
                            break  # redo this step tick by tick
                        if hit:
                            x_n, v_n, hit = _stops(x, v, x_n, v_n, xmin, xmax, rest, vrest)
                            n_impact += 1
                    # Outputs of the ticks in this step: the first from stage 1, the others from
                    # the continuous extension b_i(theta) of RK4.
                    for kk in range(tpf):
                        j = jk + kk
                        qj = q0 + kk * res
                        vraw = yh[qj]
                        vcl = _clip(vraw, -vlim, vlim) if supply else vraw
                        if kk == 0:
                            dd = d1
                            xo = x
                            vo = v
                            to = temp
                            pao = pa
                            pbo = pb
                            imj = im1
                            fj = f1
                        else:
                            th = kk / tpf
                            th2 = th * th
                            th3 = th2 * th
                            b1 = th - 1.5 * th2 + (2.0 / 3.0) * th3
                            b23 = th2 - (2.0 / 3.0) * th3
                            b4 = -0.5 * th2 + (2.0 / 3.0) * th3
                            pao = pa + hs * (b1 * d1[0] + b23 * mid_pa + b4 * end_pa) + (wh[qj] - wh[q0])
                            pbo = pb + hs * (b1 * d1[1] + b23 * mid_pb + b4 * end_pb)
                            to = temp + hs * (b1 * d1[4] + b23 * mid_t + b4 * end_t)
                            if presc:
                                xo = xp[j]
                                vo = vp[j]
                            elif hold > 0.0:
                                xo = x
                                vo = v
                            else:
                                xo = x + hs * (b1 * k1x + b23 * mid_x + b4 * end_x)
                                vo = v + hs * (b1 * k1v + b23 * mid_v + b4 * end_v)
                            fj = fext[j]
                            imj = 1.0 / (mass + madd[j]) if has_madd else im1
                            dd = _derivs(pao, pbo, xo, vo, to, 0.0, fj, imj, fsign, hold, c_on, ke, de, xe, p)
                        fmag_j = dd[6]
                        if presc:
                            acc = ap[j]
                            ffric = cvisc * vo
                            if coulomb and vo != 0.0:
                                ffric += fc if vo > 0.0 else -fc
                            fext_tot = kspr * (x0 - xo) - fmag_j - ffric - mass * acc
                        else:
                            if hold > 0.0:
                                acc = 0.0
                            else:
                                acc = (dd[7] - fc * fsign) * imj
                            ffric = cvisc * vo + fc * fsign
                            if stuck:
                                ffric = cvisc * vo + dd[7]
                            fext_tot = fj + dd[11] + (madd[j] * acc if has_madd else 0.0)
                        if supply and abs(vraw) > vlim:
                            n_supply += 1
                        _write(out, j, dd, vcl, xo, vo, acc, ffric, fext_tot, to, pao + pbo, isinv2)
                    pa = pa_n
                    pb = pb_n
                    temp = t_n
                    x = x_n
                    v = v_n
                else:
                    done = True
                if not done:
                    # An end stop inside the step: restart it with one-tick steps (filter points
                    # at half ticks for their midpoints).
                    nfine = tps
                    if res == 1:
                        res = 2
                        _fill_filter(ly0, ld0, ua0, ramp, tps * 2, 0.5 * h, lpf_on, supply, vlim, p, P_LPF_HALF, yh, wh)

    _adc_pass(out, codes, n, p, counters)
    counters[C_SUPPLY] += n_supply
    counters[C_IMPACT] += n_impact

    st[S_PSI_A] = pa
    st[S_PSI_B] = pb
    st[S_X] = x
    st[S_V] = v
    st[S_T] = temp
    st[S_LPF_Y] = ly
    st[S_LPF_D] = ld
    st[S_DAC_PREV] = u_prev
    st[S_DAC_CUR] = u_cur
