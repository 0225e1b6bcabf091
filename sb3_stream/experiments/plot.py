"""
Paper-style plots of a sweep's results.

``python -m sb3_stream.experiments.plot --results DIR --out OUT [--points 100] [--final-fraction 0.1]
[--zero-if-any-diverged] [--envs ...] [--configs ...]``

Reads every run folder ``DIR/<config>/<env>/seed_<s>/`` written by :mod:`sb3_stream.experiments.sweep`
(``spec.json``, ``episodes.csv``, ``DONE`` / ``error.txt``) and writes to ``OUT``:

- ``curves_<env>.png|pdf``: mean episodic return against environment steps, one line per config, the
  shaded band a two-sided 90% confidence interval over seeds from the **t-distribution**
  (``mean ± t₀.₉₅,ₙ₋₁ · s/√n``; no band with one seed); ``curves.png|pdf`` has all envs. A run's curve
  at step ``x`` is the mean return of its episodes that ended in the bin ``(x − Δ, x]`` (Δ = budget /
  ``points``), carried forward over bins without an episode; a diverged or failed run's curve stops
  where its log stops;
- ``stream_barrier.png|pdf``: final return per config and env as bars (the paper's Figure 2), with
  the 90% t-interval as error bars. A run's final return is the mean return of its episodes in the
  last ``final_fraction`` of the budget (its last episode if none ended there); **a diverged or failed
  run counts as 0**. With ``--zero-if-any-diverged`` a config whose runs diverged at least once is
  shown as 0 altogether, as the paper's Figure 2 does ("shown as zero if some of the runs diverged");
  bars of configs with diverged runs carry a ``†k`` mark (k runs diverged or failed);
- ``final_returns.csv`` and ``final_returns.md``: the table of final returns (mean, 90% CI, std,
  number of runs by status).

Runs still in progress (no ``DONE``, no ``error.txt``) appear in the curves but not in the final
returns (their count is in the table's ``running`` column).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sb3_stream.experiments.callbacks import EPISODES_FILE
from sb3_stream.experiments.sweep import SPEC_FILE, run_status

CONFIDENCE = 0.90


@dataclass
class RunResult:
    """One run read back from its folder."""

    config: str
    env_id: str
    seed: int
    order: int
    n_timesteps: int
    status: str
    timesteps: np.ndarray = field(repr=False)
    returns: np.ndarray = field(repr=False)

    @property
    def finished(self) -> bool:
        """Done, diverged or failed (not still running / interrupted)."""
        return self.status in ("done", "diverged", "failed")

    @property
    def broken(self) -> bool:
        """Diverged or failed: its final return counts as 0."""
        return self.status in ("diverged", "failed")

    @property
    def budget(self) -> int:
        """The run's step budget (its last logged step if the spec does not say)."""
        if self.n_timesteps > 0:
            return self.n_timesteps
        return int(self.timesteps[-1]) if len(self.timesteps) else 0


def _read_episodes(path: Path) -> tuple[np.ndarray, np.ndarray]:
    if not path.is_file():
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    data = np.genfromtxt(path, delimiter=",", names=True, dtype=None, encoding=None)
    data = np.atleast_1d(data)
    if data.size == 0 or data.dtype.names is None:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    return np.asarray(data["timesteps"], dtype=np.int64), np.asarray(data["r"], dtype=np.float64)


def load_results(results: str | Path) -> list[RunResult]:
    """Every run folder (one holding ``spec.json``) below ``results``, sorted by config order, env, seed."""
    runs = []
    for spec_file in sorted(Path(results).glob(f"*/*/seed_*/{SPEC_FILE}")):
        spec = json.loads(spec_file.read_text())
        run_dir = spec_file.parent
        status = run_status(run_dir)
        timesteps, returns = _read_episodes(run_dir / EPISODES_FILE)
        if spec.get("n_timesteps", -1) <= 0 and (run_dir / "DONE").is_file():
            done = json.loads((run_dir / "DONE").read_text())
            spec["n_timesteps"] = int(done.get("timesteps", -1))
        runs.append(
            RunResult(
                config=spec["config"],
                env_id=spec["env_id"],
                seed=int(spec["seed"]),
                order=int(spec.get("order", 0)),
                n_timesteps=int(spec.get("n_timesteps", -1)),
                status="running" if status in ("interrupted", "new") else status,
                timesteps=timesteps,
                returns=returns,
            )
        )
    runs.sort(key=lambda r: (r.order, r.config, r.env_id, r.seed))
    return runs


