"""Stream AC(λ): the streaming actor-critic of the stream-x paper (Algorithm 7, appendix E)."""

from __future__ import annotations

import math
from typing import Any, ClassVar, TypeVar, cast

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule

from sb3_stream.common.base import StreamAlgorithm, sign
from sb3_stream.common.learner import ACLearner, ACUpdateInfo
from sb3_stream.common.learners import StepGuard, all_finite, select_learner
from sb3_stream.common.optim import StreamOptimizer
from sb3_stream.common.utils import DivergenceError
from sb3_stream.stream_ac.policies import CnnPolicy, MlpPolicy, StreamACPolicy

SelfStreamAC = TypeVar("SelfStreamAC", bound="StreamAC")

#: actions whose standard draws are taken from the generator at once
_DRAW_BLOCK = 256

#: per-update statistics logged as ``train/<key>`` (means between two log dumps)
_STATISTICS = (
    "abs_td_error",
    "entropy",
    "actor_scaled_fraction",
    "actor_step_scale",
    "critic_scaled_fraction",
    "critic_step_scale",
)


class AutogradACLearner(ACLearner):
    """
    The reference Stream AC(λ) update with PyTorch autograd; works for any ``StreamACPolicy``
    (any features extractor, activation or architecture).

    :param policy: the actor-critic policy; its ``optimizer`` is the stream optimizer (group 0 actor,
        group 1 critic)
    :param gamma: discount factor γ
    :param entropy_coef: entropy coefficient τ
    """

    backend: ClassVar[str] = "autograd"

    def __init__(self, policy: StreamACPolicy, gamma: float, entropy_coef: float) -> None:
        self.policy = policy
        self.optimizer = cast(StreamOptimizer, policy.optimizer)
        self.gamma = gamma
        self.entropy_coef = entropy_coef
        self.continuous = isinstance(policy.action_space, spaces.Box)
        self.device = policy.device
        self._guard = StepGuard(policy.optimizer)
        #: (observation, weights version, π(·|S)) from the last update's output check, reused by act()
        self._checked: tuple[np.ndarray, int, Any] | None = None

    def _tensor(self, obs: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(obs, device=self.device)

    def _weights_version(self) -> int:
        return sum(p._version for p in self._guard.params)

    def act(self, obs: np.ndarray, noise: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            checked = self._checked
            if checked is not None and checked[0] is obs and checked[1] == self._weights_version():
                dist: Any = checked[2]  # computed by the last update's output check, with these weights
            else:
                try:
                    dist = self.policy.actor_distribution(self._tensor(obs)).distribution
                except ValueError as error:  # torch's distribution check: the policy outputs are not finite
                    raise DivergenceError(f"The policy's outputs on the observation are not finite: {error}") from None
            self._checked = None
            if self.continuous:
                action = dist.mean[0] + dist.stddev[0] * torch.as_tensor(noise, dtype=dist.mean.dtype)
                return action.cpu().numpy()
            cdf = dist.probs[0].cumsum(0)
            index = int(torch.searchsorted(cdf, torch.tensor([float(noise[0])], dtype=cdf.dtype), right=True))
            return np.array(min(index, cdf.numel() - 1), dtype=np.int64)

    def update(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: float,
        next_obs: np.ndarray,
        terminated: bool,
        reset: bool,
        next_act_obs: np.ndarray | None = None,
    ) -> ACUpdateInfo:
        policy, S = self.policy, self._tensor(obs)
        with torch.no_grad():
            v_next = 0.0 if terminated else float(policy.critic_value(self._tensor(next_obs)))
        v = policy.critic_value(S).sum()  # v̂(S, w)
        delta = reward + self.gamma * v_next - float(v.detach())  # δ = R + γ v̂(S′) − v̂(S)
        try:
            dist = policy.actor_distribution(S)
        except ValueError:  # torch's distribution check: the policy outputs are not finite
            return ACUpdateInfo(math.nan, math.nan, math.nan, math.nan, math.nan)
        A = torch.as_tensor(action, device=self.device)[None]
        log_prob = dist.log_prob(A).sum()  # log π(A|S, θ)
        entropy = cast(torch.Tensor, dist.entropy()).sum()  # H(π(·|S, θ))
        entropy_value = float(entropy.detach())
        if not math.isfinite(float(log_prob.detach()) + entropy_value):
            return ACUpdateInfo(math.nan, entropy_value, math.nan, math.nan, math.nan)
        # One backward: the actor and critic share no parameters, so p.grad holds ∇_w v̂(S) for the
        # critic and ∇_θ(log π(A|S) + τ sign(δ) H) for the actor.
        self.policy.optimizer.zero_grad(set_to_none=True)
        (v + log_prob + self.entropy_coef * sign(delta) * entropy).backward()
        if not math.isfinite(delta):
            return ACUpdateInfo(delta, entropy_value, math.nan, math.nan, math.nan)
        # z ← γλz + ∇…; w ← w + α_eff δ z (ObGD with κ_π for θ, κ_v for w); z ← 0 at episode end
        self._guard.save()
        self.optimizer.step(delta, reset=reset)
        scales, norms = self.optimizer.last_step_scale, self.optimizer.last_trace_norm
        trace_norm = norms[0] + norms[1]
        if not (math.isfinite(trace_norm) and self._guard.finite() and self._outputs_finite(next_act_obs)):
            self._guard.restore()  # a non-finite weight, trace or output: nothing of this step remains
            return ACUpdateInfo(delta, entropy_value, math.nan, math.nan, math.inf)
        return ACUpdateInfo(delta, entropy_value, scales[0], scales[1], trace_norm)

    def undo_last_update(self) -> bool:
        return self._guard.restore()

    def _outputs_finite(self, obs: np.ndarray | None) -> bool:
        """
        Whether v̂ and π(·|S) with the new weights are finite on the next observation acted on (the distribution
        is kept for the next :meth:`act` on that observation, while the weights stay as they are).
        """
        if obs is None:
            return True
        with torch.no_grad():
            x = self._tensor(obs)
            try:
                dist: Any = self.policy.actor_distribution(x).distribution
            except ValueError:  # torch's distribution check on non-finite parameters
                return False
            params = (dist.mean, dist.stddev) if self.continuous else (dist.probs,)
            if not all_finite([*params, self.policy.critic_value(x)]):
                return False
        self._checked = (obs, self._weights_version(), dist)
        return True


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
    backend does both in one kernel call); its standard draws come from ``rng`` (saved with the model), the
    k-th draw serving the k-th action.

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
        #: the draws of the next action (made after the last update; saved with the model)
        self._pending_noise: np.ndarray | None = None
        #: a block of draws taken from ``rng`` and the index of the next unused row (saved with the model)
        self._draw_block: np.ndarray | None = None
        self._draw_index = 0
        #: the next action prepared by the learner for the observation ``_pending_obs`` (not saved)
        self._pending_action: tuple[np.ndarray, np.ndarray] | None = None
        self._pending_obs: np.ndarray | None = None
        #: the prepared action is known to be valid (prepared in this learn() call, no callback since)
        self._pending_trusted = False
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
        self.policy = policy.to(self.device)
        self._continuous = isinstance(self.action_space, spaces.Box)
        if self._continuous:
            assert isinstance(self.action_space, spaces.Box)
            self._action_dim = int(np.prod(self.action_space.shape))
            self._action_low: np.ndarray | None = self.action_space.low.astype(np.float32)
            self._action_high: np.ndarray | None = self.action_space.high.astype(np.float32)
        else:
            self._action_dim = 1
            self._action_low = self._action_high = None

    def _make_learner(self, backend: str) -> tuple[ACLearner, str]:
        policy, gamma, tau = self.policy, self.gamma, self.entropy_coef
        return select_learner(
            backend,
            lambda fused: fused.make_fused_ac_learner(policy, policy.optimizer, gamma, tau),
            lambda: AutogradACLearner(policy, gamma, tau),
        )

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_pending_action", "_pending_obs", "_pending_trusted"]

    def _draw(self) -> np.ndarray:
        """
        The standard draws of one action: ε ~ N(0, I) (Gaussian) or u ~ U[0, 1) (softmax). They are
        taken from ``rng`` in blocks of ``_DRAW_BLOCK`` actions (the same numbers, in the same order, as
        one call per action); the rest of a block is saved with the model.
        """
        block, i = self._draw_block, self._draw_index
        if block is None or i >= block.shape[0]:
            shape = (_DRAW_BLOCK, self._action_dim)
            block = self._draw_block = self.rng.standard_normal(shape) if self._continuous else self.rng.random(shape)
            i = 0
        self._draw_index = i + 1
        return block[i]

    def _stream_step(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # A ~ π(·|S, θ), unclipped for the update and clipped for the env. Each step's draws are made
        # right after the previous update (so one learner call can also sample the action); the k-th
        # draw of ``rng`` always serves the k-th action, across learn() calls and save / load.
        pending = self._pending_action
        if pending is not None and obs is self._pending_obs and self.learner.prepared(obs, self._pending_trusted):
            self._pending_action = self._pending_obs = self._pending_noise = None
            return pending
        noise = self._pending_noise if self._pending_noise is not None else self._draw()
        self._pending_action = self._pending_obs = self._pending_noise = None
        if self._action_low is not None and self._action_high is not None:
            action, env_action = self.learner.act_clipped(obs, noise, self._action_low, self._action_high)
            if not math.isfinite(float(action.sum())):
                raise DivergenceError(
                    f"{type(self).__name__} diverged at step {self.num_timesteps}: the policy's action is not finite "
                    f"({action!r}); the last update left weights whose outputs are NaN / Inf"
                )
            return action, env_action
        action = self.learner.act(obs, noise)
        return action, action[None]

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
        noise = self._draw()  # for the next action (on ``new_obs``)
        learner = self.learner
        learner.fixed_hyperparameters = self._steps_unobserved and self._constant_lr
        info, next_action, next_env_action = learner.update_and_act(
            obs, action, reward, next_obs, terminated, done, new_obs, noise, self._action_low, self._action_high
        )
        delta, entropy, actor_scale, critic_scale, trace_norm = info
        if not (math.isfinite(delta) and math.isfinite(trace_norm)):
            self._raise_divergence(delta, trace_norm)
        self._pending_noise, self._pending_obs = noise, new_obs
        if next_action is not None:
            self._pending_action = (next_action, next_env_action)  # type: ignore[assignment]
            # with no callback in this learn() call, nothing can write the weights before the next step
            self._pending_trusted = self._steps_unobserved
        self._n_updates += 1
        if not learner.accumulates_statistics:
            self._step_stats.add_row(
                _STATISTICS,
                (abs(delta), entropy, float(actor_scale < 1.0), actor_scale, float(critic_scale < 1.0), critic_scale),
            )

    def _collect_learner_statistics(self) -> None:
        """Move the sums kept by the learner (fused kernels) into the step statistics."""
        if self.learner is not None and self.learner.accumulates_statistics:
            count, sums = self.learner.pop_statistics()
            if count:
                self._step_stats.add_sums(_STATISTICS, count, sums)

    def _retire_learner(self) -> None:
        self._collect_learner_statistics()
        super()._retire_learner()

    def _record_step_statistics(self) -> None:
        self._collect_learner_statistics()
        means = self._step_stats.means()
        if self._continuous and "entropy" in means:
            # H = Σ_i (½ + ½ log 2π + log σ_i): the geometric mean of σ follows from the mean entropy
            log_std = means["entropy"] / self._action_dim - 0.5 * (1.0 + math.log(2.0 * math.pi))
            self.logger.record("train/std", math.exp(log_std))
        super()._record_step_statistics()

    def learn(
        self: SelfStreamAC,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int | None = 10,
        tb_log_name: str = "StreamAC",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfStreamAC:
        try:
            return super().learn(
                total_timesteps=total_timesteps,
                callback=callback,
                log_interval=log_interval,
                tb_log_name=tb_log_name,
                reset_num_timesteps=reset_num_timesteps,
                progress_bar=progress_bar,
            )
        finally:
            self._pending_trusted = False  # user code may write the weights before the next learn()
