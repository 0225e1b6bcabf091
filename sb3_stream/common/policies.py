"""What every stream policy shares: observation normalization as its first stage, and input checks."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.type_aliases import PyTorchObs

from sb3_stream.common.normalize import NonFiniteInputError, ObservationNormalizer
from sb3_stream.common.utils import DivergenceError


class NormalizedInputPolicy:
    """
    Mixin of the stream policies (put it before the SB3 policy class): the policy owns an
    :class:`~sb3_stream.common.normalize.ObservationNormalizer` (``obs_normalizer``), so ``predict``,
    ``forward`` and every other public way of acting take the environment's own observations (plus the
    time feature when trained with it). ``obs_to_tensor`` rejects non-finite observations and explains a
    missing time feature; ``predict`` raises :class:`~sb3_stream.common.utils.DivergenceError` instead of
    returning actions computed from non-finite network outputs.
    """

    observation_space: spaces.Space
    obs_normalizer: ObservationNormalizer

    def _build_normalizer(self, normalize_observations: bool, time_feature: bool, obs_statistics: str) -> None:
        """Create ``obs_normalizer`` (call after ``nn.Module.__init__``)."""
        self.normalize_observations = normalize_observations
        self.time_feature = time_feature
        self.obs_statistics = obs_statistics
        self.obs_normalizer = ObservationNormalizer(
            self.observation_space, normalize_observations, time_feature, statistics=obs_statistics
        )

    def _normalizer_constructor_parameters(self) -> dict[str, Any]:
        return {
            "normalize_observations": self.normalize_observations,
            "time_feature": self.time_feature,
            "obs_statistics": self.obs_statistics,
        }

    def obs_to_tensor(self, observation: np.ndarray | dict[str, np.ndarray]) -> tuple[PyTorchObs, bool]:
        if isinstance(observation, np.ndarray) or np.isscalar(observation) or isinstance(observation, list):
            obs = np.asarray(observation)
            shape = tuple(self.observation_space.shape)  # type: ignore[arg-type]
            if self.time_feature and obs.ndim >= 1 and obs.shape[-1] == shape[-1] - 1:
                raise ValueError(
                    f"This model was trained with the time feature t/T − ½ appended to the observation (shape "
                    f"{shape}), but got shape {obs.shape}: wrap the environment with sb3_stream.TimeFeature(env) "
                    "(Gymnasium) or use model.wrap_eval_env(env), which append it"
                )
            if obs.dtype.kind == "f" and not np.isfinite(obs).all():
                raise NonFiniteInputError(
                    f"The observation holds NaN or Inf values: {obs!r}; a policy cannot act on it"
                )
        return super().obs_to_tensor(observation)  # type: ignore[misc]

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        try:
            actions, state = super().predict(observation, state, episode_start, deterministic)  # type: ignore[misc]
        except ValueError as error:
            if "invalid values" not in str(error):  # (torch's distribution check on non-finite parameters)
                raise
            raise DivergenceError(_NON_FINITE_OUTPUTS) from error
        if actions.dtype.kind == "f" and not np.isfinite(actions).all():
            raise DivergenceError(_NON_FINITE_OUTPUTS)
        return actions, state


_NON_FINITE_OUTPUTS = (
    "The policy's outputs are not finite (NaN or Inf weights, from a diverged training run): it cannot act. "
    "Load an earlier checkpoint, or retrain with a smaller step size."
)
