"""
One-command reproductions of the paper's experiments, with a report next to the paper's numbers.

``python -m sb3_stream.experiments.reproduce --suite mujoco|minatar|minatar_official|dmc|atari|stream_barrier|timeout
[--steps N] [--seeds K] [--results DIR] [--report-dir docs/reproduction] [--address ADDRESS] [--num-cpus N]
[--dry-run] [--report-only]``

A suite is a grid of the Ray sweep (:mod:`sb3_stream.experiments.sweep`: a private local Ray by default, one run per
core, resumable: re-running the command skips finished runs and resumes interrupted ones from their checkpoints).
After the sweep the learning curves (90% t-intervals over seeds) and the final-return table are drawn
(:mod:`sb3_stream.experiments.plot`) and ``<report-dir>/<suite>.md`` is written: per environment and algorithm the
budget, the seeds, the final return (the mean episode return over the last 10% of the steps, averaged over seeds)
with its 90% interval, the paper's value where the paper or the official repository gives one (with its source),
and the run times. ``--steps`` / ``--seeds`` scale a suite down (the defaults are the budgets this package reports;
the paper's are larger: 20M steps for MuJoCo and DM Control, 5M for MinAtar).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from sb3_stream.experiments.plot import FinalRow, final_table, load_results, make_plots
from sb3_stream.experiments.sweep import DONE_FILE, env_slug, expand_grid, run_sweep

#: Where a paper value comes from.
OFFICIAL_FIGURE = "read off the official repository's stream-barrier figure (approximate; at the paper's budget)"


@dataclass(frozen=True)
class Entry:
    """One algorithm on some environments within a suite."""

    config: str
    envs: tuple[str, ...]
    steps: int
    algo: str | None = None
    hyperparams: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Suite:
    """A set of entries, the paper's values for them and where the paper reports the experiment."""

    description: str
    entries: tuple[Entry, ...]
    seeds: int = 3
    #: (env id, algorithm) → (value, source)
    paper: dict[tuple[str, str], tuple[float, str]] = field(default_factory=dict)


_MUJOCO = ("Hopper-v4", "Walker2d-v4", "HalfCheetah-v4", "Ant-v4")
_MINATAR = tuple(f"MinAtar/{game}-v1" for game in ("Asterix", "Breakout", "Freeway", "Seaquest", "SpaceInvaders"))
_DMC = (
    "dm_control/cheetah-run-v0",
    "dm_control/walker-walk-v0",
    "dm_control/hopper-hop-v0",
    "dm_control/finger-spin-v0",
)

