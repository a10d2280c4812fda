"""numba kernels of the physics engine: ``n_substeps`` Euler-Maruyama substeps for many
independent worlds, parallel over worlds (MODEL.md §2.3).

Called only by :mod:`swarm_rl.envs.physics` (``step`` and ``drive``), which validates the inputs,
turns action ids into per-robot drives and builds the parameter record
(:data:`swarm_rl.envs.forces.PARAMS_DTYPE`). Exactness rules kept here: every force on a robot or
rod is summed in ascending partner index, so an absent robot (skipped) gives bit-for-bit the
result of the world without it; Verlet lists only prune pairs that are certainly out of range, so
they never change a result.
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
    bead_offset,
    bead_range,
    cell_coords,
    cell_key,
    drive_force,
    friction_converged,
    friction_newton,
    friction_tolerance,
    pair_g,
    rod_contact,
    rod_displacement,
    rod_frame,
    rod_obstacle,
    rod_rod,
    rod_turn,
    stop_reached,
    turn_cs,
    turned,
)
from swarm_rl.envs.noise import fill_normals, seed_state

__all__ = ["simulate", "simulate_serial", "simulate_world"]


@njit(cache=True, error_model="numpy")
def _insertion_sort(a, lo, hi):
    for k in range(lo + 1, hi):
        v = a[k]
        m = k - 1
        while m >= lo and a[m] > v:
            a[m + 1] = a[m]
            m -= 1
        a[m + 1] = v


@njit(cache=True, error_model="numpy")
def _build_lists(x, y, pres, obst, rc2, nbr_ptr, nbr_idx, obs_ptr, obs_idx):
    """Verlet lists within sqrt(rc2): robot pairs (j > i, ascending) and robot-obstacle pairs.

    Returns (robot_overflow, obstacle_overflow); on overflow the caller scans all pairs.
    """
    n = x.shape[0]
    rc = math.sqrt(rc2)
    over_r = False
    count = 0
    if n <= BRUTE_N:
        for i in range(n):
            nbr_ptr[i] = count
            if not pres[i]:
                continue
            for j in range(i + 1, n):
                if pres[j]:
                    dx = x[j] - x[i]
                    dy = y[j] - y[i]
                    if dx * dx + dy * dy < rc2:
                        if count >= nbr_idx.shape[0]:
                            over_r = True
                            break
                        nbr_idx[count] = j
                        count += 1
            if over_r:
                break
        nbr_ptr[n] = count
    else:
        # Hashed cell grid: sort robots by cell key, look up the 9 neighbouring cells.
        keys = np.empty(n, dtype=np.int64)
        for i in range(n):
            cx, cy = cell_coords(x[i], y[i], rc)
            keys[i] = cell_key(cx, cy) if pres[i] else np.iinfo(np.int64).max
        order = np.argsort(keys)
        skeys = keys[order]
        for i in range(n):
            nbr_ptr[i] = count
            if not pres[i]:
                continue
            cx, cy = cell_coords(x[i], y[i], rc)
            start = count
            for ddx in range(-1, 2):
                for ddy in range(-1, 2):
                    key = cell_key(cx + ddx, cy + ddy)
                    a = np.searchsorted(skeys, key)
                    while a < n and skeys[a] == key:
                        j = order[a]
                        a += 1
                        if j <= i:
                            continue
                        dx = x[j] - x[i]
                        dy = y[j] - y[i]
                        if dx * dx + dy * dy < rc2:
                            if count >= nbr_idx.shape[0]:
                                over_r = True
                                break
                            nbr_idx[count] = j
                            count += 1
                    if over_r:
                        break
                if over_r:
                    break
            if over_r:
                break
            _insertion_sort(nbr_idx, start, count)
        nbr_ptr[n] = count
    over_o = False
    count = 0
    k_obst = obst.shape[0]
    for i in range(n):
        obs_ptr[i] = count
        if not pres[i] or over_o:
            continue
        for k in range(k_obst):
            dx = obst[k, 0] - x[i]
            dy = obst[k, 1] - y[i]
            if dx * dx + dy * dy < rc2:
                if count >= obs_idx.shape[0]:
                    over_o = True
                    break
                obs_idx[count] = k
                count += 1
    obs_ptr[n] = count
    return over_r, over_o


# Compiled without numba's reference counting (it allocates nothing): called per rod and
# substep, it would otherwise incref and decref its three arrays on every call, atomic
# operations that slow the one-world kernel (docs/engine.md).
@njit(cache=True, error_model="numpy", _nrt=False)
def _solve_friction(n_touch, u_rob, cap, a_force, zeta, zpar, u0, phi):
    """Exact fixed point of the authors' friction iteration (MODEL.md §2.3 step 8).

    Solves zpar*u = A + sum_i clip(zeta*(u_i - u), -cap_i, cap_i) for the rod's axial velocity u
    and writes each robot's friction phi_i = clip(zeta*(u_i - u), -cap_i, cap_i). The right side
    is monotone and piecewise linear, so a bracketed Newton iteration lands on the root exactly
    once u is on the root's linear piece (usually one step from the previous substep's u).
    The authors' own iteration (u_rod from the previous sweep's friction) diverges whenever the
    sticking robots' drag exceeds the rod's, and then stops after 101 sweeps off the fixed point.
    """
    u = u0
    lo = -math.inf
    hi = math.inf
    scale = abs(a_force)
    for m in range(n_touch):
        scale += cap[m]
    tol = friction_tolerance(scale)
    for _ in range(200):
        s = 0.0
        n_stick = 0
        for m in range(n_touch):
            z = zeta * (u_rob[m] - u)
            c = cap[m]
            # forces.friction_clip with the sticking count, as branches (the lock-step kernel's
            # lanes take it branch-free; one world at a time, branches are fewer instructions)
            if z > c:
                z = c
            elif z < -c:
                z = -c
            else:
                n_stick += 1
            phi[m] = z
            s += z
        h = zpar * u - a_force - s
        if friction_converged(h, tol, zpar, u):
            break
        lo, hi, un = friction_newton(u, h, lo, hi, zpar + zeta * n_stick)
        if un == u:
            break
        u = un
    return u


@njit(cache=True, error_model="numpy")
def simulate_world(pos, rod, speed, turn, cls, pres, obst, key, noisy, prm, n_sub):
    """Advance one world in place by ``n_sub`` substeps. pos (N, 3) robots (x_um, y_um,
    theta_rad), rod (R, 3) rods (X_um, Y_um, phi_rad); per robot the drive speed (N,) um/s along
    the heading, turning rate turn (N,) rad/s and noise class cls (N,) (``forces.STATIONARY``,
    ``FORWARD``, ``TURNING``); pres (N,) bool; obst (K, 2) um; key the world's noise key; prm
    the parameter record (a ``PARAMS_DTYPE`` scalar). Returns the capped-contact count."""
    n = pos.shape[0]
    n_rod = rod.shape[0]
    dt = prm.dt
    dt_zeta = prm.dt_zeta
    sigma = prm.sigma
    sigma2 = prm.sigma2
    fmax = prm.fmax
    eps12 = prm.eps12
    d = prm.d
    c_beads = prm.c_beads
    lim = prm.lim
    n_beads = prm.n_beads
    keep_t = prm.keep_t
    mu_f = prm.mu_f
    half_skin2 = prm.half_skin2
    use_stop = prm.use_stop
    check_every = prm.check_every

    x = pos[:, 0].copy()
    y = pos[:, 1].copy()
    th = pos[:, 2].copy()
    x0 = x.copy()
    y0 = y.copy()
    th0 = th.copy()
    cth = np.cos(th)
    sth = np.sin(th)
    active = np.empty(n, dtype=np.bool_)
    for i in range(n):
        active[i] = pres[i] and cls[i] != STATIONARY
    fx = np.zeros(n)
    fy = np.zeros(n)
    om = np.zeros(n)
    fperp = np.zeros((n, max(n_rod, 1)))  # normal contact force, valid for listed touches
    frx = np.zeros(n_rod)
    fry = np.zeros(n_rod)
    trq = np.zeros(n_rod)
    ce = np.empty(n_rod)
    se = np.empty(n_rod)
    u_rod_prev = np.zeros(n_rod)
    touch_idx = np.empty((max(n_rod, 1), n), dtype=np.int64)
    n_touch = np.zeros(max(n_rod, 1), dtype=np.int64)
    u_rob = np.empty(n)
    caps = np.empty(n)
    phi = np.empty(n)
    nbr_ptr = np.zeros(n + 1, dtype=np.int64)
    nbr_idx = np.empty(NBR_CAP * n, dtype=np.int64)
    obs_ptr = np.zeros(n + 1, dtype=np.int64)
    obs_idx = np.empty(OBS_CAP * n, dtype=np.int64)
    xb = x.copy()
    yb = y.copy()
    k_obst = obst.shape[0]
    state = np.empty(4, dtype=np.uint64)
    nz = np.empty(3 * n)
    if noisy:
        seed_state(key, state)
    capped = 0
    rebuild = True
    brute_r = False
    brute_o = False

    for r in range(n_rod):  # rod axes, turned with the rods below (no trig per substep)
        ce[r] = math.cos(rod[r, 2])
        se[r] = math.sin(rod[r, 2])
    for sub in range(n_sub):
        if rebuild:
            brute_r, brute_o = _build_lists(x, y, pres, obst, prm.rc2, nbr_ptr, nbr_idx, obs_ptr,
                                            obs_idx)
            for i in range(n):
                xb[i] = x[i]
                yb[i] = y[i]
            rebuild = False
        for r in range(n_rod):
            frx[r] = 0.0
            fry[r] = 0.0
            trq[r] = 0.0
            n_touch[r] = 0
        # 1. thermal + speed noise (3 draws per robot, present or not, so streams stay aligned),
        #    then self-propulsion and turning (MODEL.md §2.3 steps 1 and 5; sums commute)
        if noisy:
            fill_normals(state, nz, 3 * n)
        for i in range(n):
            n1 = nz[3 * i] if noisy else 0.0
            n2 = nz[3 * i + 1] if noisy else 0.0
            n3 = nz[3 * i + 2] if noisy else 0.0
            fx[i], fy[i], om[i] = drive_force(active[i], pres[i], cls[i], speed[i], turn[i],
                                              cth[i], sth[i], noisy, n1, n2, n3, prm)
        # 2. robot-obstacle
        if k_obst > 0:
            for i in range(n):
                if not pres[i]:
                    continue
                if brute_o:
                    lo_k, hi_k = 0, k_obst
                else:
                    lo_k, hi_k = obs_ptr[i], obs_ptr[i + 1]
                for m in range(lo_k, hi_k):
                    k = m if brute_o else obs_idx[m]
                    sx = obst[k, 0] - x[i]
                    sy = obst[k, 1] - y[i]
                    r2 = sx * sx + sy * sy
                    if r2 < sigma2:
                        g, cp = pair_g(r2, sigma2, eps12, fmax)
                        capped += cp
                        fx[i] -= g * sx
                        fy[i] -= g * sy
        # 3. robot-robot, Newton's third law, ascending partner order
        for i in range(n):
            if not pres[i]:
                continue
            if brute_r:
                lo_j, hi_j = i + 1, n
            else:
                lo_j, hi_j = nbr_ptr[i], nbr_ptr[i + 1]
            for m in range(lo_j, hi_j):
                j = m if brute_r else nbr_idx[m]
                if not pres[j]:
                    continue
                sx = x[j] - x[i]
                sy = y[j] - y[i]
                r2 = sx * sx + sy * sy
                if r2 < sigma2:
                    g, cp = pair_g(r2, sigma2, eps12, fmax)
                    capped += cp
                    fx[i] -= g * sx
                    fy[i] -= g * sy
                    fx[j] += g * sx
                    fy[j] += g * sy
        # 4. robot-rod contact (smooth normal part + mu_t of the axial part removed). Worked in
        #    the rod frame: a robot at axial t and normal offset h sees bead j at (s_j - t, -h).
        for i in range(n):
            if not pres[i]:
                continue
            for r in range(n_rod):
                ex, ey = ce[r], se[r]
                t, h = rod_frame(x[i] - rod[r, 0], y[i] - rod[r, 1], ex, ey)
                if abs(h) >= sigma or abs(t) >= lim:
                    continue
                h2 = h * h
                lo, hi = bead_range(t, math.sqrt(sigma2 - h2), d, n_beads)
                f_par = 0.0  # axial force on the rod from this robot (before mu_t), rod frame
                g_sum = 0.0  # sum of g: the normal force is -h * g_sum
                sg_sum = 0.0  # sum of s_j * g: the torque about the rod centre is -h * sg_sum
                for j in range(lo, hi + 1):
                    sj = bead_offset(j, c_beads, d)
                    a_j = sj - t
                    r2 = a_j * a_j + h2
                    if r2 < sigma2:
                        g, cp = pair_g(r2, sigma2, eps12, fmax)
                        capped += cp
                        f_par += g * a_j
                        sg_sum += sj * g
                        g_sum += g
                if g_sum == 0.0:
                    continue
                tx, ty, torque, fperp[i, r] = rod_contact(f_par, g_sum, sg_sum, h, keep_t, ex,
                                                          ey)
                touch_idx[r, n_touch[r]] = i
                n_touch[r] += 1
                fx[i] -= tx
                fy[i] -= ty
                frx[r] += tx
                fry[r] += ty
                trq[r] += torque
        # 6. rod-obstacle (full kernel force)
        for r in range(n_rod):
            for k in range(k_obst):
                gx, gy, tq, cp = rod_obstacle(rod[r, 0], rod[r, 1], ce[r], se[r], obst[k, 0],
                                              obst[k, 1], prm)
                capped += cp
                frx[r] += gx
                fry[r] += gy
                trq[r] += tq
        # 6b. rod-rod (bead-bead, full kernel force, both rods move)
        for ra in range(n_rod):
            for rb in range(ra + 1, n_rod):
                gx, gy, ta, tb, cp = rod_rod(rod[ra, 0], rod[ra, 1], ce[ra], se[ra], rod[rb, 0],
                                             rod[rb, 1], ce[rb], se[rb], prm)
                capped += cp
                frx[ra] -= gx
                fry[ra] -= gy
                trq[ra] -= ta
                frx[rb] += gx
                fry[rb] += gy
                trq[rb] += tb
        # 8. Coulomb friction along each rod: exact fixed point of the authors' iteration
        if mu_f > 0.0:
            for r in range(n_rod):
                nt = n_touch[r]
                if nt == 0:
                    continue
                ex, ey = ce[r], se[r]
                for m in range(nt):
                    i = touch_idx[r, m]
                    u_rob[m] = (fx[i] * ex + fy[i] * ey) * prm.inv_zeta
                    caps[m] = mu_f * fperp[i, r]
                a_force = frx[r] * ex + fry[r] * ey
                u_rod_prev[r] = _solve_friction(nt, u_rob, caps, a_force, prm.zeta,
                                                prm.zeta_par, u_rod_prev[r], phi)
                total = 0.0
                for m in range(nt):
                    i = touch_idx[r, m]
                    fx[i] -= phi[m] * ex
                    fy[i] -= phi[m] * ey
                    total += phi[m]
                frx[r] += total * ex
                fry[r] += total * ey
        # 9. move robots
        need_rebuild = False
        for i in range(n):
            if not pres[i]:
                continue
            x[i] += fx[i] * dt_zeta
            y[i] += fy[i] * dt_zeta
            dth = om[i] * dt
            if dth != 0.0:
                th[i] += dth
                cd, sd = turn_cs(dth)  # (scalars only: a helper given the arrays would incref
                cth[i], sth[i] = turned(cth[i], sth[i], cd, sd)  # and decref them every call)
            ddx = x[i] - xb[i]
            ddy = y[i] - yb[i]
            if ddx * ddx + ddy * ddy > half_skin2:
                need_rebuild = True
        rebuild = need_rebuild
        # 10. move rods (anisotropic drag; beads are implicit, rebuilt from (R, phi))
        for r in range(n_rod):
            dx, dy = rod_displacement(frx[r], fry[r], ce[r], se[r], prm)
            rod[r, 0] += dx
            rod[r, 1] += dy
            dphi = rod_turn(trq[r], prm)
            if dphi != 0.0:
                rod[r, 2] += dphi
                cd, sd = turn_cs(dphi)
                ce[r], se[r] = turned(ce[r], se[r], cd, sd)
        # the rig's stop rule, at its tracking rate
        if use_stop and (sub + 1) % check_every == 0:
            for i in range(n):
                if active[i] and stop_reached(cls[i], x[i] - x0[i], y[i] - y0[i], th[i] - th0[i],
                                              prm):
                    active[i] = False
    for i in range(n):
        pos[i, 0] = x[i]
        pos[i, 1] = y[i]
        pos[i, 2] = th[i]
    return capped


@njit(cache=True, error_model="numpy", parallel=True)
def simulate(robots, rods, speed, turn, cls, present, obstacles, keys, noisy, prm, n_sub, capped):
    """Advance W worlds in place: robots (W, N, 3), rods (W, R, 3), speed/turn/cls/present
    (W, N), obstacles (W, K, 2), keys (W,), prm a (1,) ``PARAMS_DTYPE`` array; capped (W,) gets
    each world's capped-contact count."""
    for w in prange(robots.shape[0]):
        capped[w] = simulate_world(robots[w], rods[w], speed[w], turn[w], cls[w], present[w],
                                   obstacles[w], keys[w], noisy, prm[0], n_sub)


@njit(cache=True, error_model="numpy")
def simulate_serial(robots, rods, speed, turn, cls, present, obstacles, keys, noisy, prm, n_sub,
                    capped):
    """:func:`simulate` on the calling thread (no thread-pool dispatch: for one or few worlds)."""
    for w in range(robots.shape[0]):
        capped[w] = simulate_world(robots[w], rods[w], speed[w], turn[w], cls[w], present[w],
                                   obstacles[w], keys[w], noisy, prm[0], n_sub)
