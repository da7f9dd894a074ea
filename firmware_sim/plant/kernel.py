"""The per-sample plant step, compiled with numba.

One call advances the plant over a block of samples. Signal chain per sample:

    AO volts -> 16-bit DAC (clip flagged) -> latency line -> gain (m/V) -> Prandtl-Ishlinskii
    hysteresis -> optional exponential and logarithmic creep -> piezo modes (exact ZOH)
    -> sample surface height (+ tip-sample drift)
    -> tip-sample contact (creep-form Lee-Radok with Prony states and a Newton solve, or the
       unilateral MDR row, contact_mdr) against the lever (point mass or beam modes; or
       quasi-static) -> optical lever (end slope) + sensor noise + drift
    -> detected deflection / invols -> 16-bit ADC (clip flagged)     (AI channel 0)
    piezo z -> z-sensor nonlinearity + noise -> / z-sensor gain -> 16-bit ADC   (AI channel 1)

The oscillator lever has two integrators (`cantilever.integrator`):
- "exact" (`_exact_sample`, params.exact_tables): the lever's modes, the piezo's path, the AI
  filter of both channels and a linear viscoelastic contact (a disc of the current contact
  radius: its static spring and fast Prony arms, from a geometric grid of stiffnesses) are
  one linear system, advanced by precomputed matrix exponentials: one step per sample out of
  contact, P.EXACT_CONTACT_SUBSTEPS in contact, where only the remainder (the contact law's
  force minus the linear contact's, linear over a sub-step) is solved with the contact law.
  The unilateral MDR row keeps its always-in-contact core as sums (contact_mdr): its cost
  does not grow with the elements inside it. Thermal noise: the exact covariance over a
  sample, added at its end. Transitions: a touch redoes its sub-step with the touching
  contact's entry; on a stiff contact whose mode the sub-step does not resolve (an entry with
  a dashpot) the touch is inelastic (the tip brought to the surface's rate and onto it at the
  sub-step's start), and a contact entry's sub-step that ends without contact is redone with
  the free lever: neither pumps a chattering tip up.
- "bdf2" (the former kernel): BDF2 sub-steps of at most P.SUBSTEP_PHASE rad of the free
  resonance with fitted inertia, the contact solved at every sub-step.

The seed's idealisation (`_step_ideal`) uses only +, -, *, /, sqrt, min, max and floor per
sample; the general path adds log1p (sphere), asin (blunted cone) and exp (the MDR's released
elements), the same libm calls compiled and interpreted: the compiled kernel and its
pure-Python form (`step_block.py_func`, and the contact_mdr functions' py_func) give
bit-identical results (checked on the default bench with contact and pull-off).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from firmware_sim.plant import params as P
from firmware_sim.plant.borrow import borrowed
from firmware_sim.plant.contact_mdr import _theta, mdr_idle, mdr_step

# Indices into the scalar state vector.
S_CREEP, S_FREE_D, S_FREE_V, S_CONTACT, S_FORCE, S_INDENT = 0, 1, 2, 3, 4, 5
S_DRIFT, S_STAGE_Z, S_DELAY_IDX, S_DEFLECTION, S_Z_PIEZO = 6, 7, 8, 9, 10
S_FORCE_PREV = 11  # force one sample before S_FORCE
# oscillator dynamics: tip absolute position x (m, up), velocity, and the BDF2 history
S_TIP_X, S_TIP_V, S_TIP_XM, S_TIP_VM = 12, 13, 14, 15
S_ST_PREV, S_ZD_PREV, S_Z_PREV, S_OSC_INIT = 16, 17, 18, 19  # last sample: stage + site
# height (m), piezo velocity (m/s) and position (m)
S_CONTACT_A = 20  # sphere: contact radius (m), the Newton start
S_FU0, S_FU1, S_FILT_INIT = 21, 22, 23  # anti-alias filter: last inputs (deflection, z sensor)
S_CONTACT_A_PREV = 24  # sphere: contact radius one solve before S_CONTACT_A (m), predictor
S_ZIN_PREV = 25  # piezo input held over the last sample interval (m), for the sub-step table
S_LOG_CREEP = 26  # first of P.LOG_CREEP_TERMS logarithmic-creep states (m)
S_Z_DRIFT = S_LOG_CREEP + P.LOG_CREEP_TERMS  # tip-sample vertical drift (m, surface up)
# exact lever integrator: the stiffness table entry in use, the tip force (N) and the gap
# s - X~ (m, surface minus tip without the dropped modes) at the last (sub-)step end
S_EX_K, S_EX_F, S_EX_GAP = S_Z_DRIFT + 1, S_Z_DRIFT + 2, S_Z_DRIFT + 3
S_EX_GD = S_Z_DRIFT + 4  # and the gap's rate (m/s)
S_EX_W = S_Z_DRIFT + 5  # the linear contact's relaxation states (P.EXACT_ARMS, m)
N_STATE = S_EX_W + P.EXACT_ARMS

# Indices into the block flag vector returned by the kernel.
F_AO_CLIPPED, F_AI_CLIPPED, F_STAGE_STOP, F_CONTACT_SAMPLES = 0, 1, 2, 3
F_STEPPED = 4  # samples stepped (less than the block when the deflection limit aborted it)
N_FLAGS = 5

# columns of the lever's mode table (params.beam_table)
B_K, B_KGAMMA, B_MASS, B_DAMP = P.B_K, P.B_KGAMMA, P.B_MASS, P.B_DAMP
B_THERMAL, B_INV_KEFF, B_GAMMA, B_SIGMA = P.B_THERMAL, P.B_INV_KEFF, P.B_GAMMA, P.B_SIGMA

NEWTON_MAX_ITER = 40
SPHERE_STEP_TOL = 3e-5  # sphere Newton: last step below this fraction of a ends it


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
def _sphere_g(a: float, r: float) -> tuple[float, float, float]:
    """Sneddon sphere at contact radius a (m), tip radius r: (h, G, dh/da) with
    h = (a/2) ln((r+a)/(r-a)) and G = ((a^2 + r^2) ln((r+a)/(r-a)) - 2 a r) / 2 (m^2), so that
    the elastic force is P = E/(1-nu^2) G. G by its series for a < r/10 (no cancellation)."""
    x = a / r
    ln = math.log1p(2.0 * a / (r - a))
    h = 0.5 * a * ln
    if x < 0.1:
        x2 = x * x
        term = x * x2
        g = 0.0
        for m in range(1, 12):
            g += term * (1.0 / (2 * m + 1) + 1.0 / (2 * m - 1))
            term *= x2
        g *= r * r
    else:
        g = 0.5 * ((a * a + r * r) * ln - 2.0 * a * r)
    dh = 0.5 * ln + a * r / (r * r - a * a)
    return h, g, dh


@njit(cache=True)
def _solve_sphere(s: float, k: float, c1: float, jeff: float, c: float, r: float,
                  a_guess: float) -> tuple[float, float]:
    """Sphere: (h, a) with G(a) = C1 (Jeff k (s - h(a)) + c), 0 < a < r; safeguarded Newton
    in the contact radius a (the residual is increasing in a; bisection keeps the bracket)."""
    b = c1 * (jeff * k * s + c)
    if b <= 0.0:
        return 0.0, 0.0
    aa = c1 * jeff * k
    lo, hi = 0.0, r
    a = a_guess if 0.0 < a_guess < r else min(0.5 * r, math.sqrt(r * max(s, 0.0)) + 1e-3 * r)
    for _ in range(2 * NEWTON_MAX_ITER):
        h, g, dh = _sphere_g(a, r)
        f = g + aa * h - b
        if f > 0.0:
            hi = a
        else:
            lo = a
        a_new = a - f / (dh * (2.0 * a + aa))
        if f == 0.0 or abs(a_new - a) <= SPHERE_STEP_TOL * a:
            # quadratic convergence: a_new is exact to ~(a_new - a)^2 / (2 a^2) ~ 1e-9 relative;
            # h at a_new to first order (the neglected term is of that size too), no new
            # logarithm: from the sub-step predictor (~1e-5) that is one evaluation per solve
            if lo <= a_new <= hi:
                return h + dh * (a_new - a), a_new
            return h, a
        if not (lo < a_new < hi):
            a_new = 0.5 * (lo + hi)
        a = a_new
    h, _, _ = _sphere_g(a, r)
    return h, a


@njit(cache=True)
def _spherocone_g(a: float, r: float, b: float, cot: float) -> tuple[float, float, float]:
    """Blunted cone (Briscoe et al. 1998): the sphere's paraboloid of radius r up to the
    contact radius b = r cos(alpha), the cone of half-angle alpha (cot = cot alpha) beyond.
    At contact radius a (m): (h, G, dh/da) with P = E/(1-nu^2) G (m^2):
    a <= b: h = a^2/r, G = 4 a^3 / (3 r);
    a > b:  h = a cot (pi/2 - asin(b/a)) - (a/r) (sqrt(a^2 - b^2) - a),
            G = 2 [h a - a^2 cot/2 (pi/2 - asin(b/a)) - a^3/(3 r)
                   + sqrt(a^2 - b^2) (b cot / 2 + (a^2 - b^2) / (3 r))]."""
    if a <= b:
        return a * a / r, 4.0 * a * a * a / (3.0 * r), 2.0 * a / r
    root = math.sqrt(a * a - b * b)
    arc = 0.5 * math.pi - math.asin(b / a)
    h = a * cot * arc - a / r * (root - a)
    g = 2.0 * (h * a - 0.5 * a * a * cot * arc - a * a * a / (3.0 * r)
               + root * (0.5 * b * cot + root * root / (3.0 * r)))
    dh = cot * (arc + b / root) + (2.0 * a - root - a * a / root) / r
    return h, g, dh


@njit(cache=True)
def _solve_spherocone(s: float, k: float, c1: float, jeff: float, c: float, r: float, b: float,
                      cot: float, a_guess: float) -> tuple[float, float]:
    """Blunted cone: (h, a) with G(a) = C1 (Jeff k (s - h(a)) + c); safeguarded Newton in a
    (the residual increases with a; the bracket [0, a_hi] has h(a_hi) >= s)."""
    bb = c1 * (jeff * k * s + c)
    if bb <= 0.0:
        return 0.0, 0.0
    aa = c1 * jeff * k
    lo = 0.0
    hi = max(2.0 * b, 3.0 * s / (math.pi * cot) * 1.01, math.sqrt(r * max(s, 0.0)) * 1.01)
    a = a_guess if 0.0 < a_guess < hi else min(math.sqrt(r * max(s, 0.0)), 0.5 * hi)
    for _ in range(2 * NEWTON_MAX_ITER):
        h, g, dh = _spherocone_g(a, r, b, cot)
        f = g + aa * h - bb
        if f > 0.0:
            hi = a
        else:
            lo = a
        a_new = a - f / (dh * (2.0 * a + aa))
        if f == 0.0 or abs(a_new - a) <= SPHERE_STEP_TOL * a:
            if lo <= a_new <= hi:
                return h + dh * (a_new - a), a_new
            return h, a
        if not (lo < a_new < hi):
            a_new = 0.5 * (lo + hi)
        a = a_new
    h, _, _ = _spherocone_g(a, r, b, cot)
    return h, a


@njit(cache=True)
def _indent(s, k, shape, c1, r, jeff, c, state, tip_b, tip_cot):
    """Indentation (m) solving the contact law of `shape` with P = k (s - h), or -1.0 when no
    positive force solves it (tip_b, tip_cot: the blunted cone's transition radius, m, and
    cot of its half-angle)."""
    if s <= 0.0:
        return -1.0
    if shape == 0:
        if s * math.sqrt(s) > c1 * c:
            return _solve_indentation(s, k, c1, jeff, c, state[S_INDENT])
        return -1.0
    if shape == 2:
        if s * s > c1 * c:
            aa = c1 * jeff * k
            b = c1 * (jeff * k * s + c)
            if b <= 0.0:
                return 0.0
            return 2.0 * b / (aa + math.sqrt(aa * aa + 4.0 * b))
        return -1.0
    a1, a0 = state[S_CONTACT_A], state[S_CONTACT_A_PREV]
    guess = a1
    if a1 > 0.0 and a0 > 0.0:  # linear predictor from the last two solves: ~1 Newton step
        guess = 2.0 * a1 - a0
        if not 0.0 < guess < (r if shape == 1 else 1e300):
            guess = a1
    if shape == 3:
        h, a = _solve_spherocone(s, k, c1, jeff, c, r, tip_b, tip_cot, guess)
    else:
        h, a = _solve_sphere(s, k, c1, jeff, c, r, guess)
    if h < s:
        state[S_CONTACT_A_PREV] = a1
        state[S_CONTACT_A] = a
        return h
    state[S_CONTACT_A_PREV] = 0.0
    return -1.0


@njit(cache=True)
def _contact_general(s_eff, s_eff0, k, shape, c1, r, jeff, adhesion, prony_a, prony_b, prony_c,
                     prony_j, prony_x, state, tip_b, tip_cot):
    """One (sub-)step of the tip-sample contact, any tip shape, DMT adhesion.

    The compressive contact force P_c = k (s_eff - h) obeys the creep-form Lee-Radok law of
    the tip shape; the force on the tip is P_c - adhesion. Out of contact, contact begins when
    the law has a solution with P_c > 0 for the surface without the adhesion shift (s_eff0,
    the tip must touch); in contact it lasts while one exists with it (s_eff): pull-off at a
    tip force of -adhesion. Returns (tip force N, indentation m, in contact); Prony states
    follow P_c.
    """
    p1 = state[S_FORCE]
    p2 = state[S_FORCE_PREV]
    c = 0.0  # memory part of f(h) / C1
    for i in range(prony_a.shape[0]):
        c += prony_j[i] * (prony_a[i] * prony_x[i] - prony_b[i] * p1
                           + prony_c[i] * (p2 - 2.0 * p1))
    h = 0.0
    force_c = 0.0
    contact = False
    if state[S_CONTACT] != 0.0 or adhesion == 0.0:
        hh = _indent(s_eff, k, shape, c1, r, jeff, c, state, tip_b, tip_cot)
    else:
        hh = _indent(s_eff0, k, shape, c1, r, jeff, c, state, tip_b, tip_cot)
        if hh >= 0.0:
            hh = _indent(s_eff, k, shape, c1, r, jeff, c, state, tip_b, tip_cot)
    if hh >= 0.0:
        h = hh
        force_c = k * (s_eff - h)
        contact = True
    for i in range(prony_a.shape[0]):
        xi = (prony_a[i] * prony_x[i] + prony_b[i] * (force_c - p1)
              + prony_c[i] * (force_c - 2.0 * p1 + p2))
        # out of contact the states decay to zero: flush them before they turn subnormal
        # (subnormal arithmetic is ~100x slower; a state of 1e-200 N adds nothing to f(h))
        prony_x[i] = xi if abs(xi) > 1e-200 else 0.0
    state[S_FORCE_PREV] = p1
    state[S_FORCE] = force_c
    state[S_INDENT] = h
    state[S_CONTACT] = 1.0 if contact else 0.0
    return (force_c - adhesion if contact else 0.0), h, contact


@njit(cache=True)
def _contact_none(prony_a, prony_b, prony_c, prony_x, state):
    """`_contact_general` for a sub-step that cannot touch (out of contact, surface below the
    tip even without the adhesion shift): the Prony states relax with P_c = 0, same
    arithmetic. Kept apart so the free sub-step loop carries no solver code (~2x faster)."""
    p1 = state[S_FORCE]
    p2 = state[S_FORCE_PREV]
    for i in range(prony_a.shape[0]):
        xi = (prony_a[i] * prony_x[i] + prony_b[i] * (0.0 - p1)
              + prony_c[i] * (0.0 - 2.0 * p1 + p2))
        prony_x[i] = xi if abs(xi) > 1e-200 else 0.0
    state[S_FORCE_PREV] = p1
    state[S_FORCE] = 0.0
    state[S_INDENT] = 0.0
    state[S_CONTACT] = 0.0


@njit(cache=True, inline="always")
def _contact_mdr(s_eff, s_eff0, kk, adhesion, geo, cum, mat, vmat, vinv, e_eff, el, glob,
                 scratch, state):
    """One (sub-)step of the unilateral viscoelastic contact (contact_mdr, any tip shape) with
    DMT adhesion, the semantics of `_contact_general`: out of contact the tip must reach the
    (recovering) surface without the adhesion shift (s_eff0); in contact the compressive force
    P_c = kk (s_eff - h) lasts while an element is compressed. Returns (tip force N,
    indentation m, in contact)."""
    s_use = s_eff
    if state[S_CONTACT] == 0.0 and adhesion != 0.0:
        th0, _ = _theta(0, 0, glob[1], glob, geo, mat, vinv, el, glob[2], e_eff, scratch)
        if s_eff0 <= th0 - geo[2, 0]:
            s_use = s_eff0  # does not touch: the step advances with no element in contact
    pc, h, nc = mdr_step(s_use, kk, geo, cum, mat, vmat, vinv, e_eff, el, glob, scratch)
    contact = nc > 0
    state[S_FORCE_PREV] = state[S_FORCE]
    state[S_FORCE] = pc
    state[S_INDENT] = h
    state[S_CONTACT] = 1.0 if contact else 0.0
    return (pc - adhesion if contact else 0.0), h, contact


@njit(cache=True)
def _contact_mdr_call(s_eff, s_eff0, kk, adhesion, geo, cum, mat, vmat, vinv, e_eff, el, glob,
                      scratch, state):
    """`_contact_mdr` behind a call (the same operations, so the same bits), for the paths
    where a copy of its code inlined into the kernel costs more than the call: each inlined
    copy adds ~10 s to the kernel's first compile (on a fresh install, before the first
    measurement and the test suite). The quasi-static lever (one contact step per sample,
    ~10 % slower this way) and the exact integrator's remainder sub-steps call it; the BDF2
    sub-step loop, the default's costly path, inlines it."""
    return _contact_mdr(s_eff, s_eff0, kk, adhesion, geo, cum, mat, vmat, vinv, e_eff, el,
                        glob, scratch, state)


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


