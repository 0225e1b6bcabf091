"""
Side-by-side throughput of two source trees (e.g. a commit before a change and the working tree), measured
in one run: each repetition runs every tree once, in alternating fresh processes, so that the machine's
drift affects both alike. Per tree it prints the median steps per second of ``throughput.stream_agent`` (the
tree's own ``benchmarks/throughput.py``), and the median of the per-repetition ratios new / base.

    git worktree add /tmp/base <commit>
    python benchmarks/side_by_side.py --base /tmp/base --repeats 7
    python benchmarks/side_by_side.py --base /tmp/base --case "StreamQ MinAtar/Breakout-v1 CnnPolicy"
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

#: runs one measurement with the tree given as argv[1] first on sys.path (an editable install of another
#: tree is taken off the import system first)
_CHILD = """
import json, sys
sys.meta_path[:] = [f for f in sys.meta_path if "editable" not in type(f).__module__.lower()]
sys.path[:0] = [sys.argv[1], sys.argv[1] + "/benchmarks"]
import sb3_stream, throughput
assert sb3_stream.__file__.startswith(sys.argv[1]), sb3_stream.__file__
algo, env_id, policy = sys.argv[2].split()
result = throughput.stream_agent(algo, env_id, policy, sys.argv[3], int(sys.argv[4]), int(sys.argv[5]))
print(json.dumps(result))
"""

DEFAULT_CASES = ["StreamAC HalfCheetah-v4 MlpPolicy", "StreamQ MinAtar/Breakout-v1 CnnPolicy"]


def measure(tree: Path, case: str, backend: str, steps: int, warmup: int) -> float:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    args = [sys.executable, "-c", _CHILD, str(tree), case, backend, str(steps), str(warmup)]
    out = subprocess.run(args, check=True, capture_output=True, text=True, env=env).stdout
    return float(json.loads(out.strip().splitlines()[-1])["steps_per_second"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--base", type=Path, required=True, help="the source tree to compare against")
    parser.add_argument("--new", type=Path, default=Path(__file__).resolve().parents[1], help="default: this tree")
    parser.add_argument("--case", action="append", help='"Algo env-id Policy" (default: AC HalfCheetah, Q MinAtar)')
    parser.add_argument("--backend", default="fused")
    parser.add_argument("--steps", type=int, default=10_000)
    parser.add_argument("--warmup", type=int, default=1_000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    trees = {"base": args.base.resolve(), "new": args.new.resolve()}
    for case in args.case or DEFAULT_CASES:
        runs: dict[str, list[float]] = {"base": [], "new": []}
        for i in range(args.repeats):
            order = ["base", "new"] if i % 2 == 0 else ["new", "base"]
            for name in order:
                runs[name].append(measure(trees[name], case, args.backend, args.steps, args.warmup))
        ratios = [n / b for n, b in zip(runs["new"], runs["base"], strict=True)]
        print(
            f"{case} ({args.backend}): base {statistics.median(runs['base']):.0f} steps/s, "
            f"new {statistics.median(runs['new']):.0f} steps/s, new/base median {statistics.median(ratios):.3f} "
            f"(per repetition: {', '.join(f'{r:.3f}' for r in ratios)})",
            flush=True,
        )


if __name__ == "__main__":
    main()
