"""Policies of the offline algorithms: SB3's TD3/SAC policies with an ensemble critic,
observation normalisation carried into ``predict``, plus IQL's policy with a V network.

Observation normalisation (TD3+BC's recipe): the policy holds the dataset's
per-dimension ``obs_mean`` / ``obs_std`` as buffers (so they are saved with the
weights). Training code normalises sampled batches once with ``normalize_obs``;
``predict`` normalises the raw env observation before the actor sees it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.torch_layers import (
    BaseFeaturesExtractor,
    FlattenExtractor,
    get_actor_critic_arch,
)
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.sac.policies import SACPolicy
from stable_baselines3.td3.policies import TD3Policy
from torch import nn

from sb3_active.offline.networks import EnsembleCritic, EnsembleMLP, GaussianActor, SquashedGaussianActor


def default_optimizer_kwargs(
    optimizer_class: type[th.optim.Optimizer], kwargs: dict[str, Any] | None
) -> dict[str, Any]:
    """Adam defaults to its fused kernel (one kernel for all parameters) unless told otherwise."""
    if kwargs is not None:
        return kwargs
    if optimizer_class in (th.optim.Adam, th.optim.AdamW):
        return {"fused": True}
    return {}


class ObservationNormalizer:
    """Mixin: ``obs_mean`` / ``obs_std`` buffers and the normalisation applied in ``predict``."""

    normalize_observations: bool
    obs_mean: th.Tensor
    obs_std: th.Tensor

    def _init_normalizer(self, observation_space: spaces.Space, normalize_observations: bool) -> None:
        obs_dim = int(np.prod(observation_space.shape))  # type: ignore[arg-type]
        self.normalize_observations = normalize_observations
        self.register_buffer("obs_mean", th.zeros(obs_dim))  # type: ignore[attr-defined]
        self.register_buffer("obs_std", th.ones(obs_dim))  # type: ignore[attr-defined]
        # 1.0 once set from a dataset (saved with the weights, so ``load`` keeps it)
        self.register_buffer("obs_stats_set", th.zeros(()))  # type: ignore[attr-defined]

    def set_observation_statistics(self, mean: np.ndarray, std: np.ndarray) -> None:
        """Store the dataset's ``(obs_dim,)`` mean and std (std already floored)."""
        with th.no_grad():
            self.obs_mean.copy_(th.as_tensor(mean, dtype=th.float32).reshape(-1))
            self.obs_std.copy_(th.as_tensor(std, dtype=th.float32).reshape(-1))
            self.obs_stats_set.fill_(1.0)

    def normalize_obs(self, obs: th.Tensor) -> th.Tensor:
        """``(obs - mean) / std`` if normalisation is on, else ``obs`` unchanged."""
        if not self.normalize_observations:
            return obs
        return (obs - self.obs_mean) / self.obs_std

    def _normalized_predict_input(self, observation: PyTorchObs) -> PyTorchObs:
        if not self.normalize_observations:
            return observation
        assert isinstance(observation, th.Tensor)
        return self.normalize_obs(observation.float().reshape(observation.shape[0], -1))


class OfflineTD3Policy(ObservationNormalizer, TD3Policy):
    """TD3 policy (deterministic ``tanh`` actor + target) with an ``EnsembleCritic``.

    :param critic_layer_norm: LayerNorm in the critic's hidden layers (ReBRAC)
    :param normalize_observations: normalise observations with the dataset statistics
    :param critic_precision: matrix-product dtype of the critics' hidden layers:
        ``"float32"`` (default: the same numbers on every machine), ``"bfloat16"``, or
        ``"auto"`` (bfloat16 on CPUs that multiply it in hardware, else float32: up to 2-3x
        faster pretraining for CQL/Cal-QL/ReBRAC/AWAC, results then depend on the CPU);
        see ``networks.EnsembleMLP``
    Other parameters: see SB3's ``TD3Policy`` (``net_arch`` defaults to ``[256, 256]``).
    """

    critic: EnsembleCritic  # type: ignore[assignment]
    critic_target: EnsembleCritic  # type: ignore[assignment]

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        n_critics: int = 2,
        share_features_extractor: bool = False,
        critic_layer_norm: bool = False,
        normalize_observations: bool = False,
        critic_precision: str = "float32",
    ) -> None:
        self.critic_layer_norm = critic_layer_norm  # read by make_critic during TD3Policy._build
        self.critic_precision = critic_precision
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=[256, 256] if net_arch is None else net_arch,
            activation_fn=activation_fn,
            features_extractor_class=features_extractor_class,
            features_extractor_kwargs=features_extractor_kwargs,
            normalize_images=normalize_images,
            optimizer_class=optimizer_class,
            optimizer_kwargs=default_optimizer_kwargs(optimizer_class, optimizer_kwargs),
            n_critics=n_critics,
            share_features_extractor=share_features_extractor,
        )
        self._init_normalizer(observation_space, normalize_observations)

    def make_critic(self, features_extractor: BaseFeaturesExtractor | None = None) -> EnsembleCritic:  # type: ignore[override]
        critic_kwargs = self._update_features_extractor(self.critic_kwargs, features_extractor)
        return EnsembleCritic(
            **critic_kwargs, layer_norm=self.critic_layer_norm, precision=self.critic_precision
        ).to(self.device)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            critic_layer_norm=self.critic_layer_norm, normalize_observations=self.normalize_observations
        )
        return data

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self.actor(self._normalized_predict_input(observation))


