"""Task definitions: one class per task (configs, start states, scoring, defaults), by name.

Sits between the physics engine and the TorchRL env (``swarm_rl.envs.env``): everything here is
plain numpy, so the env, the re-simulation model (``swarm_rl.envs.model``) and the rig backend
score a step with the same task classes (MODEL.md §1.4, §4.1, §4.5, §5, §8).
W = worlds, N = robots, R = rods, M = rod beads, K = obstacle points.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from collections.abc import Mapping
from typing import ClassVar, Literal, get_args

import numpy as np

from swarm_rl.angles import wrap_angle  # re-exported: the tasks' angle convention

__all__ = [
    "TASKS", "ObstacleLayout", "SuccessCriterion", "RotationConfig", "TransportConfig",
    "MultiRodConfig", "TaskConfig", "StartState", "Task", "RotationTask", "TransportTask",
    "MultiRodTask", "task_class", "make_task",
    "wrap_angle", "segment_points", "rotation_performance", "signed_rotation",
    "target_distance", "transport_performance", "task_performance", "transport_success", "multi_rod_performance",
    "start_grid", "obstacle_layout", "team_slices",
]

ObstacleLayout = Literal["random", "wall", "wall_close", "target_inside_tube", "target_across_tube"]
SuccessCriterion = Literal["mean", "every"]
GroupMap = Literal["all", "teams"]

SUCCESS_DIST_UM = {"mean": 8.0, "every": 6.0}
"""Default success thresholds: the paper's mean < 8 um, the authors' code's every segment < 6 um."""


# ---------------------------------------------------------------------------------- configs
@dataclass(frozen=True)
class _SwarmConfig:
    """Settings shared by every task. Frozen; validated when built."""

    n_agents: int
    """Number of robots N (1 to 1000); the observation size does not depend on it."""
    max_steps: int = 370
    """Episode length in actions: the env truncates after this many steps."""
    cones: int = 5
    """Vision cones per perceived species (MODEL.md §3.1)."""
    cone_angle_rad: float = math.pi
    """Total angle C spanned by the cones, centred on the heading, rad."""
    obstacles: ObstacleLayout | None = None
    """Obstacle configuration of MODEL.md §1.4, or None for none."""
    obstacle_vision: bool = True
    """Robots perceive obstacles through an extra block of cones (the paper's Fig. S14 setup;
    the authors' shipped configs had it off). Only used when ``obstacles`` is set."""
    reward_scale: float = 100.0
    """Team reward prefactor ``r_rew_fact``: every robot gets ``reward_scale * P`` (MODEL.md §4.3)."""
    noise: bool = True
    """Run the physics with thermal and speed noise (False: deterministic steps)."""
    arena: bool = False
    """Lab arena: a field of view centred on the origin; robots at its edge are overridden,
    turned towards the centre and driven inward (paper Methods; off in the reference model)."""
    arena_size_um: tuple[float, float] = (600.0, 700.0)
    """Arena width (x) and height (y), um."""
    arena_margin_um: float = 10.0
    """Robots closer than this to the arena edge (or outside it) are overridden, um."""
    arena_heading_tol_rad: float = math.pi / 4
    """Overridden robots drive forward once their heading is within this of the inward
    direction, and turn towards it otherwise, rad."""

    def __post_init__(self) -> None:
        _check_int(self, "n_agents", 1, 1000)
        _check_int(self, "max_steps", 1)
        _check_int(self, "cones", 1)
        _check_float(self, "cone_angle_rad", 0.0, 2.0 * math.pi + 1e-3, open_low=True)
        _check_literal(self, "obstacles", ObstacleLayout, optional=True)
        for name in ("obstacle_vision", "noise", "arena"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"{type(self).__name__}.{name} must be a bool, got {getattr(self, name)!r}")
        _check_float(self, "reward_scale", -math.inf, math.inf)
        size = self.arena_size_um
        if (not isinstance(size, (tuple, list)) or len(size) != 2
                or not all(isinstance(v, (int, float)) and v > 0 for v in size)):
            raise ValueError(f"arena_size_um must be two positive numbers (width, height), got {size!r}")
        object.__setattr__(self, "arena_size_um", (float(size[0]), float(size[1])))
        _check_float(self, "arena_margin_um", 0.0, min(size) / 2.0)
        _check_float(self, "arena_heading_tol_rad", 0.0, math.pi, open_low=True)

    @classmethod
    def option_names(cls) -> list[str]:
        """The names ``make_env`` accepts as options for this task (all fields but n_agents)."""
        return [f.name for f in dataclasses.fields(cls) if f.name != "n_agents"]


