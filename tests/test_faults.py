"""
Faults and bad input: each test injects one (a kill during save, a misspelled setting, a broken env) and
checks that nothing is lost or silent.
"""

from __future__ import annotations

import contextlib
import io
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

from sb3_stream import StreamAC, StreamQ, StreamTD
from sb3_stream.common.normalize import NonFiniteInputError

REPO = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------------------------- saves
def test_a_kill_during_save_never_destroys_the_saved_model(tmp_path: Path) -> None:
    """SIGKILL a process that saves over the same file in a loop, at random moments, five times."""
    path = tmp_path / "model.zip"
    StreamQ("MlpPolicy", "CartPole-v1", seed=0, policy_kwargs={"net_arch": [512, 512]}).save(path)
    reference = path.read_bytes()
    script = textwrap.dedent(
        f"""
        import sys
        from sb3_stream import StreamQ
        model = StreamQ("MlpPolicy", "CartPole-v1", seed=1, policy_kwargs={{"net_arch": [512, 512]}})
        print("ready", flush=True)
        while True:
            model.save({str(path)!r})
        """
    )
    rng = np.random.default_rng(0)
    for _ in range(5):
        process = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, cwd=REPO)
        assert process.stdout is not None and process.stdout.readline().strip() == b"ready"
        time.sleep(float(rng.uniform(0.05, 0.6)))  # somewhere inside one of the saves
        process.send_signal(signal.SIGKILL)
        process.wait()
        loaded = StreamQ.load(path)  # always a whole file: the previous save or a complete new one
        assert loaded.policy.net_arch == [512, 512]
    assert path.read_bytes() != reference  # the loop really replaced the file


