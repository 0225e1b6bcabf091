# Stream AC(λ) (paper Alg. 7): the paper's single hyperparameter set (App. F).
# 128×128 LayerNorm + LeakyReLU actor and critic, SparseInit 90%, ObGD α = 1 (κ_π = 3, κ_v = 2), γ = 0.99,
# λ = 0.8, entropy τ = 0.01; Welford observation normalization (inside the policy, saved in the
# model zip), reward scaling and the time feature. 20M steps on MuJoCo / DMC (use -n to shorten).
# Ablations: -params optimizer:"'Adam'" / layer_norm:False / sparse_init:False / normalize_observations:False
# scale_rewards:False / lamda:0.0 (or a grid in sb3_stream/experiments/grids/).

default: &stream_ac
  policy: MlpPolicy
  n_timesteps: !!float 2e7
  learning_rate: 1.0
  gamma: 0.99
  lamda: 0.8
  entropy_coef: 0.01
  actor_kappa: 3.0
  critic_kappa: 2.0
  optimizer: ObGD
  layer_norm: true
  sparse_init: true
  normalize_observations: true
  scale_rewards: true
  time_feature: auto
  policy_kwargs: "dict(net_arch=dict(pi=[128, 128], vf=[128, 128]))"  # SparseInit sparsity 0.9 (the default)

# === MuJoCo Gym (paper Fig. 2, 3, 5, 11, 12, 14) ===
Hopper-v4: *stream_ac
Walker2d-v4: *stream_ac
HalfCheetah-v4: *stream_ac
Ant-v4: *stream_ac
Humanoid-v4: *stream_ac
HumanoidStandup-v4: *stream_ac

# === DM Control via shimmy (paper Fig. 2, 5, 14) ===
# Flat float32 observations (FlattenObservation + Float32Observation, like sb3_stream.envs.make_dmc_env)
# and the suite's 1000-step episodes as a TimeLimit (so the time feature sees the limit).
# The paper's LaTeX source names cheetah-run, dog-stand, dog-walk and walker-run; Fig. 14 has 20 DMC panels
# in (apparently) alphabetical order, and the other 16 tasks here are a reconstruction consistent with it.
dm_control/acrobot-swingup-v0: &stream_ac_dmc
  <<: *stream_ac
  env_kwargs:
    max_episode_steps: 1000
  env_wrapper:
    - gymnasium.wrappers.FlattenObservation
    - sb3_stream.envs.dmc.Float32Observation
dm_control/ball_in_cup-catch-v0: *stream_ac_dmc
dm_control/cartpole-swingup-v0: *stream_ac_dmc
dm_control/cheetah-run-v0: *stream_ac_dmc
dm_control/dog-stand-v0: *stream_ac_dmc
dm_control/dog-walk-v0: *stream_ac_dmc
dm_control/finger-spin-v0: *stream_ac_dmc
dm_control/finger-turn_hard-v0: *stream_ac_dmc
dm_control/fish-swim-v0: *stream_ac_dmc
dm_control/hopper-hop-v0: *stream_ac_dmc
dm_control/hopper-stand-v0: *stream_ac_dmc
dm_control/humanoid-run-v0: *stream_ac_dmc
dm_control/humanoid-stand-v0: *stream_ac_dmc
dm_control/humanoid-walk-v0: *stream_ac_dmc
dm_control/pendulum-swingup-v0: *stream_ac_dmc
dm_control/quadruped-run-v0: *stream_ac_dmc
dm_control/reacher-hard-v0: *stream_ac_dmc
dm_control/walker-run-v0: *stream_ac_dmc
dm_control/walker-stand-v0: *stream_ac_dmc
dm_control/walker-walk-v0: *stream_ac_dmc

# === MinAtar (the issue's Stream AC runs on Breakout; paper Fig. 4, 13 use Stream Q / SARSA) ===
# float32 channels-first (C, 10, 10) grids; actor and critic each a conv 16 3×3 → FC 128 body (MinAtarCNN,
# picked from the observation shape) with its own head; softmax policy; no time feature, as for Stream Q.
MinAtar/Asterix-v1: &stream_ac_minatar
  <<: *stream_ac
  policy: CnnPolicy
  n_timesteps: !!float 5e6
  time_feature: false
  policy_kwargs: "dict(net_arch=dict(pi=[128], vf=[128]))"
  env_wrapper: sb3_stream.envs.MinAtarObservation
MinAtar/Breakout-v1: *stream_ac_minatar
MinAtar/Freeway-v1: *stream_ac_minatar
MinAtar/Seaquest-v1: *stream_ac_minatar
MinAtar/SpaceInvaders-v1: *stream_ac_minatar

# === Classic control (quick runs, tests; the official code's classic-control scripts) ===
CartPole-v1: &stream_ac_classic
  <<: *stream_ac
  n_timesteps: !!float 1e5
Pendulum-v1: *stream_ac_classic
