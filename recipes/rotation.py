"""Train a swarm to rotate the rod (MODEL.md §4.1 mode 3), then evaluate it.

    python recipes/rotation.py quick                     # learns in a few minutes on 2 cores
    python recipes/rotation.py paper --reward team       # the authors' settings, team reward
    python recipes/rotation.py quick --help              # every setting
    python recipes/rotation.py emulator --run-dir runs/rot_rig   # on the rig emulator
    python recipes/rotation.py emulator --backend lab/rig.toml --run-dir runs/rot_lab   # a real rig

Writes TensorBoard logs, config.json, checkpoint.pt and eval.json/eval.csv into the run
directory (``tensorboard --logdir runs``). Wiring only: the algorithm is ``swarm_rl.training``.
"""

from __future__ import annotations

from dataclasses import dataclass

# Only the torch-free configs before parsing, so that --help stays fast.
from swarm_rl.config import ROTATION_DEFAULT_TRAIN, PPOConfig, RecipeConfig, TrainConfig, recipe_main


@dataclass(frozen=True)
class RotationRecipeConfig(RecipeConfig):
    """Rotation task: reward the swarm for the rod's |dphi| per action."""

    episode_length: int = 370
    """Actions per training episode (the paper: 370)."""
    final_eval_episodes: int = 10
    """Evaluation after training: episodes (the paper: 10), written to eval.json / eval.csv."""
    final_eval_steps: int = 1000
    """Evaluation after training: actions per episode (the paper: 1000)."""
    backend: str = "sim"
    """Where to train and evaluate: "sim" (the simulator), "emulator" (the rig emulator: tracked
    frames, laser spots, counterfactual credit from the tracked states; one env, --physics
    experiment) or a real rig's configuration file (.toml / .json, docs/rig_config.md)."""
    emulator_px: int = 1024
    """Frame size (square) of the emulator's camera at 0.6 um/px; smaller frames are faster."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.backend == "sim":
            return
        if self.backend != "emulator" and not self.backend.endswith((".toml", ".json")):
            raise ValueError(f"backend must be 'sim', 'emulator' or a rig config file (.toml/.json), "
                             f"got {self.backend!r}")
        if self.physics != "experiment":
            raise ValueError("a rig runs the experiment's physics: use --physics experiment")
        for name, value in (("num_envs", self.train.num_envs), ("eval_episodes", self.train.eval_episodes),
                            ("final_eval_envs", self.final_eval_envs)):
            if value != 1:
                raise ValueError(f"a rig is one env: {name} must be 1 on the rig, got {value}")
        if self.train.collector != "batched":
            raise ValueError(f"one rig, one process: collector must be 'batched', got "
                             f"{self.train.collector!r}")
        if self.emulator_px < 16:
            raise ValueError(f"emulator_px must be >= 16, got {self.emulator_px}")


REPORT = ("abs_omega", "rod_distance", "torque", "touch_fraction")
"""The eval metrics the recipe prints."""

PRESETS = {
    "quick": ("Shows learning in a few minutes on 2 cores (20 robots, TorchRL-style PPO).",
              RotationRecipeConfig(n_agents=20, final_eval_episodes=4, final_eval_steps=400,
                             final_eval_envs=4,
                             train=TrainConfig(num_envs=4, steps_per_batch=15, total_steps=9_600,
                                               checkpoint_every=20, histogram_every=10,
                                               render_every=40, ppo=PPOConfig()))),
    "default": ("The learning target's setup: 30 robots, 100 episodes of 370 actions, tuned PPO.",
                RotationRecipeConfig(train=ROTATION_DEFAULT_TRAIN)),
    "paper": ("The authors' settings: 30 robots, one env, updates every 60 actions, their PPO.",
              RotationRecipeConfig(train=TrainConfig(num_envs=1, steps_per_batch=60, total_steps=37_000,
                                               checkpoint_every=12, histogram_every=6,
                                               render_every=60, ppo=PPOConfig.paper()))),
    "emulator": ("A short run on the rig emulator: 30 robots, one rig, credit from tracked states.",
                 RotationRecipeConfig(backend="emulator", physics="experiment", episode_length=100,
                                      credit_substeps=50, final_eval_episodes=1, final_eval_steps=100,
                                      final_eval_envs=1,
                                      train=TrainConfig(num_envs=1, steps_per_batch=15, total_steps=300,
                                                        eval_episodes=1, checkpoint_every=5,
                                                        histogram_every=5, render_every=0,
                                                        ppo=PPOConfig()))),
}


def run(cfg: RotationRecipeConfig) -> dict:
    """Train, then evaluate; returns the eval summary."""
    from swarm_rl.envs import make_env
    from swarm_rl.envs.model import SimModelFactory
    from swarm_rl.envs.tasks import task_class
    from swarm_rl.run import train_and_evaluate

    make = make_env
    if cfg.backend != "sim":  # the rig (emulator or real) in the simulator's place
        import functools

        from swarm_rl.rigs.env import make_rig_env

        rig = {"frame_px": cfg.emulator_px} if cfg.backend == "emulator" else {}
        make = functools.partial(make_rig_env, backend=cfg.backend, **rig)
    return train_and_evaluate(task_class("rotation"), cfg, make, REPORT,
                              model_factory=SimModelFactory(cfg.credit_substeps))


main = recipe_main(PRESETS, "rotation.py", run)  # train, then evaluate; returns the eval summary

if __name__ == "__main__":
    main(exit_on_error=True)
