"""Running one trained rotation policy on several rods at once, each in its commanded sense.

The decision logic of the multi-rod demo (the paper's Fig. 7): which robot belongs to which rod's
team (:class:`TeamAssigner`), when a team runs the mirrored policy (:class:`SenseController`),
and the deployment loop (:func:`run_demo`) over any :class:`DemoBackend` (simulator, emulator,
rig), with perception injected. Plain numpy and torch; N robots, R rods.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Protocol

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from swarm_rl import keys as K
from swarm_rl.mirror import MIRROR_KEY, MirroredPolicy

__all__ = ["TeamConfig", "TeamAssigner", "SenseConfig", "SenseController", "DemoState",
           "DemoBackend", "EnvBackend", "DemoRecorder", "RodLog", "RodSummary", "DemoResult", "MultiRodPilot",
           "run_demo", "rod_segment_distance", "rod_turn", "CSV_COLUMNS"]

CSV_COLUMNS = ("action", "time_s", "rod", "angle_rad", "commanded")
"""Columns of ``rods.csv``: one row per rod per action (action 0 = the start)."""


# ---------------------------------------------------------------------------------- geometry
def rod_segment_distance(robots, rods, rod_length_um: float) -> np.ndarray:
    """Distance of each robot centre to each rod's axis segment, um: (N, >=2), (R, 3) -> (N, R).

    The segment runs rod_length_um along the axis angle phi, centred on (X, Y).
    """
    xy = np.asarray(robots, dtype=np.float64)[:, None, :2]  # (N, 1, 2)
    rods = np.asarray(rods, dtype=np.float64)
    axis = np.stack([np.cos(rods[:, 2]), np.sin(rods[:, 2])], -1)  # (R, 2)
    rel = xy - rods[None, :, :2]  # (N, R, 2)
    t = np.clip((rel * axis).sum(-1), -rod_length_um / 2.0, rod_length_um / 2.0)  # (N, R)
    return np.linalg.norm(rel - t[..., None] * axis, axis=-1)


def rod_turn(rods_before, rods_after) -> np.ndarray:
    """Signed turn of each rod in one action, rad, CCW positive: (R, 3) x2 -> (R,).

    Wrapped into [-pi/2, pi/2): a rod is the same under phi -> phi + pi (a tracker reports its
    angle modulo pi), and one action turns it far less than pi/2. Summed over actions this is
    the cumulative, unwrapped angle.
    """
    d = np.asarray(rods_after, np.float64)[:, 2] - np.asarray(rods_before, np.float64)[:, 2]
    return np.remainder(d + math.pi / 2.0, math.pi) - math.pi / 2.0


# ---------------------------------------------------------------------------------- teams
@dataclass(frozen=True)
class TeamConfig:
    """How the swarm is split into one team per rod."""

    assign: Literal["nearest", "explicit"] = "nearest"
    """Start assignment: each robot to the rod whose axis segment is nearest, or ``explicit``."""
    explicit: tuple[int, ...] | None = None
    """With ``assign="explicit"``: the rod index of every robot, in the backend's robot order
    (the simulator places robots team by team)."""
    recheck_every: int = 1
    """Re-check membership every this many actions (0 = never): a robot that has wandered to
    another rod joins that rod's team."""
    switch_margin_um: float = 10.0
    """A robot changes team only when another rod's segment is nearer than its own team's rod
    by more than this, um (hysteresis: a robot midway between two rods does not flip-flop)."""

    def __post_init__(self) -> None:
        if self.assign not in ("nearest", "explicit"):
            raise ValueError(f"TeamConfig.assign must be 'nearest' or 'explicit', got {self.assign!r}")
        if self.assign == "explicit" and self.explicit is None:
            raise ValueError("TeamConfig.assign='explicit' needs explicit (a rod index per robot)")
        if self.assign == "nearest" and self.explicit is not None:
            raise ValueError("TeamConfig.explicit is given but assign='nearest'; set assign='explicit'")
        if self.explicit is not None:
            values = tuple(self.explicit)
            if not values or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool)
                                     and v >= 0 for v in values):
                raise ValueError(f"TeamConfig.explicit must be non-negative rod indices, got {self.explicit!r}")
            object.__setattr__(self, "explicit", tuple(int(v) for v in values))
        if isinstance(self.recheck_every, bool) or not isinstance(self.recheck_every, int) or self.recheck_every < 0:
            raise ValueError(f"TeamConfig.recheck_every must be an int >= 0, got {self.recheck_every!r}")
        if not (isinstance(self.switch_margin_um, (int, float)) and math.isfinite(self.switch_margin_um)
                and self.switch_margin_um >= 0):
            raise ValueError(f"TeamConfig.switch_margin_um must be a finite number >= 0, "
                             f"got {self.switch_margin_um!r}")


