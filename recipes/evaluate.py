"""Evaluate a trained run: N episodes, optionally at another swarm size, with malfunctioning
robots or on another physics preset; writes the metrics as JSON and CSV.

    python recipes/evaluate.py runs/rotation/counterfactual-ippo-n30-seed0
    python recipes/evaluate.py RUN --n-agents 9 --malfunction 0.2 --physics experiment
    python recipes/evaluate.py RUN --video            # also an MP4 of one episode (RUN/video-*.mp4)
    python recipes/evaluate.py RUN --video ep.mp4 --video-stride 2
    python recipes/evaluate.py RUN --backend emulator --max-steps 100   # zero-shot on the rig emulator
    python recipes/evaluate.py RUN --backend lab/rig.toml      # on a real rig (docs/rig_config.md)

Wiring only: ``swarm_rl.load_run`` + ``swarm_rl.envs.make_env`` + ``swarm_rl.evaluation`` (+
``swarm_rl.video`` for ``--video``).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

VIDEO_DEFAULT = "default"
"""``--video`` without a path (or with this word): ``<run dir>/video-<settings>.mp4``."""
_DEFAULT_STEPS = {"rotation": 1000, "transport": 3000}
"""The paper's evaluation episode lengths."""


@dataclass(frozen=True)
class EvaluateConfig:
    """Evaluate the policy of a training run."""

    checkpoint: Annotated[Path, tyro.conf.Positional]
    """Run directory (or its checkpoint.pt)."""
    episodes: int = 10
    """Episodes to run (the paper: 10 for rotation, 100 for transport)."""
    max_steps: int | None = None
    """Maximum actions per episode; None = the paper's 1000 (rotation) or 3000 (transport)."""
    n_agents: int | None = None
    """Swarm size; None = the size it was trained with."""
    physics: Literal["reference", "experiment"] | None = None
    """Physics preset; None = the one it was trained with."""
    malfunction: float = 0.0
    """Fraction of robots whose action is replaced by a uniformly random one, anew every step
    (the paper's Fig. 6A)."""
    success: Literal["mean", "every"] | None = None
    """Transport success criterion; None = the one it was trained with."""
    num_envs: int = 5
    """Envs simulated together."""
    seed: int = 0
    """Seed of the evaluation envs and of the malfunctions."""
    deterministic: bool = False
    """Take the most likely action instead of sampling (the authors sampled)."""
    out: Path | None = None
    """Output stem (writes <out>.json and <out>.csv); None = <run dir>/eval-<settings>."""
    video: str | None = None
    """Also write an MP4 of one more episode (same settings) at a fixed field of view, with a
    scale bar, the time and the rod's omega (or the distance to the target) on every frame:
    the path, or --video alone for <run dir>/video-<settings>.mp4."""
    video_stride: int = 1
    """Actions between video frames."""
    video_fps: float = 10.0
    """Frames per second of the video."""
    backend: str = "sim"
    """Where the episodes run: "sim" (the simulator), "emulator" (the rig emulator: tracked
    frames, laser spots, the experiment physics; one env) or a real rig's configuration file
    (.toml / .json, docs/rig_config.md)."""
    emulator_px: int = 1024
    """Frame size (square) of the emulator's camera at 0.6 um/px ("emulator" backend); smaller
    frames are faster and see less of the cell."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.malfunction <= 1.0:
            raise ValueError(f"malfunction must be in [0, 1], got {self.malfunction}")
        for name in ("episodes", "num_envs", "video_stride"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.video_fps > 0:
            raise ValueError(f"video_fps must be > 0, got {self.video_fps}")
        if self.backend != "sim" and self.video is not None:
            raise ValueError("--video films the simulator; on a rig backend the live view records")
        if self.backend not in ("sim", "emulator") and not self.backend.endswith((".toml", ".json")):
            raise ValueError(f"backend must be 'sim', 'emulator' or a rig config file (.toml/.json), "
                             f"got {self.backend!r}")


def main(args: list[str] | None = None) -> dict:
    """Parse the CLI, evaluate, write <out>.json / <out>.csv; returns the summary."""
    args = list(sys.argv[1:] if args is None else args)
    for i, a in enumerate(args):  # --video without a value: the default path
        if a == "--video" and (i + 1 == len(args) or args[i + 1].startswith("-")):
            args.insert(i + 1, VIDEO_DEFAULT)
            break
    cfg = tyro.cli(EvaluateConfig, args=args, prog="evaluate.py")
    from torchrl.envs import TransformedEnv

    from swarm_rl import load_run
    from swarm_rl.envs import make_env
    from swarm_rl.envs.transforms import MalfunctionTransform
    from swarm_rl.evaluation import evaluate_to_files, format_summary

    policy, trained = load_run(cfg.checkpoint)
    options = dict(trained)
    task = options.pop("task")
    max_steps = cfg.max_steps or _DEFAULT_STEPS.get(task, 1000)
    options["max_steps"] = max_steps
    for name in ("n_agents", "physics", "success"):
        if getattr(cfg, name) is not None:
            options[name] = getattr(cfg, name)

    def build(num_envs: int, seed: int):
        if cfg.backend == "sim":
            env = make_env(task, **options, num_envs=num_envs, seed=seed)
        else:  # the rig runs the experiment physics (or the real one): one env
            from swarm_rl.rigs.env import make_rig_env

            rig_options = {k: v for k, v in options.items() if k != "physics"}
            if cfg.backend == "emulator":
                rig_options["frame_px"] = cfg.emulator_px
            env = make_rig_env(task, **rig_options, backend=cfg.backend, seed=seed)
        if cfg.malfunction > 0:
            env = TransformedEnv(env, MalfunctionTransform(cfg.malfunction, seed=seed))
        return env

    env = build(min(cfg.num_envs, cfg.episodes), cfg.seed)
    run_dir = cfg.checkpoint if cfg.checkpoint.is_dir() else cfg.checkpoint.parent
    where = options.get("physics", "reference") if cfg.backend == "sim" else Path(cfg.backend).stem
    tag = f"n{options['n_agents']}-{where}-p{cfg.malfunction:g}"
    if "success" in options:
        tag += f"-{options['success']}"
    out = cfg.out or run_dir / f"eval-{tag}"
    info = {"checkpoint": str(cfg.checkpoint), "task": task, "env_options": options, "backend": cfg.backend,
            "malfunction": cfg.malfunction, "deterministic": cfg.deterministic, "seed": cfg.seed}
    try:
        summary = evaluate_to_files(policy, env, out, episodes=cfg.episodes, max_steps=max_steps,
                                    deterministic=cfg.deterministic, info=info)
    finally:
        if cfg.backend != "sim":
            env.close()  # the laser off and the rig released

    names = ("success", "time_to_success", "length") if task == "transport" else ()
    print(f"{out}.json: {cfg.episodes} episodes of <= {max_steps} actions: "
          + format_summary(summary, (*names, "abs_omega", "rod_distance", "torque",
                                     "touch_fraction", "performance")))
    if cfg.video is not None:
        from swarm_rl.video import record_episode, write_video

        path = Path(f"{run_dir / f'video-{tag}'}.mp4") if cfg.video == VIDEO_DEFAULT else Path(cfg.video)
        video_env = build(1, cfg.seed + 1_000)
        episode = record_episode(policy, video_env, max_steps=max_steps, stride=cfg.video_stride,
                                 deterministic=cfg.deterministic,
                                 rod_length_um=video_env.params.rod_length_um)
        write_video(episode.frames, path, fps=cfg.video_fps)
        summary["video_frames"] = float(len(episode.frames))
        print(f"{path}: {len(episode.frames)} frames, field of view "
              f"{episode.view.extent_um:.0f} um")
    return summary


if __name__ == "__main__":
    from swarm_rl.checkpoint import CheckpointError

    try:
        main()
    except CheckpointError as e:
        sys.exit(f"error: {e}")