@njit(cache=True)
def _filter_step(u0, u1, x, ch, phi, g1, g2, cvec, xs):
    """One step of the AI anti-alias filter for channel ch (state x[ch] updated in place; xs
    scratch of the filter order) for an input going linearly from u0 to u1; returns the
    output at the end of the step."""
    nf = x.shape[1]
    for i in range(nf):
        xs[i] = x[ch, i]
    y = 0.0
    for i in range(nf):
        acc = g1[i] * u0 + g2[i] * u1
        for j in range(nf):
            acc += phi[i, j] * xs[j]
        x[ch, i] = acc
        y += cvec[i] * acc
    return y


@njit(cache=True)
def _filter_weights(n_sub, phi, g1, g2):
    """The AI filter over one sample of n_sub sub-steps as weights on its sub-step inputs: the
    recursion x <- Phi x + G1 u_j-1 + G2 u_j (j = 0 .. n_sub-1, u_-1 the last input of the
    previous sample) composed, x_end = M x_start + sum_j W[j + 1] u_j. Returns (M, W)."""
    nf = phi.shape[0]
    m = np.eye(nf)
    w = np.zeros((n_sub + 1, nf))
    tmp = np.empty(nf)
    for j in range(n_sub):
        # one more step: every earlier weight and M are multiplied by Phi
        for q in range(j + 1):
            for i in range(nf):
                acc = 0.0
                for e in range(nf):
                    acc += phi[i, e] * w[q, e]
                tmp[i] = acc
            for i in range(nf):
                w[q, i] = tmp[i]
        for i in range(nf):
            w[j, i] += g1[i]
            w[j + 1, i] = g2[i]
        mm = np.empty((nf, nf))
        for i in range(nf):
            for q in range(nf):
                acc = 0.0
                for e in range(nf):
                    acc += phi[i, e] * m[e, q]
                mm[i, q] = acc
        m[:, :] = mm
    return m, w


