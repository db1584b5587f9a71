"""``K`` models of one algorithm trained as one: each algorithm's ``_gradient_step``, stacked.

:func:`stack_models` builds a :class:`StackedModel` over models of one class whose hyperparameters agree
except for what stacking keeps per model: the learning rates (and their schedules), the batch size (rows
past a model's own batch size are masked out of its losses) and the observation statistics. Every other
state stays each model's own too: its replay buffer, its batches, its random draws, its optimizer's
moments.

One stacked step is, for every model, the update its own ``_gradient_step`` makes, to float rounding
(batched matrix products and a hand-written Adam round differently from ``nn.Linear`` and the fused
``torch.optim.Adam``): from the same weights, batches and noise, the stacked and the sequential models agree
to ~1e-6 relative after a few steps (``tests/test_stacked.py``). The random draws of a step are made by
:meth:`StackedModel.draw_noise` *per model*, in the order and shapes its own step draws them, so that a
driver that restores a model's RNG streams before drawing (``sb3_active.online.lockstep``) gives every model
the noise it would have had alone.

Between steps the stacked tensors are the truth; :meth:`StackedModel.write_back` copies them (and the Adam
moments) into the models, for evaluation, acting or saving.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, ClassVar

import torch as th
import torch.nn.functional as F
from torch.nn.utils.rnn import pad_sequence

from sb3_active.offline.awac import AWAC
from sb3_active.offline.buffers import OfflineReplaySamples
from sb3_active.offline.calql import CalQL
from sb3_active.offline.cql import CQL
from sb3_active.offline.iql import IQL
from sb3_active.offline.networks import LOG_2, LOG_SQRT_2PI
from sb3_active.offline.rebrac import ReBRAC
from sb3_active.offline.stacking import Slot, StackedAdam, StackedMLP, linears_of, vector_slot
from sb3_active.offline.td3bc import TD3BC

__all__ = ["StackedBatch", "StackedModel", "stack_key", "stack_models", "stackable", "stackable_class"]


class StackedBatch:
    """``K`` models' batches padded to the largest: every field ``(K, B, ...)``.

    :param mask: ``(K, B, 1)``, 1 on a model's own rows
    :param count: ``(K,)`` rows per model (at least 1: a model without a batch has all rows masked)
    """

    def __init__(self, batches: Sequence[OfflineReplaySamples | None], template: OfflineReplaySamples) -> None:
        sizes = [0 if b is None else int(b.observations.shape[0]) for b in batches]
        self.sizes = sizes
        width = max(max(sizes), 1)
        fields = {}
        for name in OfflineReplaySamples._fields:
            ref = getattr(template, name)
            if ref is None:
                fields[name] = None
                continue
            rows = [ref.new_zeros((width, *ref.shape[1:])) if b is None else getattr(b, name) for b in batches]
            if any(r is None for r in rows):
                raise ValueError(f"a batch lacks '{name}' that another batch of the stack has")
            fields[name] = _pad(rows)
        self.observations: th.Tensor = fields["observations"]
        self.actions: th.Tensor = fields["actions"]
        self.next_observations: th.Tensor = fields["next_observations"]
        self.dones: th.Tensor = fields["dones"]
        self.rewards: th.Tensor = fields["rewards"]
        self.returns_to_go: th.Tensor | None = fields["returns_to_go"]
        self.next_actions: th.Tensor | None = fields["next_actions"]
        self.next_action_mask: th.Tensor | None = fields["next_action_mask"]
        device = template.observations.device
        size = th.tensor(sizes, dtype=th.float32, device=device)
        self.mask = (th.arange(width, device=device).view(1, -1) < size.view(-1, 1)).float().unsqueeze(-1)
        self.count = size.clamp(min=1.0)

    def mean(self, x: th.Tensor) -> th.Tensor:
        """``(K,)`` per-model mean of ``x (K, B, c)`` over its own rows (and ``c``)."""
        return (x * self.mask).sum(dim=(1, 2)) / (self.count * x.shape[-1])


def _pad(rows: Sequence[th.Tensor]) -> th.Tensor:
    """``(K, B, ...)`` from ``K`` tensors of at most ``B`` rows, the longest of them ``B`` (zero rows after)."""
    return pad_sequence(list(rows), batch_first=True)


def _stack_noise(noises: Sequence[dict[str, th.Tensor] | None], shapes: dict[str, tuple[int, ...]],
                 width: int, device: th.device) -> dict[str, th.Tensor]:
    out = {}
    for key, tail in shapes.items():
        rows = [th.zeros(width, *tail, device=device) if n is None else n[key] for n in noises]
        out[key] = _pad(rows)
    return out


def _softmax_rows(x: th.Tensor, batch: StackedBatch) -> th.Tensor:
    """``count · softmax`` over each model's own rows of ``x (K, B)`` (AWAC's weights); 0 on padding."""
    masked = x.masked_fill(batch.mask[..., 0] == 0, float("-inf"))
    return th.softmax(masked, dim=1).nan_to_num(0.0) * batch.count.view(-1, 1)


def _td(q: th.Tensor, target: th.Tensor, batch: StackedBatch) -> th.Tensor:
    """``(K,)``: ``sum_i E_B[(Q_i - y)^2]`` per model (``td_loss``), ``q (K, n, B, 1)``, ``target (K, B, 1)``."""
    err = (q - target.unsqueeze(1)).square() * batch.mask.unsqueeze(1)
    return err.sum(dim=(1, 2, 3)) / batch.count


def _sa(obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
    """Critic inputs ``(K, B·S, obs+act)`` from ``obs (K, B, o)`` and ``actions (K, B, a)`` / ``(K, B, S, a)``."""
    if actions.dim() == 3:
        return th.cat([obs, actions], dim=2)
    k, b, s, _ = actions.shape
    return th.cat([obs.unsqueeze(2).expand(k, b, s, obs.shape[2]), actions], dim=3).view(k, b * s, -1)


def _gaussian_log_prob(mean: th.Tensor, log_std: th.Tensor, actions: th.Tensor) -> th.Tensor:
    z = (actions - mean) * th.exp(-log_std)
    return (-0.5 * z.square() - log_std - LOG_SQRT_2PI).sum(-1)


def _squashed(mean: th.Tensor, log_std: th.Tensor, eps: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """``squashed_gaussian_sample`` with given noise ``eps`` (shaped like the broadcast of ``mean``)."""
    u = mean + log_std.exp() * eps
    log_prob = (-0.5 * eps.square() - log_std - LOG_SQRT_2PI - 2.0 * (LOG_2 - u - F.softplus(-2.0 * u))).sum(-1)
    return th.tanh(u), log_prob


def _polyak(pairs: tuple[list[th.Tensor], list[th.Tensor]], tau: float) -> None:
    with th.no_grad():
        th._foreach_lerp_(pairs[1], pairs[0], tau)


def _same(values: Sequence[Any]) -> bool:
    first = values[0]
    return all(v == first for v in values[1:])


def _shape_signature(model: Any) -> tuple[Any, ...]:
    return tuple((name, tuple(t.shape)) for name, t in model.policy.state_dict().items())


class StackedModel:
    """``K`` models of one algorithm as one stacked model (subclasses: one per algorithm).

    :param models: the models, fine-tuned or pretrained in place once :meth:`write_back` is called
    """

    #: the algorithm class this stack trains (exactly; subclasses of it have their own stack)
    algorithm: ClassVar[type]
    #: hyperparameters every model of a stack must share (besides the networks' shapes)
    shared: ClassVar[tuple[str, ...]] = ("gamma", "tau")

    def __init__(self, models: Sequence[Any]) -> None:
        self.models = list(models)
        if not self.models:
            raise ValueError("a stack needs at least one model")
        why = _stack_problem(self.models)
        if why is not None:
            raise ValueError(f"these models cannot be stacked: {why}")
        self.k = len(self.models)
        ref = self.models[0]
        self.gamma = float(ref.gamma)
        self.tau = float(ref.tau)
        self.act_dim = int(ref.action_space.shape[0])
        self.optimizers: list[StackedAdam] = []
        self._build()

    # --------------------------------------------------------------------------- per algorithm
    def _build(self) -> None:
        raise NotImplementedError

    def noise_tail(self, model: Any) -> dict[str, tuple[int, ...]]:
        """``name -> shape after the batch dimension`` of each noise tensor one step draws."""
        return {}

    def draw_noise(self, model: Any, batch_size: int) -> dict[str, th.Tensor]:
        """Draw, from the *global* torch stream, the noise ``model``'s own ``_gradient_step`` would draw on a
        batch of ``batch_size`` rows, in its order. Call it with the model's RNG streams in place."""
        return {}

    def _step(self, batch: StackedBatch, noise: dict[str, th.Tensor], active: list[bool]) -> dict[str, th.Tensor]:
        """One update of every active model; returns ``(K,)`` losses."""
        raise NotImplementedError

    def _actor_slots(self) -> list[Slot]:
        raise NotImplementedError

    # --------------------------------------------------------------------------- shared
    @property
    def slots(self) -> list[Slot]:
        out: list[Slot] = []
        for value in vars(self).values():
            if isinstance(value, StackedMLP):
                out.extend(value.slots)
            elif isinstance(value, Slot):
                out.append(value)
        return out

    def _adam(self, slots: list[Slot], optimizers: list[th.optim.Optimizer]) -> StackedAdam:
        opt = StackedAdam(slots, optimizers)
        self.optimizers.append(opt)
        return opt

    def gradient_step(
        self,
        batches: Sequence[OfflineReplaySamples | None],
        noises: Sequence[dict[str, th.Tensor] | None] | None = None,
    ) -> list[dict[str, th.Tensor] | None]:
        """One gradient step of each model that has a batch (``None``: that model is left as it is).

        :param batches: per model, its batch (as its own ``_sample`` made it: normalised, on its device)
        :param noises: per model, :meth:`draw_noise`'s draws for it (default: drawn here, from the global stream)
        :return: per model, its detached losses (``None`` for a model left out)
        """
        if len(batches) != self.k:
            raise ValueError(f"expected {self.k} batches, got {len(batches)}")
        active = [b is not None for b in batches]
        if not any(active):
            return [None] * self.k
        template = next(b for b in batches if b is not None)
        if noises is None:
            noises = [None if b is None else self.draw_noise(m, int(b.observations.shape[0]))
                      for m, b in zip(self.models, batches, strict=True)]
        batch = StackedBatch(batches, template)
        width = batch.observations.shape[1]
        tails = self.noise_tail(self.models[0])
        stacked_noise = _stack_noise([n if a else None for n, a in zip(noises, active, strict=True)], tails, width,
                                     batch.observations.device)
        for model, on in zip(self.models, active, strict=True):
            if on:
                model._n_updates += 1
        saved = None if all(active) else self._save_rows([k for k, on in enumerate(active) if not on])
        losses = self._step(batch, stacked_noise, active)
        if saved is not None:
            self._restore_rows(saved)
        return [
            {key: value[k].detach() for key, value in losses.items()} if on else None
            for k, on in enumerate(active)
        ]

    def _save_rows(self, models: list[int]) -> list[tuple[th.Tensor, slice, th.Tensor]]:
        """Copies of the left-out models' rows of every stacked tensor a step may change."""
        saved = []
        for slot in self.slots:
            for k in models:
                sl = slice(k * slot.rows, (k + 1) * slot.rows)
                saved.append((slot.param, sl, slot.param.detach()[sl].clone()))
        for opt in self.optimizers:
            for slot, m, v in zip(opt.slots, opt.exp_avg, opt.exp_avg_sq, strict=True):
                for k in models:
                    sl = slice(k * slot.rows, (k + 1) * slot.rows)
                    saved.extend([(m, sl, m[sl].clone()), (v, sl, v[sl].clone())])
            for k in models:
                saved.append((opt.steps, slice(k, k + 1), opt.steps[k : k + 1].clone()))
        return saved

    @staticmethod
    def _restore_rows(saved: list[tuple[th.Tensor, slice, th.Tensor]]) -> None:
        with th.no_grad():
            for tensor, sl, value in saved:
                tensor.detach()[sl] = value

    def bind_actors(self) -> None:
        """Make the models' actors views of the stacked actor (``Slot.bind``): they act with the newest weights,
        copied never; :meth:`release` undoes it."""
        for slot in self._actor_slots():
            slot.bind()

    def release(self) -> None:
        """Write everything back (:meth:`write_back`) and give the models' actors their own memory again: the
        models are then independent of the stack."""
        self.write_back()
        for slot in self._actor_slots():
            slot.unbind()

    def write_back(self, models: Sequence[int] | None = None) -> None:
        """Copy the stacked weights of every network, and the Adam moments, into the models: all of them, or those
        listed."""
        for slot in self.slots:
            slot.write_back(models)
        for opt in self.optimizers:
            opt.write_back(models)


