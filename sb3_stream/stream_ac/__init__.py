from sb3_stream.stream_ac.policies import CnnPolicy, MlpPolicy, StreamACPolicy
from sb3_stream.stream_ac.stream_ac import StreamAC

__all__ = ["CnnPolicy", "MlpPolicy", "StreamAC", "StreamACPolicy"]
