"""The operator's live view of a laser experiment: overlay, local web page, run video.

Sits at the end of the rig pipeline: each tracked frame and the loop's state (a :class:`ViewState`)
go through :func:`draw_overlay`; the control loop hands the result to :class:`LiveView` (an MJPEG
stream and a status panel on a local web page) and to :class:`VideoRecorder` (the run's video).
Knows nothing of control: it draws and serves what it is given.
"""

from __future__ import annotations

import html
import ipaddress
import json
import logging
import math
import numbers
import os
import re
import socket
import socketserver
import threading
import types
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import cv2
import numpy as np

from swarm_rl.mp4 import Mp4Writer, as_bgr

__all__ = [
    "COLOURS",
    "STATUS_FIELDS",
    "LiveView",
    "LiveViewConfig",
    "OverlayConfig",
    "VideoRecorder",
    "ViewState",
    "draw_overlay",
    "scale_bar_um",
]

log = logging.getLogger(__name__)

COLOURS: Mapping[str, tuple[int, int, int]] = types.MappingProxyType({
    "robot": (80, 220, 80),         # green ring: a tracked robot
    "heading": (0, 230, 255),       # yellow tick: its heading, from the centre out
    "overridden": (255, 0, 255),    # magenta ring: driven by the boundary override
    "spot": (40, 40, 255),          # red disc: a laser spot (area grows with power)
    "power": (120, 140, 255),       # light red text: spot powers in uW, next to the robot
    "label": (255, 255, 255),       # white text: slot id
    "rod": (255, 255, 0),           # cyan line: a rod, dot at its centre
    "fov": (255, 160, 0),           # light blue outline: the field of view
    "margin": (160, 90, 0),         # dark blue outline: the override margin inside it
    "progress": (0, 170, 255),      # orange bar: time within the action period
    "progress_bg": (70, 70, 70),    # grey: the rest of the bar
    "text": (255, 255, 255),        # white: status text and scale bar
    "shadow": (0, 0, 0),            # black at 50%: the box under all text for contrast
})
"""Overlay colours, BGR (OpenCV order), by what they mark."""

_HALF_SHADOW = np.array(COLOURS["shadow"], np.uint8) // 2
_TEXT_FONT = cv2.FONT_HERSHEY_SIMPLEX
_SHIFT = 4  # sub-pixel bits for cv2 drawing: coordinates in 1/16 px


def _float_array(value, name: str, shape_tail: tuple[int, ...]) -> np.ndarray:
    """``value`` as a read-only float64 copy of shape (K, *shape_tail); a clear error otherwise."""
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name}: expected a numeric array, got {type(value).__name__}") from exc
    if arr.size == 0:
        arr = arr.reshape((0,) + shape_tail)
    if arr.ndim != 1 + len(shape_tail) or arr.shape[1:] != shape_tail:
        want = "(K" + "".join(f", {d}" for d in shape_tail) + ")"
        raise ValueError(f"{name}: expected shape {want}, got {arr.shape}")
    arr.flags.writeable = False
    return arr


def _index_array(value, name: str, n: int, default) -> np.ndarray:
    """``value`` (or ``default`` if None) as a read-only (n,) array of the default's dtype."""
    if value is None:
        arr = np.array(default)
    else:
        arr = np.asarray(value)
        kind = np.asarray(default).dtype.kind
        if arr.size and (arr.dtype.kind not in ("b" if kind == "b" else "iu")):
            raise TypeError(f"{name}: expected {'bool' if kind == 'b' else 'integer'} values, "
                            f"got dtype {arr.dtype}")
        arr = arr.astype(np.asarray(default).dtype).copy()
    if arr.shape != (n,):
        raise ValueError(f"{name}: expected shape ({n},), got {arr.shape}")
    arr.flags.writeable = False
    return arr