def test_load_seeds_the_new_env_so_two_loads_continue_identically(tmp_path: Path) -> None:
    model = StreamAC("MlpPolicy", "Pendulum-v1", seed=3)
    model.learn(300)
    model.save(tmp_path / "model.zip")
    runs = []
    for _ in range(2):
        loaded = StreamAC.load(tmp_path / "model.zip", env=gym.make("Pendulum-v1"))
        loaded.learn(2000, reset_num_timesteps=False)
        runs.append([p.detach().clone() for p in loaded.policy.parameters()])
    for a, b in zip(*runs, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_loading_with_the_wrong_class_names_the_class_that_saved(tmp_path: Path) -> None:
    StreamAC("MlpPolicy", "CartPole-v1").save(tmp_path / "ac.zip")
    with pytest.raises(ValueError, match=r"holds a StreamAC model, not a StreamQ one: load it with StreamAC\.load"):
        StreamQ.load(tmp_path / "ac")


# ---------------------------------------------------------------------------------------------- bad input
def test_bad_settings_and_spaces_raise_clear_errors() -> None:
    class MatrixActions(gym.Env):
        observation_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
        action_space = gym.spaces.Box(-1.0, 1.0, (2, 2), np.float32)

    with pytest.raises(ValueError, match=r"1-D Box action spaces, not shape \(2, 2\)"):
        StreamAC("MlpPolicy", MatrixActions())

    class DictObservations(gym.Env):
        observation_space = gym.spaces.Dict({"a": gym.spaces.Box(-1.0, 1.0, (3,), np.float32)})
        action_space = gym.spaces.Discrete(2)

    with pytest.raises(ValueError, match="FlattenObservation") as error:
        StreamQ("MlpPolicy", DictObservations())
    assert "MultiInputPolicy" not in str(error.value)

    model = StreamQ("MlpPolicy", "CartPole-v1")
    with pytest.raises(ValueError, match="log_interval=0"):
        model.learn(10, log_interval=0)


class ScriptedRewards(gym.Env):
    """Zero observations; the reward of step ``bad_step`` is ``bad_reward``."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def __init__(self, bad_reward: float, bad_step: int = 3) -> None:
        self.bad_reward, self.bad_step, self.t = bad_reward, bad_step, 0

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        self.t = 0
        return np.zeros(2, np.float32), {}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.t += 1
        reward = self.bad_reward if self.t == self.bad_step else 0.0
        return np.zeros(2, np.float32), reward, False, False, {}


def test_overflowing_rewards_and_nan_cumulants_are_named() -> None:
    with pytest.raises(NonFiniteInputError, match=r"overflowed.*float32"):
        StreamQ("MlpPolicy", ScriptedRewards(1e39)).learn(10)
    td = StreamTD("MlpPolicy", ScriptedRewards(0.0), cumulant=lambda obs, reward, info: float("nan"))
    with pytest.raises(NonFiniteInputError, match=r"The cumulant .* gave nan"):
        td.learn(10)


# ---------------------------------------------------------------------------------------------- logging
def test_a_short_run_still_logs_its_scalars(tmp_path: Path) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    StreamAC("MlpPolicy", "Pendulum-v1", tensorboard_log=str(tmp_path)).learn(150)  # no episode ends (T = 200)
    events = list(tmp_path.rglob("events.out.tfevents.*"))
    assert len(events) == 1
    accumulator = EventAccumulator(str(events[0].parent))
    accumulator.Reload()
    tags = set(accumulator.Tags()["scalars"])
    assert {"time/fps", "train/abs_td_error", "train/entropy"} <= tags
    assert "time/steps_per_second" not in tags  # no duplicate of time/fps


# ---------------------------------------------------------------------------------------------- zoo / sweeps
def test_zoo_params_that_do_not_parse_name_the_parameter(capsys: pytest.CaptureFixture[str]) -> None:
    from sb3_stream.zoo import main

    status = main(["train", "--algo", "stream_q", "--env", "CartPole-v1", "-params", "optimizer:Adam"])
    assert status == 2
    error = capsys.readouterr().err
    assert "-params optimizer" in error and "'Adam'" in error and "inner quotes" in error


def test_a_misspelled_algorithm_fails_before_ray_starts(tmp_path: Path) -> None:
    from sb3_stream.experiments.sweep import expand_grid, run_sweep

    runs = expand_grid({"envs": ["CartPole-v1"], "configs": {"stream_qq": {}}})
    with pytest.raises(ValueError, match=r"unknown algo 'stream_qq' \(did you mean 'stream_q'\?"):
        run_sweep(runs, tmp_path / "results")
    assert not (tmp_path / "results").exists() or not any((tmp_path / "results").iterdir())


def test_plot_of_a_sweep_where_every_run_failed(tmp_path: Path) -> None:
    from sb3_stream.experiments.plot import make_plots
    from sb3_stream.experiments.sweep import DONE_FILE, ERROR_FILE, SPEC_FILE, expand_grid

    (run,) = expand_grid({"envs": ["CartPole-v1"], "n_timesteps": 100, "configs": {"broken": {"algo": "stream_q"}}})
    folder = run.run_dir(tmp_path)
    folder.mkdir(parents=True)
    import json

    (folder / SPEC_FILE).write_text(json.dumps(run.to_dict()))
    (folder / ERROR_FILE).write_text("ValueError: broken")
    assert not (folder / DONE_FILE).exists()
    with contextlib.redirect_stdout(io.StringIO()):
        written: dict[str, Any] = make_plots(tmp_path, tmp_path / "plots")
    assert written["curves"] and (tmp_path / "plots" / "final_returns.md").read_text().count("| broken |") == 1


@pytest.mark.slow
def test_the_local_sweep_never_joins_another_ray_cluster(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A RAY_ADDRESS pointing elsewhere (a cluster on this machine) must not be joined without --address."""
    from sb3_stream.experiments.sweep import expand_grid, run_sweep

    monkeypatch.setenv("RAY_ADDRESS", "127.0.0.1:9")  # nothing listens there: joining it would fail
    runs = expand_grid(
        {"envs": ["CartPole-v1"], "n_timesteps": 200, "configs": {"stream_q": {"hyperparams": {"backend": "autograd"}}}}
    )
    summary = run_sweep(runs, tmp_path / "results", num_cpus=1, log=lambda line: None, poll_seconds=0.5)
    assert summary.ok and summary.done == ["stream_q/CartPole-v1/seed_0"]
    assert os.environ["RAY_ADDRESS"] == "127.0.0.1:9"