def _stack_problem(models: Sequence[Any]) -> str | None:
    """Why ``models`` cannot be one stack, or ``None``."""
    cls = type(models[0])
    if any(type(m) is not cls for m in models):
        return "they are of different classes"
    stack = _STACKS.get(cls)
    if stack is None:
        return f"{cls.__name__} has no stacked implementation (stackable: {', '.join(c.__name__ for c in _STACKS)})"
    for name in stack.shared:
        values = [_hyper(m, name) for m in models]
        if not _same(values):
            return f"their {name} differ ({values})"
    if not _same([_shape_signature(m) for m in models]):
        return "their networks differ in shape"
    for m in models:
        if str(m.device) != str(models[0].device):
            return "they are on different devices"
    return None


def _hyper(model: Any, name: str) -> Any:
    value = getattr(model, name, None)
    if hasattr(value, "frequency"):  # SB3's TrainFreq
        return (value.frequency, str(value.unit))
    if name == "policy_class":
        return type(model.policy).__name__
    if isinstance(value, th.Tensor):
        return value.tolist()
    return value


def stack_key(model: Any) -> tuple[Any, ...] | None:
    """Models with equal keys can be one stack (``None``: this model cannot be stacked at all)."""
    stack = _STACKS.get(type(model))
    if stack is None:
        return None
    return (type(model).__name__, *(repr(_hyper(model, n)) for n in stack.shared), _shape_signature(model),
            str(model.device))


