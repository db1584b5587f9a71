"""rl-baselines3-zoo entries pasted unchanged as candidates: real entries of the zoo's hyperparams/*.yml
(tests/fixtures/rl_zoo/, copied verbatim with their source commit) load and build SB3 models; each zoo key
has the zoo's meaning or a clear mapping; the allowed-keys list offers only real hyperparameters."""

from __future__ import annotations

import re
import textwrap
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import yaml
from stable_baselines3.common.noise import NormalActionNoise, OrnsteinUhlenbeckActionNoise
from stable_baselines3.common.torch_layers import FlattenExtractor
from torch import nn

from sb3_active.callbacks import SelectionCallback
from sb3_active.experiments.build import build_model, resolve_hyperparams
from sb3_active.experiments.config import (
    ConfigError,
    ConfigWarning,
    load_config,
    parse_policy_kwargs,
)

FIXTURES = Path(__file__).resolve().parent / "fixtures" / "rl_zoo"

EXPERIMENT = """\
exp:
  env_id: {env_id}
  dataset: test/zoo/none-v0
  candidates:
{candidates}
  pretrain_steps: 10
  budget: 4000
  train_steps: 100
  eval_steps: 100
"""


def zoo_entry(algo_file: str, env_key: str) -> tuple[str, str]:
    """The text of one entry of a zoo file, as a user copies it: (what follows 'KEY:', the indented body)."""
    lines = (FIXTURES / f"{algo_file}.yml").read_text().splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith(f"{env_key}:"))
    head = lines[start][len(env_key) + 1 :]
    body = []
    for ln in lines[start + 1 :]:
        if re.match(r"^[A-Za-z]", ln):
            break
        body.append(ln)
    return head, "\n".join(body)


def paste(algo: str, *entries: tuple[str, str]) -> str:
    """Candidates whose ``hyperparams`` are zoo entries pasted as they are (anchors and merges included)."""
    out = []
    for head, body in entries:
        out.append(f"    - algo: {algo}\n      hyperparams:{head}\n" + textwrap.indent(body, "      "))
    return "\n".join(out)


def load_pasted(tmp_path: Path, candidates: str, env_id: str = "Hopper-v5"):
    path = tmp_path / "zoo.yml"
    path.write_text(EXPERIMENT.format(env_id=env_id, candidates=candidates))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        config = load_config(path)
    return config, [w for w in caught if issubclass(w.category, ConfigWarning)]


@pytest.fixture(scope="module")
def hopper():
    env = gym.make("Hopper-v5")
    yield env
    env.close()


@pytest.mark.parametrize(
    ("algo", "zoo_file"),
    [("sac", "sac"), ("td3", "td3"), ("tqc", "tqc")],
)
def test_real_mujoco_entries_paste_unchanged_and_build(tmp_path: Path, hopper, algo: str, zoo_file: str):
    """HalfCheetah-v4 (with its &mujoco-defaults anchor) and Hopper-v4 (<<: *mujoco-defaults) as two candidates."""
    candidates = paste(algo, zoo_entry(zoo_file, "HalfCheetah-v4"), zoo_entry(zoo_file, "Hopper-v4"))
    config, caught = load_pasted(tmp_path, candidates)
    assert len(config.candidates) == 2
    assert any("n_timesteps" in str(w.message) and "no meaning here" in str(w.message) for w in caught)
    zoo = yaml.safe_load((FIXTURES / f"{zoo_file}.yml").read_text())
    for spec, key in zip(config.candidates, ("HalfCheetah-v4", "Hopper-v4")):
        assert spec.policy == "MlpPolicy"
        assert "n_timesteps" not in spec.hyperparams and "policy" not in spec.hyperparams
        expected = {k: v for k, v in zoo[key].items() if k not in ("n_timesteps", "policy", "noise_type", "noise_std")}
        model = build_model(spec, hopper, seed=0, device="cpu")
        for k, v in expected.items():
            if k == "policy_kwargs":
                assert model.policy_kwargs["net_arch"] == parse_policy_kwargs(v)["net_arch"]
            elif k == "learning_rate":
                assert model.learning_rate == v
            elif k == "train_freq":
                assert model.train_freq.frequency == v
            else:
                assert getattr(model, k) == v, k
        if zoo[key].get("noise_type") == "normal":
            assert isinstance(model.action_noise, NormalActionNoise)
    if algo == "tqc":
        assert config.candidates[1].hyperparams["top_quantiles_to_drop_per_net"] == 5