@njit(cache=True)
def _exact_substep(tab, e, y, q, nl, nq, u, s0, s1, r0, drift, yt):
    """Linear part of one exact (sub-)step with table entry e (params.exact_tables): yt = the
    lever + filter + relaxation state at the step end without the remainder's end value (its
    response column is tab[e, :, nl + nq + 4]) and without the thermal noise."""
    c_u = nl + nq
    for i in range(nl):
        acc = (tab[e, i, c_u] * u + tab[e, i, c_u + 1] * s0 + tab[e, i, c_u + 2] * s1
               + tab[e, i, c_u + 3] * r0 + tab[e, i, c_u + 5] * drift)
        for c in range(nl):
            acc += tab[e, i, c] * y[c]
        for c in range(nq):
            acc += tab[e, i, nl + c] * q[c]
        yt[i] = acc


@njit(cache=True)
def _exact_noise(tab, e, y, nl, nq, noise, n, rows, ex_out):
    """The thermal noise of a sample (entry e's exact covariance over it) into y[:rows];
    its normals: noise columns 1, 2 (the quasi-static lever's), then 5 on. Returns what it
    moved X~ (m) and X~' (m/s) by."""
    c_s = nl + nq + 6
    n_s = tab.shape[2] - c_s
    dx, dv = 0.0, 0.0
    for i in range(rows):
        acc = tab[e, i, c_s] * noise[n, 1] + tab[e, i, c_s + 1] * noise[n, 2]
        for c in range(2, n_s):
            acc += tab[e, i, c_s + c] * noise[n, 3 + c]
        y[i] += acc
        dx += ex_out[0, i] * acc
        dv += ex_out[1, i] * acc
    return dx, dv


@njit(cache=True)
def _exact_entry(kidx, state, sc, ex_kc, mdr, shape, c1, res, mdr_gcum, mdr_glob):
    """The stiffness table entry for the next (sub-)step: the contact's tangent stiffness
    (2 a E*(0), in series with the dropped modes) to the nearest grid point, kept while
    within 3/4 of a grid step of the current one; 0 (k' = 0) out of contact."""
    if state[S_CONTACT] == 0.0:
        return 0
    j0 = sc[P.P_EXACT_J0]
    if mdr:
        kc = 2.0 * sc[P.P_EXACT_E0] * mdr_gcum[0, int(mdr_glob[0])]
    elif shape == 0:
        kc = 1.5 * math.sqrt(max(state[S_INDENT], 0.0)) / (c1 * j0)
    elif shape == 2:
        kc = 2.0 * state[S_INDENT] / (c1 * j0)
    else:
        kc = 2.0 * state[S_CONTACT_A] / (c1 * j0)
    kt = kc / (1.0 + kc * res)
    lr = math.log(P.EXACT_K_RATIO)
    n_grid = ex_kc.shape[0] - 1
    k_lo = sc[P.P_SPRING] * P.EXACT_K_MIN  # entry 1; entry i: k_lo EXACT_K_RATIO^(i - 1)
    if kidx > 0 and ex_kc[kidx, 5] < kt < ex_kc[kidx, 6]:
        return kidx
    if kt <= k_lo:
        return 1
    new = 1 + int(math.floor(math.log(kt / k_lo) / lr + 0.5))
    return min(new, n_grid - 1)


