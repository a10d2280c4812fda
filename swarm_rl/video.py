"""Videos of episodes: a fixed field of view, an overlay (scale bar, time, rod omega or target
distance) on the env's rendered frames, MP4 files (through ``swarm_rl.mp4``) and GIFs for TensorBoard.

Used by ``recipes/evaluate.py --video``, the study recipes and the training loop's ``eval/video``.
The env is injected (anything with ``render(index, extent_um=, center_um=)`` and the swarm key
contract); frames are RGB uint8 [H, W, 3], x to the right, y up.
"""

from __future__ import annotations

import io
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from swarm_rl import keys as K
from swarm_rl.mp4 import Mp4Writer

__all__ = ["View", "fixed_view", "view_for", "step_overlay", "annotate", "record_episode", "write_video",
           "read_video_info", "gif_bytes", "ACTION_S"]

ACTION_S = 10.0
"""Experiment time per action, s (MODEL.md §0: one action is 10 s in the lab)."""


@dataclass(frozen=True)
class View:
    """A square field of view held fixed over a video, so the scale bar means the same in every
    frame."""

    center_um: tuple[float, float]
    """Centre of the view in the simulation frame, um."""
    extent_um: float
    """Width (= height) of the view, um."""

    def __post_init__(self) -> None:
        if not (isinstance(self.extent_um, (int, float)) and math.isfinite(self.extent_um)
                and self.extent_um > 0):
            raise ValueError(f"View.extent_um must be a positive number, got {self.extent_um!r}")
        c = tuple(float(v) for v in self.center_um)
        if len(c) != 2 or not all(math.isfinite(v) for v in c):
            raise ValueError(f"View.center_um must be two finite numbers, got {self.center_um!r}")
        object.__setattr__(self, "center_um", c)

    def render_kwargs(self) -> dict:
        """Keyword arguments of ``SwarmEnv.render`` that pin the view."""
        return {"extent_um": float(self.extent_um), "center_um": np.asarray(self.center_um)}


def fixed_view(td: TensorDictBase, index: int = 0, *, rod_length_um: float = 96.0,
               margin_um: float = 60.0, min_extent_um: float = 250.0) -> View:
    """The view of env ``index`` from its start state ``td`` (a reset TensorDict): centred on the
    rods (and the target, if any), wide enough for them plus ``margin_um`` on every side and at
    least ``min_extent_um`` (the start grid of 30 robots spans about 120 um)."""
    rods = td.get(K.RODS)[index].reshape(-1, 3).double().numpy()  # (R, 3)
    poses = [rods]
    target = td.get(K.TARGET, None)
    if target is not None:
        poses.append(target[index].reshape(1, 3).double().numpy())
    poses = np.concatenate(poses)
    half = rod_length_um / 2.0
    axis = np.stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])], -1)
    ends = np.concatenate([poses[:, :2] + half * axis, poses[:, :2] - half * axis])  # (2P, 2)
    lo, hi = ends.min(0), ends.max(0)
    extent = max(min_extent_um, float((hi - lo).max()) + 2.0 * margin_um)
    return View(tuple((lo + hi) / 2.0), extent)


def view_for(env, td: TensorDictBase, index: int = 0) -> View | None:
    """:func:`fixed_view` of ``td`` if ``env.render`` takes a view (``extent_um``,
    ``center_um``) and ``td`` holds the rods; else None (the env renders its own way)."""
    import inspect

    try:
        params = inspect.signature(env.render).parameters
    except (TypeError, ValueError, AttributeError):
        return None
    takes = "extent_um" in params or any(p.kind is p.VAR_KEYWORD for p in params.values())
    if not takes or K.RODS not in td.keys(True):
        return None
    return fixed_view(td, index, rod_length_um=getattr(getattr(env, "params", None),
                                                        "rod_length_um", 96.0))


def _wrap_half_pi(angle):
    return (angle + math.pi / 2) % math.pi - math.pi / 2


def step_overlay(trans: TensorDictBase, index: int = 0) -> list[str]:
    """Overlay lines for one transition (root = pre-step, ``"next"`` = post-step) of env
    ``index``: the rod's omega per action, or with a target the rod-target centre distance (um)
    and angle difference (deg)."""
    nxt = trans.get("next")
    rods0, rods1 = trans.get(K.RODS)[index], nxt.get(K.RODS)[index]  # (R, 3)
    target = nxt.get(K.TARGET, None)
    if target is not None:
        t = target[index].double()
        r = rods1[0].double()
        dist = float(torch.linalg.vector_norm(r[:2] - t[:2]))
        dangle = math.degrees(abs(_wrap_half_pi(float(r[2] - t[2]))))
        return [f"rod-target: {dist:5.1f} um, {dangle:4.1f} deg"]
    dphi = [_wrap_half_pi(float(a - b)) for a, b in zip(rods1[:, 2], rods0[:, 2])]
    return ["omega: " + ", ".join(f"{d:+.3f}" for d in dphi) + " rad/action"]


