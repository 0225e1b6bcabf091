# SAC1 (paper Sec. 4.1, App. F): SAC as a streaming method.
# sac.yml with a replay buffer and batch of 1, learning from the first step, one update per step.

default: &sac1
  policy: MlpPolicy
  n_timesteps: !!float 2e7
  learning_rate: !!float 3e-4
  buffer_size: 1
  batch_size: 1
  learning_starts: 0
  train_freq: 1
  gradient_steps: 1
  tau: 0.005
  gamma: 0.99
  ent_coef: auto

# === MuJoCo Gym (paper Fig. 2, 3, 5, 11, 12, 14) ===
Hopper-v4: *sac1
Walker2d-v4: *sac1
HalfCheetah-v4: *sac1
Ant-v4: *sac1
Humanoid-v4: *sac1
HumanoidStandup-v4: *sac1

# === DM Control via shimmy (paper Fig. 2, 5, 14) ===
# Flat float32 observations (FlattenObservation + Float32Observation, like sb3_stream.envs.make_dmc_env)
# and the suite's 1000-step episodes as a TimeLimit (so the time feature sees the limit).
# The paper's LaTeX source names cheetah-run, dog-stand, dog-walk and walker-run; Fig. 14 has 20 DMC panels
# in (apparently) alphabetical order, and the other 16 tasks here are a reconstruction consistent with it.
dm_control/acrobot-swingup-v0: &sac1_dmc
  <<: *sac1
  env_kwargs:
    max_episode_steps: 1000
  env_wrapper:
    - gymnasium.wrappers.FlattenObservation
    - sb3_stream.envs.dmc.Float32Observation
dm_control/ball_in_cup-catch-v0: *sac1_dmc
dm_control/cartpole-swingup-v0: *sac1_dmc
dm_control/cheetah-run-v0: *sac1_dmc
dm_control/dog-stand-v0: *sac1_dmc
dm_control/dog-walk-v0: *sac1_dmc
dm_control/finger-spin-v0: *sac1_dmc
dm_control/finger-turn_hard-v0: *sac1_dmc
dm_control/fish-swim-v0: *sac1_dmc
dm_control/hopper-hop-v0: *sac1_dmc
dm_control/hopper-stand-v0: *sac1_dmc
dm_control/humanoid-run-v0: *sac1_dmc
dm_control/humanoid-stand-v0: *sac1_dmc
dm_control/humanoid-walk-v0: *sac1_dmc
dm_control/pendulum-swingup-v0: *sac1_dmc
dm_control/quadruped-run-v0: *sac1_dmc
dm_control/reacher-hard-v0: *sac1_dmc
dm_control/walker-run-v0: *sac1_dmc
dm_control/walker-stand-v0: *sac1_dmc
dm_control/walker-walk-v0: *sac1_dmc

# === Classic control (quick runs, tests) ===
Pendulum-v1:
  n_timesteps: 20000
  policy: MlpPolicy
  learning_rate: !!float 1e-3
  buffer_size: 1
  batch_size: 1
  learning_starts: 0
  train_freq: 1
  gradient_steps: 1