class TeamAssigner:
    """Team (rod index) of every robot, assigned at the start and re-checked during the run."""

    def __init__(self, config: TeamConfig, rod_length_um: float) -> None:
        if not isinstance(config, TeamConfig):
            raise TypeError(f"config must be a TeamConfig, got {type(config).__name__}")
        self.config = config
        self.rod_length_um = float(rod_length_um)
        self.team: np.ndarray | None = None

    def start(self, robots, rods) -> np.ndarray:
        """Assign every robot: robots (N, 3), rods (R, 3) -> team (N,) int64."""
        n, r = len(robots), len(rods)
        if self.config.assign == "explicit":
            team = np.asarray(self.config.explicit, dtype=np.int64)
            if team.shape != (n,):
                raise ValueError(f"TeamConfig.explicit has {team.size} entries but the backend has {n} robots")
            if team.max() >= r:
                raise ValueError(f"TeamConfig.explicit names rod {int(team.max())}, but there are "
                                 f"only {r} rods (0..{r - 1})")
        else:
            team = rod_segment_distance(robots, rods, self.rod_length_um).argmin(-1).astype(np.int64)
        self.team = team
        return team.copy()

    def update(self, robots, rods, present, action: int) -> tuple[np.ndarray, np.ndarray]:
        """Re-check membership before ``action`` (1-based count of actions taken so far) ->
        (team (N,) int64, moved (N,) bool). Absent robots keep their team."""
        if self.team is None:
            raise RuntimeError("TeamAssigner.update called before start()")
        every = self.config.recheck_every
        moved = np.zeros(len(self.team), dtype=bool)
        if every and action % every == 0:
            dist = rod_segment_distance(robots, rods, self.rod_length_um)  # (N, R)
            nearest = dist.argmin(-1)
            own = dist[np.arange(len(dist)), self.team]
            closer = dist[np.arange(len(dist)), nearest] < own - self.config.switch_margin_um
            moved = closer & np.asarray(present, dtype=bool) & (nearest != self.team)
            self.team = np.where(moved, nearest, self.team)
        return self.team.copy(), moved


# ---------------------------------------------------------------------------------- senses
@dataclass(frozen=True)
class SenseConfig:
    """When a team switches between the policy and its mirror image.

    A policy trained on |omega| turns a rod in whichever sense the swarm happens to pick (in
    practice a trained policy has a preferred sense; its mirror image has the other). Each team
    starts with the policy (mirrored when ``prior`` says the policy turns rods against the
    team's commanded sense) and commits to it. After every action the rod's signed turn over the
    last ``window`` actions is compared with the commanded sense s: if s * turn < -threshold,
    the team's policy is turning the rod the wrong way, and the team switches to the other
    image (policy <-> mirror). After a switch the next ``settle`` actions are not counted (the
    swarm needs a few actions to rearrange before the rod answers; meanwhile it keeps turning
    the old way), then the window fills afresh: two switches of one team are at least
    ``settle + window`` actions apart. The threshold is a dead band against noise, the settle
    and fresh window a hold time: together the hysteresis. Rotation in the commanded sense, or
    too little rotation to tell, never switches.
    """

    window: int = 5
    """Actions of rod rotation each decision looks at."""
    settle: int = 5
    """Actions after a switch that no decision counts (the swarm rearranging)."""
    threshold_rad: float = 0.05
    """Dead band: switch only when the rod turned more than this against its commanded sense
    over the window, rad."""
    prior: Literal[-1, 0, 1] = 0
    """The sense the unmirrored policy tends to turn rods in, if known (+1 CCW, -1 CW): teams
    commanded the other way start mirrored. 0 = unknown: every team starts unmirrored."""

    def __post_init__(self) -> None:
        if isinstance(self.window, bool) or not isinstance(self.window, int) or self.window < 1:
            raise ValueError(f"SenseConfig.window must be an int >= 1, got {self.window!r}")
        if isinstance(self.settle, bool) or not isinstance(self.settle, int) or self.settle < 0:
            raise ValueError(f"SenseConfig.settle must be an int >= 0, got {self.settle!r}")
        if not (isinstance(self.threshold_rad, (int, float)) and math.isfinite(self.threshold_rad)
                and self.threshold_rad >= 0):
            raise ValueError(f"SenseConfig.threshold_rad must be a finite number >= 0, got {self.threshold_rad!r}")
        if self.prior not in (-1, 0, 1) or isinstance(self.prior, bool):
            raise ValueError(f"SenseConfig.prior must be -1, 0 or +1, got {self.prior!r}")


