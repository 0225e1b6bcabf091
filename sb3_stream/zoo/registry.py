"""
What the zoo integration adds to rl_zoo3: the algorithm names, the location of the YAML configs,
the environment families of the paper and the names that ``policy_kwargs`` strings may use.

rl_zoo3 has no plugin mechanism: ``rl_zoo3.utils.ALGOS`` is a plain dict read when the parsers of
``train`` / ``enjoy`` are built, so :func:`register_algos` updates it in place. Algorithms whose module
is not importable (e.g. not installed) are skipped and listed by :func:`missing_algos`.
"""

from __future__ import annotations

import importlib
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym

#: Environment variable naming a folder of ``<algo>.yml`` files that replaces the default one.
CONFIG_DIR_ENV_VAR = "SB3_STREAM_ZOO_CONFIGS"


@dataclass(frozen=True)
class AlgoEntry:
    """
    One algorithm name of the zoo.

    :param target: ``"module:Class"`` of the algorithm class
    :param description: what the name stands for (shown by ``python -m sb3_stream.zoo algos``)
    :param stream: a stream-x algorithm (a :class:`~sb3_stream.common.base.StreamAlgorithm`); the zoo
        lets these own their normalization (no ``VecNormalize``; statistics in the model zip)
    """

    target: str
    description: str
    stream: bool


#: Algorithm names registered in ``rl_zoo3.utils.ALGOS`` (each picks ``zoo_configs/<name>.yml``).
ALGO_ENTRIES: dict[str, AlgoEntry] = {
    "stream_ac": AlgoEntry("sb3_stream.stream_ac:StreamAC", "Stream AC(λ) (paper Alg. 7)", True),
    "stream_q": AlgoEntry("sb3_stream.stream_q:StreamQ", "Stream Q(λ) (paper Alg. 8)", True),
    "stream_sarsa": AlgoEntry("sb3_stream.stream_sarsa:StreamSARSA", "Stream SARSA(λ) (paper App. A)", True),
    "classic_ac": AlgoEntry("sb3_stream.stream_ac:StreamAC", "Classic AC(λ): Adam, no stream-x components", True),
    "classic_q": AlgoEntry("sb3_stream.stream_q:StreamQ", "Classic Q(λ): Adam, no stream-x components", True),
    "classic_sarsa": AlgoEntry(
        "sb3_stream.stream_sarsa:StreamSARSA", "Classic SARSA(λ): Adam, no stream-x components", True
    ),
    "ppo1": AlgoEntry("stable_baselines3:PPO", "PPO1: PPO with rollout, minibatch and epochs of 1", False),
    "sac1": AlgoEntry("stable_baselines3:SAC", "SAC1: SAC with buffer and batch of 1", False),
    "dqn1": AlgoEntry("stable_baselines3:DQN", "DQN1: DQN with buffer and batch of 1, target update every step", False),
}

_missing: dict[str, str] = {}


def _import_target(target: str) -> Any:
    module_name, _, attr = target.partition(":")
    return getattr(importlib.import_module(module_name), attr)


def register_algos(algos: dict[str, Any] | None = None) -> dict[str, Any]:
    """
    Add the names of :data:`ALGO_ENTRIES` to ``rl_zoo3.utils.ALGOS`` (in place; idempotent).

    :param algos: the dict to update (default: ``rl_zoo3.utils.ALGOS``)
    :return: the updated dict
    """
    if algos is None:
        from rl_zoo3.utils import ALGOS

        algos = ALGOS
    for name, entry in ALGO_ENTRIES.items():
        try:
            algos[name] = _import_target(entry.target)
        except (ImportError, AttributeError) as error:
            _missing[name] = f"{entry.target} is not importable: {error}"
            algos.pop(name, None)
        else:
            _missing.pop(name, None)
    return algos


def missing_algos() -> dict[str, str]:
    """Names of :data:`ALGO_ENTRIES` that :func:`register_algos` could not import, with the reason."""
    return dict(_missing)


def is_stream_algo(algo: str) -> bool:
    """Whether the zoo name ``algo`` is a stream-x algorithm (by class, so custom names work too)."""
    entry = ALGO_ENTRIES.get(algo)
    if entry is not None:
        return entry.stream
    from rl_zoo3.utils import ALGOS

    from sb3_stream.common.base import StreamAlgorithm

    cls = ALGOS.get(algo)
    return isinstance(cls, type) and issubclass(cls, StreamAlgorithm)


# ---------------------------------------------------------------------------------------------- configs
def repo_config_dir() -> Path:
    """``zoo_configs/`` next to the ``sb3_stream`` package (a source checkout or an editable install)."""
    import sb3_stream

    return Path(sb3_stream.__file__).resolve().parents[1] / "zoo_configs"


