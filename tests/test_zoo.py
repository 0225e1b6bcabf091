"""Tests of the rl_zoo3 integration: the CLI (train, -i, enjoy, plots) and every config in zoo_configs/."""

from __future__ import annotations

import contextlib
import inspect
import io
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from stable_baselines3.common.vec_env import VecNormalize, unwrap_vec_normalize

from sb3_stream import StreamAC, StreamQ, StreamSARSA
from sb3_stream.common.layers import LayerNormLeakyReLU
from sb3_stream.common.normalize import find_time_feature
from sb3_stream.zoo import ALGO_ENTRIES, config_dir, ensure_env_registered, env_family, install, main
from sb3_stream.zoo.manager import make_manager
from sb3_stream.zoo.registry import extra_hint, repo_config_dir

REPO = Path(__file__).resolve().parents[1]
CONFIG_FILES = sorted((REPO / "zoo_configs").glob("*.yml"))
#: keys of a zoo entry that rl_zoo3 consumes itself (not passed to the algorithm's constructor)
ZOO_KEYS = {
    "n_timesteps",
    "normalize",
    "n_envs",
    "env_wrapper",
    "env_kwargs",
    "frame_stack",
    "monitor_kwargs",
    "callback",
    "vec_env_wrapper",
    "noise_type",
    "noise_std",
}
#: keep model construction cheap: replay buffers of the batch baselines are shrunk for the build tests
SMALL_BUFFERS = {"buffer_size": 1000, "learning_starts": 0}
STREAM_ALGOS = ("stream_ac", "stream_q", "stream_sarsa")
STREAM_CLASSES = {"stream_ac": StreamAC, "stream_q": StreamQ, "stream_sarsa": StreamSARSA}
FAST = "backend:'autograd'"  # no numba compilation in short tests


@pytest.fixture(scope="module", autouse=True)
def _installed() -> None:
    install()


