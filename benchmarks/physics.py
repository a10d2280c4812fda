"""Physics engine speed: world-steps per second (one world-step = one action = all substeps).

    python benchmarks/physics.py [--n 30 100 200 1000] [--w 1 32] [--steps 10] [--counterfactual B]

Robots either spread on the start grid (MODEL.md §5) or packed around the rod facing it (the
expensive case: many contacts, friction active); noise on, uniformly random actions, as the
authors' engine was measured. The Fortran figures (ms per world-step, one core, same machines)
are printed alongside.
"""

from __future__ import annotations

import argparse
import math
import resource
import time

import numpy as np

from swarm_rl.envs import simd
from swarm_rl.envs.physics import PhysicsParams, step
from swarm_rl.envs.tasks import start_grid  # the MODEL.md §5 start grid

FORTRAN_MS = {30: (5.3, 8.4), 100: (20.8, 32.9), 200: (48.0, 75.0), 1000: (460.0, 623.0)}


def packed_at_rod(n: int, spacing: float = 6.2) -> np.ndarray:
    """The n hexagonal-lattice sites nearest to the vertical rod (not overlapping it), facing it."""
    m = int(math.sqrt(n)) + 30
    i, j = np.meshgrid(np.arange(-m, m + 1), np.arange(-m, m + 1))
    x = (i + 0.5 * (j % 2)).ravel() * spacing + 0.5 * spacing
    y = j.ravel() * spacing * math.sqrt(3) / 2
    dist = np.hypot(x, np.clip(np.abs(y) - 48.0, 0.0, None))
    keep = dist > 6.0
    x, y, dist = x[keep], y[keep], dist[keep]
    order = np.argsort(dist, kind="stable")[:n]
    x, y = x[order], y[order]
    theta = np.where(x < 0, 0.0, math.pi)  # heading towards the rod axis
    return np.column_stack([x, y, theta])


def bench(n: int, w: int, layout: str, steps: int, params: PhysicsParams) -> float:
    rng = np.random.default_rng(0)
    one = start_grid(n, rng) if layout == "grid" else packed_at_rod(n)
    robots = np.repeat(one[None], w, axis=0)
    rods = np.repeat(np.array([[[0.0, 0.0, math.pi / 2]]]), w, axis=0)
    # lockstep=False: these are W independent worlds (identical copies would otherwise be run in
    # lock-step groups, the counterfactual layout, which benchmarks/credit.py measures)
    step(robots, rods, rng.integers(0, 4, size=(w, n)), params, rng=rng, lockstep=False)  # warm up
    t0 = time.perf_counter()
    for _ in range(steps):
        robots, rods = step(robots, rods, rng.integers(0, 4, size=(w, n)), params, rng=rng,
                            lockstep=False)
    return (time.perf_counter() - t0) / (steps * w)


def credit_layout(n: int, b: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The credit layout: B envs x (1 virtual + N one-robot-removed) worlds from the packed start
    with one rod, each env's worlds under the same random actions -> robots (W, N, 3), rods
    (W, 1, 3), actions (W, N), present (W, N); W = B (N + 1)."""
    rng = np.random.default_rng(0)
    w = b * (n + 1)
    robots = np.repeat(packed_at_rod(n)[None], w, axis=0)
    rods = np.repeat(np.array([[[0.0, 0.0, math.pi / 2]]]), w, axis=0)
    actions = np.repeat(rng.integers(0, 4, size=(b, 1, n)), n + 1, axis=1).reshape(w, n)
    present = np.ones((w, n), bool)
    rows = np.arange(w) % (n + 1)
    present[rows > 0, rows[rows > 0] - 1] = False
    return robots, rods, actions, present


def bench_counterfactual(n: int, b: int, steps: int, params: PhysicsParams) -> dict[bool, float]:
    """CPU seconds per world of the credit layout (:func:`credit_layout`, noiseless),
    one-world-at-a-time vs lock-step (best of ``steps``; CPU time, summed over threads, is
    steadier than wall time on a shared machine)."""
    robots, rods, actions, present = credit_layout(n, b)
    w = len(robots)
    out = {}
    for lockstep in (False, True):
        step(robots, rods, actions, params, present=present, lockstep=lockstep)  # warm up
        best = math.inf
        for _ in range(steps):
            t0 = time.process_time()
            step(robots, rods, actions, params, present=present, lockstep=lockstep)
            best = min(best, time.process_time() - t0)
        out[lockstep] = best / w
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, nargs="+", default=[30, 100, 200, 1000])
    ap.add_argument("--w", type=int, nargs="+", default=[1, 32])
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--preset", default="reference", choices=["reference", "experiment"])
    ap.add_argument("--counterfactual", type=int, default=0, metavar="B",
                    help="also time the credit layout of B envs (lock-step vs one at a time)")
    args = ap.parse_args()
    params = getattr(PhysicsParams, args.preset)()
    import numba

    print(f"preset={args.preset} substeps={params.n_substeps} numba threads={numba.get_num_threads()}"
          f" lock-step vectors={512 if simd.ACTIVE else 256}-bit")
    print(f"{'N':>5} {'W':>3} {'layout':>7} {'ms/world-step':>14} {'world-steps/s':>14} "
          f"{'fortran ms':>11} {'speed-up':>9}")
    for n in args.n:
        for w in args.w:
            for k, layout in enumerate(("grid", "packed")):
                steps = max(1, args.steps if n <= 200 else args.steps // 3)
                sec = bench(n, w, layout, steps, params)
                ref = FORTRAN_MS.get(n, (math.nan, math.nan))[k]
                print(f"{n:>5} {w:>3} {layout:>7} {sec * 1e3:>14.3f} {1.0 / sec:>14.1f} "
                      f"{ref:>11.1f} {ref / (sec * 1e3):>8.1f}x", flush=True)
    if args.counterfactual:
        print(f"\ncounterfactual layout (B={args.counterfactual} envs x (1 + N) worlds, packed, "
              f"noiseless): CPU ms per world")
        for n in args.n:
            if n > 200:
                continue
            cpu = bench_counterfactual(n, args.counterfactual, max(2, args.steps // 3), params)
            print(f"  N={n:<4} one at a time {cpu[False] * 1e3:7.3f}   lock-step {cpu[True] * 1e3:7.3f}"
                  f"   ({cpu[False] / cpu[True]:.2f}x less CPU)", flush=True)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak resident memory: {peak_mb:.0f} MiB")


if __name__ == "__main__":
    main()