def stackable(models: Sequence[Any]) -> str | None:
    """``None`` if ``models`` can be one stack, else why not."""
    return _stack_problem(list(models))


def stack_models(models: Sequence[Any]) -> StackedModel:
    """The :class:`StackedModel` of ``models`` (all of one class; see the module docstring)."""
    models = list(models)
    why = _stack_problem(models) if models else "no models"
    if why is not None:
        raise ValueError(f"these models cannot be stacked: {why}")
    return _STACKS[type(models[0])](models)


# =============================================================================== the algorithms
_COMMON = ("gamma", "tau", "policy_class", "normalize_observations", "offline_sampling", "online_fraction",
           "mixed_min_online", "train_freq", "gradient_steps")


def _gaussian_actor(models: Sequence[Any]) -> tuple[StackedMLP, Slot]:
    """d3rlpy's Gaussian actor (IQL, AWAC): the mean MLP (``mu`` before its tanh) and ``log_std``."""
    layers = [[[lin] for lin in linears_of(m.actor.latent_pi)] + [[m.actor.mu]] for m in models]
    mlp = StackedMLP.from_linears(layers, models[0].actor.activation_fn)
    return mlp, vector_slot([m.actor.log_std for m in models])


class _GaussianActorMixin:
    models: list[Any]
    actor: StackedMLP
    log_std_param: Slot

    def _log_std(self) -> th.Tensor:
        """``(K, 1, act)``: ``log_std_min + sigmoid(p) (max - min)``."""
        a = self.models[0].actor
        return a.log_std_min + (a.log_std_max - a.log_std_min) * th.sigmoid(self.log_std_param.param)

    def _mu(self, obs: th.Tensor) -> th.Tensor:
        return self.actor(obs)[:, 0]

    def _actor_slots(self) -> list[Slot]:
        return [*self.actor.slots, self.log_std_param]