def t_interval(values: np.ndarray, confidence: float = CONFIDENCE) -> tuple[float, float, float]:
    """
    Mean and two-sided t-distribution confidence interval of ``values`` (NaNs ignored).

    :return: ``(mean, low, high)``; the interval is the mean itself for fewer than 2 values
    """
    from scipy import stats

    values = np.asarray(values, dtype=np.float64)
    values = values[np.isfinite(values)]
    if len(values) == 0:
        return math.nan, math.nan, math.nan
    mean = float(values.mean())
    if len(values) < 2:
        return mean, mean, mean
    half = float(stats.t.ppf(0.5 + confidence / 2, len(values) - 1) * values.std(ddof=1) / math.sqrt(len(values)))
    return mean, mean - half, mean + half


def binned_curve(run: RunResult, grid: np.ndarray) -> np.ndarray:
    """
    The run's return at each step of ``grid``: mean return of the episodes that ended in
    ``(grid[k-1], grid[k]]``, carried forward over empty bins; NaN before the first episode and after
    the last logged step of a run that did not finish normally.
    """
    out = np.full(len(grid), np.nan)
    if len(run.timesteps) == 0:
        return out
    edges = np.concatenate([[-np.inf], grid])
    index = np.searchsorted(edges, run.timesteps, side="left") - 1
    last = np.nan
    for k in range(len(grid)):
        in_bin = run.returns[index == k]
        if len(in_bin):
            last = float(in_bin.mean())
        out[k] = last
    if run.status != "done":
        out[grid > run.timesteps[-1]] = np.nan
    return out


def final_return(run: RunResult, final_fraction: float) -> float:
    """Mean return of the episodes in the last ``final_fraction`` of the budget; 0 if diverged / failed."""
    if run.broken:
        return 0.0
    if len(run.returns) == 0:
        return math.nan
    start = run.budget * (1.0 - final_fraction)
    last = run.returns[run.timesteps > start]
    return float(last.mean()) if len(last) else float(run.returns[-1])


@dataclass
class FinalRow:
    """One row of the final-return table."""

    env_id: str
    config: str
    n_runs: int
    done: int
    diverged: int
    failed: int
    running: int
    mean: float
    ci_low: float
    ci_high: float
    std: float


def final_table(
    runs: Sequence[RunResult], final_fraction: float = 0.1, zero_if_any_diverged: bool = False
) -> list[FinalRow]:
    """The final-return table over the finished runs of each (env, config)."""
    rows = []
    for env_id in _ordered(r.env_id for r in runs):
        for config in _ordered(r.config for r in runs if r.env_id == env_id):
            group = [r for r in runs if r.env_id == env_id and r.config == config]
            finished = [r for r in group if r.finished]
            values = np.array([final_return(r, final_fraction) for r in finished])
            n_broken = sum(r.broken for r in finished)
            if zero_if_any_diverged and n_broken:
                values = np.zeros(len(finished))
            mean, low, high = t_interval(values)
            finite = values[np.isfinite(values)]
            rows.append(
                FinalRow(
                    env_id=env_id,
                    config=config,
                    n_runs=len(group),
                    done=sum(r.status == "done" for r in group),
                    diverged=sum(r.status == "diverged" for r in group),
                    failed=sum(r.status == "failed" for r in group),
                    running=sum(not r.finished for r in group),
                    mean=mean,
                    ci_low=low,
                    ci_high=high,
                    std=float(finite.std(ddof=1)) if len(finite) > 1 else (0.0 if len(finite) else math.nan),
                )
            )
    return rows


def _ordered(items: object) -> list[str]:
    seen: dict[str, None] = {}
    for item in items:  # type: ignore[attr-defined]
        seen.setdefault(item, None)
    return list(seen)


def _fmt(value: float) -> str:
    return "nan" if not math.isfinite(value) else f"{value:.2f}"


