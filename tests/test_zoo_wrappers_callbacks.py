"""The zoo's ``env_wrapper``, ``frame_stack`` and ``callback`` keys with their meaning here.

``env_wrapper`` / ``frame_stack`` wrap the experiment's env *and* its offline data (replayed through the
wrappers), shared by every candidate; ``callback`` builds the zoo's callbacks afresh for each lineage of
that candidate, in the live run and in a curve bank alike. Every mistake is refused at load time or when
the dataset is loaded, before anything is trained.
"""

from __future__ import annotations

import textwrap
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.callbacks import BaseCallback

from sb3_active.errors import ConfigError, ExperimentError
from sb3_active.experiments.config import FRAME_STACK_CLASS, load_config
from sb3_active.experiments.layout import run_paths
from sb3_active.experiments.stages import ensure_dataset, pretrain_candidates, record_bank, select
from sb3_active.selection.bank import CurveBank

FIXTURES = Path(__file__).resolve().parent / "fixtures" / "rl_zoo"


class EnvHoldingCallback(BaseCallback):
    """A callback that would step an env of its own (as EvalCallback does): must be refused."""

    def __init__(self) -> None:
        super().__init__()
        self.probe_env = gym.make("Pendulum-v1")

    def _on_step(self) -> bool:
        return True


class NotACallback:
    pass


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "exp.yml"
    path.write_text(textwrap.dedent(text))
    return path


BASE = """\
exp:
  env_id: Pendulum-v1
  dataset:
    id: test/pendulum/zoo-wrappers-v0
    collect: {{policy: random, n_steps: 400, seed: 0}}
{top}
  candidates:
    - algo: td3bc
      hyperparams:
        batch_size: 32
        learning_starts: 0
        policy_kwargs: "dict(net_arch=[16, 16])"
{first}
    - algo: iql
      hyperparams:
        batch_size: 32
        learning_starts: 0
        policy_kwargs: "dict(net_arch=[16, 16])"
{second}
  pretrain_steps: 30
  budget: 1500
  train_steps: 100
  eval_steps: 200
  rule: fta                     # both lineages are fine-tuned (5 iterations in turn)
  pseudo_value: -1200.0
"""


def experiment(tmp_path: Path, top: str = "", first: str = "", second: str = "") -> Path:
    def block(text: str, indent: int) -> str:
        return textwrap.indent(textwrap.dedent(text).strip("\n"), " " * indent) if text else ""

    return write(tmp_path, BASE.format(top=block(top, 2), first=block(first, 8), second=block(second, 8)))


TIME_FEATURE = "sb3_contrib.common.wrappers.TimeFeatureWrapper"


# ------------------------------------------------------------------------------------------ load time
def test_candidates_agreeing_on_wrappers_give_the_experiment_its_wrappers(tmp_path: Path):
    entry = f"env_wrapper:\n  - {TIME_FEATURE}: {{max_steps: 200}}\nframe_stack: 2"
    config = load_config(experiment(tmp_path, first=entry, second=entry))
    assert config.env_wrappers == (
        {"class": TIME_FEATURE, "kwargs": {"max_steps": 200}},
        {"class": FRAME_STACK_CLASS, "kwargs": {"n_stack": 2}},
    )
    assert all("env_wrapper" not in c.hyperparams and "frame_stack" not in c.hyperparams for c in config.candidates)
    # the wrappers are part of what pretraining depends on (a run dir made without them is refused)
    assert config.fingerprint(("env_wrappers",)) != load_config(experiment(tmp_path)).fingerprint(("env_wrappers",))


def test_the_experiment_level_keys_wrap_every_candidate(tmp_path: Path):
    config = load_config(experiment(tmp_path, top=f"env_wrapper: {TIME_FEATURE}\nframe_stack: 3"))
    assert [w["class"] for w in config.env_wrappers] == [TIME_FEATURE, FRAME_STACK_CLASS]
    assert config.env_wrappers[1]["kwargs"] == {"n_stack": 3}
    # frame_stack: 1 (the zoo's "no stacking") adds nothing, and no key leaves the config as it was
    assert load_config(experiment(tmp_path, top="frame_stack: 1")).env_wrappers == ()
    assert "env_wrappers" not in load_config(experiment(tmp_path)).to_dict()


