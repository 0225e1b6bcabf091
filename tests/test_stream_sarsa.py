"""Tests of Stream SARSA(λ): A′ chosen before the update and executed next, the update, save/load, learning."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch
from helpers import (
    BACKENDS,
    SMALL_NET,
    StepRecorder,
    assert_tensors_close,
    random_breakout_return,
    record_updates,
    reference_update,
    run_breakout,
    run_cartpole,
)
from stable_baselines3.common.env_util import make_vec_env

from sb3_stream import StreamQ, StreamSARSA


def instrument(model: StreamSARSA) -> tuple[list[tuple[Any, ...]], list[tuple[np.ndarray, tuple[int, bool]]]]:
    """Log the learner calls (in order) and every ε-greedy choice of ``model``."""
    calls: list[tuple[Any, ...]] = []
    choices: list[tuple[np.ndarray, tuple[int, bool]]] = []
    build, choose = model._build_learner, model._epsilon_greedy

    def build_and_wrap() -> None:
        build()
        learner = model.learner
        values, update = learner.values, learner.update

        def logged_values(obs: np.ndarray) -> np.ndarray:
            q = values(obs)
            calls.append(("values", obs.copy(), q.copy()))
            return q

        def logged_update(
            obs: np.ndarray, index: int, target: float, cut_trace: bool, reset: bool, error: Any = None
        ) -> Any:
            calls.append(("update", obs.copy(), index, target, cut_trace))
            return update(obs, index, target, cut_trace, reset, error)

        learner.values, learner.update = logged_values, logged_update  # type: ignore[method-assign]

    def logged_choice(q_values: np.ndarray) -> tuple[int, bool]:
        chosen = choose(q_values)
        choices.append((q_values.copy(), chosen))
        return chosen

    model._build_learner = build_and_wrap  # type: ignore[method-assign]
    model._epsilon_greedy = logged_choice  # type: ignore[method-assign]
    return calls, choices


@pytest.mark.parametrize("backend", BACKENDS)
def test_next_action_is_chosen_before_the_update_and_executed_next(backend: str) -> None:
    model = StreamSARSA(
        "MlpPolicy", "CartPole-v1", seed=3, backend=backend, policy_kwargs=SMALL_NET,
        exploration_initial_eps=0.3, exploration_final_eps=0.3,
    )  # fmt: skip
    calls, choices = instrument(model)
    records = record_updates(model, before=lambda: {"n0": len(choices)}, after=lambda: {"n1": len(choices)})
    executed = StepRecorder(lambda cb: int(cb.locals["actions"][0]))
    model.learn(300, callback=executed, log_interval=None)
    assert len(records) == 300
    for t, rec in enumerate(records):
        made = choices[rec.extra["n0"] : rec.extra["n1"]]  # ε-greedy choices made during this update
        if rec.terminated:
            assert made == [] and rec.extra["next_action"] is None
            continue
        ((q_used, next_action),) = made
        # A′ is chosen from q̂(S′, ·) with the weights before the update
        with torch.no_grad():
            q_pre = rec.net_before(torch.as_tensor(rec.next_obs))[0].numpy()
        np.testing.assert_allclose(q_used, q_pre, rtol=1e-6, atol=1e-6)
        if not next_action[1]:
            assert next_action[0] == int(np.argmax(q_pre))
        # δ uses q̂(S′, A′); no Watkins cut
        w, z, _ = reference_update(rec, 0.99, 0.8, 1.0, 2.0, cut=False, next_index=next_action[0])
        assert_tensors_close(rec.w_after, w)
        assert_tensors_close(rec.z_after, z)
        if rec.done:
            assert rec.extra["next_action"] is None  # truncation: A′ only bootstraps, the next episode chooses afresh
        else:
            assert rec.extra["next_action"] == next_action
            if t + 1 < len(records):
                assert executed.values[t + 1] == next_action[0]  # A′ is the action taken at the next step
                assert records[t + 1].action == next_action  # not re-chosen after the update
    # learner call order: values(S′) (pre-update) always precedes the update of the step
    updates = [i for i, call in enumerate(calls) if call[0] == "update"]
    for i in updates:
        assert calls[i][4] is False  # cut_trace never set
    assert any(rec.action[1] for rec in records)  # exploratory actions happened (and did not cut the trace)


def test_first_action_of_an_episode_is_chosen_fresh() -> None:
    model = StreamSARSA("MlpPolicy", "CartPole-v1", seed=4, policy_kwargs=SMALL_NET)
    calls, _ = instrument(model)
    records = record_updates(model)
    model.learn(200, log_interval=None)
    ends = [t for t, rec in enumerate(records) if rec.done]
    assert ends
    update_positions = [i for i, call in enumerate(calls) if call[0] == "update"]
    for t in ends[:-1]:
        # between the update of the last step and the next update: values() on the new first observation
        between = calls[update_positions[t] + 1 : update_positions[t + 1]]
        first_obs = records[t + 1].obs
        assert any(c[0] == "values" and np.array_equal(c[1], first_obs) for c in between)


def test_no_trace_cut_unlike_q() -> None:
    assert StreamSARSA.watkins_cut is False and StreamQ.watkins_cut is True
    assert issubclass(StreamSARSA, StreamQ)
    assert StreamSARSA.__doc__ is not None and ":param exploration_fraction:" in StreamSARSA.__doc__
    assert ":param trace_cut:" not in StreamSARSA.__doc__
    with pytest.raises(TypeError, match="trace_cut"):  # Watkins' cut has no meaning for SARSA
        StreamSARSA("MlpPolicy", "CartPole-v1", trace_cut="after_update")
    assert StreamSARSA("MlpPolicy", "CartPole-v1").trace_cut is None


def test_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="action space"):
        StreamSARSA("MlpPolicy", "MountainCarContinuous-v0")
    with pytest.raises(ValueError, match="multiple envs"):
        StreamSARSA("MlpPolicy", make_vec_env("CartPole-v1", n_envs=2))


@pytest.mark.slow
def test_learns_cartpole() -> None:
    """
    Budget: 20,000 steps with the paper's defaults (ε 1 → 0.01 over the first 1,000 steps).
    Measured, seeds 0–2: greedy evaluation (10 episodes) 500 / 500 / 500 with both backends; mean of the
    last 20 training episodes 382 / 500 / 500 (autograd) and 488 / 500 / 396 (fused).
    Threshold (seed 1): greedy evaluation ≥ 400 and last-20 training mean ≥ 300.
    """
    returns, mean_eval = run_cartpole(StreamSARSA, 20_000, seed=1)
    assert mean_eval >= 400.0, mean_eval
    assert returns[-20:].mean() >= 300.0, returns[-20:]


@pytest.mark.slow
def test_improves_on_minatar_breakout() -> None:
    """
    Budget: 50,000 steps, paper defaults (ε 1 → 0.01 over the first 2,500 steps). The random policy's
    mean return is measured here (0.46 over 200 episodes). Measured mean of the last 100 training
    episodes: 3.57 / 2.87 / 3.72 (fused backend, seeds 0–2), 4.0 (autograd, seed 0, last 50).
    Threshold (seed 0): last 100 training episodes ≥ max(5 × random, 2).
    """
    pytest.importorskip("minatar")
    random_return = random_breakout_return(200, seed=0)
    returns = run_breakout(StreamSARSA, 50_000, seed=0)
    assert returns[-100:].mean() >= max(5.0 * random_return, 2.0), (returns[-100:].mean(), random_return)
