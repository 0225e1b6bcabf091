"""
The Electricity Transformer Temperature (ETT) prediction task of the stream-x paper (Sec. 4.5,
"Learning how to predict the future"; App. F.1) as a gymnasium environment for Stream TD(λ).

The series is one long episode. At time step ``t`` (row ``t`` of the CSV) the observation is the six
load features of that row plus the oil temperature of the previous row,
``O_t = (HUFL_t, HULL_t, MUFL_t, MULL_t, LUFL_t, LULL_t, OT_{t-1})``, and the agent state is the
vector of memory traces ``M_t = β M_{t-1} + (1 − β) O_t`` (β = 0.999, ``M_{-1} = 0``), bias-corrected as
the official code does, ``S_t = M_t / (1 − β^n)`` after ``n`` observations (``bias_correction=False`` gives
the uncorrected ``S_t = M_t`` of the paper's text, which starts at ``(1 − β) O`` and needs ~1/(1 − β) steps to
reach the level of the series). The paper says "Those memory traces are used as the agent state", so by default
the state is the traces only (``include_observation=True`` appends them to the raw observation instead).

The cumulant is the oil temperature, chosen as an entry of the observation vector ("nexting"): the
reward of the step from ``t`` to ``t + 1`` is ``c_{t+1} = OT_t``, the value that first appears in
``O_{t+1}``. At time ``t`` the agent has seen the temperatures up to ``OT_{t-1}``, so the value
``v(S_t)`` predicts ``G_t = Σ_k γ^k c_{t+k+1} = OT_t + γ OT_{t+1} + …``, all still unobserved. The
first step uses row 1 (row 0 has no previous temperature), the action is a single dummy action
(``Discrete(1)``), and the episode ends with ``truncated=True`` at the last row: the series stops,
its last state is not terminal. :func:`ett_discounted_returns` gives the true returns for evaluation.

The official code aligns them differently: its observation of row ``t`` holds all seven columns, ``OT_t``
included (min-max scaled), and the cumulant of the step from ``t`` is ``OT_{t+2}``, so ``OT_{t+1}`` is never
predicted. Here every temperature is predicted before it is observed, and the cumulant keeps its units.
"""

from __future__ import annotations

import csv
import os
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

#: The six load features of the ETT datasets (high / middle / low useful and useless load).
ETT_FEATURE_COLUMNS = ("HUFL", "HULL", "MUFL", "MULL", "LUFL", "LULL")
#: The oil temperature column (the cumulant).
ETT_TARGET_COLUMN = "OT"


def load_ett_csv(
    csv_path: str | os.PathLike[str],
    feature_columns: Sequence[str] = ETT_FEATURE_COLUMNS,
    target_column: str = ETT_TARGET_COLUMN,
) -> tuple[np.ndarray, np.ndarray]:
    """
    Read an ETT-format CSV (header ``date,HUFL,HULL,MUFL,MULL,LUFL,LULL,OT``; the ``date`` column and
    any other extra column are ignored).

    :param csv_path: path of the CSV file
    :param feature_columns: names of the load-feature columns
    :param target_column: name of the oil-temperature column
    :return: ``(features, target)``: float64 arrays of shape ``(n_rows, len(feature_columns))`` and ``(n_rows,)``
    """
    path = os.fspath(csv_path)
    if not os.path.isfile(path):
        raise FileNotFoundError(
            f"ETT CSV file not found: {path!r} (expected a CSV with columns "
            f"date,{','.join(ETT_FEATURE_COLUMNS)},{ETT_TARGET_COLUMN}, e.g. ETTh2.csv or ETTm2.csv)"
        )
    columns = [*feature_columns, target_column]
    with open(path, newline="") as file:
        reader = csv.reader(file)
        header = next(reader, None)
        if header is None:
            raise ValueError(f"ETT CSV file {path!r} is empty: expected a header with columns {columns}")
        header = [name.strip() for name in header]
        missing = [name for name in columns if name not in header]
        if missing:
            raise ValueError(f"ETT CSV file {path!r} lacks the columns {missing}: found {header}, expected {columns}")
        indices = [header.index(name) for name in columns]
        rows = []
        for line_number, row in enumerate(reader, start=2):
            if not row:
                continue
            try:
                rows.append([float(row[i]) for i in indices])
            except (ValueError, IndexError) as error:
                raise ValueError(
                    f"ETT CSV file {path!r}, line {line_number}: cannot read {columns} from {row}"
                ) from error
    data = np.asarray(rows, dtype=np.float64).reshape(-1, len(columns))
    if not np.all(np.isfinite(data)):
        raise ValueError(f"ETT CSV file {path!r} contains non-finite values in the columns {columns}")
    return data[:, :-1], data[:, -1]


def ett_discounted_returns(cumulants: Sequence[float] | np.ndarray, gamma: float) -> np.ndarray:
    """
    The true discounted returns of a cumulant sequence, computed backwards:
    ``G_t = c_{t+1} + γ G_{t+1}``, i.e. ``G_t = Σ_k γ^k c_{t+k+1}``.

    ``cumulants[t]`` is the reward received on the step taken from time ``t`` (``c_{t+1}``, e.g. the
    rewards of :class:`ETTStreamEnv` in order), so ``returns[t]`` is the target of ``v(S_t)``. The
    sequence is treated as ending after its last element (no cumulants beyond it), so the last
    ~``1 / (1 − γ)`` returns are truncated sums.

    :param cumulants: 1-D sequence of cumulants
    :param gamma: discount factor in ``[0, 1]``
    :return: float64 array of returns, same length as ``cumulants``
    """
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"Invalid gamma={gamma!r}: expected a discount factor in [0, 1]")
    values = np.asarray(cumulants, dtype=np.float64)
    if values.ndim != 1:
        raise ValueError(f"cumulants must be a 1-D sequence, got shape {values.shape}")
    returns = np.empty_like(values)
    running = 0.0
    for t in range(len(values) - 1, -1, -1):
        running = float(values[t]) + gamma * running
        returns[t] = running
    return returns


