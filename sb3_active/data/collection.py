"""Making real local Minari datasets by rolling out a behaviour policy.

``collect`` steps a Gymnasium env with a behaviour policy (uniformly random, an
SB3 checkpoint, or any callable) and writes the episodes with Minari's
``create_dataset_from_buffers`` — the entry point that does not need jax. The
result is an ordinary local Minari dataset: ``minari.load_dataset`` and
``minari list local`` see it.
"""

from __future__ import annotations

import os
import shutil
import uuid
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_active.data.envs import needs_flattening, register_robotics
from sb3_active.data.errors import DatasetError

PolicySpec = str | os.PathLike | Callable[[np.ndarray], np.ndarray]


@dataclass
class BehaviorPolicy:
    """A behaviour policy mapping a *flattened* observation ``(obs_dim,)`` to an action ``(act_dim,)``."""

    act: Callable[[np.ndarray], np.ndarray]
    description: str


def _sb3_algorithm_for(path: Path):
    """The SB3 / sb3-contrib algorithm class a checkpoint was saved from."""
    import sb3_contrib
    import stable_baselines3
    from stable_baselines3.common.save_util import load_from_zip_file

    data, _, _ = load_from_zip_file(path, device="cpu", load_data=True, custom_objects=None)
    policy_class = data.get("policy_class") if data else None
    module = getattr(policy_class, "__module__", "") or ""
    # e.g. "stable_baselines3.sac.policies" -> "SAC"
    parts = module.split(".")
    if len(parts) >= 2:
        package = {"stable_baselines3": stable_baselines3, "sb3_contrib": sb3_contrib}.get(parts[0])
        if package is not None:
            for name in dir(package):
                cls = getattr(package, name)
                if isinstance(cls, type) and name.lower() == parts[1].replace("_", ""):
                    return cls
    raise DatasetError(
        f"Cannot tell which SB3 algorithm saved '{path}' (policy class {policy_class}). "
        "Fix: pass a callable policy, e.g. policy=SAC.load(path).predict wrapped in a lambda."
    )


def make_behavior_policy(
    policy: PolicySpec,
    action_space: spaces.Box,
    seed: int = 0,
    deterministic: bool = False,
    action_noise: float = 0.0,
) -> BehaviorPolicy:
    """Resolve ``policy`` into a ``BehaviorPolicy``.

    :param policy: ``"random"`` (uniform over the action space), a path to an SB3
        checkpoint ``.zip`` (its ``predict``, stochastic unless ``deterministic``),
        or a callable ``obs -> action``
    :param action_noise: std of Gaussian noise added to every action, as a fraction of
        half the action range; the noisy action is clipped to the action space
    """
    rng = np.random.default_rng(seed)
    low, high = action_space.low.astype(np.float64), action_space.high.astype(np.float64)
    if isinstance(policy, str) and policy == "random":
        action_space.seed(seed)

        def base(obs: np.ndarray) -> np.ndarray:
            return action_space.sample()

        description = "uniform random"
    elif callable(policy):
        base = policy
        description = f"callable {getattr(policy, '__qualname__', type(policy).__name__)}"
    else:
        path = Path(policy).expanduser()
        if not path.is_file():
            raise DatasetError(
                f"Behaviour policy '{policy}' is neither 'random', a callable, nor an existing file. "
                "Fix: pass 'random' or the path of an SB3 checkpoint (.zip)."
            )
        from sb3_active.storage import check_zip_file

        check_zip_file(path, "behaviour policy checkpoint", "pass the path of an SB3 checkpoint (.zip) or 'random'.",
                       error=DatasetError, require=("data",))
        algo = _sb3_algorithm_for(path)
        model = algo.load(path, device="cpu")
        model.set_random_seed(seed)

        def base(obs: np.ndarray) -> np.ndarray:
            action, _ = model.predict(obs, deterministic=deterministic)
            return action

        mode = "deterministic" if deterministic else "stochastic"
        description = f"{algo.__name__} checkpoint {path.name} ({mode})"

    if action_noise < 0:
        raise ValueError(f"action_noise must be >= 0, got {action_noise}")

    def act(obs: np.ndarray) -> np.ndarray:
        action = np.asarray(base(obs), dtype=np.float64).reshape(action_space.shape)
        if action_noise > 0:
            action = action + rng.normal(0.0, action_noise * (high - low) / 2.0, size=action.shape)
        return np.clip(action, low, high).astype(action_space.dtype)

    if action_noise > 0:
        description += f" + Gaussian noise {action_noise}"
    return BehaviorPolicy(act=act, description=description)


