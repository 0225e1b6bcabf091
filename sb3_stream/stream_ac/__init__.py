from sb3_stream.stream_ac.policies import CnnPolicy, MlpPolicy, StreamACPolicy
from sb3_stream.stream_ac.stream_ac import AutogradACLearner, StreamAC

__all__ = ["AutogradACLearner", "CnnPolicy", "MlpPolicy", "StreamAC", "StreamACPolicy"]
