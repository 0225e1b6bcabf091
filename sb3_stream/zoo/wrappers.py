"""
Environment wrappers named by ``env_wrapper`` in ``zoo_configs/*.yml``.

rl_zoo3 builds every training env as ``wrapper(Monitor(gym.make(env_id, **env_kwargs)))``, so the
``Monitor`` (whose CSV and ``info["episode"]`` the zoo, SB3's logger and ``EvalCallback`` read) is the
innermost wrapper. MinAtar and DM Control only need observation wrappers that already exist
(:class:`sb3_stream.envs.MinAtarObservation`; ``FlattenObservation`` +
:class:`sb3_stream.envs.dmc.Float32Observation`); Atari needs the chain below.
"""

from __future__ import annotations

import gymnasium as gym

from sb3_stream.envs.atari import wrap_atari


def stream_atari_wrapper(
    env: gym.Env,
    noop_max: int = 30,
    frame_skip: int = 4,
    screen_size: int = 84,
    frame_stack: int = 4,
    terminal_on_life_loss: bool = True,
    fire_on_reset: bool = True,
    preprocessing: str = "ale",
) -> gym.Env:
    """
    The stream-x paper's Atari preprocessing (App. F) applied to an (already ``Monitor``-ed) raw ALE env,
    the same chain as :func:`sb3_stream.envs.make_atari_env` after its ``Monitor``: up to 30 no-ops,
    action repeat 4 with max-pooling, episode end on life loss, FIRE on reset, 84×84 grayscale,
    4 frames stacked channels first (``uint8 (4, 84, 84)``). Rewards are not clipped and pixels not scaled.

    The env must repeat no frames itself: make it with ``env_kwargs: {frameskip: 1,
    repeat_action_probability: 0.0}`` for ``ALE/<Game>-v5`` ids (``<Game>NoFrameskip-v4`` ids already are).

    :param env: the ALE env (wrapped by rl_zoo3's ``Monitor``)
    :param noop_max: maximum number of no-op frames at the start of a game (0: none)
    :param frame_skip: frames each action is repeated (max-pooled over the last 2)
    :param screen_size: side of the square grayscale frames
    :param frame_stack: number of stacked frames
    :param terminal_on_life_loss: end the agent's episode on every lost life
    :param fire_on_reset: press FIRE on reset in games that need it to start
    :param preprocessing: ``"ale"`` (one wrapper driving ALE, the default) or ``"wrappers"`` (SB3's wrappers)
    :return: the wrapped env
    """
    inner_skip = getattr(env.unwrapped, "_frameskip", 1)
    if inner_skip != 1:
        raise ValueError(
            f"stream_atari_wrapper repeats actions itself, but the ALE env already skips {inner_skip!r} frames: "
            "set env_kwargs: {frameskip: 1, repeat_action_probability: 0.0} for ALE/<Game>-v5 ids"
        )
    return wrap_atari(
        env, noop_max, frame_skip, screen_size, frame_stack, terminal_on_life_loss, fire_on_reset, preprocessing
    )
