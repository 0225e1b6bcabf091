"""
The stream barrier (paper Fig. 2) at one-machine scale.

Stream AC(λ) vs Classic AC(λ), PPO1 and PPO on a MuJoCo task, and Stream Q(λ) vs Classic Q(λ), DQN1 and
DQN on a MinAtar game, a few seeds each, with the repository's zoo configs (the paper's hyperparameters)
and a short budget. The sweep is resumable: re-running the same command skips finished runs and resumes
interrupted ones, then redraws the plots.

Default (Hopper-v4 + MinAtar/Breakout-v1, 3 seeds, 30k steps per run, 24 runs) takes about 30 minutes on
2 cores (measured on a shared 2-core machine: 10k steps × 2 seeds, 16 runs, took 6.5 minutes; the time
grows linearly with ``--steps × --seeds``)::

    python benchmarks/stream_barrier.py --results results/stream_barrier

A smoke test in about two minutes::

    python benchmarks/stream_barrier.py --results /tmp/stream_barrier_tiny --steps 2000 --seeds 2

Outputs: ``<results>/grid.yml`` (the grid that was run), the run folders, and under ``<results>/plots/``
the learning curves, the final-return bar chart (``stream_barrier.png|pdf``) and the table
(``final_returns.md|csv``). At this budget the batch baselines are usually ahead and few streaming
baselines diverge yet: the paper's barrier appears over millions of steps (see
``sb3_stream/experiments/grids/stream_barrier_paper.yml`` for the full-scale grid).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

AC_CONFIGS = ("stream_ac", "classic_ac", "ppo1", "ppo")
Q_CONFIGS = ("stream_q", "classic_q", "dqn1", "dqn")


def build_grid(
    steps: int,
    seeds: int,
    ac_envs: Sequence[str],
    q_envs: Sequence[str],
    ac_configs: Sequence[str] = AC_CONFIGS,
    q_configs: Sequence[str] = Q_CONFIGS,
) -> dict[str, Any]:
    """
    The benchmark's sweep grid.

    :param steps: environment steps per run
    :param seeds: seeds per (config, env)
    :param ac_envs: environments of the actor-critic family (continuous or discrete actions)
    :param q_envs: environments of the Q family (discrete actions)
    :param ac_configs: zoo algorithm names compared on ``ac_envs``
    :param q_configs: zoo algorithm names compared on ``q_envs``
    :return: the grid (see :mod:`sb3_stream.experiments.sweep`)
    """
    configs: dict[str, Any] = {}
    for name in ac_configs:
        if ac_envs:
            configs[name] = {"envs": list(ac_envs)}
    for name in q_configs:
        if q_envs:
            configs[name] = {"envs": list(q_envs)}
    return {
        "n_timesteps": steps,
        "n_seeds": seeds,
        "checkpoint_freq": max(steps // 5, 500),
        "log_freq": max(min(steps // 50, 5000), 100),
        "save_replay_buffer": True,
        "configs": configs,
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--results", default="results/stream_barrier", help="results folder")
    parser.add_argument("--out", default=None, help="plot folder (default: <results>/plots)")
    parser.add_argument("--steps", type=int, default=30_000, help="environment steps per run")
    parser.add_argument("--seeds", type=int, default=3, help="seeds per config and env")
    parser.add_argument("--ac-envs", nargs="*", default=["Hopper-v4"], help="envs of the AC family")
    parser.add_argument("--q-envs", nargs="*", default=["MinAtar/Breakout-v1"], help="envs of the Q family")
    parser.add_argument("--ac-configs", nargs="*", default=list(AC_CONFIGS), help="configs on --ac-envs")
    parser.add_argument("--q-configs", nargs="*", default=list(Q_CONFIGS), help="configs on --q-envs")
    parser.add_argument("--num-cpus", type=int, default=None, help="CPUs of the local Ray (default: all)")
    parser.add_argument("--address", default=None, help="Ray cluster address")
    parser.add_argument("--retry-failed", action="store_true", help="re-run failed runs")
    parser.add_argument("--zero-if-any-diverged", action="store_true", help="paper Fig. 2 convention for the bars")
    args = parser.parse_args(argv)

    from sb3_stream.experiments.plot import make_plots
    from sb3_stream.experiments.sweep import expand_grid, run_sweep

    results = Path(args.results)
    results.mkdir(parents=True, exist_ok=True)
    grid = build_grid(args.steps, args.seeds, args.ac_envs, args.q_envs, args.ac_configs, args.q_configs)
    (results / "grid.yml").write_text(yaml.safe_dump(grid, sort_keys=False))
    runs = expand_grid(grid)
    print(f"[stream_barrier] {len(runs)} runs: {args.steps} steps × {args.seeds} seeds → {results}")
    start = time.time()
    summary = run_sweep(
        runs,
        results,
        address=args.address,
        num_cpus=args.num_cpus,
        retry_failed=args.retry_failed,
        command=" ".join(["python", *sys.argv]),
    )
    print(f"[stream_barrier] sweep finished in {time.time() - start:.0f} s")
    out = Path(args.out) if args.out else results / "plots"
    written = make_plots(results, out, zero_if_any_diverged=args.zero_if_any_diverged)
    for path in written["bars"] + written["tables"]:
        print(f"[stream_barrier] wrote {path}")
    print((out / "final_returns.md").read_text())
    for key, error in summary.failed.items():
        print(f"[stream_barrier] failed {key}: {error.splitlines()[0] if error else '?'}")
    return 0 if summary.ok else 1


if __name__ == "__main__":
    sys.exit(main())