def annotate(frame: np.ndarray, view: View, *, lines: list[str] = (), bar_um: float | None = None
             ) -> np.ndarray:
    """A copy of the RGB frame [H, W, 3] with ``lines`` of text at the top left and a scale bar
    (``bar_um``; None: a round length near a fifth of the view) at the bottom left."""
    if not isinstance(frame, np.ndarray) or frame.ndim != 3 or frame.shape[2] != 3 \
            or frame.dtype != np.uint8:
        raise ValueError(f"frame must be an RGB uint8 array [H, W, 3], got "
                         f"{getattr(frame, 'dtype', type(frame))} {getattr(frame, 'shape', '')}")
    img = frame.copy()
    h, w = img.shape[:2]
    px_per_um = w / view.extent_um
    if bar_um is None:
        raw = view.extent_um / 5.0
        bar_um = max(v for v in (1, 2, 5, 10, 20, 25, 50, 100, 200, 500, 1000) if v <= max(raw, 1))
    bar_px = int(round(bar_um * px_per_um))
    y = h - 14
    cv2.line(img, (12, y), (12 + bar_px, y), (0, 0, 0), 3)
    cv2.putText(img, f"{bar_um:g} um", (12, y - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1,
                cv2.LINE_AA)
    for i, text in enumerate(lines):
        cv2.putText(img, text, (10, 20 + 18 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1,
                    cv2.LINE_AA)
    return img


@dataclass
class EpisodeVideo:
    """Frames of one episode (RGB uint8 [H, W, 3]) and the view they share."""

    frames: list[np.ndarray]
    view: View
    steps: list[int] = field(default_factory=list)
    """Action index of each frame (0 = the start)."""


def record_episode(policy, env, *, max_steps: int, index: int = 0, stride: int = 1,
                   max_frames: int | None = None, deterministic: bool = False,
                   view: View | None = None, action_s: float = ACTION_S,
                   rod_length_um: float = 96.0) -> EpisodeVideo:
    """Run the batched ``env`` for one episode of env ``index`` (at most ``max_steps`` actions)
    and render it every ``stride`` actions at a fixed view (default :func:`fixed_view` of the
    start), annotated with the action count, the time (``action_s`` per action) and
    :func:`step_overlay`. Stops at the env's done flag or after ``max_frames`` frames."""
    for name, value in (("max_steps", max_steps), ("stride", stride)):
        if not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be an int >= 1, got {value!r}")
    mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    frames, steps = [], []
    with torch.no_grad(), set_exploration_type(mode):
        td = env.reset()
        view = view or fixed_view(td, index, rod_length_um=rod_length_um)
        kwargs = view.render_kwargs()
        frames.append(annotate(np.asarray(env.render(index, **kwargs)), view,
                               lines=["action 0 (t = 0 s)"]))
        steps.append(0)
        for t in range(1, max_steps + 1):
            td = policy(td)
            trans, td = env.step_and_maybe_reset(td)
            done = bool(trans.get(("next", "done"))[index].any())
            if t % stride == 0 or done:
                # render() shows the env's current world: before a reset only if not done
                # (step_and_maybe_reset has reset a finished env), so finish with the last frame.
                if done:
                    break
                lines = [f"action {t} (t = {t * action_s:g} s)", *step_overlay(trans, index)]
                frames.append(annotate(np.asarray(env.render(index, **kwargs)), view, lines=lines))
                steps.append(t)
            if max_frames is not None and len(frames) >= max_frames:
                break
    return EpisodeVideo(frames, view, steps)


def write_video(frames, path: str | os.PathLike, *, fps: float = 10.0) -> Path:
    """Write RGB uint8 frames [H, W, 3] (all the same size) to an MP4 (:class:`swarm_rl.mp4.Mp4Writer`,
    ``mp4v`` codec; an existing file is replaced, an odd size padded by one black row or column);
    returns the path."""
    frames = list(frames)
    if not frames:
        raise ValueError("write_video needs at least one frame, got none")
    h, w = frames[0].shape[:2]
    for i, f in enumerate(frames):
        if f.shape != (h, w, 3) or f.dtype != np.uint8:
            raise ValueError(f"frame {i} must be uint8 [{h}, {w}, 3] like frame 0, got "
                             f"{f.dtype} {f.shape}")
    if not (isinstance(fps, (int, float)) and fps > 0):
        raise ValueError(f"fps must be a positive number, got {fps!r}")
    path = Path(path)
    with Mp4Writer(path, fps, overwrite=True, colour="rgb", make_dirs=True) as writer:
        for f in frames:
            writer.write(f)
    return path


def read_video_info(path: str | os.PathLike) -> dict:
    """Frames decoded back from a video file: ``{"frames", "width", "height", "fps"}``."""
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise OSError(f"OpenCV cannot open the video {path}")
    try:
        count = 0
        width = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        height = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        fps = float(cap.get(cv2.CAP_PROP_FPS))
        while True:
            ok, _ = cap.read()
            if not ok:
                break
            count += 1
    finally:
        cap.release()
    return {"frames": count, "width": width, "height": height, "fps": fps}


def gif_bytes(frames, *, fps: float = 4.0) -> bytes:
    """An animated GIF of RGB uint8 frames (Pillow, which TensorBoard itself depends on): what
    TensorBoard's video summaries hold."""
    from PIL import Image

    images = [Image.fromarray(np.ascontiguousarray(f)) for f in frames]
    if not images:
        raise ValueError("gif_bytes needs at least one frame, got none")
    buf = io.BytesIO()
    images[0].save(buf, format="GIF", save_all=True, append_images=images[1:],
                   duration=int(round(1000 / fps)), loop=0)
    return buf.getvalue()
