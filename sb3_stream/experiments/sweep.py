"""
Multi-seed sweeps of zoo configs on Ray.

``python -m sb3_stream.experiments.sweep --grid grid.yml --results DIR [--address ray://HOST:10001]
[--num-cpus N] [--max-concurrent N] [--retry-failed] [--dry-run]``

A grid is (algorithm config × environment × seed); every run is an independent Ray task with one CPU
(local Ray with one task per core by default; ``--address`` joins a cluster whose workers must see
``DIR``, e.g. a shared file system). Each run builds its env and model with the zoo integration
(:class:`~sb3_stream.zoo.manager.StreamExperimentManager`: the same YAML entries, wrappers and
normalization as ``python -m sb3_stream.zoo train``), trains with one torch / BLAS thread and writes to
``DIR/<config>/<env>/seed_<s>/``:

- ``episodes.csv`` (``timesteps,r,l,t`` per episode, exact global step counts — the plots read it),
  ``0.monitor.csv`` (SB3 ``Monitor``), ``tb/`` (TensorBoard events), ``stdout.log``;
- ``checkpoints/step_<N>/`` every ``checkpoint_freq`` steps (model with optimizer state — the stream
  algorithms' eligibility traces —, normalization statistics, replay buffer), replaced atomically;
- ``model.zip`` (+ ``vecnormalize.pkl``) and the marker ``DONE`` (JSON) when the run finished;
- ``error.txt`` with the traceback when it failed or diverged; ``spec.json``, ``config.yml``.

Re-running the same command skips finished runs (``DONE``: completed *or* diverged — a divergence is
a result), resumes interrupted ones from their last checkpoint (``learn(reset_num_timesteps=False)``
with the normalizer, traces and counters restored; the episode logs are cut back to the checkpoint;
the episode that was running when the checkpoint was taken restarts) and, with ``--retry-failed``,
re-runs failed ones. A failing run is reported with its error and does not stop the others.

Grid file (YAML)::

    n_timesteps: 50000        # default budget (else each zoo entry's n_timesteps)
    seeds: [0, 1, 2]          # or n_seeds: 3
    envs: [Hopper-v4]
    checkpoint_freq: 10000    # steps between checkpoints (0: none)
    eval_freq: -1             # zoo EvalCallback every N steps (-1: none; curves use training episodes)
    configs:
      stream_ac: {}           # name = zoo algo name, its zoo_configs/<algo>.yml entry
      stream_ac-no_layernorm:
        algo: stream_ac
        hyperparams: {layer_norm: false}   # like -params: merged over the YAML entry
      ppo1: {envs: [Hopper-v4, Walker2d-v4], n_timesteps: 20000}

Top-level keys starting with ``_`` are ignored (a place for YAML anchors, e.g. ``_mujoco: &mujoco [...]``).
Per config: ``algo``, ``envs``, ``seeds`` / ``n_seeds``, ``n_timesteps``, ``hyperparams``,
``env_kwargs``, ``conf_file`` (relative to the grid file), ``checkpoint_freq``, ``eval_freq``,
``eval_episodes``, ``save_replay_buffer``, ``log_freq``, ``device``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import fnmatch
import json
import os
import shutil
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import yaml

from sb3_stream.common.utils import atomic_write, atomic_write_text

DONE_FILE = "DONE"
ERROR_FILE = "error.txt"
SPEC_FILE = "spec.json"
STDOUT_FILE = "stdout.log"
LOCK_FILE = ".lock"
MODEL_FILE = "model.zip"
VECNORMALIZE_FILE = "vecnormalize.pkl"

#: environment variables set in every worker: one thread per run (single samples gain nothing from more)
THREAD_ENV = {
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "NUMBA_NUM_THREADS": "1",
}

DEFAULT_CHECKPOINT_FREQ = 100_000
_RUN_KEYS = {
    "algo",
    "envs",
    "seeds",
    "n_seeds",
    "n_timesteps",
    "hyperparams",
    "env_kwargs",
    "conf_file",
    "checkpoint_freq",
    "eval_freq",
    "eval_episodes",
    "save_replay_buffer",
    "log_freq",
    "device",
}
_GRID_KEYS = (_RUN_KEYS - {"algo", "hyperparams", "conf_file"}) | {"configs"}


def env_slug(env_id: str) -> str:
    """Folder name of an environment id (``/`` → ``-``, like rl_zoo3's ``EnvironmentName``)."""
    return env_id.replace("/", "-")


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """
    One run of a sweep.

    :param config: name of the algorithm config (the results sub-folder, the plots' label)
    :param algo: zoo algorithm name (``rl_zoo3.utils.ALGOS`` key)
    :param env_id: gymnasium id
    :param seed: random seed
    :param n_timesteps: environment steps (``-1``: the zoo entry's ``n_timesteps``)
    :param hyperparams: overrides merged over the zoo entry (like ``-params``)
    :param env_kwargs: ``--env-kwargs`` of the zoo (None: the entry's own)
    :param conf_file: zoo config file (None: ``zoo_configs/<algo>.yml``)
    :param checkpoint_freq: steps between checkpoints (0: none)
    :param eval_freq: steps between zoo evaluations (``-1``: none)
    :param eval_episodes: episodes per evaluation
    :param save_replay_buffer: checkpoint the replay buffer of off-policy algorithms
    :param log_freq: steps between two TensorBoard dumps
    :param device: torch device
    :param order: position of the config in the grid (plot order; not part of the run's identity)
    """

    config: str
    algo: str
    env_id: str
    seed: int
    n_timesteps: int = -1
    hyperparams: dict[str, Any] = dataclasses.field(default_factory=dict)
    env_kwargs: dict[str, Any] | None = None
    conf_file: str | None = None
    checkpoint_freq: int = DEFAULT_CHECKPOINT_FREQ
    eval_freq: int = -1
    eval_episodes: int = 5
    save_replay_buffer: bool = True
    log_freq: int = 1000
    device: str = "cpu"
    order: int = 0

    @property
    def key(self) -> str:
        """``<config>/<env>/seed_<s>``: the run's path below the results folder."""
        return f"{self.config}/{env_slug(self.env_id)}/seed_{self.seed}"

    def run_dir(self, results: str | Path) -> Path:
        """The run's folder."""
        return Path(results) / self.key

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RunSpec:
        return cls(**data)

    def identity(self) -> dict[str, Any]:
        """What must match for a run folder to be resumed or skipped (everything but ``order``)."""
        data = self.to_dict()
        data.pop("order")
        return json.loads(json.dumps(data))


def _seeds(entry: dict[str, Any], default: list[int]) -> list[int]:
    if "seeds" in entry and "n_seeds" in entry:
        raise ValueError("give either seeds or n_seeds, not both")
    if "n_seeds" in entry:
        return list(range(int(entry["n_seeds"])))
    if "seeds" in entry:
        seeds = entry["seeds"]
        return [int(s) for s in (seeds if isinstance(seeds, list) else [seeds])]
    return default


def _check_algo(config: str, algo: str) -> None:
    """Fail before anything runs when a config names an algorithm the zoo does not know (or has no YAML for)."""
    from sb3_stream.common.checks import suggest_keyword
    from sb3_stream.zoo import install

    install()
    from rl_zoo3.utils import ALGOS

    if algo not in ALGOS:
        hint = suggest_keyword(algo, ALGOS)
        did_you_mean = f"did you mean {hint!r}? " if hint else ""
        raise ValueError(
            f"config {config!r}: unknown algo {algo!r} ({did_you_mean}known: {', '.join(sorted(ALGOS))}); set "
            "'algo:' to one of them when the config name is not an algorithm name"
        )


def expand_grid(grid: dict[str, Any], base_dir: str | Path = ".") -> list[RunSpec]:
    """
    The runs of a grid (see the module docstring for the format).

    :param grid: the parsed grid
    :param base_dir: folder that relative ``conf_file`` paths are relative to
    :return: runs in grid order (configs × envs × seeds)
    """
    if not isinstance(grid, dict) or "configs" not in grid:
        raise ValueError("a grid needs a 'configs' mapping (name → settings)")
    unknown = {key for key in grid if not str(key).startswith("_")} - _GRID_KEYS
    if unknown:
        raise ValueError(f"unknown grid keys {sorted(unknown)}; expected a subset of {sorted(_GRID_KEYS)}")
    configs = grid["configs"]
    if isinstance(configs, list):  # [name, {name: ..., algo: ...}, ...]
        as_mapping: dict[str, Any] = {}
        for item in configs:
            if isinstance(item, dict):
                as_mapping[item["name"]] = {k: v for k, v in item.items() if k != "name"}
            else:
                as_mapping[str(item)] = {}
        configs = as_mapping
    default_seeds = _seeds(grid, [0])
    runs: list[RunSpec] = []
    for order, (name, entry) in enumerate(configs.items()):
        entry = dict(entry or {})
        unknown = set(entry) - _RUN_KEYS
        if unknown:
            raise ValueError(
                f"config {name!r}: unknown keys {sorted(unknown)}; expected a subset of {sorted(_RUN_KEYS)}"
            )
        if "/" in str(name) or not str(name).strip():
            raise ValueError(f"invalid config name {name!r}: it names a folder (no '/')")

        def pick(key: str, default: Any, entry: dict[str, Any] = entry) -> Any:
            return entry.get(key, grid.get(key, default))

        envs = pick("envs", None)
        if not envs:
            raise ValueError(f"config {name!r} has no envs (set 'envs' in the grid or the config)")
        envs = envs if isinstance(envs, list) else [envs]
        n_timesteps = int(float(pick("n_timesteps", -1)))
        default_freq = (
            DEFAULT_CHECKPOINT_FREQ if n_timesteps <= 0 else min(DEFAULT_CHECKPOINT_FREQ, max(n_timesteps // 10, 1))
        )
        conf_file = entry.get("conf_file")
        if conf_file is not None:
            conf_file = str((Path(base_dir) / conf_file).resolve())
            if not Path(conf_file).is_file():
                raise ValueError(f"config {name!r}: conf_file {conf_file} does not exist")
        for env_id in envs:
            for seed in _seeds(entry, default_seeds):
                runs.append(
                    RunSpec(
                        config=str(name),
                        algo=str(entry.get("algo", name)),
                        env_id=str(env_id),
                        seed=seed,
                        n_timesteps=n_timesteps,
                        hyperparams=dict(entry.get("hyperparams") or {}),
                        env_kwargs=pick("env_kwargs", None),
                        conf_file=conf_file,
                        checkpoint_freq=int(float(pick("checkpoint_freq", default_freq))),
                        eval_freq=int(float(pick("eval_freq", -1))),
                        eval_episodes=int(pick("eval_episodes", 5)),
                        save_replay_buffer=bool(pick("save_replay_buffer", True)),
                        log_freq=int(float(pick("log_freq", 1000))),
                        device=str(pick("device", "cpu")),
                        order=order,
                    )
                )
    keys = [run.key for run in runs]
    duplicates = sorted({k for k in keys if keys.count(k) > 1})
    if duplicates:
        raise ValueError(f"the grid lists some runs twice: {duplicates}")
    return runs


def load_grid(path: str | Path) -> list[RunSpec]:
    """Read a grid YAML file and expand it (:func:`expand_grid`)."""
    path = Path(path)
    with path.open() as handle:
        grid = yaml.safe_load(handle)
    return expand_grid(grid, base_dir=path.parent)


# ---------------------------------------------------------------------------------------------- run status
def run_status(run_dir: str | Path) -> str:
    """
    ``"done"`` / ``"diverged"`` (``DONE`` marker), ``"failed"`` (``error.txt`` without marker),
    ``"interrupted"`` (started, not finished) or ``"new"``.
    """
    run_dir = Path(run_dir)
    done = run_dir / DONE_FILE
    if done.is_file():
        try:
            return str(json.loads(done.read_text()).get("status", "done"))
        except json.JSONDecodeError:
            return "done"
    if (run_dir / ERROR_FILE).is_file():
        return "failed"
    if (run_dir / SPEC_FILE).is_file():
        return "interrupted"
    return "new"


def is_divergence(error: BaseException) -> bool:
    """
    Whether an exception means the learner diverged: a stream algorithm's ``DivergenceError``
    (also raised by the sweep's parameter check for every algorithm), or the ``ValueError`` torch
    raises when a distribution gets NaN parameters (PPO / SAC).
    """
    from sb3_stream.common.utils import DivergenceError

    if isinstance(error, DivergenceError):
        return True
    message = str(error).lower()
    return isinstance(error, ValueError) and ("invalid values" in message or "nan" in message.split())


class SpecMismatchError(RuntimeError):
    """A run folder holds a run with different settings."""


# ---------------------------------------------------------------------------------------------- one run
def _configure_worker() -> None:
    for name, value in THREAD_ENV.items():
        os.environ[name] = value
    import torch

    torch.set_num_threads(1)
    torch.set_flush_denormal(True)


def _make_callbacks(run_dir: Path, spec: RunSpec, recorder: Any) -> list[Any]:
    from stable_baselines3.common.callbacks import BaseCallback, LogEveryNTimesteps

    from sb3_stream.common.utils import check_finite_parameters
    from sb3_stream.experiments.callbacks import RunCheckpoint

    class FiniteParameters(BaseCallback):
        """Raise ``DivergenceError`` when the policy holds NaN / Inf (every algorithm, every ``freq`` steps)."""

        def __init__(self, freq: int) -> None:
            super().__init__()
            self.freq = max(freq, 1)

        def _on_step(self) -> bool:
            if self.n_calls % self.freq == 0:
                check_finite_parameters(self.model.policy)
            return True

    callbacks: list[Any] = [
        recorder,
        FiniteParameters(spec.log_freq),
        LogEveryNTimesteps(n_steps=max(spec.log_freq, 1)),
    ]
    if spec.checkpoint_freq > 0:
        callbacks.append(RunCheckpoint(run_dir, spec.checkpoint_freq, recorder, spec.save_replay_buffer))
    return callbacks


def _train(spec: RunSpec, run_dir: Path, command: str) -> dict[str, Any]:
    """Build (or resume) and train one run; returns what the ``DONE`` marker records."""
    from sb3_stream.common.utils import check_finite_parameters
    from sb3_stream.experiments.callbacks import (
        EPISODES_FILE,
        EpisodeRecorder,
        continue_episode_stream,
        latest_checkpoint,
        truncate_rows,
    )
    from sb3_stream.zoo import ensure_env_registered, install
    from sb3_stream.zoo.manager import make_manager

    install()
    ensure_env_registered(spec.env_id)
    checkpoint = latest_checkpoint(run_dir)
    episodes = run_dir / EPISODES_FILE
    time_offset = 0.0
    if checkpoint is None:
        for stale in (episodes, run_dir / MODEL_FILE, run_dir / VECNORMALIZE_FILE):
            stale.unlink(missing_ok=True)
        shutil.rmtree(run_dir / "tb", ignore_errors=True)
    else:
        folder, state = checkpoint
        truncate_rows(episodes, int(state["episodes"]), n_header=1)
        monitors = sorted(run_dir.glob("*.monitor.csv"))
        if len(monitors) == 1:
            truncate_rows(monitors[0], int(state["episodes"]), n_header=2)
        time_offset = float(state.get("elapsed", 0.0))
        print(f"Resuming {spec.key} from {folder} ({state['timesteps']} steps)")

    manager = make_manager(
        spec.algo,
        spec.env_id,
        str(run_dir / ".zoo"),
        hyperparams=dict(spec.hyperparams) or None,
        conf_file=spec.conf_file,
        n_timesteps=spec.n_timesteps,
        seed=spec.seed,
        env_kwargs=spec.env_kwargs,
        trained_agent=str(checkpoint[0] / "model.zip") if checkpoint else "",
        eval_freq=spec.eval_freq,
        n_eval_episodes=spec.eval_episodes,
        device=spec.device,
    )
    manager.args.sweep_command = command
    manager.save_path = str(run_dir)
    manager.params_path = str(run_dir)
    manager.tensorboard_log = str(run_dir / "tb")
    if checkpoint is not None:
        manager.vecnormalize_path = str(checkpoint[0] / VECNORMALIZE_FILE)
        manager.replay_buffer_path = str(checkpoint[0] / "replay_buffer.pkl")
        manager.resume_monitor = True

    results = manager.setup_experiment()
    assert results is not None
    model, _ = results
    if checkpoint is not None:
        continue_episode_stream(model, *checkpoint)
    atomic_write_text(run_dir / "command.txt", command)
    recorder = EpisodeRecorder(episodes, time_offset=time_offset)
    callbacks = [*manager.callbacks, *_make_callbacks(run_dir, spec, recorder)]
    total = int(manager.n_timesteps)
    remaining = total - int(model.num_timesteps) if checkpoint is not None else total
    try:
        if remaining > 0:
            model.learn(
                remaining,
                callback=callbacks,
                log_interval=None,  # type: ignore[arg-type]  # dumps come from LogEveryNTimesteps
                reset_num_timesteps=checkpoint is None,
            )
        check_finite_parameters(model.policy)
        atomic_write(run_dir / MODEL_FILE, model.save)  # (the SB3 baselines' save is not atomic by itself)
        vec_normalize = model.get_vec_normalize_env()
        if vec_normalize is not None:
            atomic_write(run_dir / VECNORMALIZE_FILE, lambda tmp: vec_normalize.save(str(tmp)))
    finally:
        with contextlib.suppress(Exception):
            if model.env is not None:
                model.env.close()
    return {"timesteps": int(model.num_timesteps), "episodes": recorder.n_rows, "elapsed": round(recorder.elapsed, 3)}


def execute_run(spec_data: dict[str, Any], results: str, command: str = "") -> dict[str, Any]:
    """
    Run one sweep run to its end (the body of a Ray task; also callable directly). Never raises for
    errors of the run itself: they are written to ``error.txt`` and returned. The run's folder is locked
    (``.lock``, an OS file lock) while it runs: a second sweep on the same results folder, on this machine or
    another one sharing the folder, gets the status ``"busy"`` instead of running it twice.

    :param spec_data: :meth:`RunSpec.to_dict`
    :param results: the results folder
    :param command: the sweep command line (saved as ``command.txt``)
    :return: ``{"key", "status" ("done" / "diverged" / "failed" / "busy" / "skipped"), "error", ...}``
    """
    from filelock import FileLock, Timeout

    _configure_worker()
    spec = RunSpec.from_dict(spec_data)
    run_dir = spec.run_dir(results)
    run_dir.mkdir(parents=True, exist_ok=True)
    # one process per run, across sweeps and machines: an OS lock, released when its process dies
    lock = FileLock(str(run_dir / LOCK_FILE))
    try:
        lock.acquire(timeout=0)
    except Timeout:
        return {"key": spec.key, "status": "busy", "error": f"running in another sweep (it holds {lock.lock_file})"}
    try:
        status = run_status(run_dir)
        if status in ("done", "diverged"):  # finished by another sweep while this one waited
            return {"key": spec.key, "status": "skipped", "error": None}
        return _execute_locked(spec, run_dir, command)
    finally:
        lock.release()


def _execute_locked(spec: RunSpec, run_dir: Path, command: str) -> dict[str, Any]:
    """:func:`execute_run` once its lock is held."""
    outcome: dict[str, Any] = {"key": spec.key, "status": "failed", "error": None}
    start = time.time()
    with (run_dir / STDOUT_FILE).open("a") as log, contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
        try:
            spec_file = run_dir / SPEC_FILE
            if spec_file.is_file():
                previous = json.loads(spec_file.read_text())
                previous.pop("order", None)
                if previous != spec.identity():
                    raise SpecMismatchError(
                        f"{run_dir} holds a run with other settings (see {SPEC_FILE}); "
                        "remove the folder or use another --results folder"
                    )
            (run_dir / ERROR_FILE).unlink(missing_ok=True)
            atomic_write_text(spec_file, json.dumps(spec.to_dict(), indent=2))
            info = _train(spec, run_dir, command)
            outcome.update(status="done", **info)
        except Exception as error:
            trace = traceback.format_exc()
            print(trace)
            atomic_write_text(run_dir / ERROR_FILE, trace)
            diverged = is_divergence(error)
            outcome.update(status="diverged" if diverged else "failed", error=f"{type(error).__name__}: {error}")
        if outcome["status"] != "failed":
            outcome["wall_time"] = round(time.time() - start, 3)
            atomic_write_text(run_dir / DONE_FILE, json.dumps(outcome, indent=2))
    return outcome


# ---------------------------------------------------------------------------------------------- the sweep
@dataclasses.dataclass
class SweepSummary:
    """Outcome of :func:`run_sweep`: run keys by status."""

    done: list[str] = dataclasses.field(default_factory=list)
    diverged: list[str] = dataclasses.field(default_factory=list)
    failed: dict[str, str] = dataclasses.field(default_factory=dict)
    skipped: list[str] = dataclasses.field(default_factory=list)
    #: runs another sweep was running (their lock was held): not run here
    busy: list[str] = dataclasses.field(default_factory=list)

    @property
    def ok(self) -> bool:
        """No run failed (diverged runs are results, not failures)."""
        return not self.failed


def spec_differences(run: RunSpec, run_dir: Path) -> list[str] | None:
    """
    The settings in which the run stored in ``run_dir`` (its ``spec.json``) differs from ``run``: ``None`` when
    the folder holds no run, ``[]`` when it is the same run, ``["spec.json (unreadable)"]`` when the file is
    damaged.
    """
    spec_file = run_dir / SPEC_FILE
    if not spec_file.is_file():
        return None
    try:
        stored = json.loads(spec_file.read_text())
        stored.pop("order", None)
    except (OSError, ValueError):
        return [f"{SPEC_FILE} (unreadable)"]
    wanted = run.identity()
    return sorted(key for key in set(stored) | set(wanted) if stored.get(key) != wanted.get(key))


def _set_aside(run_dir: Path, what: str) -> Path:
    """Rename ``run_dir`` to ``<run_dir>.<what>-<time>`` (kept, never deleted) and return the new path."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    target, n = run_dir.with_name(f"{run_dir.name}.{what}-{stamp}"), 1
    while target.exists():
        target, n = run_dir.with_name(f"{run_dir.name}.{what}-{stamp}-{n}"), n + 1
    os.replace(run_dir, target)
    return target


def _plan(
    runs: Sequence[RunSpec], results: Path, retry_failed: bool, rerun_changed: bool = False
) -> tuple[list[RunSpec], dict[str, str]]:
    """
    The runs to start and the ones to skip (with their status). Every run folder that exists is compared with
    its run's settings first (finished runs too): changed runs raise :class:`SpecMismatchError`, or with
    ``rerun_changed`` have their folder set aside (renamed, kept) and run again.
    """
    changed = {}
    for run in runs:
        differences = spec_differences(run, run.run_dir(results))
        if differences:
            changed[run.key] = differences
    if changed and not rerun_changed:
        listing = "\n".join(f"  {key}: {', '.join(keys)}" for key, keys in sorted(changed.items()))
        raise SpecMismatchError(
            f"{len(changed)} run folder(s) in {results} hold runs with other settings than the grid's (the keys "
            f"that differ):\n{listing}\nUse another --results folder, or --rerun-changed to set those folders "
            "aside (renamed <folder>.stale-<time>, nothing is deleted) and run them again."
        )
    for key in changed:
        _set_aside(results / key, "stale")
    todo, skipped = [], {}
    for run in runs:
        status = run_status(run.run_dir(results))
        if status in ("done", "diverged") or (status == "failed" and not retry_failed):
            skipped[run.key] = status
        else:
            todo.append(run)
    return todo, skipped


def _format_elapsed(seconds: float) -> str:
    seconds = int(seconds)
    return f"{seconds // 3600}:{seconds % 3600 // 60:02d}:{seconds % 60:02d}"


def run_sweep(
    runs: Sequence[RunSpec],
    results: str | Path,
    address: str | None = None,
    num_cpus: int | None = None,
    max_concurrent: int | None = None,
    retry_failed: bool = False,
    command: str = "",
    log: Callable[[str], None] | None = None,
    poll_seconds: float = 10.0,
    rerun_changed: bool = False,
) -> SweepSummary:
    """
    Run the runs that are not finished yet as Ray tasks (one CPU each) and wait for all of them.

    Uses this process's Ray session if there is one (and leaves it running); otherwise starts a private
    local instance (``num_cpus`` CPUs, default all; it never joins another Ray cluster running on the
    machine) or connects to ``address``, and shuts it down at the end. Every config's algorithm is checked
    before Ray starts.

    :param runs: the runs (:func:`load_grid`)
    :param results: the results folder
    :param address: Ray address (``ray://host:10001``, ``auto``); None: local
    :param num_cpus: CPUs of a local Ray (one run per CPU)
    :param max_concurrent: at most this many runs at once (default: the cluster's CPUs)
    :param retry_failed: re-run failed runs (finished and diverged runs are always skipped)
    :param command: the sweep command line (saved in every run folder)
    :param log: where progress lines go (default: print to stdout)
    :param poll_seconds: seconds between progress lines while nothing changes
    :param rerun_changed: run folders whose settings differ from the grid's are set aside and run again
        (default: :class:`SpecMismatchError` naming them and the keys that differ)
    :return: the summary (skipped runs are listed with their earlier status counted)
    """
    emit = log or (lambda line: print(line, flush=True))
    for config, algo in sorted({(run.config, run.algo) for run in runs}):
        _check_algo(config, algo)  # here, not inside a Ray worker
    results = Path(results)
    results.mkdir(parents=True, exist_ok=True)
    todo, skipped = _plan(runs, results, retry_failed, rerun_changed)
    summary = SweepSummary(skipped=list(skipped))
    for key, status in skipped.items():
        if status == "failed":
            summary.failed[key] = "failed in an earlier sweep (see error.txt; --retry-failed re-runs it)"
    total = len(runs)
    if not todo:
        emit(f"[sweep] nothing to do: {total} runs ({len(skipped)} finished or failed earlier)")
        return summary

    import ray

    started = False
    if not ray.is_initialized():
        init_kwargs: dict[str, Any] = {
            "include_dashboard": False,
            "log_to_driver": False,
            "runtime_env": {"env_vars": dict(THREAD_ENV)},
        }
        if address is None:
            # a private local instance, never a cluster that happens to run on this machine (RAY_ADDRESS, ...)
            init_kwargs["address"] = "local"
            init_kwargs["num_cpus"] = num_cpus
        else:
            init_kwargs["address"] = address
        ray.init(**init_kwargs)
        started = True
    in_flight: dict[Any, RunSpec] = {}
    try:
        capacity = max_concurrent or max(int(ray.cluster_resources().get("CPU", 1)), 1)
        remote = ray.remote(num_cpus=1, max_retries=0)(execute_run)
        queue = list(todo)
        t0 = time.time()
        counts = {"done": 0, "diverged": 0, "failed": 0, "busy": 0, "skipped": 0}

        def progress() -> None:
            finished = sum(counts.values())
            emit(
                f"[sweep {_format_elapsed(time.time() - t0)}] {finished}/{len(todo)} finished "
                f"(done {counts['done']}, diverged {counts['diverged']}, failed {counts['failed']}, "
                f"busy {counts['busy']}) | "
                f"running {len(in_flight)} | queued {len(queue)} | skipped {len(skipped)} of {total}"
            )

        while queue or in_flight:
            while queue and len(in_flight) < capacity:
                run = queue.pop(0)
                in_flight[remote.remote(run.to_dict(), str(results), command)] = run
            progress()
            ready, _ = ray.wait(list(in_flight), num_returns=1, timeout=poll_seconds)
            for ref in ready:
                run = in_flight.pop(ref)
                try:
                    outcome = ray.get(ref)
                except Exception as error:  # the worker died (e.g. out of memory)
                    message = f"{type(error).__name__}: {error}"
                    run_dir = run.run_dir(results)
                    run_dir.mkdir(parents=True, exist_ok=True)
                    atomic_write_text(run_dir / ERROR_FILE, message)
                    outcome = {"key": run.key, "status": "failed", "error": message}
                status = outcome["status"]
                counts[status] += 1
                if status == "done":
                    summary.done.append(run.key)
                elif status == "diverged":
                    summary.diverged.append(run.key)
                    emit(f"[sweep] DIVERGED {run.key}: {outcome['error']}")
                elif status == "busy":
                    summary.busy.append(run.key)
                    emit(f"[sweep] BUSY {run.key}: {outcome['error']}; not run here")
                elif status == "skipped":
                    summary.skipped.append(run.key)
                else:
                    summary.failed[run.key] = str(outcome["error"])
                    first_line = str(outcome["error"]).splitlines()[0] if outcome["error"] else "?"
                    emit(f"[sweep] FAILED {run.key}: {first_line} (see {run.run_dir(results) / ERROR_FILE})")
        progress()
    except KeyboardInterrupt:
        emit("[sweep] interrupted: the unfinished runs resume from their last checkpoint on the next sweep")
        for ref in list(in_flight):
            with contextlib.suppress(Exception):
                ray.cancel(ref, force=True)
        raise
    finally:
        if started:
            ray.shutdown()
    return summary


def main(argv: Sequence[str] | None = None) -> int:
    """Command line of the sweep runner (see the module docstring)."""
    parser = argparse.ArgumentParser(
        prog="python -m sb3_stream.experiments.sweep", description="Multi-seed sweeps of zoo configs on Ray"
    )
    parser.add_argument("--grid", required=True, help="grid YAML file (configs × envs × seeds)")
    parser.add_argument("--results", required=True, help="results folder (DIR/<config>/<env>/seed_<s>/)")
    parser.add_argument("--address", default=None, help="Ray cluster address (default: a local Ray)")
    parser.add_argument("--num-cpus", type=int, default=None, help="CPUs of the local Ray (default: all)")
    parser.add_argument("--max-concurrent", type=int, default=None, help="at most this many runs at once")
    parser.add_argument("--retry-failed", action="store_true", help="re-run runs that failed in an earlier sweep")
    parser.add_argument(
        "--rerun-changed",
        action="store_true",
        help="set aside (rename) run folders whose settings differ from the grid's and run them again",
    )
    parser.add_argument("--only", nargs="+", default=None, help="glob(s) on <config>/<env>/seed_<s> to run")
    parser.add_argument("--dry-run", action="store_true", help="list the runs and their status, run nothing")
    parser.add_argument("--poll", type=float, default=10.0, help="seconds between progress lines")
    args = parser.parse_args(argv)

    runs = load_grid(args.grid)
    if args.only:
        runs = [run for run in runs if any(fnmatch.fnmatch(run.key, pattern) for pattern in args.only)]
    if args.dry_run:
        for run in runs:
            run_dir = run.run_dir(args.results)
            status = "changed" if spec_differences(run, run_dir) else run_status(run_dir)
            print(f"{status:12s} {run.key}  (algo {run.algo}, {run.n_timesteps} steps)")
        return 0
    command = " ".join([Path(sys.executable).name, "-m", "sb3_stream.experiments.sweep", *(argv or sys.argv[1:])])
    try:
        summary = run_sweep(
            runs,
            args.results,
            address=args.address,
            num_cpus=args.num_cpus,
            max_concurrent=args.max_concurrent,
            retry_failed=args.retry_failed,
            command=command,
            poll_seconds=args.poll,
            rerun_changed=args.rerun_changed,
        )
    except (SpecMismatchError, ValueError) as problem:  # changed runs, a grid naming an unknown algorithm
        print(f"[sweep] {problem}", file=sys.stderr)
        return 2
    print(
        f"[sweep] finished: {len(summary.done)} done, {len(summary.diverged)} diverged, "
        f"{len(summary.failed)} failed, {len(summary.skipped)} skipped (already finished or failed), "
        f"{len(summary.busy)} busy (running in another sweep)"
    )
    for key, error in summary.failed.items():
        print(f"  failed {key}: {error.splitlines()[0] if error else '?'}")
    return 0 if summary.ok else 1


if __name__ == "__main__":
    sys.exit(main())
