"""
rl_zoo3 integration of the stream-x algorithms and the paper's baselines.

``python -m sb3_stream.zoo train|enjoy|plot_train|plot_from_file|all_plots|algos [rl_zoo3 arguments]``
runs rl_zoo3's own scripts after :func:`install` has

- registered ``stream_ac``, ``stream_q``, ``stream_sarsa``, ``classic_ac``, ``classic_q``,
  ``classic_sarsa``, ``ppo1``, ``sac1`` and ``dqn1`` in ``rl_zoo3.utils.ALGOS`` (in place, before the
  parsers are built, so ``--algo`` accepts them),
- replaced the experiment manager of ``rl_zoo3.train`` by
  :class:`~sb3_stream.zoo.manager.StreamExperimentManager` (repository configs, the time feature),
- made the stream-x network blocks reachable from ``policy_kwargs`` / ``-params`` strings,
- added Optuna samplers for the new names (``-optimize``; :mod:`sb3_stream.zoo.hyperparams_opt`).

Environment ids are the simulators' own (``Hopper-v4``, ``dm_control/cheetah-run-v0``,
``MinAtar/Breakout-v1``, ``ALE/Breakout-v5``); the paper's preprocessing comes from the YAML entries
(``env_wrapper`` / ``env_kwargs``), and the ids of MinAtar / DM Control / Atari are registered on
demand from ``--env``.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Callable, Iterator, Sequence

from sb3_stream.zoo.registry import (
    ALGO_ENTRIES,
    config_dir,
    default_config_file,
    ensure_env_registered,
    env_family,
    is_stream_algo,
    missing_algos,
    policy_kwargs_namespace,
    register_algos,
)

__all__ = [
    "ALGO_ENTRIES",
    "COMMANDS",
    "config_dir",
    "default_config_file",
    "ensure_env_registered",
    "env_family",
    "install",
    "is_stream_algo",
    "main",
    "missing_algos",
    "register_algos",
]

#: Sub-commands of :func:`main` (rl_zoo3 script names, plus ``algos``).
COMMANDS = ("train", "enjoy", "plot_train", "plot_from_file", "all_plots", "algos")

_USAGE = """usage: python -m sb3_stream.zoo {commands} [rl_zoo3 arguments]

  train       rl_zoo3 train (configs default to {config_dir})
  enjoy       rl_zoo3 enjoy (the stream models carry their statistics in the zip)
  plot_train  rl_zoo3 plot_train (monitor CSVs of a log folder)
  plot_from_file / all_plots   rl_zoo3's result plots
  algos       list the algorithm names this integration adds

Examples:
  python -m sb3_stream.zoo train --algo stream_ac --env Hopper-v4 -n 100000 --seed 0
  python -m sb3_stream.zoo train --algo stream_q --env MinAtar/Breakout-v1 -params layer_norm:False
  python -m sb3_stream.zoo enjoy --algo stream_ac --env Hopper-v4 -f logs --no-render
"""


def _usage() -> str:
    return _USAGE.format(commands="{" + ",".join(COMMANDS) + "}", config_dir=config_dir())


def install() -> None:
    """Register the algorithms, the experiment manager and the ``eval`` names in rl_zoo3 (idempotent)."""
    import rl_zoo3.exp_manager
    import rl_zoo3.train
    import rl_zoo3.utils

    from sb3_stream.zoo.hyperparams_opt import register_samplers
    from sb3_stream.zoo.manager import StreamExperimentManager

    register_algos(rl_zoo3.utils.ALGOS)
    register_samplers()
    rl_zoo3.train.ExperimentManager = StreamExperimentManager  # type: ignore[misc]
    names = policy_kwargs_namespace()
    for module in (rl_zoo3.exp_manager, rl_zoo3.utils):
        for name, value in names.items():
            setattr(module, name, value)


def _option_values(argv: Sequence[str], flags: Sequence[str]) -> list[str]:
    """The values following any of ``flags`` (``--env a b``, ``--env=a``) in ``argv``."""
    values: list[str] = []
    collecting = False
    for token in argv:
        if any(token.startswith(f"{flag}=") for flag in flags):
            values.append(token.split("=", 1)[1])
            collecting = False
        elif token in flags:
            collecting = True
        elif collecting and not token.startswith("-"):
            values.append(token)
        else:
            collecting = False
    return values


#: rl_zoo3 options whose ``key:value`` items it ``eval``-uates (its ``StoreDict``)
KEY_VALUE_OPTIONS = ("-params", "--hyperparams", "--env-kwargs", "--eval-env-kwargs")


def _unparsable_key_values(argv: Sequence[str]) -> str | None:
    """
    The first ``key:value`` item of a ``-params``-like option that rl_zoo3 could not evaluate, described (it would
    fail with a bare ``eval`` traceback), or ``None``.
    """
    import rl_zoo3.utils

    namespace = dict(vars(rl_zoo3.utils))  # StoreDict evaluates in its own module's namespace
    for item in _option_values(argv, KEY_VALUE_OPTIONS):
        key, sep, value = item.partition(":")
        if not sep:
            return f"-params item {item!r} is not key:value"
        try:
            eval(value, namespace)  # what rl_zoo3's StoreDict does with it
        except Exception as error:
            return (
                f"-params {key}: the value {value!r} is not a Python literal ({type(error).__name__}: {error}); "
                f"strings need inner quotes, e.g. {key}:\"'text'\""
            )
    return None


@contextlib.contextmanager
def _argv(program: str, args: Sequence[str]) -> Iterator[None]:
    saved = sys.argv
    sys.argv = [program, *args]
    try:
        yield
    finally:
        sys.argv = saved


def _print_algos() -> None:
    from rl_zoo3.utils import ALGOS

    missing = missing_algos()
    for name, entry in ALGO_ENTRIES.items():
        state = "registered" if name in ALGOS else f"NOT AVAILABLE ({missing.get(name, '?')})"
        config = default_config_file(name) or "(no config file)"
        print(f"{name:14s} {entry.description}\n{'':14s} {state}; config: {config}")


def main(argv: Sequence[str] | None = None) -> int:
    """
    Entry point of ``python -m sb3_stream.zoo`` (and of the ``sb3-stream`` console script).

    :param argv: ``[command, *rl_zoo3 arguments]`` (default: ``sys.argv[1:]``)
    :return: the exit status (rl_zoo3's argument errors raise ``SystemExit`` as usual)
    """
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    command, rest = args[0], args[1:]
    if command not in COMMANDS:
        print(f"Unknown command {command!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    install()
    if command == "algos":
        _print_algos()
        return 0
    for env_id in _option_values(rest, ("--env", "-e")):
        ensure_env_registered(env_id)
    problem = _unparsable_key_values(rest)
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return 2

    import rl_zoo3.plots
    from rl_zoo3.enjoy import enjoy
    from rl_zoo3.train import train

    scripts: dict[str, Callable[[], None]] = {
        "train": train,
        "enjoy": enjoy,
        "plot_train": rl_zoo3.plots.plot_train,
        "plot_from_file": rl_zoo3.plots.plot_from_file,
        "all_plots": rl_zoo3.plots.all_plots,
    }
    # enjoy loads with custom_objects={"learning_rate": 0.0}: StreamAlgorithm.load keeps the saved step size
    with _argv(f"sb3_stream.zoo {command}", rest):
        scripts[command]()
    return 0