@dataclass(frozen=True)
class RotationConfig(_SwarmConfig):
    """Rotate the rod (MODEL.md §4.1 mode 3): 5 cones over 180 deg, robots + rod blocks."""

    max_steps: int = 370
    """Episode length in actions (the paper's training episodes: 370)."""


@dataclass(frozen=True)
class TransportConfig(_SwarmConfig):
    """Bring the rod onto a target segment (mode 7): 10 cones over 360 deg, robots + rod +
    target blocks; terminates on success."""

    max_steps: int = 3000
    """Maximum episode length in actions (the paper's evaluation bound of 3000)."""
    cones: int = 10
    cone_angle_rad: float = 6.2832
    """The authors' 6.2832 (slightly over 2 pi), as in MODEL.md §3.1."""
    target_distance_um: float = 50.0
    """Distance of the target centre from the rod's start centre, um (``trans_dist``)."""
    success: SuccessCriterion = "mean"
    """``"mean"``: mean segment distance below ``success_dist_um`` (the paper's text, default);
    ``"every"``: every segment below it (the authors' code, MODEL.md §4.5)."""
    success_dist_um: float | None = None
    """Success threshold, um; None: 8 for ``"mean"``, 6 for ``"every"``."""

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_float(self, "target_distance_um", 0.0, math.inf)
        _check_literal(self, "success", SuccessCriterion)
        if self.success_dist_um is None:
            object.__setattr__(self, "success_dist_um", SUCCESS_DIST_UM[self.success])
        _check_float(self, "success_dist_um", 0.0, math.inf, open_low=True)


@dataclass(frozen=True)
class MultiRodConfig(_SwarmConfig):
    """Rotate R rods at once, each in its own commanded sense, one team of robots per rod
    (the paper's Fig. 7). Each robot's rod block sees only its team's rod."""

    n_rods: int = 3
    """Number of rods R (one team each)."""
    teams: tuple[int, ...] | None = None
    """Team sizes (one per rod, summing to n_agents); None: as equal as possible."""
    senses: tuple[int, ...] | None = None
    """Commanded rotation sense per rod, +1 (CCW) or -1 (CW); None: drawn per episode."""
    sense_in_obs: bool = True
    """Append the robot's team sense (+1/-1) to its observation, so one policy can serve both
    senses (without it the sense is not observable)."""
    rod_spacing_um: float | None = None
    """Distance between neighbouring rod centres (rods on the x axis), um; None: 200 or wider
    if the team grids need it."""
    group_map: GroupMap = "all"
    """``"all"``: one ``"agents"`` group with a ``team`` id; ``"teams"``: one TorchRL agent
    group per team, named ``team0``, ``team1``, ..."""

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_int(self, "n_rods", 1, 64)
        if self.obstacles is not None:
            raise ValueError("multi_rod does not support obstacles (got obstacles="
                             f"{self.obstacles!r}); use obstacles=None")
        if self.n_agents < self.n_rods:
            raise ValueError(f"multi_rod needs at least one robot per rod: n_agents={self.n_agents} "
                             f"< n_rods={self.n_rods}")
        if self.teams is None:
            base, extra = divmod(self.n_agents, self.n_rods)
            object.__setattr__(self, "teams", tuple(base + (r < extra) for r in range(self.n_rods)))
        teams = tuple(self.teams)
        if (len(teams) != self.n_rods or sum(teams) != self.n_agents
                or not all(isinstance(t, (int, np.integer)) and t >= 1 for t in teams)):
            raise ValueError(f"teams must be {self.n_rods} positive ints summing to n_agents="
                             f"{self.n_agents}, got {self.teams!r}")
        object.__setattr__(self, "teams", tuple(int(t) for t in teams))
        if self.senses is not None:
            senses = tuple(self.senses)
            if len(senses) != self.n_rods or not all(s in (1, -1) for s in senses):
                raise ValueError(f"senses must be {self.n_rods} values of +1 or -1, got {self.senses!r}")
            object.__setattr__(self, "senses", tuple(int(s) for s in senses))
        if not isinstance(self.sense_in_obs, bool):
            raise TypeError(f"sense_in_obs must be a bool, got {self.sense_in_obs!r}")
        if self.rod_spacing_um is not None:
            _check_float(self, "rod_spacing_um", 0.0, math.inf, open_low=True)
        _check_literal(self, "group_map", GroupMap)