def test_schedules_sde_and_ornstein_uhlenbeck_entries(tmp_path: Path, hopper):
    config, _ = load_pasted(
        tmp_path,
        paste("sac", zoo_entry("sac", "LunarLanderContinuous-v3"), zoo_entry("sac", "MountainCarContinuous-v0")),
    )
    lunar, car = (build_model(spec, hopper, seed=0, device="cpu") for spec in config.candidates)
    assert lunar.lr_schedule(1.0) == pytest.approx(7.3e-4) and lunar.lr_schedule(0.5) == pytest.approx(3.65e-4)
    assert car.use_sde and car.policy_kwargs["log_std_init"] == -3.67
    config, _ = load_pasted(tmp_path, paste("td3", zoo_entry("td3", "MountainCarContinuous-v0")))
    model = build_model(config.candidates[0], hopper, seed=0, device="cpu")
    assert isinstance(model.action_noise, OrnsteinUhlenbeckActionNoise)
    assert np.allclose(model.action_noise._sigma, 0.5 * np.ones(3))


def test_train_freq_episode_entry(tmp_path: Path, hopper):
    """ddpg.yml's HumanoidBulletEnv-v0 (every key is one of TD3's): train_freq [1, "episode"], gradient_steps -1."""
    config, _ = load_pasted(tmp_path, paste("td3", zoo_entry("ddpg", "HumanoidBulletEnv-v0")))
    spec = config.candidates[0]
    assert spec.hyperparams["train_freq"] == [1, "episode"]
    model = build_model(spec, hopper, seed=0, device="cpu")
    assert model.train_freq.frequency == 1 and model.train_freq.unit.value == "episode"
    assert model.gradient_steps == -1


def test_her_entry_maps_replay_buffer_class_and_kwargs(tmp_path: Path):
    from stable_baselines3.her import HerReplayBuffer

    # (its `normalize: True` is refused for stock TQC, see below: the line is left out here)
    pasted = re.sub(r"\n *normalize: True", "", paste("tqc", zoo_entry("tqc", "FetchReach-v1")))
    config, _ = load_pasted(tmp_path, pasted)
    spec = config.candidates[0]
    assert spec.policy == "MultiInputPolicy"
    kwargs = resolve_hyperparams(spec.hyperparams, action_dim=4)
    assert kwargs["replay_buffer_class"] is HerReplayBuffer
    assert kwargs["replay_buffer_kwargs"] == {"goal_selection_strategy": "future", "n_sampled_goal": 4}
    assert kwargs["policy_kwargs"] == {"net_arch": [64, 64], "n_critics": 1}


def test_normalize_maps_to_observation_normalisation(tmp_path: Path):
    entry = (
        "    - algo: td3bc\n      hyperparams:\n"
        "        normalize: \"{'norm_obs': True, 'norm_reward': False}\"\n        policy: 'MlpPolicy'"
    )
    config, caught = load_pasted(tmp_path, entry)
    assert config.candidates[0].hyperparams == {"normalize_observations": True}
    assert not caught
    # `normalize: true` means obs *and* reward in the zoo: rewards are not normalised here, and it says so
    config, caught = load_pasted(tmp_path, "    - algo: iql\n      hyperparams: {normalize: true}")
    assert config.candidates[0].hyperparams == {"normalize_observations": True}
    assert any("reward normalisation is not applied" in str(w.message) for w in caught)
    config, _ = load_pasted(tmp_path, "    - algo: iql\n      hyperparams: {normalize: false}")
    assert config.candidates[0].hyperparams == {}


def test_normalize_on_a_stock_algorithm_is_refused(tmp_path: Path):
    """sac.yml's HumanoidBulletEnv-v0 (normalize as a VecNormalize kwargs string) on stock SAC."""
    with pytest.raises(ConfigError, match=r"hyperparams\.normalize'.*sac has no observation normalisation"):
        load_pasted(tmp_path, paste("sac", zoo_entry("sac", "HumanoidBulletEnv-v0")))


