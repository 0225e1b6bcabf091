from sb3_stream.stream_td.policies import CnnValuePolicy, MlpPolicy, StreamValuePolicy
from sb3_stream.stream_td.stream_td import CumulantWrapper, StreamTD

__all__ = ["CnnValuePolicy", "CumulantWrapper", "MlpPolicy", "StreamTD", "StreamValuePolicy"]