def _run(argv: list[str]) -> str:
    """Run ``python -m sb3_stream.zoo ...`` in-process; return its stdout."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(argv) == 0
    return out.getvalue()


def _entries(path: Path) -> dict[str, dict[str, Any]]:
    with path.open() as handle:
        return yaml.safe_load(handle)


# ---------------------------------------------------------------------------------------------- CLI
def test_configs_default_to_the_repository_folder() -> None:
    assert config_dir() == repo_config_dir() == REPO / "zoo_configs"
    # sb3_stream/zoo/configs is a symlink to zoo_configs/ (what a wheel ships as package data)
    from sb3_stream.zoo.registry import packaged_config_dir

    if packaged_config_dir().is_dir():
        assert packaged_config_dir().resolve() == config_dir().resolve()
    assert {p.stem for p in CONFIG_FILES} >= set(ALGO_ENTRIES) | {"ppo", "sac", "dqn"}
    listing = _run(["algos"])
    for name in ALGO_ENTRIES:
        assert f"{name} " in listing and "NOT AVAILABLE" not in listing


@pytest.mark.parametrize("algo", STREAM_ALGOS)
def test_cli_train_continue_enjoy(algo: str, tmp_path: Path) -> None:
    logs, tb = tmp_path / "logs", tmp_path / "tb"
    common = ["--algo", algo, "--env", "CartPole-v1", "-f", str(logs), "-params", FAST]
    train = ["train", *common, "-n", "300", "--seed", "1", "--eval-freq", "150", "--eval-episodes", "1"]
    out = _run([*train, "--save-freq", "150", "-tb", str(tb)])
    assert "zoo_configs" in out and f"{algo}.yml" in out
    run = logs / algo / "CartPole-v1_1"
    for name in ("CartPole-v1.zip", "0.monitor.csv", "evaluations.npz", "best_model.zip", "rl_model_150_steps.zip"):
        assert (run / name).is_file(), name
    assert list((tb / "CartPole-v1").glob("*/events.out.tfevents.*"))
    config = dict(yaml.load((run / "CartPole-v1" / "config.yml").read_text(), Loader=yaml.UnsafeLoader))
    # what was used: the statistics are in the model zip (no VecNormalize, no vecnormalize.pkl)
    assert "normalize" not in config and config["normalize_observations"] is True
    assert config["time_feature"] is (algo == "stream_ac")
    assert ("vec_env_wrapper" in config) is (algo == "stream_ac")  # enjoy appends the time feature
    assert not (run / "CartPole-v1" / "vecnormalize.pkl").exists()
    cls = STREAM_CLASSES[algo]
    first = cls.load(run / "CartPole-v1.zip")
    assert int(first.policy.obs_normalizer.count) >= 300

    # -i: continue from the saved model, its observation and reward statistics
    out = _run(["train", *common, "-n", "200", "--seed", "2", "--eval-freq", "-1", "-i", str(run / "CartPole-v1.zip")])
    assert "Loading pretrained agent" in out
    continued = cls.load(logs / algo / "CartPole-v1_2" / "CartPole-v1.zip")
    assert int(continued.policy.obs_normalizer.count) >= int(first.policy.obs_normalizer.count) + 200
    assert continued.reward_scaler.ret_rms.count == first.reward_scaler.ret_rms.count + 200

    out = _run(["enjoy", "--algo", algo, "--env", "CartPole-v1", "-f", str(logs), "--no-render", "-n", "600"])
    assert "Loading running average" not in out
    assert "Episode Reward" in out or "Mean reward" in out


def test_cli_normalize_false_turns_normalization_off(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    params = ["-params", FAST, "normalize:False"]
    _run(["train", "--algo", "stream_q", "--env", "CartPole-v1", "-f", str(logs), "-n", "200", *params])
    run = logs / "stream_q" / "CartPole-v1_1"
    config = dict(yaml.load((run / "CartPole-v1" / "config.yml").read_text(), Loader=yaml.UnsafeLoader))
    assert config["normalize_observations"] is False and config["scale_rewards"] is False
    model = StreamQ.load(run / "CartPole-v1.zip")
    assert not model.policy.obs_normalizer.enabled and int(model.policy.obs_normalizer.count) == 0
    assert not model.scale_rewards


def test_cli_plot_train(tmp_path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    logs = tmp_path / "logs"
    train = ["train", "--algo", "stream_ac", "--env", "Pendulum-v1", "-f", str(logs), "-n", "400"]
    _run([*train, "--eval-freq", "-1", "-params", FAST])
    import matplotlib.pyplot as plt

    shown: list[Any] = []
    original = plt.show
    plt.show = lambda *a, **k: shown.append(plt.gcf())  # type: ignore[assignment]
    try:
        _run(["plot_train", "-a", "stream_ac", "-e", "Pendulum-v1", "-f", str(logs), "-w", "1"])
    finally:
        plt.show = original  # type: ignore[assignment]
        plt.close("all")
    assert shown and shown[0].axes[0].lines


@pytest.mark.parametrize("algo", ["stream_q", "dqn1"])
def test_cli_optimize(algo: str, tmp_path: Path) -> None:
    from rl_zoo3.hyperparams_opt import HYPERPARAMS_SAMPLER

    from sb3_stream.zoo.hyperparams_opt import STREAMING_CONSTANTS

    assert set(ALGO_ENTRIES) <= set(HYPERPARAMS_SAMPLER)
    params = ["-params", FAST] if algo == "stream_q" else ["-params", "learning_starts:0"]
    train = ["train", "--algo", algo, "--env", "CartPole-v1", "-f", str(tmp_path), "-n", "200", "-optimize"]
    options = ["--n-trials", "2", "--n-evaluations", "1", "--eval-episodes", "1", "--no-optim-plots"]
    out = _run([*train, *options, "--sampler", "random", "--pruner", "none", *params])
    assert "Number of finished trials:  2" in out and "Value: " in out

    import optuna

    sampled = HYPERPARAMS_SAMPLER[algo](optuna.create_study().ask(), 0, 1, {"using_her_replay_buffer": False})
    expected = STREAMING_CONSTANTS.get(algo, {})
    assert {k: sampled[k] for k in expected} == expected  # the streaming baselines keep their constants


def test_unknown_command_and_help() -> None:
    assert _run(["--help"]).startswith("usage: python -m sb3_stream.zoo")
    with contextlib.redirect_stderr(io.StringIO()):
        assert main(["nope"]) == 2


# ---------------------------------------------------------------------------------------------- wiring
def _build(algo: str, env_id: str, tmp_path: Path, **hyperparams: Any) -> tuple[Any, Any]:
    ensure_env_registered(env_id)
    manager = make_manager(algo, env_id, str(tmp_path / "logs"), hyperparams=hyperparams or None, n_timesteps=100)
    with contextlib.redirect_stdout(io.StringIO()):
        result = manager.setup_experiment()
    assert result is not None
    return result[0], manager


def test_stream_algos_own_their_normalization_and_baselines_get_vecnormalize(tmp_path: Path) -> None:
    model, manager = _build("stream_ac", "Hopper-v4", tmp_path / "a", **{"backend": "autograd"})
    assert unwrap_vec_normalize(model.env) is None and model.get_vec_normalize_env() is None
    assert model.policy.obs_normalizer.enabled and model.scale_rewards
    assert model.uses_time_feature and model.time_limit == manager.time_feature_limit == 1000
    assert model.observation_space.shape == (12,)  # 11 + time feature

    model, _ = _build("classic_ac", "Hopper-v4", tmp_path / "b")
    assert unwrap_vec_normalize(model.env) is None and model.uses_time_feature  # time feature only
    assert not model.policy.obs_normalizer.enabled and not model.scale_rewards

    model, manager = _build("classic_q", "CartPole-v1", tmp_path / "c")  # no time feature, nothing to wrap
    assert not model.uses_time_feature and manager.time_feature_limit is None

    model, _ = _build("stream_q", "CartPole-v1", tmp_path / "d", normalize="dict(norm_obs=False)")
    assert not model.policy.obs_normalizer.enabled and model.scale_rewards
    with pytest.raises(ValueError, match="norm_obs"):
        _build("stream_q", "CartPole-v1", tmp_path / "e", normalize="dict(clip_obs=5.0)")

    for algo in ("ppo", "ppo1"):
        model, _ = _build(algo, "Hopper-v4", tmp_path / algo)
        wrapper = unwrap_vec_normalize(model.env)
        assert type(wrapper) is VecNormalize


def test_eval_env_gets_the_time_feature_and_the_yaml_env_kwargs(tmp_path: Path) -> None:
    ensure_env_registered("MinAtar/Breakout-v1")
    manager = make_manager(
        "stream_ac",
        "Pendulum-v1",
        str(tmp_path),
        n_timesteps=100,
        eval_freq=50,
        hyperparams={"backend": "autograd"},
        env_kwargs=None,
    )
    with contextlib.redirect_stdout(io.StringIO()):
        model, _ = manager.setup_experiment()
    eval_env = manager.callbacks[-1].eval_env
    assert unwrap_vec_normalize(eval_env) is None and find_time_feature(eval_env) == 200
    assert eval_env.observation_space == model.observation_space

    manager = make_manager("dqn1", "ALE/Pong-v5", str(tmp_path / "atari"), n_timesteps=100, eval_freq=50)
    with contextlib.redirect_stdout(io.StringIO()):
        model, _ = manager.setup_experiment()
    assert manager.eval_env_kwargs == {"frameskip": 1, "repeat_action_probability": 0.0}


def test_params_and_policy_kwargs_reach_the_model(tmp_path: Path) -> None:
    model, _ = _build("stream_ac", "Pendulum-v1", tmp_path / "a", layer_norm=False, backend="autograd")
    assert not any(isinstance(m, LayerNormLeakyReLU) for m in model.policy.modules())
    model, _ = _build(
        "stream_q", "CartPole-v1", tmp_path / "b", policy_kwargs="dict(net_arch=[32], activation_fn=LayerNormLeakyReLU)"
    )
    linears = [m for m in model.policy.modules() if isinstance(m, __import__("torch").nn.Linear)]
    assert [m.out_features for m in linears] == [32, 2]
    assert isinstance(model.learning_rate, float) and model.learning_rate == 1.0


@pytest.mark.parametrize(
    ("algo", "env_id", "widths"),
    [
        ("stream_ac", "Hopper-v4", [128, 128, 128, 128, 3, 3, 1]),  # actor, critic 128×128; mean, std, v heads
        ("stream_q", "MinAtar/Breakout-v1", [128, 3]),  # conv 16 (1024 features) → FC 128 → q
        ("stream_ac", "MinAtar/Breakout-v1", [128, 128, 3, 1]),  # actor and critic each conv 16 → FC 128
        ("classic_sarsa", "MinAtar/Breakout-v1", [128, 3]),
        ("stream_q", "ALE/Breakout-v5", [256, 128, 4]),  # 3 convs → FC 256 → FC 128 → q
        ("dqn", "MinAtar/Breakout-v1", [128, 3, 128, 3]),  # Young & Tian's DQN (q_net and q_net_target)
    ],
)
def test_configs_build_the_paper_networks(algo: str, env_id: str, widths: list[int], tmp_path: Path) -> None:
    import torch

    try:
        hyperparams = {"buffer_size": 10} if algo == "dqn" else {"backend": "autograd"}
        model, _ = _build(algo, env_id, tmp_path, **hyperparams)
    except ImportError as error:
        pytest.skip(str(error))
    layers = [m for m in model.policy.modules() if isinstance(m, torch.nn.Linear)]
    assert [m.out_features for m in layers] == widths
    convs = [m for m in model.policy.modules() if isinstance(m, torch.nn.Conv2d)]
    if "MinAtar" in env_id:
        assert all(c.out_channels == 16 and c.kernel_size == (3, 3) for c in convs) and convs
        assert layers[0].in_features == 1024
    model.env.close()


def test_n_envs_above_one_is_rejected_for_stream_algos(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="n_envs must be 1"):
        _build("stream_q", "CartPole-v1", tmp_path, n_envs=2)


def test_stream_atari_wrapper_matches_make_atari_env() -> None:
    import gymnasium as gym
    from stable_baselines3.common.monitor import Monitor

    from sb3_stream.envs import make_atari_env
    from sb3_stream.zoo.wrappers import stream_atari_wrapper

    ensure_env_registered("ALE/Breakout-v5")

    def chain(env: gym.Env) -> list[str]:
        names = []
        while isinstance(env, gym.Wrapper):
            names.append(type(env).__name__)
            env = env.env
        return names

    ours = stream_atari_wrapper(Monitor(gym.make("ALE/Breakout-v5", frameskip=1, repeat_action_probability=0.0)))
    reference = make_atari_env("ALE/Breakout-v5")
    assert chain(ours) == chain(reference)
    assert ours.observation_space == reference.observation_space
    assert ours.observation_space.shape == (4, 84, 84)
    with pytest.raises(ValueError, match="frameskip: 1"):
        stream_atari_wrapper(Monitor(gym.make("ALE/Breakout-v5")))


# ---------------------------------------------------------------------------------------------- every config
def _constructor_parameters(algo: str) -> set[str]:
    from rl_zoo3.utils import ALGOS

    return set(inspect.signature(ALGOS[algo].__init__).parameters) - {"self"}


@pytest.mark.parametrize("path", CONFIG_FILES, ids=lambda p: p.name)
def test_every_entry_parses(path: Path) -> None:
    from rl_zoo3 import exp_manager

    algo = path.stem
    accepted = _constructor_parameters(algo)
    entries = _entries(path)
    assert entries, f"{path} is empty"
    for env_id, entry in entries.items():
        assert isinstance(entry, dict), env_id
        assert "n_timesteps" in entry and "policy" in entry, env_id
        unknown = set(entry) - ZOO_KEYS - accepted
        assert not unknown, f"{path.name}:{env_id}: {sorted(unknown)} are not arguments of {algo}"
        if isinstance(entry.get("policy_kwargs"), str):
            assert isinstance(eval(entry["policy_kwargs"], vars(exp_manager)), dict), env_id
        if env_id not in ("default", "atari"):
            family = env_family(env_id)
            try:
                ensure_env_registered(env_id)
            except ImportError:
                continue
            import gymnasium as gym

            assert env_id in gym.registry, f"{path.name}: unknown env id {env_id} ({family})"


def _one_env_per_family(path: Path) -> list[str]:
    families: dict[str, str] = {}
    for env_id in _entries(path):
        if env_id in ("default", "atari"):
            continue
        families.setdefault(env_family(env_id), env_id)
    return list(families.values())


BUILD_CASES = [(path, env_id) for path in CONFIG_FILES for env_id in _one_env_per_family(path)]


@pytest.mark.parametrize(("path", "env_id"), BUILD_CASES, ids=[f"{p.stem}-{e}" for p, e in BUILD_CASES])
def test_every_config_builds_its_model(path: Path, env_id: str, tmp_path: Path) -> None:
    from rl_zoo3.utils import ALGOS

    algo = path.stem
    try:
        ensure_env_registered(env_id)
    except ImportError:
        pytest.skip(f"{env_id} needs {extra_hint(env_family(env_id))}")
    overrides = dict(SMALL_BUFFERS) if "buffer_size" in _constructor_parameters(algo) else {}
    manager = make_manager(algo, env_id, str(tmp_path), hyperparams=overrides or None, n_timesteps=100)
    with contextlib.redirect_stdout(io.StringIO()):
        model, saved = manager.setup_experiment()
    try:
        assert type(model) is ALGOS[algo]
        assert manager.config == str(path)
        obs = model.env.reset()
        action, _ = model.predict(obs, deterministic=True)
        assert model.env.action_space.contains(np.asarray(action)[0])
        if ALGO_ENTRIES.get(algo) and ALGO_ENTRIES[algo].stream:
            assert bool(saved.get("normalize")) == (unwrap_vec_normalize(model.env) is not None)
    finally:
        model.env.close()
