# Ablation of the components of Stream AC(0.8) (paper Sec. 4.4, Fig. 11): remove one component at a time
# and compare with Classic AC(0.8). Each switch is a constructor argument of the stream algorithms, so the
# same overrides work with the zoo CLI: -params layer_norm:False, -params optimizer:"'Adam'" ...
# Budget: the paper does not state it for this figure; 2M steps (the horizon of its Adam step-size search)
# is an assumption here.
#   python -m sb3_stream.experiments.sweep --grid sb3_stream/experiments/grids/ablation_stream_ac.yml \
#       --results results/ablation_stream_ac
n_timesteps: 2000000
n_seeds: 30
checkpoint_freq: 250000
log_freq: 10000
envs: [Hopper-v4, Walker2d-v4, HalfCheetah-v4, Ant-v4]
configs:
  stream_ac: {}
  # ObGD → Adam (the classic step size 1e-7, betas (0.9, 0.999), eps 1e-4), all other components kept
  stream_ac-adam:
    algo: stream_ac
    hyperparams:
      optimizer: Adam
      learning_rate: 1.0e-7
      optimizer_kwargs: {betas: [0.9, 0.999], eps: 1.0e-4}
  # no observation normalization and no reward scaling (the time feature stays: it is part of the observation)
  stream_ac-no_normalization:
    algo: stream_ac
    hyperparams: {normalize_observations: false, scale_rewards: false}
  # plain LeakyReLU networks
  stream_ac-no_layernorm:
    algo: stream_ac
    hyperparams: {layer_norm: false}
  # dense LeCun-uniform initialization instead of SparseInit
  stream_ac-no_sparseinit:
    algo: stream_ac
    hyperparams: {sparse_init: false}
  classic_ac: {}
