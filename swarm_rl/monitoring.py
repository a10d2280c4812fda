"""Task metrics read from the TensorDict, and their TensorBoard logging.

The training loop and the evaluator call :func:`transition_metrics` on collected transitions
(root = pre-step, ``"next"`` = post-step, batch [*]) and :class:`EpisodeTracker` on batches
[B, T]; :class:`RunLogger` writes them to TensorBoard through TorchRL's ``TensorboardLogger``
under ``rollout/``, ``train/`` and ``eval/``. Only ``swarm_rl.keys`` entries are read, and each
metric is skipped when the env does not write what it needs. Per-robot entries are read from
every agent group (:func:`agent_entries`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase

from swarm_rl import keys as K
from swarm_rl.angles import wrap_axis_angle  # a rod turns far less than pi/2 per action

_NEXT = "next"


def _get(td: TensorDictBase, key):
    return td.get(key, None)


def agent_entries(td: TensorDictBase) -> TensorDictBase | None:
    """The per-robot entries of ``td`` as one TensorDict of batch [*, N]: the ``"agents"`` group,
    or the agent groups (the sub-TensorDicts with one more batch dim than ``td``, e.g. the
    multi-rod task's ``"team0"``, ``"team1"``, ...) concatenated over robots in their order;
    None when there are none."""
    agents = td.get(K.AGENTS, None)
    if agents is not None:
        return agents
    groups = [v for v in td.values() if isinstance(v, TensorDictBase) and v.batch_dims == td.batch_dims + 1]
    if not groups:
        return None
    keys = set.intersection(*(set(g.keys(True, True)) for g in groups))
    return torch.cat([g.select(*keys) for g in groups], dim=td.batch_dims)


def _agent(agents: TensorDictBase | None, key):
    return None if agents is None else agents.get(key, None)


def masked_mean(x: torch.Tensor, mask: torch.Tensor | None, dim: int | None = None) -> torch.Tensor:
    """Mean of ``x`` over the entries where ``mask`` (bool, x's leading dims) is True, along
    ``dim`` (None: over everything); 0 where no entry is. The mask gains trailing dims to
    broadcast (e.g. [B, N] for a [B, N, 1] loss)."""
    if mask is None:
        return x.mean() if dim is None else x.mean(dim)
    while mask.ndim < x.ndim:
        mask = mask.unsqueeze(-1)
    m = mask.to(x.dtype).expand_as(x)
    if dim is None:
        return (x * m).sum() / m.sum().clamp_min(1.0)
    return (x * m).sum(dim) / m.sum(dim).clamp_min(1.0)


def transition_metrics(td: TensorDictBase) -> dict[str, torch.Tensor]:
    """Per-transition swarm metrics, each of the TensorDict's batch shape [*] (float64).

    - ``abs_omega``: rod |dphi| per action, rad (mean over rods);
    - ``rod_distance``: mean robot-rod distance over present robots, um (the env's
      ``("agents", "rod_distance")``; else the distance to the nearest rod centre,
      ``rod_centre_distance``);
    - ``torque``: the paper's geometric torque |sum_i r_i x u_i| (eq. 1) about rod 0, um;
    - ``performance``: the env's task performance of the step (mean over rods; MODEL.md §4.1);
    - ``touch_fraction``: fraction of present robots touching a rod;
    - ``reward``, ``team_reward``: mean per-robot reward and the env's own team reward.
    """
    out: dict[str, torch.Tensor] = {}
    nxt = td.get(_NEXT)
    rods0, rods1 = _get(td, K.RODS), _get(nxt, K.RODS)
    agents = agent_entries(nxt)
    present = _agent(agents, K.PRESENT)
    if rods0 is not None and rods1 is not None:
        out["abs_omega"] = wrap_axis_angle(rods1[..., 2] - rods0[..., 2]).abs().double().mean(-1)
    robots = _get(nxt, K.ROBOTS)
    dist = _agent(agents, K.ROD_DISTANCE)
    if dist is not None:
        out["rod_distance"] = masked_mean(dist.double(), present, -1)
    elif robots is not None and rods1 is not None:
        d = (robots[..., None, :2] - rods1[..., None, :, :2]).norm(dim=-1).amin(-1)  # [*, N]
        out["rod_centre_distance"] = masked_mean(d.double(), present, -1)
    if robots is not None and rods1 is not None:
        r = robots[..., :2] - rods1[..., :1, :2]  # [*, N, 2] relative to rod 0's centre
        u = torch.stack([robots[..., 2].cos(), robots[..., 2].sin()], -1)
        cross = r[..., 0] * u[..., 1] - r[..., 1] * u[..., 0]
        if present is not None:
            cross = cross * present.to(cross.dtype)
        out["torque"] = cross.sum(-1).abs().double()
    perf = _get(nxt, K.PERFORMANCE)
    if perf is not None:
        out["performance"] = perf.double().mean(-1)
    touch = _agent(agents, K.TOUCH)
    if touch is not None:
        out["touch_fraction"] = masked_mean(touch.double(), present, -1)
    for name, key in (("reward", K.REWARD), ("team_reward", K.TEAM_REWARD)):
        value = _agent(agents, key)
        if value is not None:
            out[name] = masked_mean(value.squeeze(-1).double(), present, -1)
    return out


def positions_along_rod(td: TensorDictBase) -> torch.Tensor | None:
    """Signed positions (um) along rod 0's axis of the robots touching it (all present robots if
    the env writes no touch flags), post-step; a flat tensor for the paper's Fig. 4E histogram."""
    nxt = td.get(_NEXT)
    robots, rods = _get(nxt, K.ROBOTS), _get(nxt, K.RODS)
    if robots is None or rods is None:
        return None
    axis = torch.stack([rods[..., 0, 2].cos(), rods[..., 0, 2].sin()], -1)  # [*, 2]
    s = ((robots[..., :2] - rods[..., None, 0, :2]) * axis[..., None, :]).sum(-1)  # [*, N]
    agents = agent_entries(nxt)
    mask = _agent(agents, K.TOUCH)
    if mask is None:
        mask = _agent(agents, K.PRESENT)
    return (s if mask is None else s[mask]).reshape(-1).float()


def credit_statistics(td: TensorDictBase) -> dict[str, torch.Tensor]:
    """Means of the credit transform's statistics under ``("next", "credit")``, if any."""
    credit = _get(td.get(_NEXT), K.CREDIT)
    if credit is None:
        return {}
    return {f"credit/{'/'.join(k) if isinstance(k, tuple) else k}": v.double().mean()
            for k, v in credit.items(include_nested=True, leaves_only=True)
            if not v.dtype.is_complex}


class EpisodeTracker:
    """Accumulates per-env episode return, length and success across batches [B, T].

    Episodes span batches (the collector keeps envs running across updates), so the running sums
    live here. ``update(batch)`` returns the episodes that finished in the batch.
    """

    def __init__(self) -> None:
        self._ret: torch.Tensor | None = None
        self._len: torch.Tensor | None = None

    def update(self, batch: TensorDictBase) -> dict[str, list[float]]:
        nxt = batch.get(_NEXT)
        agents = agent_entries(nxt)
        reward = agents.get(K.REWARD).squeeze(-1).double()  # [B, T, N]
        present = _agent(agents, K.PRESENT)
        reward = masked_mean(reward, present, -1)  # [B, T]
        done = nxt.get("done").reshape(reward.shape)
        success = _get(nxt, K.SUCCESS)
        B, T = reward.shape
        if self._ret is None or self._ret.shape[0] != B:
            self._ret = torch.zeros(B, dtype=torch.float64)
            self._len = torch.zeros(B, dtype=torch.int64)
        finished: dict[str, list[float]] = {"return": [], "length": [], "success": []}
        for t in range(T):
            self._ret += reward[:, t]
            self._len += 1
            ended = done[:, t]
            if ended.any():
                finished["return"] += self._ret[ended].tolist()
                finished["length"] += self._len[ended].double().tolist()
                if success is not None:
                    finished["success"] += success[:, t].reshape(B)[ended].double().tolist()
                self._ret[ended] = 0.0
                self._len[ended] = 0
        return finished


class RunLogger:
    """TensorBoard writer of one run: namespaced scalars, histograms and rendered frames."""

    def __init__(self, log_dir: str | Path, exp_name: str = "tb", *, purge_step: int | None = None) -> None:
        """``purge_step``: on resume, the frame count of the checkpoint; events a killed run logged
        after it are dropped, so curves do not double back."""
        from torch.utils.tensorboard import SummaryWriter
        from torchrl.record.loggers.tensorboard import TensorboardLogger

        self._logger = TensorboardLogger(exp_name=exp_name, log_dir=str(log_dir))
        if purge_step:
            self._logger.experiment.close()
            self._logger.experiment = SummaryWriter(log_dir=self._logger.log_dir,
                                                    purge_step=purge_step)

    @property
    def log_dir(self) -> str:
        return self._logger.log_dir

    def scalars(self, namespace: str, values: Mapping[str, float], step: int) -> None:
        for name, value in values.items():
            value = float(value)
            if math.isfinite(value):
                self._logger.log_scalar(f"{namespace}/{name}", value, step=step)

    def histogram(self, name: str, values: torch.Tensor, step: int) -> None:
        if values is not None and values.numel() > 0:
            self._logger.log_histogram(name, values, step=step, bins="auto")

    def frames(self, name: str, frames: list[np.ndarray], step: int) -> None:
        """Rendered RGB frames [H, W, 3] uint8, as one image grid (TensorBoard video needs
        moviepy, which the project does not depend on)."""
        if frames:
            self._logger.experiment.add_images(name, np.stack(frames), global_step=step,
                                               dataformats="NHWC")

    def video(self, name: str, frames: list[np.ndarray], step: int, *, fps: float = 4.0) -> None:
        """Rendered RGB frames [H, W, 3] uint8 as a TensorBoard video: TorchRL's
        ``TensorboardLogger.log_video`` when moviepy is installed, else the same animated-GIF
        image summary that ``add_video`` writes, encoded with Pillow (TensorBoard's own
        dependency)."""
        if not frames:
            return
        import importlib.util

        if importlib.util.find_spec("moviepy") is not None:
            video = torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2)[None]  # [1, T, 3, H, W]
            self._logger.log_video(name, video, step=step, fps=fps)
            return
        from tensorboard.compat.proto.summary_pb2 import Summary

        from swarm_rl.video import gif_bytes

        h, w = frames[0].shape[:2]
        image = Summary.Image(height=h, width=w, colorspace=3,
                              encoded_image_string=gif_bytes(frames, fps=fps))
        self._logger.experiment._get_file_writer().add_summary(
            Summary(value=[Summary.Value(tag=name, image=image)]), step)

    def text(self, name: str, text: str) -> None:
        self._logger.experiment.add_text(name, text)

    def close(self) -> None:
        self._logger.experiment.flush()
        self._logger.experiment.close()


RIG = "rig"
"""Root sub-TensorDict (batch [*]) where a rig backend writes its per-step metrics (frame rate,
latencies, lost and new tracks, overrides, laser duty: ``swarm_rl.rigs.env.RIG_METRICS``)."""


def rig_statistics(td: TensorDictBase) -> dict[str, torch.Tensor]:
    """Means of a rig backend's metrics under ``("next", "rig")``, if the env writes them (the
    training loop logs them under ``rig/``)."""
    rig = _get(td.get(_NEXT), RIG)
    if rig is None:
        return {}
    return {k: v.double().mean() for k, v in rig.items() if v.is_floating_point()}
