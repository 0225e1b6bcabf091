"""Tests of the Ray sweep runner (run, skip, resume, failures) and of the plots drawn from its output."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from sb3_stream.experiments import GRIDS_DIR
from sb3_stream.experiments.callbacks import EPISODES_FILE, RunCheckpoint, latest_checkpoint
from sb3_stream.experiments.plot import load_results, make_plots
from sb3_stream.experiments.sweep import (
    DONE_FILE,
    ERROR_FILE,
    THREAD_ENV,
    RunSpec,
    execute_run,
    expand_grid,
    is_divergence,
    load_grid,
    main,
    run_status,
    run_sweep,
)

ray = pytest.importorskip("ray")

FAST = {"backend": "autograd"}  # no numba compilation in short runs
GRID: dict[str, Any] = {
    "n_timesteps": 300,
    "seeds": [0, 1],
    "envs": ["CartPole-v1"],
    "checkpoint_freq": 100,
    "log_freq": 100,
    "configs": {
        "stream_q": {"hyperparams": FAST},
        "classic_sarsa": {"hyperparams": FAST},
        # an injected failure: an invalid λ makes the model constructor raise
        "broken": {"algo": "stream_ac", "seeds": [0], "hyperparams": {**FAST, "lamda": 2.0}},
    },
}


@pytest.fixture(scope="module")
def ray_session() -> Any:
    """One local Ray (2 CPUs) for the whole module: starting Ray is slow."""
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, runtime_env={"env_vars": dict(THREAD_ENV)})
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def swept(ray_session: Any, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Any, list[str]]:
    results = tmp_path_factory.mktemp("sweep")
    lines: list[str] = []
    summary = run_sweep(expand_grid(GRID), results, log=lines.append, poll_seconds=2.0, command="pytest")
    return results, summary, lines


def test_sweep_runs_every_run_and_survives_a_failing_one(swept: tuple[Path, Any, list[str]]) -> None:
    results, summary, lines = swept
    assert sorted(summary.done) == [
        f"{config}/CartPole-v1/seed_{seed}" for config in ("classic_sarsa", "stream_q") for seed in (0, 1)
    ]
    assert list(summary.failed) == ["broken/CartPole-v1/seed_0"] and not summary.ok
    assert "Invalid lamda=2.0" in summary.failed["broken/CartPole-v1/seed_0"]
    assert any(line.startswith("[sweep") and "running" in line and "failed" in line for line in lines)
    assert any("FAILED broken/CartPole-v1/seed_0" in line for line in lines)

    broken = results / "broken" / "CartPole-v1" / "seed_0"
    assert run_status(broken) == "failed" and "ValueError" in (broken / ERROR_FILE).read_text()
    for key in summary.done:
        run = results / key
        done = json.loads((run / DONE_FILE).read_text())
        assert done["status"] == "done" and done["timesteps"] == 300
        for name in ("model.zip", "0.monitor.csv", EPISODES_FILE, "config.yml", "spec.json"):
            assert (run / name).is_file(), (key, name)
        # the stream algorithms' statistics are in model.zip: no VecNormalize file for any of them
        assert not (run / "vecnormalize.pkl").exists()
        assert len(list((run / "tb").glob("*/events.out.tfevents.*"))) == 1
        assert latest_checkpoint(run) is not None
        steps = np.loadtxt(run / EPISODES_FILE, delimiter=",", skiprows=1, ndmin=2)[:, 0]
        assert np.all(np.diff(steps) > 0) and steps[-1] <= 300


def test_rerun_skips_finished_runs(swept: tuple[Path, Any, list[str]]) -> None:
    results, first, _ = swept
    stamps = {key: (results / key / DONE_FILE).stat().st_mtime_ns for key in first.done}
    lines: list[str] = []
    summary = run_sweep(expand_grid(GRID), results, log=lines.append, poll_seconds=2.0)
    assert not summary.done and sorted(summary.skipped) == sorted([*first.done, *first.failed])
    assert lines == ["[sweep] nothing to do: 5 runs (5 finished or failed earlier)"]
    assert stamps == {key: (results / key / DONE_FILE).stat().st_mtime_ns for key in first.done}
    # --retry-failed runs the failed run again (and only that one)
    retried = run_sweep(expand_grid(GRID), results, retry_failed=True, log=lines.append, poll_seconds=2.0)
    assert list(retried.failed) == ["broken/CartPole-v1/seed_0"] and not retried.done


def test_plots_from_the_sweep_output(swept: tuple[Path, Any, list[str]], tmp_path: Path) -> None:
    results, _, _ = swept
    written = make_plots(results, tmp_path / "plots", points=20)
    names = {path.name for paths in written.values() for path in paths}
    assert {"curves.png", "curves.pdf", "curves_CartPole-v1.png", "stream_barrier.png", "stream_barrier.pdf"} <= names
    assert all(path.stat().st_size > 0 for paths in written.values() for path in paths)
    table = (tmp_path / "plots" / "final_returns.md").read_text().splitlines()
    rows = {line.split("|")[2].strip(): line for line in table[2:]}
    assert list(rows) == ["stream_q", "classic_sarsa", "broken"]  # grid order
    assert "| 0.00 |" in rows["broken"] and rows["broken"].rstrip().endswith("| 1 | 0 | 1 |")
    csv = (tmp_path / "plots" / "final_returns.csv").read_text().splitlines()
    assert csv[0].startswith("env_id,config,n_runs") and len(csv) == 4
    runs = load_results(results)
    assert len(runs) == 5 and {r.status for r in runs} == {"done", "failed"}


@pytest.mark.parametrize("algo", ["stream_q", "dqn1"])
def test_interrupted_run_resumes_from_its_last_checkpoint(
    algo: str, ray_session: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    spec = RunSpec(
        config=algo,
        algo=algo,
        env_id="CartPole-v1",
        seed=3,
        n_timesteps=400,
        hyperparams=(FAST if algo == "stream_q" else {}),
        checkpoint_freq=100,
        log_freq=100,
    )
    run_dir = spec.run_dir(tmp_path)
    original = RunCheckpoint.save

    def save_then_stop(self: RunCheckpoint, *args: Any) -> Path:
        folder = original(self, *args)
        if self.model.num_timesteps >= 200:
            raise KeyboardInterrupt  # like a killed worker: no DONE, no error file
        return folder

    monkeypatch.setattr(RunCheckpoint, "save", save_then_stop)
    with pytest.raises(KeyboardInterrupt):
        execute_run(spec.to_dict(), str(tmp_path))
    monkeypatch.setattr(RunCheckpoint, "save", original)
    assert run_status(run_dir) == "interrupted"
    checkpoint = latest_checkpoint(run_dir)
    assert checkpoint is not None
    saved_at = checkpoint[1]["timesteps"]
    # a stream algorithm's checkpoint waits for the first episode end (an exact resume point); DQN's does not
    assert saved_at == 200 if algo == "dqn1" else 200 <= saved_at < 300
    before = (run_dir / EPISODES_FILE).read_text().splitlines()[: checkpoint[1]["episodes"] + 1]

    summary = run_sweep([spec], tmp_path, log=lambda line: None, poll_seconds=2.0)
    assert summary.done == [spec.key]
    log = (run_dir / "stdout.log").read_text()
    assert "Resuming" in log and f"({saved_at} steps)" in log
    assert ("continues exactly" in log) is (algo == "stream_q")
    assert json.loads((run_dir / DONE_FILE).read_text())["timesteps"] == 400
    after = (run_dir / EPISODES_FILE).read_text().splitlines()
    assert after[: len(before)] == before  # the logged episodes up to the checkpoint are kept as they were
    steps = np.array([int(line.split(",")[0]) for line in after[1:]])
    assert np.all(np.diff(steps) > 0) and steps[-1] <= 400
    monitor = (run_dir / "0.monitor.csv").read_text().splitlines()
    assert len(monitor) - 2 == len(after) - 1  # Monitor CSV cut back to the checkpoint too
    assert len(list((run_dir / "tb").iterdir())) == 1  # TensorBoard continues the same run


def test_diverged_run_is_final_and_counts_as_zero(tmp_path: Path) -> None:
    spec = RunSpec(
        config="exploding",
        algo="dqn1",
        env_id="CartPole-v1",
        seed=0,
        n_timesteps=400,
        hyperparams={"learning_rate": 1e30},
        checkpoint_freq=0,
        log_freq=20,
    )
    outcome = execute_run(spec.to_dict(), str(tmp_path))
    assert outcome["status"] == "diverged", outcome
    run_dir = spec.run_dir(tmp_path)
    assert run_status(run_dir) == "diverged" and (run_dir / ERROR_FILE).is_file()
    runs = load_results(tmp_path)
    from sb3_stream.experiments.plot import final_table

    (row,) = final_table(runs)
    assert row.diverged == 1 and row.mean == 0.0


def test_divergence_classification() -> None:
    from sb3_stream.common.utils import DivergenceError

    assert is_divergence(DivergenceError("x"))
    assert is_divergence(ValueError("Expected parameter loc ... but found invalid values:\ntensor([[nan]])"))
    assert not is_divergence(ValueError("Invalid lamda=2.0"))
    assert not is_divergence(RuntimeError("nan"))


def test_grid_format(tmp_path: Path) -> None:
    runs = expand_grid({"n_seeds": 2, "envs": ["CartPole-v1"], "configs": {"a": {"algo": "stream_q"}, "b": None}})
    assert [r.key for r in runs] == [f"{c}/CartPole-v1/seed_{s}" for c in "ab" for s in (0, 1)]
    assert runs[2].algo == "b" and runs[0].checkpoint_freq > 0
    assert expand_grid({"envs": ["MinAtar/Breakout-v1"], "configs": ["stream_q"]})[0].key == (
        "stream_q/MinAtar-Breakout-v1/seed_0"
    )
    for bad, message in (
        ({"configs": {"a": {"envz": []}}, "envs": ["X-v0"]}, "unknown keys"),
        ({"configs": {"a": {}}}, "no envs"),
        ({"configs": {"a": {}}, "envs": ["X-v0"], "sedes": [1]}, "unknown grid keys"),
        ({"configs": {"a": {"seeds": [1, 1]}}, "envs": ["X-v0"]}, "twice"),
    ):
        with pytest.raises(ValueError, match=message):
            expand_grid(bad)
    (tmp_path / "conf.yml").write_text("CartPole-v1: {policy: MlpPolicy, n_timesteps: 10}\n")
    (tmp_path / "grid.yml").write_text("envs: [CartPole-v1]\nconfigs:\n  x: {algo: stream_q, conf_file: conf.yml}\n")
    assert load_grid(tmp_path / "grid.yml")[0].conf_file == str((tmp_path / "conf.yml").resolve())


@pytest.mark.parametrize("grid", sorted(GRIDS_DIR.glob("*.yml")), ids=lambda p: p.name)
def test_shipped_grids_expand(grid: Path, capsys: pytest.CaptureFixture[str]) -> None:
    runs = load_grid(grid)
    assert runs and all(run.n_timesteps > 0 or run.config for run in runs)
    assert main(["--grid", str(grid), "--results", "/nonexistent-results", "--dry-run", "--only", "*/seed_0"]) == 0
    listed = capsys.readouterr().out.splitlines()
    assert listed and all(line.startswith("new") and line.rstrip().split()[1].endswith("seed_0") for line in listed)
