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


# ---------------------------------------------------------------------------------------------- sweep runs
RUN_GRID: dict[str, Any] = {
    "n_timesteps": 600,
    "envs": ["CartPole-v1"],
    "checkpoint_freq": 200,
    "log_freq": 200,
    "configs": {"stream_q": {"hyperparams": {"backend": "autograd"}}},
}


def _one_run(grid: dict[str, Any] | None = None) -> Any:
    from sb3_stream.experiments.sweep import expand_grid

    (run,) = expand_grid(grid or RUN_GRID)
    return run


def _check_consistent(run_dir: Path, budget: int) -> dict[str, Any]:
    """A finished run folder that mixes nothing: DONE agrees with episodes.csv, steps only go forward."""
    import json

    from sb3_stream.experiments.callbacks import EPISODES_FILE
    from sb3_stream.experiments.sweep import DONE_FILE

    done = json.loads((run_dir / DONE_FILE).read_text())
    assert done["status"] == "done" and done["timesteps"] == budget
    rows = np.loadtxt(run_dir / EPISODES_FILE, delimiter=",", skiprows=1, ndmin=2)
    assert len(rows) == done["episodes"]
    assert np.all(np.diff(rows[:, 0]) > 0) and rows[-1, 0] <= budget
    assert len(list((run_dir / "tb").glob("*/events.out.tfevents.*"))) >= 1
    return done


