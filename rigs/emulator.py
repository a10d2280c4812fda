"""The virtual microscope: laser-driven physics, filmed by the synthetic camera, on an injected clock.

Between frames the true state (robots, rods, obstacles) is integrated with the physics engine's
drive input, the drive coming from the pattern in force on the emulator's laser driver through
:class:`~swarm_rl.rigs.response.SpotResponse` (so a misplaced or mis-signed spot steers wrongly);
at the tracking rate :class:`~swarm_rl.rigs.camera.MicroscopeCamera` films it through a
:class:`~swarm_rl.rigs.calibration.Calibration`. Stands where the camera and the scanner of a real
rig stand; knows nothing of tracking. The true state is for tests and benchmarks only.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Iterator

import numpy as np

from swarm_rl.envs.physics import PhysicsParams, drive
from swarm_rl.rigs.calibration import Calibration
from swarm_rl.rigs.camera import CameraConfig, MicroscopeCamera
from swarm_rl.rigs.clock import Clock
from swarm_rl.rigs.drivers import MemoryDriver
from swarm_rl.rigs.response import SpotResponse, SpotResponseConfig
from swarm_rl.rigs.spots import SpotConfig

__all__ = ["EmulatorConfig", "EmulatorState", "EmulatorTimings", "Emulator"]


@dataclass(frozen=True)
class EmulatorConfig:
    """The virtual microscope: camera geometry, tracking rate, physics and the particles' true
    response to spots. Frozen; validated."""

    shape_px: tuple[int, int] = (1024, 1024)
    """Frame size (H, W), px."""
    um_per_px: float = 0.6
    """Camera scale, um per px (default: 614 um across 1024 px, the width of the paper's 600 x
    700 um field; a robot is 10 px across, which the tracker follows without dropouts in
    crowds, while at ~9 px it loses a robot near the rod now and then)."""
    centre_um: tuple[float, float] = (0.0, 0.0)
    """Where the frame's centre lies in the um frame (the task's start rod sits at the origin)."""
    frame_period_s: float = 0.3
    """Time between frames, s (3.3 Hz, the paper's tracking rate); a whole number of physics
    substeps."""
    physics: PhysicsParams = field(default_factory=PhysicsParams.experiment)
    """The true physics (default: the experiment preset); its stop-rule fields are not used (the
    control loop stops robots by changing their spots)."""
    noise: bool = True
    """Thermal and propulsion noise in the physics (False: deterministic motion)."""
    spots: SpotConfig = field(default_factory=SpotConfig)
    """The particles' true response calibration (cap side, radius, the side-to-turn sense and the
    nominal powers the response is calibrated on); the controller's own ``SpotConfig`` may differ
    from it, as a mis-calibrated lab's would."""
    response: SpotResponseConfig = field(default_factory=SpotResponseConfig)
    """Free parameters of the spot model (beam width, saturation)."""
    camera: CameraConfig = field(default_factory=CameraConfig)
    """Appearance, optics and noise of the synthetic camera (its ``cap_trails`` must match
    ``spots.cap_trails``)."""

    def __post_init__(self) -> None:
        name = type(self).__name__
        shape = self.shape_px
        if (not isinstance(shape, (tuple, list)) or len(shape) != 2
                or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 16 for s in shape)):
            raise ValueError(f"{name}.shape_px must be two ints >= 16 (H, W), got {shape!r}")
        object.__setattr__(self, "shape_px", (int(shape[0]), int(shape[1])))
        for key in ("um_per_px", "frame_period_s"):
            value = getattr(self, key)
            if not (isinstance(value, (int, float)) and not isinstance(value, bool)
                    and math.isfinite(value) and value > 0):
                raise ValueError(f"{name}.{key} must be a finite number > 0, got {value!r}")
        c = self.centre_um
        if (not isinstance(c, (tuple, list)) or len(c) != 2
                or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in c)):
            raise ValueError(f"{name}.centre_um must be two finite numbers, got {c!r}")
        object.__setattr__(self, "centre_um", (float(c[0]), float(c[1])))
        for key, kind in (("physics", PhysicsParams), ("spots", SpotConfig),
                          ("response", SpotResponseConfig), ("camera", CameraConfig)):
            if not isinstance(getattr(self, key), kind):
                raise TypeError(f"{name}.{key} must be a {kind.__name__}, got "
                                f"{type(getattr(self, key)).__name__}")
        if not isinstance(self.noise, bool):
            raise TypeError(f"{name}.noise must be a bool, got {self.noise!r}")
        ratio = self.frame_period_s / self.physics.dt_s
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ValueError(f"{name}.frame_period_s = {self.frame_period_s} s must be a whole number "
                             f"of physics substeps of {self.physics.dt_s} s")
        if self.camera.cap_trails != self.spots.cap_trails:
            raise ValueError(f"{name}: camera.cap_trails ({self.camera.cap_trails}) and spots.cap_trails "
                             f"({self.spots.cap_trails}) disagree on where the cap is")

    @property
    def substeps_per_frame(self) -> int:
        return int(round(self.frame_period_s / self.physics.dt_s))

    @property
    def field_um(self) -> tuple[float, float]:
        """The camera's field (width x, height y), um."""
        h, w = self.shape_px
        return w * self.um_per_px, h * self.um_per_px

    def calibration(self) -> Calibration:
        """The camera's px <-> um transform: y down, the frame centred on ``centre_um``."""
        h, w = self.shape_px
        s = self.um_per_px
        cx, cy = self.centre_um
        return Calibration(s, offset_um=(cx - 0.5 * (w - 1) * s, cy + 0.5 * (h - 1) * s), y_down=True)


