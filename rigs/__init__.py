"""swarm_rl.rigs: the hardware backend (tracking, laser output, safety, emulator, rig env).

Everything below ``rigs/env.py`` is numpy, OpenCV and plain Python; the TorchRL env
(``make_rig_env``, ``RigEnv``) loads torch. The exports below are imported on first access, so
``import swarm_rl.rigs`` is cheap and torch-free until the env is asked for.
"""

from swarm_rl.exports import lazy_exports

_EXPORTS = {
    "swarm_rl.rigs.calibration": ["Calibration"],
    "swarm_rl.rigs.camera": ["CameraConfig", "MicroscopeCamera"],
    "swarm_rl.rigs.sources": ["FrameSource", "ImageFolderSource", "SyntheticSource",
                              "VideoCaptureSource", "VideoFileSource"],
    "swarm_rl.rigs.tracking": ["Detections", "Tracker", "TrackEvent", "TrackingConfig",
                               "TrackingWarning", "TrackState", "detect"],
    "swarm_rl.rigs.clock": ["Clock", "RealClock", "VirtualClock"],
    "swarm_rl.rigs.spots": ["SpotConfig", "SpotPattern", "spot_pattern", "PowerLimits",
                            "clamp_powers", "ScannerLimits", "ScanSchedule", "build_schedule"],
    "swarm_rl.rigs.drivers": ["LaserDriver", "DeviceTransform", "MemoryDriver", "RecordingDriver",
                              "RecordedPattern", "replay", "replay_onto", "StreamDriver",
                              "DriverError", "LateAcknowledgement", "ProtocolError",
                              "ScannerRejected"],
    "swarm_rl.rigs.scanner_stub": ["ScannerServer"],
    "swarm_rl.rigs.safety": ["Interlock", "InterlockConfig", "InterlockTripped", "WatchdogTimeout",
                             "Terminated"],
    "swarm_rl.rigs.control": ["ActionLoop", "ControlConfig", "arena_override", "run_action"],
    "swarm_rl.rigs.response": ["SpotResponse", "SpotResponseConfig", "Drive"],
    "swarm_rl.rigs.view": ["ViewState", "OverlayConfig", "draw_overlay", "LiveView",
                           "LiveViewConfig", "VideoRecorder"],
    "swarm_rl.rigs.emulator": ["Emulator", "EmulatorConfig", "EmulatorState"],
    "swarm_rl.rigs.backend": ["RigConfig"],
    "swarm_rl.rigs.env": ["make_rig_env", "RigEnv", "RigBackend", "RIG_METRICS", "RigAborted"],
}

__all__ = [name for names in _EXPORTS.values() for name in names]

__getattr__, __dir__ = lazy_exports(globals(), {name: module for module, names in _EXPORTS.items()
                                                for name in names})
