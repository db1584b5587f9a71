"""A policy's deterministic action as a flat chain of torch functions: the arithmetic of
``policy._predict(obs, deterministic=True)``, bit for bit, without its per-call dispatch.

At the widths the online stage trains (2×64), one action is a few microseconds of arithmetic, and
``_predict`` spends several times that around it: an ``nn.Module`` call per layer (hook checks, dispatch), SB3's
observation preprocessing and features extractor, and for SAC-style actors a ``torch.distributions.Normal``
built only to take its mean (issue 22: an evaluation transition cost 3–5× a bare environment step).
:func:`deterministic_head` returns the same torch functions applied to the same tensors in the same order, so the
action is the same to the last bit; it is built only for the policy classes whose ``_predict`` it knows exactly,
and ``None`` otherwise (the caller then uses ``_predict`` itself):

* SB3's ``SACPolicy`` (SAC) and ``TD3Policy`` (TD3, DDPG) and sb3-contrib's ``TQCPolicy``, with their own
  ``Actor`` classes (CrossQ's actor has batch renormalisation: not known);
* the offline algorithms' policies (:mod:`sb3_active.offline.policies`): TD3+BC and ReBRAC, CQL and Cal-QL, AWAC,
  IQL, with their observation normalisation.

Anything else gets ``None``: a subclass of any of these, a custom features extractor, gSDE, image or ``Dict``
observations, a layer the chain does not know (an MLP of ``ReLU``, ``Tanh``, ``ELU`` or ``LeakyReLU`` is known) or a
forward hook anywhere. Parameters are read at every call, so a head follows weights loaded or swapped in place.
A SAC-style head leaves the NaN that ``Normal``'s argument check refuses to ``_predict``, which raises its own
error.
"""

from __future__ import annotations

from collections.abc import Callable

import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from sb3_contrib.tqc.policies import Actor as TQCActor
from sb3_contrib.tqc.policies import TQCPolicy
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.torch_layers import FlattenExtractor
from stable_baselines3.sac.policies import Actor as SACActor
from stable_baselines3.sac.policies import SACPolicy
from stable_baselines3.td3.policies import Actor as TD3Actor
from stable_baselines3.td3.policies import TD3Policy
from torch import nn
from torch.nn.modules import module as module_hooks

from sb3_active.offline.networks import GaussianActor, SquashedGaussianActor
from sb3_active.offline.policies import GaussianSACPolicy, IQLPolicy, OfflineSACPolicy, OfflineTD3Policy

__all__ = ["Head", "deterministic_head"]

#: ``(1, *obs_shape)`` observation tensor (any dtype) -> ``(1, act_dim)`` action in the policy's units
Head = Callable[[th.Tensor], th.Tensor]
Layer = Callable[[th.Tensor], th.Tensor]


def _hooked(module: nn.Module) -> bool:
    return bool(module._forward_hooks or module._forward_pre_hooks)


def _layers(module: nn.Module) -> list[Layer] | None:
    """``module``'s forward as a list of functions (each calls what the layer's own ``forward`` calls), or ``None``
    for a layer this does not know or one with a forward hook."""
    if not isinstance(module, nn.Module) or _hooked(module):
        return None
    kind = type(module)
    if kind is nn.Sequential:
        layers: list[Layer] = []
        for child in module:
            inner = _layers(child)
            if inner is None:
                return None
            layers += inner
        return layers
    if kind is nn.Linear:
        return [lambda x, m=module: F.linear(x, m.weight, m.bias)]
    if kind is nn.ReLU:
        return [lambda x, m=module: F.relu(x, inplace=m.inplace)]
    if kind is nn.Tanh:
        return [th.tanh]
    if kind is nn.ELU:
        return [lambda x, m=module: F.elu(x, m.alpha, m.inplace)]
    if kind is nn.LeakyReLU:
        return [lambda x, m=module: F.leaky_relu(x, m.negative_slope, m.inplace)]
    return None


def _run(layers: list[Layer]) -> Layer:
    def forward(x: th.Tensor) -> th.Tensor:
        for layer in layers:
            x = layer(x)
        return x

    return forward


