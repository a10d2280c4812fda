"""The live view's cost per tracked frame: overlay drawing, publish() in the control loop, the
JPEG encoding that runs beside it, and writing the run's video.

    python benchmarks/view.py [--size 1024] [--robots 30] [--repeats 50]

A synthetic grey frame with ``--robots`` robots (two spots each), a rod, the field of view and the
action bar, drawn through a y-down calibration. ``publish`` is timed with a client reading the
stream (so the encoder runs) and without. Medians over ``--repeats`` rounds, wall clock.
"""

from __future__ import annotations

import argparse
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

import cv2
import numpy as np

from swarm_rl.rigs.calibration import Calibration
from swarm_rl.rigs.view import LiveView, ViewState, VideoRecorder, draw_overlay


def _state(n: int, rng) -> ViewState:
    pose_um = np.column_stack([rng.uniform(-280, 280, n), rng.uniform(-330, 330, n),
                               rng.uniform(-np.pi, np.pi, n)])
    back_um = -1.5 * np.column_stack([np.cos(pose_um[:, 2]), np.sin(pose_um[:, 2])])
    side_um = 1.5 * np.column_stack([-np.sin(pose_um[:, 2]), np.cos(pose_um[:, 2])])
    spots_um = np.concatenate([pose_um[:, :2] + back_um + side_um, pose_um[:, :2] + back_um - side_um])
    return ViewState(pose_um=pose_um, overridden=rng.random(n) < 0.1, spot_pos_um=spots_um,
                     spot_power_uw=np.concatenate([np.full(n, 1.1), np.full(n, 1.7)]),  # turns
                     spot_owner=np.concatenate([np.arange(n), np.arange(n)]),
                     rod_pose_um=[[0.0, 0.0, 0.4]], fov_um=(-300, -350, 300, 350), fov_margin_um=20,
                     action_index=12, action_time_s=3.4, status_text="laser ON\nrobots 30/30")


def _median_ms(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=1024, help="frame width and height, px")
    ap.add_argument("--robots", type=int, default=30, help="robots in the frame")
    ap.add_argument("--repeats", type=int, default=50, help="timed rounds per figure")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 60, (args.size, args.size), dtype=np.uint8)
    # y down, the 600 x 700 um field of view (plus a border) filling the frame's height
    cal = Calibration(um_per_px=720.0 / args.size, offset_um=(-360.0, 360.0))
    vs = _state(args.robots, rng)
    img = draw_overlay(frame, cal, vs)
    print(f"frame {args.size}x{args.size}, {args.robots} robots, {len(vs.spot_pos_um)} spots")
    draw_ms = _median_ms(lambda: draw_overlay(frame, cal, vs), args.repeats)
    print(f"draw_overlay        {draw_ms:8.2f} ms")
    print(f"cv2.imencode q80    {_median_ms(lambda: cv2.imencode('.jpg', img), args.repeats):8.2f} ms"
          "  (in the encoder thread, not the loop)")
    with LiveView() as view:
        def publish():
            view.publish(img, {"action_index": 1})

        print(f"publish, no viewer  {_median_ms(publish, args.repeats):8.2f} ms")
        stop = threading.Event()

        def watch():
            with urllib.request.urlopen(view.url + "stream.mjpg", timeout=10) as resp:
                while not stop.is_set() and resp.read1(1 << 16):
                    pass

        viewer = threading.Thread(target=watch)
        viewer.start()
        print(f"publish, 1 viewer   {_median_ms(publish, args.repeats):8.2f} ms")
        stop.set()
        view.publish(img)  # wake the reader so it sees the stop
        viewer.join(10)
    with tempfile.TemporaryDirectory() as tmp:
        with VideoRecorder(Path(tmp) / "run.mp4", fps=3.3) as rec:
            print(f"VideoRecorder.write {_median_ms(lambda: rec.write(img), args.repeats):8.2f} ms")


if __name__ == "__main__":
    main()
