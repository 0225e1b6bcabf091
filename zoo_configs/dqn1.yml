# DQN1 (paper Sec. 4.1, App. F): DQN as a streaming method.
# CleanRL's DQN hyperparameters (the paper's reference implementation) with a replay buffer and batch of 1,
# learning from the first step, one update per step.

default:
  policy: MlpPolicy
  n_timesteps: !!float 1e6

# === MinAtar (paper Fig. 4, 13): float32 channels-first (C, 10, 10) grids ===
# The paper (App. F): "the implementation of CleanRL for DQN with the same hyperparameter set", batch and replay
# buffer sizes of 1, learning from the first step with a train frequency of 1. CleanRL's dqn.py set: Adam at
# 2.5e-4, γ = 0.99, target network copied every 500 steps, ε 1 → 0.05 over the first half of the steps. The network
# is MinAtar's baseline (Young & Tian: conv 16@3×3 → FC 128), which CleanRL does not define for MinAtar.
MinAtar/Asterix-v1: &dqn1_minatar
  policy: MlpPolicy
  n_timesteps: !!float 5e6
  buffer_size: 1
  batch_size: 1
  learning_rate: !!float 2.5e-4
  learning_starts: 0
  target_update_interval: 500
  train_freq: 1
  gradient_steps: 1
  gamma: 0.99
  exploration_initial_eps: 1.0
  exploration_final_eps: 0.05
  exploration_fraction: 0.5
  max_grad_norm: !!float 1e10  # CleanRL does not clip gradients (SB3 clips at 10; its Huber loss stays)
  policy_kwargs: "dict(features_extractor_class=MinAtarBaselineCNN, net_arch=[128])"
  env_wrapper: sb3_stream.envs.MinAtarObservation
MinAtar/Breakout-v1: *dqn1_minatar
MinAtar/Freeway-v1: *dqn1_minatar
MinAtar/Seaquest-v1: *dqn1_minatar
MinAtar/SpaceInvaders-v1: *dqn1_minatar

# === Atari (paper Fig. 2, 6, 9, 10) ===
# CleanRL's dqn_atari.py set (Adam at 1e-4, target network copied every 1,000 steps, ε 1 → 0.01 over the first
# 10% of the steps) with batch and buffer sizes of 1, learning from the first step, train frequency 1 (App. F).
# rl_zoo3's standard Atari setup (SB3 AtariWrapper: clipped rewards, /255 in the policy); frameskip 1 / no sticky
# actions in ALE itself (the wrapper repeats actions 4 times). The LaTeX source names 8 of the 16 games
# of Fig. 10 (listed here); the `atari` entry covers any other ALE/<Game>-v5 id.
atari: &dqn1_atari
  policy: CnnPolicy
  n_timesteps: !!float 5e7
  buffer_size: 1
  learning_rate: !!float 1e-4
  batch_size: 1
  learning_starts: 0
  target_update_interval: 1000
  train_freq: 1
  gradient_steps: 1
  exploration_fraction: 0.1
  exploration_final_eps: 0.01
  max_grad_norm: !!float 1e10  # CleanRL does not clip gradients (SB3 clips at 10; its Huber loss stays)
  optimize_memory_usage: false
  env_kwargs:
    frameskip: 1
    repeat_action_probability: 0.0
  env_wrapper:
    - stable_baselines3.common.atari_wrappers.AtariWrapper
  frame_stack: 4
ALE/Alien-v5: *dqn1_atari
ALE/Asterix-v5: *dqn1_atari
ALE/Boxing-v5: *dqn1_atari
ALE/Breakout-v5: *dqn1_atari
ALE/Enduro-v5: *dqn1_atari
ALE/Freeway-v5: *dqn1_atari
ALE/MsPacman-v5: *dqn1_atari
ALE/Pong-v5: *dqn1_atari

# === Classic control (quick runs, tests) ===
CartPole-v1:  # rl_zoo3's tuned entry, streaming
  n_timesteps: !!float 5e4
  policy: MlpPolicy
  learning_rate: !!float 2.3e-3
  batch_size: 1
  buffer_size: 1
  learning_starts: 0
  gamma: 0.99
  target_update_interval: 1
  train_freq: 1
  gradient_steps: 1
  exploration_fraction: 0.16
  exploration_final_eps: 0.04
  policy_kwargs: "dict(net_arch=[256, 256])"