def _stack(space: gym.Space, items: list[Any]) -> Any:
    """Stack per-step samples of ``space`` into the batch layout Minari stores."""
    if isinstance(space, spaces.Dict):
        return {key: _stack(sub, [x[key] for x in items]) for key, sub in space.spaces.items()}
    if isinstance(space, spaces.Tuple):
        return tuple(_stack(sub, [x[i] for x in items]) for i, sub in enumerate(space.spaces))
    return np.stack([np.asarray(x) for x in items])


def _raw_observation_policy(
    behavior: BehaviorPolicy, observation_space: gym.Space, flatten: bool
) -> Callable[[Any], np.ndarray]:
    """``behavior`` (which takes flattened observations) as a policy of the env's raw observations."""
    if not flatten:
        return behavior.act
    return lambda obs: behavior.act(spaces.flatten(observation_space, obs))


def dataset_exists(dataset_id: str) -> bool:
    """Whether a local Minari dataset with this id exists."""
    from minari.storage.datasets_root_dir import get_dataset_path

    return (get_dataset_path(dataset_id) / "data" / "metadata.json").is_file()


#: the hidden folder under the Minari root where a dataset is written before it is moved into place
#: (Minari skips hidden folders when it lists datasets)
STAGING = ".sb3-active-staging"


def _remove_stale_staging(root: Path) -> None:
    """Delete the staging folders of collections whose process is gone (killed, or a crash in HDF5)."""
    from sb3_active.locking import pid_alive

    staging = root / STAGING
    if not staging.is_dir():
        return
    for folder in staging.iterdir():
        pid = folder.name.split("-", 1)[0]
        if pid.isdigit() and int(pid) != os.getpid() and not pid_alive(int(pid), zombie_alive=False):
            shutil.rmtree(folder, ignore_errors=True)


