"""Callbacks of the sweep runner: an exact per-episode log and atomic, resumable checkpoints."""

from __future__ import annotations

import json
import os
import shutil
import time
import uuid
from pathlib import Path
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback

from sb3_stream.common.utils import atomic_write_text

EPISODES_FILE = "episodes.csv"
EPISODES_HEADER = "timesteps,r,l,t\n"
CHECKPOINT_DIR = "checkpoints"
CHECKPOINT_STATE = "state.json"


class EpisodeRecorder(BaseCallback):
    """
    Append one row ``timesteps,r,l,t`` to ``episodes.csv`` per finished episode: the global step count
    of the model when it ended, the return and length reported by the ``Monitor`` (true game scores on
    Atari, where the ``Monitor`` is innermost) and the wall time since the run started. Unlike the
    ``Monitor`` CSV the step count is exact across resumed runs, so the plots use this file.

    :param path: the CSV file (created with a header if missing, appended to otherwise)
    :param time_offset: wall time already spent in earlier attempts of the run (seconds)
    """

    def __init__(self, path: str | Path, time_offset: float = 0.0) -> None:
        super().__init__()
        self.path = Path(path)
        self.time_offset = time_offset
        self.n_rows = count_episode_rows(self.path)
        self._start = time.time()

    def _on_training_start(self) -> None:
        if not self.path.exists():
            self.path.write_text(EPISODES_HEADER)

    def _on_step(self) -> bool:
        infos = self.locals.get("infos") or ()
        rows = []
        for info in infos:
            episode = info.get("episode") if isinstance(info, dict) else None
            if episode is not None:
                elapsed = self.time_offset + time.time() - self._start
                rows.append(f"{self.num_timesteps},{float(episode['r'])!r},{int(episode['l'])},{elapsed:.3f}\n")
        if rows:
            with self.path.open("a") as handle:
                handle.writelines(rows)
            self.n_rows += len(rows)
        return True

    @property
    def elapsed(self) -> float:
        """Wall time of the run, this attempt included (seconds)."""
        return self.time_offset + time.time() - self._start


def count_episode_rows(path: Path) -> int:
    """Number of data rows of an ``episodes.csv`` (0 if it does not exist)."""
    if not path.exists():
        return 0
    with path.open() as handle:
        return max(sum(1 for _ in handle) - 1, 0)


def truncate_rows(path: Path, n_rows: int, n_header: int) -> None:
    """Keep the first ``n_header`` header lines and ``n_rows`` data rows of a CSV file (in place)."""
    if not path.exists():
        return
    lines = path.read_text().splitlines(keepends=True)
    atomic_write_text(path, "".join(lines[: n_header + n_rows]))