class SenseController:
    """Per rod: is its team running the mirrored policy? Updated from the rod's rotation."""

    def __init__(self, config: SenseConfig, commanded: Sequence[int]) -> None:
        if not isinstance(config, SenseConfig):
            raise TypeError(f"config must be a SenseConfig, got {type(config).__name__}")
        commanded = np.asarray(commanded)
        if commanded.ndim != 1 or commanded.size == 0 or not np.isin(commanded, (-1, 1)).all():
            raise ValueError(f"commanded senses must be a list of +1 (CCW) or -1 (CW), got {commanded.tolist()}")
        self.config = config
        self.commanded = commanded.astype(np.int64)
        self.mirrored = (self.commanded == -config.prior) if config.prior else np.zeros(len(commanded), bool)
        self.switches = np.zeros(len(commanded), dtype=np.int64)
        self._recent: list[list[float]] = [[] for _ in commanded]
        self._settling = np.zeros(len(commanded), dtype=np.int64)  # actions still to skip

    def update(self, turn_rad) -> np.ndarray:
        """Feed one action's signed rod turns (R,) rad; returns the mirrored flags (R,) bool for
        the next action."""
        turn_rad = np.asarray(turn_rad, dtype=np.float64)
        if turn_rad.shape != self.commanded.shape:
            raise ValueError(f"turn_rad must have shape {self.commanded.shape} (one per rod), got {turn_rad.shape}")
        w = self.config.window
        for r, d in enumerate(turn_rad):
            if self._settling[r]:
                self._settling[r] -= 1
                continue
            recent = self._recent[r]
            recent.append(float(d))
            del recent[:-w]
            if len(recent) == w and self.commanded[r] * sum(recent) < -self.config.threshold_rad:
                self.mirrored[r] = ~self.mirrored[r]
                self.switches[r] += 1
                self._settling[r] = self.config.settle
                recent.clear()
        return self.mirrored.copy()


# ---------------------------------------------------------------------------------- backends
@dataclass(frozen=True)
class DemoState:
    """What a backend reports after a reset or an action."""

    robots: np.ndarray
    """(N, 3) float64: x_um, y_um, theta_rad (CCW from +x)."""
    rods: np.ndarray
    """(R, 3) float64: centre X_um, Y_um and axis angle phi_rad."""
    present: np.ndarray
    """(N,) bool: robots currently tracked; absent ones get action 0 and are seen by no one."""
    time_s: float
    """Time since the start, s (lab time: one action is 10 s on the rig)."""


class DemoBackend(Protocol):
    """A world the demo acts on: the simulator, the rig emulator or the rig itself.

    ``reset`` and ``step`` return a :class:`DemoState` or any object with its four fields (the
    simulator's ``swarm_rl.envs.deployment.SimState``). ``step`` applies one action id per robot
    (0 stay, 1 forward, 2 left, 3 right) for one action period. ``close`` must leave the hardware safe (laser off) and is called on every exit path,
    Ctrl-C and errors included.
    """

    rod_length_um: float

    def reset(self) -> DemoState: ...

    def step(self, actions: np.ndarray) -> DemoState: ...

    def close(self) -> None: ...


