"""sb3_stream: streaming deep reinforcement learning (the stream-x algorithms) for Stable-Baselines3."""

from sb3_stream.common.init import lecun_init_, sparse_init_
from sb3_stream.common.layers import LayerNormLeakyReLU
from sb3_stream.common.normalize import StreamNormalize, WelfordMeanVar
from sb3_stream.common.optim import AdaptiveObGD, ObGD, TraceAdam, TraceSGD
from sb3_stream.common.utils import DivergenceError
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
    "StreamAC",
    "StreamNormalize",
    "StreamQ",
    "StreamSARSA",
    "StreamTD",
    "TraceAdam",
    "TraceSGD",
    "WelfordMeanVar",
    "__version__",
    "lecun_init_",
    "sparse_init_",
]