SUITES: dict[str, Suite] = {
    "mujoco": Suite(
        "Stream AC(λ) on MuJoCo Gym (paper Fig. 2 and 5: 20M steps, 30 seeds).",
        (
            Entry("stream_ac", _MUJOCO, 2_000_000),
            Entry("stream_ac-humanoid", ("Humanoid-v4",), 1_000_000, algo="stream_ac"),
        ),
        paper={
            ("Hopper-v4", "stream_ac"): (2173.0, OFFICIAL_FIGURE),
            ("Walker2d-v4", "stream_ac"): (4335.0, OFFICIAL_FIGURE),
        },
    ),
    "minatar": Suite(
        "Stream Q(λ) on the five MinAtar games; Stream AC(λ) and Stream SARSA(λ) on Breakout (paper Fig. 4, 13: 5M "
        "steps). The paper reports MinAtar only as learning curves; its text gives no final values, so the table has "
        "no paper column entries.",
        (
            Entry("stream_q", _MINATAR, 2_000_000),
            Entry("stream_ac", ("MinAtar/Breakout-v1",), 2_000_000),
            Entry("stream_sarsa", ("MinAtar/Breakout-v1",), 2_000_000),
        ),
    ),
    "dmc": Suite(
        "Stream AC(λ) on DM Control (paper Fig. 2, 5 and 12: 20M steps). Of these four tasks only cheetah-run has a "
        "value to compare with (read off the official repository's figure); the paper's text gives none for the "
        "others.",
        (Entry("stream_ac", _DMC, 1_000_000),),
        paper={("dm_control/cheetah-run-v0", "stream_ac"): (715.0, OFFICIAL_FIGURE)},
    ),
    "timeout": Suite(
        'Stream AC(λ) on Hopper-v4 with the two meanings of a time-out: `timeout="bootstrap"` (a time-limit end '
        'bootstraps from its terminal observation) and `timeout="terminal"` (a time-out is a termination, as in the '
        "official code and the time-aware setting of Pardo et al. (2018) that the paper's time feature follows).",
        (
            Entry("stream_ac", ("Hopper-v4",), 2_000_000),
            Entry("stream_ac-timeout_terminal", ("Hopper-v4",), 2_000_000, "stream_ac", {"timeout": "terminal"}),
        ),
        paper={
            ("Hopper-v4", "stream_ac"): (2173.0, OFFICIAL_FIGURE),
        },
    ),
    "minatar_official": Suite(
        "Stream Q(λ) on MinAtar Breakout with the package's defaults (the paper's text: ε reaches 0.01 at 5% of the "
        "steps, the trace cut before a non-greedy step's update) and with the official MinAtar script's settings, "
        'one at a time and together: ε over 20% of the steps, and `trace_cut="after_update"`.',
        (
            Entry("stream_q", ("MinAtar/Breakout-v1",), 2_000_000),
            Entry("stream_q-eps_20pct", ("MinAtar/Breakout-v1",), 2_000_000, "stream_q", {"exploration_fraction": 0.2}),
            Entry("stream_q-cut_after", ("MinAtar/Breakout-v1",), 2_000_000, "stream_q", {"trace_cut": "after_update"}),
            Entry(
                "stream_q-official",
                ("MinAtar/Breakout-v1",),
                2_000_000,
                "stream_q",
                {"exploration_fraction": 0.2, "trace_cut": "after_update"},
            ),
        ),
    ),
    "atari": Suite(
        "Stream Q(λ) on Atari Breakout (paper Fig. 2, 6 and 10: 50M steps). One seed at 1M steps by default: a check "
        "that the pixel pipeline learns (the paper's value is at 50 times the budget), and the run compared before and "
        "after a change to the observation path.",
        (Entry("stream_q", ("ALE/Breakout-v5",), 1_000_000),),
        seeds=1,
        paper={("ALE/Breakout-v5", "stream_q"): (225.0, OFFICIAL_FIGURE + ", at 50M steps")},
    ),
    "stream_barrier": Suite(
        "The stream barrier (paper Fig. 2): Stream AC vs PPO1 and classic AC on Hopper; Stream Q vs DQN1 and classic "
        "Q on MinAtar Breakout. SAC1 is left out: it runs at about 190 steps/s on Hopper here (`python -m "
        "sb3_stream.zoo train --algo sac1 --env Hopper-v4`), so 500k steps × 3 seeds would take about 7 CPU-hours, "
        "against minutes for Stream AC. The paper's Fig. 2 shows the barrier on MuJoCo, DM Control and Atari; of "
        "MinAtar it says that neither classic Q(λ) nor DQN1 failed there (Sec. 4.2, Fig. 4: the tasks are 'not "
        "challenging enough to study stream barrier'), with Stream Q better than both in most games.",
        (
            Entry("stream_ac", ("Hopper-v4",), 500_000),
            Entry("ppo1", ("Hopper-v4",), 500_000),
            Entry("classic_ac", ("Hopper-v4",), 500_000),
            Entry("stream_q", ("MinAtar/Breakout-v1",), 500_000),
            Entry("dqn1", ("MinAtar/Breakout-v1",), 500_000),
            Entry("classic_q", ("MinAtar/Breakout-v1",), 500_000),
        ),
        paper={("Hopper-v4", "stream_ac"): (2173.0, OFFICIAL_FIGURE)},
    ),
}


