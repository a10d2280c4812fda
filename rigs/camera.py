"""The synthetic bright-field microscope camera: films a physical state through a Calibration.

Janus robots (bright silica discs with a dark carbon-cap half), rods (dark 6 x 100 um
ellipsoids), obstacles, dust and demixing halos are drawn as optical densities, then blurred
(defocus), lit unevenly (gradient and vignetting) and exposed with shot and read noise.
Tests film known states with it and the emulator films its physics with it.
"""

from __future__ import annotations

import math
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, fields
from typing import Literal, get_args

import cv2
import numpy as np

from swarm_rl.rigs.calibration import Calibration

__all__ = ["CameraConfig", "CameraTimings", "MicroscopeCamera"]

Dtype = Literal["uint8", "uint16"]


@dataclass(frozen=True)
class CameraConfig:
    """How the synthetic microscope renders; defaults resemble a 10-20x bright-field image."""

    robot_diameter_um: float = 6.0
    """Diameter of a Janus robot (silica sphere), um."""
    rod_length_um: float = 100.0
    """Length of the rod's ellipsoid (tip to tip), um (the physics' bead line is 96 um)."""
    rod_width_um: float = 6.0
    """Width of the rod's ellipsoid, um."""
    obstacle_diameter_um: float = 3.0
    """Diameter of the dark disc drawn at each obstacle point, um (bead walls overlap)."""
    cap_trails: bool = True
    """The carbon cap sits on the trailing half (behind the heading); False: on the leading half.
    Must match ``TrackingConfig.cap_trails`` of the tracker that reads these frames."""
    body_brightness: float = 0.30
    """Relative brightening of the uncoated half at the sphere's centre (lensing), > -1."""
    rim_transmission: float = 0.6
    """Transmission of the dark refraction ring at the sphere's outline (1 = no ring), (0, 1]."""
    cap_transmission: float = 0.35
    """Transmission of the carbon-coated half, in (0, 1]."""
    rod_transmission: float = 0.45
    """Transmission along the rod's axis, in (0, 1]."""
    obstacle_transmission: float = 0.40
    """Transmission of an obstacle disc, in (0, 1]."""
    size_jitter: float = 0.03
    """Relative standard deviation of the robots' diameters (fixed per robot index), >= 0."""
    contrast_jitter: float = 0.10
    """Relative standard deviation of each robot's cap darkness and body brightness, >= 0."""
    defocus_sigma_um: float = 0.6
    """Standard deviation of the Gaussian defocus blur, um (0 = sharp)."""
    background_e: float = 3000.0
    """Photo-electrons per pixel of the unobstructed background at the field centre (sets shot
    noise: relative noise 1/sqrt(background_e))."""
    read_noise_e: float = 6.0
    """Read noise, electrons RMS per pixel."""
    background_level: float = 0.62
    """Background at the field centre as a fraction of the dtype's full scale, in (0, 1)."""
    dtype: Dtype = "uint8"
    """Output pixel type."""
    gradient: float = 0.12
    """Relative illumination change from one side of the field to the other, in [0, 1)."""
    gradient_angle_rad: float = 0.6
    """Direction of the illumination gradient in the image, rad."""
    vignetting: float = 0.20
    """Relative darkening at the field corners (quadratic fall-off), in [0, 1)."""
    dust: int = 0
    """Number of static dust specks (dark out-of-focus blobs, 1-4 um), >= 0."""
    halo_contrast: float = 0.0
    """Brightening of the demixing ring around driven robots (0 = no halo), >= 0."""
    halo_radius_um: float = 5.5
    """Radius of the demixing ring, um."""
    halo_width_um: float = 1.2
    """Standard deviation of the ring's radial profile, um."""

    def __post_init__(self) -> None:
        for name in ("robot_diameter_um", "rod_length_um", "rod_width_um", "obstacle_diameter_um",
                     "background_e", "halo_radius_um", "halo_width_um"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (v > 0 and math.isfinite(v)):
                raise ValueError(f"CameraConfig.{name} must be a positive number, got {v!r}")
        for name in ("size_jitter", "contrast_jitter", "defocus_sigma_um", "read_noise_e",
                     "halo_contrast"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (v >= 0 and math.isfinite(v)):
                raise ValueError(f"CameraConfig.{name} must be a finite number >= 0, got {v!r}")
        for name, lo, hi in (("cap_transmission", 0.0, 1.0), ("rim_transmission", 0.0, 1.0), ("rod_transmission", 0.0, 1.0),
                             ("obstacle_transmission", 0.0, 1.0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (lo < v <= hi):
                raise ValueError(f"CameraConfig.{name} must be in ({lo}, {hi}], got {v!r}")
        for name in ("background_level", "gradient", "vignetting"):
            v = getattr(self, name)
            lo_ok = v > 0 if name == "background_level" else v >= 0
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (lo_ok and v < 1):
                raise ValueError(f"CameraConfig.{name} must be in [0, 1) (background_level > 0), got {v!r}")
        if not (isinstance(self.body_brightness, (int, float)) and self.body_brightness > -1
                and math.isfinite(self.body_brightness)):
            raise ValueError(f"CameraConfig.body_brightness must be a number > -1, got {self.body_brightness!r}")
        if not isinstance(self.gradient_angle_rad, (int, float)) or not math.isfinite(self.gradient_angle_rad):
            raise ValueError(f"CameraConfig.gradient_angle_rad must be finite, got {self.gradient_angle_rad!r}")
        if self.dtype not in get_args(Dtype):
            raise ValueError(f"CameraConfig.dtype must be one of {get_args(Dtype)}, got {self.dtype!r}")
        if isinstance(self.dust, bool) or not isinstance(self.dust, int) or self.dust < 0:
            raise ValueError(f"CameraConfig.dust must be an int >= 0, got {self.dust!r}")
        if not isinstance(self.cap_trails, bool):
            raise TypeError(f"CameraConfig.cap_trails must be a bool, got {self.cap_trails!r}")

    @classmethod
    def option_names(cls) -> list[str]:
        return [f.name for f in fields(cls)]


def _state(name: str, value, last: int) -> np.ndarray:
    arr = np.asarray(value if value is not None else np.zeros((0, last)))
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise TypeError(f"{name} must be a real numeric array of shape (n, {last}), got dtype {arr.dtype}")
    if arr.size == 0:
        arr = arr.reshape(0, last)
    if arr.ndim != 2 or arr.shape[1] != last:
        raise ValueError(f"{name} must have shape (n, {last}), got {arr.shape}")
    arr = arr.astype(np.float64)
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} contains NaN or inf")
    return arr


class _Static:
    """What does not move, exposed once: the transmission ``t`` (H, W) of dust and obstacles, the
    noise-free counts ``counts`` of the blurred scene and their noise level ``sigma`` (float32)."""

    def __init__(self, key: np.ndarray, t: np.ndarray, counts: np.ndarray, sigma: np.ndarray) -> None:
        self.key, self.t, self.counts, self.sigma = key, t, counts, sigma


class MicroscopeCamera:
    """A deterministic synthetic bright-field camera.

    Args:
        calibration: the px <-> um transform the frames are filmed through.
        shape_px: (H, W) frame size in pixels.
        config: appearance, optics and noise (:class:`CameraConfig`).
        seed: seeds the per-robot appearance, the dust and the noise; the k-th call of
            :meth:`render` with the same inputs gives the same frame for the same seed.

    The static scene (illumination, vignetting, dust, obstacles) is exposed once; a frame then
    draws, blurs and exposes only the patches around what moves (robots, halos, rods), which
    the defocus blur's linearity makes exact: blur(T_s e^{-od}) = blur(T_s) + blur(T_s (e^{-od} - 1)),
    the second term zero beyond the blur's reach of the moving objects. The next frame's noise
    (i.i.d. normals per pixel and frame, drawn from the seed and the frame's index) and the static
    scene's noisy exposure are computed in a worker thread while the caller tracks this frame.
    One camera is for one thread.
    """

    def __init__(self, calibration: Calibration, shape_px=(1024, 1024), config: CameraConfig | None = None,
                 seed: int = 0):
        if not isinstance(calibration, Calibration):
            raise TypeError(f"calibration must be a Calibration, got {type(calibration).__name__}")
        config = CameraConfig() if config is None else config
        if not isinstance(config, CameraConfig):
            raise TypeError(f"config must be a CameraConfig, got {type(config).__name__}")
        if (len(tuple(shape_px)) != 2 or any(isinstance(s, bool) or not isinstance(s, (int, np.integer))
                                            or s < 16 for s in shape_px)):
            raise ValueError(f"shape_px must be (H, W) integers >= 16, got {shape_px!r}")
        self.calibration = calibration
        self.config = config
        self.shape_px = (int(shape_px[0]), int(shape_px[1]))
        self.seed = int(seed)
        s = calibration.um_per_px
        self._r_px = 0.5 * config.robot_diameter_um / s
        self._pad = int(math.ceil(self._r_px * (1 + 4 * config.size_jitter) + 2))
        self._offsets = np.arange(-self._pad, self._pad + 1, dtype=np.float32)
        self._appearance = np.zeros((0, 3))  # per robot index: size factor, cap and body factors
        self._full = 255.0 if config.dtype == "uint8" else 65535.0
        self._cv_dtype = cv2.CV_8U if config.dtype == "uint8" else cv2.CV_16U
        self._gain = config.background_level * self._full / config.background_e  # counts per e-
        self._signal_counts = (config.background_e * self._gain * self._illumination()).astype(np.float32)
        self._read_var = np.float32((self._gain * config.read_noise_e) ** 2)
        self._dust_od = self._dust() if config.dust else None
        sigma = config.defocus_sigma_um / s
        self._ksize = 2 * int(math.ceil(2.5 * sigma)) + 1 if sigma > 0 else 0
        self._sigma_px = sigma
        self._reach = self._ksize // 2  # px a blurred object spreads beyond its patch
        self._od = np.zeros(self.shape_px, np.float32)  # moving objects' od; zero between frames
        self._static: _Static | None = None
        self._frames = 0  # frames rendered
        self._normals = np.empty(self.shape_px, np.float32)  # the next frame's noise (worker's)
        self._scaled = np.empty(self.shape_px, np.float32)  # worker's scratch
        self._pending = None  # (frame index, pid, static, future) of the next frame's noise
        self.timings = CameraTimings()

    # ------------------------------------------------------------------ public
    def render(self, robots_um, rods_um=None, obstacles_um=None, driven=None) -> np.ndarray:
        """Film one frame.

        Args:
            robots_um: (N, 3) x_um, y_um, theta_rad (heading, CCW).
            rods_um: (R, 3) X_um, Y_um, phi_rad (axis angle) or None.
            obstacles_um: (K, 2) obstacle points, um, or None.
            driven: (N,) bool, robots the laser drives now (drawn with a demixing halo when
                ``halo_contrast`` > 0), or None.

        Returns (H, W) uint8 or uint16 frame (a new array).
        """
        robots, rods, obstacles, driven = self._inputs(robots_um, rods_um, obstacles_um, driven)
        t0 = time.perf_counter()
        static = self._static_for(obstacles)
        normals, frame = self._noise(static)
        for index, counts in self._moving_counts(static, robots, rods, driven):
            frame[index] = self._exposed(counts, normals[index])
        self._frames += 1
        self._prefetch(static)
        self.timings.render_s += time.perf_counter() - t0
        self.timings.frames += 1
        return frame

    def robot_radii_px(self, n: int) -> np.ndarray:
        """(n,) radii in px of robots 0..n-1 (their fixed size jitter)."""
        return self._r_px * self._robot_appearance(n)[:, 0]

    def reference_counts(self, robots_um, rods_um=None, obstacles_um=None, driven=None) -> np.ndarray:
        """(H, W) float32 noise-free mean counts of a frame, the whole frame drawn, blurred and
        lit at once (the straightforward model the fast :meth:`render` is tested against)."""
        robots, rods, obstacles, driven = self._inputs(robots_um, rods_um, obstacles_um, driven)
        od = self._static_od(obstacles)
        self._draw_moving(od, robots, rods, driven)
        t = cv2.exp(-od)
        if self._ksize:
            t = cv2.GaussianBlur(t, (self._ksize, self._ksize), self._sigma_px)
        return cv2.multiply(t, self._signal_counts)

    def counts(self, robots_um, rods_um=None, obstacles_um=None, driven=None) -> np.ndarray:
        """(H, W) float32 noise-free mean counts as :meth:`render` computes them (static scene
        plus the moving objects' patches); consumes no noise."""
        robots, rods, obstacles, driven = self._inputs(robots_um, rods_um, obstacles_um, driven)
        static = self._static_for(obstacles)
        out = static.counts.copy()
        for index, c in self._moving_counts(static, robots, rods, driven):
            out[index] = c
        return out

    def normals(self, k: int) -> np.ndarray:
        """(H, W) float32 standard normal noise of the k-th frame (a copy; what :meth:`render`
        adds, scaled by each pixel's shot and read noise)."""
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 0:
            raise ValueError(f"k must be a frame index >= 0, got {k!r}")
        out = np.empty(self.shape_px, np.float32)
        _draw_normals(self._noise_seed(int(k)), out)
        return out

    def expose(self, counts: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """(H, W) frame of the camera's dtype from mean counts and standard normals (both (H, W)
        float32): shot and read noise, rounding, saturation."""
        return self._exposed(counts, normals)

    # ------------------------------------------------------------------ inputs
    def _inputs(self, robots_um, rods_um, obstacles_um, driven):
        robots = _state("robots_um", robots_um, 3)
        rods = _state("rods_um", rods_um, 3)
        obstacles = _state("obstacles_um", obstacles_um, 2)
        if driven is not None:
            driven = np.asarray(driven)
            if driven.shape != (len(robots),) or driven.dtype != bool:
                raise ValueError(f"driven must be a bool array of shape ({len(robots)},), "
                                 f"got {driven.dtype} {driven.shape}")
        return robots, rods, obstacles, driven

    # ------------------------------------------------------------------ static scene
    def _static_od(self, obstacles: np.ndarray) -> np.ndarray:
        od = np.zeros(self.shape_px, np.float32) if self._dust_od is None else self._dust_od.copy()
        if len(obstacles):
            self._add_obstacles(od, obstacles)
        return od

    def _static_for(self, obstacles: np.ndarray) -> _Static:
        """The exposed static scene for these obstacles (cached while they stay the same)."""
        if self._static is not None and np.array_equal(self._static.key, obstacles):
            return self._static
        t = cv2.exp(-self._static_od(obstacles))
        blurred = cv2.GaussianBlur(t, (self._ksize, self._ksize), self._sigma_px) if self._ksize else t
        counts = cv2.multiply(blurred, self._signal_counts)
        self._static = _Static(obstacles.copy(), t, counts, self._sigma(counts))
        return self._static

    # ------------------------------------------------------------------ moving objects
    def _draw_moving(self, od: np.ndarray, robots, rods, driven) -> list:
        """Add the rods, robots and halos to ``od``; returns their patches [(x0, y0, x1, y1)]
        (clipped to the frame, maybe empty)."""
        boxes = [self._add_rod(od, rod) for rod in rods]
        if len(robots):
            boxes += self._add_robots(od, robots)
            if driven is not None and self.config.halo_contrast > 0 and driven.any():
                boxes += self._add_halos(od, robots[driven])
        return boxes

    def _moving_counts(self, static: _Static, robots, rods, driven):
        """Yield (index, counts float32) for disjoint boxes that hold every pixel the moving
        objects change (``frame[index]`` has the shape of ``counts``; index: two slices, or two
        broadcasting index arrays for a stack of equal boxes); the rest is ``static.counts``."""
        h, w = self.shape_px
        boxes = self._draw_moving(self._od, robots, rods, driven)
        r = self._reach
        try:
            merged = np.array(_merge_boxes(boxes, r, w, h), np.int64).reshape(-1, 4)
            # boxes whose input (the box and the blur's reach around it) lies inside the frame, of
            # the commonest size (isolated robots), go through in one stack
            size = merged[:, 2:] - merged[:, :2]
            inner = ((merged[:, :2] >= r) & (merged[:, 2:] <= np.array([w, h]) - r)).all(1)
            stack = np.zeros(len(merged), bool)
            if inner.sum() > 1:
                sizes, counts = np.unique(size[inner], axis=0, return_counts=True)
                stack = inner & (size == sizes[counts.argmax()]).all(1)
            if stack.sum() < 2:
                stack[:] = False
            else:
                yield self._stacked_counts(static, merged[stack])
            for x0, y0, x1, y1 in merged[~stack].tolist():
                yield (slice(y0, y1), slice(x0, x1)), self._box_counts(static, x0, y0, x1, y1)
        finally:
            for x0, y0, x1, y1 in boxes:
                self._od[y0:y1, x0:x1] = 0.0

    def _box_counts(self, static: _Static, x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
        """Counts (y1-y0, x1-x0) of one box: blur(T_s (e^-od - 1)) over the box and the blur's
        reach around it (clipped to the frame, where the blur reflects as the full frame's does)."""
        h, w = self.shape_px
        r = self._reach
        ix0, iy0, ix1, iy1 = max(x0 - r, 0), max(y0 - r, 0), min(x1 + r, w), min(y1 + r, h)
        delta = cv2.exp(-self._od[iy0:iy1, ix0:ix1])
        delta -= np.float32(1.0)
        delta *= static.t[iy0:iy1, ix0:ix1]
        if self._ksize:
            delta = cv2.GaussianBlur(delta, (self._ksize, self._ksize), self._sigma_px)
        delta = delta[y0 - iy0:y1 - iy0, x0 - ix0:x1 - ix0]
        delta *= self._signal_counts[y0:y1, x0:x1]
        delta += static.counts[y0:y1, x0:x1]
        return delta

    def _stacked_counts(self, static: _Static, boxes: np.ndarray):
        """(index arrays, counts (m, bh, bw)) of m equal boxes (x0, y0, x1, y1) whose inputs lie
        inside the frame, blurred as one tall image: a box's pixels reach only its own input."""
        r = self._reach
        m = len(boxes)
        bw, bh = int(boxes[0, 2] - boxes[0, 0]), int(boxes[0, 3] - boxes[0, 1])
        iy = boxes[:, 1, None, None] - r + np.arange(bh + 2 * r)[None, :, None]  # (m, ih, 1)
        ix = boxes[:, 0, None, None] - r + np.arange(bw + 2 * r)[None, None, :]  # (m, 1, iw)
        delta = cv2.exp(-self._od[iy, ix].reshape(m * (bh + 2 * r), bw + 2 * r))
        delta -= np.float32(1.0)
        delta *= static.t[iy, ix].reshape(delta.shape)
        if self._ksize:
            delta = cv2.GaussianBlur(delta, (self._ksize, self._ksize), self._sigma_px)
        delta = delta.reshape(m, bh + 2 * r, bw + 2 * r)[:, r:r + bh, r:r + bw]
        ys, xs = iy[:, r:r + bh], ix[:, :, r:r + bw]
        delta = delta * self._signal_counts[ys, xs]
        delta += static.counts[ys, xs]
        return (ys, xs), delta

    # ------------------------------------------------------------------ drawing
    def _robot_appearance(self, n: int) -> np.ndarray:
        if len(self._appearance) < n:
            cfg = self.config
            rng = np.random.default_rng([self.seed, 1, n])
            extra = n - len(self._appearance)
            new = np.stack([1 + cfg.size_jitter * np.clip(rng.standard_normal(extra), -3, 3),
                            1 + cfg.contrast_jitter * np.clip(rng.standard_normal(extra), -2, 2),
                            1 + cfg.contrast_jitter * np.clip(rng.standard_normal(extra), -2, 2)], -1)
            self._appearance = np.concatenate([self._appearance, new])
        return self._appearance[:n]

    def _patches(self, centres_px: np.ndarray):
        """Integer patch origins (n, 2) and offsets of every patch pixel from each centre."""
        origin = np.floor(centres_px).astype(np.int64) - self._pad
        frac = (centres_px - origin).astype(np.float32)  # centre inside the patch, px
        dx = self._offsets[None, None, :] + self._pad - frac[:, 0, None, None]
        dy = self._offsets[None, :, None] + self._pad - frac[:, 1, None, None]
        return origin, dx, dy

    def _add_robots(self, od: np.ndarray, robots: np.ndarray) -> list:
        cfg = self.config
        n = len(robots)
        look = self._robot_appearance(n)
        c_px = self.calibration.um_to_px(robots[:, :2])
        heading_px = self.calibration.angle_um_to_px(robots[:, 2])
        cap_dir = np.where(cfg.cap_trails, heading_px + np.pi, heading_px)
        origin, dx, dy = self._patches(c_px)  # (n, P, P)
        r = (self._r_px * look[:, 0]).astype(np.float32)[:, None, None]
        d = np.sqrt(dx * dx + dy * dy)
        inside = np.clip(r - d + 0.5, 0.0, 1.0)  # 1-px anti-aliased edge
        along = (dx * np.cos(cap_dir).astype(np.float32)[:, None, None]
                 + dy * np.sin(cap_dir).astype(np.float32)[:, None, None])
        w_cap = np.clip(0.5 + along, 0.0, 1.0)
        rho2 = np.minimum(d * d / (r * r), 1.0)
        body_gain = (cfg.body_brightness * look[:, 2]).astype(np.float32)[:, None, None]
        body_od = -np.log1p(body_gain * (0.6 + 0.4 * (1.0 - rho2)))  # bright lens-like dome
        cap_od = (-math.log(cfg.cap_transmission) * look[:, 1]).astype(np.float32)[:, None, None]
        rim = np.exp(-0.5 * ((d - (r - 0.9)) / 0.6) ** 2) * np.float32(-math.log(cfg.rim_transmission))
        sprite = inside * (body_od * (1.0 - w_cap) + cap_od * w_cap + rim)
        return _blit(od, sprite, origin)

    def _add_obstacles(self, od: np.ndarray, obstacles: np.ndarray) -> None:
        r = 0.5 * self.config.obstacle_diameter_um / self.calibration.um_per_px
        c_px = self.calibration.um_to_px(obstacles)
        pad = int(math.ceil(r + 2))
        origin = np.floor(c_px).astype(np.int64) - pad
        off = np.arange(-pad, pad + 1, dtype=np.float32) + pad
        frac = (c_px - origin).astype(np.float32)
        dx = off[None, None, :] - frac[:, 0, None, None]
        dy = off[None, :, None] - frac[:, 1, None, None]
        cover = np.clip(r - np.sqrt(dx * dx + dy * dy) + 0.5, 0.0, 1.0)
        acc = np.zeros_like(od)
        _blit(acc, cover, origin, combine=np.maximum)  # overlapping wall beads: one dark wall
        od += acc * np.float32(-math.log(self.config.obstacle_transmission))

    def _add_halos(self, od: np.ndarray, robots: np.ndarray) -> list:
        cfg = self.config
        s = self.calibration.um_per_px
        rh, wh = cfg.halo_radius_um / s, cfg.halo_width_um / s
        pad = int(math.ceil(rh + 3 * wh))
        c_px = self.calibration.um_to_px(robots[:, :2])
        origin = np.floor(c_px).astype(np.int64) - pad
        off = np.arange(-pad, pad + 1, dtype=np.float32) + pad
        frac = (c_px - origin).astype(np.float32)
        dx = off[None, None, :] - frac[:, 0, None, None]
        dy = off[None, :, None] - frac[:, 1, None, None]
        ring = np.exp(-0.5 * ((np.sqrt(dx * dx + dy * dy) - rh) / wh) ** 2)
        return _blit(od, (-math.log1p(cfg.halo_contrast) * ring).astype(np.float32), origin)

    def _add_rod(self, od: np.ndarray, rod: np.ndarray) -> tuple[int, int, int, int]:
        cfg = self.config
        s = self.calibration.um_per_px
        a, b = 0.5 * cfg.rod_length_um / s, 0.5 * cfg.rod_width_um / s
        c = self.calibration.um_to_px(rod[:2])
        phi = float(self.calibration.angle_um_to_px(rod[2]))
        h, w = self.shape_px
        # the drawn region: the ellipse grown by the half-pixel edge (rho <= 1 + 0.5 / b), boxed
        ga, gb = a * (1.0 + 0.5 / b), b + 0.5
        ex = math.hypot(ga * math.cos(phi), gb * math.sin(phi)) + 1.0
        ey = math.hypot(ga * math.sin(phi), gb * math.cos(phi)) + 1.0
        x0, x1 = max(int(c[0] - ex), 0), min(int(c[0] + ex) + 2, w)
        y0, y1 = max(int(c[1] - ey), 0), min(int(c[1] + ey) + 2, h)
        if x0 >= x1 or y0 >= y1:
            return (0, 0, 0, 0)
        xs = np.arange(x0, x1, dtype=np.float32) - np.float32(c[0])
        ys = np.arange(y0, y1, dtype=np.float32) - np.float32(c[1])
        cp, sp = np.float32(math.cos(phi)), np.float32(math.sin(phi))
        u = xs[None, :] * cp + ys[:, None] * sp
        v = -xs[None, :] * sp + ys[:, None] * cp
        rho = np.sqrt((u / a) ** 2 + (v / b) ** 2)
        # edge anti-aliasing over ~1 px in the short direction; thickness of an ellipsoid inside
        inside = np.clip((1.0 - rho) * b + 0.5, 0.0, 1.0)
        thick = np.sqrt(np.clip(1.0 - rho * rho, 0.0, 1.0))
        od[y0:y1, x0:x1] += np.float32(-math.log(cfg.rod_transmission)) * inside * (0.5 + 0.5 * thick)
        return (x0, y0, x1, y1)

    # ------------------------------------------------------------------ optics and sensor
    def _illumination(self) -> np.ndarray:
        cfg = self.config
        h, w = self.shape_px
        y = (np.arange(h, dtype=np.float64) - (h - 1) / 2) / ((h - 1) / 2)
        x = (np.arange(w, dtype=np.float64) - (w - 1) / 2) / ((w - 1) / 2)
        g = np.cos(cfg.gradient_angle_rad) * x[None, :] + np.sin(cfg.gradient_angle_rad) * y[:, None]
        r2 = (x[None, :] ** 2 + y[:, None] ** 2) / 2.0
        return (1.0 + 0.5 * cfg.gradient * g) * (1.0 - cfg.vignetting * r2)

    def _dust(self) -> np.ndarray:
        h, w = self.shape_px
        rng = np.random.default_rng([self.seed, 2])
        s = self.calibration.um_per_px
        od = np.zeros((h, w), np.float32)
        for _ in range(self.config.dust):
            r = rng.uniform(1.0, 4.0) / s
            cx, cy = rng.uniform(0, w), rng.uniform(0, h)
            amp = rng.uniform(0.1, 0.35)
            pad = int(3 * r) + 2
            x0, x1 = max(int(cx) - pad, 0), min(int(cx) + pad + 1, w)
            y0, y1 = max(int(cy) - pad, 0), min(int(cy) + pad + 1, h)
            xx = np.arange(x0, x1) - cx
            yy = np.arange(y0, y1) - cy
            d2 = (xx[None, :] ** 2 + yy[:, None] ** 2) / (r * r)
            od[y0:y1, x0:x1] += (amp * np.exp(-0.5 * d2 * d2)).astype(np.float32)
        return od

    def _sigma(self, counts: np.ndarray) -> np.ndarray:
        """Shot + read noise in counts: sqrt(gain * counts + (gain * read)^2)."""
        var = counts * np.float32(self._gain)
        var += self._read_var
        return cv2.sqrt(var)

    def _exposed(self, counts: np.ndarray, normals: np.ndarray) -> np.ndarray:
        shape = counts.shape
        counts, normals = counts.reshape(-1, shape[-1]), normals.reshape(-1, shape[-1])  # 2-D for cv2
        noise = cv2.multiply(self._sigma(counts), normals)
        return cv2.add(counts, noise, dtype=self._cv_dtype).reshape(shape)  # rounds; saturates

    # ------------------------------------------------------------------ noise
    def _noise_seed(self, k: int) -> int:
        """The 31-bit seed of frame k's normals, from the camera's seed and k."""
        return int(np.random.SeedSequence([self.seed, 3, k]).generate_state(1)[0] >> 1)

    def _noise(self, static: _Static) -> tuple[np.ndarray, np.ndarray]:
        """This frame's normals (H, W) and the static scene exposed with them (a new frame)."""
        pending, self._pending = self._pending, None
        ok = (pending is not None and pending[0] == self._frames and pending[1] == os.getpid())
        if not ok:  # first frame, or forked since the request: draw it now
            pending = (self._frames, os.getpid(), static, self._request(static))
        t0 = time.perf_counter()
        frame, cpu_s = pending[3].result()
        self.timings.wait_s += time.perf_counter() - t0
        self.timings.noise_cpu_s += cpu_s
        if pending[2] is not static:  # the obstacles changed since the request
            frame = self._exposed(static.counts, self._normals)
        return self._normals, frame

    def _request(self, static: _Static):
        return _worker().submit(_noise_job, self._noise_seed(self._frames), self._normals, self._scaled,
                                static.counts, static.sigma, self._cv_dtype)

    def _prefetch(self, static: _Static) -> None:
        self._pending = (self._frames, os.getpid(), static, self._request(static))


@dataclass
class CameraTimings:
    """Time spent by :meth:`MicroscopeCamera.render` since the camera was built, s: ``render_s``
    wall time in the calls (``wait_s`` of it waiting for the noise), ``noise_cpu_s`` CPU time of
    the noise worker (overlapped with the caller's work between frames), ``frames`` rendered."""

    render_s: float = 0.0
    wait_s: float = 0.0
    noise_cpu_s: float = 0.0
    frames: int = 0


_WORKER_LOCK = threading.Lock()
_WORKER: tuple[int, ThreadPoolExecutor] | None = None


def _worker() -> ThreadPoolExecutor:
    """This process's noise thread (a fork gets its own)."""
    global _WORKER
    with _WORKER_LOCK:
        if _WORKER is None or _WORKER[0] != os.getpid():
            _WORKER = (os.getpid(), ThreadPoolExecutor(1, thread_name_prefix="camera-noise"))
        return _WORKER[1]


def _draw_normals(seed: int, out: np.ndarray) -> None:
    """Fill ``out`` (float32) with standard normals from ``seed``: OpenCV's generator (a few
    times faster than numpy's), this thread's, reseeded for each frame so that no draw depends
    on another."""
    cv2.setRNGSeed(seed)
    cv2.randn(out, 0.0, 1.0)


def _noise_job(seed: int, normals: np.ndarray, scaled: np.ndarray, counts: np.ndarray,
               sigma: np.ndarray, cv_dtype: int) -> tuple[np.ndarray, float]:
    """In the worker: draw a frame's normals into ``normals`` and expose the static scene with
    them; returns (the frame, CPU s). cv2 releases the GIL, so this runs beside the caller."""
    t0 = time.thread_time()
    _draw_normals(seed, normals)
    cv2.multiply(sigma, normals, dst=scaled)
    frame = cv2.add(counts, scaled, dtype=cv_dtype)
    return frame, time.thread_time() - t0


def _merge_boxes(boxes: list, reach: int, w: int, h: int) -> list:
    """Boxes (x0, y0, x1, y1) grown by ``reach`` px (clipped to the W x H frame), overlapping
    ones merged into their bounding box until none overlap; empty boxes dropped."""
    grown = [(max(x0 - reach, 0), max(y0 - reach, 0), min(x1 + reach, w), min(y1 + reach, h))
             for x0, y0, x1, y1 in boxes if x0 < x1 and y0 < y1]
    if len(grown) < 2:
        return grown
    b = np.array(grown, np.int64)
    while True:
        over = ((b[:, None, 0] < b[None, :, 2]) & (b[None, :, 0] < b[:, None, 2])
                & (b[:, None, 1] < b[None, :, 3]) & (b[None, :, 1] < b[:, None, 3]))
        if over.sum() == len(b):  # only each box with itself
            return [tuple(map(int, row)) for row in b]
        label = np.arange(len(b))
        while True:  # connected components: each box takes the smallest label it overlaps
            new = np.where(over, label[None, :], len(b)).min(1)
            if np.array_equal(new, label):
                break
            label = new
        _, group = np.unique(label, return_inverse=True)
        merged = np.empty((group.max() + 1, 4), np.int64)
        for k, fn in enumerate((np.minimum, np.minimum, np.maximum, np.maximum)):
            init = np.iinfo(np.int64).max if k < 2 else np.iinfo(np.int64).min
            merged[:, k] = init
            fn.at(merged[:, k], group, b[:, k])
        b = merged


def _blit(target: np.ndarray, sprites: np.ndarray, origin: np.ndarray, combine=None) -> list:
    """Add (or combine) sprites (n, P, P) into target at integer origins (n, 2) x, y; clipped.
    Returns the boxes written, [(x0, y0, x1, y1)]."""
    h, w = target.shape
    p = sprites.shape[-1]
    x0, y0 = origin[:, 0], origin[:, 1]
    ax, ay = np.maximum(x0, 0), np.maximum(y0, 0)
    bx, by = np.minimum(x0 + p, w), np.minimum(y0 + p, h)
    rows = np.stack([ax, ay, bx, by, ax - x0, ay - y0, bx - x0, by - y0], -1)
    rows = rows[(ax < bx) & (ay < by)].tolist()
    index = np.flatnonzero((ax < bx) & (ay < by)).tolist()
    for k, (a, b, c, d, sa, sb, sc, sd) in zip(index, rows):  # over objects, a whole patch each
        if combine is None:
            target[b:d, a:c] += sprites[k, sb:sd, sa:sc]
        else:
            combine(target[b:d, a:c], sprites[k, sb:sd, sa:sc], out=target[b:d, a:c])
    return [(a, b, c, d) for a, b, c, d, *_ in rows]
