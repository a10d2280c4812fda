"""What a rig env runs on: the emulator, or a real rig described by a :class:`RigConfig` (camera,
laser, calibration file, spot layout, field of view), loadable from a JSON or TOML file
(``docs/rig_config.md``). Builds the frame source, the laser driver, the clock and the loop's
settings that ``rigs.env.RigEnv`` drives. Plain Python and numpy (no torch).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tomllib
from dataclasses import dataclass, field
from typing import Literal, get_args

from swarm_rl.rigs.calibration import Calibration
from swarm_rl.rigs.clock import RealClock, VirtualClock
from swarm_rl.rigs.control import ControlConfig
from swarm_rl.rigs.drivers import DeviceTransform, MemoryDriver, RecordingDriver, StreamDriver
from swarm_rl.rigs.safety import InterlockConfig
from swarm_rl.rigs.spots import PowerLimits, ScannerLimits, SpotConfig
from swarm_rl.rigs.tracking import TrackingConfig

__all__ = ["RigConfig", "SourceKind", "DriverKind", "make_clock", "rig_parts"]

SourceKind = Literal["camera", "video", "folder"]
DriverKind = Literal["stream", "dry_run"]


def _refuse_unknown(table: dict, kind: type, what: str) -> None:
    """ValueError naming the keys of ``table`` that are not fields of the dataclass ``kind``."""
    valid = {f.name for f in dataclasses.fields(kind)}
    unknown = sorted(set(table) - valid)
    if unknown:
        raise ValueError(f"unknown {what} setting(s) {unknown}; valid: {sorted(valid)}")


@dataclass(frozen=True)
class RigConfig:
    """A real rig: where frames come from, where the laser patterns go, how pixels map to um and
    how the loop runs. Frozen; validated; ``RigConfig.load(path)`` reads a JSON or TOML file with
    these fields (nested tables ``spots`` and ``tracking``); unknown keys are errors."""

    calibration_file: str
    """The camera's px <-> um calibration (``Calibration.save``'s JSON; ``Calibration.fit``)."""
    source: SourceKind = "camera"
    """Frame source: "camera" (``cv2.VideoCapture``; a vendor SDK through ``FrameSource``),
    "video" (a recorded file, for dry runs) or "folder" (recorded images, for dry runs)."""
    source_address: str = "0"
    """Camera index or stream URL ("camera"), or the file / folder path."""
    source_fps: float | None = None
    """Frame rate of a recorded "video" (None: the file's own) or "folder" (required)."""
    driver: DriverKind = "stream"
    """Laser: "stream" (the scanner controller over ``docs/rig_protocol.md``) or "dry_run" (no
    laser: patterns kept in memory, e.g. to rehearse on recorded frames)."""
    scanner_host: str = "127.0.0.1"
    """Scanner controller's address ("stream")."""
    scanner_port: int = 5555
    """Scanner controller's TCP port ("stream")."""
    allow_remote: bool = False
    """Allow a non-loopback scanner address (the protocol has no authentication)."""
    ack_timeout_s: float = 0.1
    """Longest wait for the scanner's acknowledgement of a pattern, s (late: laser off)."""
    device_transform_file: str | None = None
    """The um -> scanner device units map (``DeviceTransform.save``'s JSON); None: identity."""
    laser_log: str | None = None
    """Also record every pattern with its time to this JSON-lines file (``drivers.replay``)."""
    max_spot_uw: float = 4.0
    """Safety clamp per spot, uW."""
    max_total_uw: float = 600.0
    """Safety clamp on all spots together, uW; at most ``peak_power_uw``."""
    peak_power_uw: float = 1000.0
    """Power at the sample with the beam parked on one spot at full amplitude, uW. A lab
    measurement (power meter at the sample plane); the scan schedule shares it out among the spots,
    so it bounds their summed average power."""
    amplitude_bits: int | None = None
    """Resolution of the scanner controller's amplitude: None (default) a float amplitude (the
    wire's float32); an int b in 1..16 for b-bit amplitude words (e.g. 14 for a 14-bit DDS), which
    the schedule then rounds each spot's amplitude to."""
    field_size_um: tuple[float, float] = (600.0, 700.0)
    """Field of view of the boundary override, width x height, um."""
    field_centre_um: tuple[float, float] = (0.0, 0.0)
    """Its centre in the um frame of the calibration."""
    margin_um: float = 10.0
    """Robots closer than this to the field's edge are overridden, um."""
    action_period_s: float = 10.0
    """Length of one action, s."""
    tracking_period_s: float = 0.3
    """Expected time between frames, s (the watchdog trips after two without a frame)."""
    spots: SpotConfig = field(default_factory=SpotConfig)
    """Spot layout, powers and the side-to-turn sense (lab calibration)."""
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    """Detection settings (its ``cap_trails`` must match ``spots.cap_trails``)."""
    max_step_um: float = 4.0
    """Largest move of a robot between two frames that keeps its identity, um."""
    keep_frames: int = 5
    """Frames a vanished robot keeps its slot."""
    watchdog_thread: bool = True
    """Run the interlock's watchdog in a thread too (switches off even if the loop hangs)."""
    handle_signals: bool = True
    """Switch off on Ctrl-C / SIGTERM (handlers installed while a step runs)."""

    def __post_init__(self) -> None:
        name = type(self).__name__
        if not isinstance(self.calibration_file, (str, os.PathLike)) or not str(self.calibration_file):
            raise ValueError(f"{name}.calibration_file must be a path, got {self.calibration_file!r}")
        object.__setattr__(self, "calibration_file", os.fspath(self.calibration_file))
        for key, kind in (("source", SourceKind), ("driver", DriverKind)):
            if getattr(self, key) not in get_args(kind):
                raise ValueError(f"{name}.{key} must be one of {get_args(kind)}, got {getattr(self, key)!r}")
        if self.source == "folder" and self.source_fps is None:
            raise ValueError(f"{name}: source 'folder' needs source_fps")
        for key in ("source_fps",):
            v = getattr(self, key)
            if v is not None and not _positive(v):
                raise ValueError(f"{name}.{key} must be a finite number > 0 or None, got {v!r}")
        for key in ("ack_timeout_s", "max_spot_uw", "max_total_uw", "peak_power_uw", "action_period_s",
                    "tracking_period_s", "max_step_um"):
            if not _positive(getattr(self, key)):
                raise ValueError(f"{name}.{key} must be a finite number > 0, got {getattr(self, key)!r}")
        if not (isinstance(self.scanner_port, int) and not isinstance(self.scanner_port, bool)
                and 0 < self.scanner_port < 65536):
            raise ValueError(f"{name}.scanner_port must be an int in 1..65535, got {self.scanner_port!r}")
        bits = self.amplitude_bits
        if bits is not None and not (isinstance(bits, int) and not isinstance(bits, bool)
                                     and 1 <= bits <= 16):
            raise ValueError(f"{name}.amplitude_bits must be None or an int in 1..16, got {bits!r}")
        if self.max_total_uw > self.peak_power_uw:
            raise ValueError(f"{name}: max_total_uw ({self.max_total_uw} uW) exceeds peak_power_uw "
                             f"({self.peak_power_uw} uW): the clamp would never bind and patterns in "
                             f"between would be refused (laser off); lower max_total_uw")
        if not (isinstance(self.keep_frames, int) and not isinstance(self.keep_frames, bool)
                and self.keep_frames >= 0):
            raise ValueError(f"{name}.keep_frames must be an int >= 0, got {self.keep_frames!r}")
        for key in ("allow_remote", "watchdog_thread", "handle_signals"):
            if not isinstance(getattr(self, key), bool):
                raise TypeError(f"{name}.{key} must be a bool, got {getattr(self, key)!r}")
        for key in ("field_size_um", "field_centre_um"):
            value = getattr(self, key)
            if isinstance(value, list):
                object.__setattr__(self, key, tuple(value))
        if not isinstance(self.spots, SpotConfig):
            raise TypeError(f"{name}.spots must be a SpotConfig, got {type(self.spots).__name__}")
        if not isinstance(self.tracking, TrackingConfig):
            raise TypeError(f"{name}.tracking must be a TrackingConfig, got {type(self.tracking).__name__}")
        if self.tracking.cap_trails != self.spots.cap_trails:
            raise ValueError(f"{name}: tracking.cap_trails and spots.cap_trails disagree")
        self.control()  # validates the field of view, margin and action period together

    def control(self) -> ControlConfig:
        """The control loop's settings."""
        return ControlConfig(action_period_s=self.action_period_s, field_size_um=self.field_size_um,
                             field_centre_um=self.field_centre_um, margin_um=self.margin_um,
                             spots=self.spots)

    def scanner(self) -> ScannerLimits:
        """The scanner's limits for the scan schedule (peak power, amplitude resolution; the
        deflector's timing at ``ScannerLimits``' defaults)."""
        return ScannerLimits(peak_power_uw=self.peak_power_uw, amplitude_bits=self.amplitude_bits)

    def interlock(self) -> InterlockConfig:
        return InterlockConfig(tracking_period_s=self.tracking_period_s, watchdog_thread=self.watchdog_thread,
                               handle_signals=self.handle_signals)

    @classmethod
    def from_dict(cls, data: dict) -> "RigConfig":
        """From plain values (a parsed file); ``spots`` and ``tracking`` as tables."""
        if not isinstance(data, dict):
            raise TypeError(f"a rig configuration must be a table of settings, got {type(data).__name__}")
        _refuse_unknown(data, cls, "rig")
        data = dict(data)
        for key, kind in (("spots", SpotConfig), ("tracking", TrackingConfig)):
            if key in data:
                table = data[key]
                if not isinstance(table, dict):
                    raise TypeError(f"rig setting {key!r} must be a table, got {type(table).__name__}")
                _refuse_unknown(table, kind, key)
                data[key] = kind(**{k: tuple(v) if isinstance(v, list) else v for k, v in table.items()})
        return cls(**data)

    @classmethod
    def load(cls, path) -> "RigConfig":
        """Read a ``.json`` or ``.toml`` rig configuration; relative paths in it are taken
        relative to the file's folder."""
        path = os.fspath(path)
        with open(path, "rb") as f:
            raw = f.read()
        try:
            data = tomllib.loads(raw.decode()) if path.endswith(".toml") else json.loads(raw)
        except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError) as err:
            kind = "TOML" if path.endswith(".toml") else "JSON"
            raise ValueError(f"{path}: not a valid {kind} file: {err}") from None
        base = os.path.dirname(os.path.abspath(path))
        for key in ("calibration_file", "device_transform_file", "laser_log"):
            if isinstance(data.get(key), str) and not os.path.isabs(data[key]):
                data[key] = os.path.join(base, data[key])
        if data.get("source") in ("video", "folder") and isinstance(data.get("source_address"), str):
            if not os.path.isabs(data["source_address"]):
                data["source_address"] = os.path.join(base, data["source_address"])
        return cls.from_dict(data)