def test_a_changed_grid_never_keeps_stale_results(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from sb3_stream.experiments.sweep import SpecMismatchError, _plan, execute_run, main, run_status

    run = _one_run()
    assert execute_run(run.to_dict(), str(tmp_path))["status"] == "done"
    changed = _one_run({**RUN_GRID, "configs": {"stream_q": {"hyperparams": {"backend": "autograd", "lamda": 0.5}}}})
    with pytest.raises(SpecMismatchError, match=r"stream_q/CartPole-v1/seed_0: hyperparams"):
        _plan([changed], tmp_path, retry_failed=False)
    grid_file = tmp_path / "grid.yml"
    import yaml

    grid_file.write_text(yaml.safe_dump({**RUN_GRID, "configs": {"stream_q": {"hyperparams": {"lamda": 0.5}}}}))
    assert main(["--grid", str(grid_file), "--results", str(tmp_path), "--dry-run"]) == 0
    assert capsys.readouterr().out.startswith("changed")
    assert main(["--grid", str(grid_file), "--results", str(tmp_path)]) == 2
    assert "--rerun-changed" in capsys.readouterr().err
    # with --rerun-changed the old folder is set aside (kept) and the run is to be run again
    todo, skipped = _plan([changed], tmp_path, retry_failed=False, rerun_changed=True)
    assert [r.key for r in todo] == [changed.key] and not skipped
    aside = list((tmp_path / "stream_q" / "CartPole-v1").glob("seed_0.stale-*"))
    assert len(aside) == 1 and run_status(aside[0]) == "done" and run_status(changed.run_dir(tmp_path)) == "new"


def test_two_sweeps_never_run_one_run_twice(tmp_path: Path) -> None:
    """Two processes start the same run at once: one runs it, the other reports it busy."""
    import json

    run = _one_run()
    script = textwrap.dedent(
        f"""
        import json, sys
        from sb3_stream.experiments.sweep import RunSpec, execute_run
        spec = json.loads(sys.argv[1])
        print(json.dumps(execute_run(spec, {str(tmp_path)!r})))
        """
    )
    processes = [
        subprocess.Popen([sys.executable, "-c", script, json.dumps(run.to_dict())], stdout=subprocess.PIPE, cwd=REPO)
        for _ in range(2)
    ]
    outcomes = sorted(json.loads(p.communicate()[0].decode().strip().splitlines()[-1])["status"] for p in processes)
    assert outcomes in (["busy", "done"], ["done", "skipped"])  # (the second may start after the first ended)
    _check_consistent(run.run_dir(tmp_path), 600)


def test_a_damaged_checkpoint_is_set_aside_and_the_run_resumes_from_the_previous_one(tmp_path: Path) -> None:
    from sb3_stream.experiments.callbacks import latest_checkpoint
    from sb3_stream.experiments.sweep import DONE_FILE, MODEL_FILE, STDOUT_FILE, execute_run

    run = _one_run()
    run_dir = run.run_dir(tmp_path)
    assert execute_run(run.to_dict(), str(tmp_path))["status"] == "done"
    checkpoints = sorted(p.name for p in (run_dir / "checkpoints").iterdir())
    assert len(checkpoints) == 2 and all(name.startswith("step_") for name in checkpoints)  # the two newest
    for n_damaged, damage in enumerate(("zip", "state"), start=1):
        # an interrupted run whose newest checkpoint got damaged
        (run_dir / DONE_FILE).unlink()
        (run_dir / MODEL_FILE).unlink()
        newest = latest_checkpoint(run_dir)
        assert newest is not None
        if damage == "zip":
            data = (newest[0] / "model.zip").read_bytes()
            (newest[0] / "model.zip").write_bytes(data[: len(data) // 2])
        else:
            text = (newest[0] / "state.json").read_text()
            (newest[0] / "state.json").write_text(text[: len(text) // 2])
        outcome = execute_run(run.to_dict(), str(tmp_path))
        assert outcome["status"] == "done", outcome
        log = (run_dir / STDOUT_FILE).read_text()
        assert f"Checkpoint {newest[0]} does not load" in log and "set aside" in log
        assert len(list((run_dir / "checkpoints").glob(f"corrupt-{newest[0].name}-*"))) == n_damaged
        _check_consistent(run_dir, 600)


def _episodes_and_weights(run: Any, results: Path) -> tuple[np.ndarray, list[torch.Tensor]]:
    """What must not differ between two runs of one spec: episodes (timesteps, r, l) and the final weights."""
    from sb3_stream.experiments.callbacks import EPISODES_FILE
    from sb3_stream.experiments.sweep import MODEL_FILE
    from sb3_stream.zoo import install

    install()
    from rl_zoo3.utils import ALGOS

    run_dir = run.run_dir(results)
    episodes = np.loadtxt(run_dir / EPISODES_FILE, delimiter=",", skiprows=1, ndmin=2)[:, :3]
    model = ALGOS[run.algo].load(run_dir / MODEL_FILE)
    return episodes, [t.clone() for t in model.policy.state_dict().values()]


_KILLED_RUN = textwrap.dedent(
    """
    import json, sys
    from sb3_stream.experiments.sweep import execute_run
    print("start", flush=True)
    print(json.dumps(execute_run(json.loads(sys.argv[1]), sys.argv[2])), flush=True)
    """
)

EXACT_RESUME = {
    "classic_control": ("stream_q", "CartPole-v1", {"backend": "autograd"}),
    "mujoco": ("stream_ac", "InvertedPendulum-v4", {}),
    "minatar": ("stream_q", "MinAtar/Breakout-v1", {}),
}


@pytest.mark.slow
@pytest.mark.parametrize("case", list(EXACT_RESUME))
def test_a_killed_and_resumed_run_equals_an_uninterrupted_one(case: str, tmp_path: Path) -> None:
    """SIGKILL right after the first checkpoint, then resume: the same episodes and final weights."""
    import json

    from sb3_stream.experiments.sweep import STDOUT_FILE, execute_run

    algo, env_id, hyperparams = EXACT_RESUME[case]
    if case == "minatar":
        pytest.importorskip("minatar")
    grid = {**RUN_GRID, "envs": [env_id], "n_timesteps": 3000, "checkpoint_freq": 1000}
    run = _one_run({**grid, "configs": {algo: {"hyperparams": hyperparams}}})
    assert execute_run(run.to_dict(), str(tmp_path / "uninterrupted"))["status"] == "done"

    resumed = tmp_path / "resumed"
    checkpoints = run.run_dir(resumed) / "checkpoints"
    process = subprocess.Popen(
        [sys.executable, "-c", _KILLED_RUN, json.dumps(run.to_dict()), str(resumed)], stdout=subprocess.PIPE
    )
    deadline = time.time() + 120
    while not list(checkpoints.glob("step_*")) and process.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert execute_run(run.to_dict(), str(resumed))["status"] == "done"
    assert "continues exactly" in (run.run_dir(resumed) / STDOUT_FILE).read_text()

    episodes, weights = _episodes_and_weights(run, tmp_path / "uninterrupted")
    episodes_resumed, weights_resumed = _episodes_and_weights(run, resumed)
    np.testing.assert_array_equal(episodes_resumed, episodes)
    for a, b in zip(weights_resumed, weights, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


@pytest.mark.slow
def test_killed_runs_lose_and_mix_nothing(tmp_path: Path) -> None:
    """SIGKILL a run at random points (four times), then let it finish: the uninterrupted run's result."""
    import json

    from sb3_stream.experiments.sweep import execute_run

    run = _one_run({**RUN_GRID, "n_timesteps": 12_000, "checkpoint_freq": 1000})
    assert execute_run(run.to_dict(), str(tmp_path / "uninterrupted"))["status"] == "done"
    results = tmp_path / "killed"
    rng = np.random.default_rng(1)
    for _ in range(4):
        command = [sys.executable, "-c", _KILLED_RUN, json.dumps(run.to_dict()), str(results)]
        process = subprocess.Popen(command, stdout=subprocess.PIPE)
        assert process.stdout is not None and process.stdout.readline().strip() == b"start"
        time.sleep(float(rng.uniform(1.0, 4.0)))  # from start-up to mid-training (a few seconds in all)
        process.send_signal(signal.SIGKILL)
        process.wait()
    outcome = execute_run(run.to_dict(), str(results))
    assert outcome["status"] in ("done", "skipped")  # (one of the killed attempts may have finished it)
    _check_consistent(run.run_dir(results), 12_000)
    episodes, weights = _episodes_and_weights(run, tmp_path / "uninterrupted")
    episodes_killed, weights_killed = _episodes_and_weights(run, results)
    np.testing.assert_array_equal(episodes_killed, episodes)
    for a, b in zip(weights_killed, weights, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


# ---------------------------------------------------------------------------------------------- divergence
def _state(model: Any) -> dict[str, torch.Tensor]:
    """Weights, observation statistics, every optimizer state tensor (traces) and the reward scaler."""
    state = {f"policy.{k}": v.detach().clone() for k, v in model.policy.state_dict().items()}
    for i, p in enumerate(model.policy.parameters()):
        for key, value in model.policy.optimizer.state[p].items():
            if torch.is_tensor(value):
                state[f"optimizer.{i}.{key}"] = value.clone()
    scaler = model.reward_scaler
    rms = scaler.ret_rms
    state["reward"] = torch.tensor([rms.count, float(rms.mean), float(rms.p), *scaler.returns], dtype=torch.float64)
    return state


DIVERGING = {
    "ac_fused_overflowing_step": lambda: StreamAC(
        "MlpPolicy", "CartPole-v1", learning_rate=1e30, actor_kappa=1e-30, critic_kappa=1e-30, seed=0, backend="fused"
    ),
    "ac_autograd_sgd": lambda: StreamAC(
        "MlpPolicy", "CartPole-v1", optimizer="SGD", learning_rate=1e10, seed=0, backend="autograd"
    ),
    "q_fused_overflowing_step": lambda: StreamQ(
        "MlpPolicy", "CartPole-v1", learning_rate=1e38, kappa=1e-38, seed=0, backend="fused"
    ),
    "q_autograd_sgd": lambda: StreamQ("MlpPolicy", "CartPole-v1", optimizer="SGD", learning_rate=1e10, seed=0),
}


@pytest.mark.parametrize("case", list(DIVERGING))
def test_a_diverging_update_writes_nothing(case: str, tmp_path: Path) -> None:
    from stable_baselines3.common.callbacks import BaseCallback

    from sb3_stream import DivergenceError

    class KeepState(BaseCallback):
        """The state after every step (the state before the next one), by step count."""

        def __init__(self) -> None:
            super().__init__()
            self.states: dict[int, dict[str, torch.Tensor]] = {}

        def _on_training_start(self) -> None:
            self.states[self.model.num_timesteps] = _state(self.model)

        def _on_step(self) -> bool:
            self.states[self.model.num_timesteps] = _state(self.model)
            return True

    model = DIVERGING[case]()
    keep = KeepState()
    with pytest.raises(DivergenceError, match=r"Nothing of this step was written|not finite"):
        model.learn(3000, callback=keep)
    # the diverging step is not counted, and the state is the one before it (an autograd learner also undoes an
    # update whose outputs turned out non-finite at the next step)
    expected = keep.states[model.num_timesteps]
    after = _state(model)
    assert after.keys() == expected.keys()
    for key, value in expected.items():
        torch.testing.assert_close(after[key], value, rtol=0, atol=0, equal_nan=False, msg=key)
    # the model is usable: it saves, loads and trains on with a smaller step size
    model.save(tmp_path / "model.zip")
    loaded = type(model).load(tmp_path / "model.zip", env=gym.make("CartPole-v1"))
    loaded.backend = "auto"  # (the fused kernels' self-check may refuse weights near 1e29: autograd then)
    for group in loaded.policy.optimizer.param_groups:
        group["lr"] = 1e-3 if "sgd" in case else 1.0
        group["kappa"] = 2.0
    # (weights grown to ~1e29 before the divergence may fail again at once: never with NaN written)
    with contextlib.suppress(DivergenceError):
        loaded.learn(200, reset_num_timesteps=False)
    assert all(bool(torch.isfinite(p).all()) for p in loaded.policy.parameters())


def test_acting_on_non_finite_inputs_or_weights_raises() -> None:
    from sb3_stream import DivergenceError

    model = StreamQ("MlpPolicy", "CartPole-v1", seed=0)
    with pytest.raises(NonFiniteInputError, match="NaN"):
        model.predict(np.array([0.0, np.nan, 0.0, 0.0], dtype=np.float32))
    with torch.no_grad():
        next(model.policy.q_net.parameters()).fill_(float("nan"))
    with pytest.raises(DivergenceError, match="not finite"):  # (argmax would have answered action 0)
        model.predict(np.zeros(4, dtype=np.float32), deterministic=True)
    ac = StreamAC("MlpPolicy", "Pendulum-v1", seed=0)
    with torch.no_grad():
        ac.policy.action_net.bias.fill_(float("inf"))
    with pytest.raises(DivergenceError, match="not finite"):
        ac.predict(np.zeros(4, dtype=np.float32), deterministic=True)
