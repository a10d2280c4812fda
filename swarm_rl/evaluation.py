"""Evaluation episodes of a trained policy: per-episode task metrics, optional rendered frames.

Used by the training loop (``eval/`` scalars) and by ``recipes/evaluate.py``. The env is any
batched env with the swarm key contract; it is stepped with ``step_and_maybe_reset``, every env
running episode after episode, and the first episodes started are counted (see
:func:`evaluate`). B = envs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from swarm_rl import keys as K
from swarm_rl.monitoring import transition_metrics
from swarm_rl.video import ACTION_S, annotate, step_overlay, view_for

STEP_METRICS = ("abs_omega", "rod_distance", "rod_centre_distance", "torque", "performance",
                "touch_fraction", "reward", "team_reward")
"""Per-step metrics averaged over each episode (those the env provides)."""


@dataclass
class EvalResult:
    """Per-episode metrics (one dict per episode) and frames of the first env's first episode
    (at a fixed field of view, annotated: ``swarm_rl.video``)."""

    episodes: list[dict[str, float]]
    frames: list[np.ndarray] = field(default_factory=list)

    def summary(self) -> dict[str, float]:
        """Mean of every per-episode metric over the episodes (NaNs, e.g. the time to success of
        a failed episode, are left out), plus ``episodes``."""
        out: dict[str, float] = {"episodes": float(len(self.episodes))}
        names = sorted({k for e in self.episodes for k in e})
        for name in names:
            vals = [e[name] for e in self.episodes if name in e and math.isfinite(e[name])]
            out[name] = float(np.mean(vals)) if vals else float("nan")
        return out


def evaluate(
    policy,
    env: EnvBase,
    *,
    episodes: int,
    max_steps: int,
    deterministic: bool = False,
    render_frames: int = 0,
    render_stride: int = 10,
) -> EvalResult:
    """Run ``episodes`` episodes of at most ``max_steps`` actions each on the batched ``env``.

    Actions are sampled from the policy, as the authors did in evaluation, unless
    ``deterministic``. Each episode reports the means over its steps of ``STEP_METRICS``,
    ``robots`` (present) and ``action_changed`` (share of them whose applied action is not the
    policy's), ``net_omega`` (|net signed rod rotation| per action: a consistent rotation
    counts, back-and-forth jitter does not), its
    ``length``, ``return`` (sum of the mean robot reward) and, where the env writes ``"success"``,
    ``success`` (0/1) and ``time_to_success`` (NaN if it failed).

    Every env runs episode after episode (an env whose episode ends starts the next at once), so
    episodes of unequal length, such as transport's, keep all B envs busy instead of waiting for
    the slowest one of a round. The episodes counted are the first ``episodes`` *started*
    (numbered in the order they start, in env order at the first reset): which episodes are
    counted does not depend on how they go, so short (successful) episodes are not favoured. The
    call ends as soon as those are finished. The rendered frames are of env 0's first episode.
    """
    if episodes <= 0 or max_steps <= 0:
        raise ValueError(f"episodes and max_steps must be positive, got {episodes}, {max_steps}")
    frames: list[np.ndarray] = []
    mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    with torch.no_grad(), set_exploration_type(mode):
        results = _run_episodes(policy, env, episodes, max_steps,
                                frames if render_frames else None, render_frames, render_stride)
    return EvalResult(results, frames)


def _run_episodes(policy, env, episodes, max_steps, frames, render_frames, render_stride):
    td = env.reset()
    view = view_for(env, td) if frames is not None else None  # one field of view per episode
    B = env.batch_size.numel()
    slot_episode = torch.arange(B)  # the number of the episode each env is running
    next_episode = B
    sums: dict[str, torch.Tensor] = {}
    ret = torch.zeros(B, dtype=torch.float64)
    length = torch.zeros(B, dtype=torch.int64)
    success = torch.zeros(B, dtype=torch.bool)
    net = torch.zeros(B, dtype=torch.float64)
    has_success = has_rods = False
    results: list[dict[str, float] | None] = [None] * episodes
    finished = 0
    while finished < episodes:
        td = policy(td)
        trans, td = env.step_and_maybe_reset(td)
        trans = trans.reshape(B)
        metrics = transition_metrics(trans)
        for name in STEP_METRICS:
            if name in metrics:
                sums.setdefault(name, torch.zeros(B, dtype=torch.float64))
                sums[name] += metrics[name].double()
        rods0, rods1 = trans.get(K.RODS, None), trans.get(("next", *K.RODS), None)
        if rods0 is not None and rods1 is not None:  # signed rotation, for the net rate
            dphi = torch.remainder(rods1[..., 2] - rods0[..., 2] + math.pi / 2, math.pi) - math.pi / 2
            net += dphi.double().mean(-1)
            has_rods = True
        for name, value in _action_metrics(trans).items():
            sums.setdefault(name, torch.zeros(B, dtype=torch.float64))
            sums[name] += value
        if "reward" in metrics:
            ret += metrics["reward"].double()
        length += 1
        if (frames is not None and len(frames) < render_frames and slot_episode[0] == 0
                and (length[0] - 1) % render_stride == 0):
            if view is None:
                frames.append(np.asarray(env.render()))
            else:
                t = int(length[0])
                lines = [f"action {t} (t = {t * ACTION_S:g} s)", *step_overlay(trans)]
                frames.append(annotate(np.asarray(env.render(0, **view.render_kwargs())), view,
                                       lines=lines))
        succ = trans.get(("next", K.SUCCESS), None)
        if succ is not None:
            has_success = True
            success |= succ.reshape(B)
        done = trans.get(("next", "done")).reshape(B)
        cut = ~done & (length >= max_steps)  # at the bound here, but the env would go on
        for b in torch.nonzero(done | cut).flatten().tolist():
            k = int(slot_episode[b])
            if k < episodes:
                ep = {name: float(v[b] / int(length[b])) for name, v in sums.items()}
                ep["length"] = float(length[b])
                if has_rods:
                    ep["net_omega"] = abs(float(net[b])) / int(length[b])
                ep["return"] = float(ret[b])
                if has_success:
                    ep["success"] = float(success[b])
                    ep["time_to_success"] = float(length[b]) if success[b] else float("nan")
                results[k] = ep
                finished += 1
            for v in (*sums.values(), ret, length, success, net):
                v[b] = 0
            slot_episode[b], next_episode = next_episode, next_episode + 1
        if cut.any() and finished < episodes:  # start the next episode in those envs too
            td.set("_reset", cut.reshape(*env.batch_size, 1))
            td = env.reset(td).exclude("_reset")
    return results


def _action_metrics(trans: TensorDictBase) -> dict[str, torch.Tensor]:
    """``robots``: robots present; ``action_changed``: share of them whose applied action
    differs from the policy's (malfunctions, the arena override); each [B]."""
    present = trans.get(("next", K.AGENTS, K.PRESENT), None)
    applied = trans.get(("next", K.AGENTS, K.APPLIED_ACTION), None)
    chosen = trans.get((K.AGENTS, K.ACTION), None)
    out = {}
    if present is not None:
        out["robots"] = present.sum(-1).double()
    if applied is not None and chosen is not None:
        changed = (applied != chosen).double()
        if present is not None:
            out["action_changed"] = (changed * present).sum(-1) / present.sum(-1).clamp_min(1)
        else:
            out["action_changed"] = changed.mean(-1)
    return out


