"""
``StreamExperimentManager``: rl_zoo3's ``ExperimentManager`` with the stream-x algorithms' data
scaling and the repository's configs.

What differs from rl_zoo3 (everything else — callbacks, evaluation, checkpoints, ``-i``, Optuna,
saving — is the zoo's own code):

- **configs**: without ``--conf-file`` the hyperparameters come from ``zoo_configs/<algo>.yml``
  (:func:`sb3_stream.zoo.registry.default_config_file`), falling back to rl_zoo3's ``hyperparams/``
  for names the repository has no file for;
- **normalization** (stream-x algorithms only): no ``VecNormalize``. The observation statistics are part
  of the policy and the reward scaling statistics part of the model, so both travel in the model zip
  (``enjoy``, ``-i`` and an export work from it; there is no ``vecnormalize.pkl``). A ``normalize`` entry
  (YAML or ``-params``) sets the algorithm's switches: ``true`` / ``false`` → ``normalize_observations``
  and ``scale_rewards``; ``"dict(norm_obs=..., norm_reward=...)"`` → each. The time feature is a
  :class:`~sb3_stream.common.normalize.VecTimeFeature` on the training and evaluation envs when the
  ``time_feature`` switch resolves on; ``config.yml`` records the switches as used and the time feature
  as a ``vec_env_wrapper``, so ``enjoy`` rebuilds the same observations. The SB3 baselines keep SB3's
  ``VecNormalize``;
- **evaluation env kwargs**: the eval env gets the YAML's ``env_kwargs`` too (rl_zoo3 2.9.2 passes
  them only when ``--env-kwargs`` is given on the command line, which breaks envs that need them,
  e.g. ``frameskip: 1`` for the paper's Atari preprocessing);
- a constant ``learning_rate`` stays a float for the stream algorithms (ObGD's α), and an
  ``optimizer_kwargs`` string is ``eval``-uated like ``policy_kwargs``;
- the stream algorithms learn from one env: ``n_envs > 1`` is rejected with a clear message.
"""

from __future__ import annotations

import inspect
import os
from typing import Any

from rl_zoo3.exp_manager import ExperimentManager
from rl_zoo3.utils import ALGOS
from stable_baselines3.common.utils import ConstantSchedule
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecNormalize

from sb3_stream.common.normalize import VecTimeFeature, find_time_feature, time_limit_of
from sb3_stream.common.vec_env import StreamVecEnv
from sb3_stream.zoo.registry import default_config_file, is_stream_algo, policy_kwargs_namespace

#: keys of a ``normalize: "dict(...)"`` entry for a stream algorithm, and the switch each one sets
STREAM_NORMALIZE_KEYS = {"norm_obs": "normalize_observations", "norm_reward": "scale_rewards"}
#: the time feature wrapper as config.yml records it
TIME_FEATURE_WRAPPER = "sb3_stream.common.normalize.VecTimeFeature"


def algo_default(algo: str, name: str) -> Any:
    """Default value of constructor argument ``name`` of the zoo algorithm ``algo``."""
    parameter = inspect.signature(ALGOS[algo].__init__).parameters.get(name)
    if parameter is None or parameter.default is inspect.Parameter.empty:
        raise KeyError(f"{ALGOS[algo].__name__} has no default for {name!r}")
    return parameter.default


