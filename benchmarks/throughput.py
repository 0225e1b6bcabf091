"""
Throughput benchmark: end-to-end environment steps per second, all in one process with one thread.

For StreamAC on HalfCheetah-v4 and StreamQ on MinAtar Breakout, CartPole-v1 and Atari Breakout it measures the
fused and the autograd backend, the environment floor (a random-policy loop through the very same wrappers:
Monitor, StreamVecEnv, the time feature and reward scaling; observation normalization is the policy's first
stage, so it counts as the agent's work) and SB3's PPO / SAC / DQN with their rl-zoo defaults on the same
environments, then prints a table with the ratios fused/autograd and agent/floor and writes it as JSON. It
also prints the network's compute and memory floors (``floors.py``: multiply-adds and bytes per update ÷ this
core's measured rates), the agent's own work per step (the whole step less the env floor's) against them, and the
per-part timing of one fused ``learn`` (env, observation normalization, action, update, the rest of the loop).

    python benchmarks/throughput.py                      # default budgets (a few minutes)
    python benchmarks/throughput.py --steps 5000 --json throughput.json

Compile / warm-up time (numba kernels, first steps) is measured separately and not counted.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import numpy as np
import torch

torch.set_num_threads(1)
torch.set_flush_denormal(True)

CASES = [
    # (label, algo, env id, policy, zoo baselines)
    ("HalfCheetah-v4", "StreamAC", "HalfCheetah-v4", "MlpPolicy", ["ppo", "sac"]),
    ("MinAtar/Breakout-v1", "StreamQ", "MinAtar/Breakout-v1", "CnnPolicy", ["ppo", "dqn"]),
    ("CartPole-v1", "StreamQ", "CartPole-v1", "MlpPolicy", ["ppo", "dqn"]),
    ("ALE/Breakout-v5", "StreamQ", "ALE/Breakout-v5", "CnnPolicy", ["ppo", "dqn"]),
]


def _make_env(env_id: str) -> Any:
    from sb3_stream.envs import make_env

    return make_env(env_id)


def _timed_learn(model: Any, warmup: int, steps: int) -> tuple[float, float]:
    """(seconds for the warm-up learn call, steps per second of the timed learn call)."""
    start = time.perf_counter()
    model.learn(warmup, log_interval=None)
    warm = time.perf_counter() - start
    start = time.perf_counter()
    model.learn(steps, log_interval=None, reset_num_timesteps=False)
    return warm, steps / (time.perf_counter() - start)


def stream_agent(algo: str, env_id: str, policy: str, backend: str, steps: int, warmup: int) -> dict[str, Any]:
    import sb3_stream

    cls = getattr(sb3_stream, algo)
    model = cls(policy, _make_env(env_id), seed=0, backend=backend)
    warm, sps = _timed_learn(model, warmup, steps)
    return {"steps_per_second": sps, "warmup_seconds": warm, "backend": model.learner_backend}


def stream_parts(algo: str, env_id: str, policy: str, steps: int, warmup: int) -> dict[str, Any]:
    """The fused agent's per-part timing (µs per step, see ``floors.part_timing``) and its network's floors."""
    from floors import network_floors, part_timing

    import sb3_stream

    model = getattr(sb3_stream, algo)(policy, _make_env(env_id), seed=0, backend="fused")
    model.learn(warmup, log_interval=None)
    return {"parts_us": part_timing(model, steps), "network": network_floors(model, RATES)}


#: this core's multiply-add rate and copy bandwidth (measured in main)
RATES: dict[str, float] = {}


def env_floor(algo: str, env_id: str, policy: str, steps: int) -> dict[str, Any]:
    """Random actions through the agent's own wrapped VecEnv (no action selection, no update)."""
    import sb3_stream

    model = getattr(sb3_stream, algo)(policy, _make_env(env_id), seed=0, backend="autograd")
    venv = model.get_env()
    space = venv.action_space
    space.seed(0)
    actions = [np.array([space.sample()]) for _ in range(1000)]
    venv.reset()
    start = time.perf_counter()
    for i in range(steps):
        venv.step(actions[i % 1000])
    return {"steps_per_second": steps / (time.perf_counter() - start)}


