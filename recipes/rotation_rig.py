"""Train the rotation task on the rig (the emulator, or a real rig), with counterfactual credit
computed from the tracked states, then evaluate on the rig.

    python recipes/rotation_rig.py emulator --run-dir runs/rot_rig        # the virtual microscope
    python recipes/rotation_rig.py emulator --emulator-px 512 --total-steps 60
    python recipes/rotation_rig.py emulator --backend lab/rig.toml        # a real rig (docs/rig_config.md)

One rig is one env (``--num-envs 1``): actions take 10 s of rig time, which the emulator runs as
fast as the machine allows. The credit's re-simulation model is the experiment physics preset
(``RigEnv.sim_model``). TensorBoard gets the rig's own metrics under ``rig/`` next to
``rollout/`` and ``train/``. Wiring only: ``swarm_rl.training`` and ``swarm_rl.rigs.env``.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import tyro

from swarm_rl.training import PPOConfig, TrainConfig


@dataclass(frozen=True)
class RigRotationConfig:
    """Rotation on the rig: reward the swarm for the rod's |dphi| per action, as tracked."""

    backend: str = "emulator"
    """"emulator" or a real rig's configuration file (.toml / .json, docs/rig_config.md)."""
    emulator_px: int = 1024
    """Frame size (square) of the emulator's camera at 0.6 um/px; smaller is faster."""
    reward: Literal["counterfactual", "team", "torque"] = "counterfactual"
    """Reward scheme (the paper trained on the rig with counterfactual credit)."""
    n_agents: int = 30
    """Robot slots N (the most robots tracked)."""
    episode_length: int = 100
    """Actions per training episode (on the emulator each reset places a fresh start)."""
    credit_scale: float = 10.0
    """Counterfactual credit prefactor (the authors' CR_prefact)."""
    credit_substeps: int | None = 50
    """Substeps of the credit's re-simulation model (None: the exact experiment preset)."""
    run_dir: Path | None = None
    """Run directory; None = runs/rotation_rig/<reward>-<algorithm>-n<N>-seed<seed>."""
    resume: bool = False
    """Continue the run in run_dir from its checkpoint."""
    final_eval_episodes: int = 1
    """Evaluation on the rig after training: episodes."""
    final_eval_steps: int = 100
    """Evaluation on the rig after training: actions per episode."""
    final_eval_envs: int = 1
    """One rig: 1."""
    train: Annotated[TrainConfig, tyro.conf.OmitArgPrefixes] = field(default_factory=TrainConfig)
    """Training loop, PPO, networks, collection, logging (flags without a prefix)."""

    def __post_init__(self) -> None:
        for name in ("n_agents", "episode_length", "final_eval_episodes", "final_eval_steps",
                     "emulator_px"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name, value in (("num_envs", self.train.num_envs), ("eval_episodes", self.train.eval_episodes),
                            ("final_eval_envs", self.final_eval_envs)):
            if value != 1:
                raise ValueError(f"a rig is one env: {name} must be 1, got {value}")
        if self.train.collector != "batched":
            raise ValueError(f"one rig, one process: collector must be 'batched', got "
                             f"{self.train.collector!r}")
        if self.backend != "emulator" and not self.backend.endswith((".toml", ".json")):
            raise ValueError(f"backend must be 'emulator' or a rig config file (.toml/.json), got "
                             f"{self.backend!r}")


PRESETS = {
    "emulator": ("A short run on the emulator: 30 robots, updates every 15 actions, 300 actions.",
                 RigRotationConfig(train=TrainConfig(num_envs=1, steps_per_batch=15, total_steps=300,
                                                     eval_episodes=1, checkpoint_every=5,
                                                     histogram_every=5, render_every=0,
                                                     ppo=PPOConfig()))),
}


def main(args: list[str] | None = None) -> dict:
    """Parse the CLI (a preset, then overrides), train on the rig, evaluate there."""
    import functools

    cfg = tyro.extras.overridable_config_cli(PRESETS, args=args, prog="rotation_rig.py")
    from swarm_rl.rigs.env import make_rig_env
    from swarm_rl.run import train_and_evaluate

    if cfg.run_dir is None:
        tag = f"{cfg.reward}-{cfg.train.algorithm}-n{cfg.n_agents}-seed{cfg.train.seed}"
        cfg = _with_run_dir(cfg, Path("runs") / "rotation_rig" / tag)
    rig = {"frame_px": cfg.emulator_px} if cfg.backend == "emulator" else {}
    make = functools.partial(make_rig_env, backend=cfg.backend, **rig)
    # recorded with the run: what make_env needs to rebuild its simulated twin
    env_options = {"n_agents": cfg.n_agents, "physics": "experiment", "max_steps": cfg.episode_length}
    return train_and_evaluate("rotation", cfg, make, env_options,
                              report=("abs_omega", "rod_distance", "torque", "touch_fraction"))


def _with_run_dir(cfg: RigRotationConfig, run_dir: Path) -> RigRotationConfig:
    import dataclasses

    return dataclasses.replace(cfg, run_dir=run_dir)


if __name__ == "__main__":
    from swarm_rl.checkpoint import CheckpointError
    from swarm_rl.training import NonFiniteError

    try:
        main()
    except (NonFiniteError, CheckpointError, FileExistsError) as e:
        sys.exit(f"error: {e}")
