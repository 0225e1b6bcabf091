"""
``learn`` of every algorithm with both backends, through SB3's own machinery: callbacks called after every
step, logging of the per-update statistics (the means of what the updates report), seeding, learning in
pieces, stopping from a callback.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from helpers import assert_same_snapshot, snapshot
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure

from sb3_stream import StreamAC, StreamQ, StreamSARSA, StreamTD
from sb3_stream.common.base import StreamAlgorithm

SMALL = {"policy_kwargs": {"net_arch": [32, 32]}}
#: (class, env id, keyword arguments); ε constant so that learning in pieces sees the same schedule
CASES: dict[str, tuple[type[StreamAlgorithm], str, dict[str, Any]]] = {
    "StreamAC-gaussian": (StreamAC, "Pendulum-v1", {}),
    "StreamAC-softmax": (StreamAC, "CartPole-v1", {}),
    "StreamQ": (StreamQ, "CartPole-v1", {"exploration_initial_eps": 0.2, "exploration_final_eps": 0.2, **SMALL}),
    "StreamSARSA": (StreamSARSA, "CartPole-v1", {"exploration_initial_eps": 0.2, "exploration_final_eps": 0.2}),
    "StreamTD": (StreamTD, "CartPole-v1", SMALL),
}
#: what each algorithm logs under ``train/`` (besides learning_rate and n_updates)
LOGGED = {
    StreamAC: {"abs_td_error", "entropy", "actor_scaled_fraction", "actor_step_scale", "critic_scaled_fraction"},
    StreamQ: {"abs_td_error", "scaled_fraction", "step_scale", "non_greedy_fraction"},
    StreamSARSA: {"abs_td_error", "scaled_fraction", "step_scale", "non_greedy_fraction"},
    StreamTD: {"abs_td_error", "scaled_fraction", "step_scale"},
}


def make(name: str, backend: str, seed: int = 0) -> StreamAlgorithm:
    cls, env_id, kwargs = CASES[name]
    return cls("MlpPolicy", gym.make(env_id), seed=seed, backend=backend, **kwargs)


class CountSteps(BaseCallback):
    """Counts ``on_step`` calls and checks that the step's locals are there; stops after ``stop_at`` steps."""

    def __init__(self, stop_at: int | None = None) -> None:
        super().__init__()
        self.stop_at = stop_at
        self.timesteps: list[int] = []

    def _on_step(self) -> bool:
        assert {"actions", "new_obs", "rewards", "dones", "infos"} <= self.locals.keys()
        self.timesteps.append(self.model.num_timesteps)
        return self.stop_at is None or self.n_calls < self.stop_at


@pytest.mark.parametrize("name", list(CASES))
def test_learn_calls_back_every_step_and_logs_the_update_statistics(tmp_path: Path, name: str, backend: str) -> None:
    model = make(name, backend)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    counter = CountSteps()
    model.learn(300, callback=counter, log_interval=10_000)  # (one dump, at the end)
    assert model.learner_backend == backend
    assert counter.timesteps == list(range(1, 301))
    assert model._n_updates == 300
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    logged = {key.removeprefix("train/") for key in header if key.startswith("train/")}
    assert LOGGED[type(model)] | {"learning_rate", "n_updates"} <= logged
    assert "config/backend" in header


@pytest.mark.parametrize("name", list(CASES))
def test_logged_statistics_are_the_means_of_the_updates(name: str, backend: str) -> None:
    """The learner's sums (kept by the fused kernels themselves) equal the sums of the updates' reports."""
    model = make(name, backend)
    reports: list[tuple[float, ...]] = []
    build = model._build_learner

    def build_and_spy() -> None:
        build()
        learner: Any = model.learner
        method = "update_and_act" if isinstance(model, StreamAC) else "update"
        original = getattr(learner, method)

        def spy(*args: Any, **kwargs: Any) -> Any:
            info = original(*args, **kwargs)
            reports.append(tuple(info))
            return info

        setattr(learner, method, spy)

    model._build_learner = build_and_spy  # type: ignore[method-assign]
    model.learn(150, log_interval=None)
    model.learn(100, reset_num_timesteps=False, log_interval=None)  # the first learner's sums survive it
    model._collect_statistics()
    count, sums = model._statistics_count, model._statistics_sums
    r = np.array(reports)
    assert count == len(reports) == 250
    if isinstance(model, StreamAC):
        expected = {
            "abs_td_error": np.abs(r[:, 0]).sum(),
            "entropy": r[:, 1].sum(),
            "actor_scaled_fraction": (r[:, 2] < 1).sum(),
            "actor_step_scale": r[:, 2].sum(),
            "critic_scaled_fraction": (r[:, 3] < 1).sum(),
            "critic_step_scale": r[:, 3].sum(),
        }
    else:
        expected = {
            "abs_td_error": np.abs(r[:, 0]).sum(),
            "scaled_fraction": (r[:, 1] < 1).sum(),
            "step_scale": r[:, 1].sum(),
        }
    assert sums == pytest.approx(expected, rel=1e-9)


