# MinAtar (paper Fig. 4 and 13): stream Q(λ) / SARSA(λ) vs their classic versions and DQN1 / DQN,
# 30 seeds × 5M steps.
#   python -m sb3_stream.experiments.sweep --grid sb3_stream/experiments/grids/minatar.yml --results results/minatar
n_seeds: 30
checkpoint_freq: 250000
log_freq: 10000
envs:
  - MinAtar/Asterix-v1
  - MinAtar/Breakout-v1
  - MinAtar/Freeway-v1
  - MinAtar/Seaquest-v1
  - MinAtar/SpaceInvaders-v1
configs:
  stream_q: {}
  classic_q: {}
  stream_sarsa: {}
  classic_sarsa: {}
  dqn1: {}
  dqn: {}
