"""Cone perception and touch (MODEL.md §3): what robots see of robots, rods, target and obstacles.

Pure numpy arrays in, numpy arrays out; the work runs in numba kernels (split over numba threads
for large swarms). The TorchRL env calls :func:`observe` on the post-step physical state every
step; the rig backend calls the same function on tracked states.
"""

from __future__ import annotations

import math
import numbers

import numba
import numpy as np
from numba import njit, prange

from swarm_rl.envs.simd import wide
from swarm_rl.envs.tasks import segment_points  # bead positions (MODEL.md §1.2), shared with scoring

__all__ = [
    "observe",
    "rod_beads",
    "rod_distance",
    "PART_SIZE",
    "ROBOT_SIGMA_UM",
    "TOUCH_DISTANCE_UM",
    "MAX_CONE_ANGLE",
]

PART_SIZE = 0.01
"""Size that sets an object's angular half-width ``w = atan2(PART_SIZE, r) / 2`` (the authors'
``part_size`` and ``part_size_rod`` defaults): objects are effectively points."""
ROBOT_SIGMA_UM = 6.0
"""Weight scale of a seen robot, um (``true_ss``); beads, target points and obstacles use the bead
spacing instead (MODEL.md §3.2 item 3)."""
TOUCH_DISTANCE_UM = 1.25 * 6.8
"""A robot touches the rod when its nearest bead is at most this far, um; robots closer than this
to each other pass touch along (MODEL.md §3.5)."""
MAX_CONE_ANGLE = 2.0 * math.pi + 0.01
"""Largest accepted total cone angle, rad (the transport task uses 6.2832, just above 2 pi)."""

_TWO_PI = 2.0 * math.pi


# --------------------------------------------------------------------------------------------
# Kernels


# Pass 1 of the kernel (finding each object's cone) runs in float32, eight objects per AVX2
# instruction; the weights min(sigma / r, 1) are float32 too (the output is float32, and so was
# the authors' Fortran), summed in float64. The binning stays exact: objects within
# _BEARING_EPS32 (+ their half-width) of a cone edge go to the exact float64 rule.
_F32 = np.float32
# atan(z) ~ z * P(z^2) on |z| <= tan(pi/8), minimax fit: |error| < 3.6e-9 rad (float32 rounding
# of the evaluation, ~1e-7, dominates).
_ATAN32_C0 = _F32(0.9999998807907104)
_ATAN32_C1 = _F32(-0.33332204818725586)
_ATAN32_C2 = _F32(0.19961990416049957)
_ATAN32_C3 = _F32(-0.1375497579574585)
_ATAN32_C4 = _F32(0.07734919339418411)
_TAN_PI_8_32 = _F32(math.tan(math.pi / 8.0))
_PI_32 = _F32(math.pi)
_PI_2_32 = _F32(0.5 * math.pi)
_PI_4_32 = _F32(0.25 * math.pi)
_ZERO_32 = _F32(0.0)
_ONE_32 = _F32(1.0)
_TINY_32 = _F32(1e-30)
_R_EPS_32 = _F32(1e-10)
_BLOCK = 32
"""Pass 1 works on whole blocks of this many objects (rows of the object table are padded to a
multiple): loops of 30 or 60 would otherwise spend much of their time in scalar remainders."""
_BEARING_EPS32 = 1e-5
"""Bound, rad, on the float32 pass's error in the bearing and in the cone edges it compares with
(at most ~1e-6: rounding of the offsets, the rotation, the polynomial and the edges k dc - C/2)."""
_PARALLEL_MIN_PAIRS = 1 << 15
"""Observer-object pairs (padded rows) from which :func:`observe` splits the rows over numba
threads (about 0.15 ms of work at one thread; the env's W=32, N=30 call is ~92k pairs). Smaller
calls run on the calling thread, where waking the pool would cost about as much as the split
saves. ``numba.set_num_threads(1)`` turns the split off."""

# error_model="numpy" on every kernel: Python's zero-division checks keep LLVM from vectorising
# the loops (the kernel ran ~5x slower with them).