def _install(staged_root: Path, dataset_id: str, root: Path, overwrite: bool) -> None:
    """Move the complete dataset ``dataset_id`` from ``staged_root`` into the Minari ``root`` (one rename),
    creating its namespace folders (with Minari's namespace metadata) where they are missing."""
    from minari.dataset.minari_dataset import parse_dataset_id

    namespace = parse_dataset_id(dataset_id)[0]
    if namespace is not None:
        parts = namespace.split("/")
        for k in range(1, len(parts) + 1):
            level = "/".join(parts[:k])
            if not (root / level).is_dir():
                (root / level).mkdir(parents=True, exist_ok=True)
                for meta in (staged_root / level).glob("*.json"):
                    shutil.copyfile(meta, root / level / meta.name)
    final = root / dataset_id
    old = None
    if final.exists() and overwrite:
        old = final.with_name(f".{final.name}.old-{os.getpid()}")
        os.rename(final, old)
    try:
        os.rename(staged_root / dataset_id, final)
    except OSError as exc:
        raise DatasetError(
            f"Dataset '{dataset_id}' was created at {final} by another process while this one collected it "
            f"({exc.strerror}). Fix: use it as it is, or collect again with overwrite=True (CLI: --overwrite)."
        ) from None
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def collect(
    env_id: str,
    policy: PolicySpec = "random",
    n_steps: int = 10_000,
    dataset_id: str | None = None,
    seed: int = 0,
    deterministic: bool = False,
    action_noise: float = 0.0,
    overwrite: bool = False,
    progress_bar: bool = False,
    eval_env_id: str | None = None,
    max_episode_steps: int | None = None,
    ref_episodes: int = 10,
    description: str | None = None,
    author: str | None = None,
    author_email: str | None = None,
    code_permalink: str | None = None,
    ref_max_score: float | None = None,
    expert_policy: PolicySpec | None = None,
) -> str:
    """Roll out a behaviour policy and write a local Minari dataset.

    Episode ``e`` is reset with seed ``seed + e`` (recorded in the episode's
    metadata, so it can be re-simulated). The last episode is cut at ``n_steps``
    and marked truncated. The dataset metadata records the behaviour policy, its
    mean episode return (over complete episodes) and ``ref_min_score``, the mean
    return of a uniformly random policy measured with fixed seeds.

    :param env_id: Gymnasium id, e.g. ``"Hopper-v5"``, ``"PointMaze_UMazeDense-v3"``
    :param policy: ``"random"``, an SB3 checkpoint path, or a callable taking the
        flattened observation ``(obs_dim,)`` and returning an action ``(act_dim,)``
    :param n_steps: number of transitions to record
    :param dataset_id: Minari id to write, e.g. ``"sb3active/hopper/medium-v0"``
    :param overwrite: replace an existing dataset with the same id
    :param ref_episodes: episodes averaged for ``ref_min_score`` (random policy, fixed seeds) and, with
        ``expert_policy``, for ``ref_max_score`` (Minari's ``num_episodes_average_score``)
    :param author: dataset author(s) for Minari's metadata (default ``"sb3-active"``)
    :param author_email: author e-mail for Minari's metadata (Minari warns when it is missing)
    :param code_permalink: link to the code that made the dataset (Minari warns when it is missing)
    :param ref_max_score: Minari's ``ref_max_score`` (the return that normalizes to 1, D4RL's expert
        score); exclusive with ``expert_policy``; it must be above ``ref_min_score``
    :param expert_policy: a policy like ``policy`` (an SB3 checkpoint or a callable) whose mean return
        over ``ref_episodes`` episodes Minari measures as ``ref_max_score``, as Minari's own
        ``create_dataset_from_buffers(expert_policy=...)`` does (one not above ``ref_min_score`` gives
        ``ref_max_score = None``, a warning, and its return as ``expert_mean_return``).
        With neither, ``ref_max_score`` is the behaviour policy's mean return in the data (recorded as
        ``ref_max_score_source``) when that is above ``ref_min_score``; a behaviour policy no better than
        random (``policy="random"``) gives no ``ref_max_score`` (a warning, and ``ref_max_score_source``
        says why), since a normalized score needs ``ref_min_score < ref_max_score``. Pass the expert of the
        env for D4RL-style scores.
    :return: the dataset id

    ``ref_min_score`` is the mean return of a uniformly random policy over ``ref_episodes`` episodes
    (fixed seeds) on the dataset's evaluation env (``eval_env_id``, else the collection env with its
    ``max_episode_steps``). The dataset is written under a hidden staging folder of the Minari root and
    moved into place in one rename once complete, so a run that dies (or finds the disk full) leaves no
    half-written dataset at its id.
    """
    import minari
    from minari import create_dataset_from_buffers as _create

    from sb3_active.data.reference import random_policy_value
    from sb3_active.numbers import is_finite_number, is_whole_number
    from sb3_active.progress import progress_bar as make_progress_bar

    if dataset_id is None:
        raise DatasetError("collect needs a dataset_id, e.g. 'sb3active/hopper/medium-v0'")
    for label, value, low, high in (("n_steps", n_steps, 1, None), ("ref_episodes", ref_episodes, 1, None),
                                    ("seed", seed, 0, 2**32 - 1), ("max_episode_steps", max_episode_steps, 1, None)):
        if value is None and label == "max_episode_steps":
            continue
        if not is_whole_number(value) or value < low or (high is not None and value > high):
            bound = f" and <= {high} (numpy's seeds)" if high is not None else ""
            raise DatasetError(f"collect: {label} must be an integer >= {low}{bound}, got {value!r}. Nothing was collected.")
    if not is_finite_number(action_noise) or action_noise < 0:
        raise DatasetError(f"collect: action_noise must be a finite number >= 0, got {action_noise!r}. "
                           "Nothing was collected.")
    if ref_max_score is not None and expert_policy is not None:
        raise DatasetError("pass ref_max_score or expert_policy, not both (Minari takes one of them)")
    try:
        minari.dataset.minari_dataset.parse_dataset_id(dataset_id)
    except Exception as exc:
        raise DatasetError(
            f"'{dataset_id}' is not a valid Minari dataset id ({exc}). "
            "Fix: use '<namespace>/<env>/<level>-v<version>', e.g. 'sb3active/hopper/medium-v0'."
        ) from exc
    from minari.storage.datasets_root_dir import get_dataset_path

    root = get_dataset_path()
    if dataset_exists(dataset_id) and not overwrite:
        raise DatasetError(
            f"Dataset '{dataset_id}' already exists locally. "
            "Fix: choose another id, or pass overwrite=True (CLI: --overwrite) to replace it."
        )
    if (root / dataset_id).exists() and not dataset_exists(dataset_id):  # a half-written one (older versions)
        shutil.rmtree(root / dataset_id, ignore_errors=True)

    register_robotics()
    make_kwargs = {} if max_episode_steps is None else {"max_episode_steps": max_episode_steps}
    try:
        env = gym.make(env_id, **make_kwargs)
    except gym.error.Error as exc:
        raise DatasetError(f"collect: cannot make env {env_id!r} ({exc}). Fix: pass a registered Gymnasium env id, "
                           "e.g. 'Hopper-v5'.") from None
    if not isinstance(env.action_space, spaces.Box):
        raise DatasetError(f"Env '{env_id}' has a non-continuous action space {env.action_space}.")
    # the random policy's value on the env the dataset is evaluated on (its time limit included)
    ref_min = random_policy_value(gym.spec(eval_env_id) if eval_env_id else env.spec, n_episodes=ref_episodes, seed=0)
    if ref_max_score is not None and not float(ref_max_score) > ref_min:
        env.close()
        raise DatasetError(
            f"ref_max_score={ref_max_score} is not above ref_min_score={ref_min:.3f} (the random policy's mean "
            f"return on {eval_env_id or env_id}): a normalized score needs ref_min_score < ref_max_score. Nothing "
            "was collected. Fix: pass the return of an expert (D4RL's expert score), or expert_policy=."
        )
    flatten = needs_flattening(env.observation_space)
    behavior = make_behavior_policy(policy, env.action_space, seed, deterministic, action_noise)
    expert = None if expert_policy is None else make_behavior_policy(expert_policy, env.action_space, seed,
                                                                      deterministic=True)

    def policy_input(obs: Any) -> np.ndarray:
        return spaces.flatten(env.observation_space, obs) if flatten else np.asarray(obs)

    # Batch-1 inference: one torch thread is ~15x faster than several when cores are shared.
    import torch
    from minari.data_collector import EpisodeBuffer

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    buffers: list[EpisodeBuffer] = []
    complete_returns: list[float] = []
    steps_done = 0
    bar = make_progress_bar(n_steps, f"collect {dataset_id}", "step", enabled=progress_bar)
    try:
        while steps_done < n_steps:
            episode_seed = seed + len(buffers)
            obs, _ = env.reset(seed=episode_seed)
            observations, actions, rewards, terms, truncs = [obs], [], [], [], []
            terminated = truncated = False
            while not (terminated or truncated) and steps_done < n_steps:
                action = behavior.act(policy_input(obs))
                obs, reward, terminated, truncated, _ = env.step(action)
                observations.append(obs)
                actions.append(action)
                rewards.append(float(reward))
                terms.append(bool(terminated))
                truncs.append(bool(truncated))
                steps_done += 1
                bar.update(1)
            complete = terminated or truncated
            if not complete:  # cut by the step budget: a time-limit-like truncation
                truncs[-1] = True
            else:
                complete_returns.append(float(np.sum(rewards)))
            buffers.append(
                EpisodeBuffer(
                    id=len(buffers),
                    seed=episode_seed,
                    observations=_stack(env.observation_space, observations),
                    actions=np.stack(actions),
                    rewards=rewards,
                    terminations=terms,
                    truncations=truncs,
                )
            )
    finally:
        bar.close()
        env.close()
        torch.set_num_threads(threads)

    all_returns = [float(np.sum(b.rewards)) for b in buffers]
    mean_return = float(np.mean(complete_returns)) if complete_returns else float(np.mean(all_returns))
    if expert is None and ref_max_score is None:
        if mean_return > ref_min:
            ref_max_score, ref_max_source = mean_return, "behaviour policy (mean return of the dataset's episodes)"
        else:
            ref_max_source = (
                f"none: the behaviour policy's mean return {mean_return:.3f} is not above the random policy's "
                f"{ref_min:.3f}, so it cannot be the score that normalizes to 1; pass expert_policy= or "
                "ref_max_score= (CLI: --expert-policy, --ref-max-score)"
            )
            warnings.warn(
                f"Dataset '{dataset_id}': no ref_max_score ({ref_max_source}); minari.get_normalized_score "
                "cannot normalize its returns.",
                stacklevel=2,
            )
    elif expert is None:
        ref_max_source = "given"
    else:
        ref_max_source = f"expert policy {expert.description}, {ref_episodes} episodes (Minari)"
    from sb3_active.storage import disk_full, disk_full_error

    staged_root = root / STAGING / f"{os.getpid()}-{uuid.uuid4().hex[:8]}"
    _remove_stale_staging(root)
    previous_root = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(staged_root)  # Minari writes where its root variable says
    try:
        _write_dataset(
            _create, dataset_id, buffers, env, eval_env_id, behavior, author, author_email, code_permalink,
            description or f"{behavior.description} on {env_id}, {n_steps} steps, seed {seed}", ref_min,
            ref_max_score, expert, flatten, ref_episodes,
        )
        from minari.dataset.minari_storage import MinariStorage

        storage = MinariStorage.read(get_dataset_path(dataset_id) / "data")
        measured = storage.metadata.get("ref_max_score")
        unordered = {}
        if expert is not None and measured is not None and not float(measured) > ref_min:
            ref_max_source = (
                f"none: expert policy {expert.description} has a mean return of {float(measured):.3f} over "
                f"{ref_episodes} episodes (Minari), not above the random policy's {ref_min:.3f}, so it cannot be "
                "the score that normalizes to 1; pass a better expert_policy= or ref_max_score="
            )
            warnings.warn(f"Dataset '{dataset_id}': no ref_max_score ({ref_max_source}).", stacklevel=2)
            unordered = {"ref_max_score": None, "expert_mean_return": float(measured)}
        storage.update_metadata(
            {
                **unordered,
                "behavior_policy": behavior.description,
                "behavior_mean_return": mean_return,
                "behavior_complete_episodes": len(complete_returns),
                "collection_seed": int(seed),
                "ref_min_score": float(ref_min),
                "ref_min_score_episodes": int(ref_episodes),
                "ref_max_score_source": ref_max_source,
                "observation_flattened_for_policy": bool(flatten),
            }
        )
    except BaseException as exc:
        shutil.rmtree(staged_root, ignore_errors=True)
        if disk_full(exc):
            raise disk_full_error(root / dataset_id, exc if isinstance(exc, OSError) else None) from None
        raise
    finally:
        if previous_root is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = previous_root
    try:
        _install(staged_root, dataset_id, root, overwrite)
    finally:
        shutil.rmtree(staged_root, ignore_errors=True)
    return dataset_id


def _write_dataset(
    create: Callable[..., Any],
    dataset_id: str,
    buffers: list[Any],
    env: gym.Env,
    eval_env_id: str | None,
    behavior: BehaviorPolicy,
    author: str | None,
    author_email: str | None,
    code_permalink: str | None,
    description: str,
    ref_min: float,
    ref_max_score: float | None,
    expert: BehaviorPolicy | None,
    flatten: bool,
    ref_episodes: int,
) -> None:
    """Minari's ``create_dataset_from_buffers`` of the rolled-out episodes (at Minari's current root)."""
    create(
        dataset_id=dataset_id,
        buffer=buffers,
        env=env.spec,
        eval_env=eval_env_id or env.spec,
        algorithm_name=behavior.description,
        author=author or "sb3-active",
        author_email=author_email,
        code_permalink=code_permalink,
        description=description,
        ref_min_score=float(ref_min),
        ref_max_score=None if ref_max_score is None else float(ref_max_score),
        # Minari rolls the expert out itself on the eval env (raw observations: flatten them first)
        expert_policy=None if expert is None else _raw_observation_policy(expert, env.observation_space, flatten),
        num_episodes_average_score=int(ref_episodes),
    )
