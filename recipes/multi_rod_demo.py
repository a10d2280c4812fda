"""Several rods turned at once by teams of one swarm, each rod in its commanded sense (Fig. 7).

    python recipes/multi_rod_demo.py RUN --backend sim --directions +1 -1 +1 --actions 25
    python recipes/multi_rod_demo.py RUN --backend sim --directions +1 -1 --physics reference
    python recipes/multi_rod_demo.py RUN --backend emulator --directions -1 -1 +1
    python recipes/multi_rod_demo.py RUN --backend rig --rig-config rig.toml --directions +1 -1

RUN is a rotation run directory (recipes/rotation.py). One trained policy serves both senses:
a team whose rod turns the wrong way switches to the policy's mirror image
(``swarm_rl.multirod.SenseConfig`` says when). Writes rods.csv, demo.mp4, tb/ and summary.json
into --out (default RUN/demo/<settings>) and prints one line per rod. Ctrl-C stops cleanly,
keeping the recording (and the laser off). Wiring only: ``swarm_rl.multirod`` +
``swarm_rl.envs.deployment`` (sim) or ``swarm_rl.rigs.env.make_rig_env`` (emulator, rig).
"""

from __future__ import annotations

import json
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import tyro

from swarm_rl.multirod import SenseConfig, TeamConfig