class StreamExperimentManager(ExperimentManager):
    """
    rl_zoo3's experiment manager for the stream-x algorithms and the paper's baselines (see the module
    docstring). Same constructor as ``rl_zoo3.exp_manager.ExperimentManager``.

    Two attributes let other tools (the sweep runner) reuse it outside ``train``:

    - ``vecnormalize_path``: load the normalization statistics from this file (instead of
      ``<dir of -i model>/<env>/vecnormalize.pkl``);
    - ``replay_buffer_path``: load the replay buffer of a continued off-policy model from this file;
    - ``resume_monitor``: append to an existing ``Monitor`` CSV instead of overwriting it.
    """

    def __init__(self, args: Any, algo: str, env_id: str, log_folder: str, *pos: Any, **kwargs: Any) -> None:
        if kwargs.get("config") is None:
            kwargs["config"] = default_config_file(algo)
        super().__init__(args, algo, env_id, log_folder, *pos, **kwargs)
        self.is_stream = is_stream_algo(algo)
        if self.is_stream and self.vec_env_class is DummyVecEnv:
            self.vec_env_class = StreamVecEnv  # the same results, leaner, and it records what exact resumes need
        self.vecnormalize_path: str | None = None
        self.replay_buffer_path: str | None = None
        self.resume_monitor = False
        #: the time limit of the time feature the stream algorithm uses (None: no time feature)
        self.time_feature_limit: int | None = None
        self._algo_hyperparams: dict[str, Any] = {}

    # ------------------------------------------------------------------ hyperparameters
    def _preprocess_hyperparams(self, hyperparams: dict[str, Any]) -> tuple[dict[str, Any], Any, Any, Any]:
        if self.is_stream:
            n_envs = hyperparams.get("n_envs", 1)
            if n_envs != 1:
                raise ValueError(
                    f"{self.algo} learns from a single stream of experience: n_envs must be 1, got {n_envs!r}"
                )
            if isinstance(hyperparams.get("optimizer_kwargs"), str):
                hyperparams["optimizer_kwargs"] = eval(hyperparams["optimizer_kwargs"], policy_kwargs_namespace())
            if "normalize" in hyperparams:  # the model normalizes: the entry only sets its switches
                hyperparams.update(self._normalize_switches(hyperparams.pop("normalize")))
        processed, env_wrapper, callbacks, vec_env_wrapper = super()._preprocess_hyperparams(hyperparams)
        if self._eval_env_kwargs_args is None:
            self.eval_env_kwargs = self.env_kwargs
        if self.is_stream:
            learning_rate = processed.get("learning_rate")
            if isinstance(learning_rate, ConstantSchedule):
                processed["learning_rate"] = float(learning_rate.val)
            self._algo_hyperparams = dict(processed)
        if self.resume_monitor:
            self.monitor_kwargs = {**self.monitor_kwargs, "override_existing": False}
        return processed, env_wrapper, callbacks, vec_env_wrapper

    @staticmethod
    def _normalize_switches(entry: Any) -> dict[str, Any]:
        """The stream algorithm's switches set by a ``normalize`` entry (``true`` / ``false`` / ``"dict(...)"``)."""
        if isinstance(entry, str):
            entry = eval(entry, policy_kwargs_namespace())
        if isinstance(entry, bool):
            return {"normalize_observations": entry, "scale_rewards": entry}
        if isinstance(entry, dict) and set(entry) <= set(STREAM_NORMALIZE_KEYS):
            return {STREAM_NORMALIZE_KEYS[key]: bool(value) for key, value in entry.items()}
        raise ValueError(
            f"Invalid normalize entry {entry!r} for a stream algorithm: expected true, false or a dict with keys "
            f"{sorted(STREAM_NORMALIZE_KEYS)} (or set normalize_observations / scale_rewards / time_feature directly)"
        )

    def _switch(self, name: str) -> Any:
        """The value of the stream algorithm's constructor argument ``name`` (hyperparameters, else default)."""
        hp = self._algo_hyperparams
        return hp[name] if name in hp else algo_default(self.algo, name)

    # ------------------------------------------------------------------ environments
    def _maybe_normalize(self, env: VecEnv, eval_env: bool) -> VecEnv:
        if not self.is_stream:
            if self.vecnormalize_path is not None and os.path.exists(self.vecnormalize_path):
                env = VecNormalize.load(self.vecnormalize_path, env)
                if eval_env:
                    env.training = False
                    env.norm_reward = False
                return env
            return super()._maybe_normalize(env, eval_env)
        # stream algorithms: the policy normalizes, the model scales rewards; only the time feature is a wrapper
        wanted = self._switch("time_feature")
        present = find_time_feature(env)
        if present is not None or wanted is False:
            self.time_feature_limit = present
            return env
        limit = time_limit_of(env)
        one_d = len(env.observation_space.shape or ()) == 1
        if wanted is True or (limit is not None and one_d):
            env = VecTimeFeature(env, limit)  # raises a clear error for time_feature=True without a limit
            self.time_feature_limit = env.max_episode_steps
            if self.verbose > 0 and not eval_env:
                print(f"Time feature t/T − ½ with T = {self.time_feature_limit}")
        return env

    def _load_pretrained_agent(self, hyperparams: dict[str, Any], env: VecEnv) -> Any:
        model = super()._load_pretrained_agent(hyperparams, env)
        if self.replay_buffer_path is not None and os.path.exists(self.replay_buffer_path):
            model.load_replay_buffer(self.replay_buffer_path)  # type: ignore[attr-defined]
        return model

    def _save_config(self, saved_hyperparams: dict[str, Any]) -> None:
        if self.is_stream:
            # what was used: the normalization switches (the statistics are in the model zip) and the time
            # feature as a vec_env_wrapper, so that enjoy builds the observations the policy was trained on
            saved_hyperparams.pop("normalize", None)
            for name in ("normalize_observations", "scale_rewards"):
                saved_hyperparams[name] = bool(self._switch(name))
            saved_hyperparams["time_feature"] = self.time_feature_limit is not None
            if self.time_feature_limit is not None:
                wrappers = saved_hyperparams.get("vec_env_wrapper") or []
                wrappers = list(wrappers) if isinstance(wrappers, list) else [wrappers]
                if not any(TIME_FEATURE_WRAPPER in str(w) for w in wrappers):
                    wrappers.append({TIME_FEATURE_WRAPPER: {"max_episode_steps": self.time_feature_limit}})
                saved_hyperparams["vec_env_wrapper"] = wrappers
        super()._save_config(saved_hyperparams)


