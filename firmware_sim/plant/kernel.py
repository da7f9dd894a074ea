"""The per-sample plant step, compiled with numba.

One call advances the plant over a block of samples. Signal chain per sample:

    AO volts -> 16-bit DAC (clip flagged) -> latency line -> gain (m/V) -> Prandtl-Ishlinskii
    hysteresis -> optional creep -> piezo modes (exact ZOH) -> sample surface height
    -> tip-sample contact (Hertz sphere, Lee-Radok Prony states, Newton solve)
       or free cantilever (exact thermal oscillator) -> + sensor noise + drift
    -> deflection / invols -> 16-bit ADC (clip flagged)     (AI channel 0)
    piezo z -> + sensor noise -> / z-sensor gain -> 16-bit ADC   (AI channel 1)

Only +, -, *, /, sqrt, min, max and floor are used per sample, so the compiled kernel and
its pure-Python form (`step_block.py_func`) produce bit-identical results.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from firmware_sim.plant import params as P

# Indices into the scalar state vector.
S_CREEP, S_FREE_D, S_FREE_V, S_CONTACT, S_FORCE, S_INDENT = 0, 1, 2, 3, 4, 5
S_DRIFT, S_STAGE_Z, S_DELAY_IDX, S_DEFLECTION, S_Z_PIEZO = 6, 7, 8, 9, 10
S_FORCE_PREV = 11  # force one sample before S_FORCE
N_STATE = 12

# Indices into the block flag vector returned by the kernel.
F_AO_CLIPPED, F_AI_CLIPPED, F_STAGE_STOP, F_CONTACT_SAMPLES = 0, 1, 2, 3
F_STEPPED = 4  # samples stepped (less than the block when the deflection limit aborted it)
N_FLAGS = 5

NEWTON_MAX_ITER = 40


@njit(cache=True)
def _quantize(v: float, lsb: float, lo: float, hi: float) -> tuple[float, bool]:
    code = math.floor(v / lsb + 0.5)
    if code < lo:
        return lo, True
    if code > hi:
        return hi, True
    return code, False


@njit(cache=True)
def _solve_indentation(s: float, k: float, c1: float, jeff: float, c: float,
                       h_guess: float) -> float:
    """Indentation h (m) with (s-h)k = P and h^1.5 = C1 (Jeff P + c); 0 <= h <= s.

    Solved for u = sqrt(h): g(u) = u^3 + A u^2 - B is increasing and convex for u >= 0, so
    Newton from the right of the root converges monotonically (a start left of it lands
    right of it after one step), and no square root is needed inside the loop.
    """
    a = c1 * jeff * k
    b = c1 * (jeff * k * s + c)
    if b <= 0.0:
        return 0.0
    u_max = math.sqrt(s)
    u = math.sqrt(h_guess) if 0.0 < h_guess <= s else u_max
    for _ in range(NEWTON_MAX_ITER):
        g = (u + a) * u * u - b
        u_new = u - g / ((3.0 * u + 2.0 * a) * u)
        if u_new <= 0.0:
            u_new = 0.5 * u
        if u_new > u_max:
            u_new = u_max
        if abs(u_new - u) <= 1e-15 * u:
            return u_new * u_new
        u = u_new
    return u * u


@njit(cache=True)
def _contact(s, k, c1, jeff, prony_a, prony_b, prony_c, prony_j, prony_x, state):
    """One sample of the tip-sample contact for surface height s (m above the free tip).

    Lee-Radok with a Prony creep compliance. The retardation states obey
    x_i' = -x_i/tau_i + P' and are integrated exactly for a force that is the parabola
    through the last three samples (so exactly for a force linear between samples, too):
    x_i <- a_i x_i + b_i (P - P1) + c_i (P - 2 P1 + P2), P1, P2 the two previous samples.
    Returns (force N, indentation m, in contact) and updates prony_x and the force state.
    No adhesion: the force is 0 when the surface is below the (recovering) material surface.
    """
    p1 = state[S_FORCE]
    p2 = state[S_FORCE_PREV]
    c = 0.0  # memory part of h^1.5 / C1
    for i in range(prony_a.shape[0]):
        c += prony_j[i] * (prony_a[i] * prony_x[i] - prony_b[i] * p1
                           + prony_c[i] * (p2 - 2.0 * p1))
    h = 0.0
    force = 0.0
    contact = False
    if s > 0.0 and s * math.sqrt(s) > c1 * c:
        h = _solve_indentation(s, k, c1, jeff, c, state[S_INDENT])
        force = k * (s - h)
        contact = True
    for i in range(prony_a.shape[0]):
        prony_x[i] = (prony_a[i] * prony_x[i] + prony_b[i] * (force - p1)
                      + prony_c[i] * (force - 2.0 * p1 + p2))
    state[S_FORCE_PREV] = p1
    state[S_FORCE] = force
    state[S_INDENT] = h
    state[S_CONTACT] = 1.0 if contact else 0.0
    return force, h, contact


@njit(cache=True)
def contact_response(surface, k, c1, jeff, prony_a, prony_b, prony_c, prony_j, prony_x,
                     state):
    """Force (N) and indentation (m) for a prescribed surface trajectory (m), same contact
    code as the plant's; for checking the contact law in isolation."""
    n = surface.shape[0]
    force = np.empty(n)
    indent = np.empty(n)
    for i in range(n):
        force[i], indent[i], _ = _contact(surface[i], k, c1, jeff, prony_a, prony_b, prony_c,
                                          prony_j, prony_x, state)
    return force, indent


