# PPO1 (paper Sec. 4.1, App. F): PPO as a streaming method.
# ppo.yml with a rollout (n_steps), minibatch and number of epochs of 1: one update per environment step
# from that step only.

default: &ppo1
  policy: MlpPolicy
  n_timesteps: !!float 2e7
  normalize: true
  n_envs: 1
  n_steps: 1
  batch_size: 1
  n_epochs: 1
  # the advantage of a single sample cannot be standardized
  normalize_advantage: false
  learning_rate: !!float 3e-4
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5

# === MuJoCo Gym (paper Fig. 2, 3, 5, 11, 12, 14) ===
Hopper-v4: *ppo1
Walker2d-v4: *ppo1
HalfCheetah-v4: *ppo1
Ant-v4: *ppo1
Humanoid-v4: *ppo1
HumanoidStandup-v4: *ppo1

# === DM Control via shimmy (paper Fig. 2, 5, 14) ===
# Flat float32 observations (FlattenObservation + Float32Observation, like sb3_stream.envs.make_dmc_env)
# and the suite's 1000-step episodes as a TimeLimit (so the time feature sees the limit).
# The paper's LaTeX source names cheetah-run, dog-stand, dog-walk and walker-run; Fig. 14 has 20 DMC panels
# in (apparently) alphabetical order, and the other 16 tasks here are a reconstruction consistent with it.
dm_control/acrobot-swingup-v0: &ppo1_dmc
  <<: *ppo1
  env_kwargs:
    max_episode_steps: 1000
  env_wrapper:
    - gymnasium.wrappers.FlattenObservation
    - sb3_stream.envs.dmc.Float32Observation
dm_control/ball_in_cup-catch-v0: *ppo1_dmc
dm_control/cartpole-swingup-v0: *ppo1_dmc
dm_control/cheetah-run-v0: *ppo1_dmc
dm_control/dog-stand-v0: *ppo1_dmc
dm_control/dog-walk-v0: *ppo1_dmc
dm_control/finger-spin-v0: *ppo1_dmc
dm_control/finger-turn_hard-v0: *ppo1_dmc
dm_control/fish-swim-v0: *ppo1_dmc
dm_control/hopper-hop-v0: *ppo1_dmc
dm_control/hopper-stand-v0: *ppo1_dmc
dm_control/humanoid-run-v0: *ppo1_dmc
dm_control/humanoid-stand-v0: *ppo1_dmc
dm_control/humanoid-walk-v0: *ppo1_dmc
dm_control/pendulum-swingup-v0: *ppo1_dmc
dm_control/quadruped-run-v0: *ppo1_dmc
dm_control/reacher-hard-v0: *ppo1_dmc
dm_control/walker-run-v0: *ppo1_dmc
dm_control/walker-stand-v0: *ppo1_dmc
dm_control/walker-walk-v0: *ppo1_dmc

# === Classic control (quick runs, tests) ===
CartPole-v1:  # rl_zoo3's tuned entry, streaming
  n_envs: 1
  n_timesteps: !!float 1e5
  policy: MlpPolicy
  n_steps: 1
  batch_size: 1
  n_epochs: 1
  normalize_advantage: false
  gae_lambda: 0.8
  gamma: 0.98
  ent_coef: 0.0
  learning_rate: lin_0.001
  clip_range: lin_0.2
