"""Unilateral viscoelastic contact by the method of dimensionality reduction (MDR).

Popov & Hess (2015, Method of Dimensionality Reduction in Contact Mechanics and Friction) map
the frictionless axisymmetric contact of a rigid indenter of profile f(r) on a half-space onto
a row of independent 1D elements: element x carries the line force q(x) (N/m) under the
indentation u(x) = h - g(x) of the equivalent profile

    g(x) = |x| integral_0^|x| f'(r) / sqrt(x^2 - r^2) dr,

and the normal force is F = integral q dx over the contact (-a, a) = 2 integral_0^a q dx.
Elastic elements have q = E* u (E* = E / (1 - nu^2)), which gives Sneddon's solution for
every profile. Viscoelastic elements obey the material's law, q(t) = integral E*(t - s) du/ds ds
(E*(t) the relaxation modulus / (1 - nu^2)), and each one carries force only while
compressed (q > 0); a released element recovers freely (q = 0) and touches again when the
indenter reaches its depressed surface. Argatov & Popov (2016, ZAMM 96, 956) show this
reproduces Ting's (1966) solution, where the contact radius recedes, exactly: the
creep-form (Lee-Radok) relation holds only while it grows.

Realisation here (the kernel's functions below, numba; the material maths in `mdr_tables`):

- Element j spans (e_j, e_j+1) of width w_j, geometrically spaced on (0, x_max)
  (`element_grid`); the contact is the disc of the first n_c elements (a monotone profile:
  the contact stays a disc).
- In contact, u = h - g_j moves with h for every element alike, so an element's relaxation
  states are w_i = Z_i + d_ij: Z_i (one per Prony term rho_i of the relaxation modulus,
  E*(t) = E_inf + sum E_i exp(-t/rho_i)) driven by h, d_ij its own part, which only decays
  (by a_i = exp(-dt/rho_i) a step). The core in contact is therefore carried by the sums
  sum_j d_ij (one number per term): its cost does not grow with the number of elements in it.
  An element's own d is stored when it enters, with the step, and decayed when it is needed.
- Out of contact an element relaxes at q = 0; in creep form (states xi_i, J*(t) = J*_0 +
  sum J*_i exp(-t/tau_i)) that is xi_i(t) = xi_i(t_s) exp(-(t - t_s)/tau_i): stored with the
  step of separation and evaluated when needed. Entry and separation convert between the two
  realisations of the element (the same linear system; `mdr_tables`).
- Per step, element j is in contact iff h > theta_j = g_j - m_j / E_eff (m_j its memory,
  E_eff the step's instantaneous modulus), and F(h) = 2 E_eff sum_{j < n_c} w_j (h - theta_j):
  with the cantilever's F = K (s - h) one linear equation per trial n_c; n_c moves by one
  element until both boundary elements agree (F(h) is piecewise linear and increasing).

Time rule: the relaxation states are exact for u linear over a step (w <- a w + b du,
b = rho (1 - a) / dt), the free creep states for q = 0. Adhesion (DMT) acts at the call site.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# rows of the material table `mat` (R, n): per relaxation term i
M_A, M_B, M_E, M_DECAY = 0, 1, 2, 3  # exp(-dt/rho_i), rho_i (1-a_i)/dt, E_i (Pa), dt/rho_i
M_CDECAY, M_JSTAR, M_BR = 4, 5, 6  # dt/tau_i, J*_i (1/Pa), beta_i rho_i (conversion)
M_CALPHA = 7  # exp(-dt/tau_i)
M_LFREE = 8  # a free element's memory as a linear form in its creep states: m = L . xi
M_EA, M_EB = 9, 10  # E_i a_i, E_i b_i
N_MAT_ROWS = 11
# the global state `glob` (glob_size(n)): n_c, h (m), step count, then Z (n), the width-weighted
# sum of d (n), then the two boundary elements' own states at the current step (the last
# element in contact: its d; the first one out: its creep states), each after its index
G_NC, G_H, G_STEP, G_Z = 0, 1, 2, 3


def glob_size(n: int) -> int:
    """Length of the global MDR state for n relaxation terms."""
    return 5 + 4 * n


def profile(shape: str, x: np.ndarray, radius: float, half_angle_deg: float) -> np.ndarray:
    """MDR equivalent profile g(x) (m) of the tip shapes at x >= 0 (m).

    paraboloid f = r^2/(2R): g = x^2 / R; cone f = r cot(alpha): g = (pi/2) x cot(alpha);
    sphere f = R - sqrt(R^2 - r^2): g = (x/2) ln((R + x)/(R - x)) (x < R);
    sphero_cone (Briscoe's blunted cone, paraboloid cap meeting the cone at b = R cos alpha):
    g = x^2/R for x <= b, x [(x - sqrt(x^2 - b^2))/R + cot(alpha) (pi/2 - asin(b/x))] beyond.
    """
    x = np.asarray(x, dtype=float)
    cot = 1.0 / np.tan(np.radians(half_angle_deg))
    if shape == "paraboloid":
        return x * x / radius
    if shape == "cone":
        return 0.5 * np.pi * x * cot
    if shape == "sphere":
        return 0.5 * x * np.log((radius + x) / (radius - x))
    if shape == "sphero_cone":
        b = radius * np.cos(np.radians(half_angle_deg))
        xs = np.maximum(x, b)
        cone = xs * ((xs - np.sqrt(xs * xs - b * b)) / radius
                     + cot * (0.5 * np.pi - np.arcsin(np.minimum(b / xs, 1.0))))
        return np.where(x <= b, x * x / radius, cone)
    raise ValueError(f"unknown tip shape {shape!r}")


def element_grid(shape: str, radius: float, half_angle_deg: float, n: int,
                 max_depth: float) -> tuple[np.ndarray, np.ndarray]:
    """The element row: (geo (2, n): g_j (m) at the element centres and the widths w_j (m);
    cum (2, n + 1): cumulative sums of w_j and of w_j g_j).

    Elements are spaced geometrically from x_min = 1e-4 R (the first spans (0, x_min)) to
    x_max, the contact radius at the indentation `max_depth` (m; the sphere: at most
    0.999 R): the same relative resolution (~2.5 % of a for n = 400) for a sapphire contact
    of a nanometre and a PDMS contact of 100 nm. The discrete force 2 sum w_j q_j has a
    relative error of order (w/a)^2 against the continuous MDR integral.
    """
    from scipy.optimize import brentq

    hi = radius * (1 - 1e-9) if shape == "sphere" else 1e3 * max(radius, max_depth)
    if profile(shape, np.array([hi]), radius, half_angle_deg)[0] <= max_depth:
        x_max = hi
    else:
        x_max = brentq(lambda x: profile(shape, np.array([x]), radius, half_angle_deg)[0]
                       - max_depth, 1e-15, hi, xtol=1e-18)
    if shape == "sphere":
        x_max = min(x_max, 0.999 * radius)
    x_min = min(1e-4 * radius, 0.01 * x_max)
    edges = np.concatenate([[0.0], np.geomspace(x_min, x_max, n)])
    w = np.diff(edges)
    g = profile(shape, 0.5 * (edges[1:] + edges[:-1]), radius, half_angle_deg)
    geo = np.array([g, w])
    cum = np.array([np.concatenate([[0.0], np.cumsum(w)]),
                    np.concatenate([[0.0], np.cumsum(w * g)])])
    return geo, cum


def jkr_stretch(geo: np.ndarray, cum: np.ndarray, work: float, e_relaxed: float,
                e_eff: float) -> np.ndarray:
    """Adhesion in the MDR (Hess & Popov, JKR): an element at the contact edge a stays
    attached under tension up to q_crit(a) = sqrt(2 pi a w E*) (N/m), i.e. the threshold of
    element j drops by q_crit(a_j) / E_eff (a_j its outer edge; E* the relaxed modulus, the
    equilibrium limit; E_eff the step's modulus). Elastic: the JKR solution (pull-off
    1.5 pi R w for a paraboloid). Returns geo with that row (m) as geo[2]."""
    a = cum[0, 1:]
    return np.vstack([geo[:2], np.sqrt(2 * np.pi * a * work * e_relaxed) / e_eff])


def tabor_jkr_fraction(radius: float, work: float, e_star: float, z0: float) -> tuple[float,
                                                                                      float]:
    """Tabor parameter mu = (R w^2 / (E*^2 z0^3))^(1/3) and the share of the work of adhesion
    acting as JKR: 1 above mu = 5, 0 below mu = 0.1 (DMT), log-linear in between (the
    Johnson-Greenwood 1997 adhesion map's transition band); the rest acts as DMT."""
    if work <= 0.0:
        return 0.0, 0.0
    mu = (radius * work**2 / (e_star**2 * z0**3)) ** (1.0 / 3.0)
    share = float(np.clip(np.log(mu / 0.1) / np.log(50.0), 0.0, 1.0))
    return float(mu), share


def mdr_tables(j0: float, ji: np.ndarray, tau_i: np.ndarray, poisson: float,
               dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
    """The element law for step dt (s) from the creep compliance J(t) = J0 + sum Ji
    exp(-t/tau_i) (1/Pa): (mat (N_MAT_ROWS, n), V, V^-1 (n, n), E_inf (Pa), E_eff (Pa)).

    With J* = (1 - nu^2) J, an element in creep form has states xi_i' = (q - xi_i)/tau_i and
    u = J*(0) q - sum J*_i xi_i. Its inverse (input u, same states): xi' = A xi + B u,
    q = C xi + u / J*(0), A = -diag(1/tau) + (1/tau) J*^T / J*(0). A's eigenvalues are
    -1/rho_i (the relaxation times); with eta = V^-1 xi, eta_i = beta_i rho_i (u - w_i), w_i
    the relaxation states w_i' = -w_i/rho_i + u', and q = E_inf u + sum E_i w_i.
    """
    js = (1.0 - poisson**2) * np.asarray(ji, dtype=float)
    tau = np.asarray(tau_i, dtype=float)
    jg = (1.0 - poisson**2) * (j0 + float(np.sum(ji)))  # J*(0)
    n = tau.size
    mat = np.zeros((N_MAT_ROWS, n))
    if n == 0:
        return mat, np.zeros((0, 0)), np.zeros((0, 0)), 1.0 / jg, 1.0 / jg
    a_mat = -np.diag(1.0 / tau) + np.outer(1.0 / tau, js) / jg
    lam, vec = np.linalg.eig(a_mat)
    if np.max(np.abs(lam.imag)) > 1e-9 * np.max(np.abs(lam.real)) or np.any(lam.real >= 0):
        raise ValueError("creep compliance without a real, positive relaxation spectrum")
    order = np.argsort(lam.real)
    lam, vec = lam.real[order], vec.real[:, order]
    vinv = np.linalg.inv(vec)
    rho = -1.0 / lam
    beta = vinv @ (1.0 / tau) / jg
    gamma = (js / jg) @ vec * beta * rho
    e_i = -gamma
    e_inf = 1.0 / jg - float(np.sum(e_i))
    a = np.exp(-dt / rho)
    b = rho * (1.0 - a) / dt
    mat[M_A], mat[M_B], mat[M_E], mat[M_DECAY] = a, b, e_i, dt / rho
    mat[M_CDECAY], mat[M_JSTAR], mat[M_BR] = dt / tau, js, beta * rho
    mat[M_CALPHA] = np.exp(-dt / tau)
    mat[M_EA], mat[M_EB] = e_i * a, e_i * b
    # m = sum_i E_i (a_i w_i - b_i u), u = -J*.xi, w_i = u - (V^-1 xi)_i / (beta rho)_i
    ea, eb = e_i * a, e_i * b
    mat[M_LFREE] = -(ea.sum() - eb.sum()) * js - (ea / (beta * rho)) @ vinv
    return mat, vec, vinv, float(e_inf), float(e_inf + np.sum(e_i * b))


@njit(cache=True, inline='always')
def _free_state(j, mat, vinv, el, step, glob, out_w):
    """Free element j's (u, w) at `step` from its creep states stored at its separation:
    xi = xi_s exp(-(step - t_s) dt/tau) (or the boundary cache); u = -sum J*_i xi_i;
    w_i = u - (V^-1 xi)_i / (beta rho)_i. Writes w into out_w[:n], returns u (m)."""
    n = mat.shape[1]
    c_out = 4 + 2 * n + n
    if el[j, 0] < 0.0:
        for i in range(n):
            out_w[i] = 0.0
        return 0.0
    cached = glob[c_out] == j
    k = step - el[j, 0]
    u = 0.0
    for i in range(n):
        if cached:
            xi = glob[c_out + 1 + i]
        else:
            xi = el[j, 1 + i] * math.exp(-k * mat[M_CDECAY, i])
        out_w[n + i] = xi  # scratch: the decayed creep states
        u -= mat[M_JSTAR, i] * xi
    for i in range(n):
        eta = 0.0
        for q in range(n):
            eta += vinv[i, q] * out_w[n + q]
        out_w[i] = u - eta / mat[M_BR, i]
    return u


@njit(cache=True, inline='always')
def _theta(j, n_old, h_old, glob, geo, mat, vinv, el, step, e_eff, scratch):
    """Threshold theta_j (m) and memory m_j (Pa m) of element j for this step: in contact at
    the new step iff h > theta_j, with q_j = E_eff (h - theta_j)."""
    n = mat.shape[1]
    c_in = 3 + 2 * n
    m = 0.0
    if j < n_old:  # in contact: w = Z + d decayed since entry, u_old = h_old - g_j
        cached = glob[c_in] == j
        k = step - el[j, 0]
        u_old = h_old - geo[0, j]
        for i in range(n):
            if cached:
                d = glob[c_in + 1 + i]
            else:
                d = el[j, 1 + i] * math.exp(-k * mat[M_DECAY, i])
            m += mat[M_EA, i] * (glob[G_Z + i] + d) - mat[M_EB, i] * u_old
    elif el[j, 0] >= 0.0:  # released: m = L . xi, xi decayed since release (or the cache)
        c_out = 4 + 3 * n
        if glob[c_out] == j:
            for i in range(n):
                m += mat[M_LFREE, i] * glob[c_out + 1 + i]
        else:
            k = step - el[j, 0]
            for i in range(n):
                m += mat[M_LFREE, i] * el[j, 1 + i] * math.exp(-k * mat[M_CDECAY, i])
    return geo[0, j] - m / e_eff, m


@njit(cache=True, inline='always')
def mdr_step(s, kk, geo, cum, mat, vmat, vinv, e_eff, el, glob, scratch):
    """One step of the unilateral MDR contact against a spring kk (N/m) pressing with the
    surface at s (m above the free tip): returns (compressive force N, indentation m, n_c).
    geo, cum: `element_grid` (geo[2]: each element's adhesive stretch, `jkr_stretch`); state:
    el (N, 1 + n) per element [step stored (-1 untouched), values], glob (glob_size(n))."""
    n = mat.shape[1]
    n_el = geo.shape[1]
    n_old = int(glob[G_NC])
    h_old = glob[G_H]
    step = glob[G_STEP]
    c2 = 2.0 * e_eff
    # memory of the elements in contact at the old step (width-weighted), from the sums
    m_sum = 0.0
    d0 = G_Z + n
    w_old = cum[0, n_old]
    for i in range(n):
        m_sum += mat[M_E, i] * (mat[M_A, i] * (w_old * glob[G_Z + i] + glob[d0 + i])
                                - mat[M_B, i] * (w_old * h_old - cum[1, n_old]))
    nc = n_old
    h = s
    for _ in range(2 * n_el + 4):
        if nc > 0:
            theta_sum = cum[1, nc] - m_sum / e_eff  # sum of w_j theta_j
            h = (kk * s + c2 * theta_sum) / (kk + c2 * cum[0, nc])
        else:
            h = s
        if nc > 0:
            th_in, m_in = _theta(nc - 1, n_old, h_old, glob, geo, mat, vinv, el, step, e_eff,
                                 scratch)
            if h <= th_in - geo[2, nc - 1]:
                m_sum -= geo[1, nc - 1] * m_in
                nc -= 1
                continue
        if nc < n_el:
            th_out, m_out = _theta(nc, n_old, h_old, glob, geo, mat, vinv, el, step, e_eff,
                                   scratch)
            if h > th_out - geo[2, nc]:
                m_sum += geo[1, nc] * m_out
                nc += 1
                continue
        break
    force = kk * (s - h) if nc > 0 else 0.0
    # commit: separations, then the global states, then entries
    z0 = 2 * n  # scratch[z0 + i]: the new Z_i
    for i in range(n):
        scratch[z0 + i] = mat[M_A, i] * glob[G_Z + i] + mat[M_B, i] * (h - h_old)
    for j in range(nc, n_old):  # released: free update at q = 0, stored in creep form
        k = step - el[j, 0]
        u_old = h_old - geo[0, j]
        mj = 0.0
        for i in range(n):
            d = el[j, 1 + i] * math.exp(-k * mat[M_DECAY, i])
            glob[d0 + i] -= geo[1, j] * d
            w_i = glob[G_Z + i] + d
            scratch[i] = w_i
            mj += mat[M_E, i] * (mat[M_A, i] * w_i - mat[M_B, i] * u_old)
        u_new = -mj / e_eff
        for i in range(n):  # eta_i = beta rho (u - w_new), xi = V eta
            w_new = mat[M_A, i] * scratch[i] + mat[M_B, i] * (u_new - u_old)
            scratch[n + i] = mat[M_BR, i] * (u_new - w_new)
        for i in range(n):
            xi = 0.0
            for q in range(n):
                xi += vmat[i, q] * scratch[n + q]
            el[j, 1 + i] = xi
        el[j, 0] = step + 1.0
    for i in range(n):
        glob[d0 + i] *= mat[M_A, i]
    for j in range(n_old, nc):  # entered: w from its free state, d = w_new - Z_new
        u_old = _free_state(j, mat, vinv, el, step, glob, scratch)
        u_new = h - geo[0, j]
        for i in range(n):
            d = mat[M_A, i] * scratch[i] + mat[M_B, i] * (u_new - u_old) - scratch[z0 + i]
            el[j, 1 + i] = d
            glob[d0 + i] += geo[1, j] * d
        el[j, 0] = step + 1.0
    for i in range(n):
        glob[G_Z + i] = scratch[z0 + i]
    # the boundary elements' own states at the new step: decayed by one step when the same
    # element stays on the same side, else evaluated from its stored state
    c_in = 3 + 2 * n
    c_out = c_in + 1 + n
    new = step + 1.0
    j = nc - 1
    if j < 0:
        glob[c_in] = -1.0
    elif glob[c_in] == j and j < n_old:
        for i in range(n):
            glob[c_in + 1 + i] *= mat[M_A, i]
    else:
        for i in range(n):
            glob[c_in + 1 + i] = el[j, 1 + i] * math.exp(-(new - el[j, 0]) * mat[M_DECAY, i])
        glob[c_in] = j
    j = nc
    if j >= n_el:
        glob[c_out] = -1.0
    elif glob[c_out] == j and j >= n_old:
        for i in range(n):
            glob[c_out + 1 + i] *= mat[M_CALPHA, i]
    else:
        for i in range(n):
            glob[c_out + 1 + i] = (0.0 if el[j, 0] < 0.0 else
                                   el[j, 1 + i] * math.exp(-(new - el[j, 0]) * mat[M_CDECAY, i]))
        glob[c_out] = j
    glob[G_NC] = nc
    glob[G_H] = h
    glob[G_STEP] = new
    return force, (h if nc > 0 else 0.0), nc


@njit(cache=True, inline="always")
def mdr_idle(mat, glob):
    """A step without contact that cannot touch (the surface below the tip): the released
    elements' clock advances, the cached first free element decays (as `mdr_step` would)."""
    n = mat.shape[1]
    c_out = 4 + 3 * n
    if glob[c_out] >= 0.0:
        for i in range(n):
            glob[c_out + 1 + i] *= mat[M_CALPHA, i]
    glob[G_STEP] += 1.0