@njit(cache=True, nogil=True)
def step_block(ao, noise, sc, hyst_r, hyst_w, mode_phi, mode_gamma, mode_weight,
               cant_phi, cant_chol, prony_a, prony_b, prony_c, prony_j,
               state, hyst_y, mode_x, prony_x, delay,
               stage_velocity, stage_target, stop_deflection, abort_code,
               out_ai, out_zs, out_z, out_force, out_indent, out_defl, flags):
    """Advance the plant over len(ao) samples.

    ao: AO volts (float64[n]); noise: standard normals (float64[n, 5]: sensor, thermal x2,
    drift, z sensor); sc: scalar parameters (see params.P_*); state, hyst_y, mode_x, prony_x, delay:
    plant state, updated in place. The coarse stage moves at stage_velocity (m/sample,
    signed) until it reaches stage_target (m), or, while moving up, until the measured
    deflection reaches stop_deflection (m); the sample index of that stop goes to flags. A
    deflection AI code with |code| > abort_code ends the block after that sample (tip crash).
    Outputs per sample: AI codes of deflection and z sensor, piezo z (m), force (N),
    indentation (m), true deflection (m).
    """
    ao_lsb, ao_lo, ao_hi = sc[P.P_AO_LSB], sc[P.P_AO_CODE_MIN], sc[P.P_AO_CODE_MAX]
    ai_lsb, ai_lo, ai_hi = sc[P.P_AI_LSB], sc[P.P_AI_CODE_MIN], sc[P.P_AI_CODE_MAX]
    gain, w0 = sc[P.P_GAIN], sc[P.P_HYST_LINEAR]
    creep_f, creep_decay = sc[P.P_CREEP_FRACTION], sc[P.P_CREEP_DECAY]
    k, invols = sc[P.P_SPRING], sc[P.P_INVOLS]
    sensor_rms, drift_step = sc[P.P_SENSOR_NOISE], sc[P.P_DRIFT_STEP]
    height, c1, jeff = sc[P.P_SITE_HEIGHT], sc[P.P_C1], sc[P.P_JEFF]
    zs_gain, zs_rms = sc[P.P_ZSENSOR_GAIN], sc[P.P_ZSENSOR_NOISE]
    n_delay = delay.shape[0]
    n_hyst = hyst_r.shape[0]
    n_modes = mode_weight.shape[0]
    moving = stage_velocity != 0.0

    for n in range(ao.shape[0]):
        code, clipped = _quantize(ao[n], ao_lsb, ao_lo, ao_hi)
        if clipped:
            flags[F_AO_CLIPPED] += 1
        v = code * ao_lsb
        # Latency line: the ZOH below adds one sample, the ring the rest.
        if n_delay > 0:
            idx = int(state[S_DELAY_IDX])
            v_applied = delay[idx]
            delay[idx] = v
            state[S_DELAY_IDX] = (idx + 1) % n_delay
        else:
            v_applied = v

        x = gain * v_applied
        hy = w0 * x
        for i in range(n_hyst):
            yi = hyst_y[i]
            r = hyst_r[i]
            if yi < x - r:
                yi = x - r
            elif yi > x + r:
                yi = x + r
            hyst_y[i] = yi
            hy += hyst_w[i] * yi
        state[S_CREEP] += creep_decay * (hy - state[S_CREEP])
        z_in = (1.0 - creep_f) * hy + creep_f * state[S_CREEP]

        z = 0.0
        for m in range(n_modes):
            p0 = mode_x[m, 0]
            p1 = mode_x[m, 1]
            z += mode_weight[m] * p0
            mode_x[m, 0] = mode_phi[m, 0, 0] * p0 + mode_phi[m, 0, 1] * p1 + mode_gamma[m, 0] * z_in
            mode_x[m, 1] = mode_phi[m, 1, 0] * p0 + mode_phi[m, 1, 1] * p1 + mode_gamma[m, 1] * z_in
        state[S_Z_PIEZO] = z

        if moving:
            sz = state[S_STAGE_Z] + stage_velocity
            if (stage_velocity > 0.0 and sz >= stage_target) or (
                    stage_velocity < 0.0 and sz <= stage_target):
                sz = stage_target
                moving = False
                if flags[F_STAGE_STOP] < 0:
                    flags[F_STAGE_STOP] = n
            state[S_STAGE_Z] = sz
        s = state[S_STAGE_Z] + height + z  # surface above the undeflected tip, m

        force, h, contact = _contact(s, k, c1, jeff, prony_a, prony_b, prony_c, prony_j,
                                     prony_x, state)
        if contact:
            defl = force / k
            state[S_FREE_D] = defl
            state[S_FREE_V] = 0.0
            flags[F_CONTACT_SAMPLES] += 1
        else:
            d0 = state[S_FREE_D]
            v0 = state[S_FREE_V]
            e1 = noise[n, 1]
            e2 = noise[n, 2]
            state[S_FREE_D] = cant_phi[0, 0] * d0 + cant_phi[0, 1] * v0 + cant_chol[0, 0] * e1
            state[S_FREE_V] = (cant_phi[1, 0] * d0 + cant_phi[1, 1] * v0
                               + cant_chol[1, 0] * e1 + cant_chol[1, 1] * e2)
            defl = d0
        state[S_DEFLECTION] = defl

        state[S_DRIFT] += drift_step * noise[n, 3]
        measured = defl + sensor_rms * noise[n, 0] + state[S_DRIFT]
        ai_code, ai_clipped = _quantize(measured / invols, ai_lsb, ai_lo, ai_hi)
        if ai_clipped:
            flags[F_AI_CLIPPED] += 1
        if moving and stage_velocity > 0.0 and measured >= stop_deflection:
            moving = False
            if flags[F_STAGE_STOP] < 0:
                flags[F_STAGE_STOP] = n

        zs_code, zs_clipped = _quantize((z + zs_rms * noise[n, 4]) / zs_gain, ai_lsb, ai_lo, ai_hi)
        if zs_clipped:
            flags[F_AI_CLIPPED] += 1
        out_ai[n] = ai_code
        out_zs[n] = zs_code
        out_z[n] = z
        out_force[n] = force
        out_indent[n] = h
        out_defl[n] = defl
        flags[F_STEPPED] = n + 1
        if abs(ai_code) > abort_code:
            break
    return flags
