"""swarm_rl.rigs: the hardware backend (tracking, laser output, rig env, emulator)."""

from swarm_rl.rigs.calibration import Calibration
from swarm_rl.rigs.camera import CameraConfig, MicroscopeCamera
from swarm_rl.rigs.sources import (FrameSource, ImageFolderSource, SyntheticSource, VideoCaptureSource,
                                   VideoFileSource)
from swarm_rl.rigs.tracking import (Detections, Tracker, TrackEvent, TrackingConfig, TrackingWarning,
                                    TrackState, detect)

__all__ = [
    "Calibration", "CameraConfig", "MicroscopeCamera", "FrameSource", "ImageFolderSource",
    "SyntheticSource", "VideoCaptureSource", "VideoFileSource", "Detections", "Tracker", "TrackEvent",
    "TrackingConfig", "TrackingWarning", "TrackState", "detect",
]
