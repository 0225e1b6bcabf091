"""sb3_stream: streaming deep reinforcement learning (the stream-x algorithms) for Stable-Baselines3."""

from sb3_stream.common.init import lecun_init_, sparse_init_
from sb3_stream.common.layers import LayerNormLeakyReLU
from sb3_stream.common.normalize import (
    ObservationNormalizer,
    RewardScaler,
    StreamNormalize,
    TimeFeature,
    VecScaleReward,
    VecTimeFeature,
    WelfordMeanVar,
)
from sb3_stream.common.optim import AdaptiveObGD, ObGD, TraceAdam, TraceSGD
from sb3_stream.common.utils import DivergenceError
from sb3_stream.export import export
from sb3_stream.stream_ac import StreamAC
from sb3_stream.stream_q import StreamQ
from sb3_stream.stream_sarsa import StreamSARSA
from sb3_stream.stream_td import StreamTD

__version__ = "0.1.0"

__all__ = [
    "AdaptiveObGD",
    "DivergenceError",
    "LayerNormLeakyReLU",
    "ObGD",
    "ObservationNormalizer",
    "RewardScaler",
    "StreamAC",
    "StreamNormalize",
    "StreamQ",
    "StreamSARSA",
    "StreamTD",
    "TimeFeature",
    "TraceAdam",
    "TraceSGD",
    "VecScaleReward",
    "VecTimeFeature",
    "WelfordMeanVar",
    "__version__",
    "export",
    "lecun_init_",
    "sparse_init_",
]