TaskConfig = RotationConfig | TransportConfig | MultiRodConfig


def _check_int(cfg, name: str, low: int, high: int | None = None) -> None:
    value = getattr(cfg, name)
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool):
        raise TypeError(f"{type(cfg).__name__}.{name} must be an int, got {value!r}")
    if value < low or (high is not None and value > high):
        bound = f"in [{low}, {high}]" if high is not None else f">= {low}"
        raise ValueError(f"{type(cfg).__name__}.{name} must be {bound}, got {value!r}")
    object.__setattr__(cfg, name, int(value))


def _check_float(cfg, name: str, low: float, high: float, open_low: bool = False) -> None:
    value = getattr(cfg, name)
    if not isinstance(value, (int, float, np.floating)) or isinstance(value, bool) or math.isnan(value):
        raise TypeError(f"{type(cfg).__name__}.{name} must be a number, got {value!r}")
    if value < low or value > high or (open_low and value == low):
        raise ValueError(f"{type(cfg).__name__}.{name} must be in {'(' if open_low else '['}{low}, "
                         f"{high}], got {value!r}")
    object.__setattr__(cfg, name, float(value))


def _check_literal(cfg, name: str, literal, optional: bool = False) -> None:
    value = getattr(cfg, name)
    valid = get_args(literal)
    if value is None and optional:
        return
    if value not in valid:
        raise ValueError(f"{type(cfg).__name__}.{name} must be one of {list(valid)}"
                         f"{' or None' if optional else ''}, got {value!r}")


# ---------------------------------------------------------------------------------- geometry
def segment_points(poses, rod_length_um: float, n_beads: int) -> np.ndarray:
    """Points of rigid segments (rods or targets): (..., 3) poses (X, Y, phi) -> (..., M, 2).

    Point j is at R + (j - (M-1)/2) d e(phi), d = L/(M-1) (MODEL.md §1.2).
    """
    poses = np.asarray(poses, dtype=np.float64)
    offsets = (np.arange(n_beads) - (n_beads - 1) / 2.0) * (rod_length_um / (n_beads - 1))
    axis = np.stack([np.cos(poses[..., 2]), np.sin(poses[..., 2])], axis=-1)  # (..., 2)
    return poses[..., None, :2] + offsets[:, None] * axis[..., None, :]


# ---------------------------------------------------------------------------------- scoring
def signed_rotation(rods_before, rods_after) -> np.ndarray:
    """Signed, wrapped rod rotation of one step, rad: (W, R, 3) x2 -> (W, R), CCW positive."""
    return wrap_angle(np.asarray(rods_after)[..., 2] - np.asarray(rods_before)[..., 2])


def rotation_performance(rods_before, rods_after) -> np.ndarray:
    """Rotation performance |wrap(phi_new - phi_old)|, rad per action (MODEL.md §4.1 mode 3)."""
    return np.abs(signed_rotation(rods_before, rods_after))


def multi_rod_performance(rods_before, rods_after, sense) -> np.ndarray:
    """Per-rod signed rotation times its commanded sense (+1 CCW, -1 CW): -> (W, R), rad."""
    return signed_rotation(rods_before, rods_after) * np.asarray(sense, dtype=np.float64)


