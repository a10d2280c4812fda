"""Combine a study's outputs over policies (training seeds): robustness or scalability study
directories, one per policy, into the mean and spread over the policies at every point.

    python recipes/robustness.py paper --run runs/studies/rotation-default-seed0 \
        --study-dir runs/studies/robustness-seed0
    ...                                  (the same for seeds 1 and 2)
    python recipes/over_seeds.py runs/studies/robustness-seed0 runs/studies/robustness-seed1 \
        runs/studies/robustness-seed2 --out runs/studies/robustness-over-seeds

Reads each directory's ``robustness.csv`` or ``scalability.csv`` (all of one kind), and writes
``<out>/<kind>.csv``: one row per malfunction fraction or swarm size (and, for scalability,
per retrained / not retrained) with the mean, std and count over the policies of each
policy's normalised |omega| (``normalised``), normalised net rotation, |omega| (rad/action),
touching robots and robot-rod distance, plus ``<out>/<kind>.png`` with the ``plots`` extra.
Prints one line per point. The spread over policies is the seed-to-seed spread; each policy's
own row already carries its spread over episodes.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro

KINDS = {"robustness": ("fraction", "malfunction fraction", "performance / performance at p = 0"),
         "scalability": ("n_agents", "swarm size N", "|omega| / |omega| at the training size")}
"""Study kind -> (point column, x label, y label)."""
METRICS = ("normalised", "net_normalised", "abs_omega_mean", "touching", "touch_fraction",
           "rod_distance")
"""Columns combined over the policies (those a kind lacks are skipped)."""


@dataclass(frozen=True)
class OverSeedsConfig:
    """Combine one study's outputs over policies."""

    study_dirs: Annotated[tuple[Path, ...], tyro.conf.Positional]
    """Study directories of the same study, one per policy (at least 2)."""
    out: Path | None = None
    """Output directory; None = <first study dir>-over-seeds."""

    def __post_init__(self) -> None:
        if len(self.study_dirs) < 2:
            raise ValueError(f"give at least 2 study directories, got {len(self.study_dirs)}")


def read_study(study_dir: Path) -> tuple[str, list[dict]]:
    """(kind, rows) of one study directory, values as floats where they parse."""
    import csv

    found = [k for k in KINDS if (study_dir / f"{k}.csv").is_file()]
    if len(found) != 1:
        raise FileNotFoundError(f"{study_dir}: expected one of {', '.join(f'{k}.csv' for k in KINDS)}, "
                                f"found {found or 'none'}")
    rows = []
    with open(study_dir / f"{found[0]}.csv") as f:
        for row in csv.DictReader(f):
            rows.append({k: _number(v) for k, v in row.items()})
    if not rows:
        raise ValueError(f"{study_dir / (found[0] + '.csv')} has no rows")
    return found[0], rows


def _recipe(kind: str):
    """The study's recipe module (for its PAPER reference points)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(f"_recipe_{kind}", Path(__file__).with_name(f"{kind}.py"))
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses resolve their annotations through it
    spec.loader.exec_module(module)
    return module


def _number(text: str):
    try:
        return float(text)
    except ValueError:
        return {"True": True, "False": False}.get(text, text)


def combine(studies: list[tuple[str, list[dict]]]) -> tuple[str, list[dict]]:
    """(kind, rows over policies) from each study's (kind, rows); raises ValueError if the
    studies are of different kinds."""
    from swarm_rl.studies import group_spread

    kinds = {k for k, _ in studies}
    if len(kinds) != 1:
        raise ValueError(f"the study directories hold different studies: {sorted(kinds)}")
    kind = kinds.pop()
    point = KINDS[kind][0]
    rows = []
    for policy, (_, study_rows) in enumerate(studies):
        for r in study_rows:
            series = "retrained" if r.get("retrained") is True else "not retrained"
            rows.append({**r, "policy": policy, "key": (series, r[point])})
    present = [m for m in METRICS if any(isinstance(r.get(m), float) for r in rows)]
    out = []
    for agg in group_spread(rows, "key", present):
        series, x = agg.pop("key")
        out.append({point: x, **({"series": series} if kind == "scalability" else {}), **agg})
    return kind, sorted(out, key=lambda r: (r.get("series", ""), r[point]))


def run(cfg: OverSeedsConfig) -> list[dict]:
    """Read, combine, write the CSV and PNG, print; returns the combined rows."""
    from swarm_rl import studies
    from swarm_rl.sweep import write_rows

    kind, rows = combine([read_study(d) for d in cfg.study_dirs])
    point, xlabel, ylabel = KINDS[kind]
    out = cfg.out or cfg.study_dirs[0].with_name(cfg.study_dirs[0].name + "-over-seeds")
    csv_path = write_rows(rows, out / f"{kind}.csv")
    series = {}
    for name in sorted({r.get("series", "") for r in rows}):
        sel = [r for r in rows if r.get("series", "") == name]
        label = f"|omega|, mean +- std over {len(cfg.study_dirs)} policies" + (f" ({name})" if name else "")
        series[label] = ([r[point] for r in sel], [r["normalised_mean"] for r in sel],
                         [r["normalised_std"] for r in sel])
    png = studies.plot_lines(out / f"{kind}.png", series, xlabel=xlabel, ylabel=ylabel,
                             title=f"{kind.capitalize()} over policies", logx=kind == "scalability",
                             reference=(*_recipe(kind).PAPER, "paper"))
    head = f"{point}={{{point}:g}}" + (" ({series})" if kind == "scalability" else "")
    studies.print_rows(rows, head + ": normalised {normalised_mean:.3f} +- {normalised_std:.3f} "
                       "({normalised_n:g} policies), |omega| {abs_omega_mean_mean:.4g} "
                       "+- {abs_omega_mean_std:.2g}")
    print(studies.outputs_line(csv_path, png))
    return rows


def main(args: list[str] | None = None) -> list[dict]:
    """Parse the command line, then :func:`run`."""
    return run(tyro.cli(OverSeedsConfig, args=args, prog="over_seeds.py"))


if __name__ == "__main__":
    main()
