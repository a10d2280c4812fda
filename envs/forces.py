"""Force and contact primitives shared by the physics kernels (MODEL.md §2.2-2.3).

The one-world kernel (``swarm_rl.envs.kernels``) and the lock-step kernel
(``swarm_rl.envs.lockstep``) both build on these numba functions and on the parameter record
:data:`PARAMS_DTYPE`; their results are bit-for-bit equal only while both evaluate every force
with the same operations in the same order, which is what keeping them here guarantees.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = [
    "PARAMS_FIELDS", "PARAMS_DTYPE", "STATIONARY", "FORWARD", "TURNING", "NBR_CAP", "OBS_CAP",
    "BRUTE_N", "pair_g", "pair_g_masked", "turn_cs", "turned", "bead_offset", "bead_range",
    "rod_frame", "rod_contact", "rod_obstacle", "rod_rod", "drive_force", "stop_reached",
    "rod_displacement", "rod_turn", "friction_clip", "friction_tolerance", "friction_converged", "friction_newton",
    "cell_coords", "cell_key",
]

# ---------------------------------------------------------------------------- parameter record
PARAMS_FIELDS = (
    ("dt", np.float64, "substep, s"),
    ("zeta", np.float64, "robot drag zeta_c (also the kernel strength eps)"),
    ("inv_zeta", np.float64, "1 / zeta"),
    ("dt_zeta", np.float64, "dt / zeta: mobility times dt"),
    ("zeta_par", np.float64, "rod drag along its axis"),
    ("zeta_perp", np.float64, "rod drag across its axis"),
    ("zeta_rot", np.float64, "rod rotational drag"),
    ("sigma", np.float64, "kernel cutoff sigma_c, um"),
    ("sigma2", np.float64, "sigma^2, um^2"),
    ("fmax", np.float64, "cap on the kernel scalar g"),
    ("eps12", np.float64, "12 eps of the kernel (eps = zeta_c)"),
    ("rcap2", np.float64, "squared distance beyond which the cap cannot bind, um^2"),
    ("d", np.float64, "bead spacing, um"),
    ("inv_d", np.float64, "1 / d"),
    ("c_beads", np.float64, "(n_beads - 1) / 2: the centre bead's index"),
    ("rod_len", np.float64, "first-to-last bead distance, um"),
    ("lim", np.float64, "rod_len / 2 + sigma: axial reach of a rod, um"),
    ("keep_t", np.float64, "1 - mu_t: kept fraction of the axial bead force"),
    ("mu_f", np.float64, "Coulomb friction coefficient along the rod"),
    ("rm", np.float64, "translational noise amplitude sqrt(2 D_t / dt), um/s"),
    ("rr", np.float64, "rotational noise amplitude while driven, rad/s"),
    ("rrs", np.float64, "rotational noise amplitude while stationary, rad/s"),
    ("s_par_fwd", np.float64, "noise along the heading, forward class, um/s"),
    ("s_par_turn", np.float64, "noise along the heading, turning class, um/s"),
    ("s_perp_turn", np.float64, "noise across the heading, turning class, um/s"),
    ("stop_d2", np.float64, "stop rule: squared forward distance, um^2 (inf: never)"),
    ("stop_a", np.float64, "stop rule: turned angle, rad (inf: never)"),
    ("rc2", np.float64, "squared Verlet list radius (sigma + skin)^2, um^2"),
    ("half_skin2", np.float64, "(skin / 2)^2: displacement that triggers a list rebuild, um^2"),
    ("n_beads", np.int64, "beads per rod"),
    ("check_every", np.int64, "the stop rule is checked every this many substeps"),
    ("use_stop", np.bool_, "whether the stop rule is on"),
)
"""(name, dtype, meaning) of each field of the kernels' parameter record; built per
``PhysicsParams`` by ``physics._record``."""

PARAMS_DTYPE = np.dtype([(name, dtype) for name, dtype, _ in PARAMS_FIELDS], align=True)
"""numpy structured dtype of the parameter record; kernels take a (1,) array of it."""

STATIONARY, FORWARD, TURNING = 0, 1, 2
"""Noise classes of a robot's drive: stationary (isotropic translational noise, the stationary
rotational diffusion, no drive), forward (speed noise along the heading), turning (speed noise
and the extra turning diffusion); the stop rule watches the distance of forward robots and the
turned angle of turning ones."""

NBR_CAP = 48
"""Verlet neighbours (j > i) per robot before a kernel falls back to all pairs."""
OBS_CAP = 64
"""Obstacle points near one robot before a kernel falls back to all obstacles."""
BRUTE_N = 64
"""Below this many robots, neighbour lists come from an all-pairs scan (else a cell grid)."""


# ---------------------------------------------------------------------------- pair kernel
@njit(cache=True, error_model="numpy", inline="always")
def pair_g(r2, sigma2, eps12, fmax):
    """Scalar g(r^2) of the truncated repulsive LJ kernel (force on self -g s for a separation
    s, r^2 = |s|^2 < sigma^2) and whether the cap bound. Coincident points (r = 0) have no
    direction: no force, counted as capped."""
    if r2 <= 0.0:
        return 0.0, 1
    inv = 1.0 / r2
    s2 = sigma2 * inv
    s6 = s2 * s2 * s2
    g = eps12 * (s6 * s6 - s6) * inv
    if g > fmax:
        return fmax, 1
    return g, 0


@njit(cache=True, error_model="numpy", inline="always")
def pair_g_masked(r2, inside, sigma2, eps12, fmax):
    """:func:`pair_g` without branches (for loops vectorised across lanes): g = 0 where not
    ``inside``; the same bits where inside. Returns (g, capped) with capped = 1 for an inside
    pair at r = 0 or on the cap."""
    ok = inside & (r2 > 0.0)
    r2s = r2 if ok else sigma2
    inv = 1.0 / r2s
    s2 = sigma2 * inv
    s6 = s2 * s2 * s2
    g = eps12 * (s6 * s6 - s6) * inv
    cap = g > fmax
    g = fmax if cap else g
    g = g if ok else 0.0
    cp = 1 if (inside & ((r2 <= 0.0) | cap)) else 0
    return g, cp


# ---------------------------------------------------------------------------- angles
@njit(cache=True, error_model="numpy", inline="always")
def turn_cs(dth):
    """(cos dth, sin dth) of a turn increment: Taylor terms, exact to double precision, for
    |dth| < 0.01 (every noiseless substep), the trig functions otherwise."""
    if abs(dth) < 0.01:
        d2 = dth * dth
        return (1.0 - d2 * (0.5 - d2 * (1.0 / 24.0 - d2 / 720.0)),
                dth * (1.0 - d2 * (1.0 / 6.0 - d2 * (1.0 / 120.0 - d2 / 5040.0))))
    return math.cos(dth), math.sin(dth)


@njit(cache=True, error_model="numpy", inline="always")
def turned(c, s, cd, sd):
    """The unit vector (c, s) turned by the increment whose cosine and sine are (cd, sd) (a
    cached heading or rod axis, turned without trig calls per substep)."""
    return c * cd - s * sd, s * cd + c * sd


# ---------------------------------------------------------------------------- rod geometry
@njit(cache=True, error_model="numpy", inline="always")
def bead_offset(j, c_beads, d):
    """Axial coordinate of bead j from the rod centre, um."""
    return (j - c_beads) * d


@njit(cache=True, error_model="numpy", inline="always")
def bead_range(t, half, d, m):
    """Index range [lo, hi] of the beads within `half` of axial coordinate t, widened by 1e-6
    bead spacings so that rounding can never drop one: callers test r^2 < sigma^2, which alone
    decides a contact (any wider range gives the same result)."""
    c = 0.5 * (m - 1)
    lo = int(math.ceil((t - half) / d + c - 1e-6))
    hi = int(math.floor((t + half) / d + c + 1e-6))
    if lo < 0:
        lo = 0
    if hi > m - 1:
        hi = m - 1
    return lo, hi


@njit(cache=True, error_model="numpy", inline="always")
def rod_frame(px, py, ex, ey):
    """Rod-frame coordinates (t axial, h normal) of the offset (px, py) from a rod centre whose
    axis is (ex, ey)."""
    return px * ex + py * ey, -px * ey + py * ex


@njit(cache=True, error_model="numpy", inline="always")
def rod_contact(f_par, g_sum, sg_sum, h, keep_t, ex, ey):
    """Force one robot transmits to a rod (MODEL.md §2.3 step 4), from its bead sums: f_par =
    sum g (s_j - t) (axial force before the mu_t removal), g_sum = sum g, sg_sum = sum s_j g, at
    normal offset h. Returns (tx, ty) on the rod (the robot gets the opposite), the torque about
    the rod centre and the normal-force magnitude (for friction)."""
    f_nrm = -(h * g_sum)  # normal force on the rod from this robot
    f_keep = f_par * keep_t
    return (f_keep * ex - f_nrm * ey, f_keep * ey + f_nrm * ex, -(h * sg_sum),
            g_sum * abs(h))


@njit(cache=True, error_model="numpy", inline="always")
def rod_obstacle(X, Y, ex, ey, ox, oy, prm):
    """Force (fx, fy) and torque about the rod centre of one obstacle point on one rod (centre
    X, Y, axis (ex, ey)), summed over the beads in range (full kernel force), and the number of
    capped contacts."""
    sigma, sigma2, d, n_beads = prm.sigma, prm.sigma2, prm.d, prm.n_beads
    t, h = rod_frame(ox - X, oy - Y, ex, ey)
    fx = fy = tq = 0.0
    capped = 0
    if abs(h) >= sigma or abs(t) >= prm.lim:
        return fx, fy, tq, capped
    lo, hi = bead_range(t, math.sqrt(sigma2 - h * h), d, n_beads)
    for j in range(lo, hi + 1):
        sj = bead_offset(j, prm.c_beads, d)
        sx = X + sj * ex - ox
        sy = Y + sj * ey - oy
        r2 = sx * sx + sy * sy
        if r2 < sigma2:
            g, cp = pair_g(r2, sigma2, prm.eps12, prm.fmax)
            capped += cp
            fx += g * sx
            fy += g * sy
            tq += sj * (ex * g * sy - ey * g * sx)
    return fx, fy, tq, capped


@njit(cache=True, error_model="numpy", inline="always")
def rod_rod(xa, ya, ca, sa_, xb, yb, cb, sb_, prm):
    """Bead-bead forces between rods a and b (full kernel): (fx, fy) on rod b (rod a gets the
    opposite), the torques on a and b about their centres, and the capped count."""
    sigma, sigma2, d, n_beads, lim = prm.sigma, prm.sigma2, prm.d, prm.n_beads, prm.lim
    fx = fy = ta = tb = 0.0
    capped = 0
    dcx = xb - xa
    dcy = yb - ya
    reach = prm.rod_len + sigma
    if dcx * dcx + dcy * dcy >= reach * reach:
        return fx, fy, ta, tb, capped
    for ja in range(n_beads):
        s_a = bead_offset(ja, prm.c_beads, d)
        bax = xa + s_a * ca
        bay = ya + s_a * sa_
        t, h = rod_frame(bax - xb, bay - yb, cb, sb_)
        if abs(h) >= sigma or abs(t) >= lim:
            continue
        lo, hi = bead_range(t, math.sqrt(sigma2 - h * h), d, n_beads)
        for jb in range(lo, hi + 1):
            s_b = bead_offset(jb, prm.c_beads, d)
            sx = xb + s_b * cb - bax
            sy = yb + s_b * sb_ - bay
            r2 = sx * sx + sy * sy
            if r2 < sigma2:
                g, cp = pair_g(r2, sigma2, prm.eps12, prm.fmax)
                capped += cp
                fx += g * sx
                fy += g * sy
                ta += s_a * (ca * g * sy - sa_ * g * sx)
                tb += s_b * (cb * g * sy - sb_ * g * sx)
    return fx, fy, ta, tb, capped


@njit(cache=True, error_model="numpy", inline="always")
def rod_displacement(frx, fry, ex, ey, prm):
    """Displacement (dx, dy) of a rod's centre in one substep under the force (frx, fry), with
    anisotropic drag along and across its axis (ex, ey)."""
    fpar = frx * ex + fry * ey
    fpx = fpar * ex
    fpy = fpar * ey
    dt = prm.dt
    return (dt * (fpx / prm.zeta_par + (frx - fpx) / prm.zeta_perp),
            dt * (fpy / prm.zeta_par + (fry - fpy) / prm.zeta_perp))


@njit(cache=True, error_model="numpy", inline="always")
def rod_turn(trq, prm):
    """Rotation of a rod in one substep under the torque trq, rad."""
    return prm.dt * trq / prm.zeta_rot


# ---------------------------------------------------------------------------- drive
@njit(cache=True, error_model="numpy", inline="always")
def drive_force(active, present, cls, v, w, c, s, noisy, n1, n2, n3, prm):
    """Force and turning rate of one robot's drive and noise (MODEL.md §2.3 steps 1 and 5):
    (fx, fy, omega). Drive: speed v along the heading (c, s), turning rate w, noise class cls
    (:data:`FORWARD` or :data:`TURNING`; ignored when not ``active``: stationary noise, no
    drive); n1..n3 the robot's three draws (ignored when not noisy)."""
    zeta = prm.zeta
    if not active:
        if noisy and present:
            rm = prm.rm
            return zeta * rm * n1, zeta * rm * n2, prm.rrs * n3
        return 0.0, 0.0, 0.0
    if noisy:
        # rm*xi + sv*xi' along the heading == one draw per heading-frame axis
        fwd = cls == FORWARD
        sp = prm.s_par_fwd if fwd else prm.s_par_turn
        sq = prm.rm if fwd else prm.s_perp_turn
        fx = zeta * ((v + sp * n1) * c - sq * n2 * s)
        fy = zeta * ((v + sp * n1) * s + sq * n2 * c)
        return fx, fy, prm.rr * n3 + w
    return zeta * v * c, zeta * v * s, 0.0 + w


