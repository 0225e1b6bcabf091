# DQN baseline (paper Fig. 2, 4, 6).
# MinAtar: the reference DQN of Young & Tian (2019) whose curves the paper plots (conv 16 → FC 128 with ReLU,
# RMSProp 2.5e-4, buffer 100k, batch 32, target every 1000 steps, ε 1 → 0.1 over 100k steps).
# Atari: rl_zoo3's `atari` entry (the paper quotes Rainbow's DQN numbers at 200M frames = 50M steps).

default:
  policy: MlpPolicy
  n_timesteps: !!float 1e6

# === MinAtar (paper Fig. 4, 13): float32 channels-first (C, 10, 10) grids ===
MinAtar/Asterix-v1: &dqn_minatar
  policy: MlpPolicy
  n_timesteps: !!float 5e6
  buffer_size: 100000
  batch_size: 32
  learning_rate: !!float 2.5e-4
  learning_starts: 5000
  target_update_interval: 1000
  train_freq: 1
  gradient_steps: 1
  gamma: 0.99
  exploration_initial_eps: 1.0
  exploration_final_eps: 0.1
  exploration_fraction: 0.02
  policy_kwargs: "dict(features_extractor_class=MinAtarBaselineCNN, net_arch=[128],
                       optimizer_class=th.optim.RMSprop,
                       optimizer_kwargs=dict(alpha=0.95, centered=True, eps=0.01))"
  env_wrapper: sb3_stream.envs.MinAtarObservation
MinAtar/Breakout-v1: *dqn_minatar
MinAtar/Freeway-v1: *dqn_minatar
MinAtar/Seaquest-v1: *dqn_minatar
MinAtar/SpaceInvaders-v1: *dqn_minatar

# === Atari (paper Fig. 2, 6, 9, 10) ===
# rl_zoo3's standard Atari setup (SB3 AtariWrapper: clipped rewards, /255 in the policy); frameskip 1 / no sticky
# actions in ALE itself (the wrapper repeats actions 4 times). The LaTeX source names 8 of the 16 games
# of Fig. 10 (listed here); the `atari` entry covers any other ALE/<Game>-v5 id.
atari: &dqn_atari
  policy: CnnPolicy
  n_timesteps: !!float 5e7
  buffer_size: 100000
  learning_rate: !!float 1e-4
  batch_size: 32
  learning_starts: 100000
  target_update_interval: 1000
  train_freq: 4
  gradient_steps: 1
  exploration_fraction: 0.1
  exploration_final_eps: 0.01
  optimize_memory_usage: false
  env_kwargs:
    frameskip: 1
    repeat_action_probability: 0.0
  env_wrapper:
    - stable_baselines3.common.atari_wrappers.AtariWrapper
  frame_stack: 4
ALE/Alien-v5: *dqn_atari
ALE/Asterix-v5: *dqn_atari
ALE/Boxing-v5: *dqn_atari
ALE/Breakout-v5: *dqn_atari
ALE/Enduro-v5: *dqn_atari
ALE/Freeway-v5: *dqn_atari
ALE/MsPacman-v5: *dqn_atari
ALE/Pong-v5: *dqn_atari

# === Classic control (quick runs, tests) ===
CartPole-v1:  # rl_zoo3's tuned entry
  n_timesteps: !!float 5e4
  policy: MlpPolicy
  learning_rate: !!float 2.3e-3
  batch_size: 64
  buffer_size: 100000
  learning_starts: 1000
  gamma: 0.99
  target_update_interval: 10
  train_freq: 256
  gradient_steps: 128
  exploration_fraction: 0.16
  exploration_final_eps: 0.04
  policy_kwargs: "dict(net_arch=[256, 256])"