@pytest.mark.parametrize(
    ("hyperparams", "message"),
    [
        ("{n_envs: 2}", r"n_envs'.*2 parallel envs are not supported"),
        ("{vec_env_wrapper: [rl_zoo3.wrappers.VecForceResetWrapper]}", r"vec_env_wrapper'.*VecEnv wrappers are not"),
        ("{env_wrapper: [{rl_zoo3.wrappers.HistoryWrapper: {horizon: 2}}]}", r"env_wrapper\[0\]'.*cannot import"),
        ("{callback: [rl_zoo3.callbacks.ParallelTrainCallback]}", r"callback\[0\]'.*cannot import module 'rl_zoo3"),
        ("{train_freq: [1, episodes]}", r"train_freq'.*bad train_freq"),
        ("{replay_buffer_class: MyBuffer}", r"unknown replay buffer class 'MyBuffer'.*HerReplayBuffer"),
        ("{noise_type: pink}", r"unknown noise_type 'pink'. Allowed: normal, ornstein-uhlenbeck"),
        ("{policy: CnnPolicy}", r"hyperparams.policy'.*contradicts"),
    ],
)
def test_zoo_keys_refused_clearly_at_load_time(tmp_path: Path, hyperparams: str, message: str):
    entry = f"    - algo: sac\n      policy: MlpPolicy\n      hyperparams: {hyperparams}"
    with pytest.raises(ConfigError, match=message):
        load_pasted(tmp_path, entry)


def test_empty_zoo_keys_and_one_env_are_accepted(tmp_path: Path):
    config, _ = load_pasted(
        tmp_path, "    - algo: sac\n      hyperparams: {n_envs: 1, frame_stack: null, env_wrapper: [], callback: null}"
    )
    assert config.candidates[0].hyperparams == {}


def test_policy_kwargs_strings_of_the_zoo(hopper):
    ppo = yaml.safe_load((FIXTURES / "ppo.yml").read_text())
    kwargs = parse_policy_kwargs(ppo["HalfCheetahBulletEnv-v0"]["policy_kwargs"])
    assert kwargs["activation_fn"] is nn.ReLU and kwargs["net_arch"] == {"pi": [256, 256], "vf": [256, 256]}
    kwargs = parse_policy_kwargs("dict(features_extractor_class=FlattenExtractor, activation_fn=nn.Tanh)")
    assert kwargs["features_extractor_class"] is FlattenExtractor


def test_allowed_keys_are_real_hyperparameters(tmp_path: Path):
    with pytest.raises(ConfigError) as info:
        load_pasted(tmp_path, "    - algo: td3\n      hyperparams: {not_a_key: 1}")
    allowed = str(info.value).split("Allowed: ", 1)[1]
    for internal in ("sde_support", "supported_action_spaces", "monitor_wrapper", "support_multi_env", "use_sde"):
        assert internal not in allowed.split(" (and")[0]
    for real in ("learning_rate", "buffer_size", "policy_delay", "target_noise_clip", "noise_type"):
        assert real in allowed
    for internal in ("sde_support", "monitor_wrapper"):
        with pytest.raises(ConfigError, match="not a hyperparameter of td3bc"):
            load_pasted(tmp_path, f"    - algo: td3bc\n      hyperparams: {{{internal}: true}}")


