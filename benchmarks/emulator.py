"""The rig emulator in the loop: speed, tracking accuracy, credit from tracked states, zero-shot.

    python benchmarks/emulator.py                       # speed + accuracy + credit (a few minutes)
    python benchmarks/emulator.py --actions 3 --episode 10
    python benchmarks/emulator.py --skip-accuracy --baseline-camera f21bcc9   # old/new camera, alternating
    python benchmarks/emulator.py --zero-shot runs/rot_quick_exp --episodes 10 --steps 100

Speed: wall and CPU time of 10 s actions of 30 robots with 1024 x 1024 frames at 3.3 Hz through
``make_rig_env`` (virtual clock: the loop's real path), split into physics (spot response +
``physics.drive``), camera (and its noise thread), tracking (the env's ``Tracker``: a full search
every ``search_every``-th frame) and control (spot update + send), the real-time factor, and the
CPU time of each stage alone on one action's frames. Accuracy: median distance
of every tracked robot (end frame of each action) to the emulator's true robot, and heading
error. Credit: per-robot counterfactual credit (``CounterfactualCredit``, experiment preset as
the model) from the tracked states versus from the emulator's true states at the same frames,
same robots and actions, over one episode: Pearson correlation. Zero-shot: a policy trained in
simulation, mean rod |omega| per action on the emulator vs in ``make_env("rotation",
physics="experiment")`` (same robots, episodes, actions).
"""

from __future__ import annotations

import argparse
import logging
import math
import time

import numpy as np
import torch

from swarm_rl import keys as K
from swarm_rl.credit import CounterfactualCredit
from swarm_rl.envs.sensing import observe
from swarm_rl.rigs.emulator import EmulatorConfig
from swarm_rl.rigs.env import RIG, make_rig_env


def random_actions(n, rng):
    return torch.as_tensor(rng.integers(0, 4, size=(1, n)), dtype=torch.int64)


def step(env, td, actions):
    td = td.clone()
    td[K.AGENTS, K.ACTION] = actions
    out = env.step(td)
    return out, out["next"]


def _env(args, seed: int):
    emu_cfg = EmulatorConfig(shape_px=(args.px, args.px))
    return make_rig_env("rotation", n_agents=args.robots, seed=seed, emulator=emu_cfg, max_steps=10_000)


def _baseline_camera(rev: str):
    """The camera module as it was at git revision ``rev`` (rigs/camera.py loaded as a module)."""
    import subprocess
    import sys
    import types
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    source = subprocess.run(["git", "show", f"{rev}:rigs/camera.py"], cwd=root, check=True,
                            capture_output=True, text=True).stdout
    module = types.ModuleType("swarm_rl.rigs._camera_baseline")
    sys.modules[module.__name__] = module  # dataclasses look their module up
    exec(compile(source, f"{rev}:rigs/camera.py", "exec"), module.__dict__)
    return module


class _Action:
    """Wall and CPU time of the rig env's steps, split into the loop's stages (per action)."""

    def __init__(self, env, rng, robots: int) -> None:
        self.env, self.rng, self.robots = env, rng, robots
        self.td = env.reset()
        self.step()  # warm-up (numba compilation, the static scene)
        self.walls, self.cpus, self.frames, self.track, self.control = [], [], 0.0, 0.0, 0.0
        self.emu = env.backend.emulator
        self.emu.reset_timings()
        self.cam0 = self._camera_times()

    def _camera_times(self):
        t = getattr(self.emu.camera, "timings", None)
        return (0.0, 0.0) if t is None else (t.wait_s, t.noise_cpu_s)

    def step(self) -> None:
        self.td = step(self.env, self.td, random_actions(self.robots, self.rng))[1]

    def timed(self) -> None:
        t0, c0 = time.perf_counter(), time.process_time()
        self.step()
        self.walls.append(time.perf_counter() - t0)
        self.cpus.append(time.process_time() - c0)
        n = float(self.td[RIG, "frames"])
        self.frames += n
        self.track += float(self.td[RIG, "tracking_latency_s"]) * n
        self.control += float(self.td[RIG, "control_latency_s"]) * n

    def report(self, label: str) -> float:
        k = len(self.walls)
        per = lambda s: s / k  # noqa: E731  (per action)
        t = self.emu.timings
        wait, noise = (a - b for a, b in zip(self._camera_times(), self.cam0))
        wall = float(np.mean(self.walls))
        period = self.env.backend.control.action_period_s
        print(f"  {label}: wall per action {wall:6.3f} s ({period / wall:5.1f}x real time; median "
              f"{np.median(self.walls):.3f} s), CPU of the process {np.mean(self.cpus):.3f} s (all threads; "
              f"{np.mean(self.cpus) - per(noise):.3f} s without the camera's noise thread)")
        print(f"    physics (response) {per(t.physics_s + t.response_s):6.3f} s   camera {per(t.camera_s):6.3f} s "
              f"(waiting for noise {per(wait):.3f} s; noise thread CPU {per(noise):.3f} s beside the loop)")
        rest = wall - per(t.physics_s + t.response_s + t.camera_s + self.track + self.control)
        print(f"    tracking {per(self.track):6.3f} s   control (spots+send) {per(self.control):6.3f} s   "
              f"rest (perception, scoring, TensorDicts) {rest:6.3f} s")
        return wall


