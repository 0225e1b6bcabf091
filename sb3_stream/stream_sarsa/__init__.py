from sb3_stream.stream_q.policies import AtariPolicy, CnnPolicy, MinAtarPolicy, MlpPolicy, StreamQPolicy
from sb3_stream.stream_sarsa.stream_sarsa import StreamSARSA

__all__ = ["AtariPolicy", "CnnPolicy", "MinAtarPolicy", "MlpPolicy", "StreamQPolicy", "StreamSARSA"]
