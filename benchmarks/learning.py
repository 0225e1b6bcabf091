"""
Learning benchmark: train a stream-x agent for a number of steps and seeds and print, per run, the
steps per second and the mean episode return over the last 10% of the steps, then the table of the
reproduction reports (``python -m sb3_stream.experiments.reproduce``): per env and algorithm the budget, the seeds,
the final return averaged over seeds with its 90% t-interval, the paper's value where a suite gives one, and the
summed run time.

Examples::

    python benchmarks/learning.py --algo stream_ac --env HalfCheetah-v4 Hopper-v4 --steps 200000 --seeds 0 1
    python benchmarks/learning.py --algo stream_q --env MinAtar/Breakout-v1 CartPole-v1 --steps 100000

One process per run (set ``--workers``) with one torch thread each.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import time
from typing import Any

import numpy as np


def _algo_class(name: str) -> Any:
    import sb3_stream

    classes = {
        "stream_ac": "StreamAC",
        "stream_q": "StreamQ",
        "stream_sarsa": "StreamSARSA",
    }
    if name not in classes:
        raise SystemExit(f"Unknown --algo {name!r}: expected one of {sorted(classes)}")
    return getattr(sb3_stream, classes[name])


def run_one(algo: str, env_id: str, steps: int, seed: int, backend: str) -> dict[str, Any]:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from stable_baselines3.common.monitor import Monitor

    from sb3_stream.envs import make_env

    env = Monitor(make_env(env_id))
    cls = _algo_class(algo)
    kwargs: dict[str, Any] = {"seed": seed, "backend": backend}
    model = cls("MlpPolicy" if "MinAtar" not in env_id else "CnnPolicy", env, **kwargs)
    start = time.perf_counter()
    model.learn(steps, log_interval=None)
    seconds = time.perf_counter() - start
    returns = np.asarray(env.get_episode_rewards(), dtype=float)
    ends = np.cumsum(env.get_episode_lengths())
    last = returns[ends > 0.9 * steps]
    return {
        "algo": algo,
        "env": env_id,
        "seed": seed,
        "steps": steps,
        "backend": model.learner_backend,
        "steps_per_second": steps / seconds,
        "episodes": len(returns),
        "mean_return_last_10pct": float(last.mean()) if last.size else float("nan"),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", default="stream_ac")
    parser.add_argument("--env", nargs="+", default=["HalfCheetah-v4", "Hopper-v4"])
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--backend", default="auto", choices=["auto", "fused", "autograd"])
    parser.add_argument("--workers", type=int, default=1, help="parallel processes (one thread each)")
    parser.add_argument("--json", default=None, help="write the results to this JSON file")
    args = parser.parse_args()

    jobs = [(args.algo, env_id, args.steps, seed, args.backend) for env_id in args.env for seed in args.seeds]
    if args.workers > 1:
        with mp.get_context("spawn").Pool(args.workers) as pool:
            results = pool.starmap(run_one, jobs)
    else:
        results = [run_one(*job) for job in jobs]
    print(
        f"{'algo':<12} {'env':<22} {'seed':>4} {'backend':<9} {'steps/s':>9} {'episodes':>8} {'return(last 10%)':>17}"
    )
    for r in results:
        print(
            f"{r['algo']:<12} {r['env']:<22} {r['seed']:>4} {r['backend']:<9} {r['steps_per_second']:>9.0f} "
            f"{r['episodes']:>8} {r['mean_return_last_10pct']:>17.1f}"
        )
    print()
    print(report_table(results))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


def _paper_value(env_id: str, algo: str) -> str:
    """The paper's value of the reproduction suites for (env, algorithm), with its source."""
    from sb3_stream.experiments.reproduce import SUITES

    for suite in SUITES.values():
        if (env_id, algo) in suite.paper:
            value, source = suite.paper[(env_id, algo)]
            return f"{value:.0f} ({source})"
    return "–"


def report_table(results: list[dict[str, Any]]) -> str:
    """The runs as the reproduction reports' Markdown table (one row per env and algorithm)."""
    from sb3_stream.experiments.plot import t_interval

    lines = [
        "| env | algorithm | steps | seeds (done) | final return | 90% interval | paper | run time (sum) |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in results:
        groups.setdefault((r["env"], r["algo"]), []).append(r)
    for (env_id, algo), runs in groups.items():
        finals = np.array([r["mean_return_last_10pct"] for r in runs], dtype=float)
        mean, low, high = t_interval(finals)
        hours = sum(r["steps"] / r["steps_per_second"] for r in runs) / 3600.0
        done = int(np.isfinite(finals).sum())
        lines.append(
            f"| {env_id} | {algo} | {runs[0]['steps']:,} | {len(runs)} ({done}) | {mean:.1f} | [{low:.1f}, {high:.1f}] "
            f"| {_paper_value(env_id, algo)} | {hours:.2f} h |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    main()
