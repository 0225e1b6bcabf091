"""
Stream TD(λ) on the Electricity Transformer Temperature (ETT) series: predict the discounted sum of
future oil temperatures (γ = 0.99, a horizon of about 100 steps) from memory traces of the load
features, as in Sec. 4.5 / Figure 11 of the stream-x paper.

The agent makes one prediction per time step, *before* learning from that step (online prediction),
and sees the series once. The script writes ``ett_prediction.png`` (prediction vs the true discounted
return at the start and at the end of the series, temperatures min-max normalized like the paper's
figure) and prints the mean absolute and root-mean-square errors on the first and last 10% of the
series. The last ``log(0.01) / log(γ)`` steps, whose true return is cut short by the end of the data,
are left out of the "end" figures.

Usage (the CSV is never downloaded; pass a local copy, e.g. ``ETTh2.csv`` or ``ETTm2.csv``)::

    python examples/ett_prediction.py --csv path/to/ETTh2.csv --out /tmp/ett
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from sb3_stream import StreamTD
from sb3_stream.envs import ETTStreamEnv, ett_discounted_returns


class RecordPredictions(BaseCallback):
    """Collects ``model.last_prediction`` (v̂(S_t) before the update of step t, in cumulant units)."""

    def __init__(self) -> None:
        super().__init__()
        self.predictions: list[float] = []

    def _on_step(self) -> bool:
        self.predictions.append(self.model.last_prediction)  # type: ignore[attr-defined]
        return True


def error_figures(predictions: np.ndarray, returns: np.ndarray, window: slice) -> dict[str, float]:
    """Mean absolute error, RMSE and the mean true return over ``window``."""
    error = predictions[window] - returns[window]
    return {
        "mae": float(np.mean(np.abs(error))),
        "rmse": float(np.sqrt(np.mean(error**2))),
        "mean_return": float(np.mean(returns[window])),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--csv", required=True, help="path of an ETT CSV file (date,HUFL,...,OT)")
    parser.add_argument("--out", required=True, help="output directory for the figure and the numbers")
    parser.add_argument("--gamma", type=float, default=0.99, help="discount factor of the prediction")
    parser.add_argument("--lamda", type=float, default=0.8, help="trace decay λ")
    parser.add_argument("--memory-beta", type=float, default=0.999, help="decay of the observation memory traces")
    parser.add_argument(
        "--no-bias-correction",
        action="store_true",
        help="raw memory traces (the paper's text) instead of the bias-corrected ones (the official code)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--backend", default="auto", choices=["auto", "fused", "autograd"])
    parser.add_argument("--plot-steps", type=int, default=1000, help="time steps shown in each panel")
    args = parser.parse_args()

    env = ETTStreamEnv(args.csv, memory_beta=args.memory_beta, bias_correction=not args.no_bias_correction)
    model = StreamTD("MlpPolicy", env, gamma=args.gamma, lamda=args.lamda, seed=args.seed, backend=args.backend)
    recorder = RecordPredictions()
    start = time.perf_counter()
    model.learn(env.n_steps, callback=recorder, log_interval=None)
    seconds = time.perf_counter() - start

    predictions = np.asarray(recorder.predictions)
    returns = ett_discounted_returns(env.cumulants, args.gamma)
    n = len(predictions)
    tail = math.ceil(math.log(0.01) / math.log(args.gamma)) if args.gamma > 0 else 1  # truncated true returns
    k = n // 10
    first, last = slice(0, k), slice(n - tail - k, n - tail)
    results = {
        "csv": os.path.abspath(args.csv),
        "steps": n,
        "seconds": seconds,
        "backend": model.learner_backend,
        "first_10pct": error_figures(predictions, returns, first),
        "last_10pct": error_figures(predictions, returns, last),
        "last_window": [last.start, last.stop],
    }

    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "ett_prediction.json"), "w") as f:
        json.dump(results, f, indent=2)
    np.savez(os.path.join(args.out, "ett_prediction.npz"), predictions=predictions, returns=returns)
    figure = os.path.join(args.out, "ett_prediction.png")
    plot(predictions, returns, args.plot_steps, tail, figure, os.path.basename(args.csv))

    print(f"{n} steps in {seconds:.1f} s ({model.learner_backend} backend)")
    for name in ("first_10pct", "last_10pct"):
        r = results[name]
        print(f"{name:>12}: MAE {r['mae']:8.2f}  RMSE {r['rmse']:8.2f}  (mean true return {r['mean_return']:.1f})")
    print(f"figure: {figure}")


def plot(predictions: np.ndarray, returns: np.ndarray, width: int, tail: int, path: str, title: str) -> None:
    """Two panels like the paper's Figure 11: the start and the end of the series, min-max normalized."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    low, high = float(returns.min()), float(returns.max())
    scale = (high - low) or 1.0
    n = len(predictions)
    width = min(width, (n - tail) // 2)
    panels = (
        ("Start of the time series", slice(0, width)),
        ("End of the time series", slice(n - tail - width, n - tail)),
    )
    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    for ax, (name, window) in zip(axes, panels):
        steps = np.arange(n)[window]
        ax.plot(steps, (returns[window] - low) / scale, label="true return", color="black", linewidth=1.2)
        ax.plot(steps, (predictions[window] - low) / scale, label="stream TD(λ) prediction", color="tab:purple")
        ax.set_title(name)
        ax.set_xlabel("time step")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("discounted return (min-max normalized)")
    axes[0].legend(loc="best")
    fig.suptitle(f"Stream TD(λ) on {title}")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