def _segment_errors(rods, target, rod_length_um: float, n_beads: int) -> np.ndarray:
    """|t_k - b_k| for the better of the two bead numberings: (W, R, 3), (W, 3) -> (W, R, M)."""
    beads = segment_points(rods, rod_length_um, n_beads)  # (W, R, M, 2)
    points = segment_points(target, rod_length_um, n_beads)[:, None]  # (W, 1, M, 2)
    direct = np.linalg.norm(points - beads, axis=-1)  # (W, R, M)
    flipped = np.linalg.norm(points[..., ::-1, :] - beads, axis=-1)
    use_flipped = flipped.sum(-1, keepdims=True) < direct.sum(-1, keepdims=True)
    return np.where(use_flipped, flipped, direct)


def target_distance(rods, target, rod_length_um: float = 96.0, n_beads: int = 60) -> np.ndarray:
    """V = min over both numberings of the mean |t_k - b_k|, um: (W, R, 3), (W, 3) -> (W, R)."""
    return _segment_errors(rods, target, rod_length_um, n_beads).mean(-1)


def transport_performance(rods_before, rods_after, target, rod_length_um: float = 96.0,
                          n_beads: int = 60) -> np.ndarray:
    """Transport performance V(before) - V(after), um (positive when approaching): -> (W, R)."""
    return (target_distance(rods_before, target, rod_length_um, n_beads)
            - target_distance(rods_after, target, rod_length_um, n_beads))


def transport_success(rods, target, criterion: SuccessCriterion = "mean",
                      dist_um: float | None = None, rod_length_um: float = 96.0,
                      n_beads: int = 60) -> np.ndarray:
    """Target reached (MODEL.md §4.5): (W, 1, 3), (W, 3) -> (W,) bool.

    The numbering with the smaller summed distance is used; ``"mean"``: its mean distance is
    below ``dist_um`` (default 8); ``"every"``: every segment distance is (default 6).
    """
    if criterion not in SUCCESS_DIST_UM:
        raise ValueError(f"criterion must be one of {list(SUCCESS_DIST_UM)}, got {criterion!r}")
    dist_um = SUCCESS_DIST_UM[criterion] if dist_um is None else dist_um
    errors = _segment_errors(rods, target, rod_length_um, n_beads)[:, 0]  # (W, M): rod 0
    if criterion == "mean":
        return errors.mean(-1) < dist_um
    return (errors < dist_um).all(-1)


def task_performance(task: str, rods_before, rods_after, *, target=None, sense=None,
                     rod_length_um: float = 96.0, n_beads: int = 60) -> np.ndarray:
    """Performance of one step per rod for the task named ``task`` (MODEL.md §4.1): (W, R, 3) x2
    -> (W, R); see :meth:`Task.step_performance` of its class (transport needs target (W, 3),
    multi_rod sense (W, R))."""
    return task_class(task).step_performance(rods_before, rods_after, target=target, sense=sense,
                                             rod_length_um=rod_length_um, n_beads=n_beads)


