"""
Experiments at the paper's scale: multi-seed sweeps of zoo configs on Ray
(:mod:`sb3_stream.experiments.sweep`) and paper-style plots of their results
(:mod:`sb3_stream.experiments.plot`). Ready-made grids (stream barrier, ablations) are in
``sb3_stream/experiments/grids/``.
"""

from pathlib import Path

#: Folder of the ready-made grid files.
GRIDS_DIR = Path(__file__).resolve().parent / "grids"

__all__ = ["GRIDS_DIR"]