def atari_chain(env_id: str, chain: str, steps: int) -> float:
    """
    µs per step of random actions (resets included) through ``chain``: ``"ale4"``, ALE's own frameskip-4 step
    (``gymnasium.make(env_id, frameskip=4)``, RGB observations, no preprocessing); ``"ale"`` / ``"wrappers"``, the
    package's Atari preprocessing (:func:`~sb3_stream.envs.make_atari_env`) in that implementation.
    """
    import gymnasium as gym

    from sb3_stream.envs import make_atari_env
    from sb3_stream.envs.atari import _register_ale

    _register_ale()
    if chain == "ale4":
        env = gym.make(env_id, frameskip=4, repeat_action_probability=0.0)
    else:
        env = make_atari_env(env_id, preprocessing=chain)
    rng = np.random.default_rng(0)
    actions = rng.integers(env.action_space.n, size=1000)
    env.reset(seed=0)
    for i in range(200):  # warm-up
        if any(env.step(int(actions[i]))[2:4]):
            env.reset()
    start = time.perf_counter()
    for i in range(steps):
        if any(env.step(int(actions[i % 1000]))[2:4]):
            env.reset()
    env.close()
    return (time.perf_counter() - start) / steps * 1e6


def _zoo_hyperparams(algo: str, env_id: str) -> dict[str, Any]:
    """rl-zoo3's defaults for ``env_id`` (or the closest entry: ``atari`` for MinAtar)."""
    import rl_zoo3
    import yaml

    path = os.path.join(os.path.dirname(rl_zoo3.__file__), "hyperparams", f"{algo}.yml")
    with open(path) as f:
        table = yaml.safe_load(f)
    key = env_id if env_id in table else ("atari" if "MinAtar" in env_id else None)
    if key is None:
        key = next(k for k in table if "HalfCheetah" in k) if "HalfCheetah" in env_id else None
    params = dict(table[key]) if key else {}
    params["_zoo_key"] = key
    return params