@pytest.mark.parametrize(
    ("top", "first", "second", "message"),
    [
        ("", f"env_wrapper: {TIME_FEATURE}", "frame_stack: 2", r"candidates\[1\].*differs from candidates\[0\]"),
        ("", "frame_stack: 2", "", r"candidates\[1\].hyperparams'.*sets no env_wrapper/frame_stack while candidates\[0\]"),
        ("frame_stack: 2", "frame_stack: 3", "", r"candidates\[0\].*differs from env_wrapper/frame_stack"),
        ("", "env_wrapper: [{utils.wrappers.HistoryWrapper: {horizon: 2}}]", "",
         r"env_wrapper\[0\]'.*cannot import module 'utils.wrappers'.*install the package"),
        ("", "env_wrapper: gymnasium.wrappers.NoSuchWrapper", "", r"module 'gymnasium.wrappers' has no attribute"),
        ("", "env_wrapper: numpy.ndarray", "", r"numpy.ndarray is not a gymnasium.Wrapper"),
        ("", f"env_wrapper: [{{{TIME_FEATURE}: {{max_step: 3}}}}]", "", r"arguments \{'max_step': 3\} do not fit"),
        ("", "env_wrapper: [[a, b]]", "", r"must be 'module.Class' or a one-key mapping"),
        ("", "frame_stack: 0", "", r"frame_stack'.*>= 1"),
        ("", "vec_env_wrapper: [stable_baselines3.common.vec_env.VecNormalize]", "",
         r"vec_env_wrapper'.*VecEnv wrappers are not applied.*frame_stack"),
        ("", "callback: [utils.callbacks.ParallelTrainCallback]", "", r"callback\[0\]'.*cannot import module 'utils.callbacks'"),
        ("", f"callback: {__name__}.NotACallback", "", r"NotACallback is not a stable_baselines3 BaseCallback"),
        ("", f"callback: {__name__}.EnvHoldingCallback", "", r"EnvHoldingCallback steps an env of its own \(probe_env="),
        ("", "callback: [{stable_baselines3.common.callbacks.CheckpointCallback: {save_freq: 5}}]", "",
         r"CheckpointCallback: .*save_path"),
    ],
)
def test_bad_wrappers_and_callbacks_are_refused_at_load_time(tmp_path, top, first, second, message):
    with pytest.raises(ConfigError, match=message):
        load_config(experiment(tmp_path, top=top, first=first, second=second))


def test_a_real_zoo_entry_with_wrappers_and_callbacks_names_what_is_missing(tmp_path: Path):
    """tqc.yml's WalkingBertSim-v1, pasted unchanged: its wrapper module (the zoo's own utils) is named."""
    lines = (FIXTURES / "tqc_robots.yml").read_text().splitlines()
    start = lines.index("WalkingBertSim-v1:")
    body = "\n".join(ln for ln in lines[start + 1 :] if ln.startswith("  "))
    text = BASE.format(top="", first=textwrap.indent(textwrap.dedent(body), " " * 8), second="").replace(
        "    - algo: td3bc\n      hyperparams:\n        batch_size: 32\n        learning_starts: 0\n"
        '        policy_kwargs: "dict(net_arch=[16, 16])"\n',
        "    - algo: tqc\n      hyperparams:\n",
    )
    path = tmp_path / "zoo.yml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=r"candidates\[0\].hyperparams.env_wrapper\[0\]'.*'utils.wrappers'"):
        load_config(path)


def test_a_wrapper_that_cannot_be_replayed_on_the_data_is_refused_before_training(tmp_path: Path):
    config = load_config(experiment(tmp_path, top="env_wrapper: gymnasium.wrappers.ClipReward"))
    with pytest.raises(ExperimentError, match=r"exp.env_wrapper'.*ClipReward.*reward"):
        ensure_dataset(config, progress_bar=False)


# ------------------------------------------------------------------------------------------ end to end
@pytest.fixture(scope="module")
def wrapped_run(tmp_path_factory):
    """Pretrain + select with TimeFeatureWrapper + frame_stack 2 and a CheckpointCallback on td3bc only."""
    folder = tmp_path_factory.mktemp("zoo_wrappers")
    checkpoints = folder / "checkpoints"
    callback = (
        "callback:\n  - stable_baselines3.common.callbacks.CheckpointCallback:\n"
        f"      save_freq: 50\n      save_path: {checkpoints}\n      name_prefix: ck"
    )
    wrappers = f"env_wrapper:\n  - {TIME_FEATURE}: {{max_steps: 200}}\nframe_stack: 2"
    # the td3bc entry is a pasted zoo entry with all three keys; the iql entry sets the same wrappers
    config = load_config(experiment(folder, first=wrappers + "\n" + callback, second=wrappers))
    data = ensure_dataset(config, progress_bar=False)
    paths = run_paths(config, 0, folder / "runs")
    from sb3_active.experiments.layout import prepare_run_dir

    prepare_run_dir(config, paths, 0, data)
    pretrain_candidates(config, 0, paths, workers=0, progress_bar=False)
    selector = select(config, 0, paths, data, progress_bar=False)
    history = list(selector.history)
    lineages = {lin.name: lin for lin in selector.lineages}
    obs_spaces = {name: lin.model.observation_space for name, lin in lineages.items()}
    dirnames = {name: lin.dirname for name, lin in lineages.items()}
    selector.close()
    return config, paths, data, history, obs_spaces, dirnames, checkpoints


