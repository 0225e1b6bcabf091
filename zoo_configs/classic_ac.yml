# Classic AC(λ) (paper Sec. 4.4, App. F): Adam instead of ObGD, without the stream-x components.
# Adam lr 1e-7, betas (0.9, 0.999), eps 1e-4 (App. F: the largest step size that did not diverge on
# HalfCheetah / Ant in 2M steps); no LayerNorm, dense LeCun init, no observation normalization or reward
# scaling. Same networks, λ and traces as Stream AC(λ) (λ = 0: -params lamda:0.0).

default: &classic_ac
  policy: MlpPolicy
  n_timesteps: !!float 2e7
  learning_rate: !!float 1e-7
  gamma: 0.99
  lamda: 0.8
  entropy_coef: 0.01
  optimizer: Adam
  optimizer_kwargs:
    betas: [0.9, 0.999]
    eps: !!float 1e-4
  layer_norm: false
  sparse_init: false
  normalize_observations: false
  scale_rewards: false
  # the time feature is part of the paper's MuJoCo / DMC observation, not of the stream-x components
  time_feature: auto
  policy_kwargs: "dict(net_arch=dict(pi=[128, 128], vf=[128, 128]))"

# === MuJoCo Gym (paper Fig. 2, 3, 5, 11, 12, 14) ===
Hopper-v4: *classic_ac
Walker2d-v4: *classic_ac
HalfCheetah-v4: *classic_ac
Ant-v4: *classic_ac
Humanoid-v4: *classic_ac
HumanoidStandup-v4: *classic_ac

# === DM Control via shimmy (paper Fig. 2, 5, 14) ===
# Flat float32 observations (FlattenObservation + Float32Observation, like sb3_stream.envs.make_dmc_env)
# and the suite's 1000-step episodes as a TimeLimit (so the time feature sees the limit).
# The paper's LaTeX source names cheetah-run, dog-stand, dog-walk and walker-run; Fig. 14 has 20 DMC panels
# in (apparently) alphabetical order, and the other 16 tasks here are a reconstruction consistent with it.
dm_control/acrobot-swingup-v0: &classic_ac_dmc
  <<: *classic_ac
  env_kwargs:
    max_episode_steps: 1000
  env_wrapper:
    - gymnasium.wrappers.FlattenObservation
    - sb3_stream.envs.dmc.Float32Observation
dm_control/ball_in_cup-catch-v0: *classic_ac_dmc
dm_control/cartpole-swingup-v0: *classic_ac_dmc
dm_control/cheetah-run-v0: *classic_ac_dmc
dm_control/dog-stand-v0: *classic_ac_dmc
dm_control/dog-walk-v0: *classic_ac_dmc
dm_control/finger-spin-v0: *classic_ac_dmc
dm_control/finger-turn_hard-v0: *classic_ac_dmc
dm_control/fish-swim-v0: *classic_ac_dmc
dm_control/hopper-hop-v0: *classic_ac_dmc
dm_control/hopper-stand-v0: *classic_ac_dmc
dm_control/humanoid-run-v0: *classic_ac_dmc
dm_control/humanoid-stand-v0: *classic_ac_dmc
dm_control/humanoid-walk-v0: *classic_ac_dmc
dm_control/pendulum-swingup-v0: *classic_ac_dmc
dm_control/quadruped-run-v0: *classic_ac_dmc
dm_control/reacher-hard-v0: *classic_ac_dmc
dm_control/walker-run-v0: *classic_ac_dmc
dm_control/walker-stand-v0: *classic_ac_dmc
dm_control/walker-walk-v0: *classic_ac_dmc

# === Classic control (quick runs, tests; the official code's classic-control scripts) ===
CartPole-v1: &classic_ac_classic
  <<: *classic_ac
  n_timesteps: !!float 1e5
Pendulum-v1: *classic_ac_classic
