"""
Cost of one stream-x update: the autograd learners (``AutogradACLearner``, ``AutogradValueLearner``)
against the fused numba learners, on the paper's networks, one thread, no environment.

Per case it prints the median µs of the whole per-step learner work (Stream AC: ``act`` + ``update_and_act``;
Stream Q: ``values(S)`` + ``values(S′)`` + ``update``) and of the update call alone (``update_and_act``, which
also prepares the next action, or ``update``), over a stream of
random transitions with an episode end every 50 steps, plus the numba compile and cache-load times
(measured in fresh subprocesses).

Usage::

    python benchmarks/bench_update.py                # all cases
    python benchmarks/bench_update.py --cases ac q128 --steps 2000
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from gymnasium import spaces

STEPS = 3000
WARMUP = 200
EPISODE = 50


def _configure() -> None:
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)


def _ac_policy(obs_dim: int, act_dim: int) -> Any:
    from sb3_stream.stream_ac.policies import StreamACPolicy

    return StreamACPolicy(
        spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32), spaces.Box(-1, 1, (act_dim,)), lambda _: 1.0
    )


def _q_policy(kind: str, n_actions: int, hidden: int = 128) -> tuple[Any, tuple[int, ...]]:
    from sb3_stream.stream_q.policies import AtariPolicy, MinAtarPolicy, StreamQPolicy

    if kind == "mlp":
        shape: tuple[int, ...] = (4,)
        policy = StreamQPolicy(
            spaces.Box(-np.inf, np.inf, shape, np.float32),
            spaces.Discrete(n_actions),
            lambda _: 1.0,
            net_arch=[hidden, hidden],
        )
    elif kind == "minatar":
        shape = (4, 10, 10)
        policy = MinAtarPolicy(spaces.Box(0, 1, shape, np.float32), spaces.Discrete(n_actions), lambda _: 1.0)
    else:
        shape = (4, 84, 84)
        policy = AtariPolicy(spaces.Box(-np.inf, np.inf, shape, np.float32), spaces.Discrete(n_actions), lambda _: 1.0)
    return policy, shape


def _median_us(samples: list[float]) -> float:
    return statistics.median(samples) * 1e6


def _run_ac(learner: Any, obs_dim: int, steps: int, seed: int = 0) -> tuple[float, float]:
    rng = np.random.default_rng(seed)
    stream = rng.standard_normal((steps + WARMUP + 1, 1, obs_dim)).astype(np.float32)
    rewards = rng.standard_normal(steps + WARMUP)
    per_step, per_update = [], []
    clock = time.perf_counter
    obs = stream[0]
    for t in range(steps + WARMUP):
        next_obs = stream[t + 1]  # (act finds the action prepared for this same array by the last update)
        end = t % EPISODE == EPISODE - 1
        t0 = clock()
        action, _ = learner.act(obs)
        t1 = clock()
        learner.update_and_act(obs, action, float(rewards[t]), next_obs, end, end, next_obs)
        t2 = clock()
        if t >= WARMUP:
            per_step.append(t2 - t0)
            per_update.append(t2 - t1)
        obs = next_obs
    return _median_us(per_step), _median_us(per_update)


def _run_q(learner: Any, shape: tuple[int, ...], n_actions: int, steps: int, seed: int = 0) -> tuple[float, float]:
    rng = np.random.default_rng(seed)
    n = steps + WARMUP
    stream = [rng.standard_normal((1, *shape)).astype(np.float32) for _ in range(min(n + 1, 512))]
    rewards = rng.standard_normal(n)
    actions = rng.integers(n_actions, size=n)
    per_step, per_update = [], []
    clock = time.perf_counter
    for t in range(n):
        obs, next_obs = stream[t % len(stream)], stream[(t + 1) % len(stream)]
        end = t % EPISODE == EPISODE - 1
        t0 = clock()
        learner.values(obs)
        target = float(rewards[t]) + (0.0 if end else 0.99 * float(np.max(learner.values(next_obs))))
        t1 = clock()
        learner.update(obs, int(actions[t]), target, bool(t % 7 == 0), end)
        t2 = clock()
        if t >= WARMUP:
            per_step.append(t2 - t0)
            per_update.append(t2 - t1)
    return _median_us(per_step), _median_us(per_update)


def _subprocess_seconds(cache_dir: str) -> float:
    code = (  # numba, torch and the package are imported first: only the kernels are timed
        "import time, numba, torch, sb3_stream; t = time.perf_counter(); import sb3_stream.fused.kernels; "
        "print(time.perf_counter() - t)"
    )
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def compile_times() -> tuple[float, float]:
    """(cold compile, load from cache) seconds of the kernels module, in fresh interpreters."""
    with tempfile.TemporaryDirectory() as tmp:
        cold = _subprocess_seconds(tmp)
        warm = _subprocess_seconds(tmp)
    return cold, warm


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", nargs="*", default=["ac", "q128", "q32", "minatar", "atari"])
    parser.add_argument("--steps", type=int, default=STEPS)
    parser.add_argument("--no-compile-times", action="store_true", help="skip the subprocess compile measurements")
    args = parser.parse_args(argv)
    _configure()

    from sb3_stream.common.learner import ActionDraws
    from sb3_stream.fused.learners import FusedACLearner, FusedValueLearner, compile_seconds, load_kernels
    from sb3_stream.learners import AutogradACLearner, AutogradValueLearner

    load_kernels()
    print(f"kernels ready in this process after {compile_seconds():.2f} s (compile or cache load)")
    if not args.no_compile_times:
        cold, warm = compile_times()
        print(f"numba cold compile: {cold:.1f} s, load from cache: {warm:.2f} s (fresh interpreters)")

    cases: dict[str, tuple[str, Callable[[], tuple[tuple[float, float], tuple[float, float]]]]] = {}

    def ac_case() -> tuple[tuple[float, float], tuple[float, float]]:
        policy = _ac_policy(18, 6)
        draws = ActionDraws(np.random.default_rng(1), 6, gaussian=True)
        auto = _run_ac(AutogradACLearner(policy, 0.99, 0.01, draws), 18, max(args.steps // 3, 500))
        policy = _ac_policy(18, 6)
        draws = ActionDraws(np.random.default_rng(1), 6, gaussian=True)
        fused = _run_ac(FusedACLearner(policy, 0.99, 0.01, draws), 18, args.steps)
        return auto, fused

    def q_case(kind: str, n_actions: int, hidden: int = 128, divide: int = 3) -> Callable[[], Any]:
        def run() -> tuple[tuple[float, float], tuple[float, float]]:
            policy, shape = _q_policy(kind, n_actions, hidden)
            steps = max(args.steps // divide, 200)
            auto = _run_q(AutogradValueLearner(policy.q_net, policy.optimizer), shape, n_actions, steps)
            policy, shape = _q_policy(kind, n_actions, hidden)
            fused_steps = args.steps if kind != "atari" else steps
            fused = _run_q(FusedValueLearner(policy.q_net, policy.optimizer, n_actions), shape, n_actions, fused_steps)
            return auto, fused

        return run

    cases["ac"] = ("Stream AC, HalfCheetah nets (obs 18, act 6, 128x128)", ac_case)
    cases["q128"] = ("Stream Q, CartPole MLP (obs 4, 2 actions, 128x128)", q_case("mlp", 2, 128))
    cases["q32"] = ("Stream Q, CartPole MLP (obs 4, 2 actions, 32x32)", q_case("mlp", 2, 32))
    cases["minatar"] = ("Stream Q, MinAtar Breakout CNN (4x10x10, 3 actions)", q_case("minatar", 3))
    cases["atari"] = ("Stream Q, Atari CNN (4x84x84, 6 actions)", q_case("atari", 6, divide=10))

    header = (
        f"{'case':<55} {'autograd step':>14} {'fused step':>11} {'speed-up':>9} {'autograd upd':>13} {'fused upd':>10}"
    )
    print(header)
    print("-" * len(header))
    for name in args.cases:
        title, run = cases[name]
        (auto_step, auto_upd), (fused_step, fused_upd) = run()
        print(
            f"{title:<55} {auto_step:>12.1f}us {fused_step:>9.1f}us {auto_step / fused_step:>8.1f}x "
            f"{auto_upd:>11.1f}us {fused_upd:>8.1f}us",
            flush=True,
        )
    print(
        "step = Stream AC: act + update_and_act; Stream Q: values(S) + values(S') + update. "
        "upd = update_and_act / update. Medians, 1 thread."
    )


if __name__ == "__main__":
    main()