def _positive(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0


def make_clock(clock):
    """"virtual", "real" or a Clock object -> a Clock."""
    if clock == "virtual":
        return VirtualClock()
    if clock == "real":
        return RealClock()
    if hasattr(clock, "now_s") and hasattr(clock, "sleep_until"):
        return clock
    raise ValueError(f"clock must be 'virtual', 'real' or a Clock, got {clock!r}")


class _RestampedSource:
    """A recorded source on a virtual clock: each frame moves the clock to its time stamp, so the
    watchdog and the action period follow the recording."""

    def __init__(self, inner, clock: VirtualClock) -> None:
        self.inner, self.clock = inner, clock
        self._t0 = None

    def __iter__(self):
        for frame, t_s in self.inner:
            if self._t0 is None:
                self._t0 = self.clock.now_s() - t_s
            self.clock.sleep_until(self._t0 + t_s)
            yield frame, self._t0 + t_s

    def close(self) -> None:
        self.inner.close()


def rig_parts(config: RigConfig) -> dict:
    """The real rig's pieces from its config: ``source``, ``driver``, ``calibration``, ``clock``,
    ``control``, ``interlock``, ``tracking``, ``max_step_um``, ``keep_frames``.
    Opens the camera (or file) and connects to the scanner."""
    from swarm_rl.rigs.sources import ImageFolderSource, VideoCaptureSource, VideoFileSource

    if not isinstance(config, RigConfig):
        raise TypeError(f"config must be a RigConfig, got {type(config).__name__}")
    calibration = Calibration.load(config.calibration_file)
    live = config.source == "camera"
    clock = RealClock() if live else VirtualClock()
    if live:
        address = int(config.source_address) if config.source_address.isdigit() else config.source_address
        source = VideoCaptureSource(address, clock=clock.now_s)
    elif config.source == "video":
        source = _RestampedSource(VideoFileSource(config.source_address, fps=config.source_fps), clock)
    else:
        source = _RestampedSource(ImageFolderSource(config.source_address, fps=config.source_fps), clock)
    transform = (DeviceTransform.load(config.device_transform_file)
                 if config.device_transform_file else DeviceTransform())
    limits = PowerLimits(max_spot_uw=config.max_spot_uw, max_total_uw=config.max_total_uw)
    try:
        if config.driver == "stream":
            driver = StreamDriver(clock, config.scanner_port, config.scanner_host,
                                  ack_timeout_s=config.ack_timeout_s, allow_remote=config.allow_remote,
                                  transform=transform, device=config.scanner(), limits=limits)
        else:
            driver = MemoryDriver(clock, transform=transform, device=config.scanner(), limits=limits)
        if config.laser_log:
            driver = RecordingDriver(config.laser_log, clock, inner=driver)
    except BaseException:
        source.close()
        raise
    return dict(source=source, driver=driver, calibration=calibration, clock=clock,
                control=config.control(), interlock=config.interlock(), tracking=config.tracking,
                max_step_um=config.max_step_um, keep_frames=config.keep_frames)