@njit(cache=True, error_model="numpy")
def _bearing32(dx, dy, c, s):
    """Bearing in [-pi, pi], float32, of the offset (dx, dy) from an observer whose heading has
    cosine c and sine s (all float32): atan2 in the observer's frame without a libm call,
    branch-free so that loops over it vectorise.

    One division: with a = min / max of |lx|, |ly|, atan(a) = pi/4 + atan((a - 1) / (a + 1))
    for a > tan(pi/8), and (a - 1) / (a + 1) = (min - max) / (min + max).
    """
    lx = c * dx + s * dy
    ly = c * dy - s * dx
    ax = abs(lx)
    ay = abs(ly)
    big = max(max(ax, ay), _TINY_32)
    small = min(ax, ay)
    reduce = small > _TAN_PI_8_32 * big
    z = (small - big if reduce else small) / (small + big if reduce else big)
    u = z * z
    p = _ATAN32_C4
    p = p * u + _ATAN32_C3
    p = p * u + _ATAN32_C2
    p = p * u + _ATAN32_C1
    p = p * u + _ATAN32_C0
    ang = z * p + (_PI_4_32 if reduce else _ZERO_32)
    ang = _PI_2_32 - ang if ay > ax else ang
    ang = _PI_32 - ang if lx < _ZERO_32 else ang
    return -ang if ly < _ZERO_32 else ang


@njit(cache=True, error_model="numpy")
def _add_object(acc, off, dx, dy, theta, sigma, edges):
    """Add one object at offset (dx, dy) um from an observer heading ``theta`` to ``acc[off:]``.

    The exact rule of MODEL.md §3.2, as the authors compute it: v = min(sigma / r, 1) spread over
    the cones by the overlap of [alpha - w, alpha + w] with each cone.
    """
    cones = edges.shape[0] - 1
    half = -edges[0]
    r = math.sqrt(dx * dx + dy * dy) + 1e-10
    t = (math.atan2(dy, dx) - theta) / _TWO_PI
    alpha = (t - math.floor(t + 0.5)) * _TWO_PI  # the authors' wrap into [-pi, pi)
    w = 0.5 * math.atan2(PART_SIZE, r)
    if abs(alpha) >= half + w:
        return
    v = min(sigma / r, 1.0)
    lo = alpha - w
    hi = alpha + w
    for k in range(cones):
        overlap = min(hi, edges[k + 1]) - max(lo, edges[k])
        if overlap > 0.0:
            acc[off + k] += v * overlap / (2.0 * w)


@njit(cache=True, error_model="numpy")
def _edge(k, cones, cone_angle):
    """Cone edge e_k = -C/2 + C k / K, rad (MODEL.md §3.1); k may be a float holding an int."""
    return -0.5 * cone_angle + cone_angle * k / cones


_LANES = 4
"""Interleaved partial histograms in pass 2 of :func:`_observe_rows`: consecutive objects (mostly
in the same cone) add to different memory cells, so the adds do not wait on each other."""