def test_data_env_and_models_are_wrapped_alike(wrapped_run):
    _config, _paths, data, history, obs_spaces, _, _ = wrapped_run
    # Pendulum's 3 observations + TimeFeature's 1, stacked twice
    assert data.observation_space.shape == (8,)
    assert all(space.shape == (8,) for space in obs_spaces.values())
    env = data.make_env()
    obs, _ = env.reset(seed=0)
    assert obs.shape == (8,)
    np.testing.assert_array_equal(obs[:4], 0.0)  # the zero frame VecFrameStack puts before the first one
    assert obs[-1] == pytest.approx(1.0)  # TimeFeatureWrapper: all the time left
    env.close()
    # the dataset's stacked observations: each row's older frame is the previous row's newer one
    same_episode = data.episode_ids[1:] == data.episode_ids[:-1]
    np.testing.assert_array_equal(data.observations[1:][same_episode, :4], data.observations[:-1][same_episode, 4:])
    assert history, "the online stage ran"


def test_zoo_callbacks_run_per_lineage_of_their_candidate_only(wrapped_run):
    config, _, _, history, _, dirnames, checkpoints = wrapped_run
    td3bc = next(c.name for c in config.candidates if c.algo == "td3bc")
    iql = next(c.name for c in config.candidates if c.algo == "iql")
    td3bc_iterations = sum(1 for r in history if r["name"] == td3bc and r.get("iteration", 0) > 0)
    assert td3bc_iterations >= 2 and any(r["name"] == iql and r.get("iteration", 0) > 0 for r in history)
    saved = sorted((checkpoints / dirnames[td3bc]).glob("ck_*_steps.zip"))
    # one copy per lineage kept for the whole run: its step counter goes on across iterations (100 steps each)
    assert len(saved) == td3bc_iterations * config.train_steps // 50, saved
    assert not (checkpoints / dirnames[iql]).exists(), "iql has no callback"
    assert not list(checkpoints.glob("ck_*.zip")), "no lineage writes to the shared folder"


def test_a_curve_bank_of_the_wrapped_experiment_replays_the_live_run(wrapped_run):
    config, paths, data, history, _, dirnames, checkpoints = wrapped_run
    live_files = sorted(p.stat().st_mtime_ns for p in checkpoints.rglob("*.zip"))
    bank = CurveBank.load(str(record_bank(config, 0, paths, data, workers=0, progress_bar=False)))
    td3bc = next(c.name for c in config.candidates if c.algo == "td3bc")
    # the bank ran the candidate's callbacks too, into <save_path>/bank/<lineage>, leaving the live run's files
    banked = sorted((checkpoints / "bank" / dirnames[td3bc]).glob("ck_*_steps.zip"))
    assert len(banked) == bank.n_iterations * config.train_steps // 50, banked
    assert sorted(p.stat().st_mtime_ns for p in checkpoints.rglob("*.zip") if "bank" not in p.parts) == live_files
    names = list(bank.names)
    checked = 0
    for record in history:
        if record.get("value") is None:
            continue
        value = bank.values[names.index(record["name"])][record["iteration"]]
        assert value == pytest.approx(record["value"], rel=0, abs=0), record
        checked += 1
    assert checked >= 3


def test_turning_wrappers_on_in_a_pretrained_run_dir_is_refused_naming_the_key(wrapped_run):
    config, paths, _, _, _, _, _ = wrapped_run
    from sb3_active.experiments.layout import prepare_run_dir

    folder = Path(config.path).parent
    (folder / "plain").mkdir(exist_ok=True)
    plain = load_config(experiment(folder / "plain"))  # the same experiment and dataset, without the wrappers
    with pytest.raises(ExperimentError, match=r"key\(s\) env_wrappers differ"):
        prepare_run_dir(plain, paths, 0, ensure_dataset(plain, progress_bar=False))


def test_changing_a_candidates_callbacks_does_not_redo_pretraining(tmp_path: Path):
    """Callbacks run online only: a pretrained run dir is reused when only a candidate's callback changes."""
    from sb3_active.experiments.layout import prepare_run_dir

    callback = (
        "callback:\n  - stable_baselines3.common.callbacks.CheckpointCallback:\n"
        f"      save_freq: 50\n      save_path: {tmp_path / 'ck'}"
    )
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    with_callback = load_config(experiment(tmp_path / "a", first=callback))
    without = load_config(experiment(tmp_path / "b"))
    data = ensure_dataset(with_callback, progress_bar=False)
    paths = run_paths(with_callback, 0, tmp_path / "runs")
    prepare_run_dir(with_callback, paths, 0, data)
    assert not any(s.get("skipped") for s in pretrain_candidates(with_callback, 0, paths, workers=0, progress_bar=False))
    prepare_run_dir(without, paths, 0, data)  # accepted: the candidates' pretraining is the same
    assert all(s["skipped"] for s in pretrain_candidates(without, 0, paths, workers=0, progress_bar=False))
