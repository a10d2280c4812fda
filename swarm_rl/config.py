"""Run settings as plain frozen dataclasses: networks, PPO, the training loop and recipes.

No torch here: recipes build their command line from these classes and parse it before the
training stack (``swarm_rl.training``, ``swarm_rl.models``, which re-export them) is imported,
so ``--help`` stays fast. Every field's docstring is its CLI help.
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

import tyro

from swarm_rl.sweep import SweepConfig

__all__ = ["ModelConfig", "PPOConfig", "TrainConfig", "RecipeConfig", "recipe_cli", "StudyConfig",
           "PolicyStudyConfig", "TrainingStudyConfig", "check_at_least_one", "ROTATION_DEFAULT_TRAIN",
           "ROTATION_STUDY_TRAIN", "TRANSPORT_DEFAULT_TRAIN", "QUICK_STUDY_TRAIN", "recipe_main"]

_RESOLVABLE = ("gamma", "lr_critic")
"""PPOConfig fields that may be left at None and are filled from the task's defaults."""


def check_at_least_one(cfg, names: Iterable[str]) -> None:
    """Raise a ValueError naming the first field of ``cfg`` among ``names`` (counts, sizes,
    lengths) whose value is below 1."""
    for name in names:
        if getattr(cfg, name) < 1:
            raise ValueError(f"{name} must be >= 1, got {getattr(cfg, name)}")


def _check(ok: bool, message: str, value) -> None:
    if not ok:
        raise ValueError(f"{message}, got {value!r}")


@dataclass(frozen=True)
class ModelConfig:
    """Network shapes and initialisation, shared by the actor and the critics."""

    hidden: tuple[int, ...] = (32, 16, 16)
    """Hidden layer widths of the per-robot MLPs (the paper's 32-16-16)."""
    activation: Literal["relu", "tanh"] = "relu"
    """Hidden activation (the paper's ReLU)."""
    init: Literal["glorot", "torch"] = "glorot"
    """Weight initialisation: "glorot" = Glorot-uniform weights and zero biases (Keras defaults,
    as the authors had, MODEL.md §6.1); "torch" = PyTorch's Linear defaults."""
    pool_embedding: int = 16
    """MAPPO critic: width of the per-robot embedding that is mean-pooled over the swarm."""

    def __post_init__(self) -> None:
        if not self.hidden or any(int(h) <= 0 for h in self.hidden):
            raise ValueError(f"hidden must be a non-empty tuple of positive widths, got {self.hidden!r}")
        if self.activation not in ("relu", "tanh"):
            raise ValueError(f"activation must be 'relu' or 'tanh', got {self.activation!r}")
        if self.init not in ("glorot", "torch"):
            raise ValueError(f"init must be 'glorot' or 'torch', got {self.init!r}")
        if self.pool_embedding <= 0:
            raise ValueError(f"pool_embedding must be positive, got {self.pool_embedding}")