class StackedAWAC(_GaussianActorMixin, StackedModel):
    """AWAC (``AWAC._gradient_step``), stacked."""

    algorithm = AWAC
    shared = (*_COMMON, "lam", "n_action_samples", "soft_backup", "target_update_interval")

    def _build(self) -> None:
        ms = self.models
        self.critic = StackedMLP.from_ensembles([m.critic.q_net for m in ms])
        self.critic_target = StackedMLP.from_ensembles([m.critic_target.q_net for m in ms], requires_grad=False)
        self.actor, self.log_std_param = _gaussian_actor(ms)
        self.critic_opt = self._adam(self.critic.slots, [m.critic.optimizer for m in ms])
        self.actor_opt = self._adam(self._actor_slots(), [m.actor.optimizer for m in ms])
        ref = ms[0]
        self.lam, self.n_samples, self.soft = float(ref.lam), int(ref.n_action_samples), bool(ref.soft_backup)
        self.interval = int(ref.target_update_interval)
        self.polyak = ([s.param for s in self.critic.slots], [s.param for s in self.critic_target.slots])

    def noise_tail(self, model: Any) -> dict[str, tuple[int, ...]]:
        a = self.act_dim
        return {"next": (a,) if self.soft else (1, a), "baseline": (self.n_samples, a)}

    def draw_noise(self, model: Any, batch_size: int) -> dict[str, th.Tensor]:
        tail = self.noise_tail(model)
        return {key: th.randn(batch_size, *shape, device=model.device) for key, shape in tail.items()}

    def _step(self, batch: StackedBatch, noise: dict[str, th.Tensor], active: list[bool]) -> dict[str, th.Tensor]:
        obs, actions = batch.observations, batch.actions
        with th.no_grad():
            mu_next, log_std = self._mu(batch.next_observations), self._log_std()
            if self.soft:
                next_actions, log_prob = _squashed(mu_next, log_std, noise["next"])
                next_q = self.critic_target(_sa(batch.next_observations, next_actions)).amin(dim=1)
                next_v = next_q - log_prob.unsqueeze(-1)
            else:
                sample = (th.tanh(mu_next) + log_std.exp() * noise["next"][:, :, 0]).clamp(-1.0, 1.0)
                next_v = self.critic_target(_sa(batch.next_observations, sample)).amin(dim=1)
            target = batch.rewards + self.gamma * (1.0 - batch.dones) * next_v
        critic_loss = _td(self.critic(_sa(obs, actions)), target, batch)
        self.critic_opt.zero_grad()
        critic_loss.sum().backward()
        self.critic_opt.step()

        mean, log_std = th.tanh(self._mu(obs)), self._log_std()
        with th.no_grad():
            a_pi = (mean.detach().unsqueeze(2) + log_std.detach().exp().unsqueeze(2) * noise["baseline"]).clamp_(
                -1.0, 1.0
            )
            k, b = obs.shape[:2]
            q = self.critic(_sa(obs, th.cat([actions.unsqueeze(2), a_pi], dim=2))).amin(dim=1).view(k, b, -1)
            weights = _softmax_rows((q[..., 0] - q[..., 1:].mean(dim=-1)) / self.lam, batch)
        actor_loss = -(weights * _gaussian_log_prob(mean, log_std, actions) * batch.mask[..., 0]).sum(dim=1)
        self.actor_opt.zero_grad()
        actor_loss.sum().backward()
        self.actor_opt.step()
        if self.models[_first(active)]._n_updates % self.interval == 0:
            _polyak(self.polyak, self.tau)
        return {"critic_loss": critic_loss.detach(), "actor_loss": actor_loss.detach()}


