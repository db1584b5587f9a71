"""Each ``_gradient_step``, assembled: on a fixed batch with fixed noise, the losses and the
parameters of every network after the update equal a recomputation written here from the
papers' equations (d3rlpy 2.x's form), within 1e-5.

The networks train with plain SGD (``optimizer_class=th.optim.SGD``) so that "parameters
after one update" is ``p - lr * grad``; the scalar Adam parameters (CQL's ``log alpha``, the
SAC temperature) take Adam's first step, ``p - lr * g / (|g| + eps)``. The noise is replayed
by seeding torch before the step and drawing the same tensors in the same order.
"""

from __future__ import annotations

import copy
import math

import gymnasium as gym
import numpy as np
import pytest
import torch as th
import torch.nn.functional as F
from gymnasium import spaces

from sb3_active.offline import AWAC, CQL, IQL, TD3BC, CalQL, ReBRAC
from sb3_active.offline.buffers import OfflineReplaySamples

B, OBS_DIM, ACT_DIM = 8, 3, 2
TOL = 1e-5


class _Env(gym.Env):
    observation_space = spaces.Box(-1.0, 1.0, (OBS_DIM,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (ACT_DIM,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(OBS_DIM, np.float32), {}

    def step(self, action):
        return np.zeros(OBS_DIM, np.float32), 0.0, True, False, {}


def fixed_batch() -> OfflineReplaySamples:
    g = th.Generator().manual_seed(123)
    return OfflineReplaySamples(
        observations=th.rand(B, OBS_DIM, generator=g) * 2 - 1,
        actions=th.rand(B, ACT_DIM, generator=g) * 1.8 - 0.9,
        next_observations=th.rand(B, OBS_DIM, generator=g) * 2 - 1,
        dones=th.tensor([0, 1, 0, 0, 1, 0, 0, 0], dtype=th.float32).view(-1, 1),
        rewards=th.rand(B, 1, generator=g) * 2 - 0.5,
        returns_to_go=th.tensor([5.0, -1.0, 0.2, 3.0, -float("inf"), 1.0, 0.0, 2.0]).view(-1, 1),
        next_actions=th.rand(B, ACT_DIM, generator=g) * 2 - 1,
        next_action_mask=th.tensor([1, 0, 1, 1, 0, 1, 1, 0], dtype=th.float32).view(-1, 1),
    )


SGD = {"net_arch": [16, 16], "optimizer_class": th.optim.SGD, "optimizer_kwargs": {}}


def lr_of(optimizer: th.optim.Optimizer) -> float:
    return optimizer.param_groups[0]["lr"]


def grads(loss: th.Tensor, module: th.nn.Module) -> list[th.Tensor]:
    params = list(module.parameters())
    out = th.autograd.grad(loss, params, allow_unused=True)
    return [th.zeros_like(p) if g is None else g for p, g in zip(params, out, strict=True)]


def sgd_step(module: th.nn.Module, g: list[th.Tensor], lr: float) -> None:
    with th.no_grad():
        for p, gi in zip(module.parameters(), g, strict=True):
            p.sub_(lr * gi)


def adam_first_step(p: th.Tensor, g: th.Tensor, lr: float) -> th.Tensor:
    return p - lr * g / (g.abs() + 1e-8)


def polyak(target: th.nn.Module, online: th.nn.Module, tau: float) -> None:
    with th.no_grad():
        for t, p in zip(target.parameters(), online.parameters(), strict=True):
            t.mul_(1 - tau).add_(tau * p)


def assert_same(module: th.nn.Module, reference: th.nn.Module, what: str) -> None:
    for (name, p), q in zip(module.named_parameters(), reference.parameters(), strict=True):
        np.testing.assert_allclose(
            p.detach().numpy(), q.detach().numpy(), atol=TOL, rtol=0, err_msg=f"{what}.{name}"
        )


def assert_loss(losses: dict[str, th.Tensor], key: str, expected: th.Tensor) -> None:
    np.testing.assert_allclose(float(losses[key]), float(expected.detach()), atol=TOL, rtol=1e-6, err_msg=key)


def normal_log_prob(mean: th.Tensor, log_std: th.Tensor, x: th.Tensor) -> th.Tensor:
    return th.distributions.Normal(mean, log_std.exp()).log_prob(x).sum(-1)


def tanh_gaussian(mean: th.Tensor, log_std: th.Tensor, eps: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """``a = tanh(u)``, ``u = mean + std eps``, and ``log pi(a) = log N(u) - sum log(1 - a^2)``."""
    if eps.dim() == 3:
        mean, log_std = mean.unsqueeze(1), log_std.unsqueeze(1)
    u = mean + log_std.exp() * eps
    a = th.tanh(u)
    return a, normal_log_prob(mean, log_std, u) - th.log(1 - a.square()).sum(-1)


# ---------------------------------------------------------------------- TD3+BC and ReBRAC
def _td3_critic_reference(model, ref, batch, beta_critic: float | None):
    """TD3 target with clipped smoothing noise; ReBRAC subtracts ``beta_c ||a' - a'_D||^2`` (masked)."""
    noise = (th.randn(B, ACT_DIM) * model.target_policy_noise).clamp(
        -model.target_noise_clip, model.target_noise_clip
    )
    with th.no_grad():
        a_next = (ref.actor_target(batch.next_observations) + noise).clamp(-1, 1)
        q_next = ref.critic_target.q_values(batch.next_observations, a_next).min(dim=0).values
        if beta_critic is not None:
            q_next = (
                q_next
                - beta_critic
                * ((a_next - batch.next_actions) ** 2).sum(1, keepdim=True)
                * batch.next_action_mask
            )
        y = batch.rewards + model.gamma * (1 - batch.dones) * q_next
    q = ref.critic.q_values(batch.observations, batch.actions)
    return ((q[0] - y) ** 2).mean() + ((q[1] - y) ** 2).mean()


@pytest.mark.parametrize("variant", ["td3bc", "rebrac_offline", "rebrac_online"])
def test_td3bc_and_rebrac_steps(variant):
    rebrac = variant != "td3bc"
    kwargs = {"policy_kwargs": SGD, "learning_rate": 0.05, "tau": 0.3, "seed": 0, "device": "cpu"}
    if rebrac:
        model = ReBRAC(
            "MlpPolicy", _Env(), beta_actor=0.7, beta_critic=0.4, online_actor_bc_decay_steps=10, **kwargs
        )
    else:
        model = TD3BC("MlpPolicy", _Env(), **kwargs)
    if variant == "rebrac_online":
        model._online_phase, model.n_online_steps = True, 3  # actor beta x 0.7, critic BC dropped
    beta_actor = {"td3bc": None, "rebrac_offline": 0.7, "rebrac_online": 0.7 * 0.7}[variant]
    beta_critic = {"td3bc": None, "rebrac_offline": 0.4, "rebrac_online": 0.0}[variant]
    batch = fixed_batch()
    ref = copy.deepcopy(model.policy)
    lr_c, lr_a = lr_of(model.critic.optimizer), lr_of(model.actor.optimizer)

    # step 1 (policy delay 2): the critic only, no actor, no Polyak
    th.manual_seed(1)
    losses = model._gradient_step(batch)
    th.manual_seed(1)
    critic_loss = _td3_critic_reference(model, ref, batch, beta_critic)
    assert_loss(losses, "critic_loss", critic_loss)
    assert "actor_loss" not in losses
    sgd_step(ref.critic, grads(critic_loss, ref.critic), lr_c)
    for net in ("critic", "actor", "critic_target", "actor_target"):
        assert_same(getattr(model.policy, net), getattr(ref, net), net)

    # step 2: critic, then the actor on the updated critic, then Polyak of both targets
    th.manual_seed(2)
    losses = model._gradient_step(batch)
    th.manual_seed(2)
    critic_loss = _td3_critic_reference(model, ref, batch, beta_critic)
    g_critic = grads(critic_loss, ref.critic)
    sgd_step(ref.critic, g_critic, lr_c)
    pi = ref.actor(batch.observations)
    q_pi = ref.critic.q_values(batch.observations, pi)
    if rebrac:  # min over critics, BC summed over action dims
        q = q_pi.min(dim=0).values
        actor_loss = (
            -q / q.abs().mean().detach() + beta_actor * ((pi - batch.actions) ** 2).sum(1, keepdim=True)
        ).mean()
    else:  # first critic, BC averaged
        q = q_pi[0]
        actor_loss = -2.5 / q.abs().mean().detach() * q.mean() + ((pi - batch.actions) ** 2).mean()
    assert_loss(losses, "critic_loss", critic_loss)
    assert_loss(losses, "actor_loss", actor_loss)
    sgd_step(ref.actor, grads(actor_loss, ref.actor), lr_a)
    polyak(ref.critic_target, ref.critic, 0.3)
    polyak(ref.actor_target, ref.actor, 0.3)
    for net in ("critic", "actor", "critic_target", "actor_target"):
        assert_same(getattr(model.policy, net), getattr(ref, net), net)
    # the actor loss reached the critic's gradients nowhere (detached critic in the actor loss)
    for p, g in zip(model.critic.parameters(), g_critic, strict=True):
        np.testing.assert_allclose(p.grad.numpy(), g.numpy(), atol=TOL)


# ---------------------------------------------------------------------- IQL
def test_iql_step():
    model = IQL(
        "MlpPolicy",
        _Env(),
        policy_kwargs=SGD,
        learning_rate=0.05,
        tau=0.3,
        reward_scale=2.0,
        seed=0,
        device="cpu",
    )
    batch = fixed_batch()
    ref = copy.deepcopy(model.policy)
    lr_c, lr_a = lr_of(model.critic.optimizer), lr_of(model.actor.optimizer)
    losses = model._gradient_step(batch)

    obs, act = batch.observations, batch.actions
    with th.no_grad():
        q_target = ref.critic_target.q_values(obs, act).min(dim=0).values
        y = 2.0 * batch.rewards + model.gamma * (1 - batch.dones) * ref.value_net(batch.next_observations)[0]
    q = ref.critic.q_values(obs, act)
    q_loss = ((q[0] - y) ** 2).mean() + ((q[1] - y) ** 2).mean()
    u = q_target - ref.value_net(obs)[0]
    v_loss = (th.where(u < 0, 0.3, 0.7) * u**2).mean()
    assert_loss(losses, "critic_loss", q_loss)
    assert_loss(losses, "value_loss", v_loss)
    g_critic, g_value = grads(q_loss + v_loss, ref.critic), grads(q_loss + v_loss, ref.value_net)
    sgd_step(ref.critic, g_critic, lr_c)
    sgd_step(ref.value_net, g_value, lr_c)
    with th.no_grad():  # advantage weights with the updated V
        w = th.exp(3.0 * (q_target - ref.value_net(obs)[0])).clamp(max=100.0).squeeze(-1)
    mean, log_std = ref.actor.dist_params(obs)
    actor_loss = -(w * normal_log_prob(mean, log_std.expand_as(mean), act)).mean()
    assert_loss(losses, "actor_loss", actor_loss)
    sgd_step(ref.actor, grads(actor_loss, ref.actor), lr_a)
    polyak(ref.critic_target, ref.critic, 0.3)
    for net in ("critic", "value_net", "actor", "critic_target"):
        assert_same(getattr(model.policy, net), getattr(ref, net), net)


# ---------------------------------------------------------------------- AWAC
@pytest.mark.parametrize("soft_backup", [True, False])
def test_awac_step(soft_backup):
    model = AWAC(
        "MlpPolicy",
        _Env(),
        policy_kwargs=SGD,
        learning_rate=0.05,
        tau=0.3,
        n_action_samples=3,
        soft_backup=soft_backup,
        seed=0,
        device="cpu",
    )
    batch = fixed_batch()
    ref = copy.deepcopy(model.policy)
    lr_c, lr_a = lr_of(model.critic.optimizer), lr_of(model.actor.optimizer)
    th.manual_seed(5)
    losses = model._gradient_step(batch)
    th.manual_seed(5)
    obs, act, nobs = batch.observations, batch.actions, batch.next_observations
    with th.no_grad():
        mean_n, log_std_n = ref.actor.dist_params(nobs)
        log_std_n = log_std_n.expand_as(mean_n)
        if soft_backup:  # d3rlpy: SAC's backup with temperature exp(0) = 1 on the pre-tanh mean
            pre_tanh = th.atanh(mean_n)
            a_next, log_pi = tanh_gaussian(pre_tanh, log_std_n, th.randn(B, ACT_DIM))
            v_next = ref.critic_target.q_values(nobs, a_next).min(dim=0).values - log_pi.unsqueeze(-1)
        else:  # the paper: a' ~ pi(.|s'), no entropy
            a_next = (mean_n + log_std_n.exp() * th.randn(B, ACT_DIM)).clamp(-1, 1)
            v_next = ref.critic_target.q_values(nobs, a_next).min(dim=0).values
        y = batch.rewards + model.gamma * (1 - batch.dones) * v_next
    q = ref.critic.q_values(obs, act)
    critic_loss = ((q[0] - y) ** 2).mean() + ((q[1] - y) ** 2).mean()
    assert_loss(losses, "critic_loss", critic_loss)
    sgd_step(ref.critic, grads(critic_loss, ref.critic), lr_c)
    mean, log_std = ref.actor.dist_params(obs)
    log_std = log_std.expand_as(mean)
    with th.no_grad():
        a_pi = (mean.unsqueeze(1) + log_std.exp().unsqueeze(1) * th.randn(B, 3, ACT_DIM)).clamp(-1, 1)
        q_data = ref.critic.q_values(obs, act).min(dim=0).values[:, 0]
        v = th.stack([ref.critic.q_values(obs, a_pi[:, k]).min(dim=0).values[:, 0] for k in range(3)]).mean(0)
        w = F.softmax(q_data - v, dim=0) * B
    actor_loss = -(w * normal_log_prob(mean, log_std, act)).sum()  # d3rlpy sums over the batch
    assert_loss(losses, "actor_loss", actor_loss)
    sgd_step(ref.actor, grads(actor_loss, ref.actor), lr_a)
    polyak(ref.critic_target, ref.critic, 0.3)
    for net in ("critic", "actor", "critic_target"):
        assert_same(getattr(model.policy, net), getattr(ref, net), net)


# ---------------------------------------------------------------------- CQL and Cal-QL
@pytest.mark.parametrize(
    ("cls", "backup"), [(CQL, "deterministic"), (CQL, "sampled"), (CQL, "max"), (CalQL, "deterministic")]
)
def test_cql_and_calql_steps(cls, backup):
    k = 3
    model = cls(
        "MlpPolicy",
        _Env(),
        policy_kwargs=SGD,
        learning_rate=0.05,
        actor_learning_rate=None,
        tau=0.3,
        n_action_samples=k,
        alpha_learning_rate=0.01,
        backup=backup,
        seed=0,
        device="cpu",
    )
    batch = fixed_batch()
    if cls is CQL:
        batch = batch._replace(returns_to_go=None)
    ref = copy.deepcopy(model.policy)
    log_alpha, log_temp = model.log_alpha.detach().clone(), model.log_ent_coef.detach().clone()
    lr_c, lr_a = lr_of(model.critic.optimizer), lr_of(model.actor.optimizer)
    lr_alpha, lr_temp = lr_of(model.alpha_optimizer), lr_of(model.ent_coef_optimizer)
    th.manual_seed(7)
    losses = model._gradient_step(batch)
    th.manual_seed(7)
    obs, act, nobs = batch.observations, batch.actions, batch.next_observations
    with th.no_grad():
        mean_n, log_std_n = ref.actor.dist_params(nobs)
        mean_s, log_std_s = ref.actor.dist_params(obs)
        a_pi, logp_pi = tanh_gaussian(mean_s, log_std_s, th.randn(B, k, ACT_DIM))
        a_pin, logp_pin = tanh_gaussian(mean_n, log_std_n, th.randn(B, k, ACT_DIM))
        a_rand = th.empty(B, k, ACT_DIM).uniform_(-1, 1)
        if backup == "deterministic":  # d3rlpy: min_i Q'_i(s', tanh(mu(s')))
            q_next = ref.critic_target.q_values(nobs, th.tanh(mean_n)).min(dim=0).values
        elif backup == "sampled":
            a_next, _ = tanh_gaussian(mean_n, log_std_n, th.randn(B, ACT_DIM))
            q_next = ref.critic_target.q_values(nobs, a_next).min(dim=0).values
        else:
            q_next = ref.critic_target.q_values(nobs, a_pin).min(dim=0).values.max(dim=1, keepdim=True).values
        y = batch.rewards + model.gamma * (1 - batch.dones) * q_next

    def q_at_s(a: th.Tensor) -> th.Tensor:  # (n, B, k) with the gradient to the critic
        return th.stack([ref.critic.q_values(obs, a[:, j]) for j in range(k)], dim=-1)[..., 0, :]

    q_data = ref.critic.q_values(obs, act)
    q_rand, q_pi, q_pin = q_at_s(a_rand), q_at_s(a_pi), q_at_s(a_pin)
    if cls is CalQL:  # Cal-QL: policy-action values bounded below by the return-to-go
        q_pi, q_pin = th.maximum(q_pi, batch.returns_to_go), th.maximum(q_pin, batch.returns_to_go)
    terms = th.cat([q_rand - ACT_DIM * math.log(0.5), q_pi - logp_pi, q_pin - logp_pin], dim=-1)
    lse = th.logsumexp(terms, dim=-1, keepdim=True)
    gap = 5.0 * ((lse - q_data).mean(dim=(1, 2)) - 10.0)  # w (E[lse - Q(s, a_D)] - tau), per critic

    la = log_alpha.clone().requires_grad_(True)
    alpha_loss = -(la.exp().clamp(0, 1e6) * gap.detach()).mean()
    (g_alpha,) = th.autograd.grad(alpha_loss, la)
    new_log_alpha = adam_first_step(log_alpha, g_alpha, lr_alpha)
    alpha = new_log_alpha.exp().clamp(0, 1e6)
    q_loss = ((q_data[0] - y) ** 2).mean() + ((q_data[1] - y) ** 2).mean()
    conservative = (alpha * gap).sum()
    assert_loss(losses, "alpha_loss", alpha_loss)
    assert_loss(losses, "critic_loss", q_loss)
    assert_loss(losses, "conservative_loss", conservative)
    np.testing.assert_allclose(model.log_alpha.detach().numpy(), new_log_alpha.numpy(), atol=TOL)
    sgd_step(ref.critic, grads(q_loss + conservative, ref.critic), lr_c)

    mean, log_std = ref.actor.dist_params(obs)
    a_new, logp = tanh_gaussian(mean, log_std, th.randn(B, ACT_DIM))
    lt = log_temp.clone().requires_grad_(True)
    temp_loss = -(lt.exp() * (logp.detach() - ACT_DIM)).mean()  # target entropy -|A|
    (g_temp,) = th.autograd.grad(temp_loss, lt)
    new_log_temp = adam_first_step(log_temp, g_temp, lr_temp)
    q_new = ref.critic.q_values(obs, a_new).min(dim=0).values
    actor_loss = (new_log_temp.exp() * logp.unsqueeze(-1) - q_new).mean()
    assert_loss(losses, "ent_coef_loss", temp_loss)
    assert_loss(losses, "actor_loss", actor_loss)
    np.testing.assert_allclose(model.log_ent_coef.detach().numpy(), new_log_temp.numpy(), atol=TOL)
    sgd_step(ref.actor, grads(actor_loss, ref.actor), lr_a)
    polyak(ref.critic_target, ref.critic, 0.3)
    for net in ("critic", "actor", "critic_target"):
        assert_same(getattr(model.policy, net), getattr(ref, net), net)