@dataclass(frozen=True)
class PPOConfig:
    """PPO settings. ``PPOConfig()`` is the "default" preset: TorchRL-standard PPO (clip 0.2,
    Shannon entropy bonus, GAE(0.95) lambda-returns, a few full-batch epochs, gradient clipping)
    with the actor's learning rate raised to 1e-3 and 10 epochs per batch: tuned on rotation
    with counterfactual credit, where env steps (the credit's re-simulations) cost far more
    than updates, so squeezing more out of each batch pays. ``PPOConfig.paper()`` is
    the authors' update (MODEL.md §6.3-6.4)."""

    clip_epsilon: float = 0.2
    """Ratio clip of the surrogate (the paper: 0.03)."""
    bonus: Literal["entropy", "uniform"] = "entropy"
    """Exploration bonus: "entropy" = Shannon entropy (TorchRL's); "uniform" = the authors'
    -mean_a log pi(a|s) over all 4 actions (cross-entropy to uniform), computed exactly."""
    bonus_coeff: float = 0.01
    """Weight of the exploration bonus."""
    gamma: float | None = 0.99
    """Discount per action; None = the task's default for the reward (the authors' value,
    MODEL.md §6.4), filled in by ``resolve``."""
    lmbda: float = 0.95
    """GAE lambda of the advantages."""
    critic_target: Literal["lambda_return", "discounted_return"] = "lambda_return"
    """Critic regression target: GAE's lambda-return, or (the paper) the discounted Monte-Carlo
    return bootstrapped with V at the end of the batch (MultiAgentGAE with lambda = 1)."""
    bootstrap_terminal: bool = False
    """Bootstrap with V(s_T) even at a termination (success), as the authors' code did."""
    lr_actor: float = 1e-3
    """Adam learning rate of the actor (the paper: 5e-4)."""
    lr_critic: float | None = 1e-3
    """Adam learning rate of the critic; None = the authors' value for the task and reward
    (MODEL.md §6.4), filled in by ``resolve``."""
    adam_eps: float = 1e-8
    """Adam epsilon (the paper's Keras default: 1e-7)."""
    actor_epochs: int = 10
    """Passes over the batch for the actor (the paper: up to 50)."""
    actor_minibatch: int | None = None
    """Actor minibatch, in transitions (each holds all N robots); None = the full batch."""
    kl_stop: float | None = None
    """Stop the actor epochs once the approximate KL of the last epoch, measured before its step,
    exceeds this (the paper: 1.5 x 0.02 = 0.03); None = never."""
    critic_epochs: int = 10
    """Passes over the batch for the critic (the paper: 1)."""
    critic_minibatch: int | None = None
    """Critic minibatch, in transitions; None = the full batch (the paper: Keras' 32 samples,
    i.e. about one transition of 30 robots: 1)."""
    normalize_advantage: bool = True
    """Standardise advantages over all valid robot-steps of the batch."""
    advantage_min_std: float = 0.0
    """Standardise only if the advantages' std exceeds this (the paper: 0.01)."""
    loss_critic_type: Literal["l2", "smooth_l1"] = "l2"
    """Critic loss (the paper: mean squared error)."""
    max_grad_norm: float | None = 1.0
    """Gradient norm clip per optimiser step; None = no clipping (the paper)."""

    def __post_init__(self) -> None:
        _check(self.clip_epsilon > 0, "clip_epsilon must be > 0", self.clip_epsilon)
        _check(self.bonus in ("entropy", "uniform"), "bonus must be 'entropy' or 'uniform'", self.bonus)
        _check(self.gamma is None or 0 < self.gamma <= 1, "gamma must be in (0, 1]", self.gamma)
        _check(0 <= self.lmbda <= 1, "lmbda must be in [0, 1]", self.lmbda)
        _check(self.critic_target in ("lambda_return", "discounted_return"),
               "critic_target must be 'lambda_return' or 'discounted_return'", self.critic_target)
        _check(self.loss_critic_type in ("l2", "smooth_l1"), "loss_critic_type must be 'l2' or "
               "'smooth_l1'", self.loss_critic_type)
        for name in ("actor_epochs", "critic_epochs"):
            _check(getattr(self, name) >= 1, f"{name} must be >= 1", getattr(self, name))
        for name in ("actor_minibatch", "critic_minibatch"):
            v = getattr(self, name)
            _check(v is None or v >= 1, f"{name} must be None or >= 1", v)
        _check(self.lr_actor > 0 and (self.lr_critic is None or self.lr_critic > 0),
               "learning rates must be > 0", (self.lr_actor, self.lr_critic))

    @property
    def resolved(self) -> bool:
        return self.gamma is not None and self.lr_critic is not None

    def resolve(self, defaults: Mapping[str, float]) -> PPOConfig:
        """Fill ``gamma`` and ``lr_critic`` left at None from ``defaults``, the task's training
        defaults for the reward in use (e.g. ``{"gamma": 0.99, "lr_critic": 1e-3}``, the
        authors' values of MODEL.md §6.4, which ``swarm_rl.envs.tasks`` keeps per task). Fields
        already set are kept; an unknown name in ``defaults`` is a ValueError."""
        unknown = sorted(set(defaults) - set(_RESOLVABLE))
        if unknown:
            raise ValueError(f"unknown PPOConfig default(s) {unknown}; resolvable: {list(_RESOLVABLE)}")
        filled = {}
        for name in _RESOLVABLE:
            if getattr(self, name) is None:
                if name not in defaults:
                    raise ValueError(f"PPOConfig.{name} is None and the defaults give no value for "
                                     f"it (got {dict(defaults)!r})")
                filled[name] = float(defaults[name])
        return dataclasses.replace(self, **filled)

    @classmethod
    def paper(cls) -> PPOConfig:
        """The authors' update (MODEL.md §6.3); ``gamma`` and ``lr_critic`` depend on the task
        and reward (§6.4) and are filled in by ``resolve(task defaults)``."""
        return cls(clip_epsilon=0.03, bonus="uniform", bonus_coeff=0.01, gamma=None, lmbda=0.97,
                   critic_target="discounted_return", bootstrap_terminal=True, lr_actor=5e-4,
                   lr_critic=None, adam_eps=1e-7, actor_epochs=50, actor_minibatch=None,
                   kl_stop=1.5 * 0.02, critic_epochs=1, critic_minibatch=1,
                   normalize_advantage=True, advantage_min_std=0.01, loss_critic_type="l2",
                   max_grad_norm=None)


