# Role of eligibility traces (paper Sec. 4.4, Fig. 12): Stream AC(0) / AC(0.8) vs Classic AC(0) / AC(0.8).
# Budget assumed as in ablation_stream_ac.yml.
#   python -m sb3_stream.experiments.sweep --grid sb3_stream/experiments/grids/eligibility_traces.yml \
#       --results results/eligibility_traces
n_timesteps: 2000000
n_seeds: 30
checkpoint_freq: 250000
log_freq: 10000
envs: [Hopper-v4, Walker2d-v4, HalfCheetah-v4, Ant-v4]
configs:
  stream_ac: {}
  stream_ac-lambda0: {algo: stream_ac, hyperparams: {lamda: 0.0}}
  classic_ac: {}
  classic_ac-lambda0: {algo: classic_ac, hyperparams: {lamda: 0.0}}