@dataclass(frozen=True)
class MultiRodDemoConfig:
    """Run a trained rotation policy on R rods at once, one team per rod."""

    run: Annotated[Path, tyro.conf.Positional]
    """Rotation run directory (or its checkpoint.pt)."""
    backend: Literal["sim", "emulator", "rig"] = "emulator"
    """Where to run: the rig emulator (swarm_rl.rigs.emulator: camera frames, tracking, laser spots;
    the default, as the demo is a rig demo); the simulator (the physics engine, for quick checks);
    the rig (--rig-config). Emulator and rig run through a RigEnv."""
    directions: tuple[int, ...] = (1, -1, 1)
    """Commanded sense per rod, +1 (CCW) or -1 (CW); their number is the number of rods R."""
    actions: int = 25
    """Actions to run (one action is 10 s on the rig: 25 = the paper's 250 s)."""
    robots_per_rod: int = 30
    """Robots placed around each rod (sim and emulator); ignored when --team-sizes is given."""
    team_sizes: tuple[int, ...] | None = None
    """Robots placed around each rod, one number per rod (sim); None: robots-per-rod each."""
    teams: TeamConfig = field(default_factory=TeamConfig)
    """Team membership: start assignment and re-checks."""
    sense: SenseConfig = field(default_factory=SenseConfig)
    """When a team switches to the mirrored policy."""
    physics: Literal["experiment", "reference"] = "experiment"
    """Simulator physics preset: the lab-calibrated one, or the authors' model."""
    rod_spacing_um: float | None = None
    """Distance between neighbouring rod centres (sim), um; None: the multi_rod task's default."""
    seed: int = 0
    """Seed of the start layout, the thermal noise and the policy's sampling."""
    deterministic: bool = False
    """Take the most likely action instead of sampling (the authors sampled)."""
    rig_config: Path | None = None
    """Rig configuration file (camera source, laser driver, calibration, spots) for --backend rig."""
    emulator_frame_px: int | None = None
    """Emulator frame size (square), px, at its 0.6 um/px; None: its default (1024 px, 614 um).
    The rods and teams must fit in the field."""
    video: bool = True
    """Write demo.mp4."""
    video_fps: float = 5.0
    """Frames per second of demo.mp4 (one frame per action)."""
    video_size_px: int = 720
    """Width and height of demo.mp4, px."""
    out: Path | None = None
    """Output directory; None = RUN/demo/<backend>-<physics>-<senses>-a<actions>-seed<seed>."""
    overwrite: bool = False
    """Replace the outputs of an earlier demo in --out."""

    def __post_init__(self) -> None:
        if not self.directions or any(d not in (1, -1) for d in self.directions):
            raise ValueError(f"directions must be +1 or -1 per rod, got {self.directions}")
        for name in ("actions", "robots_per_rod"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.team_sizes is not None and (len(self.team_sizes) != len(self.directions)
                                            or min(self.team_sizes) < 1):
            raise ValueError(f"team_sizes must be {len(self.directions)} positive numbers (one per "
                             f"direction), got {self.team_sizes}")

    def out_dir(self) -> Path:
        if self.out is not None:
            return self.out
        run_dir = self.run if self.run.is_dir() else self.run.parent
        dirs = "".join("+" if d > 0 else "-" for d in self.directions)
        return run_dir / "demo" / f"{self.backend}-{self.physics}-{dirs}-a{self.actions}-seed{self.seed}"


def make_backend(cfg: MultiRodDemoConfig, trained: dict):
    """(backend, physics params) for cfg's backend, with the physics fields the policy was
    trained with changed as in training."""
    import dataclasses

    from swarm_rl.envs.physics import PhysicsParams
    from swarm_rl.envs.tasks import task_class

    fields = {f.name for f in dataclasses.fields(PhysicsParams)} - {"name"}
    overrides = {k: v for k, v in trained.items() if k in fields}
    overrides.setdefault("fr_rod", task_class("multi_rod").physics_defaults["fr_rod"])
    sizes = cfg.team_sizes or (cfg.robots_per_rod,) * len(cfg.directions)
    if cfg.backend == "sim":
        from swarm_rl.envs.deployment import SimBackend

        params = getattr(PhysicsParams, cfg.physics)(**overrides)
        return SimBackend(params, sizes, rod_spacing_um=cfg.rod_spacing_um, seed=cfg.seed), params
    if cfg.physics != "experiment":
        raise ValueError(f"--backend {cfg.backend} runs the experiment's physics; --physics "
                         f"{cfg.physics} is for --backend sim")
    if cfg.backend == "rig" and cfg.rig_config is None:
        raise ValueError("--backend rig needs --rig-config FILE (camera source, laser driver, "
                         "calibration, spot config)")
    from swarm_rl.multirod import EnvBackend
    from swarm_rl.rigs.env import make_rig_env

    rig = {"frame_px": cfg.emulator_frame_px} if cfg.backend == "emulator" and cfg.emulator_frame_px else {}
    env = make_rig_env("multi_rod", n_agents=sum(sizes), n_rods=len(sizes), teams=tuple(sizes),
                       senses=tuple(cfg.directions), rod_spacing_um=cfg.rod_spacing_um,
                       backend="emulator" if cfg.backend == "emulator" else cfg.rig_config,
                       seed=cfg.seed, max_steps=cfg.actions + 1, **overrides, **rig)
    return EnvBackend(env, rod_length_um=env.params.rod_length_um,
                      seconds_per_action=env.params.action_duration_s), env.params


def main(args: list[str] | None = None):
    """Parse the CLI, run the demo, write the outputs; returns the ``DemoResult``."""
    cfg = tyro.cli(MultiRodDemoConfig, args=args, prog="multi_rod_demo.py")
    import torch

    from swarm_rl import load_run
    from swarm_rl.envs.deployment import ConeObserver
    from swarm_rl.envs.tasks import RotationConfig
    from swarm_rl.envs.video import DemoVideo
    from swarm_rl.mirror import MirroredPolicy, ObservationLayout
    from swarm_rl.multirod import MultiRodPilot, RodLog, SenseController, TeamAssigner, run_demo

    policy, trained = load_run(cfg.run, expect={"task": "rotation"})
    options = {k: v for k, v in trained.items() if k in RotationConfig.option_names()}
    task_cfg = RotationConfig(n_agents=trained["n_agents"], **options)
    out = cfg.out_dir()
    if (out / "rods.csv").exists() and not cfg.overwrite:
        raise FileExistsError(f"{out} already holds a demo (rods.csv); pass --overwrite or --out")
    torch.manual_seed(cfg.seed)
    backend, params = make_backend(cfg, trained)  # from here on, run_demo or close it
    try:
        layout = ObservationLayout(cones=task_cfg.cones, blocks=2)  # robots block, rod block
        observer = ConeObserver(task_cfg.cones, task_cfg.cone_angle_rad, params.rod_length_um,
                                params.n_beads)
        pilot = MultiRodPilot(MirroredPolicy(policy, layout), observer,
                              TeamAssigner(cfg.teams, params.rod_length_um),
                              SenseController(cfg.sense, cfg.directions), deterministic=cfg.deterministic)
        recorders = [RodLog(out)]
        if cfg.video:
            recorders.append(DemoVideo(out / "demo.mp4", rod_length_um=params.rod_length_um,
                                       n_beads=params.n_beads, fps=cfg.video_fps,
                                       size_px=cfg.video_size_px))
    except BaseException:
        backend.close()
        raise
    result = run_demo(backend, pilot, cfg.actions, recorders)
    summary = {"config": json.loads(json.dumps(asdict(cfg), default=str)), "physics": params.name,
               "actions": result.actions, "interrupted": result.interrupted,
               "rods": [{**asdict(r), "in_commanded_sense": r.in_commanded_sense} for r in result.rods]}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"{out}: {result.actions} actions on {cfg.backend} ({params.name} physics)"
          + (" -- interrupted by Ctrl-C, recording kept" if result.interrupted else ""))
    for rod in result.rods:
        print("  " + rod.line())
    return result


if __name__ == "__main__":
    from swarm_rl.checkpoint import CheckpointError

    try:
        res = main()
    except (CheckpointError, OSError, ValueError) as e:  # bad run, out dir, rig config, settings
        sys.exit(f"error: {e}")
    sys.exit(130 if res.interrupted else 0)