def write_metrics(result: EvalResult, json_path, csv_path, *, info: dict | None = None) -> None:
    """Write the summary and the per-episode rows as JSON, and the per-episode rows as CSV."""
    import csv
    import json

    payload = {"info": info or {}, "summary": result.summary(), "episodes": result.episodes}
    with open(json_path, "w") as f:
        json.dump(payload, f, indent=2, default=float)
    names: Sequence[str] = sorted({k for e in result.episodes for k in e})
    with open(csv_path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["episode", *names])
        writer.writeheader()
        for i, ep in enumerate(result.episodes):
            writer.writerow({"episode": i, **ep})


def evaluate_to_files(policy, env: EnvBase, out_stem, *, episodes: int, max_steps: int,
                      deterministic: bool = False, info: dict | None = None) -> dict[str, float]:
    """:func:`evaluate`, then :func:`write_metrics` to ``<out_stem>.json`` and ``.csv``;
    returns the summary."""
    from pathlib import Path

    result = evaluate(policy, env, episodes=episodes, max_steps=max_steps,
                      deterministic=deterministic)
    out_stem = Path(out_stem)
    out_stem.parent.mkdir(parents=True, exist_ok=True)
    # not with_suffix: a stem such as "eval-p0.2" has no suffix to replace
    write_metrics(result, f"{out_stem}.json", f"{out_stem}.csv", info=info)
    return result.summary()


def format_summary(summary: dict[str, float], names: Sequence[str]) -> str:
    """One line of the named summary metrics that exist, e.g. for the console."""
    return ", ".join(f"{n}={summary[n]:.4g}" for n in names if n in summary)