def _first(active: list[bool]) -> int:
    return active.index(True)


class StackedIQL(_GaussianActorMixin, StackedModel):
    """IQL (``IQL._gradient_step``), stacked; the reward scale is kept per model."""

    algorithm = IQL
    shared = (*_COMMON, "expectile", "beta", "max_weight")

    def _build(self) -> None:
        ms = self.models
        self.critic = StackedMLP.from_ensembles([m.critic.q_net for m in ms])
        self.critic_target = StackedMLP.from_ensembles([m.critic_target.q_net for m in ms], requires_grad=False)
        self.value = StackedMLP.from_ensembles([m.value_net for m in ms])
        self.actor, self.log_std_param = _gaussian_actor(ms)
        self.critic_opt = self._adam([*self.critic.slots, *self.value.slots], [m.critic.optimizer for m in ms])
        self.actor_opt = self._adam(self._actor_slots(), [m.actor.optimizer for m in ms])
        ref = ms[0]
        self.expectile, self.beta, self.max_weight = float(ref.expectile), float(ref.beta), float(ref.max_weight)
        self.polyak = ([s.param for s in self.critic.slots], [s.param for s in self.critic_target.slots])

    def _step(self, batch: StackedBatch, noise: dict[str, th.Tensor], active: list[bool]) -> dict[str, th.Tensor]:
        obs, actions = batch.observations, batch.actions
        scale = th.tensor([float(m.reward_scale_value) for m in self.models], device=obs.device).view(-1, 1, 1)
        rewards = batch.rewards * scale
        with th.no_grad():
            q_target = self.critic_target(_sa(obs, actions)).amin(dim=1)
            target = rewards + self.gamma * (1.0 - batch.dones) * self.value(batch.next_observations)[:, 0]
        critic_loss = _td(self.critic(_sa(obs, actions)), target, batch)
        u = q_target - self.value(obs)[:, 0]
        value_loss = batch.mean(th.where(u < 0, 1.0 - self.expectile, self.expectile) * u.square())
        self.critic_opt.zero_grad()
        (critic_loss + value_loss).sum().backward()
        self.critic_opt.step()

        with th.no_grad():
            weights = th.exp(self.beta * (q_target - self.value(obs)[:, 0])).clamp(max=self.max_weight)[..., 0]
        mean, log_std = th.tanh(self._mu(obs)), self._log_std()
        actor_loss = -batch.mean((weights * _gaussian_log_prob(mean, log_std, actions)).unsqueeze(-1))
        self.actor_opt.zero_grad()
        actor_loss.sum().backward()
        self.actor_opt.step()
        _polyak(self.polyak, self.tau)
        return {"critic_loss": critic_loss.detach(), "value_loss": value_loss.detach(),
                "actor_loss": actor_loss.detach()}


