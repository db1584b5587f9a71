"""Unit tests of the offline losses and networks against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import FlattenExtractor

from sb3_active.offline import losses
from sb3_active.offline.networks import EnsembleCritic, gaussian_log_prob, squashed_gaussian_sample


def t(x) -> th.Tensor:
    return th.tensor(x, dtype=th.float32)


def test_td_loss_sums_critics_of_mean_squared_errors():
    q = t([[[1.0], [2.0]], [[3.0], [4.0]]])  # (n=2, B=2, 1)
    assert losses.td_loss(q, t([[0.0], [0.0]])).item() == pytest.approx((1 + 4) / 2 + (9 + 16) / 2)


def test_expectile_loss_weights_negative_residuals_by_one_minus_tau():
    # u = Q - V = [-1, 2], tau = 0.7: mean(0.3 * 1, 0.7 * 4)
    assert losses.expectile_loss(t([[-1.0], [2.0]]), 0.7).item() == pytest.approx((0.3 + 2.8) / 2)
    # tau = 0.5 is half the squared error
    assert losses.expectile_loss(t([3.0]), 0.5).item() == pytest.approx(4.5)


def test_awr_weights_are_clipped_exponentials():
    w = losses.awr_weights(t([0.0, 1.0, 10.0, -1.0]), beta=3.0, max_weight=100.0)
    assert w.tolist() == pytest.approx([1.0, math.exp(3.0), 100.0, math.exp(-3.0)])


def test_awac_weights_are_batch_softmax_times_batch_size():
    w = losses.awac_weights(t([0.0, math.log(3.0)]), lam=1.0)
    assert w.tolist() == pytest.approx([0.5, 1.5])
    # lambda scales the advantage: lam = 2 on A = [0, 2 ln 3] gives the same weights
    assert losses.awac_weights(t([0.0, 2 * math.log(3.0)]), lam=2.0).tolist() == pytest.approx([0.5, 1.5])


def test_td3bc_actor_loss_normalises_q_by_its_mean_absolute_value():
    q_pi = t([[1.0], [-3.0]])  # E|Q| = 2, lambda = 2.5 / 2
    pi, a = t([[0.5], [0.0]]), t([[0.0], [0.0]])
    expected = -1.25 * (-1.0) + (0.25 + 0.0) / 2
    assert losses.td3bc_actor_loss(q_pi, pi, a, alpha=2.5).item() == pytest.approx(expected)


def test_td3bc_lambda_carries_no_gradient():
    q_pi = t([[1.0], [3.0]]).requires_grad_(True)
    losses.td3bc_actor_loss(q_pi, t([[0.0], [0.0]]), t([[0.0], [0.0]]), alpha=2.5).backward()
    # d/dQ of -lambda * mean(Q) with lambda constant = -lambda / B
    assert q_pi.grad.flatten().tolist() == pytest.approx([-1.25 / 2, -1.25 / 2])


def test_rebrac_actor_loss_sums_bc_over_action_dims():
    q_pi = t([[1.0], [3.0]])  # lambda = 1 / 2
    pi = t([[1.0, 1.0], [0.0, 0.0]])
    per_row = [-0.5 * 1.0 + 0.1 * 2.0, -0.5 * 3.0 + 0.0]
    assert losses.rebrac_actor_loss(q_pi, pi, th.zeros(2, 2), beta_actor=0.1).item() == pytest.approx(
        sum(per_row) / 2
    )


def test_rebrac_critic_penalty_is_masked_where_no_next_action_exists():
    pen = losses.rebrac_critic_penalty(
        t([[1.0, 1.0], [1.0, 0.0]]), th.zeros(2, 2), t([[1.0], [0.0]]), beta_critic=0.01
    )
    assert pen.flatten().tolist() == pytest.approx([0.02, 0.0])


def test_cql_logsumexp_importance_weights_random_and_policy_samples():
    # n = 1, B = 1, K = 1, act_dim = 2: uniform density 1/4 -> + log 4
    lse = losses.cql_logsumexp(
        q_random=t([[[0.0]]]),
        q_pi=t([[[1.0]]]),
        log_pi=t([[0.5]]),
        q_pi_next=t([[[2.0]]]),
        log_pi_next=t([[1.0]]),
        act_dim=2,
    )
    assert lse.shape == (1, 1, 1)
    assert lse.item() == pytest.approx(math.log(4.0 + math.exp(0.5) + math.exp(1.0)))


def test_cql_logsumexp_with_several_samples_matches_explicit_sum():
    g = th.Generator().manual_seed(0)
    q_r, q_p, q_n = (th.randn(2, 3, 4, generator=g) for _ in range(3))
    lp, ln = th.randn(3, 4, generator=g), th.randn(3, 4, generator=g)
    lse = losses.cql_logsumexp(q_r, q_p, lp, q_n, ln, act_dim=3)
    explicit = th.log(
        (th.exp(q_r) * 8.0).sum(-1) + th.exp(q_p - lp).sum(-1) + th.exp(q_n - ln).sum(-1)
    ).unsqueeze(-1)
    assert th.allclose(lse, explicit, atol=1e-5)


def test_calql_lower_bound_takes_the_larger_of_q_and_return_to_go():
    out = losses.calql_lower_bound(t([[[1.0, 5.0], [0.0, -2.0]]]), t([[3.0], [-float("inf")]]))
    assert out.tolist() == [[[3.0, 5.0], [0.0, -2.0]]]


def test_conservative_penalty_per_critic():
    lse = t([[[3.0], [5.0]], [[1.0], [1.0]]])  # (n=2, B=2, 1)
    q_data = t([[[1.0], [1.0]], [[1.0], [1.0]]])
    gap = losses.conservative_penalty(lse, q_data, conservative_weight=5.0, alpha_threshold=1.0)
    assert gap.tolist() == pytest.approx([5.0 * (3.0 - 1.0), 5.0 * (0.0 - 1.0)])


def test_squashed_gaussian_log_prob_matches_torch_distributions():
    th.manual_seed(0)
    mean, log_std = th.randn(5, 3), th.randn(5, 3) * 0.3
    actions, log_prob = squashed_gaussian_sample(mean, log_std)
    base = th.distributions.Normal(mean, log_std.exp())
    dist = th.distributions.TransformedDistribution(base, [th.distributions.TanhTransform()])
    ref = dist.log_prob(actions.clamp(-1 + 1e-6, 1 - 1e-6)).sum(-1)
    assert th.allclose(log_prob, ref, atol=1e-3)
    many, many_lp = squashed_gaussian_sample(mean, log_std, 7)
    assert many.shape == (5, 7, 3) and many_lp.shape == (5, 7)
    assert many.abs().max() <= 1.0


def test_gaussian_log_prob_matches_torch_normal():
    mean, log_std, a = th.randn(4, 2), th.randn(2), th.randn(4, 2)
    ref = th.distributions.Normal(mean, log_std.exp()).log_prob(a).sum(-1)
    assert th.allclose(gaussian_log_prob(mean, log_std, a), ref, atol=1e-5)


@pytest.mark.parametrize("layer_norm", [False, True])
def test_ensemble_critic_equals_separate_mlps(layer_norm):
    obs_space = spaces.Box(-1, 1, (4,), np.float32)
    act_space = spaces.Box(-1, 1, (2,), np.float32)
    critic = EnsembleCritic(
        obs_space, act_space, [8, 8], FlattenExtractor(obs_space), 4, layer_norm=layer_norm
    )
    with th.no_grad():  # non-trivial LayerNorm affine parameters
        for p in critic.parameters():
            p.add_(0.1 * th.randn_like(p))
    obs, act = th.randn(5, 4), th.rand(5, 3, 2) * 2 - 1
    w, b, g, o = critic.q_net.params()

    def member(i: int, x: th.Tensor) -> th.Tensor:
        h = x
        for layer in range(3):
            h = h @ w[layer][i] + b[layer][i]
            if layer < 2:
                h = th.relu(h)
                if layer_norm:
                    h = th.nn.functional.layer_norm(h, (8,)) * g[layer][i] + o[layer][i]
        return h

    q_one = critic.q_values(obs, act[:, 0])
    q_many = critic.q_values(obs, act)
    assert q_one.shape == (2, 5, 1) and q_many.shape == (2, 5, 3)
    for i in range(2):
        assert th.allclose(q_one[i], member(i, th.cat([obs, act[:, 0]], 1)), atol=1e-5)
        for k in range(3):
            assert th.allclose(q_many[i, :, k], member(i, th.cat([obs, act[:, k]], 1))[:, 0], atol=1e-5)
    # SB3's ContinuousCritic interface
    q1, q2 = critic(obs, act[:, 0])
    assert th.allclose(q1, q_one[0]) and th.allclose(q2, q_one[1])
    assert th.allclose(critic.q1_forward(obs, act[:, 0]), q_one[0])


def test_detached_critic_params_pass_gradients_to_actions_only():
    obs_space = spaces.Box(-1, 1, (3,), np.float32)
    act_space = spaces.Box(-1, 1, (2,), np.float32)
    critic = EnsembleCritic(obs_space, act_space, [8], FlattenExtractor(obs_space), 3)
    actions = th.zeros(4, 2, requires_grad=True)
    critic.q_values(th.randn(4, 3), actions, critic.q_net.detached_params(slice(0, 1))).sum().backward()
    assert actions.grad is not None and actions.grad.abs().sum() > 0
    assert all(p.grad is None for p in critic.parameters())


@pytest.mark.parametrize("layer_norm", [False, True])
def test_bfloat16_critic_stays_close_to_float32_and_trains_float32_parameters(layer_norm):
    obs_space = spaces.Box(-1, 1, (4,), np.float32)
    act_space = spaces.Box(-1, 1, (2,), np.float32)
    exact = EnsembleCritic(
        obs_space, act_space, [64, 64], FlattenExtractor(obs_space), 4, layer_norm=layer_norm
    )
    fast = EnsembleCritic(
        obs_space,
        act_space,
        [64, 64],
        FlattenExtractor(obs_space),
        4,
        layer_norm=layer_norm,
        precision="bfloat16",
    )
    fast.load_state_dict(exact.state_dict())
    obs, act = th.randn(256, 4), th.rand(256, 2) * 2 - 1
    q_exact, q_fast = exact.q_values(obs, act), fast.q_values(obs, act)
    assert q_fast.dtype == th.float32
    assert (q_fast - q_exact).abs().max() < 0.02 * q_exact.abs().max() + 1e-3
    q_fast.sum().backward()
    assert all(p.grad is not None and p.grad.dtype == th.float32 for p in fast.parameters())
    with pytest.raises(ValueError, match="precision"):
        EnsembleCritic(obs_space, act_space, [8], FlattenExtractor(obs_space), 4, precision="float16")


def test_gaussian_actor_log_std_is_squashed_into_its_range_like_d3rlpy():
    from sb3_active.offline.networks import GaussianActor

    obs_space = spaces.Box(-1, 1, (3,), np.float32)
    act_space = spaces.Box(-1, 1, (2,), np.float32)
    actor = GaussianActor(
        obs_space, act_space, [8], FlattenExtractor(obs_space), 3, log_std_min=-5.0, log_std_max=2.0
    )
    _, log_std = actor.dist_params(th.zeros(1, 3))
    assert log_std.tolist() == pytest.approx([-1.5, -1.5])  # -5 + 7 * sigmoid(0)
    with th.no_grad():
        actor.log_std.fill_(50.0)
    assert actor.dist_params(th.zeros(1, 3))[1].tolist() == pytest.approx([2.0, 2.0])


@pytest.mark.parametrize("precision", ["float32", "bfloat16"])
def test_q_values_with_samples_matches_separate_passes(precision):
    obs_space = spaces.Box(-1, 1, (3,), np.float32)
    act_space = spaces.Box(-1, 1, (2,), np.float32)
    critic = EnsembleCritic(
        obs_space, act_space, [16, 16], FlattenExtractor(obs_space), 3, precision=precision
    )
    exact = EnsembleCritic(
        obs_space, act_space, [16, 16], FlattenExtractor(obs_space), 3, precision=precision
    )
    exact.load_state_dict(critic.state_dict())
    obs, act, sampled = th.randn(6, 3), th.rand(6, 2) * 2 - 1, th.rand(6, 4, 2) * 2 - 1
    q_data, q_samples = critic.q_values_with_samples(obs, act, sampled)
    assert q_data.shape == (2, 6, 1) and q_samples.shape == (2, 6, 4)
    assert th.allclose(q_data, exact.q_values(obs, act), atol=1e-6)  # dataset actions: exact output layer
    tol = 1e-5 if precision == "float32" else 2e-2
    assert th.allclose(q_samples, exact.q_values(obs, sampled), atol=tol, rtol=tol)
