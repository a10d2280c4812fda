"""Calibration: the similarity transform between camera pixels and the simulator's um frame.

Every conversion between image coordinates (``_px``: x right, y down, pixel (row i, column j)
centred at x_px = j, y_px = i) and the simulator frame (``_um``: x right, y up, angles
counter-clockwise) goes through :class:`Calibration`; tracking and the synthetic camera use it.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass

import numpy as np

__all__ = ["Calibration"]

_FORMAT = "swarm_rl.calibration"
_VERSION = 1
_FIELDS = ("um_per_px", "rotation_rad", "offset_um", "y_down", "residual_um", "n_points")


def _finite(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"Calibration.{name} must be a real number, got {type(value).__name__}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"Calibration.{name} must be finite, got {value}")
    return value


def _points(name: str, value) -> np.ndarray:
    arr = np.asarray(value)
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.floating)
                                   or np.issubdtype(arr.dtype, np.integer)):
        raise TypeError(f"{name} must be a real numeric array of shape (..., 2), got dtype {arr.dtype}")
    if arr.ndim < 1 or arr.shape[-1] != 2:
        raise ValueError(f"{name} must have shape (..., 2), got {arr.shape}")
    arr = arr.astype(np.float64)
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} contains NaN or inf")
    return arr


@dataclass(frozen=True)
class Calibration:
    """px <-> um similarity transform: ``xy_um = offset_um + um_per_px * R(rotation_rad) @ q``
    with ``q = (x_px, -y_px)`` when ``y_down`` (the usual camera) and ``q = (x_px, y_px)`` otherwise.

    A heading of +30 deg in the um frame (CCW) is drawn at -30 deg in a y-down image (measured
    with ``atan2(dy_px, dx_px)``) when ``rotation_rad`` is 0.
    """

    um_per_px: float
    """Scale, um per pixel (> 0)."""
    rotation_rad: float = 0.0
    """Angle of the image x axis in the um frame, rad (CCW)."""
    offset_um: tuple[float, float] = (0.0, 0.0)
    """Position in um of the pixel centre (x_px, y_px) = (0, 0)."""
    y_down: bool = True
    """Image rows grow downwards (every camera we know of): the transform flips handedness."""
    residual_um: float | None = None
    """RMS residual of :meth:`fit`, um; None for a calibration that was not fitted."""
    n_points: int | None = None
    """Number of correspondences :meth:`fit` used; None when not fitted."""

    def __post_init__(self) -> None:
        scale = _finite("um_per_px", self.um_per_px)
        if scale <= 0:
            raise ValueError(f"Calibration.um_per_px must be > 0, got {scale}")
        object.__setattr__(self, "um_per_px", scale)
        object.__setattr__(self, "rotation_rad", _finite("rotation_rad", self.rotation_rad))
        off = self.offset_um
        if isinstance(off, (str, bytes)) or np.ndim(off) != 1 or len(off) != 2:
            raise ValueError(f"Calibration.offset_um must be a pair (x_um, y_um), got {off!r}")
        object.__setattr__(self, "offset_um", (_finite("offset_um[0]", off[0]),
                                               _finite("offset_um[1]", off[1])))
        if not isinstance(self.y_down, (bool, np.bool_)):
            raise TypeError(f"Calibration.y_down must be a bool, got {self.y_down!r}")
        object.__setattr__(self, "y_down", bool(self.y_down))
        if self.residual_um is not None:
            object.__setattr__(self, "residual_um", _finite("residual_um", self.residual_um))
        if self.n_points is not None and (isinstance(self.n_points, bool)
                                          or not isinstance(self.n_points, (int, np.integer))):
            raise TypeError(f"Calibration.n_points must be an int or None, got {self.n_points!r}")

    # ------------------------------------------------------------------ points
    @property
    def _flip(self) -> float:
        return -1.0 if self.y_down else 1.0

    def px_to_um(self, xy_px) -> np.ndarray:
        """Image points (..., 2) x_px, y_px -> (..., 2) x_um, y_um (float64)."""
        p = _points("xy_px", xy_px)
        c, s = math.cos(self.rotation_rad), math.sin(self.rotation_rad)
        qx, qy = p[..., 0], self._flip * p[..., 1]
        out = np.empty_like(p)
        out[..., 0] = self.offset_um[0] + self.um_per_px * (c * qx - s * qy)
        out[..., 1] = self.offset_um[1] + self.um_per_px * (s * qx + c * qy)
        return out

    def um_to_px(self, xy_um) -> np.ndarray:
        """Simulator points (..., 2) x_um, y_um -> (..., 2) x_px, y_px (float64)."""
        p = _points("xy_um", xy_um)
        c, s = math.cos(self.rotation_rad), math.sin(self.rotation_rad)
        dx = (p[..., 0] - self.offset_um[0]) / self.um_per_px
        dy = (p[..., 1] - self.offset_um[1]) / self.um_per_px
        out = np.empty_like(p)
        out[..., 0] = c * dx + s * dy
        out[..., 1] = self._flip * (-s * dx + c * dy)
        return out

    # ------------------------------------------------------------------ angles
    def angle_px_to_um(self, angle_px):
        """Direction angle in the image (``atan2(dy_px, dx_px)``, rad) -> CCW angle in the um
        frame, rad, wrapped to (-pi, pi]. Scalars or arrays of any shape."""
        a = self._flip * np.asarray(angle_px, dtype=np.float64) + self.rotation_rad
        return _wrap(a)

    def angle_um_to_px(self, angle_um):
        """CCW angle in the um frame, rad -> direction angle in the image, rad, (-pi, pi]."""
        a = self._flip * (np.asarray(angle_um, dtype=np.float64) - self.rotation_rad)
        return _wrap(a)

    # ------------------------------------------------------------------ files
    def to_dict(self) -> dict:
        d = asdict(self)
        d["offset_um"] = list(self.offset_um)
        return {"format": _FORMAT, "version": _VERSION, **d}

    def save(self, path) -> None:
        """Write the calibration as JSON (format ``swarm_rl.calibration`` version 1)."""
        with open(os.fspath(path), "w", encoding="utf-8") as f:
            json.dump(self.to_dict(), f, indent=2)
            f.write("\n")

    @classmethod
    def load(cls, path) -> "Calibration":
        """Read a file written by :meth:`save`; unknown or missing keys are errors."""
        path = os.fspath(path)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"calibration file {path!r} does not exist")
        with open(path, encoding="utf-8") as f:
            try:
                data = json.load(f)
            except json.JSONDecodeError as e:
                raise ValueError(f"calibration file {path!r} is not valid JSON: {e}") from None
        if not isinstance(data, dict) or data.get("format") != _FORMAT:
            raise ValueError(f"{path!r} is not a swarm_rl calibration file (format must be "
                             f"{_FORMAT!r}, got {data.get('format') if isinstance(data, dict) else data!r})")
        if data.get("version") != _VERSION:
            raise ValueError(f"{path!r}: unsupported calibration version {data.get('version')!r} "
                             f"(this code reads version {_VERSION})")
        fields = {k: v for k, v in data.items() if k not in ("format", "version")}
        unknown = set(fields) - set(_FIELDS)
        if unknown:
            raise ValueError(f"{path!r}: unknown calibration keys {sorted(unknown)}; known: {list(_FIELDS)}")
        if "um_per_px" not in fields:
            raise ValueError(f"{path!r}: missing key 'um_per_px'")
        if "offset_um" in fields:
            fields["offset_um"] = tuple(fields["offset_um"])
        return cls(**fields)

    # ------------------------------------------------------------------ fitting
    @classmethod
    def fit(cls, points_px, points_um, *, y_down: bool = True) -> "Calibration":
        """Least-squares similarity transform from K >= 3 correspondences.

        Args:
            points_px: (K, 2) image positions, px (e.g. a stage moved to known um positions, or
                marks of a calibration slide found in the image).
            points_um: (K, 2) the same points in the um frame.
            y_down: the image handedness (True for every ordinary camera).

        Returns a Calibration whose ``residual_um`` is the RMS distance between ``points_um``
        and the transformed ``points_px``. Raises ValueError for fewer than three points,
        coincident points, or points that fit clearly better with the other handedness (a
        mirrored image or mislabelled axes, which would steer the laser to the wrong side).
        """
        p = _points("points_px", points_px)
        u = _points("points_um", points_um)
        if p.ndim != 2 or u.ndim != 2 or p.shape != u.shape:
            raise ValueError(f"points_px and points_um must both be (K, 2), got {p.shape} and {u.shape}")
        if len(p) < 3:
            raise ValueError(f"Calibration.fit needs at least 3 correspondences, got {len(p)}")
        cal, rms = _fit_similarity(p, u, y_down)
        _, rms_other = _fit_similarity(p, u, not y_down)
        spread = float(np.sqrt(((u - u.mean(0)) ** 2).sum(1).mean()))
        if rms_other < 0.5 * rms and rms > 1e-3 * spread:
            raise ValueError(f"the points fit with y_down={not y_down} (RMS {rms_other:.3g} um) far better "
                             f"than with y_down={y_down} (RMS {rms:.3g} um): is the image mirrored "
                             "or are the axes mislabelled?")
        return cls(cal[0], cal[1], cal[2], y_down, residual_um=rms, n_points=len(p))


def _fit_similarity(p: np.ndarray, u: np.ndarray, y_down: bool):
    """Complex least squares u = a q + b, a = s e^{i rot}: -> ((s, rot, offset), rms_um)."""
    q = p[:, 0] + 1j * (-p[:, 1] if y_down else p[:, 1])
    w = u[:, 0] + 1j * u[:, 1]
    qc = q - q.mean()
    denom = float(np.sum(np.abs(qc) ** 2))
    if denom <= 1e-12:
        raise ValueError("Calibration.fit: the image points coincide; they must span the field")
    a = np.sum(np.conj(qc) * (w - w.mean())) / denom
    if abs(a) <= 0:
        raise ValueError("Calibration.fit: the um points coincide; they must span the field")
    b = w.mean() - a * q.mean()
    rms = float(np.sqrt(np.mean(np.abs(a * q + b - w) ** 2)))
    return (float(abs(a)), float(np.angle(a)), (float(b.real), float(b.imag))), rms


def _wrap(a):
    out = np.mod(np.asarray(a) + np.pi, 2 * np.pi) - np.pi
    out = np.where(out <= -np.pi, out + 2 * np.pi, out)
    return float(out) if np.ndim(out) == 0 else out
