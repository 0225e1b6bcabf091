"""
Hashes of everything a model learns (weights, observation statistics, traces, optimizer state) after 3,000 steps
of several algorithm / environment / backend cases: a refactoring that must not change the numerics gives the
same hashes. Run it for two source trees and compare the lines:

    git worktree add /tmp/base <commit>
    python benchmarks/parameter_hashes.py /tmp/base > base.txt
    python benchmarks/parameter_hashes.py > new.txt && diff base.txt new.txt
"""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path
from typing import Any

#: (algorithm, env id, policy, backend, extra keyword arguments)
CASES: list[tuple[str, str, str, str, dict[str, Any]]] = [
    ("StreamAC", "HalfCheetah-v4", "MlpPolicy", "fused", {}),
    ("StreamAC", "HalfCheetah-v4", "MlpPolicy", "autograd", {}),
    ("StreamAC", "CartPole-v1", "MlpPolicy", "fused", {}),
    ("StreamAC", "Pendulum-v1", "MlpPolicy", "fused", {"optimizer": "AdaptiveObGD"}),
    ("StreamQ", "CartPole-v1", "MlpPolicy", "fused", {}),
    ("StreamQ", "MinAtar/Breakout-v1", "CnnPolicy", "fused", {}),
    ("StreamSARSA", "CartPole-v1", "MlpPolicy", "autograd", {}),
    ("StreamTD", "CartPole-v1", "MlpPolicy", "fused", {}),
]


def main() -> None:
    tree = str(Path(sys.argv[1] if len(sys.argv) > 1 else Path(__file__).resolve().parents[1]).resolve())
    # the tree given first on sys.path (an editable install of another tree is taken off the import system)
    sys.meta_path[:] = [f for f in sys.meta_path if "editable" not in type(f).__module__.lower()]
    sys.path.insert(0, tree)
    import torch

    import sb3_stream
    from sb3_stream.envs import make_env

    assert sb3_stream.__file__ is not None and sb3_stream.__file__.startswith(tree), sb3_stream.__file__
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    for algo, env_id, policy, backend, kwargs in CASES:
        model = getattr(sb3_stream, algo)(policy, make_env(env_id), seed=0, backend=backend, **kwargs)
        model.learn(3000, log_interval=None)
        digest = hashlib.sha256()
        for value in model.policy.state_dict().values():
            digest.update(value.detach().cpu().numpy().tobytes())
        for p in model.policy.parameters():
            for _, state in sorted(model.policy.optimizer.state[p].items()):
                if torch.is_tensor(state):
                    digest.update(state.cpu().numpy().tobytes())
        print(algo, env_id, backend, kwargs, digest.hexdigest()[:16], flush=True)


if __name__ == "__main__":
    main()