def speed(args) -> None:
    """Times ``make_rig_env`` steps: the loop's real path (``Tracker.detect`` with its
    ``search_every``, the camera's patch rendering and noise thread). With ``--baseline-camera
    REV`` a second env films with that revision's camera, and the two alternate action by action."""
    env = _env(args, seed=0)
    runs = [("this camera", _Action(env, np.random.default_rng(0), args.robots))]
    if args.baseline_camera:
        old = _env(args, seed=0)
        emu = old.backend.emulator
        cam = emu.camera
        base = _baseline_camera(args.baseline_camera)
        config = base.CameraConfig(**{f: getattr(cam.config, f) for f in base.CameraConfig.option_names()})
        emu.camera = base.MicroscopeCamera(cam.calibration, cam.shape_px, config, seed=cam.seed)
        runs.append((f"camera of {args.baseline_camera}", _Action(old, np.random.default_rng(0), args.robots)))
    for _ in range(args.actions):  # alternate rounds: both see the same machine load
        for _, run in runs:
            run.timed()
    emu = env.backend.emulator
    period = env.backend.control.action_period_s
    print(f"speed: {args.robots} robots, {args.px} x {args.px} frames every {emu.config.frame_period_s} s, "
          f"{period:g} s actions ({runs[0][1].frames / args.actions:.0f} frames), {args.actions} actions"
          + (" each, alternating" if len(runs) > 1 else ""))
    walls = [run.report(label) for label, run in runs]
    if len(runs) > 1:
        print(f"  ratio of wall per action, {runs[1][0]} / this camera: {walls[1] / walls[0]:.2f}")
    cpu_split(env, runs[0][1], runs[1][1].env if len(runs) > 1 else None)
    for _, run in runs:
        run.env.close()


def cpu_split(env, run: _Action, old_env=None, repeats: int = 3) -> None:
    """CPU time (this process, all threads) of each stage alone, replaying one more action's
    frames: on a shared machine the wall-time split above is inflated by waiting. Tracking: the
    env's own ``Tracker`` (a full search every ``search_every``-th frame, fits in between) from
    its state at the action's start; camera: the same scenes filmed again (its noise thread
    included)."""
    import copy

    emu = env.backend.emulator
    tracker0 = copy.deepcopy(env.tracker)
    scenes, frames = [], []
    render = emu.camera.render

    def recording(*a, **kw):
        scenes.append((a, kw))
        frames.append(render(*a, **kw))
        return frames[-1]

    emu.camera.render = recording
    try:
        run.step()
    finally:
        del emu.camera.render
    stamps = [0.3 * (k + 1) for k in range(len(frames))]

    def cpu(fn) -> float:
        best = math.inf
        for _ in range(repeats):
            c0 = time.process_time()
            fn()
            best = min(best, time.process_time() - c0)
        return best

    def track():
        tracker = copy.deepcopy(tracker0)
        tracker._t_s = None
        for frame, t_s in zip(frames, stamps):
            tracker.update(frame, t_s)

    def film(camera):
        for a, kw in scenes:
            camera.render(*a, **kw)

    tracking = cpu(track)
    camera = cpu(lambda: film(emu.camera))
    physics = (emu.timings.physics_s + emu.timings.response_s) / max(len(run.walls), 1)
    total = tracking + camera + physics
    print(f"  CPU per action, each stage alone ({len(frames)} frames): camera {camera:.3f} s (noise "
          f"thread included), tracking {tracking:.3f} s (the loop's Tracker, search_every="
          f"{env.tracker.search_every}), physics {physics:.3f} s (wall in the loop); sum {total:.3f} s "
          f"= {env.backend.control.action_period_s / total:.1f}x real time")
    if old_env is not None:
        old = old_env.backend.emulator.camera
        print(f"  camera alone, same scenes: baseline {cpu(lambda: film(old)):.3f} s CPU per action")


