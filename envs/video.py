"""Video of a multi-rod demo run (the paper's Fig. 7B): team colours, trajectories, rod angles.

A ``swarm_rl.multirod.DemoRecorder``: each recorded state becomes one frame of ``demo.mp4``
(through ``swarm_rl.mp4.Mp4Writer``), drawn by :func:`swarm_rl.envs.render.render_frame` in a field of view
fixed at the start, with every robot's trajectory so far and per rod its initial orientation
(dashed), its commanded sense (arc arrow) and its turned angle.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from swarm_rl.envs.render import TEAM_COLOURS, render_frame
from swarm_rl.envs.tasks import segment_points
from swarm_rl.mp4 import Mp4Writer

__all__ = ["DemoVideo"]


class DemoVideo:
    """Writes ``path`` (mp4, ``fps`` frames per action recorded), ``size_px`` square frames.

    The field of view is fixed by the first recorded state: everything in it plus
    ``margin_um`` on every side. ``trail_actions``: trajectory length drawn, in actions (None:
    the whole run).
    """

    def __init__(self, path: str | Path, *, rod_length_um: float = 96.0, n_beads: int = 60,
                 fps: float = 5.0, size_px: int = 720, margin_um: float = 60.0,
                 trail_actions: int | None = None) -> None:
        if not (isinstance(fps, (int, float)) and 0 < fps < math.inf):
            raise ValueError(f"fps must be a positive number, got {fps!r}")
        if isinstance(size_px, bool) or not isinstance(size_px, int) or not 64 <= size_px <= 4096:
            raise ValueError(f"size_px must be an int in [64, 4096], got {size_px!r}")
        if trail_actions is not None and (not isinstance(trail_actions, int) or trail_actions < 1):
            raise ValueError(f"trail_actions must be an int >= 1 or None, got {trail_actions!r}")
        self.path = Path(path)
        self.rod_length_um, self.n_beads = float(rod_length_um), int(n_beads)
        self.fps, self.size_px, self.margin_um = float(fps), size_px, float(margin_um)
        self.trail_actions = trail_actions
        self._writer: Mp4Writer | None = None
        self._trail: list[np.ndarray] = []  # per recorded state: (N, 2) um
        self._start_rods: np.ndarray | None = None
        self.frames = 0

    def _open(self, state) -> None:
        points = np.concatenate([state.robots[state.present, :2],
                                 segment_points(state.rods, self.rod_length_um, 2).reshape(-1, 2)])
        self._center = (points.min(0) + points.max(0)) / 2.0
        self._extent = float(np.ptp(points, axis=0).max()) + 2.0 * self.margin_um
        self._scale = self.size_px / self._extent  # px per um
        self._start_rods = state.rods.copy()
        self._writer = Mp4Writer(self.path, self.fps, overwrite=True, colour="rgb", make_dirs=True)

    def _px(self, xy) -> np.ndarray:
        """um (..., 2), y up -> integer pixels (..., 2) (col, row), as render_frame maps them."""
        xy = np.asarray(xy, dtype=np.float64)
        col = (xy[..., 0] - self._center[0]) * self._scale + self.size_px / 2.0
        row = self.size_px / 2.0 - (xy[..., 1] - self._center[1]) * self._scale
        return np.stack([col, row], -1).round().astype(np.int32)

    def record(self, action, state, team, angle_rad, commanded, mirrored) -> None:
        if self._writer is None:
            self._open(state)
        self._trail.append(np.where(state.present[:, None], state.robots[:, :2], np.nan))
        frame = render_frame(state.robots, state.rods, present=state.present, team=team,
                             rod_length_um=self.rod_length_um, n_beads=self.n_beads,
                             size_px=self.size_px, extent_um=self._extent, center_um=self._center)
        frame = np.minimum(frame, self._trails(team))  # trajectories under the drawing
        ring = max(3, round(3.0 * self._scale) + 2)  # team colour ring: the dark caps hide the body tint
        for i in np.flatnonzero(state.present):
            cv2.circle(frame, tuple(int(v) for v in self._px(state.robots[i, :2])), ring,
                       TEAM_COLOURS[int(team[i]) % len(TEAM_COLOURS)], 1, cv2.LINE_AA)
        for r in range(len(state.rods)):
            self._rod_overlay(frame, r, state.rods[r], float(angle_rad[r]), int(commanded[r]),
                              bool(mirrored[r]))
        cv2.putText(frame, f"action {action}   t = {state.time_s:.0f} s", (10, 22),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
        self._writer.write(frame)
        self.frames += 1

    def _trails(self, team) -> np.ndarray:
        """White canvas with every robot's path so far in a light tint of its team colour."""
        canvas = np.full((self.size_px, self.size_px, 3), 255, dtype=np.uint8)
        trail = self._trail if self.trail_actions is None else self._trail[-self.trail_actions - 1:]
        if len(trail) < 2:
            return canvas
        paths = np.stack(trail, axis=1)  # (N, T, 2)
        for i, path in enumerate(paths):
            ok = np.isfinite(path).all(-1)
            if ok.sum() < 2:
                continue
            colour = np.array(TEAM_COLOURS[int(team[i]) % len(TEAM_COLOURS)], dtype=np.float64)
            tint = tuple(int(c) for c in 0.45 * colour + 0.55 * 255.0)
            cv2.polylines(canvas, [self._px(path[ok])], False, tint, 1, cv2.LINE_AA)
        return canvas

    def _rod_overlay(self, frame, r, rod, angle_rad, sense, mirrored) -> None:
        """Dashed initial orientation through the rod's centre, commanded-sense arc arrow, label."""
        colour = TEAM_COLOURS[r % len(TEAM_COLOURS)]
        half = self.rod_length_um / 2.0
        phi0 = float(self._start_rods[r, 2])
        axis = np.array([math.cos(phi0), math.sin(phi0)])
        for k in range(0, 12, 2):  # dashes: 6 of 12 segments of the rod length
            a, b = (-half + k * self.rod_length_um / 12.0, -half + (k + 1) * self.rod_length_um / 12.0)
            p, q = self._px(rod[:2] + a * axis), self._px(rod[:2] + b * axis)
            cv2.line(frame, tuple(int(v) for v in p), tuple(int(v) for v in q), (90, 90, 90), 1, cv2.LINE_AA)
        centre = tuple(int(v) for v in self._px(rod[:2]))
        radius = max(4, round(0.62 * self.rod_length_um * self._scale))
        # OpenCV angles run clockwise in the image (y down): image angle = -sim angle
        mid = -math.degrees(phi0) + 90.0  # beside the rod, across its initial axis
        start, end = (mid + 30.0, mid - 30.0) if sense > 0 else (mid - 30.0, mid + 30.0)
        cv2.ellipse(frame, centre, (radius, radius), 0.0, min(start, end), max(start, end), colour, 2,
                    cv2.LINE_AA)
        tip = np.array(centre) + radius * np.array([math.cos(math.radians(end)), math.sin(math.radians(end))])
        back = np.array(centre) + radius * np.array([math.cos(math.radians(end + (12 if sense > 0 else -12))),
                                                     math.sin(math.radians(end + (12 if sense > 0 else -12)))])
        cv2.arrowedLine(frame, tuple(int(v) for v in back.round()), tuple(int(v) for v in tip.round()),
                        colour, 2, cv2.LINE_AA, tipLength=1.0)
        label = f"{'+' if sense > 0 else '-'}  {math.degrees(angle_rad):+.0f} deg" + (" (mirror)" if mirrored else "")
        at = self._px(rod[:2] + np.array([-half * 0.6, half + 22.0]))
        cv2.putText(frame, label, tuple(int(v) for v in at), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1,
                    cv2.LINE_AA)

    def close(self) -> None:
        """Finish the file (also after Ctrl-C: every frame written so far is kept)."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None
