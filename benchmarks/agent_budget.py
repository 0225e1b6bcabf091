"""
Where the agent's share of a step goes, and what a target of ``k ×`` the memory floor leaves the update.

The throughput benchmark counts as the agent's own work per step the whole step less the env floor (random
actions through the same wrappers). This script splits that share, one thread, in one process, medians of
interleaved repetitions:

- **env slowdown**: the environment step inside ``learn`` less the same environment stepped alone with the
  agent's own recorded actions (so that the actions' effect on the simulator is not counted as the agent's);
- **glue**: the Python of the loop: observation normalization, action, the rest of the loop (``floors.part_timing``);
- **update**: the learner's update call.

It then prints what ``--target`` × the memory floor leaves for the update once the slowdown and the glue are
paid. The memory floor counts every weight and trace read and written once, so an update cannot take less than
it: where the budget left is below the floor, the target cannot be met by a faster update.

    python benchmarks/agent_budget.py                                   # Stream AC on HalfCheetah-v4
    python benchmarks/agent_budget.py --algo StreamQ --env MinAtar/Breakout-v1 --policy CnnPolicy --target 2
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import numpy as np
import torch

torch.set_num_threads(1)
torch.set_flush_denormal(True)


def _env_loop(venv: Any, actions: list[np.ndarray]) -> float:
    """µs per step of ``venv`` driven by ``actions`` (from a reset)."""
    venv.reset()
    start = time.perf_counter_ns()
    for action in actions:
        venv.step(action)
    return (time.perf_counter_ns() - start) / len(actions) / 1e3


def _recorded_actions(model: Any, steps: int) -> list[np.ndarray]:
    """The env actions of ``model.learn(steps)`` (recorded around the VecEnv's step)."""
    venv = model.get_env()
    actions: list[np.ndarray] = []
    step = venv.step

    def record(action: np.ndarray) -> Any:
        actions.append(np.array(action, copy=True))
        return step(action)

    venv.step = record
    try:
        model.learn(steps, log_interval=None, reset_num_timesteps=False)
    finally:
        del venv.step
    return actions


def measure(algo: str, env_id: str, policy: str, steps: int, warmup: int, repeats: int) -> tuple[Any, dict[str, float]]:
    """The fused model and the medians (µs per step) of the parts over ``repeats`` interleaved repetitions."""
    from floors import part_timing

    import sb3_stream
    from sb3_stream.envs import make_env

    model = getattr(sb3_stream, algo)(policy, make_env(env_id), seed=0, backend="fused")
    model.learn(warmup, log_interval=None)
    floor_env = make_env(env_id)
    floor_model = getattr(sb3_stream, algo)(policy, floor_env, seed=0, backend="autograd")
    space = floor_model.get_env().action_space
    space.seed(0)
    random_actions = [np.array([space.sample()]) for _ in range(steps)]
    rows: list[dict[str, float]] = []
    for _ in range(repeats):
        parts = part_timing(model, steps)
        agent_actions = _recorded_actions(model, steps)
        parts["env_random"] = _env_loop(floor_model.get_env(), random_actions)
        parts["env_replayed"] = _env_loop(floor_model.get_env(), agent_actions)
        rows.append(parts)
    return model, {key: statistics.median(row[key] for row in rows) for key in rows[0]}


def main() -> None:
    from floors import machine_rates, network_floors

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", default="StreamAC")
    parser.add_argument("--env", default="HalfCheetah-v4")
    parser.add_argument("--policy", default="MlpPolicy")
    parser.add_argument("--target", type=float, default=1.5, help="the target, in memory floors (default 1.5)")
    parser.add_argument("--steps", type=int, default=10_000)
    parser.add_argument("--warmup", type=int, default=2_000)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    model, m = measure(args.algo, args.env, args.policy, args.steps, args.warmup, args.repeats)
    floor = network_floors(model, machine_rates())["memory_floor_us"]
    agent = m["step"] - m["env_random"]
    slowdown = m["env"] - m["env_replayed"]
    glue = m["normalize"] + m["act"] + m["loop"]
    budget = args.target * floor - slowdown - glue - (m["env_replayed"] - m["env_random"])
    print(f"{args.algo} {args.env}, µs per step (medians of {args.repeats} interleaved repetitions of {args.steps:,}):")
    print(f"  whole step in learn()                   {m['step']:7.1f}")
    print(f"  env floor, random actions               {m['env_random']:7.1f}")
    print(f"  env alone, the agent's actions replayed {m['env_replayed']:7.1f}")
    print(f"  agent's share (step − env floor)        {agent:7.1f} = {agent / floor:.2f}x the memory floor {floor:.1f}")
    print(f"    env slowdown inside learn()           {slowdown:7.1f}  (env in learn {m['env']:.1f} − replayed)")
    print(f"    the agent's actions' own effect       {m['env_replayed'] - m['env_random']:7.1f}  (replayed − random)")
    print(f"    glue (normalize {m['normalize']:.1f} + act {m['act']:.1f} + loop {m['loop']:.1f}){'':<6}{glue:7.1f}")
    print(f"    update                                {m['update']:7.1f} = {m['update'] / floor:.2f}x the memory floor")
    print(
        f"  {args.target:g}x the memory floor leaves the update {budget:.1f} µs = {budget / floor:.2f}x the memory "
        f"floor after the slowdown, the actions' effect and the glue"
    )


if __name__ == "__main__":
    main()
