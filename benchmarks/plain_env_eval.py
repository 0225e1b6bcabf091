"""
A trained Stream AC agent scored on the environment's own observations: the deterministic policy evaluated
through ``model.wrap_eval_env`` and on a plain ``gym.make`` env (with ``TimeFeature`` when the model uses the
time feature). The two must agree: the policy normalizes the observations itself.

    python benchmarks/plain_env_eval.py                       # HalfCheetah-v4 100k steps, InvertedPendulum-v4 20k
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym
import numpy as np
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_stream import StreamAC, TimeFeature

CASES = [("HalfCheetah-v4", 100_000, False), ("InvertedPendulum-v4", 20_000, "auto")]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=5, help="evaluation episodes per env")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    for env_id, steps, time_feature in CASES:
        start = time.time()
        model = StreamAC("MlpPolicy", env_id, time_feature=time_feature, seed=args.seed)
        model.learn(steps)
        training = float(np.mean([ep["r"] for ep in model.ep_info_buffer][-10:]))
        episodes = args.episodes
        wrapped, _ = evaluate_policy(model, model.wrap_eval_env(env_id), n_eval_episodes=episodes, deterministic=True)
        plain_env = TimeFeature(gym.make(env_id)) if model.uses_time_feature else gym.make(env_id)
        plain, _ = evaluate_policy(model, plain_env, n_eval_episodes=episodes, deterministic=True)
        print(
            f"{env_id}: {steps} steps, time feature {model.uses_time_feature}: last 10 training episodes "
            f"{training:.1f}, wrap_eval_env {wrapped:.1f}, plain env {plain:.1f} ({time.time() - start:.0f} s)",
            flush=True,
        )


if __name__ == "__main__":
    main()
