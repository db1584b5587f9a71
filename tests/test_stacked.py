"""Stacked training (``sb3_active.offline.stacked``): ``K`` models trained as one stacked model make, from the
same weights, batches and noise, the updates their own ``_gradient_step`` makes — to float rounding — with
their own learning rates and batch sizes, and a model left out of a step is left exactly as it was."""

from __future__ import annotations

import copy

import pytest
import torch as th

from sb3_active.offline import AWAC, CQL, IQL, TD3BC, CalQL, ReBRAC
from sb3_active.offline.buffers import OfflineReplaySamples
from sb3_active.offline.stacked import stack_key, stack_models, stackable
from tests.test_offline_gradient_steps import ACT_DIM, OBS_DIM, _Env

SCALE_TOL = 1e-5  # of each tensor's largest entry: rounding differences are ~3e-7 of it


def assert_close(x: th.Tensor, y: th.Tensor, what: str) -> None:
    scale = float(y.abs().max()) if y.numel() else 0.0
    diff = float((x - y).abs().max()) if y.numel() else 0.0
    assert diff <= SCALE_TOL * scale + 1e-9, f"{what}: differs by {diff:.3g} (largest entry {scale:.3g})"


def random_batch(rows: int, seed: int, cls: type) -> OfflineReplaySamples:
    g = th.Generator().manual_seed(seed)
    rtg = th.randn(rows, 1, generator=g) * 3
    rtg[::4] = -float("inf")  # rows of a running online episode: no bound
    return OfflineReplaySamples(
        observations=th.rand(rows, OBS_DIM, generator=g) * 2 - 1,
        actions=th.rand(rows, ACT_DIM, generator=g) * 1.8 - 0.9,
        next_observations=th.rand(rows, OBS_DIM, generator=g) * 2 - 1,
        dones=(th.rand(rows, 1, generator=g) < 0.2).float(),
        rewards=th.rand(rows, 1, generator=g) * 2 - 0.5,
        returns_to_go=rtg if cls is CalQL else None,
        next_actions=th.rand(rows, ACT_DIM, generator=g) * 2 - 1 if cls is ReBRAC else None,
        next_action_mask=(th.rand(rows, 1, generator=g) < 0.8).float() if cls is ReBRAC else None,
    )


CASES = {
    "awac": (AWAC, {}),
    "awac-paper-backup": (AWAC, {"soft_backup": False, "n_action_samples": 3}),
    "iql": (IQL, {"reward_scale": 2.0}),
    "td3bc": (TD3BC, {}),
    "rebrac": (ReBRAC, {"policy_kwargs": {"net_arch": [16, 16], "critic_layer_norm": True}}),
    "cql": (CQL, {"n_action_samples": 4}),
    "cql-sampled-backup": (CQL, {"n_action_samples": 3, "backup": "sampled", "ent_coef": 0.2}),
    "calql": (CalQL, {"n_action_samples": 4}),
}


def make_models(cls: type, extra: dict, lrs: list[float]) -> list:
    models = []
    for i, lr in enumerate(lrs):
        kwargs = {"policy_kwargs": {"net_arch": [16, 16]}, **extra}
        models.append(cls("MlpPolicy", _Env(), learning_rate=lr, seed=i, device="cpu", **kwargs))
    # a few plain steps first, so every optimizer holds moments and a step count
    for i, m in enumerate(models):
        m.policy.set_training_mode(True)
        for t in range(3):
            th.manual_seed(100 * i + t)
            m._gradient_step(random_batch(6, 1000 * i + t, cls))
    return models


def assert_same_state(a, b) -> None:
    sa, sb = a.policy.state_dict(), b.policy.state_dict()
    for key in sa:
        if sa[key].is_floating_point():
            assert_close(sa[key], sb[key], key)
    for name in ("actor", "critic"):
        oa, ob = getattr(a, name).optimizer, getattr(b, name).optimizer
        for pa, pb in zip(oa.param_groups[0]["params"], ob.param_groups[0]["params"], strict=True):
            for key in ("exp_avg", "exp_avg_sq"):
                assert_close(oa.state[pa][key], ob.state[pb][key], f"{name} optimizer {key}")
            assert float(oa.state[pa]["step"]) == float(ob.state[pb]["step"])
    for name in ("log_alpha", "log_ent_coef"):
        if getattr(a, name, None) is not None:
            assert_close(getattr(a, name).detach(), getattr(b, name).detach(), name)
    assert a._n_updates == b._n_updates


