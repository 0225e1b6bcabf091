# DQN1 (paper Sec. 4.1, App. F): DQN as a streaming method.
# dqn.yml with a replay buffer and batch of 1, learning from the first step, one update and one target
# network update per step.

default:
  policy: MlpPolicy
  n_timesteps: !!float 1e6

# === MinAtar (paper Fig. 4, 13): float32 channels-first (C, 10, 10) grids ===
MinAtar/Asterix-v1: &dqn1_minatar
  policy: MlpPolicy
  n_timesteps: !!float 5e6
  buffer_size: 1
  batch_size: 1
  learning_rate: !!float 2.5e-4
  learning_starts: 0
  target_update_interval: 1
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
MinAtar/Breakout-v1: *dqn1_minatar
MinAtar/Freeway-v1: *dqn1_minatar
MinAtar/Seaquest-v1: *dqn1_minatar
MinAtar/SpaceInvaders-v1: *dqn1_minatar

# === Atari (paper Fig. 2, 6, 9, 10) ===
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
  target_update_interval: 1
  train_freq: 1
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