@njit(cache=True)
def _exact_sample(n, noise, sc, beam, ex_tab, ex_kc, ex_pz, ex_out, pend, u_prev, st_prev,
                  st_now, drift, tip_side, mdr, shape, c1, tip_r, jeff_sub, adhesion,
                  sub_a, sub_b, sub_c, prony_j, prony_x, tip_b, tip_cot,
                  mdr_g, mdr_gcum, mdr_mat, mdr_v, mdr_vinv, mdr_eeff, mdr_el, mdr_glob,
                  mdr_scratch, state, beam_x, filt_x, filtered, work, q_start, bk_state,
                  bk_el, bk_glob, bk_prony):
    """One sample of the oscillator lever by the exact integrator (params.exact_tables): the
    lever's modes, the contact's linear spring k' of the current table entry and the
    deflection filter exactly; the contact's remainder R = F - k' (s - X~) linear over each of
    the M sub-steps, its end value solved with the contact law (an out-of-contact sample that
    cannot touch: one whole-sample step). Returns (deflection m, detected m, tip force N,
    indentation m, in contact, filtered deflection m)."""
    n_beam = beam.shape[0]
    nl = ex_tab.shape[1]
    nq = ex_pz.shape[1]
    ms = int(sc[P.P_EXACT_M])
    free_e = ex_tab.shape[0] - 1  # the whole-sample entry; contact entries 0 .. free_e - 1
    rigid, res, res_slope = sc[P.P_BEAM_RIGID], sc[P.P_BEAM_RES], sc[P.P_BEAM_RES_SLOPE]
    i_arm, n_arm = int(ex_out[6, 0]), int(ex_out[6, 1])  # the contact's relaxation states
    y = work[0]
    yt = work[1]
    q = work[2]
    q0 = work[3]
    for i in range(n_beam):
        y[2 * i] = beam_x[i, 0]
        y[2 * i + 1] = beam_x[i, 1]
    n_f = i_arm - 2 * n_beam
    for i in range(n_f):
        y[2 * n_beam + i] = filt_x[0, i]
    for i in range(n_arm):
        y[i_arm + i] = state[S_EX_W + i]
    for i in range(nq):  # the piezo at the interval start
        acc = ex_pz[2, i, nq] * u_prev
        for c in range(nq):
            acc += ex_pz[2, i, c] * pend[c]
        q0[i] = acc
        q_start[i] = acc
    kidx = int(state[S_EX_K])
    f_prev = state[S_EX_F]
    gap_prev = state[S_EX_GAP]
    gd_prev = state[S_EX_GD]
    force, h, contact = 0.0, 0.0, False
    done = False
    b_end = 0.0
    if kidx == 0 and state[S_CONTACT] == 0.0:
        # out of contact: the whole sample in one step, kept unless the tip can touch at its end
        _exact_substep(ex_tab, free_e, y, q0, nl, nq, u_prev, st_prev, st_now, f_prev, drift,
                       yt)
        _exact_noise(ex_tab, free_e, yt, nl, nq, noise, n, i_arm, ex_out)
        z_end, b_end, zv_end, bv_end = 0.0, 0.0, 0.0, 0.0
        for i in range(nq):
            acc = ex_pz[1, i, nq] * u_prev
            for c in range(nq):
                acc += ex_pz[1, i, c] * q0[c]
            q[i] = acc
            z_end += ex_out[2, i] * acc
            b_end += ex_out[3, i] * acc
            zv_end += ex_out[4, i] * acc
            bv_end += ex_out[5, i] * acc
        xl = rigid * b_end
        xv = rigid * bv_end
        for i in range(nl):
            xl += ex_out[0, i] * yt[i]
            xv += ex_out[1, i] * yt[i]
        s_full = st_now if tip_side else st_now + z_end
        sv = (st_now - st_prev) / (sc[P.P_SUBSTEP_DT] * sc[P.P_SUBSTEPS])
        if not tip_side:
            sv += zv_end
        if s_full - xl <= 0.0:  # (k' = 0: s_eff is the gap)
            done = True
            for i in range(i_arm):
                y[i] = yt[i]
            for i in range(n_arm):  # no contact: its relaxation states rest (touch at g = 0)
                y[i_arm + i] = 0.0
            for _ in range(ms):  # the contact's clock runs on at its sub-step
                if mdr:
                    mdr_idle(mdr_mat, mdr_glob)
                else:
                    _contact_none(sub_a, sub_b, sub_c, prony_x, state)
            state[S_FORCE] = 0.0
            state[S_INDENT] = 0.0
            f_prev = 0.0
            gap_prev = s_full - xl
            gd_prev = sv - xv  # the gap's rate: an inelastic touch next takes it out
    if not done:
        for i in range(nq):
            q[i] = q0[i]
        c_r1 = nl + nq + 4
        hc = ms / (sc[P.P_SUBSTEP_DT] * sc[P.P_SUBSTEPS])  # 1 / sub-step (1/s)
        for j in range(ms):
            # a touch: the sub-step once more with the touching contact's entry (its linear
            # contact holds the tip from the sub-step's start: inelastic, as the BDF2
            # kernel's L-stable step; the remainder alone, linear over the sub-step, would
            # bounce it off with energy gained)
            released = False
            for attempt in range(3):
                if kidx == 0 and attempt == 0:
                    bk_state[:] = state
                    bk_el[:, :] = mdr_el
                    bk_glob[:] = mdr_glob
                    bk_prony[:] = prony_x
                kp, cd = ex_kc[kidx, 0], ex_kc[kidx, 1]
                cr, crv = ex_kc[kidx, 2], ex_kc[kidx, 3]
                den = 1.0 - ex_kc[kidx, 4]
                cc = cr / den + res
                kk = 1.0 / cc
                s0 = st_prev + (j / ms) * (st_now - st_prev)
                s1 = st_prev + ((j + 1.0) / ms) * (st_now - st_prev)
                f_lin = kp * gap_prev + cd * gd_prev
                for i in range(n_arm):
                    f_lin += ex_kc[kidx, 7 + i] * y[i_arm + i]
                r0 = f_prev - f_lin
                _exact_substep(ex_tab, kidx, y, q, nl, nq, u_prev, s0, s1, r0, drift, yt)
                z_end, b_end, zv_end, bv_end = 0.0, 0.0, 0.0, 0.0
                for i in range(nq):
                    acc = ex_pz[0, i, nq] * u_prev
                    for c in range(nq):
                        acc += ex_pz[0, i, c] * q[c]
                    q0[i] = acc
                for i in range(nq):
                    z_end += ex_out[2, i] * q0[i]
                    b_end += ex_out[3, i] * q0[i]
                    zv_end += ex_out[4, i] * q0[i]
                    bv_end += ex_out[5, i] * q0[i]
                xl = rigid * b_end
                xv = rigid * bv_end
                for i in range(nl):
                    xl += ex_out[0, i] * yt[i]
                    xv += ex_out[1, i] * yt[i]
                sv = (s1 - s0) * hc
                if tip_side:
                    s_full = s1
                else:
                    s_full = s1 + z_end
                    sv += zv_end
                gap_lin = s_full - xl
                gd_lin = sv - xv
                f_lin = kp * gap_lin + cd * gd_lin
                for i in range(n_arm):
                    f_lin += ex_kc[kidx, 7 + i] * yt[i_arm + i]
                s_eff = gap_lin + cr * f_lin / den
                if released:  # the contact law has released the tip in this sub-step already
                    f_j, h_j, c_j = 0.0, 0.0, False
                elif mdr:
                    if s_eff > 0.0 or state[S_CONTACT] != 0.0:
                        f_j, h_j, c_j = _contact_mdr_call(
                            s_eff + adhesion * cc, s_eff, kk, adhesion, mdr_g, mdr_gcum, mdr_mat,
                            mdr_v, mdr_vinv, mdr_eeff, mdr_el, mdr_glob, mdr_scratch, state)
                    else:
                        mdr_idle(mdr_mat, mdr_glob)
                        state[S_FORCE] = 0.0
                        state[S_INDENT] = 0.0
                        f_j, h_j, c_j = 0.0, 0.0, False
                elif s_eff > 0.0 or state[S_CONTACT] != 0.0:
                    f_j, h_j, c_j = _contact_general(s_eff + adhesion * cc, s_eff, kk, shape, c1,
                                                     tip_r, jeff_sub, adhesion, sub_a, sub_b, sub_c,
                                                     prony_j, prony_x, state, tip_b, tip_cot)
                else:
                    _contact_none(sub_a, sub_b, sub_c, prony_x, state)
                    f_j, h_j, c_j = 0.0, 0.0, False
                if attempt == 0 and kidx == 0 and c_j:
                    new = _exact_entry(kidx, state, sc, ex_kc, mdr, shape, c1, res, mdr_gcum,
                                       mdr_glob)
                    if new > 0:
                        state[:] = bk_state
                        mdr_el[:, :] = bk_el
                        mdr_glob[:] = bk_glob
                        prony_x[:] = bk_prony
                        if ex_kc[new, 1] > 0.0:
                            # a stiff contact whose mode the sub-step does not resolve (the
                            # entry has a dashpot): an inelastic touch at the sub-step's
                            # start. The contact's impulse brings the tip to the surface's
                            # rate (the same on every mode of the one generalised mass) and
                            # the lever by its static response onto the surface (every mode
                            # by its compliance); the stiff linear contact then starts
                            # relaxed, the remainder from 0. From the tip above (or in) the
                            # surface instead, the remainder cancelling the spring's start
                            # force changes by ~k' g over the sub-step and pumps a
                            # chattering tip up at every touch.
                            comp = 0.0
                            for i in range(n_beam):
                                comp += 1.0 / beam[i, B_K]
                            for i in range(n_beam):
                                y[2 * i] += gap_prev / (comp * beam[i, B_K])
                                y[2 * i + 1] += gd_prev / n_beam
                            gap_prev, gd_prev, f_prev = 0.0, 0.0, 0.0
                        kidx = new
                        continue
                if kidx > 0 and not c_j:
                    # a contact entry's step that ends without contact (a pull-off, or a touch
                    # that did not take): its stiff linear contact, held to no force at the end
                    # by the remainder alone, takes a remainder of ~F_lin / (1 - beta) (beta
                    # -> 1 for a stiff contact: 100-1000x F_lin) and kicks the tip off with
                    # energy gained. The sub-step once more with the free entry instead, the
                    # contact law's state as it released the tip, the force linear from its
                    # start value to 0; from 0 where the entry's contact mode is not resolved
                    # (a dashpot: a stiff contact unloads within a fraction of the sub-step,
                    # the ramp's impulse would throw the light tip off).
                    released = True
                    if cd > 0.0:
                        f_prev = 0.0
                    kidx = 0
                    continue
                for i in range(nq):
                    q[i] = q0[i]
                r_new = (f_j - f_lin) / den
                for i in range(nl):
                    y[i] = yt[i] + ex_tab[kidx, i, c_r1] * r_new
                if kidx == 0:
                    for i in range(n_arm):
                        y[i_arm + i] = 0.0
                f_prev = f_j
                gap_prev = gap_lin - cr * r_new
                gd_prev = gd_lin - crv * r_new
                if c_j:
                    contact = True
                force, h = f_j, h_j
                kidx = _exact_entry(kidx, state, sc, ex_kc, mdr, shape, c1, res, mdr_gcum,
                                    mdr_glob)
                break
    if not done:
        # the noise moves the lever: the gap and its rate at the sample's end follow
        dx, dv = _exact_noise(ex_tab, kidx, y, nl, nq, noise, n, nl, ex_out)
        gap_prev -= dx
        gd_prev -= dv
    state[S_EX_K] = kidx
    state[S_EX_F] = f_prev
    state[S_EX_GAP] = gap_prev
    state[S_EX_GD] = gd_prev
    for i in range(n_beam):
        beam_x[i, 0] = y[2 * i]
        beam_x[i, 1] = y[2 * i + 1]
    y_d = 0.0
    for i in range(n_f):
        filt_x[0, i] = y[2 * n_beam + i]
    for i in range(n_arm):
        state[S_EX_W + i] = y[i_arm + i]
    x_t = 0.0
    det = res_slope * force
    for i in range(n_beam):
        x_t += y[2 * i]
        det += beam[i, B_SIGMA] * (y[2 * i] - beam[i, B_GAMMA] * b_end)
    x_t += rigid * b_end + res * force
    return x_t - b_end, det, force, h, contact, y_d