@pytest.mark.parametrize("name", list(CASES))
def test_same_seed_same_run_and_pieces_equal_one_learn(name: str, backend: str) -> None:
    """Two runs with one seed are bit-identical, also when one of them learns in three pieces."""
    runs = []
    for pieces in ([300], [120, 1, 179]):
        model = make(name, backend, seed=4)
        for steps in pieces:
            model.learn(steps, reset_num_timesteps=False, log_interval=None)
        runs.append(snapshot(model))
    assert_same_snapshot(runs[1], runs[0])
    other = make(name, backend, seed=5)
    other.learn(300, log_interval=None)
    first = next(key for key in runs[0] if key.endswith("weight"))
    assert not np.array_equal(snapshot(other)[first].numpy(), runs[0][first].numpy())


@pytest.mark.parametrize("name", ["StreamAC-gaussian", "StreamQ"])
def test_a_callback_returning_false_stops_learning(name: str, backend: str) -> None:
    model = make(name, backend)
    model.learn(500, callback=CountSteps(stop_at=37), log_interval=None)
    assert model.num_timesteps == 37


def test_the_learner_trusts_its_kept_results_only_while_no_callback_runs(backend: str) -> None:
    """Without a callback nothing else runs between two steps; with one (or after learn) the learner checks."""
    model = make("StreamAC-gaussian", backend)
    seen: list[bool] = []
    build = model._build_learner

    def build_and_spy() -> None:
        build()
        learner: Any = model.learner
        original = learner.update_and_act

        def spy(*args: Any) -> Any:
            seen.append(learner.external_writes)
            return original(*args)

        learner.update_and_act = spy

    model._build_learner = build_and_spy  # type: ignore[method-assign]
    model.learn(20, log_interval=None)
    assert seen == [False] * 20 and model.learner is not None and model.learner.external_writes
    model.learn(20, callback=CountSteps(), reset_num_timesteps=False, log_interval=None)
    assert seen[20:] == [True] * 20


@pytest.mark.parametrize("name", list(CASES))
def test_overshoot_diagnostic_is_logged(tmp_path: Path, name: str, backend: str) -> None:
    """``overshoot_info=True``: every update is checked and the fraction is logged (off by default)."""
    cls, env_id, kwargs = CASES[name]
    model = cls("MlpPolicy", gym.make(env_id), seed=0, backend=backend, overshoot_info=True, **kwargs)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(300, log_interval=10_000)
    header, row = (tmp_path / "progress.csv").read_text().splitlines()[:2]
    fraction = float(row.split(",")[header.split(",").index("train/overshoot_fraction")])
    assert 0.0 <= fraction <= 0.05  # ObGD: δ keeps its sign after almost every update
    plain = make(name, backend)
    plain.learn(50, log_interval=None)
    assert plain._overshoot_counts == [0, 0]


def test_overshooting_is_rare_with_obgd_and_common_without() -> None:
    """The diagnostic sees what ObGD prevents: plain SGD at α = 0.5 overshoots on CartPole, ObGD almost never."""
    counts = {}
    for optimizer in ("ObGD", "SGD"):
        model = StreamQ(
            "MlpPolicy", "CartPole-v1", seed=0, optimizer=optimizer, learning_rate=1.0 if optimizer == "ObGD" else 0.5,
            overshoot_info=True,
        )  # fmt: skip
        model.learn(2000, log_interval=None)
        checked, overshot = model._overshoot_counts
        assert checked == 2000
        counts[optimizer] = overshot / checked
    assert counts["ObGD"] <= 0.01 < 0.05 <= counts["SGD"], counts