def packaged_config_dir() -> Path:
    """
    ``sb3_stream/zoo/configs/``: in the source tree a symlink to ``zoo_configs/`` (the files' only copy),
    which setuptools follows, so a wheel ships the YAMLs there as package data.
    """
    return Path(__file__).resolve().parent / "configs"


def config_dir() -> Path:
    """
    The folder of the default ``<algo>.yml`` files, the first that exists of:

    1. ``$SB3_STREAM_ZOO_CONFIGS``;
    2. ``zoo_configs/`` at the repository root (source checkout / editable install);
    3. ``sb3_stream/zoo/configs/`` (installed package data of a wheel).

    :return: the folder (the repository one if none exists, so error messages name it)
    """
    override = os.environ.get(CONFIG_DIR_ENV_VAR)
    if override:
        return Path(override)
    for candidate in (repo_config_dir(), packaged_config_dir()):
        if candidate.is_dir():
            return candidate
    return repo_config_dir()


def default_config_file(algo: str) -> str | None:
    """``<config_dir>/<algo>.yml`` if it exists (else rl_zoo3 falls back to its own ``hyperparams/``)."""
    path = config_dir() / f"{algo}.yml"
    return str(path) if path.is_file() else None


# ---------------------------------------------------------------------------------------------- environments
#: The environment families of the paper, by id prefix.
ENV_FAMILIES = ("mujoco", "dmc", "minatar", "atari", "classic")

_EXTRA_HINTS = {
    "minatar": "pip install sb3-stream[minatar]",
    "dmc": "pip install sb3-stream[dmc]",
    "atari": "pip install sb3-stream[atari]",
    "mujoco": "pip install sb3-stream[mujoco]",
}


def env_family(env_id: str) -> str:
    """
    The family of an environment id: ``"minatar"`` (``MinAtar/...``), ``"dmc"`` (``dm_control/...``),
    ``"atari"`` (``ALE/...``, ``...NoFrameskip-v4``), ``"mujoco"`` (gymnasium's MuJoCo ids) or ``"classic"``.
    """
    if env_id.startswith("MinAtar/"):
        return "minatar"
    if env_id.startswith("dm_control/"):
        return "dmc"
    if env_id.startswith("ALE/") or env_id.endswith("NoFrameskip-v4"):
        return "atari"
    spec = gym.registry.get(env_id)
    if spec is not None and "mujoco" in str(spec.entry_point):
        return "mujoco"
    return "classic"


def extra_hint(family: str) -> str:
    """The ``pip install`` line of the optional dependencies of a family (empty if none)."""
    return _EXTRA_HINTS.get(family, "")


def ensure_env_registered(env_id: str) -> None:
    """
    Register the gymnasium ids of the simulator that ``env_id`` needs, so that rl_zoo3 (which checks
    ``gym.registry`` before training) finds them: MinAtar (``minatar.gym``), DM Control (``shimmy``),
    Atari (``ale_py``). Other ids need nothing.

    :param env_id: a gymnasium id
    :raises ImportError: the simulator is not installed (the message names the extra to install)
    """
    family = env_family(env_id)
    try:
        if family == "minatar":
            if "MinAtar/Breakout-v1" not in gym.registry:
                import minatar.gym

                minatar.gym.register_envs()
        elif family == "dmc":
            import shimmy  # noqa: F401  (registers dm_control/...)
        elif family == "atari":
            import ale_py

            gym.register_envs(ale_py)
    except ImportError as error:
        raise ImportError(f"{env_id} needs an optional dependency: {extra_hint(family)} ({error})") from error


# ---------------------------------------------------------------------------------------------- eval namespace
def policy_kwargs_namespace() -> dict[str, Any]:
    """
    Names added to the namespaces in which rl_zoo3 ``eval``-uates YAML strings (``policy_kwargs``,
    ``normalize``) and ``-params`` values: the stream-x network blocks, the stream optimizers and the
    CNN of the SB3 baselines on MinAtar.
    """
    import sb3_stream
    from sb3_stream.common.layers import LayerNormLeakyReLU, LeakyReLU
    from sb3_stream.common.optim import AdaptiveObGD, ObGD, TraceAdam, TraceSGD
    from sb3_stream.common.torch_layers import AtariCNN, MinAtarCNN
    from sb3_stream.zoo.torch_layers import MinAtarBaselineCNN

    return {
        "sb3_stream": sb3_stream,
        "LayerNormLeakyReLU": LayerNormLeakyReLU,
        "LeakyReLU": LeakyReLU,
        "MinAtarCNN": MinAtarCNN,
        "AtariCNN": AtariCNN,
        "MinAtarBaselineCNN": MinAtarBaselineCNN,
        "ObGD": ObGD,
        "AdaptiveObGD": AdaptiveObGD,
        "TraceAdam": TraceAdam,
        "TraceSGD": TraceSGD,
    }