@njit(cache=True, nogil=True)
def _step_general(ao, noise, sc, hyst_r, hyst_w, mode_phi, mode_gamma, mode_weight,
               cant_phi, cant_chol, prony_a, prony_b, prony_c, prony_j,
               sub_a, sub_b, sub_c, filt_phi, filt_g1, filt_g2, filt_c, filt_xss,
               beam, beam_phi, beam_chol, mdr_g, mdr_gcum, mdr_mat, mdr_v, mdr_vinv,
               ex_tab, ex_kc, ex_pz, ex_out, ex_zf,
               state, hyst_y, mode_x, prony_x, delay, filt_x, beam_x, mdr_el, mdr_glob,
               mdr_scratch,
               stage_velocity, stage_target, stop_deflection, abort_code,
               out_ai, out_zs, out_z, out_force, out_indent, out_defl, flags):
    """Advance the plant over len(ao) samples.

    ao: AO volts (float64[n]); noise: standard normals (float64[n, 5 + G]: sensor, thermal x2,
    drift, z sensor, then G thermal-force draws per sample, one per group of P_THERMAL_HOLD of
    the oscillator's S sub-steps); sc: scalar parameters (see params.P_*) followed by the
    piezo's sub-step table (params.piezo_substeps); sub_a/b/c: Prony coefficients per sub-step;
    filt_*: the AI anti-alias filter (params.anti_alias_filter); state, hyst_y, mode_x,
    prony_x, delay, filt_x (2 channels x filter order), beam_x, mdr_el, mdr_glob: plant state,
    updated in place; mdr_scratch: the MDR step's work space (3 n + 1, n its terms). The
    coarse stage moves at stage_velocity (m/sample, signed) until it reaches stage_target (m),
    or, while moving up, until the measured deflection reaches stop_deflection (m); the sample
    index of that stop goes to flags. A deflection AI code with |code| > abort_code ends the
    block after that sample (tip crash).
    Outputs per sample: AI codes of deflection and z sensor, piezo z (m), tip-sample force on
    the tip (N, adhesion included), indentation (m), true deflection (m).
    """
    ao_lsb, ao_lo, ao_hi = sc[P.P_AO_LSB], sc[P.P_AO_CODE_MIN], sc[P.P_AO_CODE_MAX]
    ai_lsb, ai_lo, ai_hi = sc[P.P_AI_LSB], sc[P.P_AI_CODE_MIN], sc[P.P_AI_CODE_MAX]
    gain, w0 = sc[P.P_GAIN], sc[P.P_HYST_LINEAR]
    creep_f, creep_decay = sc[P.P_CREEP_FRACTION], sc[P.P_CREEP_DECAY]
    log_creep, log_creep_ref = sc[P.P_LOG_CREEP], sc[P.P_LOG_CREEP_REF]
    z_drift_rate, z_drift_step = sc[P.P_Z_DRIFT_RATE], sc[P.P_Z_DRIFT_STEP]
    z_drift_on = z_drift_rate != 0.0 or z_drift_step != 0.0
    zs_nonlin = sc[P.P_ZSENSOR_NONLIN]
    k, invols = sc[P.P_SPRING], sc[P.P_INVOLS]
    sensor_rms, drift_step = sc[P.P_SENSOR_NOISE], sc[P.P_DRIFT_STEP]
    height, c1, jeff = sc[P.P_SITE_HEIGHT], sc[P.P_C1], sc[P.P_JEFF]
    zs_gain, zs_rms = sc[P.P_ZSENSOR_GAIN], sc[P.P_ZSENSOR_NOISE]
    oscillator = sc[P.P_OSCILLATOR] != 0.0
    tip_side = sc[P.P_ACTUATES_TIP] != 0.0
    shape = int(sc[P.P_SHAPE])
    tip_r, adhesion = sc[P.P_TIP_RADIUS], sc[P.P_ADHESION]
    tip_b, tip_cot = sc[P.P_TIP_B], sc[P.P_TIP_COT]
    mdr = sc[P.P_MDR] != 0.0
    mdr_eeff = sc[P.P_MDR_EEFF]
    exact_on = sc[P.P_EXACT] != 0.0
    ex_work = np.zeros((4, max(ex_tab.shape[1], ex_pz.shape[1])))
    pend = np.zeros(2 * mode_weight.shape[0])  # piezo mode states at the sample instant
    nq_ex = ex_pz.shape[1]
    ex_qs = np.zeros(nq_ex)  # the piezo state at the interval start
    # the contact's state before a touching sub-step (_exact_sample redoes it when stiff)
    bk_state, bk_el = np.empty_like(state), np.empty_like(mdr_el)
    bk_glob, bk_prony = np.empty_like(mdr_glob), np.empty_like(prony_x)
    n_sub = int(sc[P.P_SUBSTEPS])
    hold = int(sc[P.P_THERMAL_HOLD])
    jeff_sub = sc[P.P_JEFF_SUB]
    filtered = sc[P.P_FILTER] != 0.0
    # BDF2 with constant sub-step hs (s): v1 = alpha x1 - bx, a1 = alpha v1 - bv
    alpha = 1.5 / sc[P.P_SUBSTEP_DT]
    half_inv_h = 0.5 / sc[P.P_SUBSTEP_DT]
    # the lever's modes (params.beam_table): one for the point mass, three for the beam
    n_beam = beam.shape[0]
    rigid, res_slope = sc[P.P_BEAM_RIGID], sc[P.P_BEAM_RES_SLOPE]
    inv_k_eff = sc[P.P_BEAM_RES]
    for m in range(n_beam):
        inv_k_eff += beam[m, B_INV_KEFF]
    k_eff = 1.0 / inv_k_eff
    n_groups = (n_sub + hold - 1) // hold
    rhs_m = np.zeros(n_beam)
    bx_m = np.zeros(n_beam)
    adh_shift = adhesion / k_eff
    adh_shift_qs = adhesion / k
    n_delay = delay.shape[0]
    n_hyst = hyst_r.shape[0]
    n_modes = mode_weight.shape[0]
    n_filt = filt_x.shape[1]
    scratch = np.empty(n_filt)
    moving = stage_velocity != 0.0
    if oscillator and filtered and not exact_on:
        # both AI channels: the filter's sub-step recursion composed over the sample as
        # weights on the sub-step inputs (the tip's deflection, the piezo's exact path)
        filt_md, filt_wd = _filter_weights(n_sub, filt_phi, filt_g1, filt_g2)
    else:
        filt_md, filt_wd = np.eye(n_filt), np.zeros((n_sub + 1, n_filt))
    zsub = np.zeros(n_sub)  # piezo z at the end of each sub-step of the sample (m)
    fa = np.empty(n_filt)  # deflection filter: input-driven part over the sample
    fb = np.empty(n_filt)  # deflection filter: state at the sample start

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
        if log_creep != 0.0:
            # logarithmic creep: one first-order lag per decade, their sum ~ log10(t)
            # (params.log_creep_terms: the gain holds P_LOG_CREEP_REF after a step)
            acc = 0.0
            for i in range(P.LOG_CREEP_TERMS):
                ci = state[S_LOG_CREEP + i] + sc[P.P_LOG_CREEP_DECAY + i] * (
                    hy - state[S_LOG_CREEP + i])
                state[S_LOG_CREEP + i] = ci
                acc += ci
            z_in += log_creep * (acc - log_creep_ref * hy)
        # tip-sample vertical drift: a constant rate and a random walk (the surface moves)
        if z_drift_on:
            state[S_Z_DRIFT] += z_drift_rate + z_drift_step * noise[n, noise.shape[1] - 1]

        z = 0.0
        zd = 0.0
        if oscillator and not exact_on:
            for j in range(n_sub):
                zsub[j] = 0.0
        if oscillator:
            u_prev = state[S_ZIN_PREV]
        for m in range(n_modes):
            p0 = mode_x[m, 0]
            p1 = mode_x[m, 1]
            z += mode_weight[m] * p0
            zd += mode_weight[m] * p1
            if exact_on:
                pend[2 * m] = p0
                pend[2 * m + 1] = p1
            if oscillator and not exact_on:
                # the exact piezo path over the last sample interval (input u_prev held):
                # per sub-step, weights on this mode's state at its end (params.piezo_substeps)
                t0 = P.P_PIEZO_TABLE + 3 * m
                for j in range(n_sub):
                    t = t0 + 3 * n_modes * j
                    zsub[j] += sc[t] * p0 + sc[t + 1] * p1 + sc[t + 2] * u_prev
            mode_x[m, 0] = mode_phi[m, 0, 0] * p0 + mode_phi[m, 0, 1] * p1 + mode_gamma[m, 0] * z_in
            mode_x[m, 1] = mode_phi[m, 1, 0] * p0 + mode_phi[m, 1, 1] * p1 + mode_gamma[m, 1] * z_in
        state[S_Z_PIEZO] = z
        state[S_ZIN_PREV] = z_in

        if moving:
            sz = state[S_STAGE_Z] + stage_velocity
            if (stage_velocity > 0.0 and sz >= stage_target) or (
                    stage_velocity < 0.0 and sz <= stage_target):
                sz = stage_target
                moving = False
                if flags[F_STAGE_STOP] < 0:
                    flags[F_STAGE_STOP] = n
            state[S_STAGE_Z] = sz
        state[S_DRIFT] += drift_step * noise[n, 3]
        y_d = 0.0
        y_z = 0.0

        if not oscillator:
            s = state[S_STAGE_Z] + height + state[S_Z_DRIFT] + z  # surface above the free tip
            if mdr:
                force, h, contact = _contact_mdr_call(s + adh_shift_qs, s, k, adhesion, mdr_g,
                                                      mdr_gcum, mdr_mat, mdr_v, mdr_vinv,
                                                      mdr_eeff, mdr_el, mdr_glob, mdr_scratch,
                                                      state)
            elif adhesion == 0.0 and shape == 0:
                force, h, contact = _contact(s, k, c1, jeff, prony_a, prony_b, prony_c,
                                             prony_j, prony_x, state)
            else:
                force, h, contact = _contact_general(s + adh_shift_qs, s, k, shape, c1, tip_r,
                                                     jeff, adhesion, prony_a, prony_b, prony_c,
                                                     prony_j, prony_x, state, tip_b, tip_cot)
            if contact:
                # massless in contact: every mode at its static share, the detector reads the
                # static shape (its calibration), F/k
                defl = force / k
                det = defl
                for m in range(n_beam):
                    beam_x[m, 0] = force / beam[m, B_K]
                    beam_x[m, 1] = 0.0
                flags[F_CONTACT_SAMPLES] += 1
            else:
                # free lever: each mode's exact thermal discretisation (params.free_cantilever)
                defl = 0.0
                det = 0.0
                for m in range(n_beam):
                    d0 = beam_x[m, 0]
                    v0 = beam_x[m, 1]
                    ca = 1 if m == 0 else 5 + 2 * (m - 1)
                    e1 = noise[n, ca]
                    e2 = noise[n, 2 if m == 0 else ca + 1]
                    beam_x[m, 0] = (beam_phi[m, 0, 0] * d0 + beam_phi[m, 0, 1] * v0
                                    + beam_chol[m, 0, 0] * e1)
                    beam_x[m, 1] = (beam_phi[m, 1, 0] * d0 + beam_phi[m, 1, 1] * v0
                                    + beam_chol[m, 1, 0] * e1 + beam_chol[m, 1, 1] * e2)
                    defl += d0
                    det += beam[m, B_SIGMA] * d0
            if filtered:
                u_d = det + state[S_DRIFT]
                if state[S_FILT_INIT] == 0.0:
                    state[S_FILT_INIT] = 1.0
                    state[S_FU0], state[S_FU1] = u_d, z
                    for i in range(n_filt):
                        filt_x[0, i] = filt_xss[i] * u_d
                        filt_x[1, i] = filt_xss[i] * z
                y_d = _filter_step(state[S_FU0], u_d, filt_x, 0, filt_phi, filt_g1, filt_g2,
                                   filt_c, scratch)
                y_z = _filter_step(state[S_FU1], z, filt_x, 1, filt_phi, filt_g1, filt_g2,
                                   filt_c, scratch)
                state[S_FU0], state[S_FU1] = u_d, z
        else:
            # The lever is a set of damped modes (one for the point mass, the beam's flexural
            # modes; absolute modal coordinates y_m, m, up; params.beam_table); the piezo moves
            # the sample surface (s) or the cantilever base (b = -z). Between samples the piezo
            # follows its exact path (zsub, the modes driven by the held input), the coarse
            # stage a straight line.
            st_now = state[S_STAGE_Z] + height + state[S_Z_DRIFT]
            if state[S_OSC_INIT] == 0.0:
                state[S_OSC_INIT] = 1.0
                for j in range(n_sub):  # no interval before power-up: the piezo rests at z
                    zsub[j] = z
                state[S_ST_PREV], state[S_ZD_PREV], state[S_Z_PREV] = st_now, zd, z
                for m in range(n_beam):  # each mode at rest on the base: y = gamma b
                    g = beam[m, B_GAMMA]
                    beam_x[m, 0] = beam_x[m, 2] = -g * z if tip_side else 0.0
                    beam_x[m, 1] = beam_x[m, 3] = -g * zd if tip_side else 0.0
                if filtered:
                    state[S_FILT_INIT] = 1.0
                    state[S_FU0], state[S_FU1] = state[S_DRIFT], z
                    for i in range(n_filt):
                        filt_x[0, i] = filt_xss[i] * state[S_DRIFT]
                        filt_x[1, i] = filt_xss[i] * z
            st_prev = state[S_ST_PREV]
            contact = False
            force = 0.0
            h = 0.0
            x1 = 0.0
            det1 = 0.0
            bj = 0.0
            drift = state[S_DRIFT]
            u0 = state[S_FU0]
            if filtered:
                for i in range(n_filt):
                    fa[i] = filt_wd[0, i] * u0  # input-driven part of the filter state
            if exact_on:
                x1, det1, force, h, contact, _ = _exact_sample(
                    n, noise, sc, beam, ex_tab, ex_kc, ex_pz, ex_out, pend, u_prev, st_prev,
                    st_now, drift, tip_side, mdr, shape, c1, tip_r, jeff_sub, adhesion,
                    sub_a, sub_b, sub_c, prony_j, prony_x, tip_b, tip_cot,
                    mdr_g, mdr_gcum, mdr_mat, mdr_v, mdr_vinv, mdr_eeff, mdr_el, mdr_glob,
                    mdr_scratch, state, beam_x, filt_x, filtered, ex_work, ex_qs, bk_state,
                    bk_el, bk_glob, bk_prony)
            left = 0  # sub-steps the current thermal-force draw still holds
            col = 5
            for j in range(0 if exact_on else n_sub):
                th = (j + 1.0) / n_sub
                zj = zsub[j]
                stj = st_prev + th * (st_now - st_prev)
                if tip_side:
                    sj = stj
                    bj = -zj
                else:
                    sj = stj + zj
                if left == 0:
                    group = col
                    col += 1
                    left = hold
                left -= 1
                # every mode's BDF2 step: y1 = (rhs + F) / k_eff_m; the tip X = sum y + the
                # rigid remainder of the base + the dropped modes' static compliance times F,
                # so X = x_free + F / K with 1/K = sum 1/k_eff_m + residual
                x_free = rigid * bj
                for m in range(n_beam):
                    bxm = (4.0 * beam_x[m, 0] - beam_x[m, 2]) * half_inv_h
                    bvm = (4.0 * beam_x[m, 1] - beam_x[m, 3]) * half_inv_h
                    f_th = beam[m, B_THERMAL] * noise[n, group + m * n_groups]
                    rhs = (beam[m, B_KGAMMA] * bj + f_th
                           + beam[m, B_MASS] * (alpha * bxm + bvm) + beam[m, B_DAMP] * bxm)
                    rhs_m[m] = rhs
                    bx_m[m] = bxm
                    x_free += rhs * beam[m, B_INV_KEFF]
                s_eff0 = sj - x_free
                if mdr:
                    if s_eff0 > 0.0 or state[S_CONTACT] != 0.0:
                        f_j, h_j, c_j = _contact_mdr(s_eff0 + adh_shift, s_eff0, k_eff, adhesion,
                                                     mdr_g, mdr_gcum, mdr_mat, mdr_v,
                                                     mdr_vinv, mdr_eeff, mdr_el, mdr_glob,
                                                     mdr_scratch, state)
                    else:  # cannot touch: only the clock of the released elements advances
                        mdr_idle(mdr_mat, mdr_glob)
                        state[S_FORCE] = 0.0
                        state[S_INDENT] = 0.0
                        f_j, h_j, c_j = 0.0, 0.0, False
                elif s_eff0 > 0.0 or state[S_CONTACT] != 0.0:
                    f_j, h_j, c_j = _contact_general(s_eff0 + adh_shift, s_eff0, k_eff, shape,
                                                     c1, tip_r, jeff_sub, adhesion, sub_a, sub_b,
                                                     sub_c, prony_j, prony_x, state, tip_b,
                                                     tip_cot)
                else:  # cannot touch: _contact_general's result, without its solver code
                    _contact_none(sub_a, sub_b, sub_c, prony_x, state)
                    f_j, h_j, c_j = 0.0, 0.0, False
                x1 = x_free + f_j * inv_k_eff
                det1 = res_slope * f_j
                for m in range(n_beam):
                    y1 = (rhs_m[m] + f_j) * beam[m, B_INV_KEFF]
                    beam_x[m, 2] = beam_x[m, 0]
                    beam_x[m, 0] = y1
                    beam_x[m, 3] = beam_x[m, 1]
                    beam_x[m, 1] = alpha * y1 - bx_m[m]
                    det1 += beam[m, B_SIGMA] * (y1 - beam[m, B_GAMMA] * bj)
                if c_j:
                    contact = True
                force, h = f_j, h_j
                if filtered:
                    # deflection channel: its input depends on the dynamics, accumulated per
                    # sub-step; its output is read at the sample instant only
                    u_d = det1 + drift
                    for i in range(n_filt):
                        fa[i] += filt_wd[j + 1, i] * u_d
                    u0 = u_d
            if filtered and exact_on:  # the deflection filter is part of the exact system
                state[S_FU0] = det1 + drift
                y_d = 0.0
                for i in range(n_filt):
                    y_d += filt_c[i] * filt_x[0, i]
                # z channel: driven by the piezo path over the sample exactly (ex_zf), from
                # the piezo state at the interval start (ex_work[3], left by _exact_sample)
                y_z = 0.0
                for i in range(n_filt):
                    fb[i] = filt_x[1, i]
                for i in range(n_filt):
                    acc = ex_zf[i, n_filt + nq_ex] * u_prev
                    for c in range(n_filt):
                        acc += ex_zf[i, c] * fb[c]
                    for c in range(nq_ex):
                        acc += ex_zf[i, n_filt + c] * ex_qs[c]
                    filt_x[1, i] = acc
                    y_z += filt_c[i] * acc
                state[S_FU1] = z
            if filtered and not exact_on:
                state[S_FU0] = u0
                y_d = 0.0
                for i in range(n_filt):
                    fb[i] = filt_x[0, i]
                for i in range(n_filt):
                    acc = fa[i]
                    for q in range(n_filt):
                        acc += filt_md[i, q] * fb[q]
                    filt_x[0, i] = acc
                    y_d += filt_c[i] * acc
                # z channel: input the piezo's exact path over the sample (zsub)
                u0z = state[S_FU1]
                for i in range(n_filt):
                    fa[i] = filt_wd[0, i] * u0z
                for j in range(n_sub):
                    zj = zsub[j]
                    for i in range(n_filt):
                        fa[i] += filt_wd[j + 1, i] * zj
                y_z = 0.0
                for i in range(n_filt):
                    fb[i] = filt_x[1, i]
                for i in range(n_filt):
                    acc = fa[i]
                    for q in range(n_filt):
                        acc += filt_md[i, q] * fb[q]
                    filt_x[1, i] = acc
                    y_z += filt_c[i] * acc
                state[S_FU1] = z
            state[S_ST_PREV], state[S_ZD_PREV], state[S_Z_PREV] = st_now, zd, z
            defl = x1 - bj
            det = det1
            if contact:
                flags[F_CONTACT_SAMPLES] += 1
        state[S_DEFLECTION] = defl

        if filtered:
            measured = y_d + sensor_rms * noise[n, 0]
            z_read = y_z
        else:
            measured = det + sensor_rms * noise[n, 0] + state[S_DRIFT]
            z_read = z
        ai_code, ai_clipped = _quantize(measured / invols, ai_lsb, ai_lo, ai_hi)
        if ai_clipped:
            flags[F_AI_CLIPPED] += 1
        if moving and stage_velocity > 0.0 and measured >= stop_deflection:
            moving = False
            if flags[F_STAGE_STOP] < 0:
                flags[F_STAGE_STOP] = n

        z_read += zs_nonlin * z_read * z_read  # quadratic z-sensor nonlinearity
        zs_code, zs_clipped = _quantize((z_read + zs_rms * noise[n, 4]) / zs_gain, ai_lsb, ai_lo,
                                        ai_hi)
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


