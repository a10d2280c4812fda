"""Tracking: Janus robots and rods found in bright-field frames, and their identities over time.

:func:`detect` turns one grayscale frame into positions and orientations in um (through a
:class:`~swarm_rl.rigs.calibration.Calibration`); :class:`Tracker` links detections frame to
frame into a fixed slot table that the rig's control loop and the policy read.
"""

from __future__ import annotations

import functools
import math
import threading
import warnings
from dataclasses import dataclass, field, fields

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from swarm_rl.rigs.calibration import Calibration

__all__ = ["TrackingConfig", "Detections", "detect", "Tracker", "TrackState", "TrackEvent",
           "TrackingWarning"]


class TrackingWarning(UserWarning):
    """A frame or a detection the tracker does not trust (dark, saturated, bubble, rod at the
    edge, more robots than slots, an ambiguous link)."""


@dataclass(frozen=True)
class TrackingConfig:
    """How :func:`detect` reads a frame. Sizes are physical (um); the calibration gives px."""

    robot_diameter_um: float = 6.0
    """Diameter of a robot, um."""
    rod_length_um: float = 100.0
    """Length of a rod, um (used to recognise rods; their centre does not depend on it)."""
    rod_width_um: float = 6.0
    """Width of a rod, um."""
    cap_trails: bool = True
    """Whether the dark carbon cap trails the motion: the heading then points from the cap's
    centre through the sphere's centre. False: the heading points towards the cap. A property
    of the particles (which side the laser-heated cap pushes); check it once per batch of
    particles by driving one robot forward and watching which half leads."""
    background_degree: int = 4
    """Total degree of the 2-D polynomial fitted to the illumination (flat-field), 0-6."""
    background_block_px: int = 16
    """Block size of the low-resolution image the illumination is fitted on, px."""
    min_score: float = 0.4
    """Matched-filter score a candidate needs (1 = the generic robot's own score)."""
    min_cap_contrast: float = 0.15
    """Darkness difference between the capped and the uncapped half (fractions of the local
    background) a robot needs; also what a confident orientation needs."""
    min_body_contrast: float = 0.03
    """Mean brightening of the uncapped half over the background a robot needs (bright-field
    silica is brighter than the background; set it below -1 to switch the test off)."""
    min_match: float = 0.6
    """Normalised correlation with the robot template a detection needs, in [-1, 1]."""
    deblend_passes: int = 2
    """Passes that subtract the robots found so far and look for more in the residual (finds
    robots hidden in packed clusters; 0 = one pass)."""
    rod_threshold: float = 0.15
    """Darkness (1 - I / background) above which a pixel may belong to a rod."""
    min_quality: float = 0.5
    """Detections below this quality (0-1) are reported with a TrackingWarning."""
    bubble_area_robots: float = 12.0
    """A dark region larger than this many robot areas that is not rod-shaped is a bubble or
    debris: robots on or next to it are flagged low quality."""
    defocus_sigma_um: float = 0.0
    """Standard deviation of the frame's Gaussian blur (defocus and optics), um, as the
    synthetic camera's ``defocus_sigma_um``. 0: the generic look of a robot in focus (a blur of
    one pixel). A larger blur widens the fit template and the matched filter's kernels to
    match, and the cap and body tests expect what that blurred template shows; blurs under one
    pixel are taken as one pixel. When a frame's robots look more blurred than this setting
    assumes, the frame gets a TrackingWarning naming the blur to set."""

    def __post_init__(self) -> None:
        v = self.defocus_sigma_um
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (0 <= v <= 50 and math.isfinite(v)):
            raise ValueError(f"TrackingConfig.defocus_sigma_um must be a number in [0, 50] um, got {v!r}")
        for name in ("robot_diameter_um", "rod_length_um", "rod_width_um", "bubble_area_robots"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (v > 0 and math.isfinite(v)):
                raise ValueError(f"TrackingConfig.{name} must be a positive number, got {v!r}")
        for name, lo, hi in (("min_score", 0.0, 2.0), ("min_cap_contrast", 0.0, 2.0),
                             ("rod_threshold", 0.0, 1.0), ("min_quality", 0.0, 1.0),
                             ("min_match", -1.0, 1.0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (lo <= v <= hi):
                raise ValueError(f"TrackingConfig.{name} must be in [{lo}, {hi}], got {v!r}")
        v = self.min_body_contrast
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"TrackingConfig.min_body_contrast must be a finite number, got {v!r}")
        for name, lo, hi in (("background_degree", 0, 6), ("background_block_px", 4, 256),
                             ("deblend_passes", 0, 5)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not (lo <= v <= hi):
                raise ValueError(f"TrackingConfig.{name} must be an int in [{lo}, {hi}], got {v!r}")
        if not isinstance(self.cap_trails, bool):
            raise TypeError(f"TrackingConfig.cap_trails must be a bool, got {self.cap_trails!r}")

    @classmethod
    def option_names(cls) -> list[str]:
        return [f.name for f in fields(cls)]


@dataclass
class Detections:
    """What one frame shows, in the um frame of the calibration.

    Attributes:
        robots_um: (K, 3) float64 x_um, y_um, theta_rad (heading, CCW, (-pi, pi]).
        robot_quality: (K,) float64 in [0, 1]; below ``min_quality`` the detection is doubtful
            (a weak cap, a partly hidden disc, next to a bubble or the frame edge).
        rods_um: (R, 3) float64 X_um, Y_um, phi_rad (axis angle modulo pi, in [0, pi)).
        rod_quality: (R,) float64 in [0, 1] (low: the rod leaves the field or is hidden).
        robots_px: (K, 2) x_px, y_px of the robots (for drawing; control uses ``robots_um``).
        warnings: the messages issued for this frame.
        blur_um: the Gaussian blur (standard deviation, um) the frame's isolated robots show, read
            against blurred templates on frames searched as a whole (NaN on other frames or with
            fewer than three isolated robots; one pixel for any sharper frame): the focus check
            behind the defocus warning (see ``TrackingConfig.defocus_sigma_um``).
    """

    robots_um: np.ndarray
    robot_quality: np.ndarray
    rods_um: np.ndarray
    rod_quality: np.ndarray
    robots_px: np.ndarray
    warnings: tuple[str, ...] = ()
    blur_um: float = math.nan

    @classmethod
    def empty(cls, messages: tuple[str, ...] = ()) -> "Detections":
        return cls(np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3)), np.zeros(0), np.zeros((0, 2)),
                   messages)


# ====================================================================================== frames
def _as_frame(frame, work: "_Buffers | None" = None) -> tuple[np.ndarray, float | None]:
    """Validate a frame -> (float32 (H, W), full scale of its dtype or None for floats); an
    integer frame is converted into ``work``'s buffer, if given."""
    if not isinstance(frame, np.ndarray):
        raise TypeError(f"frame must be a numpy array (H, W), got {type(frame).__name__}")
    if frame.ndim != 2:
        hint = " (convert colour frames with cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY))" if frame.ndim == 3 else ""
        raise ValueError(f"frame must be a 2-D grayscale image (H, W), got shape {frame.shape}{hint}")
    if frame.size == 0:
        raise ValueError(f"frame is empty (shape {frame.shape})")
    if frame.dtype == np.uint8:
        full = 255.0
    elif frame.dtype == np.uint16:
        full = 65535.0
    elif frame.dtype in (np.float32, np.float64):
        full = None
    else:
        raise TypeError(f"frame dtype must be uint8, uint16, float32 or float64, got {frame.dtype}")
    if work is not None and frame.dtype != np.float32:
        img = work.get("img", frame.shape)
        np.copyto(img, frame, casting="unsafe")  # (as astype: exact for uint8 and uint16)
    else:
        img = frame.astype(np.float32, copy=False)
    if full is None and not np.isfinite(img).all():
        bad = int((~np.isfinite(img)).sum())
        raise ValueError(f"frame contains {bad} NaN or inf pixels")
    return img, full


@functools.lru_cache(maxsize=8)
def _poly_basis(h: int, w: int, gh: int, gw: int, deg: int) -> np.ndarray:
    """(gh * gw, terms) monomials x^i y^j, i + j <= deg, at the block centres in [-1, 1]."""
    yc = ((np.arange(gh) + 0.5) * h / gh - 0.5 - (h - 1) / 2) / max((h - 1) / 2, 1)
    xc = ((np.arange(gw) + 0.5) * w / gw - 0.5 - (w - 1) / 2) / max((w - 1) / 2, 1)
    yy, xx = np.meshgrid(yc, xc, indexing="ij")
    basis = np.stack([(xx ** i * yy ** j).ravel() for i in range(deg + 1) for j in range(deg + 1 - i)], -1)
    basis.setflags(write=False)
    return basis


@functools.lru_cache(maxsize=8)
def _poly_gram(h: int, w: int, gh: int, gw: int, deg: int) -> np.ndarray:
    """(terms, terms) the Gram matrix of :func:`_poly_basis` over all the blocks, regularised."""
    basis = _poly_basis(h, w, gh, gw, deg)
    gram = basis.T @ basis + 1e-9 * np.eye(basis.shape[1])
    gram.setflags(write=False)
    return gram


def _background(img: np.ndarray, cfg: TrackingConfig, dst: np.ndarray | None = None) -> np.ndarray | None:
    """Smooth illumination (H, W) float32: a polynomial fitted to a block-averaged image with
    outlier rejection (robots and rods are the outliers), written into ``dst`` if given. None
    when no fit is possible."""
    h, w = img.shape
    b = cfg.background_block_px
    gh, gw = max(h // b, 1), max(w // b, 1)
    low = cv2.resize(img, (gw, gh), interpolation=cv2.INTER_AREA).astype(np.float64).ravel()
    deg = cfg.background_degree if gh * gw >= 3 * (cfg.background_degree + 1) ** 2 else 0
    basis = _poly_basis(h, w, gh, gw, deg)
    keep = np.ones(len(low), bool)
    coef = None
    floor = 1e-9 * abs(np.median(low))  # the residuals' spread is never taken below this
    # the normal equations of the blocks kept: those of all the blocks minus the outliers' few
    gram = _poly_gram(h, w, gh, gw, deg)
    rhs_all = basis.T @ low
    for _ in range(4):
        if keep.sum() < basis.shape[1] + 2:
            break
        out = np.flatnonzero(~keep)
        bo = basis[out]
        coef = np.linalg.solve(gram - bo.T @ bo, rhs_all - bo.T @ low[out])
        res = low - basis @ coef
        mad = np.median(np.abs(res[keep])) * 1.4826 + floor
        new_keep = np.abs(res) < 3.0 * mad
        if np.array_equal(new_keep, keep):
            break  # the same blocks again: the same fit
        keep = new_keep
    if coef is None:
        return None
    # evaluate on the block grid, then interpolate: the polynomial is smooth on that scale
    bg_low = (basis @ coef).reshape(gh, gw).astype(np.float32)
    return cv2.resize(bg_low, (w, h), dst=dst, interpolation=cv2.INTER_LINEAR)


# ====================================================================================== detect
def detect(frame, calibration: Calibration, config: TrackingConfig | None = None) -> Detections:
    """Find the robots and rods in one frame.

    Args:
        frame: (H, W) uint8, uint16 or finite float grayscale image.
        calibration: px <-> um transform of the camera.
        config: detection settings (default :class:`TrackingConfig`).

    Returns :class:`Detections`. Frames that cannot be read (black, saturated, constant) give
    no detections and a :class:`TrackingWarning`; doubtful detections are kept with a low
    quality and warned about. Malformed frames raise TypeError/ValueError.
    """
    return _detect(frame, calibration, config, work=_thread_buffers())


def _detect(frame, calibration: Calibration, config: TrackingConfig | None,
            memory: "_SearchMemory | None" = None, work: "_Buffers | None" = None) -> Detections:
    """:func:`detect`; ``memory`` (if given) keeps what the frames fitted locally until the next
    search need (the illumination, the rods, the dark spots nothing explains); ``work``: the
    frame-sized work arrays to reuse (the memory keeps the illumination, so a tracker's memory
    and buffers go together)."""
    cfg = TrackingConfig() if config is None else config
    if not isinstance(cfg, TrackingConfig):
        raise TypeError(f"config must be a TrackingConfig, got {type(cfg).__name__}")
    if not isinstance(calibration, Calibration):
        raise TypeError(f"calibration must be a Calibration, got {type(calibration).__name__}")
    img, full = _as_frame(frame, work)
    r_px = 0.5 * cfg.robot_diameter_um / calibration.um_per_px
    if r_px < 2.0:
        raise ValueError(f"robots are {2 * r_px:.1f} px across at {calibration.um_per_px} um/px: "
                         "tracking needs at least 4 px per diameter")
    h, w = img.shape
    if min(h, w) < 4 * r_px:
        raise ValueError(f"frame {img.shape} is smaller than two robot diameters ({4 * r_px:.0f} px)")
    lo_hi = cv2.minMaxLoc(img)[:2]
    if memory is not None:
        memory.clear()
    unreadable = _unreadable(img, full, lo_hi, frame)
    if unreadable:
        return _warn_all(Detections.empty((unreadable,)))
    bg = _background(img, cfg, None if work is None else work.get("bg", (h, w)))
    if bg is None or not cv2.minMaxLoc(bg)[0] > 1e-6 * (full or cv2.minMaxLoc(np.abs(img))[1]):
        return _warn_all(Detections.empty(("the illumination could not be estimated (dark or "
                                           "uneven frame): no detections",)))
    dev = cv2.divide(img, bg, dst=None if work is None else work.get("dev", (h, w)))
    dev -= np.float32(1.0)
    messages: list[str] = []
    if full is not None:
        sat = (float(np.count_nonzero(frame == int(full))) / frame.size
               if lo_hi[1] >= full else 0.0)
        if sat > 0.01:
            messages.append(f"{100 * sat:.1f}% of the pixels are saturated: lower the exposure")
    finder = _RobotFinder(dev, r_px, cfg, work=work)
    c_px, quality = finder.find()
    blur_msg = _blur_message(finder.blur_px, finder.blur, calibration.um_per_px)
    if blur_msg:
        messages.append(blur_msg)
    dark = _dark_regions(dev, c_px, r_px, cfg, calibration, finder.half, work)
    if finder.blur and len(c_px):  # blurred crowds: robots the matched filter missed, off the rods
        more, more_q = finder.crowd_fits(c_px, lambda c: _off_rods(c, dark[0], r_px, cfg, calibration))
        if len(more):
            c_px, quality = np.concatenate([c_px, more]), np.concatenate([quality, more_q])
            again = _dark_regions(dev, c_px, r_px, cfg, calibration, finder.half, work)  # the rods with those left out
            if len(again[0]) >= len(dark[0]):
                dark = again
    rods_px, rod_q, bubbles, rod_msgs, bubble_msgs = dark
    messages += rod_msgs
    if len(c_px) and len(rods_px):
        keep = _off_rods(c_px, rods_px, r_px, cfg, calibration)
        c_px, quality = c_px[keep], quality[keep]
    if len(c_px):
        quality = _flag_near(quality, c_px[:, :2], bubbles, r_px)
        quality[_at_edge(c_px, (h, w), r_px)] *= 0.5
    if memory is not None:
        memory.keep(frame, bg, dev, c_px, rods_px, rod_q, bubbles, bubble_msgs, r_px, cfg, calibration)
    det = _detections(c_px, quality, rods_px, rod_q, messages, cfg, calibration)
    det.blur_um = finder.blur_px * calibration.um_per_px
    return _warn_all(det)


_BLUR_WARN = 1.2  # a frame whose robots look this many times more (or less) blurred is flagged


def _blur_message(seen_px: float, assumed_px: float, um_per_px: float) -> str | None:
    """The defocus warning when the blur seen on the robots (px) and the one the templates assume
    (px; 0: the generic one pixel) differ by more than _BLUR_WARN times, else None."""
    assumed = max(assumed_px, 1.0)
    if not math.isfinite(seen_px):
        return None
    seen_um, assumed_um = seen_px * um_per_px, assumed * um_per_px
    if seen_px > _BLUR_WARN * assumed:
        return (f"the robots look blurred by about {seen_um:.2f} um (defocused?) while the tracker "
                f"assumes {assumed_um:.2f} um: refocus, or set TrackingConfig.defocus_sigma_um="
                f"{seen_um:.1f}")
    if assumed_px > 1.0 and seen_px < assumed / _BLUR_WARN:
        return (f"the robots look sharper (blur about {seen_um:.2f} um) than TrackingConfig."
                f"defocus_sigma_um assumes ({assumed_um:.2f} um): lower it (0 for frames in focus)")
    return None


def _detections(c_px, quality, rods_px, rod_q, messages, cfg: TrackingConfig, calibration: Calibration):
    """Detections in um from robots (K, 3) x_px, y_px, angle_px and rods (R, 3) in px."""
    n_low = int((quality < cfg.min_quality).sum())
    if n_low:
        messages.append(f"{n_low} of {len(quality)} robot detections have quality < {cfg.min_quality}")
    robots_um = np.zeros((len(c_px), 3))
    if len(c_px):
        robots_um[:, :2] = calibration.px_to_um(c_px[:, :2])
        robots_um[:, 2] = calibration.angle_px_to_um(c_px[:, 2])
    rods_um = np.zeros((len(rods_px), 3))
    if len(rods_px):
        rods_um[:, :2] = calibration.px_to_um(rods_px[:, :2])
        rods_um[:, 2] = np.mod(calibration.angle_px_to_um(rods_px[:, 2]), np.pi)
    return Detections(robots_um, quality, rods_um, rod_q, c_px[:, :2].copy(), tuple(messages))


def _warn_all(det: Detections) -> Detections:
    for m in det.warnings:
        warnings.warn(m, TrackingWarning, stacklevel=4)  # the caller of detect() or Tracker.detect()
    return det


def _sparse_median(frame: np.ndarray) -> float:
    """The median of every 7th pixel of every 7th row (np.median's value; from a histogram for
    integer frames, several times faster)."""
    sample = frame[::7, ::7]
    if frame.dtype.kind != "u":
        return float(np.median(sample))
    cum = np.cumsum(np.bincount(sample.ravel()))
    n = int(cum[-1])
    lo, hi = np.searchsorted(cum, [(n - 1) // 2, n // 2], side="right")  # the middle order statistics
    return 0.5 * (float(lo) + float(hi))


def _unreadable(img: np.ndarray, full: float | None, lo_hi: tuple[float, float] | None = None,
                frame: np.ndarray | None = None) -> str | None:
    """Why a frame (img: float32 (H, W); ``frame``: the frame as given, if at hand) cannot be
    read (black, constant, saturated), or None."""
    lo, hi = cv2.minMaxLoc(img)[:2] if lo_hi is None else lo_hi
    med = _sparse_median(img if frame is None else frame)
    if full is not None and med <= 0.01 * full:
        return f"black frame (median {med:g} of {full:g}): no detections (light off or shutter closed?)"
    if full is None and hi <= 0:
        return "black frame (no positive pixel): no detections"
    if hi - lo <= 1e-6 * max(abs(hi), 1.0):
        return f"constant frame (every pixel {lo:g}): no detections (camera not running?)"
    if full is not None and med >= full:
        return f"saturated frame (median at full scale {full:g}): no detections (lower the exposure)"
    return None



# ====================================================================================== local frames
_SAMPLE = 4  # the sparse check of a locally fitted frame reads every 4th pixel of every 4th row
_NEW_DARK = 0.3  # darkness of a sampled pixel that only a robot, a rod or a known dark spot explains
_GAIN_TOLERANCE = 0.1  # the illumination may change by this much between searches (else: search)


class _Buffers:
    """Frame-sized work arrays of a search, kept for the next one: the operating system hands a
    fresh multi-megabyte array over page by page as it is first written (some 3000 page faults,
    a quarter of a 200-robot search's time, when every search allocated its own). One set per
    :class:`Tracker` (its memory keeps the illumination buffer between searches) and one per
    thread for :func:`detect`; nothing a search returns points into them."""

    def __init__(self) -> None:
        self._arrays: dict[str, np.ndarray] = {}

    def get(self, name: str, shape: tuple[int, ...], dtype=np.float32) -> np.ndarray:
        """The buffer ``name`` of that shape and dtype (new if it was another; contents undefined)."""
        a = self._arrays.get(name)
        if a is None or a.shape != tuple(shape) or a.dtype != dtype:
            a = self._arrays[name] = np.empty(shape, dtype)
        return a


_THREAD = threading.local()


def _thread_buffers() -> _Buffers:
    """This thread's buffers for :func:`detect` (calls in other threads get their own)."""
    work = getattr(_THREAD, "buffers", None)
    if work is None:
        work = _THREAD.buffers = _Buffers()
    return work


class _SearchMemory:
    """What the last full search leaves for the frames fitted locally until the next one: the
    frame's format, its illumination, the rods and bubbles it found, the sampled pixels that were
    dark with no robot or rod to explain them (dust, debris, what the search could not read), and
    two frame-sized buffers reused for the patches."""

    def __init__(self) -> None:
        self.shape: tuple[int, int] | None = None
        self.dtype = None
        self.dev: np.ndarray | None = None
        self.residual: np.ndarray | None = None

    @property
    def ready(self) -> bool:
        return self.shape is not None

    def clear(self) -> None:
        self.shape = None

    def keep(self, frame, bg, dev, robots_px, rods_px, rod_q, bubbles, bubble_msgs, r_px,
             cfg: TrackingConfig, cal: Calibration) -> None:
        h, w = frame.shape
        if self.dev is None or self.dev.shape != (h, w):
            self.dev = np.zeros((h, w), np.float32)
            self.residual = np.zeros((h, w), np.float32)
        self.dtype = frame.dtype
        self.bg = bg
        self.bg_sample = np.ascontiguousarray(bg[::_SAMPLE, ::_SAMPLE])
        self.rods_px, self.rod_quality = rods_px.copy(), rod_q.copy()
        self.bubbles, self.bubble_msgs = list(bubbles), tuple(bubble_msgs)
        dark = (dev[::_SAMPLE, ::_SAMPLE] < -_NEW_DARK).astype(np.uint8)
        explained = _explained(dark.shape, robots_px, rods_px, r_px, 2.0, cfg, cal)
        unexplained = dark & (explained == 0)
        self.known_dark = cv2.dilate(unexplained, np.ones((3, 3), np.uint8))
        self.shape = (h, w)


def _at_edge(xy_px: np.ndarray, shape: tuple[int, int], r_px: float) -> np.ndarray:
    """(K,) bool: the centre (K, 2) px lies less than a radius ``r_px`` from the border of a frame
    of ``shape`` (H, W): the robot is partly outside it."""
    h, w = shape
    return ((xy_px[:, 0] < r_px) | (xy_px[:, 1] < r_px) | (xy_px[:, 0] > w - 1 - r_px)
            | (xy_px[:, 1] > h - 1 - r_px))


def _explained(shape_s, robots_px, rods_px, r_px, margin_px, cfg: TrackingConfig, cal: Calibration):
    """(hs, ws) uint8 mask of the sampled pixels that robots (K, 2+) px (discs of r + margin) and
    rods (R, 3) px (their outline grown by margin) cover, on the grid of every _SAMPLE-th pixel."""
    mask = np.zeros(shape_s, np.uint8)
    if len(robots_px):
        radius = int(math.ceil((r_px + margin_px) / _SAMPLE))
        _stamp(mask, np.rint(robots_px[:, :2] / _SAMPLE).astype(np.int64), radius, 1)
    hl = 0.5 * cfg.rod_length_um / cal.um_per_px + margin_px
    hw = 0.5 * cfg.rod_width_um / cal.um_per_px + margin_px
    for x, y, phi in rods_px:  # over rods, few
        a = np.array([math.cos(phi), math.sin(phi)])
        n = np.array([-a[1], a[0]])
        c = np.array([x, y])
        pts = np.array([c + hl * a + hw * n, c - hl * a + hw * n, c - hl * a - hw * n, c + hl * a - hw * n])
        cv2.fillConvexPoly(mask, np.rint(pts / _SAMPLE).astype(np.int32), 1)
    return mask


def _detect_local(frame, cal: Calibration, cfg: TrackingConfig, mem: _SearchMemory,
                  prior_px: np.ndarray, prior_quality: np.ndarray, max_step_um: float):
    """The robots tracked, fitted in patches around where they were, and the rods refined where
    they were, with the last search's illumination (scaled by the frame's overall brightness).
    ``prior_px`` (P, 2): where the tracked robots were; ``prior_quality`` (P,): their last
    quality. -> Detections (unwarned), or a str saying why the frame must be searched instead:
    a robot not found within a radius of where it was, a robot or rod whose quality dropped
    below ``min_quality``, a rod not found, dark pixels that nothing tracked explains (a
    newcomer, a bubble), a changed illumination or frame format, a frame that may be unreadable.
    A robot that was partly outside the frame (centre within a radius of its edge) may be
    missing (it left: lost, no search), and the halving of its quality there does not count as
    a drop (a search halves it too)."""
    if not isinstance(frame, np.ndarray) or frame.shape != mem.shape or frame.dtype != mem.dtype:
        return "the frame's shape or dtype changed"
    if frame.dtype.kind == "f":
        img, full = _as_frame(frame)  # NaN checks
    else:
        img, full = frame, (255.0 if frame.dtype == np.uint8 else 65535.0)
    h, w = img.shape
    s = cal.um_per_px
    r = 0.5 * cfg.robot_diameter_um / s
    step_px = max_step_um / s
    # ---- the sparse check: readable, the same light, nothing new
    sample = img[::_SAMPLE, ::_SAMPLE].astype(np.float32)
    lo, hi = cv2.minMaxLoc(sample)[:2]
    med = float(np.median(sample[::4, ::4]))
    if ((full is not None and not 0.01 * full < med < full) or (full is None and hi <= 0)
            or hi - lo <= 1e-6 * max(abs(hi), 1.0)):
        return "the frame may be unreadable"
    ratio = sample / mem.bg_sample
    gain = float(np.median(ratio[::4, ::4]))
    if not abs(gain - 1.0) <= _GAIN_TOLERANCE:
        return f"the illumination changed (x{gain:.3f} since the last search)"
    dark = (ratio < np.float32(gain * (1.0 - _NEW_DARK))).astype(np.uint8)
    dark[mem.known_dark > 0] = 0
    if dark.any():
        dark[_explained(dark.shape, prior_px, mem.rods_px, r, 2.0 + step_px, cfg, cal) > 0] = 0
        if dark.any():
            ys, xs = np.nonzero(dark)
            xy = cal.px_to_um(np.array([xs[0], ys[0]], float) * _SAMPLE)
            return f"something dark that nothing tracked explains near ({xy[0]:.0f}, {xy[1]:.0f}) um"
    messages: list[str] = []
    if full is not None and hi >= full:
        sat = float(np.count_nonzero(sample == np.float32(full))) / sample.size
        if sat > 0.01:
            messages.append(f"{100 * sat:.1f}% of the pixels are saturated: lower the exposure")
    # ---- the patches: I / I0 - 1 around each robot
    dev, residual = mem.dev, mem.residual
    finder = _RobotFinder(dev, r, cfg, residual=residual)
    reach = int(math.ceil(4.0 * r)) + finder.pad + 2  # what find_from reads around a prior
    cint = np.rint(prior_px).astype(np.int64)
    x0, x1 = np.clip(cint[:, 0] - reach, 0, w), np.clip(cint[:, 0] + reach + 1, 0, w)
    y0, y1 = np.clip(cint[:, 1] - reach, 0, h), np.clip(cint[:, 1] + reach + 1, 0, h)
    inv_gain = 1.0 / gain
    if float(np.maximum(x1 - x0, 0) @ np.maximum(y1 - y0, 0)) > 0.4 * h * w:
        # patches covering much of the frame (many robots): the whole frame at once is cheaper
        cv2.divide(img, mem.bg, dst=dev, scale=inv_gain, dtype=cv2.CV_32F)
        cv2.subtract(dev, 1.0, dst=dev)
        np.copyto(residual, dev)
    else:
        for xa, xb, ya, yb in zip(x0.tolist(), x1.tolist(), y0.tolist(), y1.tolist()):  # over robots
            if xa < xb and ya < yb:
                d = dev[ya:yb, xa:xb]  # written in place (a view of the buffer)
                cv2.divide(img[ya:yb, xa:xb], mem.bg[ya:yb, xa:xb], dst=d, scale=inv_gain, dtype=cv2.CV_32F)
                cv2.subtract(d, 1.0, dst=d)
                residual[ya:yb, xa:xb] = d
    c_px, quality = finder.find_from(prior_px)
    # a robot partly outside the frame may have left it: it is lost, no search (one that comes
    # back is seen by the sparse check or found by the next search)
    edge = _at_edge(prior_px, (h, w), r)
    found = ~edge
    if len(c_px):
        dist, idx = cKDTree(c_px[:, :2]).query(prior_px, k=1)
        found = dist <= r
        if not found[~edge].all() or len(np.unique(idx[found])) < found.sum() or len(c_px) != found.sum():
            return "a tracked robot was not found within a radius of where it was"
        prior_quality, idx = prior_quality[found], idx[found]
    elif not edge.all():
        return "a tracked robot was not found within a radius of where it was"
    # ---- the rods, refined where they were
    rods, rod_q = [], []
    for rod, q_prev in zip(mem.rods_px, mem.rod_quality):  # over rods, few
        out = _refine_rod_local(img, mem.bg, inv_gain, rod, c_px, r, step_px, cfg, cal)
        if isinstance(out, str):
            return out
        if out[1] < cfg.min_quality <= q_prev:
            return "a rod's quality dropped below min_quality"
        rods.append(out[0])
        rod_q.append(out[1])
    rods_px, rod_q = np.array(rods).reshape(-1, 3), np.array(rod_q, np.float64)
    if len(c_px) and len(rods_px) and not _off_rods(c_px, rods_px, r, cfg, cal).all():
        return "a tracked robot lies inside a rod's outline"
    if len(c_px):
        quality = _flag_near(quality, c_px[:, :2], mem.bubbles, r)
        # (the halving of a robot partly outside the frame does not count: a search halves it too)
        if ((quality[idx] < cfg.min_quality) & (prior_quality >= cfg.min_quality)).any():
            return "a robot's quality dropped below min_quality"
        quality[_at_edge(c_px, (h, w), r)] *= 0.5
    mem.rods_px, mem.rod_quality = rods_px, rod_q
    messages += mem.bubble_msgs
    return _detections(c_px, quality, rods_px, rod_q, messages, cfg, cal)


def _refine_rod_local(img, bg, inv_gain, rod, robots_px, r_px, step_px, cfg: TrackingConfig,
                      cal: Calibration):
    """One rod refined from where it was (x_px, y_px, phi_px) on a crop of the frame around it
    -> (rod (3,), quality), or a str saying why not (it moved too far, faded, or reaches the edge)."""
    h, w = img.shape
    s = cal.um_per_px
    length_px, width_px = cfg.rod_length_um / s, cfg.rod_width_um / s
    x, y, phi = (float(v) for v in rod)
    tip = 0.5 * length_px * np.array([math.cos(phi), math.sin(phi)])
    for end in (np.array([x, y]) + tip, np.array([x, y]) - tip):
        if not (width_px <= end[0] <= w - 1 - width_px and width_px <= end[1] <= h - 1 - width_px):
            return "a rod reaches the frame's edge"
    margin = 3.0 * step_px + 4.0  # how far the rod may have moved (the tracker's rod reach)
    # what _refine_rod samples: the core window along the rod, from wherever it has moved to
    reach = int(math.ceil(math.hypot(0.5 * length_px + 0.5 * width_px + 5.0, 0.25 * width_px + 1.5)
                          + margin + 2.0))
    xa, xb = max(int(x) - reach, 0), min(int(x) + reach + 1, w)
    ya, yb = max(int(y) - reach, 0), min(int(y) + reach + 1, h)
    dev = cv2.divide(img[ya:yb, xa:xb], bg[ya:yb, xa:xb], scale=inv_gain, dtype=cv2.CV_32F)
    cv2.subtract(dev, 1.0, dst=dev)
    mask = np.zeros(dev.shape, np.uint8)
    if len(robots_px):
        rad = int(math.ceil(r_px + 2.0))
        cen = np.rint(robots_px[:, :2] - [xa, ya]).astype(np.int64)
        near = ((cen[:, 0] >= -rad) & (cen[:, 0] < xb - xa + rad) & (cen[:, 1] >= -rad)
                & (cen[:, 1] < yb - ya + rad))  # the discs that reach into the crop
        _stamp(mask, cen[near], rad, 1)
    out, quality, darkness, settled = _refine_rod(dev, mask, np.array([x - xa, y - ya, phi]), length_px,
                                                  width_px, iterations=8)
    out[:2] += [xa, ya]
    if math.hypot(out[0] - x, out[1] - y) > margin:
        return "a rod moved farther than the tracker's reach"
    if darkness < cfg.rod_threshold:
        return "a rod was not seen where it was"
    if not settled:
        return "a rod turned or moved too far to be refined from where it was"
    return out, quality



class _RobotFinder:
    """Robots in the flattened frame ``dev`` (I / I0 - 1): matched-filter candidates, a template
    fit of all of them at once, and deblending passes in crowds. Loops run over robots or
    passes, never over pixels."""

    def __init__(self, dev: np.ndarray, r_px: float, cfg: TrackingConfig,
                 residual: np.ndarray | None = None, work: "_Buffers | None" = None):
        self.dev, self.r, self.cfg = dev, r_px, cfg
        self.work = work  # frame-sized work arrays to reuse (a search's), or None
        self.pad = int(math.ceil(r_px + 2))
        self.blur = _blur_px(cfg, r_px)  # the template's blur, px (0: the generic one)
        # local mode (:meth:`find_from`): ``dev`` holds the frame only in patches around the robots,
        # ``residual`` is a buffer of the frame's shape with the same patches copied in
        self.residual = residual
        self.blur_px = math.nan  # the blur :meth:`find` read on the frame's robots, px
        self.half: np.ndarray | None = None  # the half-resolution frame :meth:`find` searched

    def candidates_mf(self, img: np.ndarray, half: np.ndarray | None = None) -> np.ndarray:
        """(C, 2) x_px, y_px of peaks of a steerable matched filter on the half-resolution
        frame: the generic robot's rotation average plus its first angular harmonic, so the
        best-orienting score costs three correlations."""
        h, w = img.shape
        if half is None:
            half = cv2.resize(img, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
        # the whole frame's search writes into the search's buffers (a region's allocates)
        buf = (lambda name, dtype=np.float32: None) if self.work is None or half is not self.half else (
            lambda name, dtype=np.float32: self.work.get(name, half.shape, dtype))
        k0, kc, ks, ideal, raw0, mean0 = _steerable_kernels(0.5 * self.r, 0.5 * self.blur)
        if np.count_nonzero(raw0) < 0.5 * raw0.size:
            # the zero-mean kernel's correlation as the raw kernel's (its zeros skipped: cheaper)
            # minus the mean times the box sum
            box = cv2.boxFilter(half, -1, k0.shape[::-1], dst=buf("mf_box"), normalize=False,
                                borderType=cv2.BORDER_REPLICATE)
            raw = cv2.filter2D(half, -1, raw0, dst=buf("mf_raw"), borderType=cv2.BORDER_REPLICATE)
            c0 = cv2.scaleAdd(box, -mean0, raw, dst=buf("mf_c0"))
        else:
            c0 = cv2.filter2D(half, -1, k0, dst=buf("mf_c0"), borderType=cv2.BORDER_REPLICATE)
        cc = cv2.filter2D(half, -1, kc, dst=buf("mf_cc"), borderType=cv2.BORDER_REPLICATE)
        cs = cv2.filter2D(half, -1, ks, dst=buf("mf_cs"), borderType=cv2.BORDER_REPLICATE)
        score = cv2.magnitude(cc, cs, magnitude=buf("mf_score"))
        np.add(c0, score, out=score)
        score *= np.float32(1.0 / ideal)
        peak = cv2.dilate(score, np.ones((3, 3), np.uint8), dst=buf("mf_dilated"))
        peak = cv2.compare(score, peak, cv2.CMP_GE, dst=buf("mf_peak", np.uint8))
        peak &= cv2.compare(score, self.cfg.min_score, cv2.CMP_GE, dst=buf("mf_above", np.uint8))
        nz = cv2.findNonZero(peak)  # row by row, as np.nonzero, several times faster
        nz = np.zeros((0, 2), np.int32) if nz is None else nz.reshape(-1, 2)
        xs, ys = nz[:, 0], nz[:, 1]
        hh, ww = score.shape
        ym, yp = np.clip(ys - 1, 0, hh - 1), np.clip(ys + 1, 0, hh - 1)
        xm, xp = np.clip(xs - 1, 0, ww - 1), np.clip(xs + 1, 0, ww - 1)
        s0 = score[ys, xs]
        # parabolic sub-cell peak
        dx = 0.5 * (score[ys, xm] - score[ys, xp]) / np.minimum(score[ys, xm] - 2 * s0 + score[ys, xp], -1e-9)
        dy = 0.5 * (score[ym, xs] - score[yp, xs]) / np.minimum(score[ym, xs] - 2 * s0 + score[yp, xs], -1e-9)
        self.peak_score = s0
        return np.stack([2.0 * (xs + np.clip(dx, -1, 1)) + 0.5, 2.0 * (ys + np.clip(dy, -1, 1)) + 0.5], -1)

    def _patch(self, arr: np.ndarray, cint: np.ndarray, pad: int | None = None) -> np.ndarray:
        """(K, P, P) windows of arr around integer centres (edges replicated), P = 2 pad + 1
        (default: the finder's pad)."""
        h, w = arr.shape
        pad = self.pad if pad is None else pad
        x, y = cint[:, 0], cint[:, 1]
        inner = (x >= pad) & (x < w - pad) & (y >= pad) & (y < h - pad)
        if inner.all():  # windows wholly inside: read them through a strided view, no index arrays
            return _windows(arr, 2 * pad + 1)[y - pad, x - pad]
        off = np.arange(-pad, pad + 1)
        rows = np.clip(cint[:, 1, None, None] + off[None, :, None], 0, h - 1)
        cols = np.clip(cint[:, 0, None, None] + off[None, None, :], 0, w - 1)
        out = arr[rows, cols]
        return out

    def find(self) -> tuple[np.ndarray, np.ndarray]:
        """A search of the whole frame -> (K, 3) x_px, y_px, heading angle in the image (rad);
        (K,) quality."""
        cfg, r = self.cfg, self.r
        h, w = self.dev.shape
        self.half = cv2.resize(self.dev, (w // 2, h // 2), interpolation=cv2.INTER_AREA,  # (kept for the rods)
                               dst=None if self.work is None else self.work.get("half", (h // 2, w // 2)))
        cand = self.candidates_mf(self.dev, self.half)
        if len(cand) == 0:
            return np.zeros((0, 3)), np.zeros(0)
        support = self._support()
        fitter = _TemplateFit(self.dev, r, self.pad, blur=self.blur)
        # two rounds: the candidates that are the strongest peak within the exclusion distance,
        # then the others that are not next to a robot found in the first round (most of those
        # are peaks on the outline of a robot found already: fitting them finds nothing)
        first = _strongest(cand, self.peak_score, _EXCLUSION * r)
        c_fit, cap_fit, amp, quality = self._fit_accept(fitter, cand[first], support[first])
        self.blur_px = self.blur_seen(cand)
        rest = np.flatnonzero(~first)
        if len(rest) and len(c_fit):
            rest = rest[cKDTree(c_fit).query(cand[rest], k=1)[0] > _OUTLINE * r]
        if len(rest):
            more = self._fit_accept(fitter, cand[rest], support[rest])
            c_fit, cap_fit, amp, quality = (np.concatenate([a, b]) for a, b in
                                            zip((c_fit, cap_fit, amp, quality), more))
        if self.blur:
            c_fit, cap_fit, amp, quality = self._unflip(fitter, c_fit, cap_fit, amp, quality)
        keep = _suppress_duplicates(c_fit, quality, _EXCLUSION * r)
        c_fit, cap_fit, amp, quality = c_fit[keep], cap_fit[keep], amp[keep], quality[keep]
        if cfg.deblend_passes:
            c_fit, cap_fit, amp, quality = self._deblend(fitter, c_fit, cap_fit, amp, quality)
        if self.blur and cfg.deblend_passes:
            c_fit, cap_fit, amp, quality = self._unflip_deblended(fitter, c_fit, cap_fit, amp, quality)
        if cfg.deblend_passes:
            residual = None if self.blur else self.last_residual  # (the unflipping moved fits)
            c_fit, cap_fit, amp, quality = self._split_merged(fitter, c_fit, cap_fit, amp, quality, residual)
        heading = cap_fit + math.pi if cfg.cap_trails else cap_fit
        heading = np.mod(heading + math.pi, 2 * math.pi) - math.pi
        return np.stack([c_fit[:, 0], c_fit[:, 1], heading], -1), quality

    def find_from(self, prior: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Robots fitted from their earlier positions (P, 2) px, no search for others: a fit on
        the frame, then the ones it rejects next to others are fitted again on the frame minus
        their neighbours, and the crowded ones refitted as in :meth:`_deblend`; one whose fit
        fails is looked for with the matched filter within a radius of where it was. The
        matched-filter support of each is its score's best cell next to the fitted centre.
        Reads ``dev`` within ``4 r + pad + 2`` px of the priors only. -> as :meth:`find`."""
        cfg, r = self.cfg, self.r
        h, w = self.dev.shape
        prior = prior[(prior[:, 0] > -r) & (prior[:, 0] < w - 1 + r) & (prior[:, 1] > -r) & (prior[:, 1] < h - 1 + r)]
        if len(prior) == 0:
            return np.zeros((0, 3)), np.zeros(0)
        fitter = _TemplateFit(self.dev, r, self.pad, blur=self.blur)
        c_fit, cap_fit, amp, ncc = fitter.fit(prior, self._cap_guess(self.dev, prior), iterations=2)
        c_fit, cap_fit, amp, ncc = fitter.fit(c_fit, cap_fit, iterations=2, sample=fitter.last_sample)
        ok, quality = self._accept(c_fit, cap_fit, amp, ncc, prior, self._score_at(self.dev, c_fit))
        sure = ok & (quality >= cfg.min_quality)
        if not cfg.deblend_passes or not sure.any():
            sure = ok
        keep = np.flatnonzero(sure)
        keep = keep[_suppress_duplicates(c_fit[keep], quality[keep], _EXCLUSION * r)]
        c_ok, cap_ok, amp_ok, q_ok = c_fit[keep], cap_fit[keep], amp[keep], quality[keep]
        miss = np.flatnonzero(~sure)  # not found, or doubtful: hidden by neighbours?
        if cfg.deblend_passes and len(c_ok):
            residual = self.dev.copy() if self.residual is None else self.residual
            fitter.subtract(residual, c_ok, cap_ok, amp_ok)
            alone = np.zeros(0, np.int64)
            if len(miss):  # fit them again on the frame without their neighbours
                near = cKDTree(c_ok).query(prior[miss], k=1)[0] < 2.2 * r
                alone = miss[~near & ok[miss]]  # doubtful ones with no neighbour: as they are
                miss = miss[near]
            if len(miss):
                fit_new = _TemplateFit(residual, r, self.pad, blur=self.blur)
                start = prior[miss]
                n_c, n_cap, n_amp, n_ncc = fit_new.fit(start, self._cap_guess(residual, start))
                n_ok, n_q = self._accept(n_c, n_cap, n_amp, n_ncc, start, self._score_at(residual, n_c))
                n_ok &= cKDTree(c_ok).query(n_c, k=1)[0] > _EXCLUSION * r
                # a doubtful robot keeps its first fit where the second is no better
                first = ok[miss] & ~(n_ok & (n_q > quality[miss]))
                n_c[first], n_cap[first], n_amp[first], n_q[first] = (
                    c_fit[miss[first]], cap_fit[miss[first]], amp[miss[first]], quality[miss[first]])
                n_ok |= first
                n_c, n_cap, n_amp, n_q = n_c[n_ok], n_cap[n_ok], n_amp[n_ok], n_q[n_ok]
            else:
                n_c, n_cap, n_amp, n_q = np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0)
            if len(miss) or len(alone):
                n_c, n_cap = np.concatenate([n_c, c_fit[alone]]), np.concatenate([n_cap, cap_fit[alone]])
                n_amp, n_q = np.concatenate([n_amp, amp[alone]]), np.concatenate([n_q, quality[alone]])
                fitter.subtract(residual, n_c, n_cap, n_amp)
                c_ok, cap_ok = np.concatenate([c_ok, n_c]), np.concatenate([cap_ok, n_cap])
                amp_ok, q_ok = np.concatenate([amp_ok, n_amp]), np.concatenate([q_ok, n_q])
            crowded = np.flatnonzero(~_isolated(c_ok, 2.2 * r))
            if len(crowded):
                out = fitter.fit_deblended(residual, c_ok[crowded], cap_ok[crowded], amp_ok[crowded])
                c_ok[crowded], cap_ok[crowded], amp_ok[crowded] = out[0], out[1], out[2]
            keep = _suppress_duplicates(c_ok, q_ok, _EXCLUSION * r)
            c_ok, cap_ok, amp_ok, q_ok = c_ok[keep], cap_ok[keep], amp_ok[keep], q_ok[keep]
        # a robot that moved far may pull its fit onto its outline: look for it around where it was
        gone = prior[cKDTree(c_ok).query(prior, k=1)[0] > r] if len(c_ok) else prior
        if len(gone):
            cand, support = [], []
            for p in gone:  # over the robots not found, few
                near = self._candidates_near(self.dev, p[None])
                close = np.hypot(*(near - p).T) <= r + 1.0  # it moved less than a radius
                cand.append(near[close])
                support.append(self._support()[close])
            cand, support = np.concatenate(cand), np.concatenate(support)
            if len(c_ok) and len(cand):
                far = cKDTree(c_ok).query(cand, k=1)[0] > _OUTLINE * r
                cand, support = cand[far], support[far]
            more = self._fit_accept(fitter, cand, support)
            if len(c_ok) and len(more[0]):
                far = cKDTree(c_ok).query(more[0], k=1)[0] > _EXCLUSION * r
                more = tuple(a[far] for a in more)
            c_ok, cap_ok, amp_ok, q_ok = (np.concatenate([a, b]) for a, b in zip((c_ok, cap_ok, amp_ok, q_ok), more))
            keep = _suppress_duplicates(c_ok, q_ok, _EXCLUSION * r)
            c_ok, cap_ok, q_ok = c_ok[keep], cap_ok[keep], q_ok[keep]
        heading = cap_ok + math.pi if cfg.cap_trails else cap_ok
        heading = np.mod(heading + math.pi, 2 * math.pi) - math.pi
        return np.stack([c_ok[:, 0], c_ok[:, 1], heading], -1), q_ok

    def _score_at(self, img: np.ndarray, c: np.ndarray) -> np.ndarray:
        """(K,) the support (see :meth:`_support`) of robots at c (K, 2) px: the best matched-
        filter score of the half-resolution cells around each centre."""
        if len(c) == 0:
            return np.zeros(0)
        h, w = img.shape
        kernels, n = _shifted_kernels(0.5 * self.r, 0.5 * self.blur)
        cell = np.rint((c - 0.5) / 2.0).astype(np.int64) - n // 2  # the patch's corner
        hh, ww = h // 2, w // 2
        x, y = cell[:, 0], cell[:, 1]
        # the half-resolution patches (2 x 2 means, as cv2.INTER_AREA) from the frame's own
        inner = (x >= 0) & (x <= ww - n) & (y >= 0) & (y <= hh - n)
        patch = np.empty((len(c), n, n), np.float32)
        if inner.any():  # patches wholly inside: through a strided view
            full = _windows(img, 2 * n)[2 * y[inner], 2 * x[inner]]
            patch[inner] = np.float32(0.25) * (full[:, 0::2, 0::2] + full[:, 1::2, 0::2] + full[:, 0::2, 1::2]
                                               + full[:, 1::2, 1::2])
        if not inner.all():  # next to the frame's edge: the cells clamped to it, as the half-resolution frame's edge
            off = np.arange(n)
            iy = (2 * np.clip(y[~inner, None] + off, 0, hh - 1))[:, :, None]
            ix = (2 * np.clip(x[~inner, None] + off, 0, ww - 1))[:, None, :]
            patch[~inner] = np.float32(0.25) * (img[iy, ix] + img[iy + 1, ix] + img[iy, ix + 1] + img[iy + 1, ix + 1])
        resp = (patch.reshape(len(c), n * n) @ kernels).reshape(len(c), 3, 9)  # (K, kernel, cell)
        best = (resp[:, 0] + np.hypot(resp[:, 1], resp[:, 2])).max(axis=1)  # the score's best cell
        return best.astype(np.float64) / (2.0 * self.cfg.min_score)

    def crowd_fits(self, found: np.ndarray, off_rods) -> tuple[np.ndarray, np.ndarray]:
        """Robots the matched filter misses in blurred crowds: fits seeded on a grid (every half
        radius) over the dark pixels between 1.5 and 2.6 radii from the robots ``found`` (K, 3)
        px (as :meth:`find` returns them) and not on a rod (``off_rods``: (N, 2) px -> (N,) bool),
        the accepted ones taken best correlation first, each 1.5 radii clear of those taken and
        found. -> (M, 3) x_px, y_px, heading; (M,) quality."""
        r, cfg = self.r, self.cfg
        none = np.zeros((0, 3)), np.zeros(0)
        h, w = self.dev.shape
        step = max(int(round(0.5 * r)), 1)
        ys, xs = np.mgrid[step:h - step:step, step:w - step:step]
        smooth = cv2.GaussianBlur(self.dev, (0, 0), 0.3 * r)
        dark = smooth[ys, xs] < -0.08
        seeds = np.stack([xs[dark], ys[dark]], -1).astype(np.float64)
        if len(seeds) == 0:
            return none
        tree = cKDTree(found[:, :2])
        d = tree.query(seeds, k=1)[0]
        seeds = seeds[(d > _EXCLUSION * r) & (d < _DENSE_REACH * r)]
        if len(seeds):
            seeds = seeds[off_rods(seeds)]
        if len(seeds) == 0:
            return none
        fitter = _TemplateFit(self.dev, r, self.pad, blur=self.blur)
        c, cap, amp, ncc = fitter.fit(seeds, self._cap_guess(self.dev, seeds), iterations=6)
        ok, q = self._accept(c, cap, amp, ncc, seeds, self._score_at(self.dev, c), max_move=2.0 * r)
        ok &= tree.query(c, k=1)[0] > _EXCLUSION * r
        if ok.any():
            ok[ok] = off_rods(c[ok])
        idx = np.flatnonzero(ok)
        idx = idx[np.argsort(-ncc[idx], kind="stable")]
        taken: list[int] = []
        for i in idx:  # over the accepted fits, best first
            if taken and np.min(np.hypot(*(c[taken] - c[i]).T)) < _EXCLUSION * r:
                continue
            taken.append(int(i))
        if not taken:
            return none
        t = np.array(taken, np.int64)
        heading = cap[t] + math.pi if cfg.cap_trails else cap[t]
        heading = np.mod(heading + math.pi, 2 * math.pi) - math.pi
        return np.stack([c[t, 0], c[t, 1], heading], -1), q[t]

    def _unflip(self, fitter: "_TemplateFit", c_fit, cap_fit, amp, quality):
        """A blurred robot's cap alone looks like a robot one radius towards it whose cap faces
        the other way: every fit (K, 2) px, cap angles (K,) is tried again from that other
        reading, which replaces it where it is accepted and correlates better with the template.
        -> (c, cap, amp, quality) as given, with the replaced rows."""
        if len(c_fit) == 0:
            return c_fit, cap_fit, amp, quality
        ncc0 = fitter.fit(c_fit, cap_fit, iterations=0)[3]
        alt = c_fit + self.r * np.stack([np.cos(cap_fit), np.sin(cap_fit)], -1)
        a_c, a_cap, a_amp, a_ncc = fitter.fit(alt, cap_fit + math.pi, iterations=4)
        ok, a_q = self._accept(a_c, a_cap, a_amp, a_ncc, alt, self._score_at(self.dev, a_c))
        better = ok & (a_ncc > ncc0) & (np.hypot(*(a_c - c_fit).T) > 0.5 * self.r)
        if better.any() and len(c_fit) > 1:  # not where another fit is (a neighbour facing the cap)
            d, j = cKDTree(c_fit).query(a_c, k=2)
            other = np.where(j[:, 0] == np.arange(len(c_fit)), d[:, 1], d[:, 0])
            better &= other > _EXCLUSION * self.r
        c_fit, cap_fit, amp, quality = c_fit.copy(), cap_fit.copy(), amp.copy(), quality.copy()
        c_fit[better], cap_fit[better], amp[better], quality[better] = (
            a_c[better], a_cap[better], a_amp[better], a_q[better])
        return c_fit, cap_fit, amp, quality

    def _split_merged(self, fitter: "_TemplateFit", c_fit, cap_fit, amp, quality, residual=None):
        """One template fitted across two touching robots: a crowded fit that correlates poorly
        on the frame minus its neighbours is fitted again as two robots (seeded a radius either
        side of it, along four directions, fitted jointly on the frame minus the others); the
        best pair replaces it where both pass the usual tests, stay clear of the other robots
        and correlate better than the one fit did. ``residual``: the frame minus every fit's
        template, if at hand. -> (c, cap, amp, quality)."""
        r = self.r
        crowded = np.flatnonzero(~_isolated(c_fit, 2.2 * r))
        if len(crowded) == 0:
            return c_fit, cap_fit, amp, quality
        if residual is None:
            residual = self.dev.copy()
            fitter.subtract(residual, c_fit, cap_fit, amp)
        ncc1 = fitter.fit_deblended(residual, c_fit[crowded], cap_fit[crowded], amp[crowded], iterations=0)[3]
        doubt = crowded[ncc1 < _SPLIT_NCC]
        if len(doubt) == 0:
            return c_fit, cap_fit, amp, quality
        ncc_one = ncc1[ncc1 < _SPLIT_NCC]
        n, nd = len(doubt), len(_SPLIT_DIRECTIONS)
        e = np.stack([np.cos(_SPLIT_DIRECTIONS), np.sin(_SPLIT_DIRECTIONS)], -1)  # (D, 2)
        centre = np.repeat(c_fit[doubt], nd, axis=0)  # rows (robot, direction), then the pair's two
        offset = r * np.tile(e, (n, 1))
        seeds = np.concatenate([centre + offset, centre - offset])  # (2 n D, 2)
        rows = n * nd
        partners = np.r_[np.arange(rows) + rows, np.arange(rows)][:, None]
        own = np.tile(np.repeat(doubt, nd), 2)
        p_c, p_cap, p_amp, p_ncc = fitter.fit_deblended(
            residual, c_fit[own], cap_fit[own], amp[own], iterations=6,
            start=(seeds, self._cap_guess(self.dev, seeds)), partners=partners)
        ok, p_q = self._accept(p_c, p_cap, p_amp, p_ncc, seeds, self._score_at(self.dev, p_c))
        others = cKDTree(c_fit)
        d, j = others.query(p_c, k=2)
        clear = np.where(j[:, 0] == own, d[:, 1], d[:, 0]) > _EXCLUSION * r
        good = ok & clear
        pair_ok = (good[:rows] & good[rows:]
                   & (np.hypot(*(p_c[:rows] - p_c[rows:]).T) > _EXCLUSION * r)).reshape(n, nd)
        pair_ncc = np.where(pair_ok, 0.5 * (p_ncc[:rows] + p_ncc[rows:]).reshape(n, nd), -np.inf)
        best = np.argmax(pair_ncc, axis=1)
        split = pair_ncc[np.arange(n), best] > ncc_one
        if not split.any():
            return c_fit, cap_fit, amp, quality
        pick = np.flatnonzero(split) * nd + best[split]  # the rows of the pairs kept
        pick = np.r_[pick, pick + rows]
        keep = np.setdiff1d(np.arange(len(c_fit)), doubt[split])
        c_fit, cap_fit = np.r_[c_fit[keep], p_c[pick]], np.r_[cap_fit[keep], p_cap[pick]]
        amp, quality = np.r_[amp[keep], p_amp[pick]], np.r_[quality[keep], p_q[pick]]
        keep = _suppress_duplicates(c_fit, quality, _EXCLUSION * r)
        return c_fit[keep], cap_fit[keep], amp[keep], quality[keep]

    def _unflip_deblended(self, fitter: "_TemplateFit", c_fit, cap_fit, amp, quality):
        """:meth:`_unflip` for robots in crowds, on the frame minus their neighbours: the other
        reading replaces a crowded fit where it is accepted, correlates better, and lands clear
        of the other robots. -> (c, cap, amp, quality)."""
        r = self.r
        crowded = np.flatnonzero(~_isolated(c_fit, 2.2 * r))
        if len(crowded) == 0:
            return c_fit, cap_fit, amp, quality
        residual = self.dev.copy()
        fitter.subtract(residual, c_fit, cap_fit, amp)
        c, a, m = c_fit[crowded], cap_fit[crowded], amp[crowded]
        ncc0 = fitter.fit_deblended(residual, c, a, m, iterations=0)[3]
        alt = c + r * np.stack([np.cos(a), np.sin(a)], -1)
        a_c, a_cap, a_amp, a_ncc = fitter.fit_deblended(residual, c, a, m, iterations=4,
                                                        start=(alt, a + math.pi))
        ok, a_q = self._accept(a_c, a_cap, a_amp, a_ncc, alt, self._score_at(self.dev, a_c))
        d, j = cKDTree(c_fit).query(a_c, k=2)
        other = np.where(j[:, 0] == crowded, d[:, 1], d[:, 0])
        better = ok & (a_ncc > ncc0) & (np.hypot(*(a_c - c).T) > 0.5 * r) & (other > _EXCLUSION * r)
        c_fit, cap_fit, amp, quality = c_fit.copy(), cap_fit.copy(), amp.copy(), quality.copy()
        i = crowded[better]
        c_fit[i], cap_fit[i], amp[i], quality[i] = a_c[better], a_cap[better], a_amp[better], a_q[better]
        keep = _suppress_duplicates(c_fit, quality, _EXCLUSION * r)
        return c_fit[keep], cap_fit[keep], amp[keep], quality[keep]

    def _fit_accept(self, fitter: "_TemplateFit", cand: np.ndarray, support: np.ndarray):
        """Fit candidates (C, 2) px on the frame -> the accepted ones' (c, cap, amp, quality)."""
        if len(cand) == 0:
            return np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0)
        cap_angle = self._cap_guess(self.dev, cand)
        c_fit, cap_fit, amp, ncc = fitter.fit(cand, cap_angle, iterations=2)
        hopeful = ncc >= self.cfg.min_match - 0.25  # two steps tell most non-robots apart: drop them early
        cand, support = cand[hopeful], support[hopeful]
        c_fit, cap_fit, amp, ncc = fitter.fit(c_fit[hopeful], cap_fit[hopeful], iterations=2,
                                              sample=fitter.last_sample[hopeful])
        ok, quality = self._accept(c_fit, cap_fit, amp, ncc, cand, support)
        self.last_fits = c_fit, ncc, ok, fitter.last_sample
        return c_fit[ok], cap_fit[ok], amp[ok], quality[ok]

    def blur_seen(self, cand: np.ndarray) -> float:
        """The blur (px) of the template family whose median correlation is highest over the
        isolated robots the last :meth:`_fit_accept` accepted or, with fewer than three (a blurred
        frame's robots fail the tests of a sharp template), over its isolated candidates the
        template fitted well, or else all its isolated candidates; NaN for fewer than three.
        Isolated: no matched-filter candidate (``cand`` (C, 2) px, all of the frame's) between
        1.3 and 3 radii (nearer ones are the robot's own side peaks), so that no neighbour's
        outline blurs the correlation. Read at the poses the current template found."""
        c, ncc, ok, sample = self.last_fits
        if len(c) < 3:
            return math.nan
        tree = cKDTree(cand)
        alone = (tree.query_ball_point(c, 3.0 * self.r, return_length=True)
                 == tree.query_ball_point(c, 1.3 * self.r, return_length=True))
        use = np.zeros(0, np.int64)
        for pick in (ok & alone, (ncc >= self.cfg.min_match) & alone, alone):  # the first with three
            use = np.flatnonzero(pick)
            if len(use) >= 3:
                break
        if len(use) < 3:
            return math.nan
        use = use[np.argsort(-ncc[use], kind="stable")[:64]]
        m, family = _blur_family(float(self.r), self.pad)
        sv = sample[use][:, m]
        sv -= sv.mean(axis=1, keepdims=True)
        norm = np.sqrt(np.einsum("ij,ij->i", sv, sv))
        score = np.median((sv @ family) / np.maximum(norm, 1e-12)[:, None], axis=0)  # (F,)
        k = int(np.argmax(score))
        if 0 < k < len(score) - 1:  # the parabola's peak through the best three
            den = score[k - 1] - 2 * score[k] + score[k + 1]
            step = 0.5 * (score[k - 1] - score[k + 1]) / den if den < 0 else 0.0
            return float(_BLUR_FAMILY[k] + np.clip(step, -0.5, 0.5) * (_BLUR_FAMILY[1] - _BLUR_FAMILY[0]))
        return float(_BLUR_FAMILY[k])

    def _deblend(self, fitter: "_TemplateFit", c_fit, cap_fit, amp, quality):
        """Explain away what is found: robots hidden in crowds stand out in the frame minus the
        fitted templates. Each pass fits what the residual shows near crowds, then refits the
        crowded robots on the frame minus their neighbours. -> the grown (c, cap, amp, quality)."""
        r = self.r
        residual = self.dev.copy() if self.work is None else self.work.get("residual", self.dev.shape)
        if self.work is not None:
            np.copyto(residual, self.dev)
        fitter.subtract(residual, c_fit, cap_fit, amp)
        focus = np.ones(len(c_fit), bool)  # where the residual changed since the last search
        for _ in range(self.cfg.deblend_passes):
            crowded = ~_isolated(c_fit, 2.2 * r)
            if not (crowded & focus).any():
                break  # only crowds hide robots
            new = self._candidates_near(residual, c_fit[crowded & focus])
            if len(new):
                tree = cKDTree(c_fit)
                far = tree.query(new, k=1)[0] > _EXCLUSION * r
                if not focus.all():  # a later pass: the residual changed next to the last pass's robots only
                    far &= cKDTree(c_fit[focus]).query(new, k=1)[0] < _REVEAL * r
                new, support_new = new[far], self._support()[far]
            if len(new) == 0:
                break
            fit_new = _TemplateFit(residual, r, self.pad, blur=self.blur)
            n_c, n_cap, n_amp, n_ncc = fit_new.fit(new, self._cap_guess(residual, new))
            n_ok, n_q = self._accept(n_c, n_cap, n_amp, n_ncc, new, support_new)
            # (in the first pass: later ones look only next to the robots the last one added)
            failed = np.flatnonzero(~n_ok) if focus.all() else np.zeros(0, np.int64)
            n_c, n_cap, n_amp, n_q = n_c[n_ok], n_cap[n_ok], n_amp[n_ok], n_q[n_ok]
            fitter.subtract(residual, n_c, n_cap, n_amp)
            # candidates that failed: robots beside their peaks, as where two touching robots' caps face
            s_c, s_cap, s_amp, s_q = self._fit_rings(residual, new[failed], np.concatenate([c_fit, n_c]))
            if len(s_c):
                fitter.subtract(residual, s_c, s_cap, s_amp)
                n_c, n_cap = np.concatenate([n_c, s_c]), np.concatenate([n_cap, s_cap])
                n_amp, n_q = np.concatenate([n_amp, s_amp]), np.concatenate([n_q, s_q])
            if len(n_c) == 0:
                break
            c_fit, cap_fit = np.concatenate([c_fit, n_c]), np.concatenate([cap_fit, n_cap])
            amp, quality = np.concatenate([amp, n_amp]), np.concatenate([quality, n_q])
            focus = np.r_[np.zeros(len(c_fit) - len(n_c), bool), np.ones(len(n_c), bool)]
            crowded = np.flatnonzero(~_isolated(c_fit, 2.2 * r))
            if len(crowded):
                out = fitter.fit_deblended(residual, c_fit[crowded], cap_fit[crowded], amp[crowded])
                # take the old templates out and the refitted ones in, in one go
                fitter.subtract(residual, np.r_[c_fit[crowded], out[0]], np.r_[cap_fit[crowded], out[1]],
                                np.r_[-amp[crowded], out[2]])
                c_fit[crowded], cap_fit[crowded], amp[crowded] = out[0], out[1], out[2]
            keep = _suppress_duplicates(c_fit, quality, _EXCLUSION * r)
            if len(keep) < len(c_fit):
                gone = np.setdiff1d(np.arange(len(c_fit)), keep)
                fitter.subtract(residual, c_fit[gone], cap_fit[gone], amp[gone], sign=-1.0)
                c_fit, cap_fit, amp, quality = c_fit[keep], cap_fit[keep], amp[keep], quality[keep]
                focus = focus[keep]
        self.last_residual = residual  # the frame minus the templates of the robots returned
        return c_fit, cap_fit, amp, quality

    def _fit_rings(self, residual, cand, found):
        """Fits seeded around the candidates (C, 2) px whose own fits failed: where two touching
        robots' caps face each other the matched filter puts its peak on the dark pair, a radius
        or more off either robot, too far for a fit from the peak to reach the robot it belongs
        to. Seeds a radius from each candidate in ``_RING_DIRECTIONS`` (not within 1.4 radii of a
        robot found) are fitted on ``residual`` (the frame minus the robots ``found`` (F, 2) so
        far); the accepted fits clear of those robots are kept, the best of each cluster.
        -> (c (S, 2), cap angle (S,), amp (S,), quality (S,))."""
        r = self.r
        none = np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0)
        if len(cand) == 0:
            return none
        e = r * np.stack([np.cos(_RING_DIRECTIONS), np.sin(_RING_DIRECTIONS)], -1)
        seeds = (cand[:, None, :] + e[None]).reshape(-1, 2)
        if len(found):  # a robot is two radii from those found: seeds nearer them than 1.4 miss it
            seeds = seeds[cKDTree(found).query(seeds, k=1)[0] > _RING_CLEAR * r]
        if len(seeds) == 0:
            return none
        fit_s = _TemplateFit(residual, r, self.pad, blur=self.blur)
        c, cap, amp, ncc = fit_s.fit(seeds, self._cap_guess(residual, seeds), iterations=2)
        hopeful = ncc >= self.cfg.min_match - 0.25  # (as in _fit_accept: drop most non-robots early)
        seeds = seeds[hopeful]
        c, cap, amp, ncc = fit_s.fit(c[hopeful], cap[hopeful], iterations=4, sample=fit_s.last_sample[hopeful])
        ok, quality = self._accept(c, cap, amp, ncc, seeds, self._score_at(self.dev, c), max_move=1.5 * r)
        if len(found):
            ok &= cKDTree(found).query(c, k=1)[0] > _EXCLUSION * r
        keep = np.flatnonzero(ok)
        keep = keep[_suppress_duplicates(c[keep], quality[keep], _EXCLUSION * r)]
        return c[keep], cap[keep], amp[keep], quality[keep]

    def _candidates_near(self, img: np.ndarray, xy: np.ndarray) -> np.ndarray:
        """Matched-filter candidates inside the bounding box of xy (padded), in frame px."""
        h, w = img.shape
        m = int(4 * self.r)
        x0, y0 = max(int(xy[:, 0].min()) - m, 0) & ~1, max(int(xy[:, 1].min()) - m, 0) & ~1
        x1, y1 = min(int(xy[:, 0].max()) + m, w), min(int(xy[:, 1].max()) + m, h)
        if x1 - x0 < 4 * self.r or y1 - y0 < 4 * self.r:
            self.peak_score = np.zeros(0)
            return np.zeros((0, 2))
        return self.candidates_mf(img[y0:y1, x0:x1]) + [x0, y0]

    def _support(self) -> np.ndarray:
        """The last candidates' peak strength, 1 = twice the score a candidate needs."""
        return self.peak_score / (2.0 * self.cfg.min_score)

    def _inner_patch(self, img: np.ndarray, c: np.ndarray):
        """The windows (K, P', P') of img around the robots at c (K, 2) px that the cap moment and
        the body test read (the inner disc of radius r - 1 around any centre within half a pixel
        of the window's middle), and their pixels' offsets px, py (K, P', P') from the centres."""
        m = min(self.pad, int(math.ceil(self.r - 0.5)))
        cint = np.rint(c).astype(np.int64)
        off = np.arange(-m, m + 1, dtype=np.float32)
        dv = self._patch(img, cint, m)
        px = off[None, None, :] + (cint[:, 0] - c[:, 0]).astype(np.float32)[:, None, None]
        py = off[None, :, None] + (cint[:, 1] - c[:, 1]).astype(np.float32)[:, None, None]
        return dv, px, py

    def _cap_guess(self, img: np.ndarray, c: np.ndarray) -> np.ndarray:
        mx, my, _ = _cap_moment(*self._inner_patch(img, c), self.r)
        return np.arctan2(my, mx)

    def _contrasts(self, c_fit, cap_fit) -> tuple[np.ndarray, np.ndarray]:
        """(K,) cap contrast and (K,) body brightness of robots at c_fit (K, 2) px with cap
        angles (K,) on the frame (see ``min_cap_contrast``, ``min_body_contrast``)."""
        return _contrast_body(*self._inner_patch(self.dev, c_fit), cap_fit, self.r)

    def _accept(self, c_fit, cap_fit, amp, ncc, cand, support, max_move: float | None = None):
        """Which fitted candidates are robots, and their quality in [0, 1]; a fit that moved
        ``max_move`` px (default a radius) or more from its candidate belongs to no robot."""
        cfg, r = self.cfg, self.r
        h, w = self.dev.shape
        inside = ((c_fit[:, 0] >= -0.5) & (c_fit[:, 0] <= w - 0.5) & (c_fit[:, 1] >= -0.5)
                  & (c_fit[:, 1] <= h - 0.5))
        moved = np.hypot(*(c_fit - cand).T) < (r if max_move is None else max_move)
        contrast, body = self._contrasts(c_fit, cap_fit)
        min_cap, min_body = cfg.min_cap_contrast, cfg.min_body_contrast
        if self.blur:  # what the blurred template shows instead of the generic one
            cap_ratio, body_drop = _blur_expectation(float(r), self.pad, self.blur)
            min_cap = min_cap * cap_ratio
            min_body = min_body - amp * body_drop
        ok = (inside & moved & (contrast >= min_cap) & (body >= min_body)
              & (ncc >= cfg.min_match) & (amp > 0.3) & (amp < 3.0))
        quality = (np.clip(support, 0, 1)
                   * np.clip(contrast / (2.0 * max(min_cap, 1e-9)), 0, 1)
                   * np.clip((ncc - cfg.min_match) / max(1.0 - cfg.min_match, 1e-9) * 2.0, 0, 1))
        return ok, quality


@functools.lru_cache(maxsize=8)
def _steerable_kernels(r: float, blur: float = 0.0):
    """Correlation kernels (float32, odd size) of the generic robot of radius r px (blurred to
    a total blur of ``blur`` px when that exceeds the generic look's half pixel): its rotation
    average (zero mean), its first angular harmonic (cos and sin parts), the score an ideal
    robot gets, and the rotation average before its mean was taken off (zero outside the disc:
    a correlation skips zero coefficients) with that mean."""
    extra = math.sqrt(max(blur * blur - 0.25, 0.0)) if blur > 0.5 else 0.0  # beyond the generic look
    pad = int(math.ceil(r + 1.5 + 2.0 * extra))
    up = 4
    k = (np.arange(-pad * up - up // 2, pad * up + up // 2 + 1) / up).astype(np.float32)
    u, v = np.meshgrid(k, k, indexing="xy")
    d = np.sqrt(u * u + v * v)
    phi = np.arctan2(v, u)
    inside = np.clip((r - d) * up + 0.5, 0, 1)
    # generic look: dark cap half (the cap's profile ~ cos phi), brighter body, dark ring
    t0 = inside * (-0.2 - 0.3 * np.exp(-0.5 * ((d - r + 0.45) / 0.3) ** 2))
    t1 = inside * (-0.8 * 0.5 * np.pi / 2) * np.sin(np.minimum(d / max(r - 0.5, 1e-6), 1.0) * np.pi / 2)
    n = 2 * pad + 1
    if extra:
        blur_up = lambda a: cv2.GaussianBlur(a.astype(np.float32), (0, 0), extra * up,
                                             borderType=cv2.BORDER_CONSTANT)
    else:
        blur_up = lambda a: a
    small = lambda a: cv2.resize(blur_up(a).astype(np.float32), (n, n), interpolation=cv2.INTER_AREA)
    raw0 = small(t0)
    mean0 = raw0.mean()
    k0 = raw0 - mean0
    kc, ks = small(t1 * np.cos(phi)), small(t1 * np.sin(phi))
    ideal = float((k0 * k0).sum() + (kc * kc).sum())
    for arr in (k0, kc, ks, raw0):
        arr.setflags(write=False)
    return k0, kc, ks, ideal, raw0, float(mean0)


@functools.lru_cache(maxsize=8)
def _shifted_kernels(r: float, blur: float = 0.0) -> tuple[np.ndarray, int]:
    """((n * n, 27) float32, n): the steerable kernels of :func:`_steerable_kernels` (divided by
    the ideal score) placed at each cell of the 3 x 3 block in the middle of an (n, n) patch,
    columns ordered (kernel, cell): one product gives the three responses at the nine cells."""
    k0, kc, ks, ideal = _steerable_kernels(r, blur)[:4]
    m = k0.shape[0]
    n = m + 2
    out = np.zeros((3, 9, n, n), np.float32)
    for i, k in enumerate((k0, kc, ks)):  # over the 3 kernels and 9 cells, once per radius
        for dy in range(3):
            for dx in range(3):
                out[i, 3 * dy + dx, dy:dy + m, dx:dx + m] = k / np.float32(ideal)
    out = np.ascontiguousarray(out.reshape(27, n * n).T)
    out.setflags(write=False)
    return out, n


_DENSE_REACH = 2.6  # blurred crowds: fits are seeded this many radii around the robots found
_SPLIT_NCC = 0.93  # a crowded robot fitted this poorly on the frame minus its neighbours may be two
_SPLIT_DIRECTIONS = np.arange(4) * (np.pi / 4)  # the axes along which such a fit is split in two
_RING_DIRECTIONS = np.arange(8) * (np.pi / 4)  # where an unexplained candidate's robot is looked for
_RING_CLEAR = 1.4  # ... and not nearer a robot found than this many radii
_BLUR_FAMILY = np.arange(1.0, 6.01, 0.5)  # template blurs (px) a frame's blur is read against
_EXCLUSION = 1.5  # two robots are never closer than this many radii (they would overlap)
_REVEAL = 3.5  # a robot taken out of the residual reveals what it hid within this many radii
_OUTLINE = 1.2  # matched-filter peaks this close to a robot's centre (radii) are on its outline


def _contrast_body(dv, px, py, cap, r):
    """(K,) cap contrast and (K,) body brightness of the patches dv (K, P, P) (I / I0 - 1) whose
    pixels lie at px, py (K, P, P) px from the robots' centres, cap angles cap (K,)."""
    dist = np.sqrt(px * px + py * py)
    mx, my, _ = _cap_moment(dv, px, py, r, dist)
    # first moment of a half-disc split: (contrast / 2) * 4 (r - 1) / (3 pi)
    contrast = np.hypot(mx, my) / (2.0 * (r - 1.0) / (3.0 * math.pi))
    ux, uy = np.cos(cap).astype(np.float32)[:, None, None], np.sin(cap).astype(np.float32)[:, None, None]
    # the uncapped half's brightness, inside the refraction ring and off the terminator
    core = np.clip(np.float32(r - 2.5) - dist, 0.0, 1.0) * ((px * ux + py * uy) < -1.0)
    body = (dv * core).sum(axis=(1, 2)) / np.maximum(core.sum(axis=(1, 2)), 1e-9)
    return contrast, body


@functools.lru_cache(maxsize=8)
def _blur_family(r: float, pad: int) -> tuple[np.ndarray, np.ndarray]:
    """The pixels the normalised correlation uses (M,) bool and, for each blur of _BLUR_FAMILY,
    the template there minus its mean and divided by its norm, as columns (M', F) float32."""
    m = _fit_grid(r, pad)[7][4]
    cols = []
    for b in _BLUR_FAMILY:  # over the family's few templates, once per radius
        tc = _fit_grid(r, pad, float(b))[7][5].astype(np.float64)
        cols.append(tc / math.sqrt(float(tc @ tc)))
    family = np.stack(cols, -1).astype(np.float32)
    family.setflags(write=False)
    return m, family


def _blur_px(cfg: TrackingConfig, r_px: float) -> float:
    """The template's blur in px for ``defocus_sigma_um`` (0: the generic template's own)."""
    blur = cfg.defocus_sigma_um * r_px / (0.5 * cfg.robot_diameter_um)
    return blur if blur > 1.0 else 0.0


@functools.lru_cache(maxsize=8)
def _blur_expectation(r: float, pad: int, blur: float) -> tuple[float, float]:
    """What the template blurred by ``blur`` px shows next to the generic one: (the ratio of their
    cap contrasts, how much darker its body is at amplitude 1) as :func:`_contrast_body` reads them."""
    k = np.arange(-pad, pad + 1, dtype=np.float32)
    px, py = np.meshgrid(k, k, indexing="xy")
    looks = [_contrast_body(_fit_grid(r, pad, b)[6][None], px[None], py[None], np.zeros(1), r)
             for b in (0.0, blur)]
    (c0, b0), (c1, b1) = ((float(c[0]), float(b[0])) for c, b in looks)
    return c1 / c0, b0 - b1


def _isolated(c: np.ndarray, dist: float) -> np.ndarray:
    """(K,) bool: no other point within dist."""
    alone = np.ones(len(c), bool)
    if len(c) >= 2:
        alone[cKDTree(c).query_pairs(dist, output_type="ndarray").ravel()] = False
    return alone


@functools.lru_cache(maxsize=32)
def _fit_grid(r: float, pad: int, blur: float = 0.0):
    """The fit's fixed arrays for robots of radius r px in (P, P) windows, P = 2 pad + 1 (read-only):
    u, v (P, P) px offsets (u along columns); window (P, P) weights; in (M,) flat indices of the
    pixels the window weighs (about half of the square); uf, vf (M,) their offsets; the generic
    template (P, P) (a blurred disc: dark cap on the +u half, slightly bright body, dark refraction
    ring; blurred by ``blur`` px where that exceeds its generic one pixel); and that template's
    Jacobian terms (see :func:`_fit_jacobian`)."""
    k = np.arange(-pad, pad + 1, dtype=np.float32)
    u, v = np.meshgrid(k, k, indexing="xy")
    d = np.sqrt(u ** 2 + v ** 2)
    window = np.clip(r + 1.0 - d, 0.0, 1.0)
    inside_w = np.flatnonzero(window.reshape(-1) > 0)
    uf, vf = u.reshape(-1)[inside_w], v.reshape(-1)[inside_w]
    up = 4
    ku = (np.arange(-pad * up - up // 2, pad * up + up // 2 + 1) / up).astype(np.float32)
    uu, vv = np.meshgrid(ku, ku, indexing="xy")
    dd = np.sqrt(uu * uu + vv * vv)
    inside = np.clip((r - dd) * up + 0.5, 0, 1)
    cap = np.clip(0.5 + uu * up, 0, 1)
    t = inside * (-0.6 * cap + 0.2 * (1 - cap) - 0.3 * np.exp(-0.5 * ((dd - r + 0.9) / 0.6) ** 2))
    if blur > 1.0:  # drawn on a grid wide enough for the blur's tails, then cut to the window
        m = int(math.ceil(3.0 * blur)) * up
        t = cv2.GaussianBlur(np.pad(t, m), (0, 0), blur * up, borderType=cv2.BORDER_CONSTANT)[m:-m, m:-m]
    else:
        t = cv2.GaussianBlur(t, (0, 0), 1.0 * up)
    n = 2 * pad + 1
    template = cv2.resize(t, (n, n), interpolation=cv2.INTER_AREA).astype(np.float32)
    out = (u, v, window, inside_w, uf, vf, template)
    for arr in out:
        arr.setflags(write=False)
    return out + (_fit_jacobian(template, u, v, inside_w, window),)


def _fit_jacobian(template, u, v, inside_w, window):
    """(t, j, jj, win, ncc_mask, tc, normal0_inv) of a (P, P) template at the window's M pixels:
    the template t (M,), the Jacobian columns j (M, 5) [T, 1, -T_u, -T_v, dT/dtheta] (the
    amplitude factors are pulled out), their products jj (M, 25), the window's weights win (M,),
    the pixels the normalised correlation uses (M,) bool, the template there minus its mean, and
    the inverse (5, 5) of the normal matrix of a fit's first step (the window's weights, amplitude 1)."""
    tv2, tu2 = np.gradient(template)
    rot = (v * tu2 - u * tv2).reshape(-1)[inside_w]  # d T / d theta for a rotation of the grid
    t, tu, tv = (a.reshape(-1)[inside_w] for a in (template, tu2, tv2))
    j = np.stack([t, np.ones_like(t), -tu, -tv, rot], -1).astype(np.float32)
    jj = (j[:, :, None] * j[:, None, :]).reshape(len(j), 25)
    win = window.reshape(-1)[inside_w].astype(np.float32)
    m = win > 0.5
    tc = t[m] - t[m].mean()
    # the inverse normal matrix of a fit's first step (the window's weights alone, amplitude 1)
    normal0_inv = np.linalg.inv((win @ jj).astype(np.float64).reshape(5, 5) + _EYE5_1E9)
    out = (t, j, jj, win, m, tc, normal0_inv)
    for arr in out:
        arr.setflags(write=False)
    return out


_EYE5_1E9 = 1e-9 * np.eye(5)  # the fit's normal equations' regularisation
_STEP_LO = np.array([-1.5, -1.5, -0.4])  # the largest step of a fit's iteration: du, dv px, dtheta rad
_STEP_HI = -_STEP_LO


class _TemplateFit:
    """Gauss-Newton fit of a robot template (in the robot's frame: cap along +u) to every
    candidate at once: centre, cap angle, contrast and offset; robust to neighbours' pixels."""

    def __init__(self, dev: np.ndarray, r: float, pad: int, template: np.ndarray | None = None,
                 blur: float = 0.0):
        self.dev, self.r, self.pad = dev, r, pad
        grid = _fit_grid(float(r), int(pad), float(blur))
        self.u, self.v, self.window, self._in, self.uf, self.vf = grid[:6]
        self._win_in = self.window.reshape(-1)[self._in]  # the window's weights at its pixels
        self.template = grid[6] if template is None else template
        # the template's terms of the normal equations: shared while the template is the generic one
        self._jac = grid[7] if template is None or template is grid[6] else _fit_jacobian(
            self.template, self.u, self.v, self._in, self.window)
        self._win_sum = self._jac[3].sum()
        self._own = np.zeros(0)  # amplitudes of the robots whose own template is put back (deblended)
        self._uv1: np.ndarray | None = None  # (3, M) 1, u, v at the window's pixels (see _maps)
        self._own_pose = None  # where those templates were, (c (K, 2), angle (K,)), if not the start

    def _maps(self, x, y, ca, sa) -> tuple[np.ndarray, np.ndarray]:
        """(K, M) float32 x + u ca - v sa, y + u sa + v ca at the window's pixels (u, v): the grid
        turned by an angle (cos ca, sin sa (K,)) and placed at (x, y) (K,), in one product."""
        if self._uv1 is None:
            self._uv1 = np.stack([np.ones_like(self.uf), self.uf, self.vf])  # (3, M)
        a = np.empty((2, len(x), 3), np.float32)
        a[0, :, 0], a[0, :, 1], a[0, :, 2] = x, ca, -sa
        a[1, :, 0], a[1, :, 1], a[1, :, 2] = y, sa, ca
        m = a @ self._uv1
        return m[0], m[1]

    def _sample(self, c: np.ndarray, angle: np.ndarray) -> np.ndarray:
        """(K, M) the frame at the window's pixels of every robot's rotated grid."""
        mx, my = self._maps(c[:, 0], c[:, 1], np.cos(angle), np.sin(angle))
        return cv2.remap(self.dev, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    def _own_at(self, c, angle, c0, a0, own) -> np.ndarray:
        """(K, M) the robot's removed template (placed at c0, a0) as seen from the grid at c,
        angle."""
        # the grid's pixels in the template's frame: its centre there, plus the grid turned by
        # the angle between the two
        cb, sb = np.cos(a0), np.sin(a0)
        ex, ey = c[:, 0] - c0[:, 0], c[:, 1] - c0[:, 1]
        da = angle - a0
        tu, tv = self._maps(ex * cb + ey * sb + self.pad, ey * cb - ex * sb + self.pad, np.cos(da), np.sin(da))
        t = cv2.remap(self.template, tu, tv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
        # the rendered sprite was cut by the window around its rounded centre: close enough here
        t *= own.astype(np.float32)[:, None]
        return t

    @staticmethod
    def _partner_rows(partners: np.ndarray):
        """(rows, p, has) of a partner table (K, P): the robots with a partner in each column
        (``has``, one index array a column), and those rows and their partners, all columns
        concatenated (what :meth:`_minus_partners` reads at every step of a fit)."""
        has = [np.flatnonzero(col >= 0) for col in partners.T]  # over the partner columns, two at most
        rows = np.concatenate(has)
        p = np.concatenate([col[h] for col, h in zip(partners.T, has)])
        return rows, p, has

    def _minus_partners(self, s, c, angle, amp, partner_rows) -> np.ndarray:
        """(K, M) samples s minus every robot's partners' templates seen from its grid
        (``partner_rows``: :meth:`_partner_rows` of the partner table)."""
        rows, p, has = partner_rows
        s = s.copy()
        if len(rows) == 0:
            return s
        t = self._own_at(c[rows], angle[rows], c[p], angle[p], amp[p])  # all the columns at once
        at = 0
        for h in has:  # the columns in turn: a row is in each at most once
            s[h] -= t[at:at + len(h)]
            at += len(h)
        return s

    def subtract(self, img: np.ndarray, c: np.ndarray, angle: np.ndarray, amp: np.ndarray,
                 sign: float = 1.0) -> None:
        """img -= sign * amp * template of every robot, rotated and placed (in place)."""
        k, p = len(c), self.u.shape[0]
        if k == 0:
            return
        # the sprites at the window's pixels only (its weight is 0 elsewhere)
        cint = np.rint(c).astype(np.int64)
        dx = self.uf[None] + (cint[:, 0] - c[:, 0]).astype(np.float32)[:, None]  # pixel - centre
        dy = self.vf[None] + (cint[:, 1] - c[:, 1]).astype(np.float32)[:, None]
        ca = np.cos(angle).astype(np.float32)[:, None]
        sa = np.sin(angle).astype(np.float32)[:, None]
        tu = dx * ca + dy * sa + np.float32(self.pad)  # template column
        tv = dy * ca - dx * sa + np.float32(self.pad)
        sprites = cv2.remap(self.template, tu, tv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                            borderValue=0.0)
        sprites *= (sign * amp).astype(np.float32)[:, None] * self._win_in[None]
        # every robot's window pixels at once, in the robots' order (overlaps accumulate as a loop
        # over the robots would); pixels outside the frame are dropped
        h, w = img.shape
        x, y = cint[:, 0], cint[:, 1]
        ou, ov = self.uf.astype(np.int64), self.vf.astype(np.int64)
        pad = self.pad
        if ((x >= pad) & (x < w - pad) & (y >= pad) & (y < h - pad)).all():
            flat = (y * w + x)[:, None] + (ov * w + ou)[None]
            vals = sprites
        else:
            rows = np.broadcast_to(y[:, None] + ov[None], sprites.shape)
            cols = np.broadcast_to(x[:, None] + ou[None], sprites.shape)
            inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
            flat, vals = rows[inside] * w + cols[inside], sprites[inside]
        if img.flags.c_contiguous:
            np.subtract.at(img.reshape(-1), flat.reshape(-1), vals.reshape(-1))
        else:
            np.subtract.at(img, np.divmod(flat.reshape(-1), w), vals.reshape(-1))

    def fit_deblended(self, residual, c, angle, amp, iterations: int = 2, start=None, partners=None):
        """Refit robots on ``residual`` (the frame minus every robot's fitted template, theirs
        included): each one's own template is put back while it is fitted. ``start``: (c, angle)
        to start the fits from instead of the robots' own (K, 2) px and (K,) rad; ``partners``:
        as in :meth:`fit`."""
        saved = self.dev
        self.dev = residual
        self._own = amp
        self._own_pose = (c, angle)
        try:
            c_s, a_s = (c, angle) if start is None else start
            return self.fit(c_s, a_s, iterations, add_own=True, partners=partners)
        finally:
            self.dev = saved
            self._own_pose = None

    def fit(self, c: np.ndarray, angle: np.ndarray, iterations: int = 4, add_own: bool = False,
            sample: np.ndarray | None = None, partners: np.ndarray | None = None):
        """-> centres (K, 2) px, cap angles (K,), contrast relative to the template (K,),
        normalised correlation with the template inside the disc (K,). ``sample``: the frame
        already sampled at (c, angle) ((K, M), what the last fit left in ``last_sample``).
        ``partners`` (K, P) int: indices (in this batch, -1 for none) of robots fitted jointly
        with each one: every step fits a robot on the frame minus its partners' current templates
        (a joint least-squares fit of the group, iterated)."""
        t, j, jj, win, m, tv_, normal0_inv = self._jac
        c = c.astype(np.float64)  # (copies)
        angle = angle.astype(np.float64)
        k = len(c)
        amp = np.ones(k)
        tf = t
        own = self._own.copy() if add_own else None
        c0, a0 = (c.copy(), angle.copy()) if self._own_pose is None or not add_own else (
            np.asarray(self._own_pose[0], np.float64), np.asarray(self._own_pose[1], np.float64))
        scale_d = np.ones((k, 5))  # the Jacobian's amplitude factors [1, 1, amp, amp, amp]
        partner_rows = None if partners is None else self._partner_rows(partners)
        w = None  # the window's weights times the robust ones (K, M); None: the window's alone
        for it in range(iterations):
            s = self._sample(c, angle) if it > 0 or sample is None else sample
            if own is not None:  # the robot's own template was taken out with the others: put it back
                s = s + self._own_at(c, angle, c0, a0, own)
            if partners is not None:
                s = self._minus_partners(s, c, angle, amp, partner_rows)
            sf = s
            if w is None:  # the first step: every robot has the same normal matrix (amplitude 1)
                rhs = ((sf * win) @ j).astype(np.float64)
                sol = rhs @ normal0_inv.T
            else:
                a_mat = (w @ jj).astype(np.float64).reshape(k, 5, 5)
                a_mat *= scale_d[:, :, None]
                a_mat *= scale_d[:, None, :]
                a_mat += _EYE5_1E9
                rhs = ((w * sf) @ j).astype(np.float64)
                rhs *= scale_d
                sol = np.linalg.solve(a_mat, rhs[..., None])[..., 0]
            amp, off = sol[:, 0], sol[:, 1]
            steps = np.minimum(np.maximum(sol[:, 2:], _STEP_LO), _STEP_HI)  # du, dv (px), dtheta (rad)
            ca, sa = np.cos(angle), np.sin(angle)
            c[:, 0] += steps[:, 0] * ca - steps[:, 1] * sa
            c[:, 1] += steps[:, 0] * sa + steps[:, 1] * ca
            angle += steps[:, 2]
            res = amp.astype(np.float32)[:, None] * tf[None, :]
            res += off.astype(np.float32)[:, None]
            np.subtract(sf, res, out=res)
            scale = 1.25 * (np.abs(res) @ win) / self._win_sum + np.float32(1e-6)  # ~ the residual's sigma
            res *= (0.5 / scale)[:, None]
            np.multiply(res, res, out=res)
            res += np.float32(1.0)
            w = np.divide(win, res, out=res)  # the window's weights times 1 / (1 + (res / 2 sigma)^2)
            scale_d[:, 2:] = amp[:, None]
        s = self._sample(c, angle)
        if own is not None:
            s = s + self._own_at(c, angle, c0, a0, own)
        if partners is not None:
            s = self._minus_partners(s, c, angle, amp, partner_rows)
        sv = s[:, m]
        sv = sv - sv.mean(axis=1, keepdims=True)
        ncc = (sv @ tv_) / np.maximum(np.sqrt((sv * sv).sum(axis=1) * (tv_ @ tv_)), 1e-12)
        self.last_sample = None if own is not None or partners is not None else s
        return c, angle, amp, ncc


def _cap_moment(dv, px, py, r, dist=None):
    """First moment (K,), (K,) of the darkness -dv over the inner disc (radius r - 1, clear of
    neighbours' edges) about the centre, and that disc's weights (K, P, P). ``dist``: the
    pixels' distances from the centre, if at hand."""
    disc = np.clip(np.float32(r - 1.0) - (np.sqrt(px * px + py * py) if dist is None else dist), 0.0, 1.0)
    area = disc.sum(axis=(1, 2))
    wd = disc * dv
    return -(wd * px).sum(axis=(1, 2)) / area, -(wd * py).sum(axis=(1, 2)) / area, disc


def _windows(arr: np.ndarray, n: int) -> np.ndarray:
    """(H - n + 1, W - n + 1, n, n) read-only view of every n x n window of arr (H, W), as
    np.lib.stride_tricks.sliding_window_view gives it, without its checks."""
    h, w = arr.shape
    return np.lib.stride_tricks.as_strided(arr, (h - n + 1, w - n + 1, n, n), arr.strides * 2, writeable=False)


def _strongest(xy: np.ndarray, score: np.ndarray, min_dist: float) -> np.ndarray:
    """(K,) bool: no point within min_dist has a higher score (ties: the first one wins)."""
    best = np.ones(len(xy), bool)
    if len(xy) < 2:
        return best
    pairs = cKDTree(xy).query_pairs(min_dist, output_type="ndarray")
    if len(pairs):
        i, j = pairs[:, 0], pairs[:, 1]
        j_wins = (score[j] > score[i]) | ((score[j] == score[i]) & (j < i))
        best[np.where(j_wins, i, j)] = False
    return best


def _suppress_duplicates(xy: np.ndarray, quality: np.ndarray, min_dist: float) -> np.ndarray:
    """Indices to keep: the best of any group of centres closer than min_dist."""
    if len(xy) < 2:
        return np.arange(len(xy))
    pairs = cKDTree(xy).query_pairs(min_dist, output_type="ndarray")
    if len(pairs) == 0:
        return np.arange(len(xy))
    rank = np.empty(len(xy), np.int64)
    rank[np.argsort(-quality, kind="stable")] = np.arange(len(xy))
    keep = np.ones(len(xy), bool)
    # visit the close pairs from the best detection down: the better one wins
    order = np.argsort(np.minimum(rank[pairs[:, 0]], rank[pairs[:, 1]]), kind="stable")
    for i, j in pairs[order]:  # over close pairs only, few
        if keep[i] and keep[j]:
            keep[j if rank[i] < rank[j] else i] = False
    return np.flatnonzero(keep)


def _off_rods(c_px, rods_px, r_px, cfg: TrackingConfig, cal: Calibration) -> np.ndarray:
    """(K,) bool: the robot's centre is not inside a rod's body (a sphere touching a rod sits at
    half the rod's width plus its radius from the axis; a centre much closer is the rod's edge)."""
    keep = np.ones(len(c_px), bool)
    half_l = 0.5 * cfg.rod_length_um / cal.um_per_px
    reach = 0.5 * cfg.rod_width_um / cal.um_per_px + 0.5 * r_px
    for x, y, phi in rods_px:
        dx, dy = c_px[:, 0] - x, c_px[:, 1] - y
        u = dx * math.cos(phi) + dy * math.sin(phi)
        v = -dx * math.sin(phi) + dy * math.cos(phi)
        # the ellipsoid narrows towards its tips
        half_w = reach * np.sqrt(np.clip(1.0 - (u / half_l) ** 2, 0.0, 1.0))
        keep &= ~((np.abs(u) < half_l) & (np.abs(v) < np.maximum(half_w, 0.5 * r_px)))
    return keep


def _flag_near(quality: np.ndarray, xy_px: np.ndarray, boxes: list, r_px: float) -> np.ndarray:
    q = quality.copy()
    for x0, y0, x1, y1 in boxes:
        near = ((xy_px[:, 0] > x0 - 2 * r_px) & (xy_px[:, 0] < x1 + 2 * r_px)
                & (xy_px[:, 1] > y0 - 2 * r_px) & (xy_px[:, 1] < y1 + 2 * r_px))
        q[near] = np.minimum(q[near], 0.1)
    return q


# ====================================================================================== rods
@functools.lru_cache(maxsize=16)
def _disc_offsets(radius: int) -> tuple[np.ndarray, np.ndarray]:
    """(dy, dx) int offsets of the pixels cv2.circle fills for a disc of this radius."""
    n = 2 * radius + 1
    canvas = np.zeros((n, n), np.uint8)
    cv2.circle(canvas, (radius, radius), radius, 1, -1)
    dy, dx = np.nonzero(canvas)
    return dy - radius, dx - radius


def _stamp(img: np.ndarray, centres: np.ndarray, radius: int, value: int) -> None:
    """Fill discs of ``radius`` px around integer centres (K, 2) x, y in img (in place), as
    cv2.circle(img, centre, radius, value, -1) would, clipped at the edges."""
    if len(centres) == 0:
        return
    dy, dx = _disc_offsets(radius)
    ys = (centres[:, 1, None] + dy[None, :]).ravel()
    xs = (centres[:, 0, None] + dx[None, :]).ravel()
    ok = (ys >= 0) & (ys < img.shape[0]) & (xs >= 0) & (xs < img.shape[1])
    img[ys[ok], xs[ok]] = value


def _dark_regions(dev, robots_px, r_px, cfg: TrackingConfig, cal: Calibration, half=None,
                  work: _Buffers | None = None):
    """Rods and large dark blobs -> (rods (R, 3) x_px, y_px, phi_px; quality (R,);
    bubble boxes [(x0, y0, x1, y1) px]; messages; the messages about bubbles). ``half``: dev at
    half resolution (cv2.INTER_AREA), if at hand; ``work``: buffers for the masks."""
    h, w = dev.shape
    if half is None:
        half = cv2.resize(dev, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
    buf = (lambda name, dtype: None) if work is None else (lambda name, dtype: work.get(name, half.shape, dtype))
    mask = cv2.compare(half, -cfg.rod_threshold, cv2.CMP_LT, dst=buf("dark", np.uint8))  # (0 or 255)
    k = max(3, int(round(0.3 * cfg.rod_width_um / cal.um_per_px)) | 1)  # half-res px, < the rod's width
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)),
                            dst=buf("dark_opened", np.uint8))
    robot_mask = None  # the robots' discs at full resolution, marked around each rod (below)
    stamped = np.zeros(len(robots_px), bool)
    # erase the robots' discs (caps are dark too)
    _stamp(mask, np.rint(robots_px[:, :2] / 2 - 0.25).astype(np.int64), int(math.ceil((r_px + 1.5) / 2)), 0)
    # Grana's block-based labelling: the same labels as the default, its statistics ~3x faster
    n, labels, stats, _ = cv2.connectedComponentsWithStatsWithAlgorithm(mask, 8, cv2.CV_32S, cv2.CCL_GRANA,
                                                                          labels=buf("dark_labels", np.int32))
    s = cal.um_per_px
    length_px, width_px = cfg.rod_length_um / s, cfg.rod_width_um / s
    robot_area_half = math.pi * r_px * r_px / 4
    rods, quality, bubbles, msgs, bubble_msgs = [], [], [], [], []
    for k in range(1, n):  # over dark components, few per frame
        x0, y0, bw, bh, area = (int(v) for v in stats[k])
        if area < 0.5 * robot_area_half:
            continue
        sub = (labels[y0:y0 + bh, x0:x0 + bw] == k).astype(np.uint8)
        m = cv2.moments(sub, binaryImage=True)
        mu20, mu02, mu11 = m["mu20"] / m["m00"], m["mu02"] / m["m00"], m["mu11"] / m["m00"]
        spread = math.sqrt(max((mu20 - mu02) ** 2 + 4 * mu11 * mu11, 0.0))
        l1, l2 = 0.5 * (mu20 + mu02 + spread), 0.5 * (mu20 + mu02 - spread)
        length, width = 2 * math.sqrt(3 * max(l1, 0)) * 2, 2 * math.sqrt(3 * max(l2, 0)) * 2  # full-res px
        touches = x0 == 0 or y0 == 0 or x0 + bw >= w // 2 or y0 + bh >= h // 2
        rodlike = (0.3 * width_px <= width <= 2.5 * width_px and length >= 4 * width
                   and length <= 1.4 * length_px and (length >= 0.55 * length_px or touches))
        box = (2 * x0, 2 * y0, 2 * (x0 + bw), 2 * (y0 + bh))
        if rodlike:
            cx = 2 * (x0 + m["m10"] / m["m00"]) + 0.5
            cy = 2 * (y0 + m["m01"] / m["m00"]) + 0.5
            phi = 0.5 * math.atan2(2 * mu11, mu20 - mu02)
            if robot_mask is None:
                robot_mask = np.zeros((h, w), np.uint8)
            # the robots whose discs _refine_rod may read (its window along the rod, wherever it
            # moves the rod to) and that are not marked yet
            near = ~stamped & (np.hypot(robots_px[:, 0] - cx, robots_px[:, 1] - cy)
                               < 0.75 * length_px + width_px + r_px + 10.0)
            _stamp(robot_mask, np.rint(robots_px[near, :2]).astype(np.int64), int(math.ceil(r_px + 2.0)), 1)
            stamped |= near
            rod, q, _, _ = _refine_rod(dev, robot_mask, np.array([cx, cy, phi]), length_px, width_px)
            if touches:
                q = min(q, 0.2)
                xy = cal.px_to_um(rod[:2])
                msgs.append(f"a rod touches the frame edge near ({xy[0]:.0f}, {xy[1]:.0f}) um: its centre "
                            "is unreliable (quality 0.2)")
            rods.append(rod)
            quality.append(q)
        elif area > cfg.bubble_area_robots * robot_area_half:
            bubbles.append(box)
            xy = cal.px_to_um(np.array([(box[0] + box[2]) / 2, (box[1] + box[3]) / 2]))
            bubble_msgs.append(f"a large dark region ({area * 4 * s * s:.0f} um^2, a bubble or debris?) "
                               f"near ({xy[0]:.0f}, {xy[1]:.0f}) um: robots on it are flagged low quality")
            msgs.append(bubble_msgs[-1])
    rods_arr = np.array(rods).reshape(-1, 3)
    return rods_arr, np.array(quality, dtype=np.float64), bubbles, msgs, bubble_msgs


def _refine_rod(dev, robot_mask, rod, length_px, width_px, iterations: int = 6):
    """Sub-pixel rod centre and axis from the darkness profile sampled in the rod's frame,
    leaving out what robots hide (and its mirror image, so that hiding does not bias).
    -> (x_px, y_px, phi_px) (3,), quality (the share of the rod seen), the mean darkness of the
    core's central part that robots leave visible (0 if none is), whether the iterations settled
    (the last correction under a twentieth of a pixel and a thirtieth of a degree)."""
    x, y, phi = (float(v) for v in rod)
    half_l = 0.5 * length_px + 0.5 * width_px + 4.0
    half_w = 0.25 * width_px + 0.5  # the core: robots touching the rod do not reach it
    u = np.arange(-math.ceil(half_l), math.ceil(half_l) + 1, dtype=np.float32)
    v = np.arange(-math.ceil(half_w), math.ceil(half_w) + 1, dtype=np.float32)
    valid_frac, darkness, settled = 0.0, 0.0, False
    for _ in range(iterations):  # the core window shrinks each correction: iterate to the fixed point
        cp, sp = math.cos(phi), math.sin(phi)
        mx = (x + u[None, :] * cp - v[:, None] * sp).astype(np.float32)
        my = (y + u[None, :] * sp + v[:, None] * cp).astype(np.float32)
        dark = -cv2.remap(dev, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
        hidden = cv2.remap(robot_mask, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                           borderValue=1) > 0
        hidden |= hidden[::-1, :]  # mirror across the axis
        col_ok = ~hidden.any(axis=0)
        dark = np.maximum(dark, 0.0)
        weight = dark.sum(axis=0)
        central = np.abs(u) <= 0.4 * length_px
        use = col_ok & central & (weight > 0)
        darkness = float(weight[use].mean()) / len(v) if use.any() else 0.0
        off = slope = shift = 0.0
        if use.sum() >= 5:
            s_c = (dark * v[:, None]).sum(axis=0)[use] / weight[use]
            uu, ww = u[use].astype(np.float64), weight[use].astype(np.float64)
            a_mat = np.stack([np.ones_like(uu), uu], -1) * ww[:, None]
            sol, *_ = np.linalg.lstsq(a_mat, s_c * ww, rcond=None)
            off, slope = float(sol[0]), float(sol[1])
            x -= off * sp
            y += off * cp
            phi += math.atan(slope)
        # along the axis: darkness-weighted centroid over column pairs seen on both sides
        sym = col_ok & col_ok[::-1]
        prof = np.where(sym, weight, 0.0)
        if prof.sum() > 0:
            shift = float((prof * u).sum() / prof.sum())
            x += shift * math.cos(phi)
            y += shift * math.sin(phi)
        valid_frac = float(sym.mean())
        settled = abs(off) < 0.05 and abs(shift) < 0.05 and abs(slope) < 5e-4
        if settled:
            break  # at the fixed point (to a twentieth of a pixel, a thirtieth of a degree)
    quality = float(np.clip(valid_frac / 0.5, 0.0, 1.0))
    return np.array([x, y, math.fmod(phi, math.pi)]), quality, darkness, settled


# ====================================================================================== tracker
@dataclass(frozen=True)
class TrackEvent:
    """A change in the slot table: ``kind`` is 'new' (a robot took a slot), 'lost' (a slot's
    robot was not seen this frame), 'found' (a lost robot seen again), 'freed' (a lost slot
    given up), 'overflow' (more robots than slots: a detection was dropped) or 'ambiguous'
    (two robots could have swapped: the link is flagged)."""

    kind: str
    slot: int
    t_s: float
    xy_um: tuple[float, float]


@dataclass
class TrackState:
    """The slot table after one frame.

    Attributes:
        t_s: the frame's time stamp, s.
        robots_um: (n_max, 3) x_um, y_um, theta_rad per slot (last known for lost slots, NaN
            for free slots).
        present: (n_max,) bool, the slot's robot was detected in this frame.
        assigned: (n_max,) bool, the slot holds a robot (present or lost for a few frames).
        missed: (n_max,) int, frames since the slot's robot was last seen.
        quality: (n_max,) detection quality of this frame (0 where not present).
        rods_um: (n_rods, 3) X_um, Y_um, phi_rad with phi unwrapped over time (no pi jumps).
        rod_present: (n_rods,) bool.
        events: what changed in this frame.
        detections: the frame's raw detections.
    """

    t_s: float
    robots_um: np.ndarray
    present: np.ndarray
    assigned: np.ndarray
    missed: np.ndarray
    quality: np.ndarray
    rods_um: np.ndarray
    rod_present: np.ndarray
    events: tuple[TrackEvent, ...] = ()
    detections: Detections | None = field(default=None, repr=False)


class Tracker:
    """Identities across frames: a slot table of ``n_max`` robots and ``n_rods`` rods.

    Args:
        calibration: the camera's px <-> um transform.
        n_max: number of robot slots.
        max_step_um: largest displacement between two frames that is still the same robot (and
            rod centre); a lost robot may be found within ``max_step_um * (missed + 1)``.
        config: detection settings.
        keep_frames: frames a vanished robot keeps its slot before the slot is freed.
        n_rods: number of rod slots.
        swap_margin_um: two links whose swap would cost less extra distance than this are
            reported as 'ambiguous' (default: one robot radius).
        search_every: every this many frames the whole frame is searched for robots; in the
            frames between, only patches around the tracked robots and the rods are read: the
            robots are fitted from where they were (they must move less than a robot radius per
            frame) and the rods refined, with the last search's illumination. Such a frame is
            searched instead when a tracked robot is not found within a radius of where it was,
            a detection's quality drops below ``min_quality``, a rod is not seen where it was,
            the illumination changed, or a sparse check (every 4th pixel of every 4th row) sees
            dark pixels that no tracked robot, rod or dark spot of the last search explains (a
            newcomer's cap, a bubble); and every frame is searched while a slot's robot is lost,
            unless it was lost partly outside the frame (its centre within a radius of the edge:
            it may have left; the sparse check and the next search see it come back, as they see
            newcomers). 1: search every frame. A robot that comes into view is found at once if
            the sparse check sees it, else within this many frames.

    After :meth:`detect` (or :meth:`update`), ``last_searched`` says whether the frame was
    searched as a whole and ``last_fallback`` why a frame meant to be fitted locally was
    searched (None when it was not).
    """

    def __init__(self, calibration: Calibration, *, n_max: int, max_step_um: float,
                 config: TrackingConfig | None = None, keep_frames: int = 5, n_rods: int = 1,
                 swap_margin_um: float | None = None, search_every: int = 4):
        if not isinstance(calibration, Calibration):
            raise TypeError(f"calibration must be a Calibration, got {type(calibration).__name__}")
        for name, v, lo in (("n_max", n_max, 1), ("keep_frames", keep_frames, 0), ("n_rods", n_rods, 0),
                            ("search_every", search_every, 1)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise ValueError(f"Tracker {name} must be an int >= {lo}, got {v!r}")
        if isinstance(max_step_um, bool) or not isinstance(max_step_um, (int, float)) or not (
                math.isfinite(max_step_um) and max_step_um > 0):
            raise ValueError(f"Tracker max_step_um must be a positive number, got {max_step_um!r}")
        self.calibration = calibration
        self.config = TrackingConfig() if config is None else config
        if not isinstance(self.config, TrackingConfig):
            raise TypeError(f"config must be a TrackingConfig, got {type(self.config).__name__}")
        self.n_max, self.n_rods, self.keep_frames = int(n_max), int(n_rods), int(keep_frames)
        self.search_every = int(search_every)
        self.max_step_um = float(max_step_um)
        self.swap_margin_um = (0.5 * self.config.robot_diameter_um if swap_margin_um is None
                               else float(swap_margin_um))
        self.reset()

    def reset(self) -> None:
        """Forget every identity (all slots free)."""
        self._pos = np.full((self.n_max, 3), np.nan)
        self._assigned = np.zeros(self.n_max, bool)
        self._missed = np.zeros(self.n_max, np.int64)
        self._rods = np.full((self.n_rods, 3), np.nan)
        self._rod_seen = np.zeros(self.n_rods, bool)
        self._rod_missed = np.zeros(self.n_rods, np.int64)
        self._quality = np.zeros(self.n_max)  # each slot's last detection quality
        self._t_s: float | None = None
        self._since_search = 0  # frames fitted from the tracked positions since the last search
        self._memory = _SearchMemory()
        self._buffers = _Buffers()  # a search's work arrays (the memory keeps one of them)
        self.last_searched: bool | None = None
        self.last_fallback: str | None = None

    def update(self, frame, t_s: float) -> TrackState:
        """Detect in ``frame`` ((H, W) grayscale) taken at ``t_s`` (s, increasing) and link."""
        self._check_time(t_s)
        return self.update_detections(self.detect(frame), t_s)

    def detect(self, frame) -> Detections:
        """:func:`detect` for the next frame, or (between the searches of ``search_every``)
        the tracked robots fitted and the rods refined in patches around where they were; link
        the result with :meth:`update_detections`."""
        self.last_fallback = None
        lost = self._assigned & (self._missed > 0)
        if lost.any() and self._memory.ready:  # robots that left across the frame's edge: no search
            lost[lost] = ~_at_edge(self.calibration.um_to_px(self._pos[lost, :2]), self._memory.shape,
                                   0.5 * self.config.robot_diameter_um / self.calibration.um_per_px)
        if (self._since_search + 1 < self.search_every and self._assigned.any() and not lost.any()
                and self._memory.ready):
            slots = np.flatnonzero(self._assigned & (self._missed == 0))
            prior_px = self.calibration.um_to_px(self._pos[slots, :2])
            out = _detect_local(frame, self.calibration, self.config, self._memory, prior_px,
                                self._quality[slots], self.max_step_um)
            if isinstance(out, Detections):
                self._since_search += 1
                self.last_searched = False
                return _warn_all(out)
            self.last_fallback = out
        self._since_search = 0
        self.last_searched = True
        return _detect(frame, self.calibration, self.config, self._memory, self._buffers)

    def _check_time(self, t_s) -> None:
        if isinstance(t_s, bool) or not isinstance(t_s, (int, float, np.integer, np.floating)) or not math.isfinite(t_s):
            raise ValueError(f"t_s must be a finite number of seconds, got {t_s!r}")
        if self._t_s is not None and t_s <= self._t_s:
            raise ValueError(f"frame times must increase: got t_s={t_s} after {self._t_s}")

    def update_detections(self, det: Detections, t_s: float) -> TrackState:
        """Link already computed detections (same as :meth:`update` without the detection)."""
        self._check_time(t_s)
        self._t_s = float(t_s)
        events: list[TrackEvent] = []
        present = np.zeros(self.n_max, bool)
        quality = np.zeros(self.n_max)
        xy = det.robots_um[:, :2]
        slots = np.flatnonzero(self._assigned)
        used = np.zeros(len(xy), bool)
        if len(slots) and len(xy):
            dx = self._pos[slots, 0, None] - xy[None, :, 0]
            dy = self._pos[slots, 1, None] - xy[None, :, 1]
            dx *= dx
            dy *= dy
            dx += dy
            d = np.sqrt(dx, out=dx)  # (slots, detections) um
            reach = self.max_step_um * (self._missed[slots] + 1.0)
            big = 1e6
            cost = np.where(d <= reach[:, None], d, big)
            rows, cols = linear_sum_assignment(cost)
            ok = cost[rows, cols] < big
            rows, cols = rows[ok], cols[ok]
            self._flag_ambiguous(d, reach, rows, cols, slots, events, t_s, quality, det)
            back = self._missed[slots[rows]] > 0
            for r, c in zip(slots[rows][back].tolist(), cols[back].tolist()):  # over the robots found again, few
                events.append(TrackEvent("found", int(r), float(t_s), tuple(map(float, xy[c]))))
            s = slots[rows]
            self._pos[s] = det.robots_um[cols]
            self._missed[s] = 0
            present[s] = True
            quality[s] = np.minimum(det.robot_quality[cols], np.where(quality[s] > 0, quality[s], 1.0))
            used[cols] = True
        for r in slots[~present[slots]]:
            self._missed[r] += 1
            if self._missed[r] == 1:
                events.append(TrackEvent("lost", int(r), float(t_s), tuple(map(float, self._pos[r, :2]))))
            if self._missed[r] > self.keep_frames:
                events.append(TrackEvent("freed", int(r), float(t_s), tuple(map(float, self._pos[r, :2]))))
                self._assigned[r] = False
                self._pos[r] = np.nan
                self._missed[r] = 0
        new = np.flatnonzero(~used)
        free = np.flatnonzero(~self._assigned)
        for c, r in zip(new, free):
            self._pos[r] = det.robots_um[c]
            self._assigned[r] = True
            present[r] = True
            quality[r] = det.robot_quality[c]
            events.append(TrackEvent("new", int(r), float(t_s), tuple(map(float, xy[c]))))
        if len(new) > len(free):
            for c in new[len(free):]:
                events.append(TrackEvent("overflow", -1, float(t_s), tuple(map(float, xy[c]))))
            warnings.warn(f"{len(new) - len(free)} robot(s) seen with every one of the {self.n_max} slots "
                          "taken: they are not tracked (raise n_max?)", TrackingWarning, stacklevel=2)
        rods, rod_present = self._link_rods(det, events, t_s)
        self._quality = np.where(present, quality, self._quality)
        return TrackState(float(t_s), self._pos.copy(), present, self._assigned.copy(), self._missed.copy(),
                          quality, rods, rod_present, tuple(events), det)

    def _flag_ambiguous(self, d, reach, rows, cols, slots, events, t_s, quality, det) -> None:
        """Flag links whose pairwise swap is nearly as cheap: never swap silently."""
        if len(rows) < 2:
            return
        sub = d[rows][:, cols]  # (m, m): track i to detection of link j
        within = sub <= reach[rows][:, None]
        diag = np.diag(sub)
        extra = sub + sub.T - diag[:, None] - diag[None, :]
        close = within & within.T & (extra < self.swap_margin_um)
        np.fill_diagonal(close, False)
        bad = np.flatnonzero(close.any(axis=1))
        if len(bad):
            for i in bad:
                s = int(slots[rows[i]])
                events.append(TrackEvent("ambiguous", s, float(t_s), tuple(map(float, det.robots_um[cols[i], :2]))))
                quality[s] = min(quality[s], 0.25) if quality[s] > 0 else 0.25
            warnings.warn(f"{len(bad)} robot link(s) are ambiguous (two robots within reach of each other's "
                          "detections): their slots are flagged low quality", TrackingWarning, stacklevel=3)

    def _link_rods(self, det: Detections, events, t_s) -> tuple[np.ndarray, np.ndarray]:
        present = np.zeros(self.n_rods, bool)
        if self.n_rods == 0:
            return self._rods.copy(), present
        found = det.rods_um
        if len(found):
            seen = np.flatnonzero(self._rod_seen)
            free = np.flatnonzero(~self._rod_seen)
            used = np.zeros(len(found), bool)
            if len(seen):
                d = np.sqrt(((self._rods[seen, None, :2] - found[None, :, :2]) ** 2).sum(-1))
                reach = 3 * self.max_step_um * (self._rod_missed[seen] + 1.0)  # a hidden rod moves on
                cost = np.where(d <= reach[:, None], d, 1e6)
                rr, cc = linear_sum_assignment(cost)
                for r, c in zip(rr, cc):
                    if cost[r, c] >= 1e6:
                        continue
                    slot = seen[r]
                    prev = self._rods[slot, 2]
                    step = (found[c, 2] - prev + 0.5 * np.pi) % np.pi - 0.5 * np.pi  # (-pi/2, pi/2]
                    self._rods[slot] = [found[c, 0], found[c, 1], prev + step]
                    present[slot] = True
                    used[c] = True
            for c, slot in zip(np.flatnonzero(~used), free):
                self._rods[slot] = found[c]
                self._rod_seen[slot] = True
                present[slot] = True
        self._rod_missed = np.where(present, 0, self._rod_missed + self._rod_seen)
        return self._rods.copy(), present
