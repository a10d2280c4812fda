"""detect + link on the tracking benchmark's 200-robot frames, a fixed number of times: a
workload for callgrind, whose instruction counts compare two versions of rigs/tracking.py
repeatably where this machine's timings drift by tens of percent.

    python benchmarks/callgrind_detect.py 0                 # renders and caches the frames
    valgrind --tool=callgrind --callgrind-out-file=cg.0 python benchmarks/callgrind_detect.py 0
    valgrind --tool=callgrind --callgrind-out-file=cg.5 python benchmarks/callgrind_detect.py 5
    valgrind --tool=callgrind --callgrind-out-file=old.5 python benchmarks/callgrind_detect.py 5 --module OLD.py

The count of a run with REPS detects minus that of a run with none (``summary:`` in each
output file) is REPS detects' instructions; ``--module OLD.py`` runs another copy of the
tracker (e.g. ``git show main:rigs/tracking.py > OLD.py``) on the same frames. The frames (the
scenes of ``benchmarks/tracking.py``: 1024 x 1024 px at 0.5 um/px, 200 robots, a third packed
along the rod) are rendered once into ``--frames-file`` so that the camera is not counted.
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")  # one core: set before numpy loads its BLAS

import argparse  # noqa: E402
import importlib.util  # noqa: E402
import sys  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402


def _frames(path: Path, n: int, seed: int) -> np.ndarray:
    if path.exists():
        return np.load(path)
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from tracking import CAL, SHAPE, packed_scene

    from swarm_rl.rigs.camera import MicroscopeCamera

    rng = np.random.default_rng(seed)
    cam = MicroscopeCamera(CAL, SHAPE, seed=seed + 3)
    frames = []
    for _ in range(n):
        rod = (rng.uniform(-60, 60), rng.uniform(-60, 60), rng.uniform(0, np.pi))
        robots, rods, _, _ = packed_scene(rng, rod=rod)
        frames.append(cam.render(robots, rods))
    out = np.stack(frames)
    np.save(path, out)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("reps", type=int, help="detect + link calls after the warm-up call")
    ap.add_argument("--module", type=Path, default=None, help="another copy of rigs/tracking.py to run")
    ap.add_argument("--frames-file", type=Path, default=Path("/tmp/swarm_rl_tracking_frames.npy"))
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    from swarm_rl.rigs.calibration import Calibration

    if args.module is None:
        import swarm_rl.rigs.tracking as tracking
    else:
        spec = importlib.util.spec_from_file_location("other_tracking", args.module)
        tracking = importlib.util.module_from_spec(spec)
        sys.modules["other_tracking"] = tracking  # (dataclasses look their module up)
        spec.loader.exec_module(tracking)
    cal = Calibration(0.5, offset_um=(-256.0, 256.0))  # benchmarks/tracking.py's CAL
    frames = _frames(args.frames_file, args.frames, args.seed)
    warnings.simplefilter("ignore", tracking.TrackingWarning)
    tracking.detect(frames[0], cal)  # warm-up: the cached kernels and grids
    for k in range(args.reps):
        det = tracking.detect(frames[k % len(frames)], cal)
        tracking.Tracker(cal, n_max=256, max_step_um=3.0).update_detections(det, 0.0)


if __name__ == "__main__":
    main()