@dataclass(frozen=True)
class TrainConfig:
    """One training run: algorithm, networks, PPO, collection, budget, logging, checkpoints."""

    algorithm: Literal["ippo", "mappo"] = "ippo"
    """"ippo": per-robot critic on the local observation (the authors'); "mappo": centralised
    critic pooling over the swarm (valid for any N)."""
    model: ModelConfig = field(default_factory=ModelConfig)
    """Actor and critic networks."""
    ppo: PPOConfig = field(default_factory=PPOConfig)
    """PPO update."""
    num_envs: int = 8
    """Worlds simulated together in one batched env (per worker)."""
    steps_per_batch: int = 60
    """Actions per env between updates (the authors' train_pause: 60)."""
    total_steps: int = 37_000
    """Budget: env steps summed over all envs (the paper's 100 episodes x 370 actions = 37000)."""
    collector: Literal["batched", "multisync", "distributed"] = "batched"
    """"batched": one Collector over the batched env in this process; "multisync":
    MultiSyncCollector with num_workers processes, each with its own batched env;
    "distributed": TorchRL's distributed collectors (see distributed_backend)."""
    num_workers: int = 2
    """Worker processes / remote collectors for "multisync" and "distributed"."""
    distributed_backend: Literal["distributed", "rpc", "ray"] = "distributed"
    """Backend of collector="distributed": torch.distributed ("distributed"), torch RPC ("rpc")
    or Ray ("ray", needs ray installed)."""
    distributed_launcher: Literal["mp", "submitit"] = "mp"
    """How "distributed"/"rpc" start their workers: "mp" = local processes; "submitit" = SLURM
    jobs (needs submitit)."""
    distributed_port: int | None = None
    """TCP port of the distributed rendezvous; None = TorchRL's default."""
    seed: int = 0
    """Seed of torch, numpy, random and the envs (worker w gets its own derived seed)."""
    torch_threads: int = 1
    """torch intra-op threads of the learner (the networks are tiny)."""
    checkpoint_every: int = 10
    """Save a checkpoint every this many updates (and always at the end); 0 = only at the end."""
    eval_every: int = 0
    """Run eval/ episodes every this many updates; 0 = never during training."""
    eval_episodes: int = 2
    """Episodes per periodic evaluation."""
    eval_steps: int = 370
    """Maximum actions per evaluation episode."""
    render_every: int = 0
    """Log rendered frames of an evaluation episode every this many updates; 0 = never."""
    render_frames: int = 8
    """Frames per rendered episode."""
    render_stride: int = 20
    """Actions between rendered frames."""
    histogram_every: int = 5
    """Log the histogram of robot positions along the rod every this many updates; 0 = never."""
    progress: bool = True
    """Show a tqdm progress bar with frames/s and the key metric."""
    key_metric: str = "abs_omega"
    """rollout/ metric shown in the progress bar (e.g. "abs_omega", "success_rate")."""

    def __post_init__(self) -> None:
        _check(self.algorithm in ("ippo", "mappo"), "algorithm must be 'ippo' or 'mappo'", self.algorithm)
        _check(self.collector in ("batched", "multisync", "distributed"),
               "collector must be 'batched', 'multisync' or 'distributed'", self.collector)
        _check(self.distributed_backend in ("distributed", "rpc", "ray"),
               "distributed_backend must be 'distributed', 'rpc' or 'ray'", self.distributed_backend)
        for name in ("num_envs", "steps_per_batch", "total_steps", "num_workers", "torch_threads"):
            _check(getattr(self, name) >= 1, f"{name} must be >= 1", getattr(self, name))

    @property
    def collectors(self) -> int:
        return 1 if self.collector == "batched" else self.num_workers

    @property
    def frames_per_batch(self) -> int:
        """Env steps per update, summed over envs and workers."""
        return self.steps_per_batch * self.num_envs * self.collectors


Reward = Literal["counterfactual", "team", "torque"]


