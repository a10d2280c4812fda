"""Rig vision accuracy and speed on synthetic frames of known truth (issue: rig vision).

    python benchmarks/tracking.py [--frames 5] [--actions 100] [--frames-per-action 10] [--no-trackpy]

1024 x 1024 frames at 0.5 um/px (a robot is 12 px across), the default MicroscopeCamera (blur,
shot and read noise, illumination gradient and vignetting, size and contrast jitter), 200 robots
of which a third are packed in rows along both sides of the rod, touching each other and the
rod. Timing: detect + link on ONE core (cv2.setNumThreads(1), BLAS threads 1), per frame; the
target is checked on the tracking thread's CPU time (thread_time: the camera's noise thread, which
draws the next frame meanwhile, is not counted), which a loaded machine inflates less than wall time.
The moving episode is the physics engine's experiment preset with random actions, filmed
``--frames-per-action`` times per 10 s action (33: the lab's 3.3 Hz). trackpy (optional, ``pip install trackpy``) runs
locate + link on the same frames as an anchor (it gets the flattened |I/I0 - 1| image, on which
a Janus disc is one bright blob; trackpy has no orientation).

    python benchmarks/tracking.py --emulator-case [--emulator-actions 4] [--compare OLD.py --rounds 5]

The emulator's case instead: 30 robots and a rod at 1024 x 1024, 0.6 um/px, filmed 33 times per
action while they move; Tracker.update's CPU time per frame split into the frames it searched and
those it fitted locally (patches around the tracked robots and the rod), the reasons it searched
instead of fitting locally, and, with --compare, the same frames through another version of
rigs/tracking.py (e.g. ``git show main:rigs/tracking.py > /tmp/old.py``) in alternating rounds,
so that a shared machine's load hits both alike: the ratio old / new.

    python benchmarks/tracking.py --defocus 0.6 1.0 1.5 [--frames 5]

Defocus: the 200-robot scenes filmed with these blurs (um), read with the default TrackingConfig,
with the body test off and with ``defocus_sigma_um`` set to the blur; the focus check's reading
and how many frames got the defocus warning.
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")  # one core: set before numpy loads its BLAS

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from scipy.optimize import linear_sum_assignment  # noqa: E402

from swarm_rl.rigs.calibration import Calibration  # noqa: E402
from swarm_rl.rigs.camera import CameraConfig, MicroscopeCamera  # noqa: E402
from swarm_rl.rigs.tracking import Tracker, TrackingWarning, detect  # noqa: E402

CAL = Calibration(0.5, offset_um=(-256.0, 256.0))
SHAPE = (1024, 1024)
D_UM = 6.0


def packed_scene(rng, n=200, rod=(0.0, 0.0, 0.4), gap_um=0.15, field_um=512.0, margin_um=8.0):
    """(robots (n, 3), rods (1, 3), packed (n,) bool, touching_rod (n,) bool): n // 3 robots in
    hexagonal rows along both sides of the rod (the first row touching it, gap ``gap_um``), the
    rest spread at random, never overlapping."""
    x, y, phi = rod
    ax = np.array([np.cos(phi), np.sin(phi)])
    nrm = np.array([-ax[1], ax[0]])
    step = D_UM + gap_um
    pts, first = [], []
    for k in range(3):
        for side in (1, -1):
            off = side * (3.0 + D_UM / 2 + gap_um + k * step * np.sqrt(3) / 2)
            for u in np.arange(-48 + (k % 2) * step / 2, 48, step):
                pts.append(np.array([x, y]) + u * ax + off * nrm)
                first.append(k == 0)
    n_packed = n // 3
    out = list(pts[:n_packed])
    half = field_um / 2 - margin_um
    while len(out) < n:
        p = rng.uniform(-half, half, 2)
        rel = p - [x, y]
        if np.min(np.hypot(*(np.array(out) - p).T)) < step + 2.0:
            continue
        if abs(rel @ ax) < 56 and abs(rel @ nrm) < 3 + D_UM / 2 + 3 * step:
            continue
        out.append(p)
    robots = np.c_[np.array(out), rng.uniform(-np.pi, np.pi, n)]
    packed = np.arange(n) < n_packed
    touching = np.zeros(n, bool)
    touching[:n_packed] = np.array(first[:n_packed])
    return robots, np.array([[x, y, phi]]), packed, touching


def match(truth_xy, found_xy, max_um=3.0):
    if len(found_xy) == 0:
        return np.zeros(0, int), np.zeros(0, int), np.zeros(0)
    d = np.hypot(truth_xy[:, None, 0] - found_xy[None, :, 0], truth_xy[:, None, 1] - found_xy[None, :, 1])
    r, c = linear_sum_assignment(d)
    ok = d[r, c] < max_um
    return r[ok], c[ok], d[r, c][ok]


def angle_err_deg(a, b):
    return np.degrees(np.abs(np.angle(np.exp(1j * (a - b)))))


def line(name, value, target, ok):
    print(f"  {name:<46} {value:<28} target {target:<14} {'met' if ok else 'NOT MET'}")


def static_accuracy(args, cam, rng):
    pos, ori, pos_packed, rod_c, rod_a, times, cpu = [], [], [], [], [], [], []
    n_truth = n_found = n_false = n_touch = n_touch_found = 0
    frames = []
    for _ in range(args.frames):
        rod = (rng.uniform(-60, 60), rng.uniform(-60, 60), rng.uniform(0, np.pi))
        robots, rods, packed, touching = packed_scene(rng, rod=rod)
        frame = cam.render(robots, rods)
        frames.append((frame, robots))
        tracker = Tracker(CAL, n_max=256, max_step_um=3.0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", TrackingWarning)
            detect(frame, CAL)  # warm caches
            t0, c0 = time.perf_counter(), time.thread_time()
            det = detect(frame, CAL)
            tracker.update_detections(det, 0.0)
            times.append(time.perf_counter() - t0)
            cpu.append(time.thread_time() - c0)
        r, c, d = match(robots[:, :2], det.robots_um[:, :2])
        n_truth += len(robots)
        n_found += len(r)
        n_false += len(det.robots_um) - len(r)
        n_touch += touching.sum()
        n_touch_found += touching[r].sum()
        pos += list(d)
        pos_packed += list(d[packed[r]])
        ori += list(angle_err_deg(det.robots_um[c, 2], robots[r, 2]))
        if len(det.rods_um):
            k = np.argmin(np.hypot(*(det.rods_um[:, :2] - rods[0, :2]).T))
            rod_c.append(float(np.hypot(*(det.rods_um[k, :2] - rods[0, :2]))))
            rod_a.append(float(np.degrees(abs((det.rods_um[k, 2] - rods[0, 2] + np.pi / 2) % np.pi - np.pi / 2))))
        else:
            rod_c.append(np.inf)
            rod_a.append(np.inf)
    pos, ori = np.array(pos), np.array(ori)
    recall = n_found / n_truth
    print(f"\nStatic accuracy: {args.frames} frames x 200 robots ({200 // 3} packed along the rod), 1 rod")
    line("position error median / p95 (um)", f"{np.median(pos):.3f} / {np.percentile(pos, 95):.3f}",
         "<= 0.1 / 0.3", np.median(pos) <= 0.1 and np.percentile(pos, 95) <= 0.3)
    line("  packed robots only: median / p95 (um)",
         f"{np.median(pos_packed):.3f} / {np.percentile(pos_packed, 95):.3f}", "", True)
    line("orientation error median / p95 (deg)", f"{np.median(ori):.2f} / {np.percentile(ori, 95):.2f}",
         "<= 5 / 15", np.median(ori) <= 5 and np.percentile(ori, 95) <= 15)
    line("rod centre error, worst frame (um)", f"{max(rod_c):.3f}", "<= 0.3", max(rod_c) <= 0.3)
    line("rod angle error, worst frame (deg)", f"{max(rod_a):.3f}", "<= 0.5", max(rod_a) <= 0.5)
    line("recall", f"{100 * recall:.1f}% ({n_found}/{n_truth})", ">= 99%", recall >= 0.99)
    line("robots touching the rod found", f"{n_touch_found}/{n_touch}", "all", n_touch_found == n_touch)
    line("false detections (no debris)", f"{n_false}", "0", n_false == 0)
    ms, ms_cpu = 1e3 * np.median(times), 1e3 * np.median(cpu)
    line("detect (full search) + link, 1 core (ms, median)", f"{ms:.1f} wall, {ms_cpu:.1f} CPU", "<= 25 CPU",
         ms_cpu <= 25)
    return frames, pos


def debris(args, rng):
    cam = MicroscopeCamera(CAL, SHAPE, CameraConfig(dust=30), seed=args.seed + 7)
    robots, rods, _, _ = packed_scene(rng)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TrackingWarning)
        det = detect(cam.render(robots, rods), CAL)
    r, _, _ = match(robots[:, :2], det.robots_um[:, :2])
    print(f"  with 30 dust specks: recall {len(r)}/{len(robots)}, false detections {len(det.robots_um) - len(r)}")


def episode(args, rng):
    from swarm_rl.envs.physics import PhysicsParams, step

    n_sub = max(500 // args.frames_per_action, 1)  # 20 ms substeps: 15 per frame at 33 frames per action
    params = PhysicsParams.experiment(n_substeps=n_sub, stop_distance_um=np.inf, stop_angle_rad=np.inf)
    cam = MicroscopeCamera(CAL, SHAPE, seed=args.seed + 3)
    robots, rods, _, _ = packed_scene(rng, rod=(0.0, 0.0, 1.0))
    robots, rods = robots[None], rods[None]
    tracker = Tracker(CAL, n_max=220, max_step_um=3.0, keep_frames=10)
    dt_frame = n_sub * params.dt_s
    slot_of = None
    changed = np.zeros(robots.shape[1], bool)
    stayed_in = np.ones(robots.shape[1], bool)
    held = np.full(tracker.n_max, -1)  # truth robot each slot held when last seen
    switches_apart = switches_close = 0
    seen_in_field = total_in_field = 0
    r_px = 0.5 * D_UM / CAL.um_per_px
    n_frames = args.actions * args.frames_per_action
    times, cpu = [], []
    ambiguous = 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TrackingWarning)
        for a in range(args.actions):
            actions = rng.integers(0, 4, size=(1, robots.shape[1]))
            for f in range(args.frames_per_action):
                k = a * args.frames_per_action + f
                frame = cam.render(robots[0], rods[0])
                t0, c0 = time.perf_counter(), time.thread_time()
                state = tracker.update(frame, k * dt_frame)
                times.append(time.perf_counter() - t0)
                cpu.append(time.thread_time() - c0)
                ambiguous += sum(e.kind == "ambiguous" for e in state.events)
                truth = robots[0, :, :2]
                for e in state.events:
                    if e.kind == "freed":
                        held[e.slot] = -1  # a freed slot may take a new robot: not a switch
                occupied = np.flatnonzero(state.present)
                r, c, _ = match(truth, state.robots_um[occupied, :2])
                slots = np.full(len(truth), -1)
                slots[r] = occupied[c]
                px = CAL.um_to_px(truth)
                in_field = ((px[:, 0] > r_px) & (px[:, 1] > r_px) & (px[:, 0] < SHAPE[1] - 1 - r_px)
                            & (px[:, 1] < SHAPE[0] - 1 - r_px))
                seen_in_field += int((in_field & (slots >= 0)).sum())
                total_in_field += int(in_field.sum())
                stayed_in &= in_field
                holder = np.full(tracker.n_max, -1)
                holder[slots[slots >= 0]] = np.flatnonzero(slots >= 0)
                switch = np.flatnonzero((holder >= 0) & (held >= 0) & (holder != held))
                if len(switch):  # a slot now holds another robot: how far apart were the two?
                    gap = np.hypot(*(truth[holder[switch]] - truth[held[switch]]).T)
                    switches_apart += int((gap > D_UM + D_UM / 2).sum())
                    switches_close += int((gap <= D_UM + D_UM / 2).sum())
                held[holder >= 0] = holder[holder >= 0]
                if slot_of is None:
                    slot_of = slots.copy()
                else:
                    changed |= (slots >= 0) & (slot_of >= 0) & (slots != slot_of)
                    fresh = slot_of < 0
                    slot_of[fresh] = slots[fresh]
                robots, rods = step(robots, rods, actions, params, rng)
    print(f"\nMoving episode: {args.actions} actions x {args.frames_per_action} frames "
          f"({n_frames} frames, {dt_frame:.1f} s apart), experiment preset, random actions")
    line("identity swaps, robots > 1 radius apart", f"{switches_apart}", "0", switches_apart == 0)
    print(f"  identity swaps between robots closer than that: {switches_close}; ambiguous-link events: "
          f"{ambiguous}")
    print(f"  robots that stayed in the field: {int(stayed_in.sum())} of {len(stayed_in)}, of which "
          f"{int(changed[stayed_in].sum())} ended in another slot than they started in")
    line("per-frame recall of robots inside the field", f"{100 * seen_in_field / total_in_field:.2f}%",
         ">= 99%", seen_in_field >= 0.99 * total_in_field)
    line("tracker.update per frame, 1 core (ms CPU)", f"median {1e3 * np.median(cpu):.1f}, mean "
         f"{1e3 * np.mean(cpu):.1f}", "<= 25", 1e3 * np.mean(cpu) <= 25)
    print(f"  (Tracker search_every={tracker.search_every}: a full search every {tracker.search_every} frames or "
          f"while a robot is lost, the tracked robots fitted from their last positions in between; wall "
          f"median {1e3 * np.median(times):.1f} ms)")


def trackpy_anchor(frames, ours_pos):
    try:
        import trackpy as tp
        import pandas as pd
    except ImportError:
        print("\ntrackpy not installed (pip install trackpy, or the bench extra): anchor skipped")
        return
    from swarm_rl.rigs.tracking import TrackingConfig, _background

    tp.quiet()
    pos, times, cpu, n_truth, n_found, n_false = [], [], [], 0, 0, 0
    feats = []
    for k, (frame, robots) in enumerate(frames):
        img = frame.astype(np.float32)
        bg = _background(img, TrackingConfig())
        absdev = np.abs(img / bg - 1.0)
        tp.locate(absdev, 13, minmass=5.0, separation=9)  # warm up
        t0, c0 = time.perf_counter(), time.thread_time()
        f = tp.locate(absdev, 13, minmass=5.0, separation=9)
        times.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
        f["frame"] = k
        feats.append(f)
        xy_um = CAL.px_to_um(f[["x", "y"]].to_numpy())
        r, _, d = match(robots[:, :2], xy_um)
        pos += list(d)
        n_truth += len(robots)
        n_found += len(r)
        n_false += len(f) - len(r)
    t0, c0 = time.perf_counter(), time.thread_time()
    tp.link(pd.concat(feats), search_range=6, memory=3)
    link_ms = 1e3 * (time.perf_counter() - t0) / len(frames)
    link_cpu = 1e3 * (time.thread_time() - c0) / len(frames)
    pos = np.array(pos)
    print(f"\ntrackpy {tp.__version__} anchor (locate diameter 13 px + link, same frames, |I/I0 - 1| input, 1 core):")
    print(f"  position error median / p95: {np.median(pos):.3f} / {np.percentile(pos, 95):.3f} um "
          f"(ours {np.median(ours_pos):.3f} / {np.percentile(ours_pos, 95):.3f}); recall "
          f"{100 * n_found / n_truth:.1f}%, false {n_false}; no orientation")
    print(f"  locate {1e3 * np.median(times):.1f} ms wall ({1e3 * np.median(cpu):.1f} CPU) + link {link_ms:.1f} ms "
          f"wall ({link_cpu:.1f} CPU) per frame")


def _load_tracking(path):
    """The tracking module of another version (a copy of rigs/tracking.py), for --compare."""
    import importlib.util

    import sys

    spec = importlib.util.spec_from_file_location("tracking_compared", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def emulator_case(args):
    """The emulator's case: 30 robots (10 in a row touching the rod) and a rod, 1024 x 1024 at
    0.6 um/px, the default camera, moving under random actions of the experiment preset and
    filmed 33 times per 10 s action; Tracker.update's CPU time per frame, split into the frames
    it searched and the frames it fitted locally. With --compare OLD.py, the same frames through
    that version's Tracker too, in alternating rounds."""
    from swarm_rl.envs.physics import PhysicsParams, step
    from swarm_rl.rigs.emulator import EmulatorConfig

    emu = EmulatorConfig()
    cal = emu.calibration()
    fpa = args.frames_per_action
    n_sub = max(500 // fpa, 1)
    params = PhysicsParams.experiment(n_substeps=n_sub, stop_distance_um=np.inf, stop_angle_rad=np.inf)
    cam = MicroscopeCamera(cal, emu.shape_px, emu.camera, seed=args.seed + 5)
    rng = np.random.default_rng(args.seed + 5)
    robots, rods, _, _ = packed_scene(rng, n=30, rod=(0.0, 0.0, np.pi / 2), field_um=300.0)
    robots, rods = robots[None], rods[None]
    frames, truths = [], []
    n_actions = max(args.emulator_actions, 1)
    for a in range(n_actions):
        actions = rng.integers(0, 4, size=(1, robots.shape[1]))
        for f in range(fpa):
            frames.append(cam.render(robots[0], rods[0]))
            truths.append((robots[0].copy(), rods[0].copy()))
            robots, rods = step(robots, rods, actions, params, rng)
    dt_frame = n_sub * params.dt_s

    def run(tracker_cls):
        tracker = tracker_cls(cal, n_max=40, max_step_um=3.0, search_every=args.search_every)
        cpu, searched, reasons, states = [], [], {}, []
        for k, frame in enumerate(frames):
            c0 = time.thread_time()
            state = tracker.update(frame, k * dt_frame)
            cpu.append(time.thread_time() - c0)
            searched.append(getattr(tracker, "last_searched", None))
            why = getattr(tracker, "last_fallback", None)
            if why:
                reasons[why] = reasons.get(why, 0) + 1
            states.append(state)
        return np.array(cpu), np.array(searched), reasons, states

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TrackingWarning)
        run(Tracker)  # warm caches
        cpu, searched, reasons, states = run(Tracker)
    err, n_seen, n_in = [], 0, 0
    for (truth, truth_rods), s in zip(truths, states):
        r, c, d = match(truth[:, :2], s.robots_um[s.present, :2])
        err += list(d)
        n_seen += len(r)
        n_in += len(truth)
    print(f"\nEmulator case: 30 robots (10 touching the rod) + 1 rod, {emu.shape_px[0]}x{emu.shape_px[1]} px at "
          f"{cal.um_per_px} um/px, {len(frames)} frames ({n_actions} actions x {fpa}), Tracker(search_every="
          f"{args.search_every})")
    loc = ~searched.astype(bool)
    ms = 1e3 * cpu
    print(f"  searched frames:       {int((~loc).sum()):4d}, CPU per frame median {np.median(ms[~loc]):.2f} ms, "
          f"mean {np.mean(ms[~loc]):.2f} ms")
    if loc.any():
        line("locally fitted frames: CPU per frame, mean", f"{np.mean(ms[loc]):.2f} ms (median "
             f"{np.median(ms[loc]):.2f}, {int(loc.sum())} frames)", "<= 6", np.mean(ms[loc]) <= 6)
    line("all frames: CPU per frame, mean", f"{np.mean(ms):.2f} ms = {np.mean(ms) * fpa / 1e3:.3f} s per action",
         "< 10", np.mean(ms) < 10)
    print(f"  searches instead of local fits: {sum(reasons.values())}" + "".join(
        f"\n    {n:4d} x {why}" for why, n in sorted(reasons.items(), key=lambda kv: -kv[1])))
    print(f"  position error median / p95 {np.median(err):.3f} / {np.percentile(err, 95):.3f} um, per-frame "
          f"recall {100 * n_seen / n_in:.2f}%")
    if args.compare:
        old = _load_tracking(args.compare)
        print(f"  side by side with {args.compare}, {args.rounds} rounds, old and new interleaved frame by frame "
              "(each with its own tracker, the order swapped every frame), CPU time:")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            per = {"old": np.zeros(len(frames)), "new": np.zeros(len(frames))}
            for rnd in range(args.rounds + 1):  # round 0 warms the caches
                trackers = {"old": old.Tracker(cal, n_max=40, max_step_um=3.0, search_every=args.search_every),
                            "new": Tracker(cal, n_max=40, max_step_um=3.0, search_every=args.search_every)}
                for k, frame in enumerate(frames):
                    for name in (("old", "new") if (k + rnd) % 2 else ("new", "old")):
                        c0 = time.thread_time()
                        trackers[name].update(frame, k * dt_frame)
                        if rnd:
                            per[name][k] += time.thread_time() - c0
        o, n = per["old"] / args.rounds, per["new"] / args.rounds
        print(f"    Tracker.update, the {len(frames)} frames above: old {1e3 * o.mean():.2f} ms, new "
              f"{1e3 * n.mean():.2f} ms per frame: old / new = {o.sum() / n.sum():.2f}; on the frames the new one "
              f"fits locally {o[loc].sum() / n[loc].sum():.2f}, on those it searches {o[~loc].sum() / n[~loc].sum():.2f}")
        compare_detect(old, args, [(frames[k], cal) for k in range(0, len(frames), max(len(frames) // 5, 1))][:5],
                       "30 robots, 0.6 um/px")
        rng200 = np.random.default_rng(args.seed)
        cam200 = MicroscopeCamera(CAL, SHAPE, seed=args.seed + 1)
        scenes = [packed_scene(rng200, rod=(rng200.uniform(-60, 60), rng200.uniform(-60, 60),
                                            rng200.uniform(0, np.pi))) for _ in range(5)]
        compare_detect(old, args, [(cam200.render(sc[0], sc[1]), CAL) for sc in scenes],
                       "200 robots (66 packed along the rod), 0.5 um/px")
        # the 200-robot moving episode's loop: one action filmed 33 times
        robots200, rods200 = scenes[0][0][None], scenes[0][1][None]
        moving = []
        acts = rng200.integers(0, 4, size=(1, robots200.shape[1]))
        for _ in range(fpa):
            moving.append(cam200.render(robots200[0], rods200[0]))
            robots200, rods200 = step(robots200, rods200, acts, params, rng200)
        per = {"old": 0.0, "new": 0.0}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for rnd in range(args.rounds + 1):
                trackers = {"old": old.Tracker(CAL, n_max=220, max_step_um=3.0, keep_frames=10),
                            "new": Tracker(CAL, n_max=220, max_step_um=3.0, keep_frames=10)}
                for k, frame in enumerate(moving):
                    for name in (("old", "new") if (k + rnd) % 2 else ("new", "old")):
                        c0 = time.thread_time()
                        trackers[name].update(frame, k * dt_frame)
                        if rnd:
                            per[name] += time.thread_time() - c0
        n = args.rounds * len(moving)
        print(f"    Tracker.update, {len(moving)} frames of the 200-robot moving episode (0.5 um/px): old "
              f"{1e3 * per['old'] / n:.1f} ms, new {1e3 * per['new'] / n:.1f} ms per frame: old / new = "
              f"{per['old'] / per['new']:.2f}")


def compare_detect(old, args, frames_cal, what):
    """Standalone detect() of the old and the new version on the same frames, interleaved."""
    per = {"old": 0.0, "new": 0.0}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for rnd in range(args.rounds + 1):
            for k, (frame, cal) in enumerate(frames_cal):
                for name, fn in ((("old", old.detect), ("new", detect)) if (k + rnd) % 2
                                 else (("new", detect), ("old", old.detect))):
                    c0 = time.thread_time()
                    fn(frame, cal)
                    if rnd:
                        per[name] += time.thread_time() - c0
    n = args.rounds * len(frames_cal)
    print(f"    detect() alone, {len(frames_cal)} frames of {what}: old {1e3 * per['old'] / n:.1f} ms, new "
          f"{1e3 * per['new'] / n:.1f} ms per frame: old / new = {per['old'] / per['new']:.2f}")


def defocus(args):
    """``--frames`` 200-robot scenes filmed with a stronger defocus blur: recall (isolated and
    packed), false detections, errors and the frame's focus check (Detections.blur_um, the
    defocus warning) with the default TrackingConfig, with the body test switched off, and with
    ``defocus_sigma_um`` set to the camera's blur."""
    from swarm_rl.rigs.tracking import TrackingConfig

    rng = np.random.default_rng(args.seed)
    scenes = [packed_scene(rng) for _ in range(args.frames)]
    n_packed = sum(int(p.sum()) for _, _, p, _ in scenes)
    n_all = 200 * len(scenes)
    print(f"\nDefocus: {len(scenes)} scene(s) of 200 robots ({n_packed} packed in all), 1 rod, 0.5 um/px")
    for sigma in args.defocus:
        cam = MicroscopeCamera(CAL, SHAPE, CameraConfig(defocus_sigma_um=sigma), seed=args.seed + 1)
        frames = [cam.render(robots, rods) for robots, rods, _, _ in scenes]
        for name, cfg in (("default", TrackingConfig()),
                          ("min_body_contrast=-2", TrackingConfig(min_body_contrast=-2.0)),
                          (f"defocus_sigma_um={sigma:g}", TrackingConfig(defocus_sigma_um=sigma))):
            found = found_packed = false = false_crowd = rods_found = flagged = 0
            dist, dist_alone, head, rod_err, blur, cpu = [], [], [], [], [], []
            for frame, (robots, rods, packed, _) in zip(frames, scenes):
                with warnings.catch_warnings(record=True) as caught:
                    warnings.simplefilter("always", TrackingWarning)
                    c0 = time.thread_time()
                    det = detect(frame, CAL, cfg)
                    cpu.append(time.thread_time() - c0)
                flagged += any("defocus_sigma_um" in str(w.message) for w in caught)
                r, c, d = match(robots[:, :2], det.robots_um[:, :2])
                found, found_packed, false = found + len(r), found_packed + int(packed[r].sum()), false + len(det.robots_um) - len(r)
                extra = np.setdiff1d(np.arange(len(det.robots_um)), c)  # false ones: in the crowd along the rod?
                if len(extra):
                    near = np.hypot(*(det.robots_um[extra, None, :2] - robots[None, packed, :2]).transpose(2, 0, 1))
                    false_crowd += int((near.min(axis=1) < 2 * D_UM).sum())
                dist += list(d)
                dist_alone += list(d[~packed[r]])
                head += list(angle_err_deg(det.robots_um[c, 2], robots[r, 2]))
                if len(det.rods_um):
                    rods_found += 1
                    rod_err.append(np.hypot(*(det.rods_um[0, :2] - rods[0, :2])))
                blur.append(det.blur_um)
            err = (f", position median / p95 {np.median(dist):.3f} / {np.percentile(dist, 95):.3f} um (isolated "
                   f"{np.median(dist_alone):.3f} / {np.percentile(dist_alone, 95):.3f}), heading p95 "
                   f"{np.percentile(head, 95):.1f} deg" if dist else "")
            rod = f", rod {rods_found}/{len(scenes)}" + (f" (centre max {max(rod_err):.2f} um)" if rod_err else "")
            print(f"  blur sigma {sigma} um, {name:<22} recall {found}/{n_all} = {100 * found / n_all:.1f}% (isolated "
                  f"{found - found_packed}/{n_all - n_packed}, packed {found_packed}/{n_packed}), false {false} ({false_crowd} in the crowd){err}{rod}; "
                  f"blur read {np.nanmedian(blur) if np.isfinite(blur).any() else float('nan'):.2f} um, "
                  f"defocus warning {flagged}/{len(scenes)} frames; detect {1e3 * np.mean(cpu):.0f} ms CPU")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--frames", type=int, default=5, help="static frames for accuracy and timing")
    p.add_argument("--actions", type=int, default=100, help="actions of the moving episode (0: skip)")
    p.add_argument("--frames-per-action", type=int, default=33, help="frames per 10 s action (the lab's 3.3 Hz)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-trackpy", action="store_true")
    p.add_argument("--emulator-case", action="store_true",
                   help="only the emulator's case: Tracker.update per frame, split into searched and "
                        "locally fitted frames (30 robots, 0.6 um/px)")
    p.add_argument("--emulator-actions", type=int, default=4, help="actions filmed in the emulator's case")
    p.add_argument("--compare", metavar="OLD.py", default=None,
                   help="with --emulator-case: also time this copy of rigs/tracking.py on the same frames "
                        "(e.g. git show main:rigs/tracking.py > /tmp/old.py), alternating rounds")
    p.add_argument("--rounds", type=int, default=5, help="alternating rounds of --compare")
    p.add_argument("--search-every", type=int, default=4, help="the emulator case's Tracker(search_every=...)")
    p.add_argument("--defocus", type=float, nargs="+", metavar="SIGMA_UM", default=None,
                   help="only: --frames 200-robot scenes at these defocus blurs (um): the default config, the body "
                        "test off, and defocus_sigma_um set to the blur")
    args = p.parse_args()
    cv2.setNumThreads(1)
    if args.emulator_case:
        print(f"rig vision benchmark, the emulator's case: cv2 threads {cv2.getNumThreads()}, OpenCV "
              f"{cv2.__version__}, load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
        emulator_case(args)
        return
    print(f"rig vision benchmark: {SHAPE[0]}x{SHAPE[1]} px at {CAL.um_per_px} um/px, cv2 threads "
          f"{cv2.getNumThreads()}, OpenCV {cv2.__version__}")
    print(f"camera: {dataclasses.asdict(CameraConfig())}")
    if args.defocus:
        defocus(args)
        return
    rng = np.random.default_rng(args.seed)
    cam = MicroscopeCamera(CAL, SHAPE, seed=args.seed + 1)
    robots, rods, _, _ = packed_scene(rng)
    cam.render(robots, rods)
    t0, c0 = time.perf_counter(), time.thread_time()
    for _ in range(5):
        cam.render(robots, rods)
    print(f"camera render per frame (200 robots, 1 rod): {1e3 * (time.perf_counter() - t0) / 5:.1f} ms wall, "
          f"{1e3 * (time.thread_time() - c0) / 5:.1f} ms CPU")
    print(f"load average when starting: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (timings are "
          "inflated on a loaded machine)")
    frames, pos = static_accuracy(args, cam, rng)
    debris(args, rng)
    if not args.no_trackpy:
        trackpy_anchor(frames, pos)
    if args.actions > 0:
        episode(args, rng)


if __name__ == "__main__":
    main()
