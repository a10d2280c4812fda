"""Lock-step kernel: a group of near-identical worlds advanced together, vectorised across worlds.

The counterfactual re-simulations of one real step (the virtual world plus one world per removed
robot, MODEL.md §4.2) start from the same state and differ by one robot. Simulated one at a time
they repeat the same neighbour searches, bead ranges and branches; here a group of up to
``MAX_LANES`` such worlds ("lanes") shares one neighbour list (the union of the lanes' pairs) and
evaluates every contact for all lanes in one loop that LLVM turns into SIMD instructions, with
masks in place of branches.

Exactness: each lane performs the same floating-point operations in the same order as
:func:`swarm_rl.envs.kernels.simulate_world` (both build on :mod:`swarm_rl.envs.forces`); a pair
or bead that is out of range in one lane adds an exact zero there. The result of every lane is
bit-for-bit that of the scalar kernel (``tests/envs/test_lockstep.py`` checks it on packed,
spread, multi-rod, obstacle, noisy and stop-rule worlds). Called only by
:mod:`swarm_rl.envs.physics`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from swarm_rl.envs.forces import (
    BRUTE_N,
    NBR_CAP,
    OBS_CAP,
    STATIONARY,
    cell_coords,
    cell_key,
    drive_force,
    friction_clip,
    friction_converged,
    friction_newton,
    friction_tolerance,
    pair_g_masked,
    rod_displacement,
    rod_obstacle,
    rod_rod,
    rod_turn,
    stop_reached,
    turn_cs,
    turned,
)
from swarm_rl.envs.kernels import simulate_world
from swarm_rl.envs.noise import fill_normals, seed_state
from swarm_rl.envs.simd import wide

__all__ = ["MAX_LANES", "MIN_LANES", "LANE_BLOCK", "simulate_groups"]

MAX_LANES = 32
"""Worlds per lock-step group (a group runs on one thread; more lanes amortise its per-robot
loop overheads better)."""
MIN_LANES = 8
"""Shorter runs of identical worlds run one world at a time: a group costs about as much as
LANE_BLOCK * 0.45 scalar worlds (measured, packed N = 30)."""
LANE_BLOCK = 16
"""Lanes are padded to a multiple of this (LLVM's vectorised loops step 16 float64 at a time:
4-wide AVX2 vectors, interleaved 4 times; a shorter loop would run its scalar remainder only)."""


@njit(cache=True, error_model="numpy", inline="always")
def _near_in_a_lane(x, y, i, pres, bx, by, m, j_pres, rc2):
    """Whether robot i is within sqrt(rc2) of point m of (bx, by) in some lane where i is present
    (and, for j_pres >= 0, robot j_pres too)."""
    for k in range(x.shape[1]):
        if pres[i, k] and (j_pres < 0 or pres[j_pres, k]):
            dx = bx[m, k] - x[i, k]
            dy = by[m, k] - y[i, k]
            if dx * dx + dy * dy < rc2:
                return True
    return False


@njit(cache=True, error_model="numpy")
def _build_union_lists(x, y, pres, ox, oy, rc2, nbr_ptr, nbr_idx, obs_ptr, obs_idx, mark):
    """Verlet lists of the group: pair (i, j > i) listed if it is within sqrt(rc2) in any lane
    where both are present (ascending j); likewise robot-obstacle pairs. x, y, pres (N, L).

    Returns (robot_overflow, obstacle_overflow); on overflow the caller scans all pairs.
    """
    n, n_l = x.shape
    over_r = False
    count = 0
    if n <= BRUTE_N:
        for i in range(n):
            nbr_ptr[i] = count
            for j in range(i + 1, n):
                if _near_in_a_lane(x, y, i, pres, x, y, j, j, rc2):
                    if count >= nbr_idx.shape[0]:
                        over_r = True
                        break
                    nbr_idx[count] = j
                    count += 1
            if over_r:
                break
        nbr_ptr[n] = count
    else:
        # Cell grid per lane; the union of the lanes' partners of i, ascending, via a mark array.
        rc = math.sqrt(rc2)
        keys = np.empty(n, dtype=np.int64)
        order = np.empty((n_l, n), dtype=np.int64)
        skeys = np.empty((n_l, n), dtype=np.int64)
        for k in range(n_l):
            for i in range(n):
                cx, cy = cell_coords(x[i, k], y[i, k], rc)
                keys[i] = cell_key(cx, cy) if pres[i, k] else np.iinfo(np.int64).max
            o = np.argsort(keys)
            order[k] = o
            skeys[k] = keys[o]
        for j in range(n):
            mark[j] = -1
        for i in range(n):
            nbr_ptr[i] = count
            start = count
            for k in range(n_l):
                if not pres[i, k]:
                    continue
                cx, cy = cell_coords(x[i, k], y[i, k], rc)
                for ddx in range(-1, 2):
                    for ddy in range(-1, 2):
                        key = cell_key(cx + ddx, cy + ddy)
                        a = np.searchsorted(skeys[k], key)
                        while a < n and skeys[k, a] == key:
                            j = order[k, a]
                            a += 1
                            if j <= i or mark[j] == i:
                                continue
                            dx = x[j, k] - x[i, k]
                            dy = y[j, k] - y[i, k]
                            if dx * dx + dy * dy < rc2:
                                if count >= nbr_idx.shape[0]:
                                    over_r = True
                                    break
                                mark[j] = i
                                nbr_idx[count] = j
                                count += 1
                        if over_r:
                            break
                    if over_r:
                        break
                if over_r:
                    break
            if over_r:
                break
            nbr_idx[start:count].sort()
        nbr_ptr[n] = count
    over_o = False
    count = 0
    k_obst = ox.shape[0]
    for i in range(n):
        obs_ptr[i] = count
        if over_o:
            continue
        for m in range(k_obst):
            if _near_in_a_lane(x, y, i, pres, ox, oy, m, -1, rc2):
                if count >= obs_idx.shape[0]:
                    over_o = True
                    break
                obs_idx[count] = m
                count += 1
    obs_ptr[n] = count
    return over_r, over_o


@njit(cache=True, error_model="numpy")
def _count_capped(ax, ay, i, bx, by, j, ok, sigma2, eps12, fmax, capl):
    """Per-lane capped-contact counts of the pair (a[i], b[j]) (rare; the hot loop only counts)."""
    for k in range(capl.shape[0]):
        sx = bx[j, k] - ax[i, k]
        sy = by[j, k] - ay[i, k]
        r2 = sx * sx + sy * sy
        _, cp = pair_g_masked(r2, (ok[k] != 0.0) & (r2 < sigma2), sigma2, eps12, fmax)
        capl[k] += cp


@njit(cache=True, error_model="numpy")
def _drive(active, vs, ws, zeta, dt, vz, omz, dthz, cdz, sdz):
    """Noiseless drive of each robot and lane: vz = zeta*v (0 when not driven), the turning
    rate, its heading increment per substep and that increment's cos/sin (all constant over an
    action; the scalar kernel's zeta * v * cos(theta) is (zeta * v) * cos(theta))."""
    n, n_l = active.shape
    for i in range(n):
        for k in range(n_l):
            if active[i, k]:
                vz[i, k] = zeta * vs[i, k]
                omz[i, k] = ws[i, k]
            else:
                vz[i, k] = 0.0
                omz[i, k] = 0.0
            dthz[i, k] = omz[i, k] * dt
        _turn_factors(dthz, cdz, sdz, i, n_l)


