"""physics.step on the credit layout, a fixed number of times: a workload for callgrind, whose
instruction counts compare two versions of the engine repeatably where timings drown in the
machine's drift (a 1-2% change).

    python benchmarks/callgrind_step.py lock 0      # compile (or load) the kernels; see below
    valgrind --tool=callgrind --callgrind-out-file=cg.lock.2 python benchmarks/callgrind_step.py lock 2

B envs x (1 virtual + N one-robot-removed) noiseless worlds from the packed start (as
``benchmarks/physics.py --counterfactual``), one warm-up step, then REPS steps; ``lock`` runs
them in lock-step groups, ``serial`` one world at a time. The JIT-compiled kernels show in
``callgrind_annotate`` as unnamed addresses (``???:0x...``): compare the largest of them, or the
totals of a REPS run minus a 0 run, between the two trees.

numba's cache is keyed on the CPU's name and features, and valgrind's emulated CPU reports
other ones than the real CPU (it would recompile every kernel under valgrind: hours). Fix both
to what valgrind reports, compile once outside valgrind, then run under it:

    F=$(valgrind --tool=none python -c "import llvmlite.binding as ll; ll.initialize_native_target(); print(ll.get_host_cpu_features().flatten())" 2>/dev/null | tail -1)
    export NUMBA_NUM_THREADS=1 NUMBA_CPU_NAME=haswell NUMBA_CPU_FEATURES="$F"
    python benchmarks/callgrind_step.py serial 0    # compiles for that target, outside valgrind

(``NUMBA_DEBUG_CACHE=1`` prints "saved" for any kernel compiled under valgrind.) The counts are
for that target, not the real CPU's: use them to compare versions, not as timings.
"""

from __future__ import annotations

import argparse
import os
import sys

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from physics import credit_layout  # noqa: E402

from swarm_rl.envs.physics import PhysicsParams, step  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("layout", choices=["lock", "serial"])
    ap.add_argument("reps", type=int, help="steps after the warm-up step")
    ap.add_argument("--n", type=int, default=30, help="robots (packed at the rod)")
    ap.add_argument("--b", type=int, default=2, help="envs, each 1 + n worlds")
    args = ap.parse_args()
    params = PhysicsParams.reference()
    robots, rods, actions, present = credit_layout(args.n, args.b)
    lock = args.layout == "lock"
    for _ in range(1 + args.reps):  # the first compiles the kernels or loads them from the cache
        step(robots, rods, actions, params, present=present, lockstep=lock)


if __name__ == "__main__":
    main()
