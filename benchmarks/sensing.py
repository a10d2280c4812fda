"""Time per call of ``swarm_rl.envs.sensing.observe``: the env's typical batches and a large swarm.

Run: ``python benchmarks/sensing.py``. Prints figures; asserts nothing.
"""

from __future__ import annotations

import math
import time

import numba
import numpy as np

from swarm_rl.envs import simd
from swarm_rl.envs.sensing import observe


def _scene(rng, n_worlds, n, spread_um):
    robots = np.concatenate([rng.uniform(-spread_um, spread_um, (n_worlds, n, 2)),
                             rng.uniform(-math.pi, math.pi, (n_worlds, n, 1))], axis=-1)
    rods = np.concatenate([rng.normal(0.0, 5.0, (n_worlds, 1, 2)),
                           rng.uniform(-math.pi, math.pi, (n_worlds, 1, 1))], axis=-1)
    target = np.concatenate([rng.normal(0.0, 50.0, (n_worlds, 2)),
                             rng.uniform(-math.pi, math.pi, (n_worlds, 1))], axis=-1)
    return robots, rods, target


def _time(fn, clock=time.perf_counter, repeats=7, min_s=0.1):
    """Best time per call over ``repeats`` rounds of >= min_s each (the best is the least disturbed
    by other processes on a shared machine)."""
    fn()  # compile / load the numba cache outside the timing
    best = math.inf
    for _ in range(repeats):
        calls, t0, w0 = 0, clock(), time.perf_counter()
        while time.perf_counter() - w0 < min_s:
            fn()
            calls += 1
        best = min(best, (clock() - t0) / calls)
    return best


def main():
    rng = np.random.default_rng(0)
    threads = numba.get_num_threads()
    cases = []
    robots, rods, _ = _scene(rng, 32, 30, 60.0)
    cases.append(("rotation   W=32 N=30   (2 blocks x 5 cones / 180 deg)",
                  lambda: observe(robots, rods, cones=5, cone_angle=math.pi)))
    robots_t, rods_t, target_t = _scene(rng, 32, 30, 60.0)
    cases.append(("transport  W=32 N=30   (3 blocks x 10 cones / 360 deg)",
                  lambda: observe(robots_t, rods_t, cones=10, cone_angle=6.2832, target=target_t)))
    robots_l, rods_l, target_l = _scene(rng, 1, 1000, 300.0)
    cases.append(("rotation   W=1  N=1000 (2 blocks x 5 cones / 180 deg)",
                  lambda: observe(robots_l, rods_l, cones=5, cone_angle=math.pi)))
    cases.append(("transport  W=1  N=1000 (3 blocks x 10 cones / 360 deg)",
                  lambda: observe(robots_l, rods_l, cones=10, cone_angle=6.2832, target=target_l)))
    print("ms per call, best of 7: wall time with 1 and with all numba threads "
          f"({numba.get_num_threads()}), and the CPU time of the 1-thread call (steady when other "
          f"processes share the cores); {512 if simd.ACTIVE else 256}-bit vectors")
    for name, fn in cases:
        numba.set_num_threads(1)
        one, cpu = _time(fn), _time(fn, time.thread_time)
        numba.set_num_threads(threads)
        print(f"{name}: {one * 1e3:8.3f} {_time(fn) * 1e3:8.3f} {cpu * 1e3:8.3f}")


if __name__ == "__main__":
    main()