class OfflineSACPolicy(ObservationNormalizer, SACPolicy):
    """SAC policy (``tanh``-Gaussian actor) with an ``EnsembleCritic`` (CQL, Cal-QL).

    :param normalize_observations: normalise observations with the dataset statistics
    :param critic_precision: see ``OfflineTD3Policy``
    Other parameters: see SB3's ``SACPolicy`` (``use_sde`` is not supported).
    """

    critic: EnsembleCritic  # type: ignore[assignment]
    critic_target: EnsembleCritic  # type: ignore[assignment]

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        use_sde: bool = False,
        log_std_init: float = -3,
        use_expln: bool = False,
        clip_mean: float = 2.0,
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        n_critics: int = 2,
        share_features_extractor: bool = False,
        normalize_observations: bool = False,
        critic_precision: str = "float32",
    ) -> None:
        self.critic_precision = critic_precision
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=net_arch,
            activation_fn=activation_fn,
            use_sde=use_sde,
            log_std_init=log_std_init,
            use_expln=use_expln,
            clip_mean=clip_mean,
            features_extractor_class=features_extractor_class,
            features_extractor_kwargs=features_extractor_kwargs,
            normalize_images=normalize_images,
            optimizer_class=optimizer_class,
            optimizer_kwargs=default_optimizer_kwargs(optimizer_class, optimizer_kwargs),
            n_critics=n_critics,
            share_features_extractor=share_features_extractor,
        )
        self._init_normalizer(observation_space, normalize_observations)

    def make_actor(self, features_extractor: BaseFeaturesExtractor | None = None) -> SquashedGaussianActor:  # type: ignore[override]
        actor_kwargs = self._update_features_extractor(self.actor_kwargs, features_extractor)
        return SquashedGaussianActor(**actor_kwargs).to(self.device)

    def make_critic(self, features_extractor: BaseFeaturesExtractor | None = None) -> EnsembleCritic:  # type: ignore[override]
        critic_kwargs = self._update_features_extractor(self.critic_kwargs, features_extractor)
        return EnsembleCritic(**critic_kwargs, precision=self.critic_precision).to(self.device)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            normalize_observations=self.normalize_observations, critic_precision=self.critic_precision
        )
        return data

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self.actor(self._normalized_predict_input(observation), deterministic)


class GaussianSACPolicy(OfflineSACPolicy):
    """SAC-style policy whose actor is d3rlpy's non-squashed ``GaussianActor`` (AWAC).

    :param log_std_min: lower clamp of the state-independent ``log_std`` (AWAC: -6)
    :param log_std_max: upper clamp (AWAC: 0)
    """

    def __init__(
        self, *args: Any, log_std_min: float = -6.0, log_std_max: float = 0.0, **kwargs: Any
    ) -> None:
        self.log_std_min = log_std_min
        self.log_std_max = log_std_max
        super().__init__(*args, **kwargs)

    def make_actor(self, features_extractor: BaseFeaturesExtractor | None = None) -> GaussianActor:  # type: ignore[override]
        kwargs = self._update_features_extractor(self.net_args, features_extractor)
        return GaussianActor(**kwargs, log_std_min=self.log_std_min, log_std_max=self.log_std_max).to(
            self.device
        )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(log_std_min=self.log_std_min, log_std_max=self.log_std_max)
        return data


