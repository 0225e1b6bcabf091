n_seeds: 3
checkpoint_freq: 50000
log_freq: 5000
save_replay_buffer: false
configs:
  stream_ac:
    envs:
    - Hopper-v4
    n_timesteps: 500000
  ppo1:
    envs:
    - Hopper-v4
    n_timesteps: 500000
  classic_ac:
    envs:
    - Hopper-v4
    n_timesteps: 500000
  stream_q:
    envs:
    - MinAtar/Breakout-v1
    n_timesteps: 500000
  dqn1:
    envs:
    - MinAtar/Breakout-v1
    n_timesteps: 500000
  classic_q:
    envs:
    - MinAtar/Breakout-v1
    n_timesteps: 500000
