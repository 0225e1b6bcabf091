"""Stream AC(λ): the streaming actor-critic of the stream-x paper (Algorithm 7, appendix E)."""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule

from sb3_stream.common.base import StreamAlgorithm, is_finite
from sb3_stream.common.learner import ACLearner, ActionDraws
from sb3_stream.learners import make_ac_learner
from sb3_stream.stream_ac.policies import CnnPolicy, MlpPolicy, StreamACPolicy


class StreamAC(StreamAlgorithm):
    """
    Stream AC(λ) (Elsayed et al., "Streaming Deep Reinforcement Learning Finally Works", Alg. 7):
    actor-critic with eligibility traces learning from one transition at a time. Per step:

    ``δ = R + γ v̂(S′) − v̂(S)`` (``v̂(S′) = 0`` when S′ is terminal; bootstrapped on time-limit
    truncation from the terminal observation);
    ``z_w ← γλ z_w + ∇v̂(S)``; ``z_θ ← γλ z_θ + ∇(log π(A|S) + τ sign(δ) H(π(·|S)))``;
    ObGD on θ (κ = ``actor_kappa``) and on w (κ = ``critic_kappa``) with the same δ; both traces are
    zeroed after the update of an episode's last step.

    ``A ~ π(·|S′, θ)`` for the next step is sampled right after the update, with the new weights (the fused
    backend does both in one kernel call); its standard draws come from ``action_draws`` (drawn from ``rng``
    and saved with the model), the k-th row serving the k-th action.

    Defaults are the paper's agent: 128×128 LayerNorm networks, SparseInit 90%, α = 1, γ = 0.99,
    λ = 0.8, κ_π = 3, κ_v = 2, τ = 0.01, Welford observation normalization, reward scaling and the
    time feature (for time-limited environments).

    :param policy: the policy model (``"MlpPolicy"``, ``"CnnPolicy"`` or a ``StreamACPolicy`` class)
    :param env: the environment (one env; a Gymnasium env, a VecEnv with one env or an id)
    :param learning_rate: step size α of both networks (constant or schedule)
    :param gamma: discount factor γ
    :param lamda: eligibility-trace decay λ
    :param entropy_coef: entropy coefficient τ of the term ``τ sign(δ) H`` (appendix E)
    :param actor_kappa: κ of the policy's overshooting bound
    :param critic_kappa: κ of the value network's overshooting bound
    :param optimizer: ``"ObGD"``, ``"AdaptiveObGD"``, ``"Adam"`` / ``"SGD"`` (classic ablations) or a class
    :param optimizer_kwargs: extra optimizer arguments
    :param layer_norm: LayerNorm before every hidden LeakyReLU
    :param sparse_init: SparseInit instead of dense LeCun initialization
    :param normalize_observations: Welford observation normalization
    :param scale_rewards: reward scaling
    :param time_feature: append the time feature (``True`` / ``False`` / ``"auto"``)
    :param timeout: what a time-limit truncation means for the update: ``"bootstrap"`` (the value of the
        terminal observation is bootstrapped from, as for any state that is not terminal) or ``"terminal"`` (its
        value is 0, as the official code does and as the time-aware setting of Pardo et al. (2018), which the
        paper's time feature follows, prescribes)
    :param overshoot_info: log ``train/overshoot_fraction``, the fraction of updates after which the error δ,
        recomputed on the same transition with the new weights, has the opposite sign (the official code's
        ``--overshooting_info``; costs the forward passes of the recomputation)
    :param backend: update backend, ``"auto"``, ``"fused"`` or ``"autograd"``
    :param num_threads: torch threads during learning
    :param stats_window_size: episodes averaged in the rollout logs
    :param tensorboard_log: TensorBoard log directory (None: no TensorBoard)
    :param policy_kwargs: extra policy arguments (``net_arch``, ``activation_fn``, ``sparsity``,
        ``features_extractor_class``, ...)
    :param verbose: 0 no output, 1 info, 2 debug
    :param seed: random seed
    :param device: torch device (``"cpu"`` recommended)
    :param _init_setup_model: build the networks at creation
    :param kwargs: nothing else is accepted: an unknown keyword raises a ``TypeError`` with a "did you mean"
        hint (``lambda`` → ``lamda``, ``ent_coef`` → ``entropy_coef``, ...)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MlpPolicy,
        "CnnPolicy": CnnPolicy,
    }
    policy: StreamACPolicy
    learner: ACLearner

    def __init__(
        self,
        policy: str | type[StreamACPolicy],
        env: GymEnv | str | None,
        learning_rate: float | Schedule = 1.0,
        gamma: float = 0.99,
        lamda: float = 0.8,
        entropy_coef: float = 0.01,
        actor_kappa: float = 3.0,
        critic_kappa: float = 2.0,
        optimizer: str | type[torch.optim.Optimizer] = "ObGD",
        optimizer_kwargs: dict[str, Any] | None = None,
        layer_norm: bool = True,
        sparse_init: bool = True,
        normalize_observations: bool = True,
        scale_rewards: bool = True,
        time_feature: bool | str = "auto",
        timeout: str = "bootstrap",
        overshoot_info: bool = False,
        backend: str = "auto",
        num_threads: int | None = 1,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: torch.device | str = "cpu",
        _init_setup_model: bool = True,
        **kwargs: Any,
    ) -> None:
        if not (entropy_coef >= 0.0 and math.isfinite(entropy_coef)):
            raise ValueError(f"Invalid entropy_coef={entropy_coef!r}: expected a finite number >= 0")
        self.entropy_coef = entropy_coef
        self.actor_kappa = actor_kappa
        self.critic_kappa = critic_kappa
        #: the standard draws of the actions, one row per action (saved with the model)
        self.action_draws: ActionDraws | None = None
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            gamma=gamma,
            lamda=lamda,
            optimizer=optimizer,
            optimizer_kwargs=optimizer_kwargs,
            layer_norm=layer_norm,
            sparse_init=sparse_init,
            normalize_observations=normalize_observations,
            scale_rewards=scale_rewards,
            time_feature=time_feature,
            timeout=timeout,
            overshoot_info=overshoot_info,
            backend=backend,
            num_threads=num_threads,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
            **kwargs,
        )
        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        self._setup_stream_model()
        policy_kwargs = self._stream_policy_kwargs(actor_kappa=self.actor_kappa, critic_kappa=self.critic_kappa)
        policy = self.policy_class(self.observation_space, self.action_space, self.lr_schedule, **policy_kwargs)
        if not isinstance(policy, StreamACPolicy):
            raise TypeError(f"StreamAC needs a StreamACPolicy subclass, got {type(policy).__name__}")
        if getattr(policy.optimizer, "needs_error", False):
            raise ValueError(
                f"optimizer={self.optimizer!r} bounds the effective step size of a prediction's error (the paper's "
                "Algorithm 2): the critic has one, the actor does not (its step, ∇log π scaled by δ, would go "
                "unbounded and diverges within tens of steps on Pendulum). Use it with StreamQ, StreamSARSA or "
                "StreamTD; Stream AC uses ObGD or AdaptiveObGD"
            )
        self.policy = policy.to(self.device)
        gaussian = isinstance(self.action_space, spaces.Box)
        self._action_dim = int(np.prod(self.action_space.shape or (1,)))
        if self.action_draws is None:
            self.action_draws = ActionDraws(self.rng, self._action_dim, gaussian)
        else:  # loaded: one generator for both (a save pickles the attributes one by one)
            self.rng = self.action_draws.rng

    def _make_learner(self, backend: str) -> tuple[ACLearner, str]:
        assert self.action_draws is not None
        return make_ac_learner(self.policy, self.gamma, self.entropy_coef, self.action_draws, backend)

    def _stream_step(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.learner.act(obs)  # A ~ π(·|S, θ): unclipped for the update, clipped for the env

    def _stream_update(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: float,
        next_obs: np.ndarray,
        terminated: bool,
        done: bool,
        new_obs: np.ndarray,
    ) -> None:
        # δ = R + γ v̂(S′) − v̂(S); z_w ← γλz_w + ∇v̂(S); z_θ ← γλz_θ + ∇(log π(A|S) + τ sign(δ) H); ObGD on both;
        # then A′ ~ π(·|new_obs) is prepared with the new weights
        info = self.learner.update_and_act(obs, action, reward, next_obs, terminated, done, new_obs)
        if not is_finite(info.delta, info.trace_norm):
            self._raise_divergence(info.delta, info.trace_norm)
        self._n_updates += 1
        if self.overshoot_info:
            self._count_overshoot(info.delta, self._td_error(obs, reward, next_obs, terminated))

    @torch.no_grad()
    def _td_error(self, obs: np.ndarray, reward: float, next_obs: np.ndarray, terminated: bool) -> float:
        """``δ = R + γ v̂(S′) − v̂(S)`` with the current weights."""
        critic_value = self.policy.critic_value
        v_next = 0.0 if terminated else float(critic_value(torch.as_tensor(next_obs, device=self.device)))
        return reward + self.gamma * v_next - float(critic_value(torch.as_tensor(obs, device=self.device)))

    def _record_step_statistics(self, means: dict[str, float]) -> None:
        if isinstance(self.action_space, spaces.Box) and "entropy" in means:
            # H = Σ_i (½ + ½ log 2π + log σ_i): the geometric mean of σ follows from the mean entropy
            log_std = means["entropy"] / self._action_dim - 0.5 * (1.0 + math.log(2.0 * math.pi))
            self.logger.record("train/std", math.exp(log_std))
        super()._record_step_statistics(means)