@njit(cache=True, error_model="numpy")
def _observe_rows(lo, hi, robots, present, obj_x, obj_y, n_obj, team, n_rods, n_beads,
                  n_target, cones, cone_angle, sigma_bead, out):
    """Fill rows lo..hi-1 of ``out`` viewed as (W * N, blocks * cones); absent rows stay as given.

    obj_x, obj_y (W, P >= n_obj, padded to whole _BLOCKs): every object of a world, in the order
    robots (N), rod beads (n_rods * n_beads, rod by rod), target points (n_target; 0 = no target
    block), obstacles (the rest up to n_obj; their block is the last one of ``out`` when it has
    room for it).

    Per observer, pass 1 finds the cone of every object in a branch-free float32 loop that
    vectorises: an object whose interval [alpha - w, alpha + w] provably lies inside one cone,
    away from the +-pi seam, has overlap / 2w = 1 there, which needs only the bound
    w <= PART_SIZE / (2 r) (atan x <= x) and a bearing good to _BEARING_EPS32. The same loop
    computes each object's weight min(sigma / r, 1). Its bin is that cone, K (not seen) or K + 1
    (on or near an edge or the +-pi seam: the exact float64 rule decides). Pass 1 skips the rods
    of other teams and, with cones spanning at most pi, a rod or target wholly behind the
    observer. Pass 2 sums the weights segment by segment (the robots, each rod, the target, the
    obstacles) in float64 into the segment's block and stores them in ``out``'s dtype. One flat
    function: helper calls taking arrays cost more than the sums (numba's reference counting).
    """
    n = robots.shape[1]
    n_pad = obj_x.shape[1]
    width = out.shape[2]
    half = 0.5 * cone_angle
    # float32 pass-1 constants; cone k is [k dc - half, (k + 1) dc - half] to within the
    # _BEARING_EPS32 of the margin
    half32 = _F32(half)
    inv_dc32 = _F32(cones / cone_angle)
    dc32 = _F32(cone_angle / cones)
    top32 = _F32(cones - 1)
    cones32 = _F32(cones)
    seen_not_binned32 = _F32(cones + 1)
    margin_per_inv_r32 = _F32(0.5 * PART_SIZE * (1.0 + 1e-5))  # the factor covers rounding
    eps32 = _F32(_BEARING_EPS32)
    sigma_robot32 = _F32(ROBOT_SIGMA_UM)
    sigma_bead32 = _F32(sigma_bead)
    edges = np.empty(cones + 1)
    for k in range(cones + 1):
        edges[k] = _edge(float(k), cones, cone_angle)
    # segments: (first object, end, block offset, sigma of the exact rule, rod or -1)
    n_seg = 1 + n_rods + (n_target > 0) + (width >= (3 + (n_target > 0)) * cones)
    seg_lo = np.empty(n_seg, np.int64)
    seg_hi = np.empty(n_seg, np.int64)
    seg_off = np.empty(n_seg, np.int64)
    seg_rod = np.full(n_seg, -1, np.int64)
    seg_sigma = np.full(n_seg, sigma_bead)
    seg_lo[0], seg_hi[0], seg_off[0], seg_sigma[0] = 0, n, 0, ROBOT_SIGMA_UM
    for rr in range(n_rods):
        seg_lo[1 + rr] = n + rr * n_beads
        seg_hi[1 + rr] = n + (rr + 1) * n_beads
        seg_off[1 + rr] = cones
        seg_rod[1 + rr] = rr
    sg = 1 + n_rods
    rods_end = n + n_rods * n_beads
    if n_target > 0:
        seg_lo[sg], seg_hi[sg], seg_off[sg] = rods_end, rods_end + n_target, 2 * cones
        sg += 1
    has_obstacles = sg < n_seg
    if has_obstacles:
        seg_lo[sg], seg_hi[sg], seg_off[sg] = rods_end + n_target, n_obj, width - cones
    skip = np.zeros(n_seg, np.bool_)
    behind = -1.1 * PART_SIZE
    weight = np.empty(n_pad, np.float32)  # scratch once per call, not per observer
    rel_x = np.empty(n_pad, np.float32)
    rel_y = np.empty(n_pad, np.float32)
    bins = np.empty(n_pad, np.int32)
    stride = cones + 2
    hist = np.empty(_LANES * stride)
    exact = np.empty(cones)
    acc = np.empty(width)
    for idx in range(lo, hi):
        wi = idx // n
        i = idx - wi * n
        if not present[wi, i]:
            continue
        xi = robots[wi, i, 0]
        yi = robots[wi, i, 1]
        th = robots[wi, i, 2]
        c = math.cos(th)
        s = math.sin(th)
        c32 = _F32(c)
        s32 = _F32(s)
        own = team[wi, i]
        for sg in range(n_seg):  # which segments pass 1 can skip
            skip[sg] = seg_rod[sg] >= 0 and own >= 0 and own != seg_rod[sg]  # another team's rod
            if sg > 0 and sg < n_seg - has_obstacles and half <= 0.5 * math.pi:
                # a segment of points on a line (rod, target) that lies wholly behind the
                # observer, local x <= -PART_SIZE, has every |alpha| >= pi/2 + 2 w: unseen
                first = seg_lo[sg]
                last = seg_hi[sg] - 1
                skip[sg] |= ((c * (obj_x[wi, first] - xi) + s * (obj_y[wi, first] - yi) < behind)
                             & (c * (obj_x[wi, last] - xi) + s * (obj_y[wi, last] - yi) < behind))
        sg = 0
        while sg < n_seg:  # pass 1 over each run of segments not skipped, in whole blocks
            if skip[sg]:
                sg += 1
                continue
            run_end = sg
            while run_end + 1 < n_seg and not skip[run_end + 1]:
                run_end += 1
            q_lo = (seg_lo[sg] // _BLOCK) * _BLOCK  # whole, aligned blocks: the vector loops
            q_hi = min(-(-seg_hi[run_end] // _BLOCK) * _BLOCK, n_pad)  # need no scalar tail
            sg = run_end + 1
            # unsigned indices: numba adds no negative-index wrap-around, so LLVM sees
            # contiguous loads and stores (signed ones became gathers and scatters)
            for qq in range(q_hi - q_lo):  # offsets: float64 in, float32 out
                q = np.uint64(q_lo + qq)
                rel_x[q] = _F32(obj_x[wi, q] - xi)
                rel_y[q] = _F32(obj_y[wi, q] - yi)
            for qq in range(q_hi - q_lo):  # all float32: eight lanes per instruction
                q = np.uint64(q_lo + qq)
                dx = rel_x[q]
                dy = rel_y[q]
                inv = _ONE_32 / (math.sqrt(dx * dx + dy * dy) + _R_EPS_32)
                a = _bearing32(dx, dy, c32, s32)
                margin = margin_per_inv_r32 * inv + eps32
                kf = np.floor((a + half32) * inv_dc32)
                kf = _ZERO_32 if kf < _ZERO_32 else (top32 if kf > top32 else kf)
                low = kf * dc32 - half32
                inside = ((a - margin >= low) & (a + margin <= low + dc32)
                          & (abs(a) + margin < _PI_32))
                seen = abs(a) < half32 + margin
                bins[q] = np.int32(kf if inside else (seen_not_binned32 if seen else cones32))
                weight[q] = min((sigma_robot32 if q_lo + qq < n else sigma_bead32) * inv, _ONE_32)
        for j in range(n):  # the robots block sees present robots j != i only
            if j == i or not present[wi, j]:
                bins[j] = cones
        for k in range(width):
            acc[k] = 0.0
        for sg in range(n_seg):  # pass 2
            if skip[sg]:
                continue
            for k in range(_LANES * stride):
                hist[k] = 0.0
            for qq in range(seg_hi[sg] - seg_lo[sg]):
                q = np.uint64(seg_lo[sg] + qq)
                hist[np.uint64((q & (_LANES - 1)) * stride + bins[q])] += weight[q]
            off = seg_off[sg]
            rare = 0.0  # weights are > 0: a nonzero K + 1 cell means an object for the exact rule
            for lane in range(_LANES):
                rare += hist[lane * stride + cones + 1]
            if rare > 0.0:  # ~1e-3 of objects
                for k in range(cones):
                    exact[k] = 0.0
                for q in range(seg_lo[sg], seg_hi[sg]):
                    if bins[q] == cones + 1:
                        _add_object(exact, 0, obj_x[wi, q] - xi, obj_y[wi, q] - yi, th,
                                    seg_sigma[sg], edges)
                for k in range(cones):
                    acc[off + k] += exact[k]
            for k in range(cones):
                total = hist[k]
                for lane in range(1, _LANES):
                    total += hist[lane * stride + k]
                acc[off + k] += total
        for k in range(width):
            out[wi, i, k] = acc[k]


@njit(parallel=True, cache=True, error_model="numpy")
def _observe_parallel(n_chunks, robots, present, obj_x, obj_y, n_obj, team, n_rods,
                      n_beads, n_target, cones, cone_angle, sigma_bead, out):
    """:func:`_observe_rows` over all W * N rows, split into n_chunks contiguous runs of rows."""
    total = robots.shape[0] * robots.shape[1]
    for chunk in prange(n_chunks):
        _observe_rows(chunk * total // n_chunks, (chunk + 1) * total // n_chunks, robots,
                      present, obj_x, obj_y, n_obj, team, n_rods, n_beads, n_target, cones,
                      cone_angle, sigma_bead, out)


# 512-bit vectors where the CPU has them (envs/simd.py): the object loops run 16 floats per op
_observe_rows = wide(_observe_rows)
_observe_parallel = wide(_observe_parallel)


@njit(cache=True, error_model="numpy")
def _object_table(robots, rods, target, obstacles, spacing, n_beads):
    """(obj_x, obj_y), each (W, P) with P padded with zeros to whole _BLOCKs: per world the
    robots, the rods' beads (rod by rod), the target's virtual points (target (W, 3) or (W, 0))
    and the obstacles (W, K, 2), the object order of :func:`_observe_rows`; beads as
    :func:`rod_beads` places them (the oracle tests compare against those)."""
    n_worlds, n = robots.shape[0], robots.shape[1]
    n_rods = rods.shape[1]
    n_target = n_beads if target.shape[1] == 3 else 0
    n_obj = n + n_rods * n_beads + n_target + obstacles.shape[1]
    n_pad = -(-n_obj // _BLOCK) * _BLOCK
    obj_x = np.zeros((n_worlds, n_pad))  # the padding (zeros) only fills pass 1's vectors
    obj_y = np.zeros((n_worlds, n_pad))
    c_beads = 0.5 * (n_beads - 1)
    for wi in range(n_worlds):
        for i in range(n):
            obj_x[wi, i] = robots[wi, i, 0]
            obj_y[wi, i] = robots[wi, i, 1]
        q = n
        for rr in range(n_rods + (n_target > 0)):
            pose = rods[wi, rr] if rr < n_rods else target[wi]
            ex = math.cos(pose[2])
            ey = math.sin(pose[2])
            for j in range(n_beads):
                off = (j - c_beads) * spacing
                obj_x[wi, q] = pose[0] + off * ex
                obj_y[wi, q] = pose[1] + off * ey
                q += 1
        for k in range(obstacles.shape[1]):
            obj_x[wi, q] = obstacles[wi, k, 0]
            obj_y[wi, q] = obstacles[wi, k, 1]
            q += 1
    return obj_x, obj_y


@njit(cache=True, error_model="numpy")
def _nearest_bead_kernel(robots, rods, spacing, n_beads, out):
    """out[w, i] = distance from robot i to its nearest bead of any rod (inf without rods).

    In a rod's frame a robot at axial t and normal offset h is nearest to the bead whose axial
    coordinate is nearest to t (the beads are evenly spaced on a line): O(1) per robot and rod.
    """
    n_worlds, n = robots.shape[0], robots.shape[1]
    c_beads = 0.5 * (n_beads - 1)
    for wi in range(n_worlds):
        for i in range(n):
            out[wi, i] = np.inf
        for rr in range(rods.shape[1]):
            ex = math.cos(rods[wi, rr, 2])
            ey = math.sin(rods[wi, rr, 2])
            for i in range(n):
                px = robots[wi, i, 0] - rods[wi, rr, 0]
                py = robots[wi, i, 1] - rods[wi, rr, 1]
                t = px * ex + py * ey
                h = -px * ey + py * ex
                j = min(max(np.floor(t / spacing + c_beads + 0.5), 0.0), n_beads - 1.0)
                a = (j - c_beads) * spacing - t
                out[wi, i] = min(out[wi, i], a * a + h * h)
        for i in range(n):
            out[wi, i] = math.sqrt(out[wi, i])


@njit(cache=True, error_model="numpy")
def _touch_kernel(robots, present, near, touch_um, out):
    """out[w, i] = robot i touches a rod or is chained to one through robots closer than touch_um.

    A flood fill from the touching robots over the contact graph of present robots: O(N^2) per
    world at worst, no N x N matrix.
    """
    n_worlds, n = robots.shape[0], robots.shape[1]
    lim2 = touch_um * touch_um
    for wi in range(n_worlds):
        stack = np.empty(n, np.int64)
        top = 0
        for i in range(n):
            if present[wi, i] and near[wi, i] <= touch_um:
                out[wi, i] = True
                stack[top] = i
                top += 1
        while top > 0:
            top -= 1
            i = stack[top]
            for j in range(n):
                if present[wi, j] and not out[wi, j]:
                    dx = robots[wi, j, 0] - robots[wi, i, 0]
                    dy = robots[wi, j, 1] - robots[wi, i, 1]
                    if dx * dx + dy * dy < lim2:
                        out[wi, j] = True
                        stack[top] = j
                        top += 1


# --------------------------------------------------------------------------------------------
# Input checks (cheap: shapes, dtypes, finiteness)


def _real_array(name, x, want):
    """x as a contiguous float64 array of shape ``want`` (letters: any size, ints: exact)."""
    a = np.asarray(x)
    if a.dtype.kind not in "fiu":
        raise TypeError(f"{name} must hold real numbers, got dtype {a.dtype}")
    if a.ndim != len(want) or any(isinstance(w, int) and s != w for s, w in zip(a.shape, want)):
        raise ValueError(f"{name} must have shape ({', '.join(map(str, want))}), got {a.shape}")
    return np.ascontiguousarray(a, dtype=np.float64)


def _check_finite(name, a):
    if not np.isfinite(a).all():
        raise ValueError(f"{name} holds non-finite values (nan or inf)")


def _check_world_count(name, a, n_worlds):
    if a.shape[0] != n_worlds:
        raise ValueError(f"{name} has {a.shape[0]} worlds (dim 0) but robots has {n_worlds}")


def _check_count(name, value, low):
    """An int (not a bool) >= low, else TypeError / ValueError naming it."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an int, got {type(value).__name__}")
    if value < low:
        raise ValueError(f"{name} must be >= {low}, got {value}")


def _check_number(name, value, inside, what):
    """A real number (not a bool) for which ``inside(value)`` holds, else ValueError: ``name``
    must be ``what``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not inside(value):
        raise ValueError(f"{name} must be {what}, got {value!r}")


def _bead_geometry(rod_length_um, n_beads):
    _check_count("n_beads", n_beads, 2)
    _check_number("rod_length_um", rod_length_um, lambda v: 0.0 < v < math.inf, "a finite number > 0")
    return float(rod_length_um) / (n_beads - 1)


def _robots_rods(robots, rods):
    robots = _real_array("robots", robots, ("W", "N", 3))
    rods = _real_array("rods", rods, ("W", "R", 3))
    _check_world_count("rods", rods, robots.shape[0])
    _check_finite("rods", rods)
    return robots, rods


def _check_cones(cones, cone_angle):
    _check_count("cones", cones, 1)
    _check_number("cone_angle", cone_angle, lambda v: 0.0 < v <= MAX_CONE_ANGLE,
                  "a number in (0, 2*pi + 0.01] rad")


def _present_mask(present, robots):
    """present as a contiguous (W, N) bool array; robots must be finite where present."""
    shape = robots.shape[:2]
    if present is None:
        _check_finite("robots", robots)
        return np.ones(shape, dtype=bool)
    present = np.asarray(present)
    if present.dtype != np.bool_:
        raise TypeError(f"present must be a bool array, got dtype {present.dtype}")
    if present.shape != shape:
        raise ValueError(f"present must have shape {shape} (W, N), got {present.shape}")
    if not np.isfinite(robots).all():
        _check_finite("robots (rows marked present)", robots[present])
    return np.ascontiguousarray(present)


def _team_array(team, n_worlds, n, n_rods):
    """team as a contiguous (W, N) int64 array of rod indices; -1 everywhere (all rods) if None."""
    if team is None:
        return np.full((n_worlds, n), -1, dtype=np.int64)
    team = np.asarray(team)
    if team.dtype.kind not in "iu":
        raise TypeError(f"team must be an integer array, got dtype {team.dtype}")
    if team.shape not in ((n,), (n_worlds, n)):
        raise ValueError(f"team must have shape {(n,)} or {(n_worlds, n)}, got {team.shape}")
    if team.size and (team.min() < 0 or team.max() >= n_rods):
        raise ValueError(f"team values must index the {n_rods} rods (0..{n_rods - 1}), "
                         f"got values from {team.min()} to {team.max()}")
    return np.ascontiguousarray(np.broadcast_to(team, (n_worlds, n)), dtype=np.int64)


def _target_array(target, n_worlds):
    """target as a contiguous (W, 3) float64 array (centre and angle), or (W, 0) if None."""
    if target is None:
        return np.zeros((n_worlds, 0))
    target = _real_array("target", target, ("W", 3))
    _check_world_count("target", target, n_worlds)
    _check_finite("target", target)
    return target


def _obstacle_points(obstacles, n_worlds):
    """(W, K, 2) obstacle positions from (K, 2) or (W, K, 2); (W, 0, 2) if obstacles is None."""
    if obstacles is None:
        return np.zeros((n_worlds, 0, 2))
    obstacles = np.asarray(obstacles)
    if obstacles.ndim == 2:  # the same points in every world
        obstacles = np.broadcast_to(obstacles, (n_worlds,) + obstacles.shape)
    obstacles = _real_array("obstacles", obstacles, ("W", "K", 2))
    _check_world_count("obstacles", obstacles, n_worlds)
    _check_finite("obstacles", obstacles)
    return obstacles


# --------------------------------------------------------------------------------------------
# Public API


def rod_beads(rods, rod_length_um: float = 96.0, n_beads: int = 60) -> np.ndarray:
    """Bead positions of rigid rods, um.

    rods (W, R, 3): centre X, Y (um) and axis angle phi (rad). Bead j (0-based) sits at
    centre + (j - (n_beads - 1) / 2) * d * (cos phi, sin phi), d = rod_length_um / (n_beads - 1).
    Returns float64 (W, R, n_beads, 2).
    """
    _bead_geometry(rod_length_um, n_beads)  # validates
    rods = _real_array("rods", rods, ("W", "R", 3))
    _check_finite("rods", rods)
    return segment_points(rods, float(rod_length_um), n_beads)


def rod_distance(robots, rods, rod_length_um: float = 96.0, n_beads: int = 60) -> np.ndarray:
    """Distance from each robot to its nearest bead of any rod, um (``near2``, MODEL.md §3.5).

    robots (W, N, 3) x, y um and heading rad; rods (W, R, 3). Returns float64 (W, N); inf where
    there are no rods, nan for a robot with non-finite coordinates.
    """
    spacing = _bead_geometry(rod_length_um, n_beads)
    robots, rods = _robots_rods(robots, rods)
    out = np.empty(robots.shape[:2])
    _nearest_bead_kernel(robots, rods, spacing, n_beads, out)
    return out


def observe(robots, rods, *, cones: int, cone_angle: float, target=None, obstacles=None,
            present=None, team=None, rod_length_um: float = 96.0,
            n_beads: int = 60, return_distance: bool = False):
    """Cone observations and touch flags of every robot (MODEL.md §3).

    robots (W, N, 3): x_um, y_um, heading theta_rad (CCW from +x, any winding).
    rods (W, R, 3): centre X_um, Y_um, axis angle phi_rad; n_beads beads each (:func:`rod_beads`).
    cones, cone_angle: K cones spanning cone_angle rad centred on the heading; cone 0 is the most
        clockwise (the robot's right). cone_angle in (0, 2 pi + 0.01]; no wrap-around at +-pi.
    target (W, 3) or None: centre and angle of the target segment, n_beads virtual points built
        like a rod; adds a block.
    obstacles (K, 2), (W, K, 2) or None: fixed points, um; adds a block (last).
    present (W, N) bool or None (all present): absent robots are seen by no one and observe
        nothing (zero row, touch False); their coordinates may be non-finite.
    team (N,) or (W, N) int or None: robot i's rod block sees only rod team[i] (multi-rod task);
        None: every robot sees every rod. Touch always counts every rod.

    Returns obs float32 (W, N, blocks * cones), blocks in the order robots, rod, target (if
    given), obstacles (if given); and touch bool (W, N): nearest bead within 8.5 um, propagated
    through chains of present robots closer than 8.5 um to each other. With
    ``return_distance``, also the (W, N) float64 nearest-bead distance (:func:`rod_distance`,
    computed once for both).
    """
    spacing = _bead_geometry(rod_length_um, n_beads)
    _check_cones(cones, cone_angle)
    robots, rods = _robots_rods(robots, rods)
    n_worlds, n = robots.shape[:2]
    present = _present_mask(present, robots)
    team = _team_array(team, n_worlds, n, rods.shape[1])
    blocks = 2 + (target is not None) + (obstacles is not None)
    target = _target_array(target, n_worlds)  # (W, 3) or (W, 0)
    obst_pts = _obstacle_points(obstacles, n_worlds)  # (W, K or 0, 2)
    obj_x, obj_y = _object_table(robots, rods, target, obst_pts, spacing, n_beads)
    obs = np.zeros((n_worlds, n, blocks * cones), dtype=np.float32)
    n_target = n_beads if target.shape[1] else 0
    n_obj = n + rods.shape[1] * n_beads + n_target + obst_pts.shape[1]
    args = (robots, present, obj_x, obj_y, n_obj, team, rods.shape[1], n_beads, n_target,
            int(cones), float(cone_angle), spacing, obs)
    threads = numba.get_num_threads()
    if threads > 1 and n_worlds * n * obj_x.shape[1] >= _PARALLEL_MIN_PAIRS:
        _observe_parallel(min(8 * threads, n_worlds * n), *args)
    else:
        _observe_rows(0, n_worlds * n, *args)
    near = np.empty((n_worlds, n))
    _nearest_bead_kernel(robots, rods, spacing, n_beads, near)
    touch = np.zeros((n_worlds, n), dtype=bool)
    _touch_kernel(robots, present, near, TOUCH_DISTANCE_UM, touch)
    if return_distance:
        return obs, touch, near
    return obs, touch
