"""BudgetLedger invariants and BudgetCallback inside a real SB3 learn()."""

from __future__ import annotations

import gymnasium as gym
import pytest
from stable_baselines3 import SAC

from sb3_active.callbacks import BudgetCallback, BudgetExceededError, BudgetLedger


def test_ledger_books_each_charge_once_and_never_goes_negative():
    ledger = BudgetLedger(100, 2, ["a", "b"])
    seen = []
    ledger.listeners.append(lambda i, kind, n: seen.append((i, kind, n)))
    ledger.charge(0, "train", 40)
    ledger.charge(1, "eval", 10)
    ledger.charge(1, "lost", 5)
    assert (ledger.spent, ledger.remaining) == (55, 45)
    assert ledger.counts == {"train": [40, 0], "eval": [0, 10], "lost": [0, 5]}
    assert ledger.lineage_total(1) == 15 and seen == [(0, "train", 40), (1, "eval", 10), (1, "lost", 5)]
    with pytest.raises(BudgetExceededError, match="exceed the budget of 100"):
        ledger.charge(0, "train", 46)
    assert ledger.spent == 55  # a refused charge books nothing
    with pytest.raises(ValueError, match=">= 0"):
        ledger.charge(0, "train", -1)
    with pytest.raises(ValueError, match="unknown transition kind"):
        ledger.charge(0, "warmup", 1)
    with pytest.raises(ValueError, match="lineage must be an index"):
        ledger.charge(2, "train", 1)
    ledger.charge(0, "train", 45)
    assert ledger.remaining == 0 and not ledger.can_afford(1) and ledger.can_afford(0)
    again = BudgetLedger.from_dict(ledger.to_dict())
    assert again.counts == ledger.counts and again.spent == 100 and again.names == ["a", "b"]
    assert ledger.summary()["per_lineage"]["b"] == {"train": 0, "eval": 10, "lost": 5}
    with pytest.raises(ValueError, match="non-negative integer"):
        BudgetLedger(-5, 1)


def _sac() -> SAC:
    env = gym.make("Pendulum-v1", max_episode_steps=50)
    return SAC(
        "MlpPolicy",
        env,
        policy_kwargs={"net_arch": [8]},
        learning_starts=0,
        batch_size=16,
        buffer_size=500,
        seed=0,
    )


def test_callback_charges_every_transition_and_keeps_the_last_one():
    model = _sac()
    ledger = BudgetLedger(1000, 1)
    model.learn(60, callback=BudgetCallback(ledger, 0, slice_steps=60))
    assert ledger.counts["train"] == [60] and model.num_timesteps == 60
    assert model.replay_buffer.size() == 60  # SB3 stopped by itself: the last transition was stored
    assert model._n_updates == 60  # ... and trained on
    model.learn(40, callback=BudgetCallback(ledger, 0, slice_steps=40), reset_num_timesteps=False)
    assert ledger.spent == 100 == model.num_timesteps


def test_callback_stops_learn_at_the_slice_or_the_budget():
    model = _sac()
    ledger = BudgetLedger(1000, 1)
    model.learn(500, callback=BudgetCallback(ledger, 0, slice_steps=30))
    assert ledger.spent == 30 == model.num_timesteps
    ledger = BudgetLedger(25, 1)
    model.learn(500, callback=BudgetCallback(ledger, 0), reset_num_timesteps=False)
    assert ledger.spent == 25 and ledger.remaining == 0
    before = model.num_timesteps
    with pytest.raises(BudgetExceededError, match="nothing was spent"):
        model.learn(10, callback=BudgetCallback(ledger, 0), reset_num_timesteps=False)
    assert model.num_timesteps == before and ledger.spent == 25