def _features(policy: BasePolicy, actor: nn.Module) -> Layer | None:
    """``actor.extract_features(obs, actor.features_extractor)`` for a non-image ``Box`` observation and SB3's
    ``FlattenExtractor``: ``obs.float()`` (``preprocess_obs``) flattened from dimension 1, after the policy's
    observation normalisation where it has one (``ObservationNormalizer._normalized_predict_input``)."""
    space = policy.observation_space
    extractor = getattr(actor, "features_extractor", None)
    if not isinstance(space, spaces.Box) or is_image_space(space) or type(extractor) is not FlattenExtractor:
        return None
    if _hooked(extractor) or _hooked(extractor.flatten):
        return None
    flatten = extractor.flatten
    normalizes = getattr(policy, "normalize_observations", False)

    def features(obs: th.Tensor) -> th.Tensor:
        if normalizes:
            obs = (obs.float().reshape(obs.shape[0], -1) - policy.obs_mean) / policy.obs_std  # type: ignore[attr-defined]
        return obs.float().flatten(flatten.start_dim, flatten.end_dim)

    return features


def _sac_head(policy: BasePolicy, actor: SACActor | TQCActor) -> Head | None:
    """SB3's (and TQC's) ``Actor.forward(obs, deterministic=True)``: ``tanh`` of the Gaussian's mean
    ``mu(latent_pi(features))`` (``SquashedDiagGaussianDistribution.mode``).

    ``predict`` builds a ``Normal(mean, exp(log_std))`` first, whose argument check raises on NaN. The head does not
    compute ``log_std``: it hands to ``_predict`` (and its error) every observation whose mean is NaN, which is every
    one whose latent state is, and it is not built while a ``log_std`` parameter is not finite."""
    if actor.use_sde:  # its log_std is a parameter, and its action a function of the latent state too
        return None
    features, latent, mu = _features(policy, actor), _layers(actor.latent_pi), _layers(actor.mu)
    if features is None or latent is None or mu is None or not isinstance(actor.log_std, nn.Module):
        return None
    if not all(bool(th.isfinite(p).all()) for p in actor.log_std.parameters()):
        return None
    to_mean = _run([features, *latent, *mu])

    def head(obs: th.Tensor) -> th.Tensor:
        mean = to_mean(obs)
        if th.isnan(mean).any():  # Normal's argument check: predict's own error
            return policy._predict(obs, deterministic=True)
        return th.tanh(mean)

    return head


def _gaussian_head(policy: BasePolicy, actor: GaussianActor) -> Head | None:
    """``GaussianActor.forward(obs, deterministic=True)``: its mean ``tanh(mu(latent_pi(features)))``."""
    features, latent, mu = _features(policy, actor), _layers(actor.latent_pi), _layers(actor.mu)
    if features is None or latent is None or mu is None:
        return None
    to_mean = _run([features, *latent, *mu])
    return lambda obs: th.tanh(to_mean(obs))


def _td3_head(policy: BasePolicy, actor: TD3Actor) -> Head | None:
    """SB3's TD3 ``Actor.forward``: ``mu(features)``, its ``tanh`` the last layer of ``mu``."""
    features, mu = _features(policy, actor), _layers(actor.mu)
    if features is None or mu is None:
        return None
    return _run([features, *mu])


#: policy class -> (its actor's class, the head builder): exact classes only, a subclass may change either
_KNOWN: dict[type, tuple[type, Callable[[BasePolicy, nn.Module], Head | None]]] = {
    SACPolicy: (SACActor, _sac_head),  # type: ignore[dict-item]
    TQCPolicy: (TQCActor, _sac_head),  # type: ignore[dict-item]
    OfflineSACPolicy: (SquashedGaussianActor, _sac_head),  # type: ignore[dict-item]
    GaussianSACPolicy: (GaussianActor, _gaussian_head),  # type: ignore[dict-item]
    IQLPolicy: (GaussianActor, _gaussian_head),  # type: ignore[dict-item]
    TD3Policy: (TD3Actor, _td3_head),  # type: ignore[dict-item]
    OfflineTD3Policy: (TD3Actor, _td3_head),  # type: ignore[dict-item]
}


def deterministic_head(policy: BasePolicy) -> Head | None:
    """``obs -> policy._predict(obs, deterministic=True)``, bit for bit, as a chain of torch functions; ``None``
    where the policy is not one this module knows exactly (see the module docstring).

    Call the head under ``torch.inference_mode()`` or ``no_grad`` with the policy in eval mode, as ``predict`` does.

    :param policy: an SB3 policy
    :return: a function of a ``(batch, *obs_shape)`` observation tensor on the policy's device to the
        ``(batch, act_dim)`` action tensor (``[-1, 1]`` for squashing policies, unscaled by the caller), or ``None``
    """
    known = _KNOWN.get(type(policy))
    actor = getattr(policy, "actor", None)
    if known is None or type(actor) is not known[0] or _hooked(policy) or _hooked(actor):
        return None
    if module_hooks._global_forward_hooks or module_hooks._global_forward_pre_hooks:
        return None
    return known[1](policy, actor)