@njit(cache=True, error_model="numpy", inline="always")
def _turn_factors(dth, cd, sd, i, n_l):
    """cos/sin of a heading increment exactly as the one-world kernel evaluates them."""
    for k in range(n_l):
        cd[i, k], sd[i, k] = turn_cs(dth[i, k])


@njit(cache=True, error_model="numpy", inline="always")
def _lanes_of(a):
    """(rows, lanes) of a lane-major (M, L) array, L written as a multiple of LANE_BLOCK (which
    it is): LLVM then knows that the lane loops need no scalar remainder."""
    return a.shape[0], (a.shape[1] // LANE_BLOCK) * LANE_BLOCK


# ------------------------------------------------------------------ once per action: transposition
@njit(cache=True, error_model="numpy", inline="always")
def _robots_to_lanes(pos, speed, turn, cls, pres, n_l):
    """World-major robots (W, N, 3) and drives (W, N) to robot-major lanes (N, L): x, y, theta,
    presence (bool and 1.0 / 0.0), speed, turning rate, noise class. Padding lanes (k >= W) copy
    world 0 with every robot absent and stationary."""
    n_w, n = pos.shape[0], pos.shape[1]
    x = np.empty((n, n_l))
    y = np.empty((n, n_l))
    th = np.empty((n, n_l))
    pr = np.empty((n, n_l), dtype=np.bool_)
    vs = np.empty((n, n_l))
    ws = np.empty((n, n_l))
    cl = np.empty((n, n_l), dtype=np.int64)
    for k in range(n_l):
        src = k if k < n_w else 0
        for i in range(n):
            x[i, k] = pos[src, i, 0]
            y[i, k] = pos[src, i, 1]
            th[i, k] = pos[src, i, 2]
            pr[i, k] = pres[src, i] and k < n_w
            vs[i, k] = speed[src, i] if k < n_w else 0.0
            ws[i, k] = turn[src, i] if k < n_w else 0.0
            cl[i, k] = cls[src, i] if k < n_w else STATIONARY
    prf = np.empty((n, n_l))  # presence as 1.0 / 0.0, for the vectorised lane loops
    for i in range(n):
        for k in range(n_l):
            prf[i, k] = 1.0 if pr[i, k] else 0.0
    return x, y, th, pr, prf, vs, ws, cl


@njit(cache=True, error_model="numpy", inline="always")
def _points_to_lanes(a, n_l):
    """(W, M, >= 2) world-major points to two (M, L) lane arrays of their first two columns
    (padding lanes copy world 0)."""
    n_w, m_pts = a.shape[0], a.shape[1]
    ax = np.empty((m_pts, n_l))
    ay = np.empty((m_pts, n_l))
    for k in range(n_l):
        src = k if k < n_w else 0
        for m in range(m_pts):
            ax[m, k] = a[src, m, 0]
            ay[m, k] = a[src, m, 1]
    return ax, ay


@njit(cache=True, error_model="numpy", inline="always")
def _lanes_to_worlds(pos, rod, capped, x, y, th, rx, ry, rp, capl):
    """Write the lanes' final state back to the W worlds (padding lanes are dropped)."""
    n_w, n = pos.shape[0], pos.shape[1]
    for k in range(n_w):
        for i in range(n):
            pos[k, i, 0] = x[i, k]
            pos[k, i, 1] = y[i, k]
            pos[k, i, 2] = th[i, k]
        for r in range(rod.shape[1]):
            rod[k, r, 0] = rx[r, k]
            rod[k, r, 1] = ry[r, k]
            rod[k, r, 2] = rp[r, k]
        capped[k] = capl[k]


# ------------------------------------------------------------------ every few substeps
# (The phases of a substep are written out in _simulate_lanes' loop, not helpers: an inlined
# helper increfs and decrefs every array it is given on every call, an atomic operation, and one
# compiled on its own loses the caller's context; either ran slower. See docs/engine.md.)
@njit(cache=True, error_model="numpy", inline="always")
def _lanes_stop_rule(active, cl, x, y, th, x0, y0, th0, prm):
    """The rig's stop rule in every lane: driven robots that reached it become stationary."""
    n, n_l = _lanes_of(x)
    for i in range(n):
        for k in range(n_l):
            if active[i, k] and stop_reached(cl[i, k], x[i, k] - x0[i, k], y[i, k] - y0[i, k],
                                             th[i, k] - th0[i, k], prm):
                active[i, k] = False


# ------------------------------------------------------------------ the action
@njit(cache=True, error_model="numpy")
def _simulate_lanes(pos, rod, speed, turn, cls, pres, obst, keys, noisy, prm, n_sub, capped):
    """Advance L worlds in place by ``n_sub`` substeps, in lock-step. pos (L, N, 3), rod
    (L, R, 3), speed/turn/cls/pres (L, N), obst (L, K, 2), keys (L,), capped (L,), prm the
    parameter record. Every lane's result equals :func:`kernels.simulate_world` on that world
    bit for bit."""
    n_w, n = pos.shape[0], pos.shape[1]
    n_l = -(-n_w // LANE_BLOCK) * LANE_BLOCK  # padded lanes: absent robots, no forces
    n_rod = rod.shape[1]
    k_obst = obst.shape[1]
    n_rod1 = max(n_rod, 1)

    # State, robot-major with lanes innermost: (N, L) and (R, L).
    x, y, th, pr, prf, vs, ws, cl = _robots_to_lanes(pos, speed, turn, cls, pres, n_l)
    rx, ry = _points_to_lanes(rod, n_l)
    rp = np.empty((n_rod, n_l))
    for k in range(n_l):
        for r in range(n_rod):
            rp[r, k] = rod[k if k < n_w else 0, r, 2]
    ox, oy = _points_to_lanes(obst, n_l)
    x0 = x.copy()
    y0 = y.copy()
    th0 = th.copy()
    cth = np.cos(th)
    sth = np.sin(th)
    active = np.empty((n, n_l), dtype=np.bool_)
    for i in range(n):
        for k in range(n_l):
            active[i, k] = pr[i, k] and cl[i, k] != STATIONARY
    vz = np.empty((n, n_l))
    omz = np.empty((n, n_l))
    dthz = np.empty((n, n_l))
    cdz = np.empty((n, n_l))
    sdz = np.empty((n, n_l))
    _drive(active, vs, ws, prm.zeta, prm.dt, vz, omz, dthz, cdz, sdz)
    fx = np.zeros((n, n_l))
    fy = np.zeros((n, n_l))
    om = np.zeros((n, n_l))
    fperp = np.zeros((n, n_rod1, n_l))
    frx = np.zeros((n_rod, n_l))
    fry = np.zeros((n_rod, n_l))
    trq = np.zeros((n_rod, n_l))
    ce = np.empty((n_rod, n_l))
    se = np.empty((n_rod, n_l))
    u_rod_prev = np.zeros((n_rod, n_l))
    rdth = np.empty((n_rod, n_l))  # rod turn per substep and its cos/sin
    rcd = np.empty((n_rod, n_l))
    rsd = np.empty((n_rod, n_l))
    tmask = np.zeros((n, n_rod1, n_l))  # robot i touches rod r in lane k
    tlist = np.empty((n_rod1, n), dtype=np.int64)  # robots touching rod r in any lane
    n_tl = np.zeros(n_rod1, dtype=np.int64)
    # friction scratch: per listed robot and lane, and per lane
    fu = np.empty((n, n_l))
    fc = np.empty((n, n_l))
    ft = np.empty((n, n_l))
    fphi = np.empty((n, n_l))
    f_a = np.empty(n_l)
    f_tol = np.empty(n_l)
    f_n = np.empty(n_l)
    f_u = np.empty(n_l)
    f_lo = np.empty(n_l)
    f_hi = np.empty(n_l)
    f_done = np.empty(n_l)
    f_s = np.empty(n_l)
    f_st = np.empty(n_l)
    nbr_ptr = np.zeros(n + 1, dtype=np.int64)
    nbr_idx = np.empty(NBR_CAP * n, dtype=np.int64)
    obs_ptr = np.zeros(n + 1, dtype=np.int64)
    obs_idx = np.empty(OBS_CAP * n, dtype=np.int64)
    mark = np.empty(n, dtype=np.int64)
    xb = x.copy()
    yb = y.copy()
    # lane scratch
    okp = np.empty(n_l)
    gl = np.empty(n_l)
    bits1 = np.empty(1, dtype=np.int64)
    float1 = bits1.view(np.float64)
    tl = np.empty(n_l)
    hl = np.empty(n_l)
    h2l = np.empty(n_l)
    h2i = h2l.view(np.int64)  # the same memory: h^2 >= 0 orders like its int64 bit pattern
    okl = np.empty(n_l)
    acc_flat = np.empty(3 * n_l)
    acc = acc_flat.reshape((3, n_l))  # a view, made once: sums of g*(s_j - t), s_j*g and g
    capl = np.zeros(n_l, dtype=np.int64)
    states = np.empty((n_l, 4), dtype=np.uint64)
    nz = np.empty((n_l, 3 * n))
    if noisy:
        for k in range(n_l):
            seed_state(keys[k if k < n_w else 0], states[k])
    rebuild = True
    brute_r = False
    brute_o = False
    use_stop = prm.use_stop
    check_every = prm.check_every
    # The record's fields, read once: bound again inside the substep loop (as the phases' helpers
    # had them) they made the kernel slower (docs/engine.md).
    sigma, sigma2, eps12, fmax = prm.sigma, prm.sigma2, prm.eps12, prm.fmax
    d, inv_d, c_beads, lim, n_beads = prm.d, prm.inv_d, prm.c_beads, prm.lim, prm.n_beads
    rcap2, keep_t = prm.rcap2, prm.keep_t
    zeta, zpar, mu_f, inv_zeta = prm.zeta, prm.zeta_par, prm.mu_f, prm.inv_zeta
    dt, dt_zeta, half_skin2 = prm.dt, prm.dt_zeta, prm.half_skin2
    h2_bits_max = np.iinfo(np.int64).max

    for r in range(n_rod):  # rod axes, turned with the rods below (as the scalar kernel)
        for k in range(n_l):
            ce[r, k] = math.cos(rp[r, k])
            se[r, k] = math.sin(rp[r, k])
    for sub in range(n_sub):
        if rebuild:
            brute_r, brute_o = _build_union_lists(x, y, pr, ox, oy, prm.rc2, nbr_ptr, nbr_idx,
                                                  obs_ptr, obs_idx, mark)
            xb[:, :] = x
            yb[:, :] = y
            rebuild = False
        for r in range(n_rod):
            n_tl[r] = 0
            for k in range(n_l):
                frx[r, k] = 0.0
                fry[r, k] = 0.0
                trq[r, k] = 0.0
        # 1. noise, self-propulsion and turning
        if noisy:
            # Noise, self-propulsion and turning of every robot and lane (MODEL.md §2.3 steps
            # 1, 5).
            for k in range(n_l):
                fill_normals(states[k], nz[k], 3 * n)
            for k in range(n_l):
                for i in range(n):
                    fx[i, k], fy[i, k], om[i, k] = drive_force(
                        active[i, k], pr[i, k], cl[i, k], vs[i, k], ws[i, k], cth[i, k],
                        sth[i, k], True, nz[k, 3 * i], nz[k, 3 * i + 1], nz[k, 3 * i + 2], prm)
        else:
            # Noiseless drive: force zeta*v*(cos, sin) and turning rate, vz = zeta*v per
            # robot/lane.
            for i in range(n):
                for k in range(n_l):
                    fx[i, k] = vz[i, k] * cth[i, k]
                for k in range(n_l):
                    fy[i, k] = vz[i, k] * sth[i, k]
                for k in range(n_l):
                    om[i, k] = omz[i, k]
        # 2. robot-obstacle
        if k_obst > 0:
            # Robot-obstacle forces in every lane (MODEL.md §2.3 step 2).
            for i in range(n):
                lo_k, hi_k = (0, k_obst) if brute_o else (obs_ptr[i], obs_ptr[i + 1])
                for m in range(lo_k, hi_k):
                    kk = m if brute_o else obs_idx[m]
                    hit = 0
                    ncap = 0
                    for k in range(n_l):
                        sx = ox[kk, k] - x[i, k]
                        sy = oy[kk, k] - y[i, k]
                        r2 = sx * sx + sy * sy
                        inside = (prf[i, k] != 0.0) & (r2 < sigma2)
                        g, cp = pair_g_masked(r2, inside, sigma2, eps12, fmax)
                        gl[k] = g
                        ncap += cp
                        hit += 1 if inside else 0
                    if ncap:
                        _count_capped(x, y, i, ox, oy, kk, prf[i], sigma2, eps12, fmax, capl)
                    if hit:
                        for k in range(n_l):
                            fx[i, k] -= gl[k] * (ox[kk, k] - x[i, k])
                        for k in range(n_l):
                            fy[i, k] -= gl[k] * (oy[kk, k] - y[i, k])
        # 3. robot-robot, Newton's third law, ascending partner order
        for i in range(n):
            lo_j, hi_j = (i + 1, n) if brute_r else (nbr_ptr[i], nbr_ptr[i + 1])
            for m in range(lo_j, hi_j):
                j = m if brute_r else nbr_idx[m]
                for k in range(n_l):
                    okp[k] = prf[i, k] * prf[j, k]
                hit = 0
                ncap = 0
                for k in range(n_l):
                    sx = x[j, k] - x[i, k]
                    sy = y[j, k] - y[i, k]
                    r2 = sx * sx + sy * sy
                    inside = (okp[k] != 0.0) & (r2 < sigma2)
                    g, cp = pair_g_masked(r2, inside, sigma2, eps12, fmax)
                    gl[k] = g
                    ncap += cp
                    hit += 1 if inside else 0
                if ncap:
                    _count_capped(x, y, i, x, y, j, okp, sigma2, eps12, fmax, capl)
                if hit:
                    for k in range(n_l):
                        fx[i, k] -= gl[k] * (x[j, k] - x[i, k])
                    for k in range(n_l):
                        fy[i, k] -= gl[k] * (y[j, k] - y[i, k])
                    for k in range(n_l):
                        fx[j, k] += gl[k] * (x[j, k] - x[i, k])
                    for k in range(n_l):
                        fy[j, k] += gl[k] * (y[j, k] - y[i, k])
        # 4. robot-rod contact, in each lane's rod frame (forces.rod_frame, forces.bead_offset
        #    and forces.rod_contact written out, the same operations in the same order)
        for i in range(n):
            for r in range(n_rod):
                # rod-frame coordinates t (axial), h (normal) in each lane; reach
                for k in range(n_l):
                    px = x[i, k] - rx[r, k]
                    py = y[i, k] - ry[r, k]
                    tl[k] = px * ce[r, k] + py * se[r, k]
                    hl[k] = -px * se[r, k] + py * ce[r, k]
                n_ok = 0
                n_close = 0
                for k in range(n_l):  # out of reach: h^2 := sigma^2, so no bead is in range
                    ok = (abs(hl[k]) < sigma) & (abs(tl[k]) < lim) & (prf[i, k] != 0.0)
                    okl[k] = 1.0 if ok else 0.0
                    h2 = hl[k] * hl[k] if ok else sigma2
                    h2l[k] = h2
                    n_ok += 1 if ok else 0
                    n_close += 1 if h2 < rcap2 else 0  # can the force cap bind (r^2 >= h^2)?
                if n_ok == 0:
                    continue
                # bead range covering every lane in reach: each lane's beads within
                # sqrt(sigma^2 - h^2) of t, widened as kernels._bead_range (integer min/max
                # reductions vectorise; floating-point ones would not)
                h2_bits = h2_bits_max  # min over lanes of h^2 >= 0, as its (monotone) bit pattern
                for k in range(n_l):
                    h2_bits = min(h2_bits, h2i[k])
                bits1[0] = h2_bits
                half = math.sqrt(sigma2 - float1[0])  # >= every lane's half-width
                lo_u = n_beads
                hi_u = -1
                for k in range(n_l):
                    lo_k = int(np.floor((tl[k] - half) * inv_d + c_beads - 1e-6))
                    lo_u = min(lo_u, lo_k if okl[k] != 0.0 else n_beads)
                for k in range(n_l):
                    hi_k = int(np.ceil((tl[k] + half) * inv_d + c_beads + 1e-6))
                    hi_u = max(hi_u, hi_k if okl[k] != 0.0 else -1)
                lo_u = max(lo_u, 0)
                hi_u = min(hi_u, n_beads - 1)
                # beads lo_u..hi_u, in bead order: axial force, normal force, torque, sum of g
                for q in range(3 * n_l):
                    acc_flat[q] = 0.0
                if n_close == 0:  # no lane where the cap can bind (r^2 >= h^2 >= rcap2)
                    for j in range(lo_u, hi_u + 1):
                        sj = (j - c_beads) * d
                        for k in range(n_l):
                            a_j = sj - tl[k]
                            r2 = a_j * a_j + h2l[k]
                            inside = r2 < sigma2
                            r2s = r2 if inside else sigma2
                            inv = 1.0 / r2s
                            s2 = sigma2 * inv
                            s6 = s2 * s2 * s2
                            g = eps12 * (s6 * s6 - s6) * inv
                            g = g if inside else 0.0
                            acc[0, k] += g * a_j
                            acc[1, k] += sj * g
                            acc[2, k] += g
                else:
                    for j in range(lo_u, hi_u + 1):
                        sj = (j - c_beads) * d
                        for k in range(n_l):
                            a_j = sj - tl[k]
                            r2 = a_j * a_j + h2l[k]
                            inside = r2 < sigma2
                            g, cp = pair_g_masked(r2, inside, sigma2, eps12, fmax)
                            capl[k] += cp
                            acc[0, k] += g * a_j
                            acc[1, k] += sj * g
                            acc[2, k] += g
                # transmitted force (lanes without contact have all sums 0 and add zeros)
                # (normal force on the rod -h * sum g; each loop writes one array)
                for k in range(n_l):
                    fx[i, k] -= (acc[0, k] * keep_t) * ce[r, k] - (-(hl[k] * acc[2, k])) * se[r, k]
                for k in range(n_l):
                    fy[i, k] -= (acc[0, k] * keep_t) * se[r, k] + (-(hl[k] * acc[2, k])) * ce[r, k]
                for k in range(n_l):
                    frx[r, k] += (acc[0, k] * keep_t) * ce[r, k] - (-(hl[k] * acc[2, k])) * se[r, k]
                for k in range(n_l):
                    fry[r, k] += (acc[0, k] * keep_t) * se[r, k] + (-(hl[k] * acc[2, k])) * ce[r, k]
                for k in range(n_l):
                    trq[r, k] += -(hl[k] * acc[1, k])
                # touches (sum of g != 0) and their normal-force magnitude, for friction
                n_t = 0
                for k in range(n_l):
                    tmask[i, r, k] = 1.0 if acc[2, k] != 0.0 else 0.0
                    fperp[i, r, k] = acc[2, k] * abs(hl[k])  # 0 where not touching
                    n_t += 1 if acc[2, k] != 0.0 else 0
                if n_t:
                    tlist[r, n_tl[r]] = i
                    n_tl[r] += 1
        # 6. rod-obstacle and 6b. rod-rod
        if k_obst > 0 or n_rod > 1:
            # Rod-obstacle (step 6) and rod-rod forces, lane by lane as the scalar kernel.
            for k in range(n_l):
                for r in range(n_rod):
                    for m in range(k_obst):
                        gx, gy, tq, cp = rod_obstacle(rx[r, k], ry[r, k], ce[r, k], se[r, k],
                                                      ox[m, k], oy[m, k], prm)
                        capl[k] += cp
                        frx[r, k] += gx
                        fry[r, k] += gy
                        trq[r, k] += tq
                for ra in range(n_rod):
                    for rb in range(ra + 1, n_rod):
                        gx, gy, ta, tb, cp = rod_rod(
                            rx[ra, k], ry[ra, k], ce[ra, k], se[ra, k],
                            rx[rb, k], ry[rb, k], ce[rb, k], se[rb, k], prm)
                        capl[k] += cp
                        frx[ra, k] -= gx
                        fry[ra, k] -= gy
                        trq[ra, k] -= ta
                        frx[rb, k] += gx
                        fry[rb, k] += gy
                        trq[rb, k] += tb
        # 8. Coulomb friction along each rod
        if prm.mu_f > 0.0:
            for r in range(n_rod):
                if n_tl[r] == 0:
                    continue
                # Coulomb friction along rod r (step 8): kernels._solve_friction in every lane
                # at once, dense over the robots touching in any lane (cap 0 and no sticking
                # where a robot does not touch, which adds exact zeros); each lane runs its
                # own iterations.
                nt_u = n_tl[r]
                for k in range(n_l):
                    f_a[k] = frx[r, k] * ce[r, k] + fry[r, k] * se[r, k]
                for k in range(n_l):
                    f_tol[k] = abs(f_a[k])  # the scale |A| + sum of caps, in robot order
                for k in range(n_l):
                    f_n[k] = 0.0
                for m in range(nt_u):
                    i = tlist[r, m]
                    for k in range(n_l):
                        fu[m, k] = (fx[i, k] * ce[r, k] + fy[i, k] * se[r, k]) * inv_zeta
                    for k in range(n_l):
                        c = mu_f * fperp[i, r, k]
                        fc[m, k] = c
                        f_tol[k] += c
                    for k in range(n_l):
                        t = tmask[i, r, k]
                        ft[m, k] = t
                        f_n[k] += t
                    for k in range(n_l):
                        fphi[m, k] = 0.0
                for k in range(n_l):
                    f_tol[k] = friction_tolerance(f_tol[k])
                n_open = 0
                for k in range(n_l):
                    f_u[k] = u_rod_prev[r, k]
                    f_lo[k] = -math.inf
                    f_hi[k] = math.inf
                    f_done[k] = 0.0 if f_n[k] > 0.0 else 1.0  # no touch: no friction
                    n_open += 1 if f_n[k] > 0.0 else 0
                for _ in range(200):
                    if n_open == 0:
                        break
                    for k in range(n_l):
                        f_s[k] = 0.0
                    for k in range(n_l):
                        f_st[k] = 0.0
                    for m in range(nt_u):
                        for k in range(n_l):
                            z = zeta * (fu[m, k] - f_u[k])
                            cap = fc[m, k]
                            zc = friction_clip(z, cap)
                            zc = zc if f_done[k] == 0.0 else fphi[m, k]
                            fphi[m, k] = zc
                            f_s[k] += zc
                            stick = (ft[m, k] != 0.0) & (z <= cap) & (z >= -cap)
                            f_st[k] += 1.0 if stick else 0.0
                    n_open = 0
                    for k in range(n_l):
                        if f_done[k] != 0.0:
                            continue
                        u = f_u[k]
                        h = zpar * u - f_a[k] - f_s[k]
                        if friction_converged(h, f_tol[k], zpar, u):
                            f_done[k] = 1.0
                            continue
                        f_lo[k], f_hi[k], un = friction_newton(u, h, f_lo[k], f_hi[k],
                                                               zpar + zeta * f_st[k])
                        if un == u:
                            f_done[k] = 1.0
                            continue
                        f_u[k] = un
                        n_open += 1
                for k in range(n_l):
                    if f_n[k] > 0.0:
                        u_rod_prev[r, k] = f_u[k]
                for k in range(n_l):
                    f_s[k] = 0.0
                for m in range(nt_u):
                    i = tlist[r, m]
                    for k in range(n_l):
                        fx[i, k] -= fphi[m, k] * ce[r, k]
                    for k in range(n_l):
                        fy[i, k] -= fphi[m, k] * se[r, k]
                    for k in range(n_l):
                        f_s[k] += fphi[m, k]
                for k in range(n_l):
                    frx[r, k] += f_s[k] * ce[r, k]
                for k in range(n_l):
                    fry[r, k] += f_s[k] * se[r, k]
        # 9. move robots, 10. move rods
        # 9. move every robot and lane; count those that moved beyond half the skin since the
        #    last list build
        n_far = 0
        for i in range(n):
            for k in range(n_l):
                x[i, k] += fx[i, k] * dt_zeta
            for k in range(n_l):
                y[i, k] += fy[i, k] * dt_zeta
            for k in range(n_l):
                ddx = x[i, k] - xb[i, k]
                ddy = y[i, k] - yb[i, k]
                n_far += 1 if ddx * ddx + ddy * ddy > half_skin2 else 0
            if noisy:  # the increment varies per substep (noiseless: constant, precomputed)
                for k in range(n_l):
                    dthz[i, k] = om[i, k] * dt
                for k in range(n_l):  # (forces.turn_cs: the kernels' cos/sin of the increment)
                    cdz[i, k], sdz[i, k] = turn_cs(dthz[i, k])
            # heading: unchanged where dth = 0, as the scalar kernel
            for k in range(n_l):
                gl[k] = cth[i, k]
            for k in range(n_l):  # (one array a loop: each vectorises)
                c, _ = turned(gl[k], sth[i, k], cdz[i, k], sdz[i, k])
                cth[i, k] = c if dthz[i, k] != 0.0 else gl[k]
            for k in range(n_l):
                _, s = turned(gl[k], sth[i, k], cdz[i, k], sdz[i, k])
                sth[i, k] = s if dthz[i, k] != 0.0 else sth[i, k]
            for k in range(n_l):
                dz = dthz[i, k]
                t0 = th[i, k]
                th[i, k] = (t0 + dz) if dz != 0.0 else t0
        rebuild = n_far > 0
        # Move every rod and lane (step 10): anisotropic drag, axis turned as the scalar
        # kernel.
        for r in range(n_rod):
            for k in range(n_l):
                dx, dy = rod_displacement(frx[r, k], fry[r, k], ce[r, k], se[r, k], prm)
                rx[r, k] += dx
                ry[r, k] += dy
                rdth[r, k] = rod_turn(trq[r, k], prm)
            for k in range(n_l):
                rp[r, k] = (rp[r, k] + rdth[r, k]) if rdth[r, k] != 0.0 else rp[r, k]
            for k in range(n_l):  # (forces.turn_cs: the kernels' cos/sin of the increment)
                rcd[r, k], rsd[r, k] = turn_cs(rdth[r, k])
            for k in range(n_l):
                gl[k] = ce[r, k]
            for k in range(n_l):
                c, _ = turned(gl[k], se[r, k], rcd[r, k], rsd[r, k])
                ce[r, k] = c if rdth[r, k] != 0.0 else gl[k]
            for k in range(n_l):
                _, s = turned(gl[k], se[r, k], rcd[r, k], rsd[r, k])
                se[r, k] = s if rdth[r, k] != 0.0 else se[r, k]
        # the rig's stop rule, at its tracking rate
        if use_stop and (sub + 1) % check_every == 0:
            _lanes_stop_rule(active, cl, x, y, th, x0, y0, th0, prm)
            _drive(active, vs, ws, prm.zeta, prm.dt, vz, omz, dthz, cdz, sdz)
    _lanes_to_worlds(pos, rod, capped, x, y, th, rx, ry, rp, capl)


@njit(cache=True, error_model="numpy", parallel=True)
def simulate_groups(robots, rods, speed, turn, cls, present, obstacles, keys, noisy, prm, n_sub,
                    capped, starts):
    """Advance W worlds in place, group g = worlds starts[g]:starts[g+1] in lock-step (a group of
    one world runs the scalar kernel); parallel over groups. Arrays as
    :func:`kernels.simulate`."""
    for g in prange(starts.shape[0] - 1):
        lo = starts[g]
        hi = starts[g + 1]
        if hi - lo == 1:
            capped[lo] = simulate_world(robots[lo], rods[lo], speed[lo], turn[lo], cls[lo],
                                        present[lo], obstacles[lo], keys[lo], noisy, prm[0],
                                        n_sub)
        else:
            _simulate_lanes(robots[lo:hi], rods[lo:hi], speed[lo:hi], turn[lo:hi], cls[lo:hi],
                            present[lo:hi], obstacles[lo:hi], keys[lo:hi], noisy, prm[0], n_sub,
                            capped[lo:hi])


simulate_groups = wide(simulate_groups)  # 512-bit vectors where the CPU has them (envs/simd.py)