def suite_grid(suite: Suite, steps: int | None = None, seeds: int | None = None) -> dict[str, Any]:
    """
    The sweep grid of a suite.

    :param steps: the budget of every run (default: each entry's)
    :param seeds: seeds per (algorithm, environment) (default: the suite's)
    """
    configs: dict[str, Any] = {}
    for entry in suite.entries:
        budget = steps if steps is not None else entry.steps
        config: dict[str, Any] = {"envs": list(entry.envs), "n_timesteps": budget}
        if entry.algo is not None:
            config["algo"] = entry.algo
        if entry.hyperparams:
            config["hyperparams"] = dict(entry.hyperparams)
        configs[entry.config] = config
    budgets = [steps] if steps is not None else [entry.steps for entry in suite.entries]
    return {
        "n_seeds": seeds if seeds is not None else suite.seeds,
        "checkpoint_freq": max(min(budgets) // 10, 1000),
        "log_freq": max(min(min(budgets) // 100, 10_000), 100),
        "save_replay_buffer": False,
        "configs": configs,
    }


def _algo(suite: Suite, config: str) -> str:
    return next((e.algo or e.config) for e in suite.entries if e.config == config)


def _label(suite: Suite, config: str) -> str:
    """The algorithm of ``config``, with the settings that differ from its zoo entry."""
    entry = next(e for e in suite.entries if e.config == config)
    settings = ", ".join(f"{key}={value!r}" for key, value in entry.hyperparams.items())
    return f"{entry.algo or entry.config} ({settings})" if settings else entry.algo or entry.config


def _run_seconds(results: Path, row: FinalRow) -> float:
    """The summed training time of the finished runs of ``row`` (from their ``DONE`` markers)."""
    total = 0.0
    for done in (results / row.config / env_slug(row.env_id)).glob(f"seed_*/{DONE_FILE}"):
        try:
            total += float(json.loads(done.read_text()).get("elapsed", 0.0))
        except (ValueError, OSError):
            continue
    return total


def _number(value: float) -> str:
    return "nan" if value != value else f"{value:.1f}"


def write_report(
    name: str, suite: Suite, rows: Sequence[FinalRow], results: Path, figures: Sequence[str], wall_seconds: float
) -> str:
    """The Markdown report of a suite."""
    budgets = {run.config: run.n_timesteps for run in load_results(results)}
    lines = [
        f"# Reproduction: {name}",
        "",
        suite.description,
        "",
        "Final return: the mean episode return over the last 10% of each run's steps, averaged over seeds, with its "
        "90% t-interval over seeds (a diverged or failed run counts as 0). Paper values at the paper's budgets.",
        "",
        "| env | algorithm | steps | seeds (done) | final return | 90% interval | paper | run time (sum) |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    notes: dict[str, int] = {}
    below = []
    for row in rows:
        algo = _algo(suite, row.config)
        paper = suite.paper.get((row.env_id, algo))
        cell = "–"
        if paper is not None:
            mark = notes.setdefault(paper[1], len(notes) + 1)
            cell = f"{paper[0]:.0f} [{mark}]"
            if row.mean == row.mean and row.mean < paper[0]:
                below.append(f"{row.env_id}, {_label(suite, row.config)}: {_number(row.mean)} against {paper[0]:.0f}")
        hours = _run_seconds(results, row) / 3600.0
        lines.append(
            f"| {row.env_id} | {_label(suite, row.config)} | {budgets.get(row.config, 0):,} | "
            f"{row.n_runs} ({row.done}) | "
            f"{_number(row.mean)} | [{_number(row.ci_low)}, {_number(row.ci_high)}] | {cell} | {hours:.2f} h |"
        )
    lines += ["", *(f"[{i}] {source}" for source, i in notes.items())]
    if below:
        lines += [
            "",
            "Below the paper's value (at a smaller budget than the paper's): " + "; ".join(below),
        ]
    lines += ["", f"Wall time of the `reproduce` calls that ran the suite: {wall_seconds / 3600.0:.2f} h.", ""]
    lines += [f"![{figure}]({figure})" for figure in figures]
    return "\n".join(lines) + "\n"


def _add_wall_time(results: Path, seconds: float) -> float:
    """Add this call's wall time to the suite's total (kept in the results folder); return the total."""
    path = results / "reproduce_wall_time.json"
    try:
        total = float(json.loads(path.read_text())["seconds"])
    except (OSError, ValueError, KeyError):
        total = 0.0
    total += seconds
    path.write_text(json.dumps({"seconds": round(total, 1)}))
    return total


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--suite", required=True, choices=sorted(SUITES))
    parser.add_argument("--steps", type=int, default=None, help="steps per run (default: the suite's budgets)")
    parser.add_argument("--seeds", type=int, default=None, help="seeds per algorithm and env (default: 3)")
    parser.add_argument("--results", default=None, help="results folder (default: results/<suite>)")
    parser.add_argument("--report-dir", default="docs/reproduction", help="where <suite>.md and the figures go")
    parser.add_argument("--address", default=None, help="Ray cluster address (default: a private local Ray)")
    parser.add_argument("--num-cpus", type=int, default=None, help="CPUs of the local Ray (default: all)")
    parser.add_argument("--retry-failed", action="store_true", help="re-run failed runs")
    parser.add_argument("--dry-run", action="store_true", help="write the grid and list the runs, run nothing")
    parser.add_argument(
        "--report-only",
        action="store_true",
        help="run nothing: write the report and figures from the runs finished so far (the others count as running)",
    )
    args = parser.parse_args(argv)

    suite = SUITES[args.suite]
    results = Path(args.results or f"results/{args.suite}")
    results.mkdir(parents=True, exist_ok=True)
    grid = suite_grid(suite, args.steps, args.seeds)
    (results / "grid.yml").write_text(yaml.safe_dump(grid, sort_keys=False))
    runs = expand_grid(grid)
    print(f"[reproduce {args.suite}] {len(runs)} runs → {results}")
    if args.dry_run:
        for run in runs:
            print(f"  {run.key} ({run.n_timesteps} steps)")
        return 0
    start = time.time()
    summary = None
    if not args.report_only:
        summary = run_sweep(
            runs,
            results,
            address=args.address,
            num_cpus=args.num_cpus,
            retry_failed=args.retry_failed,
            command=" ".join(
                ["python -m sb3_stream.experiments.reproduce", *(argv if argv is not None else sys.argv[1:])]
            ),
        )
    wall = _add_wall_time(results, 0.0 if summary is None else time.time() - start)
    plots = results / "plots"
    written = make_plots(results, plots)
    report_dir = Path(args.report_dir)
    report_dir.mkdir(parents=True, exist_ok=True)
    figures = []
    for path in written["curves"] + written["bars"]:
        if path.suffix == ".png":
            name = "final_returns.png" if path in written["bars"] else path.name
            target = report_dir / f"{args.suite}_{name}"
            shutil.copyfile(path, target)
            figures.append(target.name)
    for path in written["tables"]:
        if path.suffix == ".csv":
            shutil.copyfile(path, report_dir / f"{args.suite}_final_returns.csv")
    rows = final_table(load_results(results))
    report = report_dir / f"{args.suite}.md"
    report.write_text(write_report(args.suite, suite, rows, results, figures, wall))
    print(report.read_text())
    if summary is None:
        return 0
    for key, error in summary.failed.items():
        print(f"[reproduce {args.suite}] failed {key}: {error.splitlines()[0] if error else '?'}")
    return 0 if summary.ok else 1


if __name__ == "__main__":
    sys.exit(main())