class IQLPolicy(ObservationNormalizer, BasePolicy):
    """IQL's networks: Gaussian actor ``pi(a|s)``, ensemble ``Q_i(s, a)`` (+ target) and ``V(s)``
    (a one-member ``EnsembleMLP``: ``value_net(obs)`` is ``(1, batch, 1)``).

    ``critic.optimizer`` trains Q and V together (as d3rlpy does); ``actor.optimizer``
    trains the policy.

    :param net_arch: hidden sizes, a list (shared) or ``dict(pi=[...], qf=[...])``;
        V uses the ``qf`` sizes
    :param log_std_min: lower clamp of the actor's ``log_std`` (d3rlpy: -5)
    :param log_std_max: upper clamp (d3rlpy: 2)
    :param normalize_observations: normalise observations with the dataset statistics
    :param critic_precision: see ``OfflineTD3Policy`` (applies to Q and V)
    """

    actor: GaussianActor
    critic: EnsembleCritic
    critic_target: EnsembleCritic
    value_net: EnsembleMLP

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        n_critics: int = 2,
        log_std_min: float = -5.0,
        log_std_max: float = 2.0,
        normalize_observations: bool = False,
        critic_precision: str = "float32",
    ) -> None:
        self.critic_precision = critic_precision
        super().__init__(
            observation_space,
            action_space,
            features_extractor_class,
            features_extractor_kwargs,
            optimizer_class=optimizer_class,
            optimizer_kwargs=default_optimizer_kwargs(optimizer_class, optimizer_kwargs),
            squash_output=True,
            normalize_images=normalize_images,
        )
        self._init_normalizer(observation_space, normalize_observations)
        if net_arch is None:
            net_arch = [256, 256]
        actor_arch, critic_arch = get_actor_critic_arch(net_arch)
        self.net_arch = net_arch
        self.activation_fn = activation_fn
        self.n_critics = n_critics
        self.log_std_min = log_std_min
        self.log_std_max = log_std_max
        self.actor_arch, self.critic_arch = actor_arch, critic_arch
        self._build(lr_schedule)

    def _net_kwargs(self, arch: list[int]) -> dict[str, Any]:
        features_extractor = self.make_features_extractor()
        return {
            "observation_space": self.observation_space,
            "action_space": self.action_space,
            "net_arch": arch,
            "features_extractor": features_extractor,
            "features_dim": features_extractor.features_dim,
            "activation_fn": self.activation_fn,
            "normalize_images": self.normalize_images,
        }

    def _build(self, lr_schedule: Schedule) -> None:
        self.actor = GaussianActor(
            **self._net_kwargs(self.actor_arch), log_std_min=self.log_std_min, log_std_max=self.log_std_max
        )
        critic_kwargs = {"n_critics": self.n_critics, "precision": self.critic_precision}
        self.critic = EnsembleCritic(**self._net_kwargs(self.critic_arch), **critic_kwargs)
        self.critic_target = EnsembleCritic(**self._net_kwargs(self.critic_arch), **critic_kwargs)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.set_training_mode(False)
        obs_dim = int(np.prod(self.observation_space.shape))  # type: ignore[arg-type]
        self.value_net = EnsembleMLP(
            1, obs_dim, 1, self.critic_arch, self.activation_fn, precision=self.critic_precision
        )
        self.actor.optimizer = self.optimizer_class(  # type: ignore[call-arg]
            self.actor.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs
        )
        self.critic.optimizer = self.optimizer_class(  # type: ignore[call-arg]
            [*self.critic.parameters(), *self.value_net.parameters()],
            lr=lr_schedule(1),
            **self.optimizer_kwargs,
        )
        self.to(self.device)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            {
                "net_arch": self.net_arch,
                "activation_fn": self.activation_fn,
                "n_critics": self.n_critics,
                "log_std_min": self.log_std_min,
                "log_std_max": self.log_std_max,
                "normalize_observations": self.normalize_observations,
                "critic_precision": self.critic_precision,
                "lr_schedule": self._dummy_schedule,
                "optimizer_class": self.optimizer_class,
                "optimizer_kwargs": self.optimizer_kwargs,
                "features_extractor_class": self.features_extractor_class,
                "features_extractor_kwargs": self.features_extractor_kwargs,
            }
        )
        return data

    def forward(self, obs: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self.actor(self._normalized_predict_input(observation), deterministic)

    def set_training_mode(self, mode: bool) -> None:
        self.actor.set_training_mode(mode)
        self.critic.set_training_mode(mode)
        self.value_net.train(mode)
        self.training = mode