class StackedTD3BC(StackedModel):
    """TD3+BC (``TD3BC._gradient_step``), stacked."""

    algorithm = TD3BC
    shared = (*_COMMON, "policy_delay", "target_policy_noise", "target_noise_clip", "alpha")

    def _build(self) -> None:
        ms = self.models
        act = type(ms[0].policy.actor.mu[-1])  # the output squashing (Tanh)
        if act is not th.nn.Tanh:
            raise ValueError("stacked TD3 actors need a tanh output")
        self.critic = StackedMLP.from_ensembles([m.critic.q_net for m in ms])
        self.critic_target = StackedMLP.from_ensembles([m.critic_target.q_net for m in ms], requires_grad=False)
        activation = ms[0].policy.actor.activation_fn if hasattr(ms[0].policy.actor, "activation_fn") else th.nn.ReLU
        self.actor = StackedMLP.from_linears([[[lin] for lin in linears_of(m.actor.mu)] for m in ms], activation)
        self.actor_target = StackedMLP.from_linears(
            [[[lin] for lin in linears_of(m.actor_target.mu)] for m in ms], activation, requires_grad=False
        )
        self.critic_opt = self._adam(self.critic.slots, [m.critic.optimizer for m in ms])
        self.actor_opt = self._adam(self.actor.slots, [m.actor.optimizer for m in ms])
        ref = ms[0]
        self.delay = int(ref.policy_delay)
        self.policy_noise, self.noise_clip = float(ref.target_policy_noise), float(ref.target_noise_clip)
        self.polyak = (
            [s.param for s in (*self.critic.slots, *self.actor.slots)],
            [s.param for s in (*self.critic_target.slots, *self.actor_target.slots)],
        )

    def _actor_slots(self) -> list[Slot]:
        return self.actor.slots

    def noise_tail(self, model: Any) -> dict[str, tuple[int, ...]]:
        return {"target": (self.act_dim,)}

    def draw_noise(self, model: Any, batch_size: int) -> dict[str, th.Tensor]:
        return {"target": th.randn(batch_size, self.act_dim, device=model.device)}

    def _next_value(self, batch: StackedBatch, next_actions: th.Tensor, next_q: th.Tensor) -> th.Tensor:
        return next_q

    def _actor_loss(self, batch: StackedBatch, pi: th.Tensor) -> th.Tensor:
        first = self.critic(_sa(batch.observations, pi), detached=True)[:, 0]  # (K, B, 1), first critic
        q_pi = first
        alpha = float(self.models[0].alpha)
        lam = alpha / batch.mean(q_pi.abs()).detach()
        return -lam * batch.mean(q_pi) + batch.mean((pi - batch.actions).square())

    def _step(self, batch: StackedBatch, noise: dict[str, th.Tensor], active: list[bool]) -> dict[str, th.Tensor]:
        obs, actions = batch.observations, batch.actions
        with th.no_grad():
            eps = (noise["target"] * self.policy_noise).clamp_(-self.noise_clip, self.noise_clip)
            next_actions = (th.tanh(self.actor_target(batch.next_observations)[:, 0]) + eps).clamp_(-1.0, 1.0)
            next_q = self.critic_target(_sa(batch.next_observations, next_actions)).amin(dim=1)
            next_v = self._next_value(batch, next_actions, next_q)
            target = batch.rewards + self.gamma * (1.0 - batch.dones) * next_v
        critic_loss = _td(self.critic(_sa(obs, actions)), target, batch)
        self.critic_opt.zero_grad()
        critic_loss.sum().backward()
        self.critic_opt.step()
        losses = {"critic_loss": critic_loss.detach()}
        phases = {self.models[k]._n_updates % self.delay == 0 for k, on in enumerate(active) if on}
        if len(phases) > 1:
            raise RuntimeError("the stacked models' policy-delay phases differ: they cannot share a step")
        if phases.pop():
            actor_loss = self._actor_loss(batch, th.tanh(self.actor(obs)[:, 0]))
            self.actor_opt.zero_grad()
            actor_loss.sum().backward()
            self.actor_opt.step()
            _polyak(self.polyak, self.tau)
            losses["actor_loss"] = actor_loss.detach()
        return losses


class StackedReBRAC(StackedTD3BC):
    """ReBRAC (``ReBRAC._gradient_step``), stacked: each model's BC coefficients (its online schedule)."""

    algorithm = ReBRAC
    shared = (*_COMMON, "policy_delay", "target_policy_noise", "target_noise_clip")

    def _coefficients(self) -> tuple[th.Tensor, th.Tensor]:
        pairs = [m.bc_coefficients() for m in self.models]
        device = self.models[0].device
        return (th.tensor([a for a, _ in pairs], device=device).view(-1, 1, 1),
                th.tensor([c for _, c in pairs], device=device).view(-1, 1, 1))

    def _next_value(self, batch: StackedBatch, next_actions: th.Tensor, next_q: th.Tensor) -> th.Tensor:
        beta_critic = self._coefficients()[1]
        if not bool((beta_critic != 0).any()):
            return next_q
        assert batch.next_actions is not None and batch.next_action_mask is not None
        penalty = (next_actions - batch.next_actions).square().sum(dim=-1, keepdim=True) * batch.next_action_mask
        return next_q - beta_critic * penalty

    def _actor_loss(self, batch: StackedBatch, pi: th.Tensor) -> th.Tensor:
        q_pi = self.critic(_sa(batch.observations, pi), detached=True).amin(dim=1)
        lam = 1.0 / batch.mean(q_pi.abs()).detach()
        bc = (pi - batch.actions).square().sum(dim=-1, keepdim=True)
        return batch.mean(-lam.view(-1, 1, 1) * q_pi + self._coefficients()[0] * bc)