def _match(tracked_xy, true_xy):
    """Index of the nearest true robot for each tracked one, and the distance."""
    d = np.hypot(*(tracked_xy[:, None, :] - true_xy[None, :, :]).transpose(2, 0, 1))
    return d.argmin(1), d.min(1)


def _true_td(env, td, truth, present):
    """A copy of ``td`` with the tracked poses replaced by the true ones of the same robots (the
    nearest true robot of each tracked slot), rods by the true rods, touch and rod distance
    perceived on the true state."""
    td = td.clone()
    robots = td[K.ROBOTS][0].numpy().copy()
    idx, _ = _match(robots[present, :2], truth.robots_um[:, :2])
    robots[present] = truth.robots_um[idx]
    td[K.ROBOTS] = torch.from_numpy(robots[None])
    td[K.RODS] = torch.from_numpy(truth.rods_um[None].copy())
    cfg = env.config
    _, touch, dist = observe(robots[None], truth.rods_um[None], cones=cfg.cones,
                             cone_angle=cfg.cone_angle_rad, present=present[None], return_distance=True)
    td[K.AGENTS, K.TOUCH] = torch.from_numpy(touch)
    td[K.AGENTS, K.ROD_DISTANCE] = torch.from_numpy(dist.astype(np.float32))
    return td


def accuracy_and_credit(args) -> None:
    emu_cfg = EmulatorConfig(shape_px=(args.px, args.px))
    env = make_rig_env("rotation", n_agents=args.robots, seed=1, emulator=emu_cfg, max_steps=10_000)
    model = env.sim_model()
    credit = CounterfactualCredit(model)
    credit_all = CounterfactualCredit(model, candidates="all")
    rng = np.random.default_rng(1)
    td = env.reset()
    emu = env.backend.emulator
    truth0 = emu.true_state()
    pos_err, ang_err, c_tr, c_true, c_tr_all, c_true_all = [], [], [], [], [], []
    for _ in range(args.episode):
        out, nxt = step(env, td, random_actions(args.robots, rng))
        truth1 = emu.true_state()
        present = nxt[K.AGENTS, K.PRESENT][0].numpy()
        tracked = nxt[K.ROBOTS][0].numpy()[present]
        idx, d = _match(tracked[:, :2], truth1.robots_um[:, :2])
        pos_err.extend(d.tolist())
        ang_err.extend(np.abs(np.angle(np.exp(1j * (tracked[:, 2] - truth1.robots_um[idx, 2])))).tolist())
        root_present = td[K.AGENTS, K.PRESENT][0].numpy()
        td_true = _true_td(env, td, truth0, root_present)
        nxt_true = _true_td(env, nxt, truth1, nxt[K.AGENTS, K.PRESENT][0].numpy())
        perf = model.performance(truth0.rods_um[None], truth1.rods_um[None])
        nxt_true[K.PERFORMANCE] = torch.from_numpy(perf.astype(np.float32))
        keep = root_present & ~nxt[K.AGENTS, K.OVERRIDDEN][0].numpy()  # the robots that train
        for transform, a, b in ((credit, c_tr, c_true), (credit_all, c_tr_all, c_true_all)):
            a.extend(transform.compute(td, nxt).reward[0][keep].tolist())
            b.extend(transform.compute(td_true, nxt_true).reward[0][keep].tolist())
        td, truth0 = nxt, truth1
    env.close()
    pos_err, ang_err = np.array(pos_err), np.array(ang_err)
    print(f"tracking in the loop: {len(pos_err)} tracked robot poses at the end frames of {args.episode} "
          f"actions ({args.robots} robots, {args.px} x {args.px} px at {emu_cfg.um_per_px} um/px)")
    print(f"  position error median {np.median(pos_err):.3f} um, 95th percentile "
          f"{np.percentile(pos_err, 95):.3f} um, max {pos_err.max():.3f} um")
    print(f"  heading error median {np.degrees(np.median(ang_err)):.2f} deg, 95th percentile "
          f"{np.degrees(np.percentile(ang_err, 95)):.2f} deg")
    for name, a, b in (("touch candidates (default)", c_tr, c_true),
                       ("all candidates", c_tr_all, c_true_all)):
        a, b = np.array(a), np.array(b)
        nonzero = (a != 0) | (b != 0)
        r = np.corrcoef(a[nonzero], b[nonzero])[0, 1] if nonzero.sum() > 2 else float("nan")
        print(f"credit from tracked vs true states, {name}: Pearson r = {r:.4f} over {nonzero.sum()} "
              f"nonzero robot-steps of {len(a)} (mean |c| tracked {np.abs(a).mean():.4f}, "
              f"true {np.abs(b).mean():.4f})")


