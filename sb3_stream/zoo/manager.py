"""
``StreamExperimentManager``: rl_zoo3's ``ExperimentManager`` with the stream-x algorithms' data
scaling and the repository's configs.

What differs from rl_zoo3 (everything else — callbacks, evaluation, checkpoints, ``-i``, Optuna,
saving — is the zoo's own code):

- **configs**: without ``--conf-file`` the hyperparameters come from ``zoo_configs/<algo>.yml``
  (:func:`sb3_stream.zoo.registry.default_config_file`), falling back to rl_zoo3's ``hyperparams/``
  for names the repository has no file for;
- **normalization** (stream-x algorithms only): the zoo builds
  :class:`~sb3_stream.common.normalize.StreamNormalize` instead of SB3's ``VecNormalize``, configured
  by the algorithm's own switches ``normalize_observations``, ``scale_rewards``, ``time_feature`` and
  ``gamma`` (a ``normalize: "dict(...)"`` entry overrides ``norm_obs`` / ``norm_reward`` /
  ``time_feature`` / ``epsilon``). It is built whenever it does anything — with ``normalize: true``, or
  implied by the switches — so the zoo always saves ``vecnormalize.pkl`` and records ``normalize: true``
  in ``config.yml``: ``enjoy`` and ``-i`` then reload the same statistics. The SB3 baselines keep
  SB3's ``VecNormalize``;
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
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

from sb3_stream.common.normalize import StreamNormalize
from sb3_stream.zoo.registry import default_config_file, is_stream_algo, policy_kwargs_namespace

#: keys of a ``normalize: "dict(...)"`` entry that StreamNormalize understands
STREAM_NORMALIZE_KEYS = ("norm_obs", "norm_reward", "time_feature", "epsilon", "max_episode_steps")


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
        self.vecnormalize_path: str | None = None
        self.replay_buffer_path: str | None = None
        self.resume_monitor = False
        #: keyword arguments of the training env's StreamNormalize (None: no wrapper)
        self.stream_normalize_kwargs: dict[str, Any] | None = None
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
        # the zoo's normalize handling needs the raw entry; keep a copy of what the model will get
        normalize_entry = hyperparams.get("normalize", False)
        processed, env_wrapper, callbacks, vec_env_wrapper = super()._preprocess_hyperparams(hyperparams)
        if self._eval_env_kwargs_args is None:
            self.eval_env_kwargs = self.env_kwargs
        if self.is_stream:
            learning_rate = processed.get("learning_rate")
            if isinstance(learning_rate, ConstantSchedule):
                processed["learning_rate"] = float(learning_rate.val)
            self._algo_hyperparams = dict(processed)
            self.stream_normalize_kwargs = self._stream_normalize_kwargs(normalize_entry)
        if self.resume_monitor:
            self.monitor_kwargs = {**self.monitor_kwargs, "override_existing": False}
        return processed, env_wrapper, callbacks, vec_env_wrapper

    def _stream_normalize_kwargs(self, normalize_entry: Any) -> dict[str, Any]:
        """StreamNormalize's arguments from the algorithm's switches and the ``normalize`` entry."""
        hp = self._algo_hyperparams

        def switch(name: str) -> Any:
            return hp[name] if name in hp else algo_default(self.algo, name)

        kwargs: dict[str, Any] = {
            "norm_obs": bool(switch("normalize_observations")),
            "norm_reward": bool(switch("scale_rewards")),
            "time_feature": switch("time_feature"),
            "gamma": float(switch("gamma")),
        }
        overrides = self.normalize_kwargs if self.normalize else {}
        unknown = set(overrides) - {*STREAM_NORMALIZE_KEYS, "gamma"}
        if unknown:
            raise ValueError(
                f"normalize entry {normalize_entry!r}: {sorted(unknown)} are not StreamNormalize arguments "
                f"(expected a subset of {STREAM_NORMALIZE_KEYS})"
            )
        kwargs.update({k: v for k, v in overrides.items() if k != "gamma"})
        return kwargs

    # ------------------------------------------------------------------ environments
    def _saved_stats_path(self) -> str | None:
        if self.vecnormalize_path is not None:
            return self.vecnormalize_path if os.path.exists(self.vecnormalize_path) else None
        path = os.path.join(os.path.dirname(self.trained_agent), self.env_name, "vecnormalize.pkl")
        return path if self.trained_agent and os.path.exists(path) else None

    def _maybe_normalize(self, env: VecEnv, eval_env: bool) -> VecEnv:
        if not self.is_stream:
            if self.vecnormalize_path is not None and os.path.exists(self.vecnormalize_path):
                env = VecNormalize.load(self.vecnormalize_path, env)
                if eval_env:
                    env.training = False
                    env.norm_reward = False
                return env
            return super()._maybe_normalize(env, eval_env)
        assert self.stream_normalize_kwargs is not None, "hyperparameters must be preprocessed first"
        saved = self._saved_stats_path()
        if saved is not None:
            print(f"Loading saved StreamNormalize statistics from {saved}")
            wrapped = VecNormalize.load(saved, env)
        else:
            wrapped = StreamNormalize(env, **self.stream_normalize_kwargs)
            if not (wrapped.norm_obs or wrapped.norm_reward or wrapped.time_feature):
                self.normalize = False
                return env
        self.normalize = True
        if eval_env:
            wrapped.training = False
            wrapped.norm_reward = False
        elif self.verbose > 0:
            print(
                f"StreamNormalize: norm_obs={wrapped.norm_obs}, norm_reward={wrapped.norm_reward}, "
                f"time_feature={getattr(wrapped, 'time_feature', False)}"
            )
        return wrapped

    def _load_pretrained_agent(self, hyperparams: dict[str, Any], env: VecEnv) -> Any:
        model = super()._load_pretrained_agent(hyperparams, env)
        if self.replay_buffer_path is not None and os.path.exists(self.replay_buffer_path):
            model.load_replay_buffer(self.replay_buffer_path)  # type: ignore[attr-defined]
        return model

    def _save_config(self, saved_hyperparams: dict[str, Any]) -> None:
        if self.is_stream:
            # enjoy / -i read config.yml to decide whether to load vecnormalize.pkl
            saved_hyperparams["normalize"] = bool(self.normalize)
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