class EnvBackend:
    """A batch-[1] TorchRL env with the swarm key contract (``swarm_rl.keys``: the sim's
    ``SwarmEnv``, the rig's ``RigEnv`` on the emulator or on hardware) as a :class:`DemoBackend`.

    Only the physical state is read back (``("state", "robots")``, ``("state", "rods")``,
    ``("agents", "present")``); the demo perceives it itself, with its own teams. The env's
    episode must outlast the demo (``max_steps``); an env that ends it (a rig that lost its
    tracking aborts with the laser off) raises RuntimeError. ``time_s`` advances
    ``seconds_per_action`` per action; ``close`` closes the env (laser off on a rig).
    """

    def __init__(self, env, *, rod_length_um: float, seconds_per_action: float) -> None:
        if tuple(env.batch_size) != (1,):
            raise ValueError(f"EnvBackend needs an env of batch [1], got {list(env.batch_size)}")
        self.env, self.rod_length_um = env, float(rod_length_um)
        self.seconds_per_action = float(seconds_per_action)
        self._td = None
        self._actions = 0

    def _state(self, td) -> DemoState:
        return DemoState(robots=td.get(K.ROBOTS)[0].numpy().astype(np.float64),
                         rods=td.get(K.RODS)[0].numpy().astype(np.float64),
                         present=td.get((K.AGENTS, K.PRESENT))[0].numpy().astype(bool),
                         time_s=self._actions * self.seconds_per_action)

    def reset(self) -> DemoState:
        self._actions = 0
        self._td = self.env.reset()
        return self._state(self._td)

    def step(self, actions) -> DemoState:
        if self._td is None:
            raise RuntimeError("EnvBackend.step called before reset()")
        td = self._td.clone(recurse=False)
        td.set((K.AGENTS, K.ACTION), torch.as_tensor(np.asarray(actions, np.int64))[None])
        nxt = self.env.step(td).get("next")
        self._actions += 1
        self._td = nxt
        if bool(nxt.get("done").any()):
            raise RuntimeError(f"the env ended its episode after {self._actions} demo actions "
                               "(max_steps reached, or the rig aborted with the laser off)")
        return self._state(nxt)

    def close(self) -> None:
        self.env.close()


Observer = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]
"""(robots (N, 3), rods (R, 3), present (N,), team (N,)) -> observations (N, obs) float32, each
robot's rod block seeing only its team's rod (``swarm_rl.envs.sensing.observe`` with ``team``)."""


class MultiRodPilot:
    """Chooses every robot's action: team update, team perception, policy or its mirror image."""

    def __init__(self, policy: MirroredPolicy, observe: Observer, teams: TeamAssigner,
                 senses: SenseController, *, deterministic: bool = False) -> None:
        if not isinstance(policy, MirroredPolicy) or policy.mask_key != MIRROR_KEY:
            raise TypeError("policy must be a MirroredPolicy reading its mask from MIRROR_KEY")
        self.policy, self.observe, self.teams, self.senses = policy, observe, teams, senses
        self.mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM

    def act(self, state: DemoState, team: np.ndarray) -> np.ndarray:
        """Actions (N,) int64 for ``state`` with robots in teams ``team`` (N,)."""
        obs = np.asarray(self.observe(state.robots, state.rods, state.present, team), dtype=np.float32)
        n = len(state.robots)
        mirror = self.senses.mirrored[team]  # (N,): each robot follows its team's image
        td = TensorDict({K.AGENTS: TensorDict({K.OBSERVATION: torch.from_numpy(obs[None]),
                                               MIRROR_KEY[1]: torch.from_numpy(mirror[None])},
                                              batch_size=[1, n])}, batch_size=[1])
        with torch.no_grad(), set_exploration_type(self.mode):
            actions = self.policy(td).get((K.AGENTS, K.ACTION))[0].numpy().astype(np.int64)
        return np.where(state.present, actions, 0)


# ---------------------------------------------------------------------------------- recording
class DemoRecorder(Protocol):
    """Receives the state after the start (action 0) and after every action."""

    def record(self, action: int, state: DemoState, team: np.ndarray, angle_rad: np.ndarray,
               commanded: np.ndarray, mirrored: np.ndarray) -> None: ...

    def close(self) -> None: ...


class RodLog:
    """``rods.csv`` (:data:`CSV_COLUMNS`, flushed every action) and TensorBoard scalars
    ``demo/rod{r}/angle_rad``, ``.../commanded``, ``.../mirrored``, ``.../team_size`` (step =
    action) in ``out_dir``."""

    def __init__(self, out_dir: str | Path, *, tensorboard: bool = True) -> None:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        self.csv_path = out_dir / "rods.csv"
        self._file = open(self.csv_path, "w", newline="")
        self._csv = csv.writer(self._file)
        self._csv.writerow(CSV_COLUMNS)
        self._tb = None
        if tensorboard:
            from swarm_rl.monitoring import RunLogger

            self._tb = RunLogger(out_dir, exp_name="tb")

    def record(self, action, state, team, angle_rad, commanded, mirrored) -> None:
        for r, (angle, sense) in enumerate(zip(angle_rad, commanded)):
            self._csv.writerow([action, f"{state.time_s:.6g}", r, f"{angle:.9g}", int(sense)])
            if self._tb is not None:
                self._tb.scalars(f"demo/rod{r}", {"angle_rad": angle, "commanded": sense,
                                                  "mirrored": float(mirrored[r]),
                                                  "team_size": float(np.sum((team == r) & state.present))},
                                 step=action)
        self._file.flush()

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()
        if self._tb is not None:
            self._tb.close()
            self._tb = None


