# Classic Q(λ) (paper App. F): Adam instead of ObGD, without the stream-x components.
# Adam lr 1e-5, betas (0.9, 0.999), eps 1e-4; no LayerNorm, dense LeCun init, no observation
# normalization or reward scaling. Same networks, λ, traces and ε schedule as the stream version.

default: &classic_q
  policy: MlpPolicy
  n_timesteps: !!float 5e6
  learning_rate: !!float 1e-5
  gamma: 0.99
  lamda: 0.8
  kappa: 2.0
  exploration_initial_eps: 1.0
  exploration_final_eps: 0.01
  exploration_fraction: 0.05
  optimizer: Adam
  optimizer_kwargs:
    betas: [0.9, 0.999]
    eps: !!float 1e-4
  layer_norm: false
  sparse_init: false
  normalize_observations: false
  scale_rewards: false
  time_feature: false
  policy_kwargs: "dict(net_arch=[128, 128])"

# === MinAtar (paper Fig. 4, 13): float32 channels-first (C, 10, 10) grids ===
MinAtar/Asterix-v1: &classic_q_minatar
  <<: *classic_q
  policy: CnnPolicy
  n_timesteps: !!float 5e6
  # the conv body (MinAtarCNN / AtariCNN, picked from the observation shape) → FC 128 → head
  policy_kwargs: "dict(net_arch=[128])"
  env_wrapper: sb3_stream.envs.MinAtarObservation
MinAtar/Breakout-v1: *classic_q_minatar
MinAtar/Freeway-v1: *classic_q_minatar
MinAtar/Seaquest-v1: *classic_q_minatar
MinAtar/SpaceInvaders-v1: *classic_q_minatar

# === Atari (paper Fig. 2, 6, 9, 10) ===
# The paper's Atari preprocessing (App. F) around rl_zoo3's innermost Monitor; frameskip 1 / no sticky
# actions in ALE itself (the wrapper repeats actions 4 times). The LaTeX source names 8 of the 16 games
# of Fig. 10 (listed here); the `atari` entry covers any other ALE/<Game>-v5 id.
atari: &classic_q_atari
  <<: *classic_q
  policy: CnnPolicy
  n_timesteps: !!float 5e7
  # the conv body (MinAtarCNN / AtariCNN, picked from the observation shape) → FC 128 → head
  policy_kwargs: "dict(net_arch=[128])"
  env_kwargs:
    frameskip: 1
    repeat_action_probability: 0.0
  # uint8 frames as float32 (same values), as for the other classic agents
  env_wrapper:
    - sb3_stream.zoo.wrappers.stream_atari_wrapper
    - sb3_stream.envs.dmc.Float32Observation
ALE/Alien-v5: *classic_q_atari
ALE/Asterix-v5: *classic_q_atari
ALE/Boxing-v5: *classic_q_atari
ALE/Breakout-v5: *classic_q_atari
ALE/Enduro-v5: *classic_q_atari
ALE/Freeway-v5: *classic_q_atari
ALE/MsPacman-v5: *classic_q_atari
ALE/Pong-v5: *classic_q_atari

# === Classic control (quick runs, tests) ===
CartPole-v1:
  <<: *classic_q
  n_timesteps: !!float 1e5