class StackedCQL(StackedModel):
    """CQL (``CQL._gradient_step``), stacked: the Lagrange multiplier and the SAC temperature per model."""

    algorithm = CQL
    shared = (*_COMMON, "n_action_samples", "conservative_weight", "alpha_threshold", "backup",
              "target_update_interval", "target_entropy", "alpha_learning_rate")

    def _build(self) -> None:
        ms = self.models
        ref = ms[0]
        self.critic = StackedMLP.from_ensembles([m.critic.q_net for m in ms])
        self.critic_target = StackedMLP.from_ensembles([m.critic_target.q_net for m in ms], requires_grad=False)
        layers = [[[lin] for lin in linears_of(m.actor.latent_pi)] + [[m.actor.mu, m.actor.log_std]] for m in ms]
        activation = getattr(ref.actor, "activation_fn", th.nn.ReLU)
        self.actor = StackedMLP.from_linears(layers, activation)
        self.critic_opt = self._adam(self.critic.slots, [m.critic.optimizer for m in ms])
        self.actor_opt = self._adam(self.actor.slots, [m.actor.optimizer for m in ms])
        self.log_alpha: Slot | None = None
        self.alpha_opt: StackedAdam | None = None
        if ref.alpha_optimizer is not None:
            self.log_alpha = vector_slot([m.log_alpha for m in ms])
            self.alpha_opt = self._adam([self.log_alpha], [m.alpha_optimizer for m in ms])
        self.log_ent: Slot | None = None
        self.ent_opt: StackedAdam | None = None
        if ref.ent_coef_optimizer is not None:
            if any(m.ent_coef_optimizer is None for m in ms):
                raise ValueError("some models learn their temperature and others do not")
            self.log_ent = vector_slot([m.log_ent_coef for m in ms])
            self.ent_opt = self._adam([self.log_ent], [m.ent_coef_optimizer for m in ms])
        else:
            self.ent_fixed = th.stack([m.ent_coef_tensor.reshape(()) for m in ms]).view(-1, 1, 1)
        self.n_samples = int(ref.n_action_samples)
        self.backup = ref.backup
        self.weight, self.threshold = float(ref.conservative_weight), float(ref.alpha_threshold)
        self.target_entropy = float(ref.target_entropy)
        self.interval = int(ref.target_update_interval)
        self.calibrated = isinstance(ref, CalQL)
        self.polyak = ([s.param for s in self.critic.slots], [s.param for s in self.critic_target.slots])

    def _actor_slots(self) -> list[Slot]:
        return self.actor.slots

    def noise_tail(self, model: Any) -> dict[str, tuple[int, ...]]:
        k, a = self.n_samples, self.act_dim
        tail = {"pi": (k, a), "pi_next": (k, a), "random": (k, a)}
        if self.backup == "sampled":
            tail["backup"] = (a,)
        tail["actor"] = (a,)
        return tail

    def draw_noise(self, model: Any, batch_size: int) -> dict[str, th.Tensor]:
        k, a = self.n_samples, self.act_dim
        d = model.device
        out = {"pi": th.randn(batch_size, k, a, device=d), "pi_next": th.randn(batch_size, k, a, device=d),
               "random": th.empty(batch_size, k, a, device=d).uniform_(-1.0, 1.0)}
        if self.backup == "sampled":
            out["backup"] = th.randn(batch_size, a, device=d)
        out["actor"] = th.randn(batch_size, a, device=d)
        return out

    def _dist(self, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        out = self.actor(obs)[:, 0]
        return out[..., : self.act_dim], out[..., self.act_dim :].clamp(-20.0, 2.0)

    def _bound(self, q_pi: th.Tensor, batch: StackedBatch) -> th.Tensor:
        if not self.calibrated:
            return q_pi
        assert batch.returns_to_go is not None
        return th.maximum(q_pi, batch.returns_to_go.unsqueeze(1))  # (K, n, B, S) vs (K, 1, B, 1)

    def _step(self, batch: StackedBatch, noise: dict[str, th.Tensor], active: list[bool]) -> dict[str, th.Tensor]:
        obs, actions, next_obs = batch.observations, batch.actions, batch.next_observations
        k_models, b = obs.shape[:2]
        s = self.n_samples
        mean, log_std = self._dist(obs)
        with th.no_grad():
            next_mean, next_log_std = self._dist(next_obs)
            a_pi, log_pi = _squashed(mean.detach().unsqueeze(2), log_std.detach().unsqueeze(2), noise["pi"])
            a_pi_next, log_pi_next = _squashed(next_mean.unsqueeze(2), next_log_std.unsqueeze(2), noise["pi_next"])
            a_random = noise["random"]
            if self.backup == "deterministic":
                next_q = self.critic_target(_sa(next_obs, th.tanh(next_mean))).amin(dim=1)
            elif self.backup == "sampled":
                a_next = _squashed(next_mean, next_log_std, noise["backup"])[0]
                next_q = self.critic_target(_sa(next_obs, a_next)).amin(dim=1)
            else:
                next_q = (self.critic_target(_sa(next_obs, a_pi_next)).amin(dim=1).view(k_models, b, s)
                          .amax(dim=-1, keepdim=True))
            target = batch.rewards + self.gamma * (1.0 - batch.dones) * next_q
        sampled = th.cat([a_random, a_pi, a_pi_next], dim=2)  # (K, B, 3S, a)
        inputs = th.cat([_sa(obs, actions), _sa(obs, sampled)], dim=1)
        q_all = self.critic(inputs, exact_rows=b)  # (K, n, B + B·3S, 1)
        n = q_all.shape[1]
        q_data = q_all[:, :, :b]
        q = q_all[:, :, b:].reshape(k_models, n, b, 3 * s)
        q_random = q[..., :s]
        q_pi = self._bound(q[..., s : 2 * s], batch)
        q_pi_next = self._bound(q[..., 2 * s :], batch)
        log_u = -self.act_dim * math.log(2.0)
        terms = th.cat([q_random - log_u, q_pi - log_pi.unsqueeze(1), q_pi_next - log_pi_next.unsqueeze(1)], dim=-1)
        logsumexp = th.logsumexp(terms, dim=-1, keepdim=True)  # (K, n, B, 1)
        rows = batch.mask.unsqueeze(1)
        gap_mean = ((logsumexp - q_data) * rows).sum(dim=(2, 3)) / batch.count.view(-1, 1)  # (K, n)
        gap = self.weight * (gap_mean - self.threshold)

        losses: dict[str, th.Tensor] = {}
        if self.alpha_opt is not None and self.log_alpha is not None:
            alpha_loss = -(self.log_alpha.param.view(-1, 1).exp().clamp(0.0, 1e6) * gap.detach()).mean(dim=1)
            self.alpha_opt.zero_grad()
            alpha_loss.sum().backward()
            self.alpha_opt.step()
            losses["alpha_loss"] = alpha_loss.detach()
            alpha = self.log_alpha.param.detach().view(-1, 1).exp().clamp(0.0, 1e6)
        else:
            alpha = th.stack([m.log_alpha.detach().exp().clamp(0.0, 1e6).reshape(()) for m in self.models]).view(-1, 1)
        q_loss = _td(q_data, target, batch)
        conservative_loss = (alpha * gap).sum(dim=1)
        self.critic_opt.zero_grad()
        (q_loss + conservative_loss).sum().backward()
        self.critic_opt.step()

        actions_pi, log_prob = _squashed(mean, log_std, noise["actor"])  # (K, B, a), (K, B)
        if self.ent_opt is not None and self.log_ent is not None:
            log_ent = self.log_ent.param.view(-1, 1)
            ent_loss = -((log_ent.exp() * (log_prob.detach() + self.target_entropy)) * batch.mask[..., 0]).sum(
                dim=1) / batch.count
            self.ent_opt.zero_grad()
            ent_loss.sum().backward()
            self.ent_opt.step()
            losses["ent_coef_loss"] = ent_loss.detach()
            ent_coef = self.log_ent.param.detach().exp().view(-1, 1, 1)
        else:
            ent_coef = self.ent_fixed
        q_actor = self.critic(_sa(obs, actions_pi), detached=True).amin(dim=1)  # (K, B, 1)
        actor_loss = batch.mean(ent_coef * log_prob.unsqueeze(-1) - q_actor)
        self.actor_opt.zero_grad()
        actor_loss.sum().backward()
        self.actor_opt.step()
        if self.models[_first(active)]._n_updates % self.interval == 0:
            _polyak(self.polyak, self.tau)
        losses.update(critic_loss=q_loss.detach(), conservative_loss=conservative_loss.detach(),
                      alpha=alpha[:, 0], actor_loss=actor_loss.detach(), ent_coef=ent_coef.reshape(-1))
        return losses


class StackedCalQL(StackedCQL):
    """Cal-QL (``CalQL._gradient_step``: CQL with the return-to-go bound), stacked."""

    algorithm = CalQL
    shared = (*StackedCQL.shared, "running_returns_to_go")


_STACKS: dict[type, type[StackedModel]] = {
    cls.algorithm: cls for cls in (StackedAWAC, StackedIQL, StackedTD3BC, StackedReBRAC, StackedCQL, StackedCalQL)
}


def stackable_class(cls: type) -> bool:
    """Whether models of ``cls`` have a stacked implementation (exactly that class, not a subclass)."""
    return cls in _STACKS