def sb3_baseline(algo: str, env_id: str, steps: int) -> dict[str, Any]:
    from rl_zoo3.exp_manager import ExperimentManager  # noqa: F401  (namespace for policy_kwargs)
    from stable_baselines3 import DQN, PPO, SAC
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    params = _zoo_hyperparams(algo, env_id)
    key = params.pop("_zoo_key")
    for drop in ("n_timesteps", "frame_stack", "env_wrapper", "callback", "normalize_kwargs"):
        params.pop(drop, None)
    normalize = params.pop("normalize", False)
    n_envs = int(params.pop("n_envs", 1))
    policy = params.pop("policy", "MlpPolicy")
    if "MinAtar" in env_id:
        policy = "MlpPolicy"  # NatureCNN does not fit 10×10 inputs; the zoo's Atari values otherwise
        n_envs = min(n_envs, 8)
    if isinstance(params.get("policy_kwargs"), str):
        import torch.nn as nn  # noqa: F401

        params["policy_kwargs"] = eval(params["policy_kwargs"], {"nn": torch.nn, "th": torch, "dict": dict})
    for name in ("learning_rate", "clip_range"):
        value = params.get(name)
        if isinstance(value, str) and value.startswith("lin_"):
            params[name] = float(value[4:])
    venv = make_vec_env(lambda: _make_env(env_id), n_envs=n_envs, seed=0)
    if normalize:
        venv = VecNormalize(venv)
    cls = {"ppo": PPO, "sac": SAC, "dqn": DQN}[algo]
    if "buffer_size" in params or algo in ("dqn", "sac"):  # (Atari's 1M frame stacks would need 26 GiB; a step's
        # time does not depend on the buffer's size)
        params["buffer_size"] = min(int(params.get("buffer_size", 1_000_000)), 100_000)
    learning_starts = int(params.get("learning_starts", 0))
    if "learning_starts" in params:
        params["learning_starts"] = min(learning_starts, 1000)  # measure the training regime, not warm-up
    model = cls(policy, venv, seed=0, device="cpu", **params)
    warmup = max(int(params.get("learning_starts", 0)) + 100, int(params.get("n_steps", 0)) * n_envs)
    warm, sps = _timed_learn(model, warmup, steps)
    return {"steps_per_second": sps, "warmup_seconds": warm, "zoo_entry": key, "n_envs": n_envs}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=10_000, help="timed steps per stream measurement")
    parser.add_argument("--baseline-steps", type=int, default=3_000, help="timed steps per SB3 baseline")
    parser.add_argument("--warmup", type=int, default=1_000)
    parser.add_argument(
        "--repeats",
        type=int,
        default=5,
        help="interleaved repetitions of the fused / autograd / floor runs (medians reported)",
    )
    parser.add_argument("--skip-baselines", action="store_true")
    parser.add_argument("--envs", nargs="*", default=None, help="only these cases (labels), e.g. HalfCheetah-v4")
    parser.add_argument("--json", default="throughput.json")
    args = parser.parse_args()
    cases = CASES if not args.envs else [case for case in CASES if case[0] in args.envs]
    if not cases:
        parser.error(f"--envs: no case among {args.envs}; the cases are {[case[0] for case in CASES]}")

    from floors import machine_rates

    RATES.update(machine_rates())
    rows = []
    for label, algo, env_id, policy, baselines in cases:
        row: dict[str, Any] = {"env": label, "algo": algo}
        # Interleave the repetitions so that a slow phase of a shared machine hits every variant alike; each
        # ratio is taken within one repetition (runs seconds apart), and the medians of the ratios reported.
        reps: dict[str, list[dict[str, Any]]] = {"fused": [], "autograd": [], "env_floor": []}
        for _ in range(args.repeats):
            reps["fused"].append(stream_agent(algo, env_id, policy, "fused", args.steps, args.warmup))
            reps["env_floor"].append(env_floor(algo, env_id, policy, args.steps))
            reps["autograd"].append(
                stream_agent(algo, env_id, policy, "autograd", max(args.steps // 5, 1000), args.warmup)
            )
        sps = {key: [r["steps_per_second"] for r in runs] for key, runs in reps.items()}
        over_floor = [f / a for a, f in zip(sps["fused"], sps["env_floor"], strict=True)]
        over_autograd = [a / b for a, b in zip(sps["fused"], sps["autograd"], strict=True)]
        for key, runs in reps.items():
            ordered = sorted(runs, key=lambda r: r["steps_per_second"])
            row[key] = {**ordered[len(runs) // 2], "all_steps_per_second": sps[key]}
        row["fused_over_autograd"] = float(np.median(over_autograd))
        row["agent_step_over_floor_step"] = float(np.median(over_floor))  # (1/fused) / (1/floor)
        row["all_fused_over_autograd"] = over_autograd
        row["all_agent_step_over_floor_step"] = over_floor
        row.update(stream_parts(algo, env_id, policy, args.steps, args.warmup))
        # the agent's own work: the whole step less the env floor's step (medians of the repetitions)
        agent_us = [1e6 / f - 1e6 / e for f, e in zip(sps["fused"], sps["env_floor"], strict=True)]
        row["agent_us"] = float(np.median(agent_us))
        row["agent_over_compute_floor"] = row["agent_us"] / row["network"]["compute_floor_us"]
        row["agent_over_memory_floor"] = row["agent_us"] / row["network"]["memory_floor_us"]
        if env_id.startswith("ALE/"):
            chains: dict[str, list[float]] = {"ale4": [], "ale": [], "wrappers": []}
            for _ in range(args.repeats):
                for chain, times in chains.items():
                    times.append(atari_chain(env_id, chain, max(args.steps // 2, 1000)))
            row["atari_chain_us"] = {chain: float(np.median(times)) for chain, times in chains.items()}
            row["atari_chain_over_ale4"] = {
                chain: float(np.median([t / a for t, a in zip(times, chains["ale4"], strict=True)]))
                for chain, times in chains.items()
                if chain != "ale4"
            }
        if not args.skip_baselines:
            for name in baselines:
                row[name] = sb3_baseline(name, env_id, args.baseline_steps)
        rows.append(row)
        print(f"done: {label}", flush=True)

    header = f"{'env':<22} {'algo':<9} {'fused':>8} {'autograd':>9} {'floor':>8} {'fused/auto':>10} {'step/floor':>10}"
    extra = sorted({k for r in rows for k in r if k in ("ppo", "sac", "dqn")})
    header += "".join(f" {name.upper():>8}" for name in extra)
    print(
        f"\nsteps per second (one process, one thread; medians of {args.repeats} interleaved repetitions; "
        "ratios: medians of the per-repetition ratios)"
    )
    print(header)
    for r in rows:
        line = (
            f"{r['env']:<22} {r['algo']:<9} {r['fused']['steps_per_second']:>8.0f} "
            f"{r['autograd']['steps_per_second']:>9.0f} {r['env_floor']['steps_per_second']:>8.0f} "
            f"{r['fused_over_autograd']:>9.1f}x {r['agent_step_over_floor_step']:>9.2f}x"
        )
        line += "".join(f" {r[name]['steps_per_second']:>8.0f}" if name in r else f" {'-':>8}" for name in extra)
        print(line)
    for r in rows:
        ratios = ", ".join(f"{x:.2f}" for x in r["all_agent_step_over_floor_step"])
        print(f"agent step / floor step per repetition, {r['env']}: {ratios}")
    print(
        f"\nfloors (this core: {RATES['macs_per_second'] / 1e9:.1f} G multiply-adds/s in a one-thread float32 matmul, "
        f"{RATES['copy_bytes_per_second'] / 1e9:.1f} GB/s copy bandwidth, read + write; see floors.py)"
    )
    print(
        f"{'env':<22} {'step µs':>8} {'floor µs':>9} {'agent µs':>9} {'compute fl.':>11} {'memory fl.':>10} "
        f"{'agent/compute':>13} {'agent/memory':>12}"
    )
    for r in rows:
        n = r["network"]
        print(
            f"{r['env']:<22} {1e6 / r['fused']['steps_per_second']:>8.1f} "
            f"{1e6 / r['env_floor']['steps_per_second']:>9.1f} {r['agent_us']:>9.1f} {n['compute_floor_us']:>11.1f} "
            f"{n['memory_floor_us']:>10.1f} {r['agent_over_compute_floor']:>12.2f}x "
            f"{r['agent_over_memory_floor']:>11.2f}x"
        )
    print("\nper-part timing of one fused learn() (µs per step; the timers add ~0.1 µs per part)")
    print(f"{'env':<22} " + " ".join(f"{k:>9}" for k in ("env", "normalize", "act", "update", "loop", "step")))
    for r in rows:
        parts = r["parts_us"]
        print(
            f"{r['env']:<22} "
            + " ".join(f"{parts[k]:>9.1f}" for k in ("env", "normalize", "act", "update", "loop", "step"))
        )
    for r in rows:
        if "atari_chain_us" in r:
            us, ratio = r["atari_chain_us"], r["atari_chain_over_ale4"]
            print(
                f"\n{r['env']} env chain, random actions (µs per step, medians; ratios: medians per repetition): "
                f"ALE's own frameskip-4 step {us['ale4']:.0f}; AtariPreprocessing {us['ale']:.0f} "
                f"({ratio['ale']:.2f}x); SB3's wrappers {us['wrappers']:.0f} ({ratio['wrappers']:.2f}x)"
            )
    print("\ncompile / warm-up seconds (fused):", {r["env"]: round(r["fused"]["warmup_seconds"], 2) for r in rows})
    meta = {"machine": platform.platform(), "processor": platform.processor(), "cpus": os.cpu_count(), **RATES}
    with open(args.json, "w") as f:
        json.dump({"meta": meta, "rows": rows}, f, indent=2)
    print(f"written: {args.json}")


if __name__ == "__main__":
    main()
