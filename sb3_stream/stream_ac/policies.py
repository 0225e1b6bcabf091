"""Policies of Stream AC(λ): separate LayerNorm actor and critic networks on SB3's ActorCriticPolicy."""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3.common.distributions import CategoricalDistribution, DiagGaussianDistribution, Distribution
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, FlattenExtractor
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.common.utils import ConstantSchedule
from torch import nn

from sb3_stream.common.init import lecun_init_, sparse_init_
from sb3_stream.common.layers import LayerNormLeakyReLU, LeakyReLU
from sb3_stream.common.optim import ObGD
from sb3_stream.common.policies import NormalizedInputPolicy
from sb3_stream.common.torch_layers import with_layer_norm_switch
from sb3_stream.common.utils import DivergenceError


class SoftplusGaussianDistribution(DiagGaussianDistribution):
    """
    Diagonal Gaussian whose standard deviation comes from a softplus head (the paper's appendix F):
    ``σ = softplus(x)``, linear for ``x > 20``. Sampling is unclipped; SB3's ``predict`` clips the action
    to the action space only for the environment.

    :param action_dim: dimension of the action space
    """

    def proba_distribution_from_std(
        self, mean_actions: torch.Tensor, std: torch.Tensor
    ) -> SoftplusGaussianDistribution:
        """Create the distribution ``N(mean_actions, diag(std²))``."""
        self.distribution = torch.distributions.Normal(mean_actions, std, validate_args=False)
        return self


