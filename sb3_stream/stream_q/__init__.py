from sb3_stream.stream_q.policies import AtariPolicy, CnnPolicy, MinAtarPolicy, MlpPolicy, StreamQPolicy
from sb3_stream.stream_q.stream_q import StreamQ

__all__ = ["AtariPolicy", "CnnPolicy", "MinAtarPolicy", "MlpPolicy", "StreamQ", "StreamQPolicy"]
