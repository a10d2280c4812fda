"""The paper's studies as library functions: training runs for sweeps, learning-curve statistics,
malfunction and swarm-size sweeps, fixed-start transport rollouts, rod-position profiles, and the
CSV / PNG / TensorBoard outputs of a study.

Study recipes (``recipes/reward_comparison.py``, ``robustness.py``, ``scalability.py``,
``transport_study.py``, ``obstacles.py``) wire these together; the env factory ``make_env`` and
the malfunction transform are injected (the core never imports ``swarm_rl.envs``).
B = envs, N = robots.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from swarm_rl import keys as K

__all__ = ["train_run", "policy_run", "episode_curve", "curve_milestones", "rod_position_profile",
           "malfunction_sweep", "size_sweep", "fixed_start_rollouts", "density_map",
           "success_within", "collinear_start", "spread", "group_spread", "read_curve",
           "mean_curve", "plot_lines", "plot_density",
           "log_study_scalars", "outputs_line"]


# ------------------------------------------------------------------------------ training runs
def train_run(run_dir: Path, *, task, make_env: Callable, train, reward: str = "counterfactual",
              n_agents: int = 30, env_options: Mapping[str, Any] | None = None,
              credit_scale: float = 10.0, model_factory: Callable | None = None,
              eval_episodes: int = 10, eval_steps: int = 1000, eval_envs: int = 5,
              profile_steps: int = 0, video_steps: int = 0, seed: int | None = None,
              onset_fraction: float = 0.25, **labels) -> dict:
    """One training of a study (a :class:`swarm_rl.sweep.RunSpec` function): train ``task`` (the
    task's class, injected by the recipe: anything with ``name`` and ``training_defaults(reward)``) with
    ``train`` (a ``TrainConfig``; ``seed`` overrides its seed) and the ``reward`` scheme, write
    ``history.csv`` (one row per update) and ``curve.csv`` (per-episode rod |omega| or task
    performance), evaluate ``eval_episodes`` x ``eval_steps`` into ``eval.json``/``eval.csv``,
    optionally profile robot positions along the rod (``profile_steps``) and write a video
    (``video_steps``). Returns the eval summary (``eval_*``), the curve's milestones and
    ``labels`` (extra columns such as the study's own names)."""
    name = task.name
    from swarm_rl.evaluation import evaluate_to_files
    from swarm_rl.run import load_run
    from swarm_rl.sweep import write_rows
    from swarm_rl.training import RewardFactory
    from swarm_rl.training import train as train_loop

    if seed is not None:
        train = dataclasses.replace(train, seed=seed)
    train = dataclasses.replace(train, ppo=train.ppo.resolve(task.training_defaults(reward)), progress=False)
    options = {"n_agents": n_agents, **dict(env_options or {})}
    credit = {"scale": credit_scale} if reward == "counterfactual" else {}
    result = train_loop(train, functools.partial(make_env, name, **options), run_dir=run_dir,
                        task=name, env_options=options,
                        transform_factory=RewardFactory(reward, credit,
                                                       model_factory if reward == "counterfactual" else None),
                        resume=(Path(run_dir) / "checkpoint.pt").exists(),
                        recipe_config={"study_run": labels, "reward": reward})
    write_rows(result.history, Path(run_dir) / "history.csv")
    metric = "abs_omega" if name == "rotation" else "performance"
    episode_length = options.get("max_steps", 370)
    curve = episode_curve(result.history, metric, episode_length, train.num_envs * train.collectors)
    write_rows([{"episode": e, metric: v} for e, v in enumerate(curve)], Path(run_dir) / "curve.csv")
    out = {"task": name, **labels, **curve_milestones(curve, onset_fraction=onset_fraction),
           "frames": result.counters["frames"], "episodes": result.counters["episodes"]}
    policy = load_run(run_dir).policy
    eval_env = make_env(name, **{**options, "max_steps": eval_steps},
                        num_envs=min(eval_envs, eval_episodes), seed=train.seed + 1)
    summary = evaluate_to_files(policy, eval_env, Path(run_dir) / "eval", episodes=eval_episodes,
                                max_steps=eval_steps, info={"counters": result.counters})
    out.update({f"eval_{k}": v for k, v in summary.items()})
    if profile_steps:
        env = make_env(name, **{**options, "max_steps": profile_steps}, num_envs=eval_envs,
                       seed=train.seed + 2)
        out.update(rod_position_profile(policy, env, steps=profile_steps))
    if video_steps:
        from swarm_rl.video import record_episode, write_video

        env = make_env(name, **{**options, "max_steps": video_steps}, num_envs=1, seed=train.seed + 3)
        episode = record_episode(policy, env, max_steps=video_steps, stride=1,
                                 rod_length_um=env.params.rod_length_um)
        write_video(episode.frames, Path(run_dir) / "video.mp4", fps=10)
        out["video_frames"] = len(episode.frames)
    return out


def policy_run(study_dir: str | os.PathLike, run: str | os.PathLike | None, *, task,
               make_env: Callable, model_factory: Callable | None, train, n_agents: int,
               episode_length: int, eval_steps: int, sweep, retrain: Sequence[int] = (),
               env_options: Mapping[str, Any] | None = None) -> Path:
    """The run directory of a study's policy: ``run`` if given, else one trained by ``train_run``
    at ``n_agents`` robots into ``<study_dir>/policy`` (resumed if it exists), through
    ``swarm_rl.sweep.run_study`` with ``sweep`` (a ``SweepConfig``).

    ``retrain``: swarm sizes at which a policy is also trained, into ``retrained-n<N>``, in the
    same sweep (their failures are left to the caller, which skips runs without a checkpoint).
    ``episode_length``: actions per training episode; ``eval_steps``: actions of the one
    evaluation episode after each training; ``env_options``: further options of the training
    envs (e.g. transport's ``success``). Raises RuntimeError if training the policy failed.
    """
    from swarm_rl.sweep import RunSpec, run_study

    def spec(name: str, n: int) -> RunSpec:
        return RunSpec(name, train_run, dict(
            task=task, make_env=make_env, model_factory=model_factory,
            train=dataclasses.replace(train, progress=False), n_agents=n,
            env_options={"max_steps": episode_length, **(env_options or {})}, eval_episodes=1,
            eval_steps=eval_steps, eval_envs=1))

    specs = ([] if run is not None else [spec("policy", n_agents)])
    specs += [spec(f"retrained-n{n}", n) for n in retrain]
    rows = run_study(specs, study_dir, sweep) if specs else []
    failed = [r for r in rows if r["name"] == "policy" and r["status"] != "ok"]
    if failed:
        raise RuntimeError(f"training the policy failed: {failed[0]['error']}")
    return Path(run) if run is not None else Path(study_dir) / "policy"


def episode_curve(history: Sequence[Mapping[str, float]], metric: str, episode_length: int,
                  envs: int) -> list[float]:
    """Per-episode mean of ``rollout/<metric>`` from the training history (one row per update,
    with the cumulative ``frames``): an update's batch of ``envs`` envs covers env steps
    ``[(frames - batch) / envs, frames / envs)``, and is assigned to the episode its first step
    belongs to (episodes of fixed length, all envs in step, as in rotation training).
    Transport episodes end early on success; there the index is nominal (episode_length
    actions per env), i.e. a training-time axis."""
    if episode_length < 1 or envs < 1:
        raise ValueError(f"episode_length and envs must be >= 1, got {episode_length}, {envs}")
    sums: dict[int, list[float]] = {}
    prev = 0
    for row in history:
        frames = int(row["frames"])
        value = row.get(f"rollout/{metric}")
        start = prev / envs
        prev = frames
        if value is None or not math.isfinite(value):
            continue
        sums.setdefault(int(start // episode_length), []).append(float(value))
    if not sums:
        return []
    last = max(sums)
    return [float(np.mean(sums[e])) if e in sums else math.nan for e in range(last + 1)]


def curve_milestones(curve: Sequence[float], *, onset_fraction: float = 0.25,
                     final_fraction: float = 0.1, window: int = 3) -> dict[str, float]:
    """Final level (mean of the last ``final_fraction`` of the episodes, at least one) and the
    first episode at which the curve, smoothed over ``window`` episodes, reaches
    ``onset_fraction`` (onset) and 90% of it; NaN where never reached."""
    values = np.asarray([v for v in curve], dtype=np.float64)
    if values.size == 0 or not np.isfinite(values).any():
        return {"final": math.nan, "episodes_to_onset": math.nan, "episodes_to_90": math.nan}
    values = np.where(np.isfinite(values), values, np.nanmean(values))
    k = max(1, int(round(final_fraction * values.size)))
    final = float(values[-k:].mean())
    w = max(1, min(window, values.size))
    smooth = np.convolve(values, np.ones(w) / w, mode="valid")  # smooth[i] = mean(values[i:i+w])

    def first(level: float) -> float:
        hit = np.flatnonzero(smooth >= level)
        return float(hit[0] + w - 1) if hit.size and final > 0 else math.nan

    return {"final": final, "episodes_to_onset": first(onset_fraction * final),
            "episodes_to_90": first(0.9 * final)}


# ------------------------------------------------------------------------------ evaluations
def spread(values: Sequence[float]) -> dict[str, float]:
    """Mean, standard deviation, standard error and count of finite values."""
    v = np.asarray([x for x in values if math.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return {"mean": math.nan, "std": math.nan, "sem": math.nan, "n": 0}
    std = float(v.std(ddof=1)) if v.size > 1 else 0.0
    return {"mean": float(v.mean()), "std": std, "sem": std / math.sqrt(v.size), "n": int(v.size)}


def rod_position_profile(policy, env, *, steps: int, bins: int = 10,
                         rod_length_um: float | None = None) -> dict[str, float]:
    """Where the robots touching the rod sit along it, over ``steps`` actions of the batched
    ``env``: a histogram of the signed positions along the rod axis in ``bins`` equal bins over
    [-L/2, L/2] (``pos_bin<i>``, fractions of the touching robot-steps), ``end_fraction`` (share
    in the outer quarters, |s| > L/4) and ``side_imbalance`` (mean over steps of
    |n(s > 0) - n(s < 0)| / n touching: 0 for a swarm split evenly between the two halves, 1
    for all on one half). The paper's counterfactual strategy: two clusters at opposite ends."""
    from swarm_rl.monitoring import positions_along_rod

    length = rod_length_um or getattr(getattr(env, "params", None), "rod_length_um", 96.0)
    half = length / 2.0
    counts = np.zeros(bins)
    imbalance = []
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        td = env.reset()
        for _ in range(steps):
            td = policy(td)
            trans, td = env.step_and_maybe_reset(td)
            for b in range(env.batch_size.numel()):
                s = positions_along_rod(trans[b : b + 1])
                if s is None or s.numel() == 0:
                    continue
                s = s.double().numpy()
                counts += np.histogram(np.clip(s, -half, half), bins=bins, range=(-half, half))[0]
                imbalance.append(abs(int((s > 0).sum()) - int((s < 0).sum())) / s.size)
    total = counts.sum()
    frac = counts / total if total else np.full(bins, math.nan)
    centres = (np.arange(bins) + 0.5) / bins * length - half
    out = {f"pos_bin{i}": float(f) for i, f in enumerate(frac)}
    out["end_fraction"] = float(frac[np.abs(centres) > half / 2].sum()) if total else math.nan
    out["side_imbalance"] = float(np.mean(imbalance)) if imbalance else math.nan
    out["touching_robot_steps"] = float(total)
    return out


def malfunction_sweep(policy, make_eval_env: Callable[[float, int], Any], fractions: Sequence[float],
                      *, episodes: int, max_steps: int, seed: int = 0) -> list[dict]:
    """Evaluate ``policy`` at each malfunction fraction p: ``make_eval_env(p, seed)`` builds the
    env with p of the robots' actions replaced by random ones anew every step (the recipe
    injects ``MalfunctionTransform``). Rows: ``fraction``; spreads over episodes of rod
    ``abs_omega`` (mean |dphi| per action) and ``net_omega`` (|net rotation| per action);
    ``normalised`` / ``net_normalised`` (over the p = 0 mean, else the first fraction's) with
    ``_std``/``_sem`` over episodes; ``above_random`` / ``net_above_random`` (with p = 0 and 1
    among the fractions: (x(p) - x(1)) / (x(0) - x(1)), the share above the random policy's
    floor); ``action_changed`` (measured share of robot-steps whose
    applied action differs from the policy's: 3/4 p for uniform random actions over 4) and
    ``robots`` (present per step)."""
    from swarm_rl.evaluation import evaluate

    rows = []
    for p in fractions:
        result = evaluate(policy, make_eval_env(float(p), seed), episodes=episodes, max_steps=max_steps)
        rows.append({"fraction": float(p), **_episode_stats(result.episodes)})
    rows = _normalise(rows, "fraction", 0.0)
    # Above the all-random floor: p = 1 is the random policy, whose |dphi| is not 0 (random
    # pushes and the rod's own diffusion); 0 there by construction, 1 at p = 0.
    ends = {r["fraction"]: r for r in rows if r["fraction"] in (0.0, 1.0)}
    for name, prefix in (("abs_omega", ""), ("net_omega", "net_")):
        if len(ends) == 2:
            lo, hi = ends[1.0][f"{name}_mean"], ends[0.0][f"{name}_mean"]
            for r in rows:
                r[f"{prefix}above_random"] = (r[f"{name}_mean"] - lo) / (hi - lo) if hi != lo else math.nan
    return rows


def size_sweep(policy, make_eval_env: Callable[[int, int], Any], sizes: Sequence[int], *,
               reference_size: int, episodes: int, max_steps: int, seed: int = 0) -> list[dict]:
    """Evaluate ``policy`` at each swarm size N (``make_eval_env(N, seed)``), without
    retraining. Rows as :func:`malfunction_sweep`'s with ``n_agents`` and normalised to the
    ``reference_size`` row (the training size; else the first), plus ``touch_fraction``,
    ``touching`` (robots touching the rod per step) and ``rod_distance`` (um)."""
    from swarm_rl.evaluation import evaluate

    rows = []
    for n in sizes:
        result = evaluate(policy, make_eval_env(int(n), seed), episodes=episodes, max_steps=max_steps)
        row = {"n_agents": int(n), **_episode_stats(result.episodes)}
        row["touching"] = row["touch_fraction"] * row["robots"]
        rows.append(row)
    return _normalise(rows, "n_agents", reference_size)


def _episode_stats(episodes: Sequence[Mapping[str, float]]) -> dict:
    out: dict[str, Any] = {}
    for name in ("abs_omega", "net_omega"):
        values = [e.get(name, math.nan) for e in episodes]
        out[f"_{name}"] = values  # per episode, consumed by _normalise
        out.update({f"{name}_{k}": v for k, v in spread(values).items()})
    for name in ("action_changed", "robots", "touch_fraction", "rod_distance"):
        out[name] = spread([e.get(name, math.nan) for e in episodes])["mean"]
    return out


def _normalise(rows: list[dict], key: str, reference) -> list[dict]:
    ref = next((r for r in rows if r[key] == reference), rows[0] if rows else None)
    for name, prefix in (("abs_omega", ""), ("net_omega", "net_")):
        base = ref[f"{name}_mean"] if ref else math.nan
        for r in rows:
            per_episode = r[f"_{name}"]
            s = spread([v / base for v in per_episode] if base and base > 0 else [])
            r.update({f"{prefix}normalised": s["mean"], f"{prefix}normalised_std": s["std"],
                      f"{prefix}normalised_sem": s["sem"]})
    for r in rows:
        r.pop("_abs_omega")
        r.pop("_net_omega")
        r["normalised_to"] = ref[key]
    return rows


# ------------------------------------------------------------------------------ transport
def collinear_start(td: TensorDictBase, distance_um: float = 50.0) -> TensorDictBase:
    """The start of Fig. S11: the target on the rod's own axis, ``distance_um`` beyond its
    centre, with the rod's orientation (a copy of the reset ``td``'s state)."""
    td = td.clone()
    rods = td.get(K.RODS)  # [B, R, 3]
    phi = rods[:, 0, 2]
    target = torch.stack([rods[:, 0, 0] + distance_um * phi.cos(),
                          rods[:, 0, 1] + distance_um * phi.sin(), phi], -1)
    td.set(K.TARGET, target.to(rods.dtype))
    return td


def fixed_start_rollouts(policy, env, start: TensorDictBase, *, episodes: int, max_steps: int,
                         seed_offset: int = 0) -> tuple[list[np.ndarray], list[dict]]:
    """``episodes`` transport episodes all from env 0 of ``start`` (a reset TensorDict holding
    the state), run B at a time with each env's own noise. Returns per episode the trajectory
    [T + 1, 2] of (rod-target centre distance um, angle difference deg in [0, 90]) and a row
    with ``success``, ``length``."""
    B = env.batch_size.numel()
    trajectories, rows = [], []
    state = start.get(K.STATE)[:1].expand(B).clone()
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        while len(rows) < episodes:
            td = env.reset(env.reset().set(K.STATE, state.clone()), set_state=True)
            active = torch.ones(B, dtype=torch.bool)
            paths = [[p] for p in _distance_angle(td)]  # per env: the start, then each step
            success = torch.zeros(B, dtype=torch.bool)
            length = torch.zeros(B, dtype=torch.int64)
            for _ in range(max_steps):
                td = env.step(policy(td))
                length += active.long()
                nxt = td.get("next")
                for b, p in enumerate(_distance_angle(nxt)):
                    if active[b]:
                        paths[b].append(p)
                succ = nxt.get(K.SUCCESS).reshape(B)
                success |= succ & active
                active &= ~nxt.get("done").reshape(B)
                td = step_mdp(td)
                if not active.any():
                    break
            for b in range(min(B, episodes - len(rows))):
                trajectories.append(np.asarray(paths[b]))
                rows.append({"success": float(success[b]), "length": float(length[b])})
    return trajectories, rows


def _distance_angle(td: TensorDictBase) -> list[tuple[float, float]]:
    rods, target = td.get(K.RODS)[:, 0].double(), td.get(K.TARGET).double()  # [B, 3], [B, 3]
    dist = torch.linalg.vector_norm(rods[:, :2] - target[:, :2], dim=-1)
    dangle = torch.rad2deg(((rods[:, 2] - target[:, 2] + math.pi / 2) % math.pi - math.pi / 2).abs())
    return list(zip(dist.tolist(), dangle.tolist()))


def density_map(trajectories: Sequence[np.ndarray], *, max_distance_um: float = 70.0,
                distance_bins: int = 35, angle_bins: int = 18) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fig. 5E: visits of the (centre distance, angle difference) plane over all steps of all
    trajectories: counts [distance_bins, angle_bins] normalised to sum 1, and the bin edges."""
    points = np.concatenate([np.asarray(t).reshape(-1, 2) for t in trajectories])
    hist, d_edges, a_edges = np.histogram2d(
        np.clip(points[:, 0], 0, max_distance_um - 1e-9), points[:, 1],
        bins=(distance_bins, angle_bins), range=((0, max_distance_um), (0, 90.0)))
    return hist / max(hist.sum(), 1), d_edges, a_edges


def success_within(times_to_success: Sequence[float], budgets: Sequence[int]) -> list[dict]:
    """Success rate within each action budget from per-episode times to success (NaN = failed
    within the evaluation's own bound, which must be >= every budget)."""
    t = np.asarray(times_to_success, dtype=np.float64)
    return [{"budget": int(b), "success_rate": float(np.mean(np.nan_to_num(t, nan=np.inf) <= b))}
            for b in budgets]


def group_spread(rows: Sequence[Mapping[str, Any]], by: str, metrics: Sequence[str]) -> list[dict]:
    """One row per value of ``by`` (first-seen order) with ``<metric>_mean``, ``_std``, ``_n``
    of each metric over the rows of that group (e.g. over seeds); failed runs lacking a metric
    are left out of it."""
    groups: dict[Any, list] = {}
    for row in rows:
        groups.setdefault(row.get(by), []).append(row)
    out = []
    for key, members in groups.items():
        agg: dict[str, Any] = {by: key, "runs": len(members)}
        for m in metrics:
            vals = [float(r[m]) for r in members if isinstance(r.get(m), (int, float))]
            s = spread(vals)
            agg.update({f"{m}_mean": s["mean"], f"{m}_std": s["std"], f"{m}_n": s["n"]})
        out.append(agg)
    return out


def read_curve(path: str | os.PathLike, metric: str) -> list[float]:
    """A run's ``curve.csv`` (written by :func:`train_run`) as a list."""
    import csv

    with open(path) as f:
        return [float(row[metric]) for row in csv.DictReader(f)]


def mean_curve(curves: Sequence[Sequence[float]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Episode-wise mean and standard deviation over curves (seeds), up to the shortest:
    (episodes, mean, std)."""
    n = min((len(c) for c in curves), default=0)
    stack = np.asarray([list(c)[:n] for c in curves], dtype=np.float64).reshape(len(curves), n)
    std = stack.std(0, ddof=1) if len(curves) > 1 else np.zeros(n)
    return np.arange(n), stack.mean(0), std


# ------------------------------------------------------------------------------ outputs
def _pyplot():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    return plt


def plot_lines(path: str | os.PathLike, series: Mapping[str, tuple], *, xlabel: str, ylabel: str,
               title: str = "", reference: tuple | None = None, logx: bool = False) -> Path | None:
    """A PNG of lines with spread bands: ``series[label] = (x, mean, spread)`` (spread None: no
    band); ``reference = (x, y, label)`` is drawn dashed (the paper's values). Returns the
    path, or None when matplotlib (the ``plots`` extra) is not installed."""
    plt = _pyplot()
    if plt is None:
        return None
    fig, ax = plt.subplots(figsize=(6, 4))
    for label, (x, mean, err) in series.items():
        x, mean = np.asarray(x, float), np.asarray(mean, float)
        ax.plot(x, mean, marker="o", ms=3, label=label)
        if err is not None:
            err = np.asarray(err, float)
            ax.fill_between(x, mean - err, mean + err, alpha=0.25)
    if reference is not None:
        ax.plot(reference[0], reference[1], "k--", marker="s", ms=4, label=reference[2])
    if logx:
        ax.set_xscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def plot_density(path: str | os.PathLike, maps: Mapping[str, tuple], *, title: str = "") -> Path | None:
    """PNG of density maps side by side: ``maps[label] = (hist, d_edges, a_edges)``; None
    without matplotlib."""
    plt = _pyplot()
    if plt is None:
        return None
    fig, axes = plt.subplots(1, len(maps), figsize=(5 * len(maps), 4), squeeze=False)
    for ax, (label, (hist, d_edges, a_edges)) in zip(axes[0], maps.items()):
        im = ax.pcolormesh(d_edges, a_edges, np.log10(hist.T + 1e-5), shading="auto", cmap="viridis")
        ax.set_xlabel("rod-target centre distance (um)")
        ax.set_ylabel("angle difference (deg)")
        ax.set_title(label)
        fig.colorbar(im, ax=ax, label="log10 visit fraction")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def log_study_scalars(study_dir: str | os.PathLike, tag: str, points: Sequence[tuple[int, float]]) -> None:
    """TensorBoard scalars of a study's figure (``tag`` at integer steps, e.g. the swarm size or
    the malfunction percentage) into ``study_dir/tb``."""
    from swarm_rl.monitoring import RunLogger

    logger = RunLogger(study_dir)
    try:
        for step, value in points:
            logger.scalars(tag.rsplit("/", 1)[0], {tag.rsplit("/", 1)[-1]: value}, int(step))
    finally:
        logger.close()


class _NanForMissing(dict):
    def __missing__(self, key):
        return float("nan")


def print_rows(rows: Sequence[Mapping], line: str) -> None:
    """Print one line per row: ``line`` is a ``str.format`` template over the row's keys (a key
    the row lacks reads as nan), e.g. ``"N={n_agents}: |omega| {abs_omega_mean:.4g}"``."""
    for row in rows:
        print(line.format_map(_NanForMissing(row)))


def outputs_line(csv_path: str | os.PathLike, png: Path | None) -> str:
    """The line a study recipe prints last: its main CSV and its PNG, or how to get the PNG."""
    return f"{csv_path}" + (f", {png}" if png else " (no PNG: pip install 'swarm-rl[plots]')")