class StreamACPolicy(NormalizedInputPolicy, ActorCriticPolicy):
    """
    Actor-critic policy of Stream AC(λ): Welford observation normalization as the first, non-trainable
    stage (``obs_normalizer``, shared by both networks), then separate actor and critic MLPs (default
    128×128) with LayerNorm before each LeakyReLU, a Gaussian head (mean + softplus std) for Box actions
    or a softmax head for Discrete actions, SparseInit, and a two-group stream optimizer (group 0 =
    actor with ``actor_kappa``, group 1 = critic with ``critic_kappa``).

    Every SB3 entry point (``predict``, ``forward``, ``get_distribution``, ``predict_values``,
    ``evaluate_actions``) takes the environment's own observations; :meth:`actor_distribution` and
    :meth:`critic_value` take network inputs (normalized observations, as the learn loop has them).

    :param observation_space: observation space
    :param action_space: action space (Box or Discrete)
    :param lr_schedule: step-size schedule (``lr_schedule(1)`` is α)
    :param net_arch: hidden layers, a list (same for both) or ``dict(pi=[...], vf=[...])``
    :param activation_fn: hidden activation; default ``LayerNormLeakyReLU`` (``LeakyReLU`` when
        ``layer_norm=False``)
    :param layer_norm: use LayerNorm before the LeakyReLUs (ignored when ``activation_fn`` is given)
    :param sparse_init: SparseInit with ``sparsity`` (else dense LeCun-uniform); biases start at 0
    :param sparsity: fraction of zero weights per output unit
    :param actor_kappa: κ of the actor's overshooting bound
    :param critic_kappa: κ of the critic's overshooting bound
    :param features_extractor_class: features extractor (one per network; never shared)
    :param features_extractor_kwargs: keyword arguments of the features extractor
    :param share_features_extractor: must be False (Stream AC keeps the networks separate)
    :param normalize_images: divide image observations by 255 (off: the paper normalizes observations
        with running statistics instead)
    :param optimizer_class: stream optimizer class (``ObGD`` by default)
    :param optimizer_kwargs: its keyword arguments (γ, λ, ...)
    :param ortho_init: must be False (SparseInit / LeCun initialization is used)
    :param normalize_observations: Welford observation normalization (else the inputs are used as they are)
    :param time_feature: the last observation entry is the time feature ``t/T − ½`` (never normalized)
    :param obs_statistics: ``"per_entry"`` (one mean and variance per observation entry) or ``"per_frame"``
        (observations stacking frames along their first axis: one per pixel, each frame normalized once as it
        arrives; see :class:`~sb3_stream.common.normalize.ObservationNormalizer`)
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] | None = None,
        layer_norm: bool = True,
        sparse_init: bool = True,
        sparsity: float = 0.9,
        actor_kappa: float = 3.0,
        critic_kappa: float = 2.0,
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        share_features_extractor: bool = False,
        normalize_images: bool = False,
        optimizer_class: type[torch.optim.Optimizer] = ObGD,
        optimizer_kwargs: dict[str, Any] | None = None,
        ortho_init: bool = False,
        normalize_observations: bool = True,
        time_feature: bool = False,
        obs_statistics: str = "per_entry",
        **kwargs: Any,
    ) -> None:
        if share_features_extractor:
            raise ValueError(
                "StreamACPolicy needs separate actor and critic networks (share_features_extractor=False): "
                "both are updated with their own ObGD bound"
            )
        if ortho_init:
            raise ValueError("StreamACPolicy initializes with SparseInit / LeCun; ortho_init=True is not accepted")
        if kwargs.get("use_sde"):
            raise ValueError("StreamACPolicy does not support gSDE (use_sde=True)")
        kwargs.pop("use_sde", None)
        if not isinstance(action_space, (spaces.Box, spaces.Discrete)):
            raise ValueError(f"StreamACPolicy supports Box and Discrete action spaces, not {action_space}")
        self.layer_norm = layer_norm
        self.sparse_init = sparse_init
        self.sparsity = sparsity
        self.actor_kappa = actor_kappa
        self.critic_kappa = critic_kappa
        if activation_fn is None:
            activation_fn = LayerNormLeakyReLU if layer_norm else LeakyReLU
        if net_arch is None:
            net_arch = dict(pi=[128, 128], vf=[128, 128])
        features_extractor_kwargs = with_layer_norm_switch(
            features_extractor_class, features_extractor_kwargs, layer_norm
        )
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=net_arch,
            activation_fn=activation_fn,
            ortho_init=False,
            features_extractor_class=features_extractor_class,
            features_extractor_kwargs=features_extractor_kwargs,
            share_features_extractor=False,
            normalize_images=normalize_images,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            **kwargs,
        )
        self._build_normalizer(normalize_observations, time_feature, obs_statistics)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        for key in ("use_sde", "log_std_init", "squash_output", "full_std", "use_expln"):
            data.pop(key, None)
        data.update(
            # the current step size, so that a policy saved alone rebuilds its optimizer (SB3's dummy is 0)
            lr_schedule=ConstantSchedule(float(self.optimizer.param_groups[0]["lr"])),
            layer_norm=self.layer_norm,
            sparse_init=self.sparse_init,
            sparsity=self.sparsity,
            actor_kappa=self.actor_kappa,
            critic_kappa=self.critic_kappa,
            **self._normalizer_constructor_parameters(),
        )
        return data

    def _build(self, lr_schedule: Schedule) -> None:
        self._build_mlp_extractor()
        latent_pi = self.mlp_extractor.latent_dim_pi
        if isinstance(self.action_space, spaces.Box):
            action_dim = int(self.action_space.shape[0]) if self.action_space.shape else 1
            self.action_dist = SoftplusGaussianDistribution(action_dim)
            #: Gaussian mean head
            self.action_net = nn.Linear(latent_pi, action_dim)
            #: standard deviation head, σ = softplus(std_net(h))
            self.std_net = nn.Linear(latent_pi, action_dim)
        else:
            assert isinstance(self.action_dist, CategoricalDistribution)
            assert isinstance(self.action_space, spaces.Discrete)
            #: softmax logits head
            self.action_net = nn.Linear(latent_pi, int(self.action_space.n))
        self.value_net = nn.Linear(self.mlp_extractor.latent_dim_vf, 1)

        if self.sparse_init:
            sparse_init_(self, self.sparsity)
        else:
            lecun_init_(self)

        self.optimizer = self.optimizer_class(  # type: ignore[call-arg]
            [
                {"params": self.actor_parameters(), "kappa": self.actor_kappa},
                {"params": self.critic_parameters(), "kappa": self.critic_kappa},
            ],
            lr=lr_schedule(1),
            **self.optimizer_kwargs,
        )

    def actor_parameters(self) -> list[nn.Parameter]:
        """Parameters θ of the policy network π (features extractor, hidden layers, heads)."""
        modules: list[nn.Module] = [self.pi_features_extractor, self.mlp_extractor.policy_net, self.action_net]
        if hasattr(self, "std_net"):
            modules.append(self.std_net)
        return [p for m in modules for p in m.parameters()]

    def critic_parameters(self) -> list[nn.Parameter]:
        """Parameters w of the state-value network v̂."""
        modules = [self.vf_features_extractor, self.mlp_extractor.value_net, self.value_net]
        return [p for m in modules for p in m.parameters()]

    # ------------------------------------------------------------------ observations → networks
    def extract_features(  # type: ignore[override]
        self, obs: PyTorchObs, features_extractor: BaseFeaturesExtractor | None = None
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """Normalize the observations, then SB3's feature extraction (``forward``, ``evaluate_actions``)."""
        return super().extract_features(self.obs_normalizer(obs), features_extractor)  # type: ignore[arg-type]

    def get_distribution(self, obs: PyTorchObs) -> Distribution:
        """π(·|S) for a batch of the environment's own observations."""
        return self.actor_distribution(self.obs_normalizer(obs))  # type: ignore[arg-type]

    def predict_values(self, obs: PyTorchObs) -> torch.Tensor:
        """v̂(S) for a batch of the environment's own observations, shape ``(batch, 1)``."""
        return self.critic_value(self.obs_normalizer(obs))  # type: ignore[arg-type]

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> torch.Tensor:
        actions = super()._predict(observation, deterministic)
        if not bool(torch.isfinite(actions).all()):  # (before predict clips an infinite mean to the bounds)
            raise DivergenceError(
                "The policy's actions are not finite (NaN or Inf weights, from a diverged training run): it cannot "
                "act. Load an earlier checkpoint, or retrain with a smaller step size."
            )
        return actions

    def actor_distribution(self, x: torch.Tensor) -> Distribution:
        """π(·|S) from network inputs ``x`` (normalized observations)."""
        return super().get_distribution(x)

    def critic_value(self, x: torch.Tensor) -> torch.Tensor:
        """v̂(S) from network inputs ``x`` (normalized observations), shape ``(batch, 1)``."""
        return super().predict_values(x)

    def _get_action_dist_from_latent(self, latent_pi: torch.Tensor) -> Distribution:
        if isinstance(self.action_dist, SoftplusGaussianDistribution):
            mean = self.action_net(latent_pi)
            std = F.softplus(self.std_net(latent_pi), beta=1.0, threshold=20.0)
            return self.action_dist.proba_distribution_from_std(mean, std)
        return self.action_dist.proba_distribution(action_logits=self.action_net(latent_pi))


MlpPolicy = StreamACPolicy


class CnnPolicy(StreamACPolicy):
    """Stream AC policy for MinAtar-style pixel inputs (``MinAtarCNN`` features, one FC 128 layer)."""

    def __init__(
        self, observation_space: spaces.Space, action_space: spaces.Space, lr_schedule: Schedule, **kwargs: Any
    ):
        from sb3_stream.common.torch_layers import AtariCNN, MinAtarCNN

        if "features_extractor_class" not in kwargs:
            shape = getattr(observation_space, "shape", ())
            kwargs["features_extractor_class"] = AtariCNN if tuple(shape[-2:]) == (84, 84) else MinAtarCNN
        kwargs.setdefault("net_arch", dict(pi=[128], vf=[128]))
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)
