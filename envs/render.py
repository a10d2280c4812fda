"""OpenCV drawing of one world: robots with caps and headings, rods, target, obstacles, arena.

Called by ``SwarmEnv.render()`` for videos and TensorBoard; plain numpy in, an RGB uint8 frame
out (x to the right, y up, like the simulation frame).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from swarm_rl.envs.tasks import segment_points

__all__ = ["render_frame", "TEAM_COLOURS"]

ROBOT_RADIUS_UM = 3.0
"""Drawn robot radius (6 um spheres)."""
ROD_WIDTH_UM = 6.0
"""Drawn rod width (the paper's 6 um thick rods)."""
TEAM_COLOURS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (148, 103, 189), (140, 86, 75),
                (227, 119, 194), (23, 190, 207), (188, 189, 34)]  # RGB
"""RGB colour of team (or rod) ``k``: ``TEAM_COLOURS[k % len(TEAM_COLOURS)]``."""


def render_frame(robots, rods, *, target=None, obstacles=None, present=None, team=None,
                 sense=None, touch=None, overridden=None, arena_size_um=None,
                 rod_length_um: float = 96.0, n_beads: int = 60, size_px: int = 512,
                 extent_um: float | None = None, center_um=None) -> np.ndarray:
    """Draw one world: robots (N, 3), rods (R, 3), target (3,), obstacles (K, 2) -> RGB (H, W, 3).

    Robots are grey discs with a dark cap on their back half and a heading tick; team colours
    (multi_rod) tint them, touching robots get a green rim and overridden ones a red one.
    ``extent_um``: width of the square view (None: everything fits, at least 150 um);
    ``center_um``: its centre (None: the middle of what is drawn).
    """
    robots = np.asarray(robots, dtype=np.float64).reshape(-1, 3)
    rods = np.asarray(rods, dtype=np.float64).reshape(-1, 3)
    present = np.ones(len(robots), bool) if present is None else np.asarray(present, bool)
    beads = segment_points(rods, rod_length_um, n_beads).reshape(-1, 2)
    points = [robots[present, :2], beads]
    if target is not None:
        points.append(segment_points(np.asarray(target, np.float64), rod_length_um, n_beads))
    if obstacles is not None and len(obstacles):
        points.append(np.asarray(obstacles, np.float64))
    allp = np.concatenate(points) if sum(len(p) for p in points) else np.zeros((1, 2))
    if center_um is None:
        center = (allp.min(0) + allp.max(0)) / 2.0
    else:
        center = np.asarray(center_um, dtype=np.float64)
    if extent_um is None:
        extent_um = max(150.0, float(np.ptp(allp, axis=0).max()) + 30.0)
    scale = size_px / extent_um  # px per um

    def px(xy):  # um -> integer pixel coordinates, y up
        xy = np.asarray(xy, dtype=np.float64)
        col = (xy[..., 0] - center[0]) * scale + size_px / 2.0
        row = size_px / 2.0 - (xy[..., 1] - center[1]) * scale
        return np.stack([col, row], -1).round().astype(np.int32)

    img = np.full((size_px, size_px, 3), 255, dtype=np.uint8)
    if arena_size_um is not None:
        w, h = arena_size_um
        cv2.rectangle(img, tuple(px([-w / 2, h / 2])), tuple(px([w / 2, -h / 2])), (120, 120, 120), 1)
    if obstacles is not None:
        for p in px(np.asarray(obstacles).reshape(-1, 2)):
            cv2.circle(img, tuple(int(v) for v in p), max(1, round(1.5 * scale)), (110, 110, 110), -1, cv2.LINE_AA)
    if target is not None:
        ends = segment_points(np.asarray(target, np.float64), rod_length_um, 2)
        cv2.line(img, *[tuple(int(v) for v in p) for p in px(ends)], (120, 220, 120),
                 max(1, round(ROD_WIDTH_UM * scale)), cv2.LINE_AA)
    for r, ends in enumerate(segment_points(rods, rod_length_um, 2)):
        colour = (139, 90, 43) if team is None else TEAM_COLOURS[r % len(TEAM_COLOURS)]
        a, b = [tuple(int(v) for v in p) for p in px(ends)]
        cv2.line(img, a, b, colour, max(2, round(ROD_WIDTH_UM * scale)), cv2.LINE_AA)
        if sense is not None:  # an arc arrow showing the commanded sense
            cv2.putText(img, "+" if sense[r] > 0 else "-", a, cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1, cv2.LINE_AA)
    radius = max(2, round(ROBOT_RADIUS_UM * scale))
    for i in np.flatnonzero(present):
        x, y, th = robots[i]
        c = tuple(int(v) for v in px([x, y]))
        body = (200, 200, 200) if team is None else TEAM_COLOURS[int(team[i]) % len(TEAM_COLOURS)]
        cv2.circle(img, c, radius, body, -1, cv2.LINE_AA)
        # cap: the back half-disc (opposite the heading); OpenCV angles run clockwise in the image
        start = -math.degrees(th) + 90.0
        cv2.ellipse(img, c, (radius, radius), 0.0, start, start + 180.0, (40, 40, 40), -1, cv2.LINE_AA)
        tip = tuple(int(v) for v in px([x + 2.2 * ROBOT_RADIUS_UM * math.cos(th),
                                        y + 2.2 * ROBOT_RADIUS_UM * math.sin(th)]))
        cv2.line(img, c, tip, (0, 0, 0), 1, cv2.LINE_AA)
        if overridden is not None and overridden[i]:
            cv2.circle(img, c, radius + 1, (220, 30, 30), 1, cv2.LINE_AA)
        elif touch is not None and touch[i]:
            cv2.circle(img, c, radius + 1, (30, 160, 30), 1, cv2.LINE_AA)
    return img