class ETTStreamEnv(gym.Env[np.ndarray, np.int64]):
    """
    The ETT time series as a one-episode prediction environment (see the module docstring).

    :param csv_path: path of an ETT-format CSV (e.g. ``ETTh2.csv``, ``ETTm2.csv``)
    :param memory_beta: decay ``β`` of the memory traces ``S ← β S + (1 − β) O``, in ``[0, 1)`` (paper: 0.999)
    :param include_observation: agent state = ``[O_t, S_t]`` (14 numbers) instead of the traces ``S_t``
        only (7 numbers, the paper's choice)
    :param bias_correction: divide the memory traces by ``1 − β^n`` after ``n`` observations (the official
        code's state; ``False``: the raw traces of the paper's text, which start near 0)
    :param max_episode_steps: optional cap on the number of steps (default: the whole series, ``n_rows − 2``
        steps); the episode then ends with ``truncated=True`` earlier
    :param feature_columns: names of the load-feature columns
    :param target_column: name of the oil-temperature column (the cumulant)
    """

    def __init__(
        self,
        csv_path: str | os.PathLike[str],
        memory_beta: float = 0.999,
        include_observation: bool = False,
        bias_correction: bool = True,
        max_episode_steps: int | None = None,
        feature_columns: Sequence[str] = ETT_FEATURE_COLUMNS,
        target_column: str = ETT_TARGET_COLUMN,
    ) -> None:
        super().__init__()
        if not 0.0 <= memory_beta < 1.0:
            raise ValueError(f"Invalid memory_beta={memory_beta!r}: expected a trace decay in [0, 1)")
        self.csv_path = os.fspath(csv_path)
        self.features, self.target = load_ett_csv(csv_path, feature_columns, target_column)
        n_rows = len(self.target)
        if n_rows < 3:
            raise ValueError(f"ETT CSV file {self.csv_path!r} has {n_rows} data rows: expected at least 3")
        n_steps = n_rows - 2
        if max_episode_steps is not None:
            if max_episode_steps < 1:
                raise ValueError(
                    f"Invalid max_episode_steps={max_episode_steps!r}: expected a positive integer or None"
                )
            n_steps = min(n_steps, max_episode_steps)
        self.n_steps = n_steps
        self.memory_beta = float(memory_beta)
        self.include_observation = include_observation
        self.bias_correction = bias_correction
        self.observation_dim = len(feature_columns) + 1
        state_dim = 2 * self.observation_dim if include_observation else self.observation_dim
        self.observation_space = spaces.Box(low=-np.inf, high=np.inf, shape=(state_dim,), dtype=np.float32)
        self.action_space = spaces.Discrete(1)
        self._row = 1
        self._traces = np.zeros(self.observation_dim, dtype=np.float64)
        #: observations folded into the traces since the reset
        self._n_traced = 0

    @property
    def cumulants(self) -> np.ndarray:
        """
        The rewards of one episode in order (``cumulants[t] = c_{t+1} = OT_t``), the input of
        :func:`ett_discounted_returns`.
        """
        return self.target[1 : 1 + self.n_steps].copy()

    def observation_at(self, row: int) -> np.ndarray:
        """
        :param row: a row index ``≥ 1`` of the series
        :return: the raw observation ``O_row``: the load features of ``row`` and the temperature of ``row − 1``
        """
        return np.append(self.features[row], self.target[row - 1])

    def _state(self, observation: np.ndarray) -> np.ndarray:
        self._traces *= self.memory_beta
        self._traces += (1.0 - self.memory_beta) * observation
        self._n_traced += 1
        traces = self._traces / (1.0 - self.memory_beta**self._n_traced) if self.bias_correction else self._traces
        if self.include_observation:
            return np.concatenate([observation, traces]).astype(np.float32)
        return traces.astype(np.float32)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """
        Restart the series at row 1 with zero memory traces.

        :param seed: unused (the task is deterministic), passed to ``gymnasium.Env.reset``
        :param options: unused
        :return: the first agent state and an info dict with the ``row`` index
        """
        super().reset(seed=seed)
        self._row = 1
        self._traces = np.zeros(self.observation_dim, dtype=np.float64)
        self._n_traced = 0
        return self._state(self.observation_at(self._row)), {"row": self._row}

    def step(self, action: int | np.integer) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """
        Move one row forward.

        :param action: the dummy action (must be 0)
        :return: ``(state, reward, terminated, truncated, info)`` with reward ``OT`` of the row just left,
            ``terminated=False`` always and ``truncated=True`` at the end of the series
        """
        if not self.action_space.contains(action):
            raise ValueError(f"Invalid action {action!r}: ETTStreamEnv has a single dummy action 0")
        if self._row > self.n_steps:
            raise RuntimeError("ETTStreamEnv: the series has ended (truncated=True was returned): call reset()")
        reward = float(self.target[self._row])
        self._row += 1
        state = self._state(self.observation_at(self._row))
        truncated = self._row > self.n_steps
        return state, reward, False, truncated, {"row": self._row}
