"""Bootstrapping: on a 5-state chain with known discounted values, each algorithm's critic,
pretrained on exhaustive data, reaches those values.

The chain: one-hot state ``s = 0..4``, any action, reward ``R[s]``, then ``s + 1``; the
episode terminates after state 4. Half of the logged episodes are cut by a time limit
after state 2 (``truncations``, not ``terminations``), so a method that stopped
bootstrapping there would learn ``Q(2) = R[2]`` instead of ``R[2] + gamma V(3)``. Rewards
do not depend on the action, so ``Q(s, a) = V(s) = sum_k gamma^k R[s + k]`` for every
action and every policy, and only gamma, the target networks and the backups decide
the values. Tolerance: 0.12 (values up to 3.7, i.e. about 3 %) on the mean of each
critic over actions in [-0.6, 0.6].

Settings common to all: 32 x 32 networks, batch 128, learning rate 1e-3, tau 0.05
(faster target tracking than the default 0.005, so the test needs seconds), gamma 0.9.
ReBRAC runs with ``beta_critic=0``: its critic penalty, ``beta_c ||a' - a'_D||^2`` with
random logged actions, would shift the fixed point by design. AWAC's default
(d3rlpy's) backup is soft: its fixed point adds the policy's entropy ``E[-log pi]``
at every next state, which the test adds to the known values with the final policy.
CQL and Cal-QL run with ``alpha_learning_rate=1e-2``: on this chain the conservative gap
stays below its threshold, so the Lagrange multiplier falls to 0 and the fixed point is
the TD one; with the default 1e-4 it is still ~0.8 after the test's steps, and Cal-QL's
bound (which removes the push-down on policy actions valued below the return-to-go) then
lifts Q above the discounted values by ~0.15, as intended by the method.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_active.data import OfflineData
from sb3_active.offline import ALGORITHMS
from sb3_active.offline.networks import squashed_gaussian_sample

R = np.array([1.0, 0.5, 2.0, 0.0, 1.0])
GAMMA = 0.9
N = len(R)
OBS = spaces.Box(0.0, 1.0, (N,), np.float32)
ACT = spaces.Box(-1.0, 1.0, (1,), np.float32)


def true_values(bonus: np.ndarray | None = None) -> np.ndarray:
    """``V(s) = R[s] + gamma (V(s + 1) + bonus[s + 1])``, ``V`` past the end = 0."""
    bonus = np.zeros(N) if bonus is None else bonus
    v = np.zeros(N + 1)
    for s in reversed(range(N)):
        v[s] = R[s] + (GAMMA * (v[s + 1] + bonus[s + 1]) if s + 1 < N else 0.0)
    return v[:N]


def one_hot(states: np.ndarray) -> np.ndarray:
    out = np.zeros((len(states), N), np.float32)
    valid = states < N
    out[np.flatnonzero(valid), states[valid]] = 1.0
    return out


def chain_data(n_episodes: int = 200, seed: int = 0) -> OfflineData:
    rng = np.random.default_rng(seed)
    states, terms, truncs, ids = [], [], [], []
    for e in range(n_episodes):
        length = N if e % 2 == 0 else 3  # odd episodes: cut by a time limit after state 2
        states.append(np.arange(length))
        term = np.zeros(length)
        trunc = np.zeros(length)
        (term if length == N else trunc)[-1] = 1.0
        terms.append(term)
        truncs.append(trunc)
        ids.append(np.full(length, e))
    s = np.concatenate(states)
    return OfflineData(
        observations=one_hot(s),
        actions=rng.uniform(-1, 1, (len(s), 1)),
        rewards=R[s],
        next_observations=one_hot(s + 1),
        terminations=np.concatenate(terms),
        truncations=np.concatenate(truncs),
        episode_ids=np.concatenate(ids),
        observation_space=OBS,
        action_space=ACT,
        dataset_id="test/chain-values-v0",
    )


SETTINGS = {
    "td3bc": {},
    "rebrac": {"beta_critic": 0.0},
    "iql": {},
    "cql": {"actor_learning_rate": 1e-3, "n_action_samples": 4, "alpha_learning_rate": 1e-2},
    "calql": {"actor_learning_rate": 1e-3, "n_action_samples": 4, "alpha_learning_rate": 1e-2},
    "awac": {},
}
STEPS = {"cql": 1500, "calql": 1500, "awac": 3000}  # AWAC: its soft fixed point moves with the entropy


def _gym_env():
    import gymnasium as gym

    class Env(gym.Env):
        observation_space = OBS
        action_space = ACT

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            return one_hot(np.array([0]))[0], {}

        def step(self, action):
            return one_hot(np.array([0]))[0], 0.0, True, False, {}

    return Env()


@pytest.mark.parametrize("name", list(SETTINGS))
def test_critic_reaches_the_discounted_values_of_the_chain(name):
    data = chain_data()
    model = ALGORITHMS[name](
        "MlpPolicy",
        _gym_env(),
        learning_rate=1e-3,
        batch_size=128,
        tau=0.05,
        gamma=GAMMA,
        policy_kwargs={"net_arch": [32, 32]},
        seed=0,
        device="cpu",
        **SETTINGS[name],
    )
    model.pretrain(data, STEPS.get(name, 2000))
    obs = th.from_numpy(one_hot(np.arange(N)))
    grid = th.linspace(-0.6, 0.6, 7)
    with th.no_grad():
        q = th.stack([model.critic.q_values(obs, a.expand(N, 1)) for a in grid]).mean(0)[..., 0]  # (n, N)
    expected = true_values()
    if name == "awac":  # d3rlpy's soft backup: the fixed point adds E[-log pi(a'|s')] at each s'
        with th.no_grad():
            mean, log_std = model.actor.pre_tanh_params(obs)
            _, log_prob = squashed_gaussian_sample(mean, log_std, 4000)
        expected = true_values(bonus=-log_prob.mean(1).numpy())
    for i in range(q.shape[0]):
        np.testing.assert_allclose(q[i].numpy(), expected, atol=0.12, err_msg=f"{name} critic {i}")
    if name == "iql":
        with th.no_grad():
            v = model.value_net(obs)[0, :, 0].numpy()
        np.testing.assert_allclose(v, expected, atol=0.12, err_msg="iql V")