def run_both(cls, extra, lrs, sizes, steps, online=False, skip=None):
    models = make_models(cls, extra, lrs)
    alone = [copy.deepcopy(m) for m in models]
    for m in [*models, *alone]:
        m.policy.set_training_mode(True)
        if online:
            m._online_phase = True
            m.fine_tune_horizon = 10
    stack = stack_models(models)
    for t in range(steps):
        batches, noises = [], []
        for k, (m, size) in enumerate(zip(alone, sizes, strict=True)):
            if skip is not None and skip == (k, t):
                batches.append(None)
                noises.append(None)
                continue
            batch = random_batch(size, 10_000 + 100 * k + t, cls)
            th.manual_seed(7 * k + t)
            m._gradient_step(batch)  # the model alone
            if online:
                m.n_online_steps += 1
            th.manual_seed(7 * k + t)  # the same stream for the stacked model's draws
            noises.append(stack.draw_noise(models[k], size))
            batches.append(batch)
        losses = stack.gradient_step(batches, noises)
        assert [x is None for x in losses] == [b is None for b in batches]
        if online:
            for m, b in zip(models, batches, strict=True):
                m.n_online_steps += b is not None
    stack.write_back()
    return models, alone


@pytest.mark.parametrize("case", list(CASES))
def test_a_stacked_step_is_each_models_own_step(case) -> None:
    cls, extra = CASES[case]
    models, alone = run_both(cls, extra, lrs=[3e-4, 1e-3, 5e-4], sizes=[8, 5, 8], steps=4)
    for stacked, single in zip(models, alone, strict=True):
        assert_same_state(stacked, single)
    # and the step moved the weights: the comparison is not of untouched models
    before = make_models(cls, extra, [3e-4])[0]
    moved = [
        (before.policy.state_dict()[k] - models[0].policy.state_dict()[k]).abs().max().item()
        for k in before.policy.state_dict() if before.policy.state_dict()[k].is_floating_point()
    ]
    assert max(moved) > 1e-4


def test_rebrac_online_keeps_each_models_bc_schedule() -> None:
    extra = {"online_actor_bc_decay_steps": "budget", "online_critic_bc": True}
    models, alone = run_both(ReBRAC, extra, lrs=[1e-3, 5e-4], sizes=[6, 8], steps=4, online=True)
    for stacked, single in zip(models, alone, strict=True):
        assert_same_state(stacked, single)
        assert stacked.n_online_steps == single.n_online_steps == 4


@pytest.mark.parametrize("case", ["iql", "calql"])
def test_a_model_left_out_of_a_step_is_unchanged(case) -> None:
    cls, extra = CASES[case]
    models, alone = run_both(cls, extra, lrs=[3e-4, 1e-3], sizes=[8, 6], steps=3, skip=(1, 1))
    for stacked, single in zip(models, alone, strict=True):
        assert_same_state(stacked, single)
    assert models[1]._n_updates == models[0]._n_updates - 1


def test_models_that_differ_in_more_than_lr_and_batch_size_are_not_stacked() -> None:
    a = IQL("MlpPolicy", _Env(), policy_kwargs={"net_arch": [16, 16]}, device="cpu")
    b = IQL("MlpPolicy", _Env(), policy_kwargs={"net_arch": [16, 16]}, expectile=0.9, device="cpu")
    c = IQL("MlpPolicy", _Env(), policy_kwargs={"net_arch": [16, 8]}, device="cpu")
    d = IQL("MlpPolicy", _Env(), policy_kwargs={"net_arch": [16, 16]}, batch_size=64, learning_rate=1e-3,
            device="cpu")
    assert "expectile" in stackable([a, b])
    assert "shape" in stackable([a, c])
    assert "classes" in stackable([a, TD3BC("MlpPolicy", _Env(), device="cpu")])
    assert stackable([a, d]) is None
    assert stack_key(a) == stack_key(d) != stack_key(b)
    with pytest.raises(ValueError, match="cannot be stacked"):
        stack_models([a, b])