@dataclass(frozen=True, eq=False)
class EmulatorState:
    """The true state at time ``t_s``: ``robots_um`` (N, 3) x, y, theta; ``rods_um`` (R, 3) X, Y,
    phi; ``obstacles_um`` (K, 2); ``present`` (N,) bool (robots in the cell, filmed or not);
    ``in_frame`` (N,) bool (the robot's centre lies inside the camera's field)."""

    t_s: float
    robots_um: np.ndarray
    rods_um: np.ndarray
    obstacles_um: np.ndarray
    present: np.ndarray
    in_frame: np.ndarray


@dataclass
class EmulatorTimings:
    """Wall time spent per stage since the last ``reset_timings``, s, and the frames filmed."""

    physics_s: float = 0.0
    response_s: float = 0.0
    camera_s: float = 0.0
    frames: int = 0


class Emulator:
    """A virtual microscope.

    Args:
        config: :class:`EmulatorConfig`.
        seed: seeds the physics noise and the camera (noise, per-robot appearance).
        clock: the rig's clock (a ``VirtualClock`` runs as fast as the machine allows; a
            ``RealClock`` films in real time).
        driver: the laser whose pattern in force (``last_pattern``) drives the robots; default a
            ``MemoryDriver`` on ``clock`` (any ``LaserDriver`` whose ``last_pattern`` is what is
            on the sample, e.g. a ``RecordingDriver`` around a ``MemoryDriver``).

    ``place(robots, rods, obstacles)`` sets the world; iterating the emulator (or
    ``frame()``) advances the physics by one frame period under the laser in force, waits for the
    frame time on the clock and films: ``(frame (H, W), t_s)``, a ``FrameSource``.
    """

    def __init__(self, config: EmulatorConfig | None = None, seed: int | None = None, *,
                 clock: Clock, driver=None) -> None:
        self.config = config if config is not None else EmulatorConfig()
        if not isinstance(self.config, EmulatorConfig):
            raise TypeError(f"config must be an EmulatorConfig, got {type(self.config).__name__}")
        if not (hasattr(clock, "now_s") and hasattr(clock, "sleep_until")):
            raise TypeError(f"clock must be a Clock, got {type(clock).__name__}")
        self.clock = clock
        self.driver = driver if driver is not None else MemoryDriver(clock)
        if not hasattr(self.driver, "last_pattern"):
            raise TypeError(f"driver must have a last_pattern (a LaserDriver), got "
                            f"{type(self.driver).__name__}")
        seq = np.random.SeedSequence(seed)
        physics_seq, camera_seq = seq.spawn(2)
        self._rng = np.random.default_rng(physics_seq)
        self.calibration = self.config.calibration()
        self.camera = MicroscopeCamera(self.calibration, self.config.shape_px, self.config.camera,
                                       seed=int(camera_seq.generate_state(1)[0] >> 1))
        self.response = SpotResponse(self.config.spots, self.config.physics, self.config.response)
        self.timings = EmulatorTimings()
        self._robots = np.zeros((0, 3))
        self._rods = np.zeros((0, 3))
        self._obstacles = np.zeros((0, 2))
        self._present = np.zeros(0, bool)
        self._t_s = float(clock.now_s())
        self.physics_time_s = 0.0
        """Physics time integrated since construction, s (follows the clock, skipped ticks too)."""
        self._closed = False

    # ------------------------------------------------------------------ world
    def place(self, robots_um, rods_um, obstacles_um=None, present=None) -> None:
        """Set the true world at the clock's current time: robots (N, 3), rods (R, 3),
        obstacles (K, 2) or None, present (N,) bool or None (all)."""
        robots = _array("robots_um", robots_um, 3)
        rods = _array("rods_um", rods_um, 3)
        obstacles = _array("obstacles_um", np.zeros((0, 2)) if obstacles_um is None else obstacles_um, 2)
        present = np.ones(len(robots), bool) if present is None else np.asarray(present)
        if present.shape != (len(robots),) or present.dtype != np.bool_:
            raise ValueError(f"present must be a ({len(robots)},) bool mask, got {present.dtype} "
                             f"{present.shape}")
        self._robots, self._rods, self._obstacles = robots, rods, obstacles
        self._present = present.copy()
        self._t_s = max(self._t_s, float(self.clock.now_s()))

    def remove(self, robots) -> None:
        """Take robots (indices or an (N,) bool mask) out of the cell (a particle that sinks or
        sticks elsewhere): they vanish from the physics and the frames."""
        idx = np.zeros(len(self._present), bool)
        idx[np.asarray(robots)] = True
        self._present = self._present & ~idx

    def true_state(self) -> EmulatorState:
        """The true state at the time of the last frame (or placement). For tests and benchmarks:
        never give it to a policy."""
        return EmulatorState(self._t_s, self._robots.copy(), self._rods.copy(), self._obstacles.copy(),
                             self._present.copy(), self._in_frame(self._robots) & self._present)

    def _in_frame(self, robots: np.ndarray) -> np.ndarray:
        (cx, cy), (fw, fh) = self.config.centre_um, self.config.field_um
        return (np.abs(robots[:, 0] - cx) <= fw / 2) & (np.abs(robots[:, 1] - cy) <= fh / 2)

    # ------------------------------------------------------------------ time
    def advance(self, dt_s: float) -> None:
        """Integrate ``dt_s`` seconds (a whole number of substeps) under the pattern in force now."""
        n_sub = int(round(dt_s / self.config.physics.dt_s))
        if n_sub < 1 or abs(n_sub * self.config.physics.dt_s - dt_s) > 1e-6 * dt_s:
            raise ValueError(f"dt_s = {dt_s} must be a whole number >= 1 of "
                             f"{self.config.physics.dt_s} s substeps")
        self.physics_time_s += n_sub * self.config.physics.dt_s
        if len(self._robots) == 0 and len(self._rods) == 0:
            return
        t0 = time.perf_counter()
        d = self.response.respond(self._robots, self._present, self.driver.last_pattern)
        t1 = time.perf_counter()
        robots, rods = drive(self._robots[None], self._rods[None], d.speed_um_s[None],
                             d.turn_rate_rad_s[None], self.config.physics, n_substeps=n_sub,
                             rng=self._rng if self.config.noise else None, present=self._present[None],
                             obstacles=self._obstacles[None] if len(self._obstacles) else None)
        self._robots, self._rods = robots[0], rods[0]
        self.timings.response_s += t1 - t0
        self.timings.physics_s += time.perf_counter() - t1

    def frame(self) -> tuple[np.ndarray, float]:
        """One frame period: physics under the laser in force, wait for the frame time on the
        clock, film. Returns (frame (H, W) of the camera's dtype, t_s)."""
        if self._closed:
            raise RuntimeError("the emulator is closed")
        period = self.config.frame_period_s
        # the next frame tick; one that has passed on the clock (a real clock while the rig was
        # busy or idle) is skipped, its time integrated too, so the physics keeps real time
        behind = max(0.0, self.clock.now_s() - (self._t_s + period))
        n_frames = 1 + int(math.ceil(behind / period - 1e-9))
        self.advance(n_frames * period)
        self._t_s += n_frames * period
        self.clock.sleep_until(self._t_s)
        t0 = time.perf_counter()
        driven = self._driven()
        shown = self._present
        img = self.camera.render(self._robots[shown], self._rods, self._obstacles, driven=driven[shown])
        self.timings.camera_s += time.perf_counter() - t0
        self.timings.frames += 1
        return img, self._t_s

    def _driven(self) -> np.ndarray:
        if self.config.camera.halo_contrast <= 0 or self.driver.last_pattern.is_off:
            return np.zeros(len(self._robots), bool)
        return self.response.respond(self._robots, self._present, self.driver.last_pattern).speed_um_s > 0

    def reset_timings(self) -> None:
        self.timings = EmulatorTimings()

    # ------------------------------------------------------------------ FrameSource
    def __iter__(self) -> Iterator[tuple[np.ndarray, float]]:
        while not self._closed:
            yield self.frame()

    def close(self) -> None:
        """Stop filming (the laser driver is the rig env's to close)."""
        self._closed = True


def _array(name: str, value, last: int) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.size == 0:
        arr = arr.reshape(0, last)
    if arr.ndim != 2 or arr.shape[1] != last:
        raise ValueError(f"{name} must have shape (n, {last}), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} contains NaN or inf")
    return arr.copy()
