"""ReBRAC (Tarasov et al., 2023): TD3+BC revisited, with a BC term in the critic too,
large batches (and, in the paper's recipe, deeper LayerNorm critics)."""

from __future__ import annotations

from typing import Any, ClassVar

import torch as th
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule, TrainFrequencyUnit

from sb3_active.offline.buffers import OfflineReplaySamples
from sb3_active.offline.losses import rebrac_actor_loss, rebrac_critic_penalty
from sb3_active.offline.policies import OfflineTD3Policy
from sb3_active.offline.recipes import with_recipes
from sb3_active.offline.td3bc import TD3BC

try:  # SB3 >= 2.6
    from stable_baselines3.common.utils import FloatSchedule as _schedule
except ImportError:  # pragma: no cover - older SB3
    from stable_baselines3.common.utils import get_schedule_fn as _schedule

#: ``online_actor_bc_decay_steps="budget"``: the decay spans the model's planned online fine-tuning
BUDGET = "budget"


class ReBRAC(TD3BC):
    """ReBRAC: actor ``E[-Q/E|Q| + beta_actor ||pi(s) - a||^2]``, TD target
    ``r + gamma (1 - d) (min_i Q'_i(s', a') - beta_critic ||a' - a'_D||^2)``.

    Defaults are d3rlpy 2.x's ``ReBRACConfig``: lr 1e-3 (actor and critic), batch 1024,
    ``beta_actor`` 0.001, ``beta_critic`` 0.01, policy delay 2, 2 x 256 networks and a
    plain critic (d3rlpy's default encoder has no LayerNorm). Fine-tuning mixes offline and
    online transitions 50/50 (``offline_sampling="mixed"``) and explores with Gaussian noise
    (``exploration_noise``).

    ``recipe="paper"`` (``sb3_active.offline.recipes``): the authors' configuration, CORL's
    (github.com/corl-team/CORL, the ReBRAC authors' code):

    * offline, from ``configs/offline/rebrac/hopper/medium_v2.yaml``: ``actor_n_hiddens: 3``,
      ``critic_n_hiddens: 3``, ``hidden_dim: 256``, ``critic_ln: true``, ``actor_ln: false``
      (3 x 256 networks, LayerNorm in the critic only), ``actor_bc_coef: 0.01``,
      ``critic_bc_coef: 0.01`` (the recipe's class default; other tasks' values belong in their
      zoo configs), lr 1e-3 and batch 1024 (as d3rlpy's defaults);
    * observations standardised by the dataset's mean / std (``normalize_observations=True``):
      d3rlpy's reproduction, ``reproductions/offline/rebrac.py``
      (``observation_scaler=StandardObservationScaler()``). CORL's locomotion configs set
      ``normalize_states: false``; pass ``normalize_observations=False`` for CORL's exact run;
    * online, from ``algorithms/finetune/rebrac.py`` (its ``Config`` defaults, used by every
      ``configs/finetune/rebrac/*`` file): ``actor_learning_rate: 3e-4``,
      ``critic_learning_rate: 3e-4``, ``batch_size: 256``, ``expl_noise: 0.0``
      (``online_learning_rate=3e-4``, ``online_batch_size=256``, ``exploration_noise=0``);
      ``mixing_ratio: 0.5`` (our ``"mixed"`` default), ``min_decay_coef: 0.5``, and the decay
      over the online budget (``online_actor_bc_decay_steps="budget"``, below). CORL's finetune
      runs (AntMaze, Adroit only: it has no locomotion finetune config) use that one lr / batch for
      their offline phase too (AntMaze: critic lr 5e-5); the recipe keeps the offline phase of its
      locomotion offline config above and switches to the finetune settings in ``learn()``.

    Online schedule (CORL's ``finetune/rebrac.py``; d3rlpy has none), applied in
    ``learn()`` only, never in ``pretrain()``: at the ``k``-th online gradient step the
    actor's coefficient is ``beta_actor * max(online_actor_bc_min_scale, 1 - k / H)``
    (linear from ``beta_actor`` to half of it, reached after ``H / 2`` steps, then held),
    and the critic's BC penalty is dropped (``online_critic_bc=False``). CORL's ``H`` is its
    ``num_online_updates``, i.e. its whole online budget (one update per transition).

    ``H`` is ``online_actor_bc_decay_steps``: an integer (the default, 1M: CORL's
    ``num_online_updates``, kept for the d3rlpy recipe so that the committed curve banks replay
    unchanged), or ``"budget"`` (the paper recipe): the online gradient steps of the model's
    planned fine-tuning, ``fine_tune_horizon`` transitions x ``gradient_steps / train_freq``
    (1 per transition for ``gradient_steps=-1`` or an episode-unit ``train_freq``).
    ``fine_tune_horizon`` is a plain attribute: the online stage (``Lineage``) sets it to the
    most fine-tuning the run can give the lineage, ``N · train_steps`` (the same ``F_max`` as the
    learning-rate schedules, ``sb3_active.callbacks.schedule``); set it yourself before several
    ``learn()`` calls; left at ``None``, the first ``learn()`` call sets it to its
    ``total_timesteps``. ``online_actor_bc_min_scale=1, online_critic_bc=True`` keeps the
    offline losses online (d3rlpy's behaviour).

    ``a'_D`` is the action logged at ``s'``; at the end of an offline episode (and for
    online transitions whose successor is not stored or belongs to the next episode)
    there is none and the critic penalty is 0.

    :param beta_actor: weight of the actor BC term
    :param beta_critic: weight of the critic BC term
    :param online_actor_bc_min_scale: floor of the online decay factor of ``beta_actor``
    :param online_actor_bc_decay_steps: online gradient steps over which the factor would
        fall linearly from 1 to 0 (it stops at the floor), or ``"budget"``: the planned
        fine-tuning's (see above)
    :param online_critic_bc: keep the critic's BC penalty online
    :param online_learning_rate: learning rate of both optimizers in ``learn()`` (``None``: the
        offline ``learning_rate`` / its schedule, unchanged)
    :param online_batch_size: batch size in ``learn()`` (``None``: ``batch_size``)
    :param recipe: ``"d3rlpy"`` or ``"paper"`` (see ``sb3_active.offline.recipes``)
    Other parameters: see ``TD3BC``.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": OfflineTD3Policy}
    _needs_next_actions: ClassVar[bool] = True

    @with_recipes("rebrac")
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
        online_actor_bc_min_scale: float = 0.5,
        online_actor_bc_decay_steps: int | str = 1_000_000,
        online_critic_bc: bool = False,
        online_learning_rate: float | Schedule | None = None,
        online_batch_size: int | None = None,
        exploration_noise: float = 0.1,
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
        if not 0.0 <= online_actor_bc_min_scale <= 1.0:
            raise ValueError(f"online_actor_bc_min_scale must lie in [0, 1], got {online_actor_bc_min_scale}")
        if online_actor_bc_decay_steps != BUDGET and (
            isinstance(online_actor_bc_decay_steps, (str, bool)) or online_actor_bc_decay_steps < 1
        ):
            raise ValueError(
                f"online_actor_bc_decay_steps must be an integer >= 1 or '{BUDGET}', got "
                f"{online_actor_bc_decay_steps!r}"
            )
        if online_batch_size is not None and online_batch_size < 1:
            raise ValueError(f"online_batch_size must be >= 1 or None, got {online_batch_size}")
        self.beta_actor = beta_actor
        self.beta_critic = beta_critic
        self.online_actor_bc_min_scale = online_actor_bc_min_scale
        self.online_actor_bc_decay_steps = online_actor_bc_decay_steps
        self.online_critic_bc = online_critic_bc
        self.online_learning_rate = online_learning_rate
        self.online_batch_size = online_batch_size
        #: online transitions the model is planned to be fine-tuned for (``"budget"`` decay; see above)
        self.fine_tune_horizon: int | None = None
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
            mixed_min_online=mixed_min_online,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=_init_setup_model,
        )

    def _setup_model(self) -> None:
        super()._setup_model()
        self.online_lr_schedule = (
            None if self.online_learning_rate is None else _schedule(self.online_learning_rate)
        )

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "online_lr_schedule"]

    def _optimizer_schedules(self) -> list[tuple[th.optim.Optimizer, Schedule]]:
        if self._online_phase and self.online_lr_schedule is not None:
            return [
                (self.critic.optimizer, self.online_lr_schedule),
                (self.actor.optimizer, self.online_lr_schedule),
            ]
        return super()._optimizer_schedules()

    def _update_learning_rates(self, prefix: str = "train") -> None:
        super()._update_learning_rates(prefix)
        if self._online_phase and self.online_lr_schedule is not None:  # log the rate the optimizers use
            self.logger.record(
                f"{prefix}/learning_rate", self.online_lr_schedule(self._current_progress_remaining)
            )

    def _setup_learn(self, total_timesteps: int, *args: Any, **kwargs: Any) -> Any:
        if self.online_actor_bc_decay_steps == BUDGET and self.fine_tune_horizon is None:
            self.fine_tune_horizon = int(total_timesteps)  # no planned budget given: this call's
        return super()._setup_learn(total_timesteps, *args, **kwargs)

    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        """SB3's online update, with ``online_batch_size`` when it is set."""
        super().train(gradient_steps, self.online_batch_size or batch_size)

    def bc_decay_steps(self) -> int:
        """``H`` of the online schedule in gradient steps (the class docstring)."""
        if self.online_actor_bc_decay_steps != BUDGET:
            return int(self.online_actor_bc_decay_steps)
        if self.fine_tune_horizon is None:
            raise ValueError(
                f"{type(self).__name__}(online_actor_bc_decay_steps='{BUDGET}') decays the actor's BC weight over "
                "the planned online fine-tuning, which this model does not know. Fix: set "
                "model.fine_tune_horizon to the online transitions it will be fine-tuned for (learn() does it "
                "from its total_timesteps when it is None), or pass an integer online_actor_bc_decay_steps."
            )
        per_transition = 1.0
        if self.train_freq.unit == TrainFrequencyUnit.STEP and self.gradient_steps > 0:
            per_transition = self.gradient_steps / self.train_freq.frequency
        return max(1, round(self.fine_tune_horizon * per_transition))

    def bc_coefficients(self) -> tuple[float, float]:
        """``(beta_actor, beta_critic)`` of the next gradient step (the online schedule in ``learn``)."""
        if not self._online_phase:
            return self.beta_actor, self.beta_critic
        scale = max(self.online_actor_bc_min_scale, 1.0 - self.n_online_steps / self.bc_decay_steps())
        return self.beta_actor * scale, self.beta_critic if self.online_critic_bc else 0.0

    def _next_value(
        self, batch: OfflineReplaySamples, next_actions: th.Tensor, next_q: th.Tensor
    ) -> th.Tensor:
        beta_critic = self.bc_coefficients()[1]
        if beta_critic == 0.0:
            return next_q
        assert batch.next_actions is not None and batch.next_action_mask is not None
        return next_q - rebrac_critic_penalty(
            next_actions, batch.next_actions, batch.next_action_mask, beta_critic
        )

    def _actor_loss(self, batch: OfflineReplaySamples, pi: th.Tensor) -> th.Tensor:
        q_pi = self.critic.q_values(batch.observations, pi, self.critic.q_net.detached_params()).amin(dim=0)
        return rebrac_actor_loss(q_pi, pi, batch.actions, self.bc_coefficients()[0])
