"""Tests of the environment helpers: MinAtar, Atari, DM Control, ETT and the make_env dispatcher."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import cv2
import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.atari_wrappers import (
    ClipRewardEnv,
    EpisodicLifeEnv,
    FireResetEnv,
    MaxAndSkipEnv,
    NoopResetEnv,
    WarpFrame,
)
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.env_checker import check_env
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import VecTransposeImage

from sb3_stream.common.normalize import stacks_frames
from sb3_stream.envs import (
    MINATAR_GAMES,
    ETTStreamEnv,
    MinAtarObservation,
    ett_discounted_returns,
    make_atari_env,
    make_dmc_env,
    make_env,
    make_minatar_env,
    minatar_env_id,
)
from sb3_stream.envs.atari import PREPROCESSING, AtariPreprocessing

REPO_ROOT = Path(__file__).resolve().parents[1]
ETTH2_PATH = REPO_ROOT.parent / "shared" / "data" / "ETTh2.csv"


def wrapper_chain(env: gym.Env) -> list[type]:
    """Wrapper types from the outermost to the innermost, ending with the unwrapped env type."""
    chain = []
    while isinstance(env, gym.Wrapper):
        chain.append(type(env))
        env = env.env
    return [*chain, type(env)]


# ----------------------------------------------------------------------------------------------------------------------
# MinAtar


@pytest.mark.parametrize("game", MINATAR_GAMES)
def test_minatar_games_build_with_channels_first_float_observations(game: str) -> None:
    env = make_minatar_env(game)
    raw_space = env.env.observation_space
    height, width, n_channels = raw_space.shape
    assert (height, width) == (10, 10)
    assert env.observation_space == gym.spaces.Box(0.0, 1.0, (n_channels, 10, 10), np.float32)
    obs, _ = env.reset(seed=0)
    env.action_space.seed(0)
    for _ in range(20):
        assert obs.shape == (n_channels, 10, 10) and obs.dtype == np.float32
        assert obs.flags["C_CONTIGUOUS"]
        assert set(np.unique(obs)) <= {0.0, 1.0}
        assert env.observation_space.contains(obs)
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            obs, _ = env.reset()
    env.close()


def test_minatar_observation_is_the_transposed_grid() -> None:
    env = make_minatar_env("MinAtar/Breakout-v1")
    assert isinstance(env, MinAtarObservation)
    obs, _ = env.reset(seed=1)
    raw = env.unwrapped.game.state()  # bool (10, 10, C)
    assert raw.dtype == bool
    np.testing.assert_array_equal(obs, np.transpose(raw, (2, 0, 1)).astype(np.float32))
    assert obs.sum() > 0  # the paddle, ball and bricks are drawn
    check_env(env, warn=False)


def test_minatar_ids() -> None:
    assert minatar_env_id("breakout") == "MinAtar/Breakout-v1"
    assert minatar_env_id("space_invaders") == "MinAtar/SpaceInvaders-v1"
    assert minatar_env_id("SpaceInvaders", minimal_action_set=False) == "MinAtar/SpaceInvaders-v0"
    assert minatar_env_id("MinAtar/Asterix-v0") == "MinAtar/Asterix-v0"
    with pytest.raises(ValueError, match="Unknown MinAtar game 'pong'"):
        minatar_env_id("pong")
    with pytest.raises(ValueError, match="conflicts"):
        minatar_env_id("MinAtar/Asterix-v0", minimal_action_set=True)
    assert make_minatar_env("breakout", minimal_action_set=False).action_space.n == 6
    assert make_minatar_env("breakout").action_space.n == 3
    assert make_minatar_env("freeway", max_episode_steps=7).spec.max_episode_steps == 7


# ----------------------------------------------------------------------------------------------------------------------
# Atari


def test_atari_observations_and_wrapper_chain() -> None:
    env = make_atari_env("ALE/Breakout-v5", preprocessing="wrappers")
    assert env.observation_space == gym.spaces.Box(0, 255, (4, 84, 84), np.uint8)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (4, 84, 84) and obs.dtype == np.uint8
    obs, *_ = env.step(env.action_space.sample())
    assert obs.shape == (4, 84, 84) and obs.dtype == np.uint8 and obs.max() > 1  # pixels not scaled
    chain = wrapper_chain(env)
    expected_order = [WarpFrame, FireResetEnv, EpisodicLifeEnv, MaxAndSkipEnv, NoopResetEnv, Monitor]
    assert [t for t in chain if t in expected_order] == expected_order  # Monitor innermost of them
    assert ClipRewardEnv not in chain
    assert env.unwrapped._frameskip == 1
    assert env.unwrapped.ale.getFloat("repeat_action_probability") == 0.0
    env.close()


@pytest.mark.parametrize("preprocessing", PREPROCESSING)
def test_atari_env_passes_through_sb3_wrapping_unchanged(preprocessing: str) -> None:
    venv = BaseAlgorithm._wrap_env(make_atari_env("ALE/Pong-v5", preprocessing=preprocessing), verbose=0)
    assert not isinstance(venv, VecTransposeImage)  # already channels first
    assert venv.observation_space.shape == (4, 84, 84)
    inner = venv.envs[0]
    assert wrapper_chain(inner).count(Monitor) == 1  # SB3 found the inner Monitor and added none
    assert venv.reset().shape == (1, 4, 84, 84)


@pytest.mark.parametrize("preprocessing", PREPROCESSING)
def test_atari_life_loss_ends_the_agent_episode_but_not_the_game(preprocessing: str) -> None:
    env = make_atari_env("ALE/Breakout-v5", preprocessing=preprocessing)
    env.reset(seed=0)
    env.action_space.seed(0)
    ale = env.unwrapped.ale
    lives = ale.lives()
    assert lives == 5
    for _ in range(2000):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            break
    assert terminated and not truncated
    assert ale.lives() == lives - 1 and not ale.game_over()
    frame = ale.getEpisodeFrameNumber()
    env.reset()
    assert ale.lives() == lives - 1  # the game goes on ...
    assert ale.getEpisodeFrameNumber() > frame  # ... from where it was, not from a new game
    env.close()


@pytest.mark.parametrize("preprocessing", PREPROCESSING)
def test_atari_rewards_are_unclipped_and_monitor_sees_game_scores(preprocessing: str) -> None:
    env = make_atari_env("ALE/SpaceInvaders-v5", preprocessing=preprocessing)  # invaders: 5 to 30 points
    env.reset(seed=0)
    env.action_space.seed(0)
    rewards: list[float] = []
    n_agent_episodes = 0
    for _ in range(5000):
        _, reward, terminated, truncated, info = env.step(env.action_space.sample())
        rewards.append(float(reward))
        if "episode" in info:  # true game over, reported by the innermost Monitor
            break
        if terminated or truncated:
            n_agent_episodes += 1
            env.reset()
    assert max(rewards) > 1
    assert set(rewards) - {0.0, 1.0, -1.0}
    assert "episode" in info, "no game over within the step budget"
    # one Monitor episode spans all lives and sums the raw rewards (plus those of the no-op / FIRE frames
    # played inside reset(), which the agent does not see)
    assert info["episode"]["r"] >= sum(rewards) > np.count_nonzero(rewards)
    assert n_agent_episodes >= 1  # life losses ended agent episodes before the game over
    env.close()


@pytest.mark.parametrize("preprocessing", PREPROCESSING)
def test_atari_noop_reset_count(preprocessing: str) -> None:
    env = make_atari_env("ALE/MsPacman-v5", preprocessing=preprocessing)  # no FIRE: after a reset, the no-ops only
    assert FireResetEnv not in wrapper_chain(env)
    counts = set()
    for seed in range(8):
        env.reset(seed=seed)
        counts.add(env.unwrapped.ale.getEpisodeFrameNumber())
    assert counts <= set(range(0, 31))
    assert len(counts) > 1  # random
    env.close()
    no_noops = make_atari_env("ALE/MsPacman-v5", noop_max=0, preprocessing=preprocessing)
    no_noops.reset(seed=0)
    assert no_noops.unwrapped.ale.getEpisodeFrameNumber() == 0
    assert NoopResetEnv not in wrapper_chain(no_noops)


@pytest.mark.parametrize("preprocessing", PREPROCESSING)
def test_atari_options_and_errors(preprocessing: str) -> None:
    env = make_atari_env(
        "BreakoutNoFrameskip-v4",
        frame_stack=2,
        screen_size=42,
        repeat_action_probability=0.25,
        preprocessing=preprocessing,
    )
    assert env.observation_space.shape == (2, 42, 42) and env.reset(seed=0)[0].shape == (2, 42, 42)
    assert env.unwrapped.ale.getFloat("repeat_action_probability") == 0.25
    with pytest.raises(ValueError, match="frame_skip"):
        make_atari_env("ALE/Breakout-v5", frameskip=4)
    with pytest.raises(ValueError, match="Unknown Atari id"):
        make_atari_env("CartPole-v1")
    with pytest.raises(ValueError, match="repeat_action_probability"):
        make_atari_env("ALE/Breakout-v5", repeat_action_probability=1.5)
    with pytest.raises(ValueError, match="Invalid preprocessing='cv2': expected one of"):
        make_atari_env("ALE/Breakout-v5", preprocessing="cv2")


@pytest.mark.parametrize("game", ["ALE/Breakout-v5", "ALE/Pong-v5", "ALE/SpaceInvaders-v5"])
def test_atari_preprocessing_has_the_semantics_of_the_wrappers(game: str, tmp_path: Path) -> None:
    """
    AtariPreprocessing against SB3's wrapper chain, the same random actions for 2,500 steps (dozens of lost lives,
    game overs, no-op and FIRE resets): equal rewards, ends, lives, game episodes and Monitor files; the frames
    differ only where ALE's grayscale of the max-pooled frames differs from OpenCV's.
    """
    fast = make_atari_env(game, monitor_kwargs={"filename": str(tmp_path / "fast")})
    reference = make_atari_env(game, preprocessing="wrappers", monitor_kwargs={"filename": str(tmp_path / "ref")})
    assert isinstance(fast, AtariPreprocessing) and isinstance(reference, gym.wrappers.FrameStackObservation)
    assert fast.observation_space == reference.observation_space
    (obs, _), (ref_obs, _) = fast.reset(seed=3), reference.reset(seed=3)
    rng = np.random.default_rng(0)
    differing, ends, games = [], 0, 0
    for _ in range(2500):
        action = int(rng.integers(fast.action_space.n))
        obs, reward, terminated, truncated, info = fast.step(action)
        ref_obs, ref_reward, ref_terminated, ref_truncated, ref_info = reference.step(action)
        assert (reward, terminated, truncated) == (ref_reward, ref_terminated, ref_truncated)
        assert info["lives"] == ref_info["lives"] and info["frame_number"] == ref_info["frame_number"]
        assert info.get("episode", {}).get("r") == ref_info.get("episode", {}).get("r")
        assert info.get("episode", {}).get("l") == ref_info.get("episode", {}).get("l")
        games += "episode" in info
        differing.append(np.mean(obs != ref_obs))
        if terminated or truncated:
            ends += 1
            (obs, _), (ref_obs, _) = fast.reset(), reference.reset()
            differing.append(np.mean(obs != ref_obs))
    assert ends >= 2 and (game != "ALE/Breakout-v5" or games >= 10)
    assert max(differing) < 0.002 and np.mean(differing) < 1e-4
    if game == "ALE/Breakout-v5":  # (its palette: the two grayscale conversions agree everywhere)
        assert max(differing) == 0.0
    fast.close(), reference.close()
    rows = [(tmp_path / f"{name}.monitor.csv").read_text().splitlines()[2:] for name in ("fast", "ref")]
    assert [row.split(",")[:2] for row in rows[0]] == [row.split(",")[:2] for row in rows[1]]


def test_area_resize_is_opencv_inter_area() -> None:
    from sb3_stream.envs.atari import _area_resize_kernel, _area_resize_numpy, area_taps

    rng = np.random.default_rng(0)
    for height, width, size in [(210, 160, 84), (250, 160, 84), (210, 160, 42), (84, 84, 84)]:
        taps = area_taps(height, size), area_taps(width, size)
        for resize in (_area_resize_kernel(), _area_resize_numpy):
            for _ in range(20):
                src = rng.integers(0, 256, (height, width), dtype=np.uint8)
                out = np.empty((size, size), dtype=np.uint8)
                resize(src, out, *taps)
                np.testing.assert_array_equal(out, cv2.resize(src, (size, size), interpolation=cv2.INTER_AREA))


def test_atari_preprocessing_needs_the_raw_env() -> None:
    from sb3_stream.envs.atari import wrap_atari

    raw = gym.make("ALE/Breakout-v5", frameskip=1, repeat_action_probability=0.0)
    limited = gym.wrappers.TimeLimit(raw, 100)  # a wrapper that changes steps: never bypassed
    assert not isinstance(wrap_atari(limited), AtariPreprocessing)
    with pytest.raises(ValueError, match="AtariPreprocessing drives ALE directly"):
        AtariPreprocessing(limited)
    assert isinstance(wrap_atari(gym.make("ALE/Breakout-v5", frameskip=1)), AtariPreprocessing)
    venv = BaseAlgorithm._wrap_env(make_atari_env("ALE/Breakout-v5"), verbose=0)
    assert stacks_frames(venv)  # per-frame observation statistics by default


# ----------------------------------------------------------------------------------------------------------------------
# DM Control


def test_dmc_cheetah_run_builds_and_steps() -> None:
    env = make_dmc_env("dm_control/cheetah-run-v0")
    assert env.observation_space == gym.spaces.Box(-np.inf, np.inf, (17,), np.float32)
    assert env.spec.max_episode_steps == 1000
    assert gym.wrappers.TimeLimit in wrapper_chain(env)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (17,) and obs.dtype == np.float32
    for _ in range(5):
        obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
        assert obs.shape == (17,) and obs.dtype == np.float32 and np.isfinite(reward)
        assert not terminated and not truncated
    assert make_dmc_env("dm_control/cheetah-run-v0", max_episode_steps=3).spec.max_episode_steps == 3
    with pytest.raises(ValueError, match="Unknown DM Control id"):
        make_dmc_env("dm_control/cheetah-fly-v0")
    env.close()


# ----------------------------------------------------------------------------------------------------------------------
# make_env and optional extras


def test_make_env_dispatches() -> None:
    assert isinstance(make_env("MinAtar/Breakout-v1"), MinAtarObservation)
    assert Monitor in wrapper_chain(make_env("ALE/Pong-v5"))
    assert Monitor in wrapper_chain(make_env("PongNoFrameskip-v4"))
    assert make_env("dm_control/cheetah-run-v0").observation_space.shape == (17,)
    cartpole = make_env("CartPole-v1", max_episode_steps=10)
    assert cartpole.spec.max_episode_steps == 10 and Monitor not in wrapper_chain(cartpole)
    with pytest.raises(TypeError, match="env_id"):
        make_env(3)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "module, builder, env_id, extra",
    [
        ("minatar.gym", make_minatar_env, "breakout", "sb3-stream[minatar]"),
        ("ale_py", make_atari_env, "ALE/Breakout-v5", "sb3-stream[atari]"),
        ("shimmy", make_dmc_env, "dm_control/cheetah-run-v0", "sb3-stream[dmc]"),
    ],
)
def test_missing_extra_names_the_install(monkeypatch, module: str, builder, env_id: str, extra: str) -> None:
    monkeypatch.setitem(sys.modules, module, None)  # makes `import module` raise ImportError
    with pytest.raises(ImportError, match=extra.replace("[", r"\[").replace("]", r"\]")):
        builder(env_id)


def test_package_imports_without_the_simulators() -> None:
    code = (
        "import sys; import sb3_stream.envs, sb3_stream.common.torch_layers; "
        "loaded = [m for m in ('minatar', 'ale_py', 'shimmy', 'dm_control') if m in sys.modules]; "
        "assert not loaded, loaded"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT)}
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO_ROOT, env=env)


# ----------------------------------------------------------------------------------------------------------------------
# ETT

HEADER = "date,HUFL,HULL,MUFL,MULL,LUFL,LULL,OT\n"


def write_ett_csv(path: Path, n_rows: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    features = rng.normal(size=(n_rows, 6)) * 10
    target = rng.normal(size=n_rows) * 5 + 20
    lines = [HEADER]
    for t in range(n_rows):
        values = ",".join(repr(float(v)) for v in (*features[t], target[t]))
        lines.append(f"2016-07-01 {t:02d}:00:00,{values}\n")
    path.write_text("".join(lines))
    return features, target


@pytest.mark.parametrize("bias_correction", [True, False])
def test_ett_env_states_rewards_and_truncation(tmp_path: Path, bias_correction: bool) -> None:
    features, target = write_ett_csv(tmp_path / "ett.csv", n_rows=6)
    beta = 0.9
    env = ETTStreamEnv(tmp_path / "ett.csv", memory_beta=beta, bias_correction=bias_correction)
    assert env.observation_space.shape == (7,) and env.action_space == gym.spaces.Discrete(1)
    assert env.n_steps == 4
    traces = np.zeros(7)
    n = 0

    def expected_state(row: int) -> np.ndarray:
        nonlocal traces, n
        observation = np.append(features[row], target[row - 1])  # six loads + previous oil temperature
        traces = beta * traces + (1 - beta) * observation  # M ← βM + (1 − β)O
        n += 1
        # the official code's bias correction M / (1 − βⁿ): the first state is the first observation itself
        return (traces / (1 - beta**n) if bias_correction else traces).astype(np.float32)

    state, info = env.reset(seed=0)
    assert info["row"] == 1 and state.dtype == np.float32
    np.testing.assert_allclose(state, expected_state(1), rtol=1e-6)
    if bias_correction:
        np.testing.assert_allclose(state, np.append(features[1], target[0]), rtol=1e-6)
    rewards = []
    for step in range(env.n_steps):
        state, reward, terminated, truncated, info = env.step(0)
        rewards.append(reward)
        np.testing.assert_allclose(state, expected_state(step + 2), rtol=1e-6)
        assert reward == target[step + 1]  # the oil temperature revealed in the next observation
        assert state[-1] != 0 and not terminated
        assert truncated == (step == env.n_steps - 1)
    np.testing.assert_array_equal(rewards, env.cumulants)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(0)
    with pytest.raises(ValueError, match="dummy action"):
        env.reset()
        env.step(1)
    check_env(ETTStreamEnv(tmp_path / "ett.csv"), warn=False)


def test_ett_env_options(tmp_path: Path) -> None:
    features, target = write_ett_csv(tmp_path / "ett.csv", n_rows=10)
    env = ETTStreamEnv(tmp_path / "ett.csv", include_observation=True, max_episode_steps=3, bias_correction=False)
    assert env.observation_space.shape == (14,) and env.n_steps == 3
    state, _ = env.reset()
    observation = np.append(features[1], target[0])
    np.testing.assert_allclose(state[:7], observation, rtol=1e-6)
    np.testing.assert_allclose(state[7:], 0.001 * observation, rtol=1e-5)
    truncations = [env.step(0)[3] for _ in range(3)]
    assert truncations == [False, False, True]
    for bad in ({"memory_beta": 1.0}, {"memory_beta": -0.1}, {"max_episode_steps": 0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            ETTStreamEnv(tmp_path / "ett.csv", **bad)


def test_ett_errors(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="not found"):
        ETTStreamEnv(tmp_path / "missing.csv")
    (tmp_path / "cols.csv").write_text("date,HUFL,HULL,OT\n2016-07-01,1,2,3\n")
    with pytest.raises(ValueError, match=r"lacks the columns \['MUFL', 'MULL', 'LUFL', 'LULL'\]"):
        ETTStreamEnv(tmp_path / "cols.csv")
    (tmp_path / "bad.csv").write_text(HEADER + "d,1,2,3,4,5,6,7\nd,1,2,x,4,5,6,7\nd,1,2,3,4,5,6,7\n")
    with pytest.raises(ValueError, match="line 3"):
        ETTStreamEnv(tmp_path / "bad.csv")
    (tmp_path / "short.csv").write_text(HEADER + "d,1,2,3,4,5,6,7\n")
    with pytest.raises(ValueError, match="at least 3"):
        ETTStreamEnv(tmp_path / "short.csv")
    (tmp_path / "empty.csv").write_text("")
    with pytest.raises(ValueError, match="empty"):
        ETTStreamEnv(tmp_path / "empty.csv")


def test_ett_discounted_returns() -> None:
    rng = np.random.default_rng(1)
    cumulants = rng.normal(size=50)
    gamma = 0.9
    returns = ett_discounted_returns(cumulants, gamma)
    brute = [sum(gamma**k * cumulants[t + k] for k in range(len(cumulants) - t)) for t in range(len(cumulants))]
    np.testing.assert_allclose(returns, brute, rtol=1e-12)
    np.testing.assert_allclose(ett_discounted_returns([1.0, 1.0, 1.0], 0.5), [1.75, 1.5, 1.0])
    assert ett_discounted_returns([], 0.99).shape == (0,)
    with pytest.raises(ValueError, match="gamma"):
        ett_discounted_returns(cumulants, 1.5)
    with pytest.raises(ValueError, match="1-D"):
        ett_discounted_returns(np.ones((2, 2)), 0.9)


@pytest.mark.skipif(not ETTH2_PATH.is_file(), reason=f"ETTh2 data not found at {ETTH2_PATH}")
def test_ett_real_series() -> None:
    env = ETTStreamEnv(ETTH2_PATH)
    n_rows = len(env.target)
    assert n_rows == 17_420 and env.n_steps == n_rows - 2
    state, _ = env.reset()
    n_steps = 0
    truncated = False
    while not truncated:
        state, _, terminated, truncated, _ = env.step(0)
        n_steps += 1
        assert not terminated
    assert n_steps == env.n_steps and np.all(np.isfinite(state))
    returns = ett_discounted_returns(env.cumulants, 0.99)
    assert returns.shape == (env.n_steps,) and np.all(np.isfinite(returns))


@pytest.mark.parametrize(
    "options",
    [
        {"terminal_on_life_loss": False},
        {"fire_on_reset": False, "noop_max": 0},
        {"frame_skip": 3, "frame_stack": 2, "screen_size": 64},
        {"frame_skip": 1},
    ],
)
def test_atari_preprocessing_options_match_the_wrappers(options: dict) -> None:
    fast = make_atari_env("ALE/Breakout-v5", **options)
    reference = make_atari_env("ALE/Breakout-v5", preprocessing="wrappers", **options)
    assert isinstance(fast, AtariPreprocessing) and fast.observation_space == reference.observation_space
    (obs, _), (ref_obs, _) = fast.reset(seed=5), reference.reset(seed=5)
    np.testing.assert_array_equal(obs, ref_obs)
    rng = np.random.default_rng(1)
    ends = 0
    for _ in range(1200):
        action = int(rng.integers(fast.action_space.n))
        obs, reward, terminated, truncated, info = fast.step(action)
        ref_obs, ref_reward, ref_terminated, ref_truncated, ref_info = reference.step(action)
        assert (reward, terminated, truncated, info["lives"]) == (
            ref_reward,
            ref_terminated,
            ref_truncated,
            ref_info["lives"],
        )
        np.testing.assert_array_equal(obs, ref_obs)  # (Breakout: the two grayscale conversions agree)
        if terminated or truncated:
            ends += 1
            (obs, _), (ref_obs, _) = fast.reset(), reference.reset()
            np.testing.assert_array_equal(obs, ref_obs)
    assert ends >= 1