def write_tables(rows: Sequence[FinalRow], out: Path) -> tuple[Path, Path]:
    """Write ``final_returns.csv`` and ``final_returns.md``."""
    import csv

    csv_path, md_path = out / "final_returns.csv", out / "final_returns.md"
    columns = [
        "env_id",
        "config",
        "n_runs",
        "done",
        "diverged",
        "failed",
        "running",
        "mean",
        "ci_low",
        "ci_high",
        "std",
    ]
    with csv_path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(columns)
        for row in rows:
            writer.writerow([getattr(row, c) for c in columns])
    lines = [
        "| env | config | final return (mean) | 90% CI (t) | runs | diverged | failed |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for row in rows:
        lines.append(
            f"| {row.env_id} | {row.config} | {_fmt(row.mean)} | [{_fmt(row.ci_low)}, {_fmt(row.ci_high)}] | "
            f"{row.n_runs} | {row.diverged} | {row.failed} |"
        )
    md_path.write_text("\n".join(lines) + "\n")
    return csv_path, md_path


def _colors(configs: Sequence[str]) -> dict[str, tuple[float, float, float, float]]:
    import matplotlib

    cmap = matplotlib.colormaps["tab10" if len(configs) <= 10 else "tab20"]
    return {config: cmap(i % cmap.N) for i, config in enumerate(configs)}


def _save(fig: object, out: Path, stem: str) -> list[Path]:
    paths = [out / f"{stem}.png", out / f"{stem}.pdf"]
    for path in paths:
        fig.savefig(path, bbox_inches="tight", dpi=150)  # type: ignore[attr-defined]
    return paths


def plot_curves(runs: Sequence[RunResult], out: Path, points: int = 100) -> list[Path]:
    """Learning curves (mean return ± 90% t-interval over seeds vs steps): one figure per env and one with all."""
    import matplotlib.pyplot as plt

    configs = _ordered(r.config for r in runs)
    colors = _colors(configs)
    envs = _ordered(r.env_id for r in runs)
    written: list[Path] = []
    n_cols = min(len(envs), 4)
    n_rows = math.ceil(len(envs) / n_cols)
    grid_fig, grid_axes = plt.subplots(n_rows, n_cols, figsize=(4.2 * n_cols, 3.2 * n_rows), squeeze=False)
    for index, env_id in enumerate(envs):
        env_runs = [r for r in runs if r.env_id == env_id]
        budget = max(r.budget for r in env_runs) or 1
        grid = np.linspace(budget / points, budget, points)
        single_fig, single_ax = plt.subplots(figsize=(5.0, 3.6))
        for ax in (single_ax, grid_axes[index // n_cols][index % n_cols]):
            for config in configs:
                group = [r for r in env_runs if r.config == config]
                if not group:
                    continue
                curves = np.array([binned_curve(r, grid) for r in group])
                stats = np.array([t_interval(curves[:, k]) for k in range(len(grid))])
                if not np.isfinite(stats[:, 0]).any():
                    continue
                label = f"{config} (n={len(group)})"
                ax.plot(grid, stats[:, 0], color=colors[config], label=label, linewidth=1.5)
                ax.fill_between(grid, stats[:, 1], stats[:, 2], color=colors[config], alpha=0.2, linewidth=0)
            ax.set_title(env_id)
            ax.set_xlabel("environment steps")
            ax.set_ylabel("average episodic return")
            ax.grid(alpha=0.3)
        single_ax.legend(fontsize=7, frameon=False)
        written += _save(single_fig, out, f"curves_{env_id.replace('/', '-')}")
        plt.close(single_fig)
    for index in range(len(envs), n_rows * n_cols):
        grid_axes[index // n_cols][index % n_cols].set_visible(False)
    handles: list[Any] = []
    labels: list[str] = []
    for ax in grid_axes.flat:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            name = label.rsplit(" (n=", 1)[0]
            if name not in [lab.rsplit(" (n=", 1)[0] for lab in labels]:
                handles.append(handle)
                labels.append(label)
    grid_fig.suptitle(f"Learning curves (mean, shaded {int(CONFIDENCE * 100)}% t-interval over seeds)")
    grid_fig.tight_layout()
    if handles:  # (none when every run failed before its first episode)
        grid_fig.legend(
            handles,
            [lab.rsplit(" (n=", 1)[0] for lab in labels],
            loc="upper center",
            bbox_to_anchor=(0.5, 0.0),
            ncol=min(len(labels), 6),
            frameon=False,
        )
    written += _save(grid_fig, out, "curves")
    plt.close(grid_fig)
    return written


def plot_final_bars(rows: Sequence[FinalRow], out: Path) -> list[Path]:
    """The stream-barrier bar chart: final return per config, one panel per env (paper Figure 2)."""
    import matplotlib.pyplot as plt

    envs = _ordered(r.env_id for r in rows)
    configs = _ordered(r.config for r in rows)
    colors = _colors(configs)
    n_cols = min(len(envs), 4)
    n_rows = math.ceil(len(envs) / n_cols)
    fig, axes = plt.subplots(
        n_rows, n_cols, figsize=(max(3.0, 0.55 * len(configs) + 1.5) * n_cols, 3.4 * n_rows), squeeze=False
    )
    for index, env_id in enumerate(envs):
        ax = axes[index // n_cols][index % n_cols]
        env_rows = [r for r in rows if r.env_id == env_id]
        for x, row in enumerate(env_rows):
            mean = row.mean if math.isfinite(row.mean) else 0.0
            low = row.ci_low if math.isfinite(row.ci_low) else mean
            high = row.ci_high if math.isfinite(row.ci_high) else mean
            ax.bar(x, mean, color=colors[row.config], yerr=[[mean - low], [high - mean]], capsize=3, label=row.config)
            broken = row.diverged + row.failed
            if broken:
                ax.annotate(f"†{broken}", (x, mean), ha="center", va="bottom", fontsize=8, color="black")
        ax.set_xticks(range(len(env_rows)))
        ax.set_xticklabels([r.config for r in env_rows], rotation=45, ha="right", fontsize=8)
        ax.set_title(env_id)
        ax.set_ylabel("final average return")
        ax.axhline(0.0, color="black", linewidth=0.5)
        ax.grid(axis="y", alpha=0.3)
    for index in range(len(envs), n_rows * n_cols):
        axes[index // n_cols][index % n_cols].set_visible(False)
    fig.suptitle(
        f"Final return (mean, {int(CONFIDENCE * 100)}% t-interval)\n†k: k runs diverged or failed (counted as 0)",
        fontsize=10,
    )
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    paths = _save(fig, out, "stream_barrier")
    plt.close(fig)
    return paths


def make_plots(
    results: str | Path,
    out: str | Path,
    points: int = 100,
    final_fraction: float = 0.1,
    zero_if_any_diverged: bool = False,
    envs: Sequence[str] | None = None,
    configs: Sequence[str] | None = None,
) -> dict[str, list[Path]]:
    """
    Draw every figure and table of a results folder (see the module docstring).

    :return: the written files by kind (``"curves"``, ``"bars"``, ``"tables"``)
    """
    import matplotlib

    matplotlib.use("Agg")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    runs = load_results(results)
    if envs:
        runs = [r for r in runs if r.env_id in envs]
    if configs:
        runs = [r for r in runs if r.config in configs]
    if not runs:
        raise FileNotFoundError(f"no sweep runs (*/*/seed_*/{SPEC_FILE}) found in {results}")
    rows = final_table(runs, final_fraction=final_fraction, zero_if_any_diverged=zero_if_any_diverged)
    return {
        "curves": plot_curves(runs, out, points=points),
        "bars": plot_final_bars(rows, out),
        "tables": list(write_tables(rows, out)),
    }


def main(argv: Sequence[str] | None = None) -> int:
    """Command line of the plotter (see the module docstring)."""
    parser = argparse.ArgumentParser(prog="python -m sb3_stream.experiments.plot", description=__doc__.split("\n\n")[0])
    parser.add_argument("--results", required=True, help="results folder of a sweep")
    parser.add_argument("--out", required=True, help="folder for the figures and tables")
    parser.add_argument("--points", type=int, default=100, help="points per learning curve")
    parser.add_argument("--final-fraction", type=float, default=0.1, help="fraction of the budget for the final return")
    parser.add_argument(
        "--zero-if-any-diverged", action="store_true", help="paper Fig. 2: a config with a diverged run is 0"
    )
    parser.add_argument("--envs", nargs="+", default=None, help="only these env ids")
    parser.add_argument("--configs", nargs="+", default=None, help="only these configs")
    args = parser.parse_args(argv)
    if not 0.0 < args.final_fraction <= 1.0:
        parser.error("--final-fraction must be in (0, 1]")
    written = make_plots(
        args.results,
        args.out,
        points=args.points,
        final_fraction=args.final_fraction,
        zero_if_any_diverged=args.zero_if_any_diverged,
        envs=args.envs,
        configs=args.configs,
    )
    for kind, paths in written.items():
        for path in paths:
            print(f"{kind}: {path}")
    print((Path(args.out) / "final_returns.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