@njit(cache=True, error_model="numpy", inline="always")
def stop_reached(cls, dx, dy, dth, prm):
    """The rig's stop rule for a driven robot: a forward one has moved (dx, dy) >= the stop
    distance, a turning one has turned |dth| >= the stop angle."""
    if cls == FORWARD:
        return dx * dx + dy * dy >= prm.stop_d2
    return abs(dth) >= prm.stop_a


# ---------------------------------------------------------------------------- friction
@njit(cache=True, error_model="numpy", inline="always")
def friction_clip(z, cap):
    """A robot's friction: its sticking force z clipped to its Coulomb bound [-cap, cap]."""
    return cap if z > cap else (-cap if z < -cap else z)


@njit(cache=True, error_model="numpy", inline="always")
def friction_tolerance(scale):
    """Residual tolerance of the friction solve for the scale |A| + sum of caps."""
    return 1e-13 * (scale + 1e-300)


@njit(cache=True, error_model="numpy", inline="always")
def friction_converged(h, tol, zeta_par, u):
    """Whether the residual h of the friction solve at rod velocity u is within tolerance."""
    return abs(h) <= tol + 1e-13 * zeta_par * abs(u)


@njit(cache=True, error_model="numpy", inline="always")
def friction_newton(u, h, lo, hi, slope):
    """One bracketed Newton step of the friction solve at rod velocity u with residual h and
    slope ``slope``: the new bracket (lo, hi) and the next u (bisection when Newton leaves the
    bracket)."""
    if h < 0.0:
        lo = u
    else:
        hi = u
    un = u - h / slope
    if not (lo < un < hi):
        un = 0.5 * (lo + hi)
    return lo, hi, un


# ---------------------------------------------------------------------------- neighbour grid
@njit(cache=True, error_model="numpy", inline="always")
def cell_coords(x, y, rc):
    """Integer cell (cx, cy) of the point (x, y) on a grid of cell size rc."""
    return np.int64(math.floor(x / rc)), np.int64(math.floor(y / rc))


@njit(cache=True, error_model="numpy", inline="always")
def cell_key(cx, cy):
    """A sortable int64 key of cell (cx, cy)."""
    return (cx << np.int64(32)) + cy
