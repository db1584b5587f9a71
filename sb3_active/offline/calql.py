"""Cal-QL (Nakamoto et al., 2023): CQL whose penalty never pushes Q of policy actions
below the Monte-Carlo return of the data, so pretrained values stay calibrated."""

from __future__ import annotations

from typing import Any, ClassVar

import torch as th
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.type_aliases import GymEnv, Schedule

from sb3_active.offline.buffers import RUNNING_RETURNS, OfflineReplaySamples
from sb3_active.offline.cql import CQL
from sb3_active.offline.losses import calql_lower_bound
from sb3_active.offline.policies import OfflineSACPolicy
from sb3_active.offline.recipes import with_recipes


class CalQL(CQL):
    """Cal-QL: CQL with ``Q(s, a_pi)`` replaced by ``max(Q(s, a_pi), G(s))`` inside the
    conservative log-sum-exp, ``G`` the discounted return-to-go of the logged episode
    (``OfflineData.returns_to_go(gamma)``).

    The bound acts on every row that has a return-to-go: all offline rows, and the
    online rows of every finished online episode, whose discounted return-to-go the
    replay buffer writes the moment the episode ends (terminated or truncated: the
    observed return to the end, as for the offline rows and in the official Cal-QL
    code).

    Rows of the episode still running when a batch is drawn (``running_returns_to_go``):
    ``"none"`` (default) gives them no bound (``-inf``: their return is not known yet);
    ``"partial"`` bounds them by the discounted sum of the rewards observed so far, as d3rlpy
    does (its transition picker sums ``episode.rewards[index:]`` of the episode being
    written). The default stays "none" because the partial sum is a lower bound of the
    return only while the rewards still to come are non-negative (a negative-reward task
    would get a bound above the return, i.e. over-optimistic Q), because the official Cal-QL
    code bounds by finished trajectories only, and because it is what the committed curve
    banks were recorded with. Fine-tuning mixes offline and online transitions 50/50
    (``offline_sampling="mixed"``), drawing online rows once an online episode has ended
    or ``mixed_min_online`` transitions are stored. Other defaults: as ``CQL`` (d3rlpy
    2.x's ``CalQLConfig`` inherits ``CQLConfig``); ``recipe="paper"`` as ``CQL``'s.

    :param running_returns_to_go: ``"none"`` or ``"partial"`` (above)
    Other parameters: see ``CQL``.
    """

    _needs_returns_to_go: ClassVar[bool] = True

    @with_recipes("calql")
    def __init__(
        self,
        policy: str | type[OfflineSACPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 3e-4,
        actor_learning_rate: float | Schedule | None = 1e-4,
        buffer_size: int = 1_000_000,
        learning_starts: int = 0,
        batch_size: int = 256,
        tau: float = 0.005,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 1,
        action_noise: ActionNoise | None = None,
        replay_buffer_class: type | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        ent_coef: str | float = "auto",
        target_update_interval: int = 1,
        target_entropy: str | float = "auto",
        conservative_weight: float = 5.0,
        n_action_samples: int = 10,
        alpha_threshold: float = 10.0,
        alpha_learning_rate: float = 1e-4,
        initial_alpha: float = 1.0,
        backup: str = "deterministic",
        running_returns_to_go: str = "none",
        normalize_observations: bool = False,
        offline_sampling: str = "mixed",
        online_fraction: float = 0.5,
        mixed_min_online: int = 1000,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        if running_returns_to_go not in RUNNING_RETURNS:
            raise ValueError(
                f"running_returns_to_go must be one of {', '.join(RUNNING_RETURNS)}, got {running_returns_to_go!r}. "
                "Fix: 'none' (no bound for rows of a running online episode) or 'partial' (d3rlpy's partial sum)."
            )
        self.running_returns_to_go = running_returns_to_go  # read by _configure_buffer (in _setup_model)
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            actor_learning_rate=actor_learning_rate,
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
            ent_coef=ent_coef,
            target_update_interval=target_update_interval,
            target_entropy=target_entropy,
            conservative_weight=conservative_weight,
            n_action_samples=n_action_samples,
            alpha_threshold=alpha_threshold,
            alpha_learning_rate=alpha_learning_rate,
            initial_alpha=initial_alpha,
            backup=backup,
            normalize_observations=normalize_observations,
            offline_sampling=offline_sampling,
            online_fraction=online_fraction,
            mixed_min_online=mixed_min_online,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=_init_setup_model,
        )

    def _bound_policy_values(self, q_pi: th.Tensor, batch: OfflineReplaySamples) -> th.Tensor:
        assert batch.returns_to_go is not None
        return calql_lower_bound(q_pi, batch.returns_to_go)
