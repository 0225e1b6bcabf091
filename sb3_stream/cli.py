"""
Command line of sb3_stream.

``sb3-stream train``  trains a stream-x agent (default: Stream AC(λ) on HalfCheetah-v4) with TensorBoard
logs, a progress bar, periodic evaluation and checkpoints;
``sb3-stream zoo ...`` runs rl-zoo3 with the stream algorithms registered (``train``, ``enjoy``, ...);
``sb3-stream sweep ...`` / ``sb3-stream plot ...`` run multi-seed experiment grids and plot them.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

ALGORITHMS = {
    "stream_ac": "StreamAC",
    "stream_q": "StreamQ",
    "stream_sarsa": "StreamSARSA",
}


def _train(argv: list[str]) -> None:
    parser = argparse.ArgumentParser(prog="sb3-stream train", description="Train a stream-x agent.")
    parser.add_argument("--algo", default="stream_ac", choices=sorted(ALGORITHMS))
    parser.add_argument("--env", default="HalfCheetah-v4", help="environment id (MinAtar/..., ALE/..., dm_control/...)")
    parser.add_argument("--timesteps", type=int, default=1_000_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--policy", default=None, help="policy alias (default: CnnPolicy for pixels, else MlpPolicy)")
    parser.add_argument("--backend", default="auto", choices=["auto", "fused", "autograd"])
    parser.add_argument("--tensorboard-log", default="runs", help="TensorBoard directory ('' disables it)")
    parser.add_argument("--save-dir", default="models", help="where the final model and checkpoints go")
    parser.add_argument("--eval-freq", type=int, default=50_000, help="evaluate every N steps (0: never)")
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--save-freq", type=int, default=250_000, help="checkpoint every N steps (0: never)")
    parser.add_argument("--log-interval", type=int, default=10, help="episodes between log dumps")
    parser.add_argument("--no-progress-bar", action="store_true")
    parser.add_argument("-v", "--verbose", type=int, default=1)
    args = parser.parse_args(argv)

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import numpy as np
    from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback

    import sb3_stream
    from sb3_stream.envs import make_env

    try:
        cls = getattr(sb3_stream, ALGORITHMS[args.algo])
    except AttributeError:
        raise SystemExit(f"{ALGORITHMS[args.algo]} is not available in this installation") from None
    env = make_env(args.env)
    shape = env.observation_space.shape or ()
    policy = args.policy or ("CnnPolicy" if len(shape) == 3 else "MlpPolicy")
    run_name = f"{args.algo}_{args.env.replace('/', '-')}_s{args.seed}"
    save_dir = Path(args.save_dir) / run_name
    kwargs: dict[str, Any] = dict(seed=args.seed, backend=args.backend, verbose=args.verbose)
    if args.tensorboard_log:
        kwargs["tensorboard_log"] = args.tensorboard_log
    model = cls(policy, env, **kwargs)
    callbacks: list[Any] = []
    if args.eval_freq > 0:
        eval_env = model.wrap_eval_env(make_env(args.env))
        callbacks.append(
            EvalCallback(
                eval_env,
                eval_freq=args.eval_freq,
                n_eval_episodes=args.eval_episodes,
                best_model_save_path=str(save_dir),
                log_path=str(save_dir),
                verbose=args.verbose,
            )
        )
    if args.save_freq > 0:
        callbacks.append(CheckpointCallback(args.save_freq, str(save_dir / "checkpoints"), save_vecnormalize=True))
    model.learn(
        args.timesteps,
        callback=callbacks,
        log_interval=args.log_interval,
        tb_log_name=run_name,
        progress_bar=not args.no_progress_bar,
    )
    save_dir.mkdir(parents=True, exist_ok=True)
    model.save(save_dir / "final_model.zip")
    returns = [ep["r"] for ep in (model.ep_info_buffer or [])]
    print(
        f"Trained {args.algo} on {args.env} for {model.num_timesteps} steps ({model.learner_backend} backend); "
        f"mean return of the last {len(returns)} episodes: {np.mean(returns) if returns else float('nan'):.1f}; "
        f"model saved to {save_dir / 'final_model.zip'}"
        + (f"; TensorBoard: tensorboard --logdir {args.tensorboard_log}" if args.tensorboard_log else "")
    )


def main(argv: list[str] | None = None) -> None:
    """Entry point of ``sb3-stream`` / ``python -m sb3_stream``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    commands = ("train", "zoo", "sweep", "plot")
    if not argv or argv[0] not in commands:
        print(__doc__)
        print(f"usage: sb3-stream {{{','.join(commands)}}} [options]   (add -h after a command for its options)")
        raise SystemExit(0 if argv and argv[0] in ("-h", "--help") else 2)
    command, rest = argv[0], argv[1:]
    if command == "train":
        _train(rest)
    elif command == "zoo":
        from sb3_stream.zoo import main as zoo_main

        raise SystemExit(zoo_main(rest))
    elif command == "sweep":
        from sb3_stream.experiments.sweep import main as sweep_main

        raise SystemExit(sweep_main(rest))
    else:
        from sb3_stream.experiments.plot import main as plot_main

        raise SystemExit(plot_main(rest))


if __name__ == "__main__":
    main()
