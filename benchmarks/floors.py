"""
What this machine allows one stream-x step, and where a step's time goes.

- **Compute floor** of a network: the multiply-adds of one update (the forward passes the algorithm runs per
  step, the weight gradients and the gradients of the layer inputs) ÷ this core's multiply-add rate, measured
  with a large single-thread float32 matrix product (``torch.mm``).
- **Memory floor**: the bytes one update must move at the least (every weight and every eligibility trace read
  once and written once: 16 bytes per parameter, 24 with Adaptive ObGD's second moments) ÷ this core's copy
  bandwidth, measured as the bytes read plus written per second by ``numpy.copyto`` of an array far larger
  than the caches.
- **Per-part timing** of ``learn``: the environment step (the whole wrapped VecEnv), the observation
  normalization, the action choice (``_stream_step``), the update (``_stream_update``) and the rest of the loop.

- **Product floor** (:func:`product_floor`): each matrix product of an update timed alone at its exact shape,
  plus ObGD's weight step, which has to wait for all of them. No implementation built on this core's products can
  take less; set against the compute floor it shows how much of the matmul rate small single-sample products get.

    python benchmarks/floors.py                    # the machine's rates and the floors of the paper's networks

:func:`machine_rates`, :func:`network_floors` and :func:`part_timing` are used by ``throughput.py``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from torch import nn


def machine_rates(matmul_size: int = 1024, copy_mib: int = 256, repeats: int = 5) -> dict[str, float]:
    """
    This core's float32 multiply-add rate (one thread) and copy bandwidth (best of ``repeats``).

    :return: ``{"macs_per_second": ..., "copy_bytes_per_second": ...}``
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        a = torch.randn(matmul_size, matmul_size)
        b = torch.randn(matmul_size, matmul_size)
        out = torch.empty(matmul_size, matmul_size)
        torch.mm(a, b, out=out)
        best = min(_seconds(lambda: torch.mm(a, b, out=out), 3) for _ in range(repeats))
        macs = matmul_size**3 * 3 / best
    finally:
        torch.set_num_threads(threads)
    n = copy_mib * 2**20 // 4
    src = np.ones(n, dtype=np.float32)
    dst = np.empty_like(src)
    np.copyto(dst, src)
    best = min(_seconds(lambda: np.copyto(dst, src), 2) for _ in range(repeats))
    return {"macs_per_second": macs, "copy_bytes_per_second": 2 * src.nbytes * 2 / best}


def _seconds(fn: Callable[[], Any], times: int) -> float:
    start = time.perf_counter()
    for _ in range(times):
        fn()
    return time.perf_counter() - start


Shape = tuple[int, int, int]


def _best_mm(shape: Shape, repeats: int) -> float:
    """The best of ``repeats`` timings of one ``torch.mm`` of an ``M × K`` by a ``K × N`` matrix, in seconds."""
    m, k, n = shape
    a, b, out = torch.randn(m, k), torch.randn(k, n), torch.empty(m, n)
    torch.mm(a, b, out=out)
    return min(_seconds(lambda: torch.mm(a, b, out=out), 1) for _ in range(repeats))


def _best_add(size: int, repeats: int) -> float:
    """The best of ``repeats`` timings of ObGD's weight step ``w.add_(z, alpha=c)`` on ``size`` numbers."""
    w, z = torch.randn(size), torch.randn(size)
    w.add_(z, alpha=1e-9)
    return min(_seconds(lambda: w.add_(z, alpha=1e-9), 1) for _ in range(repeats))


