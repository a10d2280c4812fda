"""Two or more versions of the physics engine timed in one process, call by call, on the credit
layout: the way to see a 1-3% change on a machine whose speed drifts by tens of percent.

    python benchmarks/engine_ab.py 85b9400                 # that commit against the working tree
    python benchmarks/engine_ab.py 85b9400 HEAD --rounds 30 --layout lock serial

Each version's ``envs/`` (from git, or the working tree's for ``work``) is copied to
``$TMPDIR/swarm_rl_engine_ab/`` as a package of its own (``swarm_rl.envs`` renamed in its
imports), so that every version has its own kernels in one interpreter; the copies stay, so that a
second run loads the kernels from numba's cache. Each round times one
``physics.step`` of every version (B envs x (1 + N) noiseless worlds from the packed start, as
``benchmarks/physics.py --counterfactual``), in an order reversed every round, with one numba
thread; it prints each version's median and minimum CPU time per world and the median and
quartiles of the per-round ratios to the first version. The versions' results are checked to be
equal bit for bit first. Paired rounds in one process scatter much less than separate processes
(as ``benchmarks/physics.py`` run twice), but which version is loaded first can still move the
ratios by a few per cent between runs: run it more than once (docs/engine.md).
"""

from __future__ import annotations

import argparse
import importlib
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from physics import credit_layout  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def _export(rev: str, dest: Path, name: str) -> None:
    """envs/ of ``rev`` (or the working tree for "work") as package ``name`` under ``dest``."""
    pkg = dest / name
    pkg.mkdir(parents=True, exist_ok=True)
    (pkg / "__init__.py").touch()
    if rev == "work":
        files = {p.name: p.read_text() for p in (ROOT / "envs").glob("*.py")}
    else:
        listing = subprocess.run(["git", "-C", str(ROOT), "ls-tree", "--name-only", f"{rev}:envs"],
                                 capture_output=True, text=True)
        if listing.returncode:
            raise SystemExit(f"engine_ab: no envs/ at {rev!r}: {listing.stderr.strip()}")
        files = {}
        for fn in listing.stdout.split():
            if fn.endswith(".py"):
                files[fn] = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:envs/{fn}"],
                                           capture_output=True, text=True, check=True).stdout
    files.pop("__init__.py", None)  # an empty one: the engine alone, not the torch env
    for fn, text in files.items():
        text = re.sub(r"\bswarm_rl\.envs\b", name, text)
        if not (pkg / fn).exists() or (pkg / fn).read_text() != text:  # unchanged: numba's cache holds
            (pkg / fn).write_text(text)


def _check_own(physics, name: str) -> None:
    """Every engine module ``physics`` uses is the copy's own (none of the installed swarm_rl.envs:
    two versions running the same kernels would time as equal)."""
    for attr in ("kernels", "_lockstep", "forces"):
        mod = getattr(physics, attr, None)
        if mod is not None and not mod.__name__.startswith(name + "."):
            raise SystemExit(f"engine_ab: {name}.physics uses {mod.__name__}, not its own copy")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("revs", nargs="+", help="git revisions; 'work' is the working tree, added last "
                    "when not named")
    ap.add_argument("--rounds", type=int, default=30)
    ap.add_argument("--layout", nargs="+", default=["lock"], choices=["lock", "serial"])
    ap.add_argument("--n", type=int, default=30, help="robots (packed at the rod)")
    ap.add_argument("--b", type=int, default=16, help="envs, each 1 + n worlds")
    ap.add_argument("--threads", type=int, default=1, help="numba threads")
    args = ap.parse_args()
    import numba

    numba.set_num_threads(args.threads)
    revs = args.revs if "work" in args.revs else args.revs + ["work"]
    tmp = Path(tempfile.gettempdir()) / "swarm_rl_engine_ab"
    sys.path.insert(0, str(tmp))
    engines = {}
    for rev in revs:
        sha = "work" if rev == "work" else subprocess.run(
            ["git", "-C", str(ROOT), "rev-parse", "--short=12", rev], capture_output=True, text=True
        ).stdout.strip()
        if not sha:
            raise SystemExit(f"engine_ab: {rev!r} is not a revision of {ROOT}")
        name = f"_engine_ab_{sha}"
        _export(rev, tmp, name)
        engines[rev] = importlib.import_module(f"{name}.physics")
        _check_own(engines[rev], name)
    n, b = args.n, args.b
    robots0, rods0, actions, present = credit_layout(n, b)
    w = len(robots0)

    def run(rev: str, lock: bool) -> tuple[float, np.ndarray]:
        eng = engines[rev]
        robots, rods = robots0.copy(), rods0.copy()
        t0 = time.process_time()
        eng.step(robots, rods, actions, eng.PhysicsParams.reference(), present=present, lockstep=lock)
        return time.process_time() - t0, robots

    print(f"N={n} packed, {b} envs x {n + 1} worlds, reference preset, {args.rounds} rounds, "
          f"numba threads {numba.get_num_threads()}; CPU ms per world")
    for layout in args.layout:
        lock = layout == "lock"
        first = {rev: run(rev, lock)[1] for rev in revs}  # compiles or loads the kernels
        for rev in revs[1:]:
            if not np.array_equal(first[rev], first[revs[0]]):
                raise SystemExit(f"engine_ab: {rev} and {revs[0]} disagree ({layout})")
        times: dict[str, list[float]] = {rev: [] for rev in revs}
        for r in range(args.rounds):
            for rev in revs if r % 2 == 0 else revs[::-1]:
                times[rev].append(run(rev, lock)[0] / w * 1e3)
        for rev in revs:
            t = np.array(times[rev])
            line = f"{layout:>6} {rev:>12}: median {np.median(t):.4f} min {t.min():.4f}"
            if rev != revs[0]:
                ratio = t / np.array(times[revs[0]])
                q1, q2, q3 = np.percentile(ratio, [25, 50, 75])
                line += f"  {rev}/{revs[0]} median {q2:.4f} (quartiles {q1:.4f} {q3:.4f})"
            print(line, flush=True)


if __name__ == "__main__":
    main()
