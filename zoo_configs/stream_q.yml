# Stream Q(λ) (paper Alg. 8): the paper's single hyperparameter set (App. F).
# LayerNorm + LeakyReLU networks (MinAtar: conv 16 3×3 → FC 128; Atari: 3 convs → FC 256 → FC 128; MLP
# 128×128 otherwise), SparseInit 90%, ObGD α = 1, κ = 2, γ = 0.99, λ = 0.8, ε-greedy 1.0 → 0.01 reached
# at 5% of the steps; observation normalization (inside the policy, saved in the model zip) and reward
# scaling, no time feature. 5M steps on MinAtar, 50M steps (200M frames) on Atari.

default: &stream_q
  policy: MlpPolicy
  n_timesteps: !!float 5e6
  learning_rate: 1.0
  gamma: 0.99
  lamda: 0.8
  kappa: 2.0
  exploration_initial_eps: 1.0
  exploration_final_eps: 0.01
  exploration_fraction: 0.05
  optimizer: ObGD
  layer_norm: true
  sparse_init: true
  normalize_observations: true
  scale_rewards: true
  time_feature: false
  policy_kwargs: "dict(net_arch=[128, 128])"

# === MinAtar (paper Fig. 4, 13): float32 channels-first (C, 10, 10) grids ===
MinAtar/Asterix-v1: &stream_q_minatar
  <<: *stream_q
  policy: CnnPolicy
  n_timesteps: !!float 5e6
  # the conv body (MinAtarCNN / AtariCNN, picked from the observation shape) → FC 128 → head
  policy_kwargs: "dict(net_arch=[128])"
  env_wrapper: sb3_stream.envs.MinAtarObservation
MinAtar/Breakout-v1: *stream_q_minatar
MinAtar/Freeway-v1: *stream_q_minatar
MinAtar/Seaquest-v1: *stream_q_minatar
MinAtar/SpaceInvaders-v1: *stream_q_minatar

# === Atari (paper Fig. 2, 6, 9, 10) ===
# The paper's Atari preprocessing (App. F) around rl_zoo3's innermost Monitor; frameskip 1 / no sticky
# actions in ALE itself (the wrapper repeats actions 4 times). The LaTeX source names 8 of the 16 games
# of Fig. 10 (listed here); the `atari` entry covers any other ALE/<Game>-v5 id.
atari: &stream_q_atari
  <<: *stream_q
  policy: CnnPolicy
  n_timesteps: !!float 5e7
  # the conv body (MinAtarCNN / AtariCNN, picked from the observation shape) → FC 128 → head
  policy_kwargs: "dict(net_arch=[128])"
  env_kwargs:
    frameskip: 1
    repeat_action_probability: 0.0
  env_wrapper: sb3_stream.zoo.wrappers.stream_atari_wrapper
ALE/Alien-v5: *stream_q_atari
ALE/Asterix-v5: *stream_q_atari
ALE/Boxing-v5: *stream_q_atari
ALE/Breakout-v5: *stream_q_atari
ALE/Enduro-v5: *stream_q_atari
ALE/Freeway-v5: *stream_q_atari
ALE/MsPacman-v5: *stream_q_atari
ALE/Pong-v5: *stream_q_atari

# === Classic control (quick runs, tests) ===
CartPole-v1:
  <<: *stream_q
  n_timesteps: !!float 1e5