class RunCheckpoint(BaseCallback):
    """
    Save a resumable checkpoint every ``save_freq`` environment steps into
    ``<run_dir>/checkpoints/step_<N>/``: ``model.zip`` (weights, optimizer state — the eligibility traces of
    the stream algorithms —, counters, the stream algorithms' normalization statistics),
    ``vecnormalize.pkl`` (the env's ``VecNormalize``, SB3 baselines), ``replay_buffer.pkl``
    (off-policy baselines, optional) and ``state.json``. The folder is written under a temporary name
    and renamed when complete, then all but the ``keep`` newest checkpoints are deleted, so an interruption
    at any point leaves a complete checkpoint, and a checkpoint damaged later (a disk error, a truncated
    copy) still has an older one to fall back on (:func:`latest_checkpoint`).

    :param run_dir: the run's folder
    :param save_freq: steps between checkpoints
    :param recorder: the run's :class:`EpisodeRecorder` (its row count is saved so a resume can drop
        the episodes logged after the checkpoint)
    :param save_replay_buffer: also save the replay buffer of off-policy algorithms
    :param keep: number of checkpoints kept
    """

    def __init__(
        self,
        run_dir: str | Path,
        save_freq: int,
        recorder: EpisodeRecorder,
        save_replay_buffer: bool = True,
        keep: int = 2,
    ) -> None:
        super().__init__()
        if save_freq < 1:
            raise ValueError(f"Invalid save_freq={save_freq!r}: expected a positive number of steps")
        self.root = Path(run_dir) / CHECKPOINT_DIR
        self.save_freq = save_freq
        self.recorder = recorder
        self.save_replay_buffer = save_replay_buffer
        self.keep = max(int(keep), 1)
        self._next = 0

    def _on_training_start(self) -> None:
        self._next = (self.model.num_timesteps // self.save_freq + 1) * self.save_freq

    def _on_step(self) -> bool:
        if self.model.num_timesteps >= self._next:
            self.save()
            self._next = (self.model.num_timesteps // self.save_freq + 1) * self.save_freq
        return True

    def save(self) -> Path:
        """Write a checkpoint of the current state and delete the older ones."""
        steps = int(self.model.num_timesteps)
        final = self.root / f"step_{steps}"
        tmp = self.root / f".step_{steps}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        self.model.save(tmp / "model.zip")
        vec_normalize = self.model.get_vec_normalize_env()
        if vec_normalize is not None:
            vec_normalize.save(str(tmp / "vecnormalize.pkl"))
        if self.save_replay_buffer and getattr(self.model, "replay_buffer", None) is not None:
            self.model.save_replay_buffer(tmp / "replay_buffer.pkl")  # type: ignore[attr-defined]
        state = {"timesteps": steps, "episodes": self.recorder.n_rows, "elapsed": self.recorder.elapsed}
        (tmp / CHECKPOINT_STATE).write_text(json.dumps(state))
        shutil.rmtree(final, ignore_errors=True)
        os.replace(tmp, final)
        for old in sorted(self.root.glob("step_*"), key=_checkpoint_step, reverse=True)[self.keep :]:
            shutil.rmtree(old, ignore_errors=True)
        return final


def _checkpoint_step(folder: Path) -> int:
    """N of a ``step_<N>`` folder (−1 for a name that is not one)."""
    suffix = folder.name.removeprefix("step_")
    return int(suffix) if suffix.isdigit() else -1


#: pickles larger than this are only checked for being non-empty (a full replay buffer can be gigabytes)
_FULL_CHECK_BYTES = 256 * 2**20


def checkpoint_problem(folder: str | Path) -> str | None:
    """
    What keeps the checkpoint in ``folder`` from loading, or ``None`` when it is whole: ``state.json`` must
    parse, ``model.zip`` must be an intact zip archive (every member's CRC) with SB3's ``data``, and the
    pickles must unpickle.
    """
    import pickle
    import zipfile

    folder = Path(folder)
    try:
        state = json.loads((folder / CHECKPOINT_STATE).read_text())
        int(state["timesteps"]), int(state["episodes"])
    except (OSError, ValueError, KeyError, TypeError) as error:
        return f"{folder / CHECKPOINT_STATE}: {type(error).__name__}: {error}"
    try:
        with zipfile.ZipFile(folder / "model.zip") as archive:
            broken = archive.testzip()
            if broken is not None:
                return f"{folder / 'model.zip'}: member {broken!r} is damaged"
            if "data" not in archive.namelist():
                return f"{folder / 'model.zip'}: not a model saved by save() (no 'data')"
    except (OSError, zipfile.BadZipFile, EOFError) as error:
        return f"{folder / 'model.zip'}: {type(error).__name__}: {error}"
    for name in ("vecnormalize.pkl", "replay_buffer.pkl"):
        path = folder / name
        if not path.is_file():
            continue
        try:
            size = path.stat().st_size
            if size == 0:
                return f"{path}: empty file"
            if size <= _FULL_CHECK_BYTES:
                with path.open("rb") as handle:
                    pickle.load(handle)
        except Exception as error:  # anything unpickling can raise on a damaged file
            return f"{path}: {type(error).__name__}: {error}"
    return None


def latest_checkpoint(run_dir: str | Path) -> tuple[Path, dict[str, Any]] | None:
    """
    The newest checkpoint of a run that loads, and its ``state.json`` (None if there is none). A damaged one
    (:func:`checkpoint_problem`) is reported with its path and set aside (renamed ``corrupt-step_<N>-<time>``,
    kept for inspection), and the next older one is tried.
    """
    for folder in sorted((Path(run_dir) / CHECKPOINT_DIR).glob("step_*"), key=_checkpoint_step, reverse=True):
        problem = checkpoint_problem(folder)
        if problem is None:
            return folder, json.loads((folder / CHECKPOINT_STATE).read_text())
        aside = folder.with_name(f"corrupt-{folder.name}-{time.strftime('%Y%m%d-%H%M%S')}-{uuid.uuid4().hex[:6]}")
        os.replace(folder, aside)
        print(f"Checkpoint {folder} does not load ({problem}); set aside as {aside}")
    return None
