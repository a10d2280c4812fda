"""numba kernels of the physics engine: one action (``n_substeps`` Euler-Maruyama substeps) for
many independent worlds, parallel over worlds (MODEL.md §2.3).

Called only by :func:`swarm_rl.envs.physics.step`, which validates and packs the inputs.
Exactness rules kept here: every force on a robot or rod is summed in ascending partner index, so
an absent robot (skipped) gives bit-for-bit the result of the world without it; Verlet lists only
prune pairs that are certainly out of range, so they never change a result.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from swarm_rl.envs.noise import fill_normals, seed_state

# Layout of the packed float64 parameter vector (see physics._pack_params).
P_DT, P_ZETA, P_ZPAR, P_ZPERP, P_ZROT = 0, 1, 2, 3, 4
P_SIGMA, P_FMAX, P_EPS12, P_D, P_MUT, P_MUF = 5, 6, 7, 8, 9, 10
P_VF, P_VT, P_OMEGA, P_RM, P_RR, P_RRS, P_SV, P_RTURN = 11, 12, 13, 14, 15, 16, 17, 18
P_STOPD, P_STOPA, P_SKIN, P_RCAP2 = 19, 20, 21, 22
N_PARAMS = 23

_NBR_CAP = 48  # Verlet neighbours (j > i) per robot before falling back to all pairs
_OBS_CAP = 64  # obstacle points near one robot before falling back to all obstacles
_BRUTE_N = 64  # below this many robots, lists are built by an all-pairs scan


@njit(cache=True, error_model="numpy", inline="always")
def _kernel(r2, sigma2, eps12, fmax):
    """Scalar g(r^2) of the truncated repulsive LJ kernel and whether the cap bound.
    Coincident points (r = 0) have no direction: no force, counted as capped."""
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
def _turn_cs(dth):
    """(cos dth, sin dth) of a turn increment: Taylor terms, exact to double precision, for
    |dth| < 0.01 (every noiseless substep), the trig functions otherwise."""
    if abs(dth) < 0.01:
        d2 = dth * dth
        return (1.0 - d2 * (0.5 - d2 * (1.0 / 24.0 - d2 / 720.0)),
                dth * (1.0 - d2 * (1.0 / 6.0 - d2 * (1.0 / 120.0 - d2 / 5040.0))))
    return math.cos(dth), math.sin(dth)


@njit(cache=True, error_model="numpy", inline="always")
def _rotate(cth, sth, i, dth):
    """Turn the cached heading vector of robot i by dth (avoids two trig calls per substep)."""
    cd, sd = _turn_cs(dth)
    c = cth[i]
    s = sth[i]
    cth[i] = c * cd - s * sd
    sth[i] = s * cd + c * sd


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
    if n <= _BRUTE_N:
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
            cx = np.int64(math.floor(x[i] / rc))
            cy = np.int64(math.floor(y[i] / rc))
            keys[i] = (cx << np.int64(32)) + cy if pres[i] else np.iinfo(np.int64).max
        order = np.argsort(keys)
        skeys = keys[order]
        for i in range(n):
            nbr_ptr[i] = count
            if not pres[i]:
                continue
            cx = np.int64(math.floor(x[i] / rc))
            cy = np.int64(math.floor(y[i] / rc))
            start = count
            for ddx in range(-1, 2):
                for ddy in range(-1, 2):
                    key = ((cx + ddx) << np.int64(32)) + (cy + ddy)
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


@njit(cache=True, error_model="numpy", inline="always")
def _bead_range(t, half, d, m):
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


@njit(cache=True, error_model="numpy")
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
    tol = 1e-13 * (scale + 1e-300)
    for _ in range(200):
        s = 0.0
        n_stick = 0
        for m in range(n_touch):
            z = zeta * (u_rob[m] - u)
            if z > cap[m]:
                z = cap[m]
            elif z < -cap[m]:
                z = -cap[m]
            else:
                n_stick += 1
            phi[m] = z
            s += z
        h = zpar * u - a_force - s
        if abs(h) <= tol + 1e-13 * zpar * abs(u):
            break
        if h < 0.0:
            lo = u
        else:
            hi = u
        un = u - h / (zpar + zeta * n_stick)
        if not (lo < un < hi):
            un = 0.5 * (lo + hi)
        if un == u:
            break
        u = un
    return u


@njit(cache=True, error_model="numpy", inline="always")
def _constants(prm, n_beads):
    """The derived constants of one action, shared by this kernel and the lock-step one (their
    results are identical only while they compute these identically)."""
    dt = prm[P_DT]
    zeta = prm[P_ZETA]
    sigma = prm[P_SIGMA]
    d = prm[P_D]
    rm, rr, rrs, sv, rturn = prm[P_RM], prm[P_RR], prm[P_RRS], prm[P_SV], prm[P_RTURN]
    stop_d2 = prm[P_STOPD] * prm[P_STOPD]
    stop_a = prm[P_STOPA]
    skin = prm[P_SKIN]
    rod_len = d * (n_beads - 1)
    return (dt, zeta, 1.0 / zeta, dt / zeta,  # dt / zeta: mobility times dt (no divisions later)
            sigma, sigma * sigma, prm[P_FMAX], prm[P_EPS12], d, prm[P_MUT], prm[P_MUF], rm, rr,
            rrs,
            math.sqrt(rm * rm + sv * sv),  # noise along the heading, forward
            math.sqrt(rm * rm + sv * sv + rturn * rturn),  # ... turning
            math.sqrt(rm * rm + rturn * rturn),  # across the heading, turning
            stop_d2, stop_a, math.isfinite(stop_d2) or math.isfinite(stop_a),
            (sigma + skin) * (sigma + skin), 0.25 * skin * skin, 0.5 * (n_beads - 1), rod_len,
            0.5 * rod_len + sigma)


@njit(cache=True, error_model="numpy", inline="always")
def _drive_force(active, present, a, c, s, noisy, n1, n2, n3, zeta, v_fwd, v_turn, omega, rm,
                 rr, rrs, s_par_fwd, s_par_turn, s_perp_turn):
    """Force and turning rate of one robot's drive and noise (MODEL.md §2.3 steps 1 and 5):
    (fx, fy, omega). Heading (c, s); n1..n3 its three draws (ignored when not noisy)."""
    if not active:
        if noisy and present:
            return zeta * rm * n1, zeta * rm * n2, rrs * n3
        return 0.0, 0.0, 0.0
    v = v_fwd if a == 1 else v_turn
    om = 0.0
    if noisy:
        # rm*xi + sv*xi' along the heading == one draw per heading-frame axis
        sp = s_par_fwd if a == 1 else s_par_turn
        sq = rm if a == 1 else s_perp_turn
        fx = zeta * ((v + sp * n1) * c - sq * n2 * s)
        fy = zeta * ((v + sp * n1) * s + sq * n2 * c)
        om = rr * n3
    else:
        fx = zeta * v * c
        fy = zeta * v * s
    if a == 2:
        om += omega
    elif a == 3:
        om -= omega
    return fx, fy, om


@njit(cache=True, error_model="numpy", inline="always")
def _rod_obstacle(X, Y, ex, ey, ox, oy, sigma, sigma2, lim, d, n_beads, eps12, fmax):
    """Force (fx, fy) and torque about the rod centre of one obstacle point on one rod (centre
    X, Y, axis (ex, ey)), summed over the beads in range (full kernel force), and the number of
    capped contacts."""
    px = ox - X
    py = oy - Y
    t = px * ex + py * ey
    h = -px * ey + py * ex
    fx = fy = tq = 0.0
    capped = 0
    if abs(h) >= sigma or abs(t) >= lim:
        return fx, fy, tq, capped
    c_beads = 0.5 * (n_beads - 1)
    lo, hi = _bead_range(t, math.sqrt(sigma2 - h * h), d, n_beads)
    for j in range(lo, hi + 1):
        sj = (j - c_beads) * d
        sx = X + sj * ex - ox
        sy = Y + sj * ey - oy
        r2 = sx * sx + sy * sy
        if r2 < sigma2:
            g, cp = _kernel(r2, sigma2, eps12, fmax)
            capped += cp
            fx += g * sx
            fy += g * sy
            tq += sj * (ex * g * sy - ey * g * sx)
    return fx, fy, tq, capped


@njit(cache=True, error_model="numpy", inline="always")
def _rod_rod(xa, ya, ca, sa_, xb, yb, cb, sb_, sigma, sigma2, lim, rod_len, d, n_beads, eps12,
             fmax):
    """Bead-bead forces between rods a and b (full kernel): (fx, fy) on rod b (rod a gets the
    opposite), the torques on a and b about their centres, and the capped count."""
    fx = fy = ta = tb = 0.0
    capped = 0
    dcx = xb - xa
    dcy = yb - ya
    if dcx * dcx + dcy * dcy >= (rod_len + sigma) * (rod_len + sigma):
        return fx, fy, ta, tb, capped
    c_beads = 0.5 * (n_beads - 1)
    for ja in range(n_beads):
        s_a = (ja - c_beads) * d
        bax = xa + s_a * ca
        bay = ya + s_a * sa_
        px = bax - xb
        py = bay - yb
        t = px * cb + py * sb_
        h = -px * sb_ + py * cb
        if abs(h) >= sigma or abs(t) >= lim:
            continue
        lo, hi = _bead_range(t, math.sqrt(sigma2 - h * h), d, n_beads)
        for jb in range(lo, hi + 1):
            s_b = (jb - c_beads) * d
            sx = xb + s_b * cb - bax
            sy = yb + s_b * sb_ - bay
            r2 = sx * sx + sy * sy
            if r2 < sigma2:
                g, cp = _kernel(r2, sigma2, eps12, fmax)
                capped += cp
                fx += g * sx
                fy += g * sy
                ta += s_a * (ca * g * sy - sa_ * g * sx)
                tb += s_b * (cb * g * sy - sb_ * g * sx)
    return fx, fy, ta, tb, capped


@njit(cache=True, error_model="numpy")
def _simulate_world(pos, rod, act, pres, obst, key, noisy, prm, n_sub, n_beads, check_every):
    """Advance one world in place by one action. pos (N, 3), rod (R, 3). Returns capped count."""
    n = pos.shape[0]
    n_rod = rod.shape[0]
    (dt, zeta, inv_zeta, dt_zeta, sigma, sigma2, fmax, eps12, d, mu_t, mu_f, rm, rr, rrs,
     s_par_fwd, s_par_turn, s_perp_turn, stop_d2, stop_a, use_stop, rc2, half_skin2, c_beads,
     rod_len, lim) = _constants(prm, n_beads)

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
        active[i] = pres[i] and act[i] > 0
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
    nbr_idx = np.empty(_NBR_CAP * n, dtype=np.int64)
    obs_ptr = np.zeros(n + 1, dtype=np.int64)
    obs_idx = np.empty(_OBS_CAP * n, dtype=np.int64)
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
            brute_r, brute_o = _build_lists(x, y, pres, obst, rc2, nbr_ptr, nbr_idx, obs_ptr, obs_idx)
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
            fx[i], fy[i], om[i] = _drive_force(active[i], pres[i], act[i], cth[i], sth[i], noisy,
                                               n1, n2, n3, zeta, prm[P_VF], prm[P_VT],
                                               prm[P_OMEGA], rm, rr, rrs, s_par_fwd, s_par_turn,
                                               s_perp_turn)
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
                        g, cp = _kernel(r2, sigma2, eps12, fmax)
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
                    g, cp = _kernel(r2, sigma2, eps12, fmax)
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
                px = x[i] - rod[r, 0]
                py = y[i] - rod[r, 1]
                t = px * ex + py * ey
                h = -px * ey + py * ex
                if abs(h) >= sigma or abs(t) >= lim:
                    continue
                h2 = h * h
                lo, hi = _bead_range(t, math.sqrt(sigma2 - h2), d, n_beads)
                f_par = 0.0  # axial force on the rod from this robot (before mu_t), rod frame
                g_sum = 0.0  # sum of g: the normal force is -h * g_sum
                sg_sum = 0.0  # sum of s_j * g: the torque about the rod centre is -h * sg_sum
                for j in range(lo, hi + 1):
                    sj = (j - c_beads) * d
                    a_j = sj - t
                    r2 = a_j * a_j + h2
                    if r2 < sigma2:
                        g, cp = _kernel(r2, sigma2, eps12, fmax)
                        capped += cp
                        f_par += g * a_j
                        sg_sum += sj * g
                        g_sum += g
                if g_sum == 0.0:
                    continue
                f_nrm = -(h * g_sum)  # normal force on the rod from this robot
                torque = -(h * sg_sum)
                fperp[i, r] = g_sum * abs(h)
                touch_idx[r, n_touch[r]] = i
                n_touch[r] += 1
                f_par *= 1.0 - mu_t
                tx = f_par * ex - f_nrm * ey
                ty = f_par * ey + f_nrm * ex
                fx[i] -= tx
                fy[i] -= ty
                frx[r] += tx
                fry[r] += ty
                trq[r] += torque
        # 6. rod-obstacle (full kernel force)
        for r in range(n_rod):
            for k in range(k_obst):
                gx, gy, tq, cp = _rod_obstacle(rod[r, 0], rod[r, 1], ce[r], se[r], obst[k, 0],
                                               obst[k, 1], sigma, sigma2, lim, d, n_beads, eps12,
                                               fmax)
                capped += cp
                frx[r] += gx
                fry[r] += gy
                trq[r] += tq
        # 6b. rod-rod (bead-bead, full kernel force, both rods move)
        for ra in range(n_rod):
            for rb in range(ra + 1, n_rod):
                gx, gy, ta, tb, cp = _rod_rod(rod[ra, 0], rod[ra, 1], ce[ra], se[ra], rod[rb, 0],
                                              rod[rb, 1], ce[rb], se[rb], sigma, sigma2, lim,
                                              rod_len, d, n_beads, eps12, fmax)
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
                    u_rob[m] = (fx[i] * ex + fy[i] * ey) * inv_zeta
                    caps[m] = mu_f * fperp[i, r]
                a_force = frx[r] * ex + fry[r] * ey
                u_rod_prev[r] = _solve_friction(nt, u_rob, caps, a_force, zeta, prm[P_ZPAR],
                                                u_rod_prev[r], phi)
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
                _rotate(cth, sth, i, dth)
            ddx = x[i] - xb[i]
            ddy = y[i] - yb[i]
            if ddx * ddx + ddy * ddy > half_skin2:
                need_rebuild = True
        rebuild = need_rebuild
        # 10. move rods (anisotropic drag; beads are implicit, rebuilt from (R, phi))
        for r in range(n_rod):
            ex, ey = ce[r], se[r]
            fpar = frx[r] * ex + fry[r] * ey
            fpx = fpar * ex
            fpy = fpar * ey
            rod[r, 0] += dt * (fpx / prm[P_ZPAR] + (frx[r] - fpx) / prm[P_ZPERP])
            rod[r, 1] += dt * (fpy / prm[P_ZPAR] + (fry[r] - fpy) / prm[P_ZPERP])
            dphi = dt * trq[r] / prm[P_ZROT]
            if dphi != 0.0:
                rod[r, 2] += dphi
                _rotate(ce, se, r, dphi)
        # the rig's stop rule, at its tracking rate
        if use_stop and (sub + 1) % check_every == 0:
            for i in range(n):
                if active[i]:
                    if act[i] == 1:
                        ddx = x[i] - x0[i]
                        ddy = y[i] - y0[i]
                        if ddx * ddx + ddy * ddy >= stop_d2:
                            active[i] = False
                    elif abs(th[i] - th0[i]) >= stop_a:
                        active[i] = False
    for i in range(n):
        pos[i, 0] = x[i]
        pos[i, 1] = y[i]
        pos[i, 2] = th[i]
    return capped


@njit(cache=True, error_model="numpy", parallel=True)
def simulate(robots, rods, actions, present, obstacles, keys, noisy, prm, n_sub, n_beads,
             check_every, capped):
    """Advance W worlds in place: robots (W, N, 3), rods (W, R, 3), obstacles (W, K, 2)."""
    for w in prange(robots.shape[0]):
        capped[w] = _simulate_world(robots[w], rods[w], actions[w], present[w], obstacles[w],
                                    keys[w], noisy, prm, n_sub, n_beads, check_every)


@njit(cache=True, error_model="numpy")
def simulate_serial(robots, rods, actions, present, obstacles, keys, noisy, prm, n_sub, n_beads,
                    check_every, capped):
    """:func:`simulate` on the calling thread (no thread-pool dispatch: for one or few worlds)."""
    for w in range(robots.shape[0]):
        capped[w] = _simulate_world(robots[w], rods[w], actions[w], present[w], obstacles[w],
                                    keys[w], noisy, prm, n_sub, n_beads, check_every)
