# The stream barrier at the paper's scale (Fig. 2, 3, 5, 6): stream-x vs classic vs streaming (…1) and
# batch baselines. MuJoCo / DM Control: 30 seeds × 20M steps; Atari: 10 seeds × 50M steps (200M frames).
# This is weeks of CPU time: run it on a Ray cluster (--address) with the results folder on shared storage.
#   python -m sb3_stream.experiments.sweep --grid sb3_stream/experiments/grids/stream_barrier_paper.yml \
#       --results results/stream_barrier_paper --address ray://HEAD:10001
#   python -m sb3_stream.experiments.plot --results results/stream_barrier_paper --out plots/stream_barrier_paper \
#       --zero-if-any-diverged
checkpoint_freq: 500000
log_freq: 10000
_ac_envs: &ac_envs
  - Hopper-v4
  - Walker2d-v4
  - HalfCheetah-v4
  - Ant-v4
  - Humanoid-v4
  - HumanoidStandup-v4
  - dm_control/dog-stand-v0
  - dm_control/dog-walk-v0
_atari_envs: &atari_envs
  - ALE/Alien-v5
  - ALE/Asterix-v5
  - ALE/Boxing-v5
  - ALE/Breakout-v5
  - ALE/Enduro-v5
  - ALE/Freeway-v5
  - ALE/MsPacman-v5
  - ALE/Pong-v5
configs:
  stream_ac: {envs: *ac_envs, n_seeds: 30}
  classic_ac: {envs: *ac_envs, n_seeds: 30}
  ppo1: {envs: *ac_envs, n_seeds: 30}
  sac1: {envs: *ac_envs, n_seeds: 30}
  ppo: {envs: *ac_envs, n_seeds: 30}
  sac: {envs: *ac_envs, n_seeds: 30}
  stream_q: {envs: *atari_envs, n_seeds: 10}
  classic_q: {envs: *atari_envs, n_seeds: 10}
  dqn1: {envs: *atari_envs, n_seeds: 10, save_replay_buffer: false}
  dqn: {envs: *atari_envs, n_seeds: 10, save_replay_buffer: false}