def make_manager(
    algo: str,
    env_id: str,
    log_folder: str,
    hyperparams: dict[str, Any] | None = None,
    conf_file: str | None = None,
    n_timesteps: int = -1,
    seed: int = 0,
    env_kwargs: dict[str, Any] | None = None,
    trained_agent: str = "",
    eval_freq: int = -1,
    n_eval_episodes: int = 5,
    save_freq: int = -1,
    tensorboard_log: str = "",
    verbose: int = 0,
    device: str = "cpu",
) -> StreamExperimentManager:
    """
    A :class:`StreamExperimentManager` configured like ``python -m sb3_stream.zoo train`` would from
    the same options (``-params`` → ``hyperparams``, ``-n`` → ``n_timesteps``, ``-i`` → ``trained_agent``,
    ...). Call ``setup_experiment()`` on it to get ``(model, saved_hyperparams)``.

    The zoo integration must be installed (:func:`sb3_stream.zoo.install`) and the env's ids registered
    (:func:`sb3_stream.zoo.ensure_env_registered`).
    """
    import argparse

    args = argparse.Namespace(
        algo=algo,
        env=env_id,
        seed=seed,
        n_timesteps=n_timesteps,
        hyperparams=hyperparams,
        env_kwargs=env_kwargs,
        conf_file=conf_file,
        trained_agent=trained_agent,
    )
    return StreamExperimentManager(
        args,
        algo,
        env_id,
        log_folder,
        tensorboard_log=tensorboard_log,
        n_timesteps=n_timesteps,
        eval_freq=eval_freq,
        n_eval_episodes=n_eval_episodes,
        save_freq=save_freq,
        hyperparams=hyperparams,
        env_kwargs=env_kwargs,
        trained_agent=trained_agent,
        seed=seed,
        verbose=verbose,
        device=device,
        config=conf_file,
    )