def _layer_shapes(network: nn.Module, obs: torch.Tensor) -> list[Shape]:
    """
    The forward product ``(M, K, N)`` of each ``nn.Linear`` / ``nn.Conv2d`` of ``network`` on ``obs``: an
    ``M × K`` weight matrix times a ``K × N`` input (``N`` = 1 for a linear layer, the output positions for a
    convolution, whose ``K`` is in_channels · kh · kw). Its multiply-adds are ``M · K · N``.
    """
    shapes: list[Shape] = []

    def hook(module: nn.Module, inputs: tuple[torch.Tensor, ...], output: torch.Tensor) -> None:
        if isinstance(module, nn.Linear):
            shapes.append((module.out_features, module.in_features, 1))
        else:
            assert isinstance(module, nn.Conv2d)
            kh, kw = module.kernel_size
            positions = int(output[0].numel()) // module.out_channels
            shapes.append((module.out_channels, module.in_channels * kh * kw // module.groups, positions))

    handles = [m.register_forward_hook(hook) for m in network.modules() if isinstance(m, (nn.Linear, nn.Conv2d))]
    try:
        with torch.no_grad():
            network(obs)
    finally:
        for handle in handles:
            handle.remove()
    return shapes


def _update_products(shapes: list[Shape], forward_passes: int) -> list[Shape]:
    """
    The matrix products ``(M, K, N)`` of one update of a network: ``forward_passes`` forward passes, the weight
    gradients (``M × N`` output gradient times the ``N × K`` transposed input) and the input gradients
    (``K × M`` transposed weights times the ``M × N`` output gradient) of all layers but the first.
    """
    products = [shape for _ in range(forward_passes) for shape in shapes]
    products += [(m, n, k) for m, k, n in shapes]
    products += [(k, m, n) for m, k, n in shapes[1:]]
    return products


def _macs(products: list[Shape]) -> int:
    return sum(m * k * n for m, k, n in products)


def _step_networks(model: Any) -> list[tuple[list[Shape], int]]:
    """
    The networks one step of ``model`` runs, as (layer shapes, forward passes per step).

    Forward passes per step: Stream AC, the critic's v̂(S) and v̂(S′) and the actor's π(·|S′) (π(·|S) was
    computed by the previous update); the value algorithms, q̂(S) to act (with the weights of the last update; the
    update reuses it) and q̂(S′) for the target (with the weights before this update). Both are counted: an update
    changes every weight, so neither pass can stand in for the other.
    """
    policy = model.policy
    obs = torch.zeros((1, *model.observation_space.shape))
    x = policy.obs_normalizer(obs)
    if hasattr(policy, "q_net"):
        return [(_layer_shapes(policy.q_net, x), 2)]
    actor = nn.Sequential(policy.pi_features_extractor, policy.mlp_extractor.policy_net)
    critic = nn.Sequential(policy.vf_features_extractor, policy.mlp_extractor.value_net, policy.value_net)
    actor_layers = _layer_shapes(actor, x)
    latent = actor(x)
    actor_layers += _layer_shapes(policy.action_net, latent)
    if hasattr(policy, "std_net"):
        actor_layers += _layer_shapes(policy.std_net, latent)
    return [(actor_layers, 1), (_layer_shapes(critic, x), 2)]


def _n_params(model: Any) -> tuple[int, bool]:
    groups = model.policy.optimizer.param_groups
    return sum(p.numel() for group in groups for p in group["params"]), "beta2" in groups[0]


def network_floors(model: Any, rates: dict[str, float]) -> dict[str, float]:
    """The compute and memory floors of one step of ``model`` (a stream-x algorithm), in µs (see the module)."""
    n_params, adaptive = _n_params(model)
    macs = sum(_macs(_update_products(shapes, passes)) for shapes, passes in _step_networks(model))
    bytes_moved = (24 if adaptive else 16) * n_params
    return {
        "params": float(n_params),
        "macs_per_update": float(macs),
        "bytes_per_update": float(bytes_moved),
        "compute_floor_us": macs / rates["macs_per_second"] * 1e6,
        "memory_floor_us": bytes_moved / rates["copy_bytes_per_second"] * 1e6,
    }


def product_floor(model: Any, repeats: int = 200) -> dict[str, float]:
    """
    A lower bound on one step of ``model`` from this core's own matrix products: each product of an update
    (:func:`_update_products`) timed alone with ``torch.mm`` at its exact shape (one thread, operands in cache,
    the best of ``repeats``), plus ObGD's weight step ``w ← w + c·z`` over all parameters (``Tensor.add_``, in
    cache). ObGD's step size needs ‖z‖₁ over every parameter, so the weight step cannot start before the last
    gradient is in the traces: it adds to the products' time instead of overlapping it.

    Everything else a step does is left out (patch gathers, activations, LayerNorm, the trace update, the
    observation normalization, the environment's cache evictions), so no implementation built on these products
    can be faster.

    :return: ``{"products_us", "weight_step_us", "floor_us", "product_macs_per_second"}``
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        products = [p for shapes, passes in _step_networks(model) for p in _update_products(shapes, passes)]
        # a torch call's own dispatch (a 1 × 1 product, an add of one number) is taken off each timing
        mm_call, add_call = _best_mm((1, 1, 1), repeats), _best_add(1, repeats)
        seconds = sum(max(_best_mm(shape, repeats) - mm_call, 0.0) for shape in products)
        n_params, _ = _n_params(model)
        step = max(_best_add(n_params, repeats) - add_call, 0.0)
    finally:
        torch.set_num_threads(threads)
    return {
        "products_us": seconds * 1e6,
        "weight_step_us": step * 1e6,
        "floor_us": (seconds + step) * 1e6,
        "product_macs_per_second": _macs(products) / seconds,
    }


class _Timer:
    """Wraps a callable and sums the nanoseconds spent in it."""

    def __init__(self, fn: Callable[..., Any]) -> None:
        self.fn = fn
        self.ns = 0

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        start = time.perf_counter_ns()
        try:
            return self.fn(*args, **kwargs)
        finally:
            self.ns += time.perf_counter_ns() - start


def part_timing(model: Any, steps: int) -> dict[str, float]:
    """
    ``model.learn(steps)`` with the parts of a step timed (µs per step): ``env`` (the wrapped VecEnv's step),
    ``normalize`` (the observation normalization), ``act`` (``_stream_step``), ``update`` (``_stream_update``),
    ``loop`` (the rest of the learn loop: bookkeeping, logging, schedules). The timers add ~0.1 µs per part.
    """
    env, normalizer = model.get_env(), model.policy.obs_normalizer
    timers = {
        "env": _Timer(env.step),
        "normalize": _Timer(normalizer.update_normalize),
        "act": _Timer(model._stream_step),
        "update": _Timer(model._stream_update),
    }
    env.step, normalizer.update_normalize = timers["env"], timers["normalize"]
    model._stream_step, model._stream_update = timers["act"], timers["update"]
    try:
        start = time.perf_counter_ns()
        model.learn(steps, log_interval=None, reset_num_timesteps=False)
        total = time.perf_counter_ns() - start
    finally:
        del env.step, normalizer.update_normalize, model._stream_step, model._stream_update
    parts = {name: timer.ns / steps / 1e3 for name, timer in timers.items()}
    parts["loop"] = total / steps / 1e3 - sum(parts.values())
    parts["step"] = total / steps / 1e3
    return parts


def main() -> None:
    import os

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    torch.set_num_threads(1)
    import sb3_stream
    from sb3_stream.envs import make_env

    rates = machine_rates()
    print(
        f"this core: {rates['macs_per_second'] / 1e9:.1f} G multiply-adds/s (float32 matmul, one thread), "
        f"copy bandwidth {rates['copy_bytes_per_second'] / 1e9:.1f} GB/s (read + write)"
    )
    for algo, env_id, policy in [
        ("StreamAC", "HalfCheetah-v4", "MlpPolicy"),
        ("StreamQ", "MinAtar/Breakout-v1", "CnnPolicy"),
        ("StreamQ", "ALE/Breakout-v5", "CnnPolicy"),
    ]:
        try:
            model = getattr(sb3_stream, algo)(policy, make_env(env_id), seed=0)
        except Exception as err:  # an environment package missing
            print(f"{env_id}: skipped ({type(err).__name__}: {err})")
            continue
        f = network_floors(model, rates)
        print(
            f"{env_id:<22} {algo:<9} {f['params']:>9.0f} params, {f['macs_per_update'] / 1e6:7.2f} M MACs / update: "
            f"compute floor {f['compute_floor_us']:7.1f} µs, memory floor {f['memory_floor_us']:6.1f} µs"
        )
        b = product_floor(model)
        print(
            f"{'':<32} its products one at a time: {b['products_us']:7.1f} µs "
            f"({b['product_macs_per_second'] / 1e9:.1f} G multiply-adds/s) + weight step {b['weight_step_us']:5.1f} µs "
            f"= {b['floor_us']:7.1f} µs = {b['floor_us'] / f['compute_floor_us']:.2f}x the compute floor, "
            f"{b['floor_us'] / f['memory_floor_us']:.2f}x the memory floor"
        )


if __name__ == "__main__":
    main()
