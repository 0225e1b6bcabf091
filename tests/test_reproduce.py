"""The reproduction command: every suite expands to a valid sweep grid; a scaled-down suite runs end to end."""

from __future__ import annotations

from pathlib import Path

import pytest

from sb3_stream.experiments.reproduce import SUITES, main, suite_grid
from sb3_stream.experiments.sweep import expand_grid


@pytest.mark.parametrize("name", sorted(SUITES))
def test_every_suite_is_a_valid_grid(name: str) -> None:
    suite = SUITES[name]
    runs = expand_grid(suite_grid(suite))
    assert len(runs) == sum(len(entry.envs) for entry in suite.entries) * suite.seeds
    assert {run.n_timesteps for run in runs} == {entry.steps for entry in suite.entries}
    scaled = expand_grid(suite_grid(suite, steps=1000, seeds=2))
    assert {run.n_timesteps for run in scaled} == {1000} and {run.seed for run in scaled} == {0, 1}


def test_the_issue_budgets_are_the_defaults() -> None:
    mujoco = {run.env_id: run.n_timesteps for run in expand_grid(suite_grid(SUITES["mujoco"]))}
    assert mujoco["Hopper-v4"] == 2_000_000 and mujoco["Humanoid-v4"] == 1_000_000
    assert len({run.env_id for run in expand_grid(suite_grid(SUITES["minatar"]))}) == 5
    assert min(run.n_timesteps for run in expand_grid(suite_grid(SUITES["stream_barrier"]))) >= 500_000


@pytest.mark.slow
def test_a_scaled_down_suite_runs_and_writes_its_report(tmp_path: Path) -> None:
    report_dir = tmp_path / "report"
    argv = ["--suite", "stream_barrier", "--steps", "300", "--seeds", "1", "--results", str(tmp_path / "results")]
    assert main([*argv, "--report-dir", str(report_dir), "--num-cpus", "2"]) == 0
    report = (report_dir / "stream_barrier.md").read_text()
    for algo in ("stream_ac", "ppo1", "classic_ac", "stream_q", "dqn1", "classic_q"):
        assert f"| {algo} | 300 |" in report
    assert "| 2173 [1] |" in report and "[1] read off the official repository" in report
    assert (report_dir / "stream_barrier_stream_barrier.png").is_file() or list(report_dir.glob("*.png"))
    # a second call finds every run finished and only redraws
    assert main([*argv, "--report-dir", str(report_dir), "--num-cpus", "2"]) == 0
    # a report from what has finished, running nothing (a run removed counts as missing, the others stay)
    import shutil

    shutil.rmtree(next((tmp_path / "results" / "ppo1").glob("*/seed_0")))
    (report_dir / "stream_barrier.md").unlink()
    assert main([*argv, "--report-dir", str(report_dir), "--report-only"]) == 0
    partial = (report_dir / "stream_barrier.md").read_text()
    assert "| ppo1 |" not in partial and "| stream_ac | 300 |" in partial
