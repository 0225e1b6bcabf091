"""Callbacks of the sweep runner: an exact per-episode log and atomic, resumable checkpoints."""

from __future__ import annotations

import json
import os
import shutil
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from sb3_stream.common.utils import atomic_write_text
from sb3_stream.common.vec_env import StreamVecEnv, rng_state, set_rng_state, to_list

EPISODES_FILE = "episodes.csv"
EPISODES_HEADER = "timesteps,r,l,t\n"
CHECKPOINT_DIR = "checkpoints"
CHECKPOINT_STATE = "state.json"
#: the first observation of the episode under way at an exact checkpoint
LAST_OBS_FILE = "last_obs.npy"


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
        steps = self.model.num_timesteps
        if steps >= self._next:
            env_rng = self._episode_start_rng()
            # a stream algorithm's checkpoint waits for an episode end (at most one more period), where the
            # next episode's reset can be redone exactly: the resumed run then continues the same episode stream
            if env_rng is not None or not self._can_wait() or steps >= self._next + self.save_freq:
                self.save(env_rng)
                self._next = (steps // self.save_freq + 1) * self.save_freq
        return True

    def _stream_vec_env(self) -> StreamVecEnv | None:
        from sb3_stream.common.base import StreamAlgorithm

        if not isinstance(self.model, StreamAlgorithm):
            return None
        env = self.model.get_env()
        base = env.unwrapped if env is not None else None
        return base if isinstance(base, StreamVecEnv) and base.num_envs == 1 else None

    def _can_wait(self) -> bool:
        base = self._stream_vec_env()
        return base is not None and rng_state(base.envs[0]) is not None

    def _episode_start_rng(self) -> dict[str, Any] | None:
        """The env generator's state before the reset that this step's episode end just made, else ``None``."""
        dones = self.locals.get("dones")
        if dones is None or not bool(dones[0]):
            return None
        base = self._stream_vec_env()
        return None if base is None else base.pre_reset_rng[0]

    def save(self, env_rng: dict[str, Any] | None = None) -> Path:
        """
        Write a checkpoint of the current state and delete the older ones. With ``env_rng`` (at an episode end
        of a stream algorithm) it also holds the env generator's state before the reset that started the
        current episode and that episode's first observation (``last_obs.npy``).
        """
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
        state: dict[str, Any] = {"timesteps": steps, "episodes": self.recorder.n_rows, "elapsed": self.recorder.elapsed}
        if env_rng is not None:
            state["env_rng"] = env_rng
            np.save(tmp / LAST_OBS_FILE, np.asarray(self.model._last_obs))
        (tmp / CHECKPOINT_STATE).write_text(json.dumps(state, default=to_list))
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


def continue_episode_stream(model: Any, folder: Path, state: dict[str, Any]) -> bool:
    """
    After loading the checkpoint in ``folder`` into ``model`` (with a fresh env): redo the reset that started
    the checkpoint's current episode (the env generator put back in its state before that reset) and, if the
    env gives the same first observation, continue from it exactly as the uninterrupted run did (observation,
    normalized input, reward trace). Returns whether it did; if not (the env's randomness is not only its
    ``np_random``, or no state was saved), the run goes on with a new episode and the log says so.
    """
    base = getattr(model.get_env(), "unwrapped", None)
    saved_obs = folder / LAST_OBS_FILE
    if "env_rng" not in state or not saved_obs.is_file():
        print("Resume: this checkpoint holds no episode-start state: the run continues with a new episode")
        return False
    if not isinstance(base, StreamVecEnv) or base.num_envs != 1:
        print("Resume: the env is not a single StreamVecEnv: the run continues with a new episode")
        return False
    scaler = getattr(model, "reward_scaler", None)
    returns = None if scaler is None else scaler.returns.copy()  # (the env reset below zeroes the trace)
    set_rng_state(base.envs[0], state["env_rng"])
    base._seeds = [None] * base.num_envs  # (a pending seed would re-seed the generator at this reset)
    obs = model.get_env().reset()
    expected = np.load(saved_obs)
    if obs.shape != expected.shape or not np.array_equal(obs, expected):
        print(
            "Resume: the env's reset could not be redone exactly (its randomness is not only its np_random): "
            "the run continues with a new episode, and differs from an uninterrupted one from here on"
        )
        model._last_obs = None
        return False
    model._last_obs = obs
    model._last_episode_starts = np.ones((1,), dtype=bool)
    if scaler is not None and returns is not None:
        scaler.returns[:] = returns
    print(f"Resume: the episode stream continues exactly from step {state['timesteps']}")
    return True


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