@dataclass(frozen=True)
class RecipeConfig:
    """What every training recipe sets: the reward, the swarm, the run, the final evaluation.

    Task recipes subclass it, add their task's options and their own defaults (each field's
    docstring is its ``--help``); ``swarm_rl.run.train_and_evaluate`` reads these fields.
    """

    reward: Reward = "counterfactual"
    """Reward scheme: counterfactual credit (the paper's), the team reward, or the hand-made torque reward."""
    n_agents: int = 30
    """Swarm size N."""
    physics: Literal["reference", "experiment"] = "reference"
    """Physics preset: the authors' model, or the lab-calibrated one."""
    episode_length: int = 370
    """Actions per training episode."""
    credit_scale: float = 10.0
    """Counterfactual credit prefactor (the authors' CR_prefact)."""
    credit_substeps: int | None = None
    """Substeps of the counterfactual re-simulation model; None = the exact physics. 50 agree
    closely with the exact credits at a fraction of the cost (figures: README, benchmarks/credit.py)."""
    run_dir: Path | None = None
    """Run directory; None = runs/<task>/<reward>-<algorithm>-n<N>-seed<seed>."""
    resume: bool = False
    """Continue the run in run_dir from its checkpoint (counters, optimisers, RNG)."""
    final_eval_episodes: int = 10
    """Evaluation after training: episodes, written to eval.json / eval.csv."""
    final_eval_steps: int = 1000
    """Evaluation after training: maximum actions per episode."""
    final_eval_envs: int = 5
    """Evaluation after training: envs simulated together."""
    train: Annotated[TrainConfig, tyro.conf.OmitArgPrefixes] = field(default_factory=TrainConfig)
    """Training loop, PPO, networks, collection, logging (flags without a prefix)."""

    def __post_init__(self) -> None:
        check_at_least_one(self, ("n_agents", "episode_length", "final_eval_episodes",
                                  "final_eval_steps", "final_eval_envs"))
        _check(self.reward in ("counterfactual", "team", "torque"),
               "reward must be 'counterfactual', 'team' or 'torque'", self.reward)
        _check(self.credit_substeps is None or self.credit_substeps >= 1,
               "credit_substeps must be None or >= 1", self.credit_substeps)

    def env_options(self) -> dict:
        """The env options of the training env (``make_env(task, **options)``); task recipes
        add their own."""
        return {"n_agents": self.n_agents, "physics": self.physics, "max_steps": self.episode_length}


ROTATION_DEFAULT_TRAIN = TrainConfig(num_envs=4, steps_per_batch=15, total_steps=37_000,
                                     checkpoint_every=20, histogram_every=10, render_every=50,
                                     ppo=PPOConfig())
"""The training of ``recipes/rotation.py default`` (100 episodes of 370 actions in 4 envs, tuned
PPO), which the rotation studies train too."""

TRANSPORT_DEFAULT_TRAIN = TrainConfig(num_envs=4, steps_per_batch=15, total_steps=60_000,
                                      checkpoint_every=20, histogram_every=20, render_every=100,
                                      key_metric="success_rate", ppo=PPOConfig(gamma=0.995))
"""The training of ``recipes/transport.py default`` (60 000 actions over 4 envs: about 230
training episodes of up to 1000 actions, most ending on success; a longer horizon than
rotation's, gamma 0.995), which the transport studies train too."""

ROTATION_STUDY_TRAIN = dataclasses.replace(ROTATION_DEFAULT_TRAIN, render_every=0)
"""The rotation studies' training: the default rotation preset's, without rendered frames (the
studies write their own figures and videos)."""

QUICK_STUDY_TRAIN = TrainConfig(num_envs=2, steps_per_batch=10, total_steps=80, checkpoint_every=0,
                                histogram_every=0, ppo=PPOConfig())
"""The training of a study's ``quick`` preset: a few updates of a tiny swarm (a smoke test, not a
result)."""


@dataclass(frozen=True)
class StudyConfig:
    """What every study recipe has: its directory, the training of its runs and where they run.

    Study recipes subclass it (or one of the two below) with their own fields; ``_COUNTS`` names
    the fields that must be >= 1 and ``_RULES`` holds ``(field, test, what it must be)`` triples
    for the other checks, all made in ``__post_init__`` (a ValueError naming the field).
    """

    study_dir: Path = Path("runs/studies")
    """Study directory (run directories, CSV, PNG and tb/ inside)."""
    train: Annotated[TrainConfig, tyro.conf.OmitArgPrefixes] = field(default_factory=TrainConfig)
    """Training of the study's runs (counterfactual credit unless the study varies the reward;
    flags without a prefix)."""
    sweep: Annotated[SweepConfig, tyro.conf.OmitArgPrefixes] = field(default_factory=SweepConfig)
    """Where the trainings run: local worker processes or Ray (flags without a prefix)."""

    _COUNTS: ClassVar[tuple[str, ...]] = ()
    _RULES: ClassVar[tuple[tuple[str, Callable[[Any], bool], str], ...]] = ()
    _QUICK: ClassVar[Mapping[str, object]] = {}

    def __post_init__(self) -> None:
        for name, test, must_be in self._RULES:
            _check(test(getattr(self, name)), f"{name} must be {must_be}", getattr(self, name))
        check_at_least_one(self, self._COUNTS)

    @classmethod
    def quick(cls, name: str, **fields):
        """The study's ``quick`` preset (a smoke test in seconds, not a result): the class's small
        evaluation settings and a tiny policy trained for a few updates (``QUICK_STUDY_TRAIN``),
        written to runs/studies/<name>-quick; ``fields`` override any of them."""
        return cls(**{"study_dir": Path(f"runs/studies/{name}-quick"), "train": QUICK_STUDY_TRAIN,
                      **cls._QUICK, **fields})


