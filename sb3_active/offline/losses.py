"""The offline-RL losses, one short function each, in the papers' symbols.

Shapes: ``B`` batch, ``n`` critics, ``K`` sampled actions per state. Q-values of an
ensemble are ``(n, B, 1)`` (dataset actions) or ``(n, B, K)`` (sampled actions).
"""

from __future__ import annotations

import math

import torch as th
import torch.nn.functional as F


def td_loss(q: th.Tensor, target: th.Tensor) -> th.Tensor:
    """Sum over critics of the mean squared TD error: ``sum_i E_B[(Q_i - y)^2]``.

    :param q: ``(n, B, 1)`` Q-values of the dataset actions
    :param target: ``(B, 1)`` TD target ``y = r + gamma (1 - d) V'``
    """
    return F.mse_loss(q, target.expand_as(q)) * q.shape[0]


def expectile_loss(u: th.Tensor, tau: float) -> th.Tensor:
    """IQL's expectile regression ``E[ |tau - 1(u < 0)| u^2 ]`` with ``u = Q(s, a) - V(s)``."""
    weight = th.where(u < 0, 1.0 - tau, tau)
    return (weight * u.square()).mean()


def awr_weights(advantage: th.Tensor, beta: float, max_weight: float) -> th.Tensor:
    """IQL's advantage weights ``min(exp(beta * A), max_weight)``."""
    return th.exp(beta * advantage).clamp(max=max_weight)


def awac_weights(advantage: th.Tensor, lam: float) -> th.Tensor:
    """AWAC's weights ``B * softmax_B(A / lambda)`` (normalised over the batch, mean 1)."""
    return F.softmax(advantage / lam, dim=0) * advantage.shape[0]


def td3bc_actor_loss(q_pi: th.Tensor, pi: th.Tensor, actions: th.Tensor, alpha: float) -> th.Tensor:
    """TD3+BC: ``-lambda E[Q(s, pi(s))] + E[(pi(s) - a)^2]`` with ``lambda = alpha / E|Q|`` (no gradient).

    :param q_pi: ``(B, 1)`` first critic's ``Q(s, pi(s))``
    :param pi: ``(B, act_dim)`` actor actions; ``actions`` the dataset actions
    """
    lam = alpha / q_pi.abs().mean().detach()
    return -lam * q_pi.mean() + (pi - actions).square().mean()


def rebrac_actor_loss(q_pi: th.Tensor, pi: th.Tensor, actions: th.Tensor, beta_actor: float) -> th.Tensor:
    """ReBRAC actor: ``E[-Q(s, pi(s)) / E|Q| + beta_actor ||pi(s) - a||^2]``.

    :param q_pi: ``(B, 1)`` ``min_i Q_i(s, pi(s))``
    """
    lam = 1.0 / q_pi.abs().mean().detach()
    bc = (pi - actions).square().sum(dim=1, keepdim=True)
    return (-lam * q_pi + beta_actor * bc).mean()


def rebrac_critic_penalty(
    next_pi: th.Tensor, next_actions: th.Tensor, next_action_mask: th.Tensor, beta_critic: float
) -> th.Tensor:
    """ReBRAC critic BC term ``beta_critic ||a' - a'_D||^2`` subtracted from ``Q(s', a')``.

    :param next_pi: ``(B, act_dim)`` the (smoothed) target action ``a'`` at ``s'``
    :param next_actions: ``(B, act_dim)`` the action logged at ``s'``
    :param next_action_mask: ``(B, 1)`` 0 where no action was logged at ``s'`` (episode end)
    :return: ``(B, 1)``
    """
    return beta_critic * (next_pi - next_actions).square().sum(dim=1, keepdim=True) * next_action_mask


def uniform_log_density(act_dim: int) -> float:
    """``log(1 / 2^act_dim)``: density of the uniform distribution on ``[-1, 1]^act_dim``."""
    return -act_dim * math.log(2.0)


def cql_logsumexp(
    q_random: th.Tensor,
    q_pi: th.Tensor,
    log_pi: th.Tensor,
    q_pi_next: th.Tensor,
    log_pi_next: th.Tensor,
    act_dim: int,
) -> th.Tensor:
    """CQL's importance-sampled ``log sum_a exp Q(s, a)`` (d3rlpy / CQL(H)).

    ``logsumexp_k`` over the ``3K`` terms ``Q(s, a_rand) - log U``, ``Q(s, a_pi) - log pi(a_pi|s)``
    and ``Q(s, a'_pi) - log pi(a'_pi|s')`` (actions sampled at ``s`` and at ``s'``, all evaluated at ``s``).

    :param q_random: ``(n, B, K)`` Q of uniform actions; ``q_pi``/``q_pi_next`` ``(n, B, K)``
    :param log_pi: ``(B, K)`` log-densities of the policy samples; ``log_pi_next`` likewise
    :return: ``(n, B, 1)``
    """
    terms = th.cat(
        [q_random - uniform_log_density(act_dim), q_pi - log_pi, q_pi_next - log_pi_next],
        dim=-1,
    )
    return th.logsumexp(terms, dim=-1, keepdim=True)


def calql_lower_bound(q_pi: th.Tensor, returns_to_go: th.Tensor) -> th.Tensor:
    """Cal-QL: ``max(Q(s, a_pi), G(s))``, the policy-action Q bounded below by the MC return-to-go.

    :param q_pi: ``(n, B, K)``
    :param returns_to_go: ``(B, 1)`` (``-inf`` where there is no bound)
    """
    return th.maximum(q_pi, returns_to_go)


def conservative_penalty(
    logsumexp: th.Tensor, q_data: th.Tensor, conservative_weight: float, alpha_threshold: float
) -> th.Tensor:
    """Per-critic CQL term ``w (E_B[logsumexp_a Q(s, a) - Q(s, a_D)] - tau)``, ``(n,)``.

    It is multiplied by the Lagrange multiplier ``alpha`` in the critic loss.
    """
    return conservative_weight * ((logsumexp - q_data).mean(dim=(1, 2)) - alpha_threshold)
