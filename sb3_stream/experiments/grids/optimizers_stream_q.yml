# The step-size control of Stream Q(λ) (paper Sec. 3): ObGD (Algorithm 3, the default) against the idealized
# optimizer it approximates, bounding the effective step size with backtracking (Algorithm 2: ξ_max = 0.05,
# β = 0.5, starting from α = 1; one extra forward pass of the error per try, autograd backend), and against the
# classic Adam with traces. Budgets are this package's choice (the paper shows Algorithm 2 only as motivation).
#   python -m sb3_stream.experiments.sweep --grid sb3_stream/experiments/grids/optimizers_stream_q.yml \
#       --results results/optimizers_stream_q
n_timesteps: 100000
n_seeds: 5
checkpoint_freq: 25000
log_freq: 1000
envs: [CartPole-v1, MinAtar/Breakout-v1]
configs:
  stream_q: {}
  stream_q-backtracking:
    algo: stream_q
    hyperparams:
      optimizer: Backtracking
      optimizer_kwargs: {xi_max: 0.05, beta: 0.5}
  classic_q: {}
