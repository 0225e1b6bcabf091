"""
Stream SARSA(λ): the on-policy action-value method of the stream-x paper (Appendix A).

Per step: take the action ``A`` chosen earlier; observe ``R``, ``S′``; choose ``A′`` ε-greedily from
``q̂(S′, ·)`` with the weights *before* the update; ``δ = R + γ q̂(S′, A′) − q̂(S, A)`` (0 bootstrap if
``S′`` is terminal); ``z ← γλ z + ∇q̂(S, A)``; ObGD step. ``A′`` is the action taken at the next step
(it is not re-chosen with the updated weights). After an episode end the first action of the next
episode is chosen fresh from its first observation; on a time-limit truncation ``A′`` is drawn from
the terminal observation for the bootstrap only. There is no trace cut for exploratory actions.
"""

from __future__ import annotations

from typing import TypeVar

import numpy as np
from stable_baselines3.common.type_aliases import MaybeCallback

from sb3_stream.stream_q.stream_q import StreamQ

SelfStreamSARSA = TypeVar("SelfStreamSARSA", bound="StreamSARSA")

_SARSA_SUMMARY = """
    Stream SARSA(λ) (Elsayed et al., "Streaming Deep Reinforcement Learning Finally Works", App. A):
    SARSA(λ) with ε-greedy actions, one transition at a time, ObGD, no buffer and no target network.
    The next action ``A′`` is chosen from ``q̂(S′, ·)`` before the update, used in
    ``δ = R + γ q̂(S′, A′) − q̂(S, A)``, and executed at the next step (see the module docstring).
    Unlike :class:`~sb3_stream.stream_q.StreamQ` the trace is never cut for exploratory actions
    (only zeroed at episode ends). Defaults, exploration schedule and draws are those of ``StreamQ``.

"""


class StreamSARSA(StreamQ):
    watkins_cut = False
    #: the action chosen for the next step (with its non-greedy flag) by the last update, if any
    _next_action: tuple[int, bool] | None = None

    def _reset_traces(self) -> None:
        super()._reset_traces()
        self._next_action = None

    def _stream_step(self, obs: np.ndarray) -> tuple[tuple[int, bool], np.ndarray]:
        if self._next_action is not None:
            # A ← A′ (chosen before the last update; a list after a load, which stores it as JSON)
            action, non_greedy = self._next_action
            chosen, self._next_action = (int(action), bool(non_greedy)), None
        else:
            chosen = self._epsilon_greedy(self.learner.values(obs))  # first action of an episode
        return chosen, np.array([chosen[0]])

    def _next_value(self, next_obs: np.ndarray, done: bool) -> float:
        """
        ``q̂(S′, A′)`` with ``A′`` ε-greedy from ``q̂(S′, ·)`` (pre-update weights); ``A′`` is kept as the
        action of the next step unless the episode ended.
        """
        q_next = self.learner.values(next_obs)
        next_action = self._epsilon_greedy(q_next)
        if not done:
            self._next_action = next_action
        return float(q_next[next_action[0]])

    def learn(
        self: SelfStreamSARSA,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int | None = 10,
        tb_log_name: str = "StreamSARSA",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfStreamSARSA:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )


# The constructor is StreamQ's: document the same parameters.
assert StreamQ.__doc__ is not None
StreamSARSA.__doc__ = _SARSA_SUMMARY + StreamQ.__doc__[StreamQ.__doc__.index("    :param policy:") :]