# ------------------------------------------------------------------ learning_starts and train_freq in episodes (issue 21)
def test_learning_starts_and_episode_train_freq_entries_pass_the_online_checks(tmp_path: Path):
    """td3.yml's HalfCheetah-v4 (learning_starts 10000: the example of docs/configs.md) and ddpg.yml's HumanoidBulletEnv-v0
    (train_freq [1, "episode"], gradient_steps -1) with train_steps 300: accepted by the online stage's checks,
    learning_starts with a warning that it is SB3's warm-up over the lineage's online life."""
    from sb3_active.online.checks import check_model

    candidates = paste("td3", zoo_entry("td3", "HalfCheetah-v4"), zoo_entry("ddpg", "HumanoidBulletEnv-v0"))
    path = tmp_path / "zoo.yml"
    path.write_text(EXPERIMENT.format(env_id="Pendulum-v1", candidates=candidates).replace("train_steps: 100", "train_steps: 300"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConfigWarning)
        config = load_config(path)
    env = gym.make("Pendulum-v1")
    for spec in config.candidates:
        model = build_model(spec, env, seed=0, device="cpu")
        with pytest.warns(UserWarning, match=r"first 10000 online transitions take .* first 33 iteration\(s\) of train_steps=300"):
            check_model(model, spec.name, config.train_steps, env)
    env.close()


def _short_pendulum() -> gym.Env:
    return gym.make("Pendulum-v1", max_episode_steps=50)


class _StopAfter(SelectionCallback):
    """Stops the run (as a kill would) after ``n`` committed iterations: between two iterations."""

    def __init__(self, n: int) -> None:
        self.n = n

    def on_iteration_end(self, run, record) -> None:
        if len(run.history) >= self.n:
            raise KeyboardInterrupt


def test_episode_train_freq_and_learning_starts_fine_tune_exactly_live_replay_and_resume(tmp_path: Path):
    """The pasted entries fine-tune online: train_freq [1, "episode"] trains after every episode and after the
    iteration's last transition (which ends its episode), each iteration takes exactly train_steps; iterations
    before learning_starts collect without gradient steps (charged). Live == replay, and a run stopped between
    iterations resumes to the same run."""
    from sb3_active import ActiveO2O
    from sb3_active.online.recording import record_curve_bank
    from sb3_active.selection.bank import replay

    train, evaluation, n, seed = 70, 50, 4, 3
    budget = n * (train + evaluation)
    candidates = paste("td3", zoo_entry("td3", "HalfCheetah-v4"), zoo_entry("ddpg", "HumanoidBulletEnv-v0"))
    path = tmp_path / "zoo.yml"
    path.write_text(EXPERIMENT.format(env_id="Pendulum-v1", candidates=candidates))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConfigWarning)
        specs = load_config(path).candidates

    def models() -> dict:
        out = {}
        for i, spec in enumerate(specs):
            model = build_model(spec, _short_pendulum(), seed=i, device="cpu")
            model.learning_starts = 100  # the entries' 10000, scaled to a tiny budget: SB3's meaning either way
            out[f"c{i}"] = model
        return out

    def selector(run_dir: Path, **kwargs) -> ActiveO2O:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return ActiveO2O(
                models(), env=_short_pendulum, train_steps=train, eval_steps=evaluation, run_dir=run_dir, seed=seed,
                pseudo_value=-1200.0, **kwargs,
            )

    bank_models = models()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the learning_starts warning, tested above
        bank = record_curve_bank(
            bank_models, _short_pendulum, n_iterations=n, train_steps=train, eval_steps=evaluation, seed=seed,
            pseudo_value=-1200.0,
        )
    assert bank_models["c1"].train_freq.unit.value == "episode" and bank_models["c1"].gradient_steps == -1
    assert all(model.num_timesteps == n * train for model in bank_models.values())
    # c0 (train_freq 1, gradient_steps 1): one gradient step per transition after the first 100
    assert bank_models["c0"]._n_updates == n * train - 100
    # c1 (an episode per rollout, gradient_steps -1): after each episode ending past learning_starts, as many steps
    # as the episode had: iterations 2-4 each a 50-step episode and a 20-step one cut by the iteration's end
    assert bank_models["c1"]._n_updates == 3 * (50 + 20)
    live = selector(tmp_path / "live")
    live.learn(budget)
    outcome = replay("active", bank, seed=seed)
    assert [h["lineage"] for h in live.history] == outcome.choices
    assert [h["value"] for h in live.history] == [bank.values[h["lineage"], h["iteration"]] for h in live.history]
    assert all(h["train_transitions"] == train for h in live.history)
    assert live.ledger.total("train") == n * train
    live.close()

    stopped = selector(tmp_path / "stopped", callbacks=[_StopAfter(2)])
    with pytest.raises(KeyboardInterrupt):
        stopped.learn(budget)
    stopped.close()
    resumed = ActiveO2O.load(tmp_path / "stopped")
    resumed.learn(budget)
    assert [(h["lineage"], h["value"]) for h in resumed.history] == [(h["lineage"], h["value"]) for h in live.history]
    resumed.close()