# ---------------------------------------------------------------------------------- start states
def grid_sites(n: int) -> np.ndarray:
    """The start grid of MODEL.md §5 for n robots: (S, 2) sites, um, S > n always.

    sN = int(sqrt(n)) + 1; sites ((i + 0.5) 10, 10 j), i in [-sN//2 - 2, sN//2],
    j in [-sN//2 - 1, sN//2] (floor division), then x <= 0 shifted by -10 and x > 0 by +10.
    The grid always holds n: (sN + 3)(sN + 2) > sN^2 > n, so it grows with n.
    """
    s = int(math.isqrt(n)) + 1
    cols = np.arange(-s // 2 - 2, s // 2 + 1, dtype=np.float64)
    rows = np.arange(-s // 2 - 1, s // 2 + 1, dtype=np.float64)
    x, y = np.meshgrid((cols + 0.5) * 10.0, rows * 10.0, indexing="ij")
    sites = np.stack([x.ravel(), y.ravel()], axis=-1)
    sites[:, 0] += np.where(sites[:, 0] <= 0.0, -10.0, 10.0)
    return sites


def start_grid(n: int, rng: np.random.Generator) -> np.ndarray:
    """n robots on n distinct grid sites drawn without replacement, headings uniform in
    [0, 2 pi): -> (n, 3) (x_um, y_um, theta_rad)."""
    sites = grid_sites(n)
    chosen = rng.choice(len(sites), size=n, replace=False)
    robots = np.empty((n, 3))
    robots[:, :2] = sites[chosen]
    robots[:, 2] = rng.random(n) * 2.0 * np.pi
    return robots


def _tube(rod_length_um: float, n_beads: int) -> np.ndarray:
    """The authors' tube (``make_tube``): a horizontal channel |y| < 20 between x = -25 and 25,
    closed above and below by vertical walls at x = +-25 (half-rod bead walls): (K, 2)."""
    half = segment_points(np.array([0.0, 0.0, np.pi / 2]), rod_length_um, n_beads)[n_beads // 2:]
    wall = half[:, 0] + 1j * half[:, 1]  # upper half of the start rod, vertical
    wall_hor = wall * np.exp(-0.5j * np.pi)
    inside = np.concatenate([wall_hor - 25 + 20j, wall_hor - 25 - 20j])
    left_up = np.concatenate([wall - 25 + 20j, wall - 25 + 70j])
    right_down = left_up * np.exp(1j * np.pi)
    right_up = left_up + 50
    left_down = right_up * np.exp(1j * np.pi)
    points = np.concatenate([inside, left_up, left_down, right_up, right_down])
    return np.stack([points.real, points.imag], axis=-1)


def obstacle_layout(name: ObstacleLayout, rod_length_um: float = 96.0, n_beads: int = 60):
    """An obstacle configuration of MODEL.md §1.4 -> (points (K, 2) um, robot_shift_x_um,
    rod_shift_x_um, target (3,) or None).

    The target (centre and axis angle) is the tubes' own (horizontal at the origin, or at
    x = 70 "across"); None for the other layouts, where the authors put it horizontal at
    (target distance, 0) (``transp_obstacles``).
    """
    rod = np.array([0.0, 0.0, np.pi / 2])
    wall = segment_points(rod, rod_length_um, n_beads)
    obstacle_target = None
    if name == "random":
        points = np.array([[40, 20], [30, -40], [90, -25], [55, 75], [-40, 30], [-30, -80],
                           [50, -70]], dtype=np.float64)
        return points, 0.0, 0.0, obstacle_target
    if name == "wall":
        return wall - [52.0, 0.0], -100.0, 0.0, obstacle_target
    if name == "wall_close":
        return wall - [40.0, 0.0], -100.0, 0.0, obstacle_target
    if name == "target_inside_tube":
        return _tube(rod_length_um, n_beads), -92.0, -40.0, np.array([0.0, 0.0, 0.0])
    if name == "target_across_tube":
        return _tube(rod_length_um, n_beads), -92.0, -40.0, np.array([70.0, 0.0, 0.0])
    raise ValueError(f"obstacles must be one of {list(get_args(ObstacleLayout))} or None, got {name!r}")


def team_slices(teams: tuple[int, ...]) -> list[slice]:
    """Robot index ranges of the teams (robots are ordered team by team)."""
    bounds = np.concatenate([[0], np.cumsum(teams)])
    return [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]


@dataclass
class StartState:
    """One world's start: robots (N, 3), rods (R, 3), target (3,) or None, obstacles (K, 2) or
    None, sense (R,) or None."""

    robots: np.ndarray
    rods: np.ndarray
    target: np.ndarray | None = None
    obstacles: np.ndarray | None = None
    sense: np.ndarray | None = None


# ---------------------------------------------------------------------------------- tasks
TASKS: dict[str, type[Task]] = {}
"""The task classes by name, in registration order (a subclass of :class:`Task` that sets
``name`` registers itself)."""


class Task:
    """One task (VMAS scenario style): its config, start states, scoring and defaults.

    A subclass sets the class attributes below and implements :meth:`start` and
    :meth:`step_performance` (and :meth:`step_success` if it ``terminates``); setting ``name``
    registers it in :data:`TASKS`. The env, the credit model and the rig backend score a step
    with the same methods: plain numpy on (W, ...) arrays, W worlds.

    Instance attributes: ``config``, ``rod_length_um``, ``n_beads``, ``n_rods`` (R), ``teams``
    (team sizes; one team for single-rod tasks), ``team`` ((N,) int64 team = rod of each robot),
    ``n_obstacles`` (K, 0 without obstacles).
    """

    name: ClassVar[str]
    """Registry name, the first argument of ``make_env``."""
    config_class: ClassVar[type[_SwarmConfig]]
    """The task's frozen config class (its fields are the env options)."""
    physics_defaults: ClassVar[Mapping[str, float]] = {}
    """PhysicsParams fields this task sets unless the caller overrides them (MODEL.md §8)."""
    training_defaults_by_reward: ClassVar[Mapping[str, Mapping[str, float]]] = {}
    """The authors' ``gamma`` and ``lr_critic`` per reward scheme (MODEL.md §6.4), for
    ``PPOConfig.resolve``."""
    scoring_options: ClassVar[tuple[str, ...]] = ()
    """Config fields that :meth:`step_success` takes as options."""
    has_target: ClassVar[bool] = False
    """A target segment is part of the state (``("state", "target")``)."""
    has_sense: ClassVar[bool] = False
    """A commanded rotation sense per rod is part of the state (``("state", "sense")``)."""
    terminates: ClassVar[bool] = False
    """Episodes end on success (:meth:`success`)."""

    def __init_subclass__(cls, **kwargs) -> None:
        super().__init_subclass__(**kwargs)
        if "name" in cls.__dict__:
            if cls.name in TASKS:
                raise ValueError(f"task name {cls.name!r} is taken by {TASKS[cls.name].__name__}")
            TASKS[cls.name] = cls

    def __init__(self, config: _SwarmConfig, rod_length_um: float = 96.0, n_beads: int = 60):
        if not isinstance(config, self.config_class):
            raise TypeError(f"task {self.name!r} needs a {self.config_class.__name__}, got "
                            f"{type(config).__name__}")
        self.config = config
        self.rod_length_um = float(rod_length_um)
        self.n_beads = int(n_beads)
        self.teams = self._team_sizes()
        self.n_rods = len(self.teams)
        self.team = np.repeat(np.arange(len(self.teams)), self.teams).astype(np.int64)
        self._layout = (obstacle_layout(config.obstacles, rod_length_um, n_beads)
                        if config.obstacles is not None else None)
        self.n_obstacles = 0 if self._layout is None else len(self._layout[0])

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.config})"

    def _team_sizes(self) -> tuple[int, ...]:
        """Robots per rod (one team per rod): all robots at the one rod by default."""
        return (self.config.n_agents,)

    # ------------------------------------------------------------------ defaults
    @classmethod
    def training_defaults(cls, reward: str) -> dict[str, float]:
        """``{"gamma": ..., "lr_critic": ...}`` of the authors' configs for this task and
        ``reward`` (MODEL.md §6.4), for ``PPOConfig.resolve``."""
        if reward not in cls.training_defaults_by_reward:
            raise ValueError(f"task {cls.name!r} has no training defaults for reward {reward!r}; "
                             f"known: {sorted(cls.training_defaults_by_reward)}")
        return dict(cls.training_defaults_by_reward[reward])

    def agent_groups(self) -> list[tuple[str, slice]]:
        """The TorchRL agent groups: (name, robot index range), in robot order."""
        return [("agents", slice(0, self.config.n_agents))]

    # ------------------------------------------------------------------ scoring
    @classmethod
    def step_performance(cls, rods_before, rods_after, *, target=None, sense=None,
                         rod_length_um: float = 96.0, n_beads: int = 60) -> np.ndarray:
        """Performance of one step per rod (MODEL.md §4.1): rods (W, R, 3) before and after,
        target (W, 3), sense (W, R) where the task has them -> (W, R) float64."""
        raise NotImplementedError

    @classmethod
    def step_success(cls, rods, *, target, rod_length_um: float = 96.0, n_beads: int = 60,
                     **options) -> np.ndarray:
        """Whether the task is done on the post-step rods (W, R, 3): (W,) bool; ``options`` are
        the :attr:`scoring_options`. Only for tasks that terminate."""
        raise ValueError(f"task {cls.name!r} has no success criterion (it does not terminate)")

    def performance(self, rods_before, rods_after, *, target=None, sense=None) -> np.ndarray:
        """:meth:`step_performance` with this task's rod geometry: -> (W, R) float64."""
        return self.step_performance(rods_before, rods_after, target=target, sense=sense,
                                     rod_length_um=self.rod_length_um, n_beads=self.n_beads)

    def success(self, rods, *, target) -> np.ndarray:
        """:meth:`step_success` with this task's config and rod geometry: -> (W,) bool."""
        options = {name: getattr(self.config, name) for name in self.scoring_options}
        return self.step_success(rods, target=target, rod_length_um=self.rod_length_um,
                                 n_beads=self.n_beads, **options)

    # ------------------------------------------------------------------ start configurations
    def start(self, rng: np.random.Generator) -> StartState:
        """A seeded start configuration (MODEL.md §5, §1.4)."""
        raise NotImplementedError


class _SingleRodTask(Task):
    """One vertical rod at the origin, robots on the start grid around it, optional obstacles."""

    def start(self, rng: np.random.Generator) -> StartState:
        """Robots on the start grid around the vertical rod (MODEL.md §5), shifted with the
        obstacle layout (§1.4); the target, if any, from :meth:`_target`."""
        robots = start_grid(self.config.n_agents, rng)
        rods = np.array([[0.0, 0.0, np.pi / 2]])
        target = self._target(rng)
        obstacles = None
        if self._layout is not None:
            points, robot_shift, rod_shift, layout_target = self._layout
            obstacles = points.copy()
            robots[:, 0] += robot_shift
            rods[:, 0] += rod_shift
            if self.has_target:
                target = (np.array([self.config.target_distance_um, 0.0, 0.0])
                          if layout_target is None else layout_target.copy())
        return StartState(robots, rods, target, obstacles)

    def _target(self, rng: np.random.Generator) -> np.ndarray | None:
        return None


class RotationTask(_SingleRodTask):
    """Rotate the rod (MODEL.md §4.1 mode 3): performance |wrap(dphi)| per action."""

    name = "rotation"
    config_class = RotationConfig
    physics_defaults = {"fr_rod": 4.0}
    training_defaults_by_reward = {"counterfactual": {"gamma": 0.99, "lr_critic": 1e-3},
                                   "team": {"gamma": 0.999, "lr_critic": 1e-3},
                                   "torque": {"gamma": 0.999, "lr_critic": 0.1}}

    @classmethod
    def step_performance(cls, rods_before, rods_after, *, target=None, sense=None,
                         rod_length_um: float = 96.0, n_beads: int = 60) -> np.ndarray:
        return rotation_performance(rods_before, rods_after)


class TransportTask(_SingleRodTask):
    """Bring the rod onto a target segment (mode 7): performance V(before) - V(after); the
    episode ends on success (MODEL.md §4.5). The authors ran it with counterfactual credit only;
    the other rewards take the same training defaults."""

    name = "transport"
    config_class = TransportConfig
    physics_defaults = {"fr_rod": 3.0}
    training_defaults_by_reward = {r: {"gamma": 0.999, "lr_critic": 5e-6}
                                   for r in ("counterfactual", "team", "torque")}
    scoring_options = ("success", "success_dist_um")
    has_target = True
    terminates = True

    def _target(self, rng: np.random.Generator) -> np.ndarray:
        """The target ``target_distance_um`` from the rod centre in a random direction, at a
        random orientation (MODEL.md §5)."""
        beta, alpha = rng.uniform(-np.pi, np.pi, size=2)
        dist = self.config.target_distance_um
        return np.array([dist * np.cos(beta), dist * np.sin(beta), alpha])

    @classmethod
    def step_performance(cls, rods_before, rods_after, *, target=None, sense=None,
                         rod_length_um: float = 96.0, n_beads: int = 60) -> np.ndarray:
        if target is None:
            raise ValueError("transport performance needs target (W, 3)")
        return transport_performance(rods_before, rods_after, target, rod_length_um, n_beads)

    @classmethod
    def step_success(cls, rods, *, target, rod_length_um: float = 96.0, n_beads: int = 60,
                     success: SuccessCriterion = "mean", success_dist_um: float | None = None
                     ) -> np.ndarray:
        return transport_success(rods, target, success, success_dist_um, rod_length_um, n_beads)


class MultiRodTask(Task):
    """Rotate R rods at once, each in its commanded sense, one team per rod (the paper's Fig. 7):
    performance = signed rotation times the sense, per rod. The authors had no such runs; the
    training defaults are rotation's with counterfactual credit."""

    name = "multi_rod"
    config_class = MultiRodConfig
    physics_defaults = {"fr_rod": 4.0}
    training_defaults_by_reward = {r: {"gamma": 0.99, "lr_critic": 1e-3}
                                   for r in ("counterfactual", "team", "torque")}
    has_sense = True

    def __init__(self, config: MultiRodConfig, rod_length_um: float = 96.0, n_beads: int = 60):
        super().__init__(config, rod_length_um, n_beads)
        self.rod_spacing_um = self._rod_spacing()

    def _team_sizes(self) -> tuple[int, ...]:
        return self.config.teams

    def agent_groups(self) -> list[tuple[str, slice]]:
        """One ``"agents"`` group, or with ``group_map="teams"`` one group per team,
        ``"team0"``, ``"team1"``, ..."""
        if self.config.group_map != "teams":
            return super().agent_groups()
        return [(f"team{r}", sl) for r, sl in enumerate(team_slices(self.teams))]

    @classmethod
    def step_performance(cls, rods_before, rods_after, *, target=None, sense=None,
                         rod_length_um: float = 96.0, n_beads: int = 60) -> np.ndarray:
        if sense is None:
            raise ValueError("multi_rod performance needs sense (W, R)")
        return multi_rod_performance(rods_before, rods_after, sense)

    def start(self, rng: np.random.Generator) -> StartState:
        """Rods side by side on the x axis, each team on its start grid around its rod; the
        senses as configured or drawn per episode."""
        cfg = self.config
        centres = (np.arange(cfg.n_rods) - (cfg.n_rods - 1) / 2.0) * self.rod_spacing_um
        rods = np.stack([centres, np.zeros(cfg.n_rods), np.full(cfg.n_rods, np.pi / 2)], axis=-1)
        robots = np.concatenate([start_grid(n, rng) + [x, 0.0, 0.0]
                                 for n, x in zip(cfg.teams, centres)])
        if cfg.senses is None:
            sense = rng.choice(np.array([-1.0, 1.0]), size=cfg.n_rods)
        else:
            sense = np.asarray(cfg.senses, dtype=np.float64)
        return StartState(robots, rods, sense=sense)

    def _rod_spacing(self) -> float:
        """Rod spacing: wide enough that rods rotating in place never meet and that the team
        grids keep at least 30 um apart."""
        widths = [np.ptp(grid_sites(n)[:, 0]) for n in self.config.teams]
        needed = max(self.rod_length_um + 20.0, max(widths) + 30.0)
        spacing = self.config.rod_spacing_um
        if spacing is None:
            return max(200.0, needed)
        if spacing < needed:
            raise ValueError(f"rod_spacing_um={spacing} is too small for rods of {self.rod_length_um} "
                             f"um and teams {self.config.teams}: needs >= {needed:.1f}")
        return spacing


def task_class(name: str) -> type[Task]:
    """The registered :class:`Task` class called ``name`` (a ValueError lists the valid ones)."""
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; valid tasks: {list(TASKS)}")
    return TASKS[name]


def make_task(name: str, config: TaskConfig, rod_length_um: float = 96.0,
              n_beads: int = 60) -> Task:
    """The :class:`Task` for ``name`` ("rotation", "transport", "multi_rod") and its config."""
    return task_class(name)(config, rod_length_um, n_beads)