@njit(cache=True, nogil=True)
def _step_ideal(ao, noise, sc, hyst_r, hyst_w, mode_phi, mode_gamma, mode_weight,
                cant_phi, cant_chol, prony_a, prony_b, prony_c, prony_j,
                state, hyst_y, mode_x, prony_x, delay,
                stage_velocity, stage_target, stop_deflection, abort_code,
                out_ai, out_zs, out_z, out_force, out_indent, out_defl, flags):
    """The seed's idealisation (quasi-static cantilever in contact, paraboloid, no adhesion,
    no AI filter): the original per-sample step, kept separate so its compiled loop stays lean
    and its results bit-identical. Arguments as `step_block`."""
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


@njit(cache=True, nogil=True)
def step_block(ao, noise, sc, hyst_r, hyst_w, mode_phi, mode_gamma, mode_weight,
               cant_phi, cant_chol, prony_a, prony_b, prony_c, prony_j,
               sub_a, sub_b, sub_c, filt_phi, filt_g1, filt_g2, filt_c, filt_xss,
               beam, beam_phi, beam_chol, mdr_g, mdr_gcum, mdr_mat, mdr_v, mdr_vinv,
               ex_tab, ex_kc, ex_pz, ex_out, ex_zf,
               state, hyst_y, mode_x, prony_x, delay, filt_x, beam_x, mdr_el, mdr_glob,
               mdr_scratch,
               stage_velocity, stage_target, stop_deflection, abort_code,
               out_ai, out_zs, out_z, out_force, out_indent, out_defl, flags):
    """Advance the plant over len(ao) samples (arguments: `_step_general`). The idealised
    configuration runs `_step_ideal`, every other one `_step_general`."""
    if (sc[P.P_OSCILLATOR] == 0.0 and sc[P.P_FILTER] == 0.0 and sc[P.P_ADHESION] == 0.0
            and sc[P.P_SHAPE] == 0.0 and sc[P.P_BEAM] == 0.0 and sc[P.P_MDR] == 0.0
            and sc[P.P_LOG_CREEP] == 0.0 and sc[P.P_Z_DRIFT_RATE] == 0.0
            and sc[P.P_Z_DRIFT_STEP] == 0.0 and sc[P.P_ZSENSOR_NONLIN] == 0.0):
        return _step_ideal(ao, noise, sc, hyst_r, hyst_w, mode_phi, mode_gamma, mode_weight,
                           cant_phi, cant_chol, prony_a, prony_b, prony_c, prony_j,
                           state, hyst_y, mode_x, prony_x, delay,
                           stage_velocity, stage_target, stop_deflection, abort_code,
                           out_ai, out_zs, out_z, out_force, out_indent, out_defl, flags)
    # every array as a borrowed view (plant.borrow: no reference counting in the sub-step
    # loop, half the cost of a contact sub-step); the caller holds the arrays for the call
    b = borrowed
    _step_general(b(ao), b(noise), b(sc), b(hyst_r), b(hyst_w), b(mode_phi), b(mode_gamma),
                  b(mode_weight), b(cant_phi), b(cant_chol), b(prony_a), b(prony_b), b(prony_c),
                  b(prony_j), b(sub_a), b(sub_b), b(sub_c), b(filt_phi), b(filt_g1), b(filt_g2),
                  b(filt_c), b(filt_xss), b(beam), b(beam_phi), b(beam_chol), b(mdr_g),
                  b(mdr_gcum), b(mdr_mat), b(mdr_v), b(mdr_vinv), b(ex_tab), b(ex_kc), b(ex_pz),
                  b(ex_out), b(ex_zf), b(state), b(hyst_y), b(mode_x), b(prony_x), b(delay),
                  b(filt_x), b(beam_x), b(mdr_el), b(mdr_glob), b(mdr_scratch), stage_velocity,
                  stage_target, stop_deflection, abort_code, b(out_ai), b(out_zs), b(out_z),
                  b(out_force), b(out_indent), b(out_defl), b(flags))
    return flags