def zero_shot(args) -> None:
    from swarm_rl import load_run
    from swarm_rl.envs.env import make_env
    from swarm_rl.evaluation import evaluate

    policy, trained = load_run(args.zero_shot)
    print(f"zero-shot: {args.zero_shot} (trained on {trained}), {args.robots} robots, "
          f"{args.episodes} episodes x {args.steps} actions")
    sim = make_env("rotation", n_agents=args.robots, physics="experiment", num_envs=min(5, args.episodes),
                   seed=args.seed, max_steps=args.steps)
    t0 = time.perf_counter()
    sim_res = evaluate(policy, sim, episodes=args.episodes, max_steps=args.steps).summary()
    print(f"  simulator (experiment preset): mean |omega| {sim_res['abs_omega']:.5f} rad/action "
          f"({time.perf_counter() - t0:.0f} s)")
    rig = make_rig_env("rotation", n_agents=args.robots, seed=args.seed, max_steps=args.steps,
                       emulator=EmulatorConfig(shape_px=(args.px, args.px)))
    t0 = time.perf_counter()
    rig_res = evaluate(policy, rig, episodes=args.episodes, max_steps=args.steps).summary()
    rig.close()
    print(f"  emulator ({args.px} x {args.px} px): mean |omega| {rig_res['abs_omega']:.5f} rad/action "
          f"({time.perf_counter() - t0:.0f} s)")
    print(f"  zero-shot ratio emulator / simulator: {rig_res['abs_omega'] / sim_res['abs_omega']:.3f}")
    for name in ("rod_distance", "touch_fraction", "robots"):
        if name in rig_res and name in sim_res:
            print(f"  {name}: emulator {rig_res[name]:.3f}, simulator {sim_res[name]:.3f}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robots", type=int, default=30)
    p.add_argument("--px", type=int, default=1024, help="frame size (square), px")
    p.add_argument("--actions", type=int, default=5, help="timed actions (speed)")
    p.add_argument("--episode", type=int, default=20, help="actions of the accuracy/credit episode")
    p.add_argument("--zero-shot", default=None, help="run directory of a policy trained in simulation")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--baseline-camera", default=None, metavar="REV",
                   help="also time the loop with rigs/camera.py of this git revision, alternating")
    p.add_argument("--skip-speed", action="store_true")
    p.add_argument("--skip-accuracy", action="store_true")
    args = p.parse_args()
    logging.basicConfig(level=logging.ERROR)
    import warnings

    warnings.simplefilter("ignore")  # tracking warnings (low-quality detections) are counted, not printed
    if args.zero_shot:
        zero_shot(args)
        return
    if not args.skip_speed:
        speed(args)
    if not args.skip_accuracy:
        accuracy_and_credit(args)


if __name__ == "__main__":
    main()