@dataclass(frozen=True)
class RodSummary:
    """One rod's outcome."""

    rod: int
    """Rod index (the backend's order; the simulator's rods left to right)."""
    commanded: int
    """Commanded sense, +1 CCW / -1 CW."""
    turned_rad: float
    """Cumulative signed angle at the end, rad (CCW positive)."""
    mean_abs_omega: float
    """Mean |turn| per action, rad/action (the training metric ``abs_omega``)."""
    actions: int
    """Actions taken."""
    team_size: int
    """Present robots in the rod's team at the end."""
    switches: int
    """How often the team switched between the policy and its mirror image."""

    @property
    def in_commanded_sense(self) -> bool:
        return self.commanded * self.turned_rad > 0

    def line(self) -> str:
        """One summary line for the console."""
        rate = self.turned_rad / max(self.actions, 1)
        return (f"rod {self.rod}: commanded {self.commanded:+d}, turned {self.turned_rad:+.3f} rad "
                f"({math.degrees(self.turned_rad):+.1f} deg) in {self.actions} actions, mean |omega| "
                f"{self.mean_abs_omega:.4f} rad/action, net {rate:+.4f} rad/action, team of "
                f"{self.team_size}, {self.switches} switch(es): "
                + ("commanded sense" if self.in_commanded_sense else "WRONG sense"))


@dataclass
class DemoResult:
    """What :func:`run_demo` returns."""

    rods: list[RodSummary]
    """Per rod, in rod order."""
    actions: int
    """Actions taken (fewer than asked when interrupted)."""
    interrupted: bool = False
    """Stopped by Ctrl-C (KeyboardInterrupt); everything recorded so far is kept."""
    angle_rad: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    """(actions + 1, R) cumulative angle after every action (row 0: the start)."""


def run_demo(backend: DemoBackend, pilot: MultiRodPilot, n_actions: int,
             recorders: Sequence[DemoRecorder] = ()) -> DemoResult:
    """Run ``n_actions`` actions of ``pilot`` on ``backend``, recording after each one.

    Ctrl-C (KeyboardInterrupt) ends the run after the last complete action with
    ``interrupted=True``; on every exit path the backend is closed (laser off) and the recorders
    are closed (files complete). Other errors propagate after that.
    """
    if isinstance(n_actions, bool) or not isinstance(n_actions, int) or n_actions < 1:
        raise ValueError(f"n_actions must be an int >= 1, got {n_actions!r}")
    commanded = pilot.senses.commanded
    interrupted = False
    angles = [np.zeros(len(commanded))]
    abs_sum = np.zeros(len(commanded))
    taken = 0
    state = None
    try:
        state = backend.reset()
        if len(state.rods) != len(commanded):
            raise ValueError(f"{len(commanded)} commanded senses for a backend with {len(state.rods)} rods")
        team = pilot.teams.start(state.robots, state.rods)
        for rec in recorders:
            rec.record(0, state, team, angles[0], commanded, pilot.senses.mirrored)
        while taken < n_actions:
            if taken:
                team, _ = pilot.teams.update(state.robots, state.rods, state.present, taken)
            actions = pilot.act(state, team)
            new = backend.step(actions)
            turn = rod_turn(state.rods, new.rods)
            state, taken = new, taken + 1
            angles.append(angles[-1] + turn)
            abs_sum += np.abs(turn)
            mirrored = pilot.senses.update(turn)
            for rec in recorders:
                rec.record(taken, state, team, angles[-1], commanded, mirrored)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        try:
            backend.close()
        finally:
            for rec in recorders:
                rec.close()
    sizes = np.zeros(len(commanded), np.int64)
    if state is not None and pilot.teams.team is not None:
        sizes = np.bincount(pilot.teams.team[state.present], minlength=len(commanded))
    rods = [RodSummary(r, int(commanded[r]), float(angles[-1][r]), float(abs_sum[r] / max(taken, 1)),
                       taken, int(sizes[r]), int(pilot.senses.switches[r]))
            for r in range(len(commanded))]
    return DemoResult(rods, taken, interrupted, np.stack(angles))