@dataclass(frozen=True)
class PolicyStudyConfig(StudyConfig):
    """A study of one trained policy, evaluated under conditions of the study's choosing: the
    policy is given as a run directory, or trained first (resumed if its directory exists)."""

    run: Path | None = None
    """Run directory of a trained policy of the study's task; None = train one at
    train_n_agents into <study dir>/policy (resumed if it exists)."""
    episodes: int = 10
    """Evaluation episodes per point of the study (the paper: 10)."""
    max_steps: int = 1000
    """Actions per evaluation episode (the paper: 1000)."""
    eval_envs: int = 5
    """Envs simulated together in evaluation."""
    eval_seed: int = 0
    """Seed of the evaluation envs and of the policy's action sampling."""
    train_n_agents: int = 30
    """Swarm size of the policy trained when no run is given."""
    train_episode_length: int = 370
    """Actions per training episode of that policy."""

    _COUNTS: ClassVar[tuple[str, ...]] = ("episodes", "max_steps", "eval_envs", "train_n_agents",
                                          "train_episode_length")
    _QUICK: ClassVar[Mapping[str, object]] = {"episodes": 2, "max_steps": 30, "eval_envs": 2,
                                              "train_episode_length": 20}


@dataclass(frozen=True)
class TrainingStudyConfig(StudyConfig):
    """A study of several trainings (seeds, and what the study varies), each evaluated after
    training."""

    seeds: tuple[int, ...] = (0, 1, 2)
    """Training seeds (the same for every variant; --seed of the training is replaced by these)."""
    n_agents: int = 30
    """Swarm size N."""
    final_eval_episodes: int = 10
    """Evaluation after training: episodes (the paper: 10)."""
    final_eval_steps: int = 1000
    """Evaluation after training: actions per episode (transport: the success bound)."""
    final_eval_envs: int = 5
    """Envs simulated together in evaluation."""

    _COUNTS: ClassVar[tuple[str, ...]] = ("n_agents", "final_eval_episodes", "final_eval_steps",
                                          "final_eval_envs")
    _RULES = (("seeds", bool, "non-empty"),)
    _QUICK: ClassVar[Mapping[str, object]] = {"seeds": (0,), "final_eval_episodes": 2,
                                              "final_eval_envs": 2}


def recipe_main(presets: Mapping, prog: str, run: Callable) -> Callable:
    """A recipe's ``main(args=None, *, exit_on_error=False)``: ``recipe_cli`` bound to the
    recipe's presets, program name and run function (``exit_on_error`` for ``__main__``)."""

    def main(args: list[str] | None = None, *, exit_on_error: bool = False):
        return recipe_cli(presets, prog, run, args, exit_on_error=exit_on_error)

    main.__doc__ = (f"Parse the command line of {prog} (a preset name, then overrides), then run "
                    "it; returns what the run returns.")
    return main


def recipe_cli(presets: Mapping, prog: str, run: Callable, args: list[str] | None = None, *,
               exit_on_error: bool = False):
    """A recipe's command line: parse ``args`` (a preset name of ``presets``, then overrides)
    before anything heavy is imported, then return ``run(config)``. With ``exit_on_error`` (the
    script's ``__main__``), a non-finite loss, a bad checkpoint or an occupied run directory
    ends the process with a one-line message instead of a traceback."""
    config = tyro.extras.overridable_config_cli(presets, args=args, prog=prog)
    if not exit_on_error:
        return run(config)
    from swarm_rl.checkpoint import CheckpointError
    from swarm_rl.training import NonFiniteError

    try:
        return run(config)
    except (NonFiniteError, CheckpointError, FileExistsError) as e:
        sys.exit(f"error: {e}")