def _finite(value, name: str, *, minimum: float | None = None, strict: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise ValueError(f"{name}: expected a finite number, got {value!r}")
    if minimum is not None and (value <= minimum if strict else value < minimum):
        raise ValueError(f"{name}: expected {'>' if strict else '>='} {minimum}, got {value!r}")
    return float(value)


@dataclass(frozen=True, eq=False)
class ViewState:
    """What the overlay shows of one tracked frame. Arrays are copied and made read-only.

    Frames: every position is in um (the simulator frame, y up, angles counter-clockwise);
    :func:`draw_overlay` converts them to pixels through the calibration.
    """

    pose_um: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    """(N, 3) robot poses: x um, y um, heading rad (CCW from +x). Rows of absent slots may be NaN."""
    slot_id: np.ndarray | None = None
    """(N,) int identity shown next to each robot (None: the row index)."""
    present: np.ndarray | None = None
    """(N,) bool: the robot is tracked now (None: all). Absent rows are not drawn."""
    overridden: np.ndarray | None = None
    """(N,) bool: the boundary override drives this robot (None: none). Highlighted."""
    spot_pos_um: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    """(S, 2) laser spot positions, um."""
    spot_power_uw: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """(S,) spot powers, uW (>= 0)."""
    spot_owner: np.ndarray | None = None
    """(S,) int row of ``pose_um`` each spot belongs to, -1 for none (None: all -1); with one row
    per robot slot this is ``SpotPattern.owner``."""
    rod_pose_um: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    """(R, 3) rod poses: centre X um, Y um, orientation phi rad (CCW from +x)."""
    rod_length_um: float | np.ndarray = 96.0
    """Rod length end to end, um: a scalar for all rods or (R,)."""
    fov_um: tuple[float, float, float, float] | None = None
    """Field of view (x_min, y_min, x_max, y_max) um, or None to draw none."""
    fov_margin_um: float = 0.0
    """Width of the boundary-override band inside the field of view, um (0: not drawn)."""
    action_index: int | None = None
    """Index of the current action period (None: no action running, no progress bar)."""
    action_time_s: float = 0.0
    """Time since the current action began, s (>= 0; the bar is full beyond the period)."""
    action_period_s: float = 10.0
    """Length of an action period, s (> 0)."""
    status_text: str = ""
    """Free text drawn top left, one line per ``\\n``."""

    def __post_init__(self):
        pose = _float_array(self.pose_um, "pose_um", (3,))
        n = len(pose)
        object.__setattr__(self, "pose_um", pose)
        for name, default in (("slot_id", np.arange(n)), ("present", np.ones(n, bool)),
                              ("overridden", np.zeros(n, bool))):
            object.__setattr__(self, name, _index_array(getattr(self, name), name, n, default))
        if not np.isfinite(pose[self.present]).all():
            raise ValueError("pose_um: present robots must have finite poses, got NaN or inf")
        spots = _float_array(self.spot_pos_um, "spot_pos_um", (2,))
        s = len(spots)
        power = _float_array(self.spot_power_uw, "spot_power_uw", ())
        if len(power) != s:
            raise ValueError(f"spot_power_uw: expected {s} powers (one per spot), got {len(power)}")
        if not (np.isfinite(spots).all() and np.isfinite(power).all() and (power >= 0).all()):
            raise ValueError("spot_pos_um / spot_power_uw: expected finite positions and "
                             "finite powers >= 0")
        owner = _index_array(self.spot_owner, "spot_owner", s, np.full(s, -1, np.int64))
        if s and (owner.min() < -1 or owner.max() >= n):
            raise ValueError(f"spot_owner: expected -1 or a robot row in [0, {n}), got "
                             f"values in [{owner.min()}, {owner.max()}]")
        object.__setattr__(self, "spot_pos_um", spots)
        object.__setattr__(self, "spot_power_uw", power)
        object.__setattr__(self, "spot_owner", owner)
        self._check_rods()
        self._check_fov_and_action()

    def _check_rods(self):
        rods = _float_array(self.rod_pose_um, "rod_pose_um", (3,))
        length = np.broadcast_to(np.asarray(self.rod_length_um, dtype=np.float64), (len(rods),))
        if not np.isfinite(rods).all():
            raise ValueError("rod_pose_um: expected finite poses, got NaN or inf")
        if not (np.isfinite(length).all() and (length > 0).all()):
            raise ValueError(f"rod_length_um: expected finite lengths > 0, got {self.rod_length_um!r}")
        object.__setattr__(self, "rod_pose_um", rods)
        object.__setattr__(self, "rod_length_um", np.array(length))

    def _check_fov_and_action(self):
        if self.fov_um is not None:
            if np.shape(self.fov_um) != (4,):
                raise ValueError(f"fov_um: expected (x_min, y_min, x_max, y_max), got {self.fov_um!r}")
            x0, y0, x1, y1 = (_finite(v, "fov_um") for v in self.fov_um)
            if not (x0 < x1 and y0 < y1):
                raise ValueError(f"fov_um: expected x_min < x_max and y_min < y_max, got {self.fov_um!r}")
            object.__setattr__(self, "fov_um", (x0, y0, x1, y1))
            margin = _finite(self.fov_margin_um, "fov_margin_um", minimum=0.0)
            if 2 * margin >= min(x1 - x0, y1 - y0):
                raise ValueError(f"fov_margin_um: {margin} leaves nothing inside the field of view")
        else:
            _finite(self.fov_margin_um, "fov_margin_um", minimum=0.0)
        if self.action_index is not None and (isinstance(self.action_index, bool)
                                              or not isinstance(self.action_index, numbers.Integral)):
            raise TypeError(f"action_index: expected an int or None, got {self.action_index!r}")
        _finite(self.action_time_s, "action_time_s", minimum=0.0)
        _finite(self.action_period_s, "action_period_s", minimum=0.0, strict=True)
        if not isinstance(self.status_text, str):
            raise TypeError(f"status_text: expected str, got {type(self.status_text).__name__}")


@dataclass(frozen=True)
class OverlayConfig:
    """How the overlay draws (sizes in um scale with the calibration, text with the frame)."""

    robot_radius_um: float = 3.0
    """Radius of a robot's ring, um (6 um spheres)."""
    heading_length_um: float = 6.0
    """Length of the heading tick from the robot centre, um."""
    spot_power_ref_uw: float = 2.7
    """Power drawn at the reference spot size, uW (the forward spot); disc area grows with power."""
    spot_radius_px: float = 3.0
    """Radius of a spot at the reference power in a 1024 px frame, px (scales with frame size)."""
    rod_width_um: float = 2.0
    """Drawn rod line width, um (thin, to keep robots along it visible)."""
    label_robots: bool = True
    """Draw slot ids and spot powers next to robots."""
    text_scale: float = 1.0
    """Multiplier of the text size (1: legible at 1024 x 1024)."""

    def __post_init__(self):
        for f in fields(self):
            if f.name != "label_robots":
                _finite(getattr(self, f.name), f.name, minimum=0.0, strict=True)
        if not isinstance(self.label_robots, bool):
            raise TypeError(f"label_robots: expected bool, got {self.label_robots!r}")


def _to_px(calibration, xy_um: np.ndarray) -> np.ndarray:
    """um (..., 2) -> px (..., 2) float64 through the calibration, with a shape check."""
    xy_px = np.asarray(calibration.um_to_px(np.asarray(xy_um, dtype=np.float64)), dtype=np.float64)
    if xy_px.shape != np.shape(xy_um):
        raise ValueError(f"calibration.um_to_px: expected shape {np.shape(xy_um)} back, got {xy_px.shape}")
    return xy_px


def _fixed(xy_px) -> tuple[int, int]:
    """A pixel position as cv2's fixed-point tuple (with ``shift=_SHIFT``)."""
    return tuple(int(v) for v in np.round(np.asarray(xy_px) * (1 << _SHIFT)))


def _fixed_all(values_px: np.ndarray) -> list:
    """Pixel values (n,) or (n, 2) in cv2's fixed point, as Python ints (lists of lists)."""
    return np.round(np.asarray(values_px) * (1 << _SHIFT)).astype(np.int64).tolist()


def _px_per_um(calibration, at_um: np.ndarray) -> float:
    """Mean image scale around ``at_um``, px per um, measured through the calibration."""
    step_um = 10.0
    probe_um = at_um + np.array([[0.0, 0.0], [step_um, 0.0], [0.0, step_um]])
    probe_px = _to_px(calibration, probe_um)
    return float(np.mean(np.linalg.norm(probe_px[1:] - probe_px[0], axis=1)) / step_um)


def scale_bar_um(px_per_um: float, width_px: int) -> float:
    """A round scale-bar length (1, 2 or 5 times a power of ten um) close to a fifth of the width."""
    if not (math.isfinite(px_per_um) and px_per_um > 0):
        raise ValueError(f"px_per_um: expected a finite number > 0, got {px_per_um!r}")
    target_um = width_px / 5.0 / px_per_um
    decade = 10.0 ** math.floor(math.log10(target_um))
    return min((m * decade for m in (1.0, 2.0, 5.0, 10.0)), key=lambda v: abs(math.log(v / target_um)))


def _text(img, text: str, org_px, scale: float, colour, thickness: int):
    """Text on a half-dark box so it reads on any background (org: bottom-left, px)."""
    org = (int(round(org_px[0])), int(round(org_px[1])))
    (tw, th), base = cv2.getTextSize(text, _TEXT_FONT, scale, thickness)
    pad = max(1, thickness)
    x0, y0 = max(org[0] - pad, 0), max(org[1] - th - pad, 0)
    x1, y1 = min(org[0] + tw + pad, img.shape[1]), min(org[1] + base + pad, img.shape[0])
    if x1 > x0 and y1 > y0:  # the shadow colour at 50%
        roi = img[y0:y1, x0:x1]
        np.right_shift(roi, 1, out=roi)
        roi += _HALF_SHADOW
    cv2.putText(img, text, org, _TEXT_FONT, scale, colour, thickness, cv2.LINE_AA)


def draw_overlay(frame, calibration, view_state: ViewState,
                 config: OverlayConfig = OverlayConfig()) -> np.ndarray:
    """Draw ``view_state`` over a camera frame -> a new BGR uint8 (H, W, 3) image.

    ``frame``: (H, W) grey or (H, W, 3) BGR, uint8 or uint16 (shown full scale to full scale;
    not modified). ``calibration``: anything with
    ``um_to_px(xy_um)`` mapping (..., 2) um to (..., 2) px (image x right, y down). Colours:
    :data:`COLOURS`. Spots are drawn last among the scene items so a spot is never hidden.
    """
    if not isinstance(view_state, ViewState):
        raise TypeError(f"view_state: expected a ViewState, got {type(view_state).__name__}")
    if not isinstance(config, OverlayConfig):
        raise TypeError(f"config: expected an OverlayConfig, got {type(config).__name__}")
    if isinstance(frame, np.ndarray) and frame.dtype == np.uint16:  # full scale to full scale
        frame = ((frame.astype(np.uint32) + 128) // 257).astype(np.uint8)
    img = _bgr_copy(frame, "frame")
    h, w = img.shape[:2]
    s = max(h, w) / 1024.0 * config.text_scale  # text and HUD scale: 1 at 1024 px
    _draw_fov(img, calibration, view_state, s)
    _draw_rods(img, calibration, view_state, config)
    _draw_robots(img, calibration, view_state, config, s)
    _draw_hud(img, calibration, view_state, s)
    return img


def _bgr_copy(frame, name: str, *, copy: bool = True) -> np.ndarray:
    """A grey or BGR uint8 image as BGR (a new array; BGR input as is when not ``copy``)."""
    img = as_bgr(frame, name)
    return np.array(img, order="C", copy=True) if copy and frame.ndim == 3 else img


def _draw_fov(img, calibration, vs: ViewState, s: float):
    if vs.fov_um is None:
        return
    x0, y0, x1, y1 = vs.fov_um
    rects_um = [(x0, y0, x1, y1, COLOURS["fov"], max(2, int(round(3 * s))))]
    if vs.fov_margin_um > 0:
        m = vs.fov_margin_um
        rects_um.append((x0 + m, y0 + m, x1 - m, y1 - m, COLOURS["margin"], 2))
    for ax, ay, bx, by, colour, thick in rects_um:
        corners_um = np.array([[ax, ay], [bx, ay], [bx, by], [ax, by]])
        corners_px = _to_px(calibration, corners_um)  # a polygon: the calibration may rotate
        pts = np.round(corners_px * (1 << _SHIFT)).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(img, [pts], True, colour, thick, cv2.LINE_AA, _SHIFT)


def _draw_rods(img, calibration, vs: ViewState, config: OverlayConfig):
    if not len(vs.rod_pose_um):
        return
    centre_um = vs.rod_pose_um[:, :2]
    half_um = 0.5 * vs.rod_length_um[:, None] * np.stack(
        [np.cos(vs.rod_pose_um[:, 2]), np.sin(vs.rod_pose_um[:, 2])], axis=1)
    ends_px = _to_px(calibration, np.stack([centre_um + half_um, centre_um - half_um], axis=1))
    centre_px = _to_px(calibration, centre_um)
    width_px = max(2, int(round(config.rod_width_um * _px_per_um(calibration, centre_um[0]))))
    for (a_px, b_px), c_px in zip(ends_px, centre_px):
        cv2.line(img, _fixed(a_px), _fixed(b_px), COLOURS["rod"], width_px, cv2.LINE_AA, _SHIFT)
        cv2.circle(img, _fixed(c_px), (width_px + 2) << _SHIFT, COLOURS["rod"], -1, cv2.LINE_AA, _SHIFT)


def _draw_robots(img, calibration, vs: ViewState, config: OverlayConfig, s: float):
    rows = np.flatnonzero(vs.present)
    pose_um = vs.pose_um[rows]
    heading_um = np.stack([np.cos(pose_um[:, 2]), np.sin(pose_um[:, 2])], axis=1)
    # centre, ring edge and heading tip per robot, in one conversion: (n, 3, 2)
    probe_um = np.stack([pose_um[:, :2], pose_um[:, :2] + [config.robot_radius_um, 0.0],
                         pose_um[:, :2] + config.heading_length_um * heading_um], axis=1)
    probe_px = _to_px(calibration, probe_um)
    # true to scale, but never smaller than legible; the tick keeps its direction in px
    radius_px = np.maximum(np.linalg.norm(probe_px[:, 1] - probe_px[:, 0], axis=1), 6.0 * s)
    tick_px = probe_px[:, 2] - probe_px[:, 0]
    tick_len_px = np.linalg.norm(tick_px, axis=1, keepdims=True)
    tip_all_px = probe_px[:, 0] + tick_px * np.maximum(1.0, 2.0 * radius_px[:, None]
                                                        / np.maximum(tick_len_px, 1e-9))
    thick = max(1, int(round(2 * s)))
    # cv2's fixed-point coordinates for all robots at once (per-item rounding costs more)
    centre_fx = _fixed_all(probe_px[:, 0])
    tip_fx = _fixed_all(tip_all_px)
    ring_fx = _fixed_all(radius_px)
    over_fx = _fixed_all(radius_px + 3 * thick)
    for k, i in enumerate(rows):
        c = tuple(centre_fx[k])
        if vs.overridden[i]:
            cv2.circle(img, c, over_fx[k], COLOURS["overridden"], 2 * thick, cv2.LINE_AA, _SHIFT)
        cv2.circle(img, c, ring_fx[k], COLOURS["robot"], thick, cv2.LINE_AA, _SHIFT)
        cv2.line(img, c, tuple(tip_fx[k]), COLOURS["heading"], thick, cv2.LINE_AA, _SHIFT)
    _draw_spots(img, calibration, vs, config, s)
    if config.label_robots:
        _draw_labels(img, vs, rows, probe_px[:, 0], radius_px, s)


def _draw_spots(img, calibration, vs: ViewState, config: OverlayConfig, s: float):
    if not len(vs.spot_pos_um):
        return
    spot_px = _to_px(calibration, vs.spot_pos_um)
    # disc area proportional to power, so the brighter spot of a turn is visibly the bigger one
    r_px = config.spot_radius_px * s * np.sqrt(vs.spot_power_uw / config.spot_power_ref_uw)
    for p_fx, r_fx in zip(_fixed_all(spot_px), _fixed_all(np.maximum(r_px, 1.5))):
        cv2.circle(img, tuple(p_fx), r_fx, COLOURS["spot"], -1, cv2.LINE_AA, _SHIFT)


def _draw_labels(img, vs: ViewState, rows, centre_px, radius_px, s: float):
    scale, thick = 0.5 * s, max(1, int(round(1.2 * s)))
    line_px = 16 * s
    x_all = (centre_px[:, 0] + radius_px + 3 * s).tolist()
    y_all = (centre_px[:, 1] - radius_px).tolist()
    powers = [[] for _ in range(len(vs.pose_um))]
    for owner, p in zip(vs.spot_owner.tolist(), vs.spot_power_uw.tolist()):
        if owner >= 0:
            powers[owner].append(p)
    for x_px, y_px, i in zip(x_all, y_all, rows.tolist()):
        _text(img, str(int(vs.slot_id[i])), (x_px, y_px), scale, COLOURS["label"], thick)
        if powers[i]:
            text = "/".join(f"{p:.1f}" for p in powers[i]) + " uW"
            _text(img, text, (x_px, y_px + line_px), 0.85 * scale, COLOURS["power"], thick)


def _draw_hud(img, calibration, vs: ViewState, s: float):
    h, w = img.shape[:2]
    scale, thick = 0.6 * s, max(1, int(round(1.5 * s)))
    line_px = 26 * s
    pad_px = 12 * s
    y_px = pad_px + 18 * s
    for line in vs.status_text.splitlines():
        _text(img, line, (pad_px, y_px), scale, COLOURS["text"], thick)
        y_px += line_px
    # progress bar along the bottom edge
    bar_h = max(4, int(round(10 * s)))
    bar_y1 = int(round(h - pad_px))
    bar_y0 = bar_y1 - bar_h
    bar_x0, bar_x1 = int(round(pad_px)), int(round(w * 0.6))
    if vs.action_index is not None:
        frac = min(vs.action_time_s / vs.action_period_s, 1.0)
        cv2.rectangle(img, (bar_x0, bar_y0), (bar_x1, bar_y1), COLOURS["progress_bg"], -1)
        fill_x = bar_x0 + int(round(frac * (bar_x1 - bar_x0)))
        if fill_x > bar_x0:
            cv2.rectangle(img, (bar_x0, bar_y0), (fill_x, bar_y1), COLOURS["progress"], -1)
        label = (f"action {vs.action_index}   {vs.action_time_s:.1f} / "
                 f"{vs.action_period_s:.1f} s")
        _text(img, label, (bar_x0, bar_y0 - 8 * s), scale, COLOURS["text"], thick)
    # scale bar bottom right, its length measured through the calibration at the view's centre
    if vs.fov_um is not None:
        x0, y0, x1, y1 = vs.fov_um
        at_um = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
    elif len(vs.pose_um[vs.present]):
        at_um = vs.pose_um[vs.present, :2].mean(axis=0)
    else:
        at_um = np.zeros(2)
    px_per_um = _px_per_um(calibration, at_um)
    length_um = scale_bar_um(px_per_um, w)
    length_px = length_um * px_per_um
    sb_x1 = w - pad_px
    sb_x0 = sb_x1 - length_px
    cv2.rectangle(img, _fixed((sb_x0, bar_y0)), _fixed((sb_x1, bar_y1)), COLOURS["text"], -1,
                  cv2.LINE_8, _SHIFT)
    label = f"{length_um:g} um"
    (tw, _), _ = cv2.getTextSize(label, _TEXT_FONT, scale, thick)
    _text(img, label, ((sb_x0 + sb_x1 - tw) / 2, bar_y0 - 8 * s), scale, COLOURS["text"], thick)


# --------------------------------------------------------------------------- live web page

STATUS_FIELDS: tuple[tuple[str, str, str, str], ...] = (
    ("frame_rate_hz", "frame rate", "Hz", "float"),
    ("tracking_latency_ms", "tracking latency", "ms", "float"),
    ("control_latency_ms", "control latency", "ms", "float"),
    ("robots_tracked", "robots tracked", "", "count"),
    ("robots_lost", "robots lost", "", "count"),
    ("robots_new", "robots new", "", "count"),
    ("robots_overridden", "robots overridden", "", "count"),
    ("laser_duty", "laser duty", "%", "fraction"),
    ("action_index", "action", "", "count"),
    ("laser_on", "laser", "", "bool"),
    ("rig_time_s", "rig time", "s", "float"),
    ("last_warning", "last warning", "", "text"),
)
"""The status keys :meth:`LiveView.publish` accepts: (key, label, unit, kind). Kinds: "float" a
finite number or None, "count" an int >= 0 or None, "fraction" a number in [0, 1] shown as a
percentage, "bool" True/False, "text" a string (None: none). Any key may be left out."""

_STATUS_KINDS = {key: kind for key, _, _, kind in STATUS_FIELDS}
_HOSTNAME = re.compile(r"^(?=.{1,253}$)[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
                       r"(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*$")


@dataclass(frozen=True)
class LiveViewConfig:
    """Where and how the live page is served."""

    host: str = "127.0.0.1"
    """Address to bind: an IP literal or host name. The default keeps the page on this machine;
    "0.0.0.0" shows it to the whole network (the page has no authentication)."""
    port: int = 0
    """TCP port, 0 to let the system pick a free one (read it back from ``LiveView.url``)."""
    jpeg_quality: int = 80
    """JPEG quality of the stream, 1-100."""
    max_connections: int = 8
    """Most simultaneous connections (streams, page loads, status polls); more are refused."""
    status_poll_s: float = 0.5
    """How often the page asks for the status, s."""
    client_timeout_s: float = 5.0
    """A client that takes longer to read a frame or send a request is dropped, s."""
    title: str = "swarm_rl live view"
    """Title of the page."""

    def __post_init__(self):
        if not isinstance(self.host, str) or not self.host:
            raise ValueError(f"host: expected a non-empty IP address or host name, got {self.host!r}")
        try:
            ipaddress.ip_address(self.host)
        except ValueError:
            if not _HOSTNAME.match(self.host):
                raise ValueError(f"host: expected an IP address or host name, got {self.host!r}") from None
        for name, lo, hi in (("port", 0, 65535), ("jpeg_quality", 1, 100),
                             ("max_connections", 1, 1024)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or not lo <= v <= hi:
                raise ValueError(f"{name}: expected an int in [{lo}, {hi}], got {v!r}")
        _finite(self.status_poll_s, "status_poll_s", minimum=0.02)
        _finite(self.client_timeout_s, "client_timeout_s", minimum=0.0, strict=True)
        if not isinstance(self.title, str):
            raise TypeError(f"title: expected str, got {type(self.title).__name__}")


def _status_value(key: str, value):
    """Check one status value against its kind; returns it as a JSON-ready Python value."""
    kind = _STATUS_KINDS.get(key)
    if kind is None:
        raise ValueError(f"status: unknown key {key!r}; expected some of {list(_STATUS_KINDS)}")
    if isinstance(value, np.generic):
        value = value.item()
    if kind == "bool":
        if not isinstance(value, bool):
            raise TypeError(f"status[{key!r}]: expected bool, got {value!r}")
        return value
    if value is None:
        return None
    if kind == "text":
        if not isinstance(value, str):
            raise TypeError(f"status[{key!r}]: expected str or None, got {type(value).__name__}")
        return value[:500]  # bounded: one warning line, not a log
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"status[{key!r}]: expected a number or None, got {value!r}")
    if kind == "count":
        if not isinstance(value, numbers.Integral) or value < 0:
            raise ValueError(f"status[{key!r}]: expected an int >= 0, got {value!r}")
        return int(value)
    if not math.isfinite(value):
        return None  # NaN means "not measured yet"; JSON has no NaN
    if kind == "fraction" and not 0.0 <= value <= 1.0:
        raise ValueError(f"status[{key!r}]: expected a fraction in [0, 1], got {value!r}")
    return float(value)


class _Server(ThreadingHTTPServer):
    """A threading HTTP server with a bounded number of connections that it can cut on close."""

    daemon_threads = False
    block_on_close = True  # server_close() joins the handler threads

    def __init__(self, address, handler, view: LiveView, family):
        self.address_family = family
        self.view = view
        self._slots = threading.BoundedSemaphore(view.config.max_connections)
        self._open_lock = threading.Lock()
        self._open: set[socket.socket] = set()
        super().__init__(address, handler)

    def server_bind(self):
        # HTTPServer.server_bind looks the host name up (getfqdn), which can stall on a bad DNS.
        socketserver.TCPServer.server_bind(self)
        self.server_name, self.server_port = str(self.server_address[0]), self.server_address[1]

    def process_request(self, request, client_address):
        if not self._slots.acquire(blocking=False):
            log.warning("live view: refused a connection from %s (max_connections=%d)",
                        client_address, self.view.config.max_connections)
            self.shutdown_request(request)
            return
        with self._open_lock:
            self._open.add(request)
        try:
            super().process_request(request, client_address)
        except Exception:
            self._release(request)
            raise

    def process_request_thread(self, request, client_address):
        try:
            super().process_request_thread(request, client_address)
        finally:
            self._release(request)

    def _release(self, request):
        with self._open_lock:
            if request in self._open:
                self._open.discard(request)
                self._slots.release()

    def cut_connections(self):
        """Shut every open client socket, waking handlers blocked on a read or a write."""
        with self._open_lock:
            for sock in list(self._open):
                try:
                    sock.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass  # already closed by the client


_PART_HEAD = b"--frame\r\nContent-Type: image/jpeg\r\n\r\n"
"""A boundary and the headers of the part that follows (multipart/x-mixed-replace)."""


class _Handler(BaseHTTPRequestHandler):
    server: _Server
    protocol_version = "HTTP/1.0"  # one request per connection: nothing lingers after a poll

    def setup(self):
        self.timeout = self.server.view.config.client_timeout_s
        super().setup()

    def log_message(self, format, *args):  # noqa: A002 (the stdlib's name)
        log.debug("live view %s: " + format, self.client_address[0], *args)

    def do_GET(self):
        path = self.path.split("?", 1)[0]
        view = self.server.view
        if path in ("/", "/index.html"):
            self._send(HTTPStatus.OK, "text/html; charset=utf-8", view._page)
        elif path == "/status.json":
            self._send(HTTPStatus.OK, "application/json", view._status_json())
        elif path == "/stream.mjpg":
            self._stream()
        else:
            self._send(HTTPStatus.NOT_FOUND, "text/plain; charset=utf-8", b"not found\n")

    def _send(self, code, content_type: str, body: bytes):
        self.send_response(code)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        self.wfile.write(body)

    def _stream(self):
        view = self.server.view
        view._stream_enter()
        try:
            self.send_response(HTTPStatus.OK)
            self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(_PART_HEAD)
            seq = -1
            while True:
                item = view._next_jpeg(after=seq)
                if item is None:  # closing
                    break
                seq, jpeg = item
                # Chromium shows a part only once the next part's headers are complete, so each
                # JPEG is followed at once by the next boundary and headers (hence no
                # Content-Length: parts are delimited by the boundary alone)
                self.wfile.write(jpeg + b"\r\n" + _PART_HEAD)
        except OSError:  # client left, timed out, or close() cut the socket
            pass
        finally:
            view._stream_leave()


class LiveView:
    """A local web page showing the overlaid frames as an MJPEG stream, and a status panel.

    ``/`` the page, ``/stream.mjpg`` the stream (multipart/x-mixed-replace of JPEGs),
    ``/status.json`` the last published status. Serving runs in background threads; the control
    loop calls :meth:`publish`, which only swaps the latest frame into a slot: JPEG encoding runs
    in a thread of its own, only while someone watches, and slow clients skip frames.
    Use as a context manager or call :meth:`close`.
    """

    def __init__(self, config: LiveViewConfig = LiveViewConfig()):
        if not isinstance(config, LiveViewConfig):
            raise TypeError(f"config: expected a LiveViewConfig, got {type(config).__name__}")
        self.config = config
        self._cond = threading.Condition()
        self._closing = False
        self._frame: np.ndarray | None = None
        self._frame_seq = 0
        self._jpeg = _encode(_placeholder(), config.jpeg_quality)
        self._jpeg_seq = 0  # the placeholder, until the first published frame is encoded
        self._frame_size: tuple[int, int] | None = None
        self._frames_encoded = 0
        self._status: dict = {}
        self._stream_clients = 0
        self._page = _page_html(config).encode()
        try:
            family = socket.AF_INET6 if ipaddress.ip_address(config.host).version == 6 else socket.AF_INET
        except ValueError:  # a host name
            family = socket.AF_INET
        try:
            self._server = _Server((config.host, config.port), _Handler, self, family)
        except OSError as exc:
            raise OSError(f"live view: cannot listen on {config.host}:{config.port}: {exc}") from exc
        host, port = self._server.server_address[:2]
        if not (config.host == "localhost" or _is_loopback(config.host)):
            log.warning("live view: bound to %s, reachable from other machines (no authentication)",
                        config.host)
        self.url = f"http://{f'[{host}]' if ':' in host else host}:{port}/"
        """The page's address (with the port the system picked when ``port`` was 0)."""
        self._encoder = threading.Thread(target=self._encode_loop, name="live-view-encoder", daemon=True)
        self._serving = threading.Thread(target=self._server.serve_forever, kwargs={"poll_interval": 0.1},
                                         name="live-view-server", daemon=True)
        self._encoder.start()
        self._serving.start()
        log.info("live view at %s", self.url)

    def publish(self, frame_bgr: np.ndarray | None, status: Mapping | None = None) -> None:
        """Hand over the newest frame (H, W, 3) BGR or (H, W) grey uint8, and the status.

        Returns at once (a copy and a swap): a frame nobody has fetched yet is replaced.
        ``frame_bgr`` None updates only the status; ``status`` None keeps the last one.
        ``status`` keys: :data:`STATUS_FIELDS`; it replaces the previous status as a whole.
        """
        if self._closing:
            raise RuntimeError("live view: publish() after close()")
        if frame_bgr is not None:
            if not isinstance(frame_bgr, np.ndarray) or frame_bgr.dtype != np.uint8 or not (
                    (frame_bgr.ndim == 2 or (frame_bgr.ndim == 3 and frame_bgr.shape[2] == 3))
                    and frame_bgr.size):
                raise ValueError("frame_bgr: expected a non-empty (H, W, 3) or (H, W) uint8 array, got "
                                 f"{getattr(frame_bgr, 'dtype', type(frame_bgr).__name__)} "
                                 f"{getattr(frame_bgr, 'shape', '')}")
            frame_bgr = frame_bgr.copy()  # the loop may reuse its buffer
        if status is not None:
            if not isinstance(status, Mapping):
                raise TypeError(f"status: expected a mapping, got {type(status).__name__}")
            status = {str(k): _status_value(k, v) for k, v in status.items()}
        with self._cond:
            if frame_bgr is not None:
                self._frame = frame_bgr
                self._frame_seq += 1
                self._frame_size = (frame_bgr.shape[1], frame_bgr.shape[0])
            if status is not None:
                self._status = status
            self._cond.notify_all()

    def close(self) -> None:
        """Stop serving: wake and end the stream handlers, close every socket, join the threads."""
        with self._cond:
            if self._closing:
                return
            self._closing = True
            self._cond.notify_all()
        self._server.shutdown()          # serve_forever returns
        self._server.cut_connections()   # handlers blocked on a slow client wake up
        self._server.server_close()      # listening socket closed, handler threads joined
        self._encoder.join()
        self._serving.join()
        log.info("live view at %s closed", self.url)

    @property
    def closed(self) -> bool:
        return self._closing

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- internals shared with the handler and encoder threads

    def _status_json(self) -> bytes:
        with self._cond:
            body = {"status": dict(self._status), "view": {
                "frames_published": self._frame_seq, "frames_encoded": self._frames_encoded,
                "stream_clients": self._stream_clients,
                "frame_size": None if self._frame_size is None else list(self._frame_size)}}
        return json.dumps(body, allow_nan=False).encode()

    def _stream_enter(self):
        with self._cond:
            self._stream_clients += 1
            self._cond.notify_all()  # the encoder may have a frame waiting for a viewer

    def _stream_leave(self):
        with self._cond:
            self._stream_clients -= 1

    def _next_jpeg(self, after: int):
        """Block until a JPEG newer than ``after`` exists -> (seq, bytes); None when closing."""
        with self._cond:
            # the placeholder only while nothing was published: else wait for the first frame
            while not self._closing and (self._jpeg_seq <= after
                                         or (self._jpeg_seq == 0 and self._frame_seq > 0)):
                self._cond.wait()
            return None if self._closing else (self._jpeg_seq, self._jpeg)

    def _encode_loop(self):
        quality = self.config.jpeg_quality
        while True:
            with self._cond:
                while not self._closing and not (self._stream_clients and self._frame_seq > self._jpeg_seq):
                    self._cond.wait()
                if self._closing:
                    return
                frame, seq = self._frame, self._frame_seq
            try:
                jpeg = _encode(frame, quality)
            except Exception:  # never let one bad frame stop the stream
                log.exception("live view: JPEG encoding failed; frame %d dropped", seq)
                jpeg = None
            with self._cond:
                if jpeg is not None:
                    self._jpeg = jpeg
                    self._frames_encoded += 1
                self._jpeg_seq = seq  # a failed frame is skipped, not retried
                self._cond.notify_all()


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name other than localhost
        return False


def _encode(frame: np.ndarray, quality: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError(f"cv2.imencode failed on a {frame.dtype} {frame.shape} frame")
    return buf.tobytes()


def _placeholder() -> np.ndarray:
    """The frame served before the first publish: 640 x 480, dark, saying so."""
    img = np.full((480, 640, 3), 40, np.uint8)
    _text(img, "waiting for frames", (170, 250), 1.0, COLOURS["text"], 2)
    return img


def _page_html(config: LiveViewConfig) -> str:
    fields_js = json.dumps([{"key": k, "label": l, "unit": u, "kind": kind}
                            for k, l, u, kind in STATUS_FIELDS]).replace("</", "<\\/")
    rows = "\n".join(f'<tr><th>{html.escape(label)}</th><td id="f-{key}">–</td></tr>'
                     for key, label, _, _ in STATUS_FIELDS)
    title = html.escape(config.title)
    return _PAGE.replace("{TITLE}", title).replace("{ROWS}", rows).replace(
        "{FIELDS}", fields_js).replace("{POLL_MS}", str(int(round(config.status_poll_s * 1000))))


_PAGE = """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{TITLE}</title>
<style>
body { margin: 0; background: #111; color: #eee; font: 15px/1.4 sans-serif; display: flex; }
#video { flex: 1; padding: 8px; } #video img { max-width: 100%; max-height: 96vh; }
#panel { width: 22em; padding: 8px 12px; background: #1c1c1c; }
th { text-align: left; font-weight: normal; color: #aaa; padding-right: 1em; }
td { font-variant-numeric: tabular-nums; } #f-last_warning { color: #fc6; }
.on { color: #fff; background: #c00; padding: 0 .4em; font-weight: bold; }
#conn.lost { color: #f66; }
</style></head><body>
<div id="video"><img id="stream" alt="live stream"></div>
<div id="panel"><h3>{TITLE}</h3><table id="status">
{ROWS}
</table><p id="conn">connecting…</p></div>
<script>
const FIELDS = {FIELDS};
const POLL_MS = {POLL_MS};
function show(f, v) {
  if (v === undefined || v === null) return "–";
  if (f.kind === "bool") return v ? "ON" : "off";
  if (f.kind === "fraction") return (100 * v).toFixed(1) + " %";
  if (f.kind === "float") return v.toFixed(1) + (f.unit ? " " + f.unit : "");
  return String(v);
}
async function poll() {
  const conn = document.getElementById("conn");
  try {
    const r = await fetch("/status.json", {cache: "no-store"});
    const d = await r.json();
    for (const f of FIELDS) {
      const cell = document.getElementById("f-" + f.key), v = d.status[f.key];
      cell.textContent = show(f, v);  // text, never markup: a warning cannot inject HTML
      cell.className = (f.kind === "bool" && v) ? "on" : "";
    }
    conn.textContent = "frames " + d.view.frames_published; conn.className = "";
  } catch (e) {
    conn.textContent = "no connection to the rig"; conn.className = "lost";
  }
  setTimeout(poll, POLL_MS);
}
const img = document.getElementById("stream");
img.onerror = () => setTimeout(() => { img.src = "/stream.mjpg?t=" + Date.now(); }, 2000);
// the stream never ends: started after "load", it does not hold the page in "loading"
window.addEventListener("load", () => { img.src = "/stream.mjpg"; });
poll();
</script></body></html>
"""


# --------------------------------------------------------------------------- the run's video

class VideoRecorder(Mp4Writer):
    """The run's video: overlaid BGR frames into an MPEG-4 file (a :class:`swarm_rl.mp4.Mp4Writer`).

    The file is opened at the first frame (its size sets the video's); every frame must have
    that size; an odd width or height gets one black column or row (MPEG-4 needs even sizes).
    An existing file is an error unless ``overwrite``; the folder must exist. :meth:`close`
    finalises the file (context manager); without any frame no file is written.
    """

    def __init__(self, path: str | os.PathLike, fps: float, *, overwrite: bool = False):
        if Path(path).suffix.lower() not in (".mp4", ".m4v", ".mov"):
            raise ValueError(f"path: expected an .mp4 (or .m4v/.mov) file for mp4v, got {str(path)!r}")
        super().__init__(path, fps, overwrite=overwrite, colour="bgr")

    def write(self, frame_bgr: np.ndarray) -> None:
        """Append one (H, W, 3) BGR uint8 frame (or (H, W) grey, stored as BGR)."""
        super().write(frame_bgr)
