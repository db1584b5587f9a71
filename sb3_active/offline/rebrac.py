"""ReBRAC (Tarasov et al., 2023): TD3+BC revisited, with a BC term in the critic too,
LayerNorm critics and large batches."""

from __future__ import annotations

from typing import Any, ClassVar

import torch as th
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule

from sb3_active.offline.buffers import OfflineReplaySamples
from sb3_active.offline.losses import rebrac_actor_loss, rebrac_critic_penalty
from sb3_active.offline.policies import OfflineTD3Policy
from sb3_active.offline.td3bc import TD3BC


class ReBRAC(TD3BC):
    """ReBRAC: actor ``E[-Q/E|Q| + beta_actor ||pi(s) - a||^2]``, TD target
    ``r + gamma (1 - d) (min_i Q'_i(s', a') - beta_critic ||a' - a'_D||^2)``.

    Defaults are d3rlpy 2.x's: lr 1e-3 (actor and critic), batch 1024,
    ``beta_actor`` 0.001, ``beta_critic`` 0.01, policy delay 2, LayerNorm in the critic
    (``policy_kwargs=dict(critic_layer_norm=False)`` to drop it). Fine-tuning mixes
    offline and online transitions 50/50 (``offline_sampling="mixed"``) and explores
    with Gaussian noise (``exploration_noise``).

    ``a'_D`` is the action logged at ``s'``; at the end of an offline episode (and for
    online transitions whose successor is not stored) there is none and the critic
    penalty is 0.

    :param beta_actor: weight of the actor BC term
    :param beta_critic: weight of the critic BC term
    Other parameters: see ``TD3BC``.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": OfflineTD3Policy}
    _needs_next_actions: ClassVar[bool] = True

    def __init__(
        self,
        policy: str | type[OfflineTD3Policy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 1e-3,
        buffer_size: int = 1_000_000,
        learning_starts: int = 0,
        batch_size: int = 1024,
        tau: float = 0.005,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 1,
        action_noise: ActionNoise | None = None,
        replay_buffer_class: type | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        policy_delay: int = 2,
        target_policy_noise: float = 0.2,
        target_noise_clip: float = 0.5,
        beta_actor: float = 0.001,
        beta_critic: float = 0.01,
        exploration_noise: float = 0.1,
        normalize_observations: bool = False,
        offline_sampling: str = "mixed",
        online_fraction: float = 0.5,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        policy_kwargs = {"critic_layer_norm": True, **(policy_kwargs or {})}
        self.beta_actor = beta_actor
        self.beta_critic = beta_critic
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            action_noise=action_noise,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            policy_delay=policy_delay,
            target_policy_noise=target_policy_noise,
            target_noise_clip=target_noise_clip,
            exploration_noise=exploration_noise,
            normalize_observations=normalize_observations,
            offline_sampling=offline_sampling,
            online_fraction=online_fraction,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=_init_setup_model,
        )

    def _next_value(
        self, batch: OfflineReplaySamples, next_actions: th.Tensor, next_q: th.Tensor
    ) -> th.Tensor:
        assert batch.next_actions is not None and batch.next_action_mask is not None
        return next_q - rebrac_critic_penalty(
            next_actions, batch.next_actions, batch.next_action_mask, self.beta_critic
        )

    def _actor_loss(self, batch: OfflineReplaySamples, pi: th.Tensor) -> th.Tensor:
        q_pi = self.critic.q_values(batch.observations, pi, self.critic.q_net.detached_params()).amin(dim=0)
        return rebrac_actor_loss(q_pi, pi, batch.actions, self.beta_actor)
