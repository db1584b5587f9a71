"""Loading Minari datasets into ``OfflineData``.

``load_dataset`` turns a Minari dataset (by id, or by path) into flat float32
transition arrays with the known traps (docs/data.md) handled once, here:

* Minari stores ``T + 1`` observations per episode of ``T`` steps: transition ``k``
  is ``obs[k] -> obs[k + 1]``;
* the TD "done" flag is ``terminations``, never ``truncations``;
* observations are float64 on disk and become float32;
* ``Dict``/``Tuple`` observations are flattened exactly as
  ``gymnasium.wrappers.FlattenObservation`` flattens the env's observations.

Loaded datasets are cached per process (weakly), so every model built on the
same dataset shares one copy of the arrays.
"""

from __future__ import annotations

import os
import threading
import warnings
import weakref
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_active.data.envs import make_env, needs_flattening
from sb3_active.data.errors import DatasetError
from sb3_active.data.offline_data import OfflineData

_CACHE: weakref.WeakValueDictionary[tuple, OfflineData] = weakref.WeakValueDictionary()
_CACHE_LOCK = threading.Lock()


# ---------------------------------------------------------------------------------- flattening
def flatten_batch(space: gym.Space, batch: Any) -> np.ndarray:
    """Flatten a batch of ``space`` samples, in ``gymnasium.spaces.flatten``'s order.

    :param space: the (possibly nested) observation space
    :param batch: ``(T, *shape)`` array for a ``Box``, ``(T,)`` ints for ``Discrete``,
        dict / tuple of such batches for ``Dict`` / ``Tuple``
    :return: ``(T, flatdim(space))`` float64
    """
    if isinstance(space, spaces.Box):
        arr = np.asarray(batch, dtype=np.float64)
        return arr.reshape(arr.shape[0], -1)
    if isinstance(space, spaces.Discrete):
        idx = np.asarray(batch, dtype=np.int64).reshape(-1) - int(space.start)
        out = np.zeros((len(idx), int(space.n)), dtype=np.float64)
        out[np.arange(len(idx)), idx] = 1.0
        return out
    if isinstance(space, spaces.MultiBinary):
        arr = np.asarray(batch, dtype=np.float64)
        return arr.reshape(arr.shape[0], -1)
    if isinstance(space, spaces.Dict):
        # spaces.flatten(Dict) concatenates the sub-spaces in the Dict's own key order.
        return np.concatenate([flatten_batch(sub, batch[key]) for key, sub in space.spaces.items()], axis=1)
    if isinstance(space, spaces.Tuple):
        return np.concatenate([flatten_batch(sub, part) for sub, part in zip(space.spaces, batch)], axis=1)
    raise DatasetError(
        f"Observation space {space} is not supported. "
        "Fix: use Box, Discrete, MultiBinary, or Dict/Tuple of those."
    )


# ---------------------------------------------------------------------------------- resolving
def _local_data_path(dataset_id_or_path: str | os.PathLike) -> Path | None:
    """The Minari ``data`` folder for a path argument, or None if it is not a path."""
    path = Path(dataset_id_or_path).expanduser()
    if not path.exists():
        return None
    for candidate in (path, path / "data"):
        if (candidate / "metadata.json").is_file():
            return candidate.resolve()
    raise DatasetError(
        f"'{dataset_id_or_path}' exists but holds no Minari dataset (no metadata.json in it or in its data/ "
        "folder). Fix: pass a Minari dataset id or the folder minari created for it."
    )


def _open_minari(dataset_id_or_path: str | os.PathLike, download: bool):
    """Open a ``MinariDataset``; every failure becomes one ``DatasetError`` with the fix."""
    try:
        import minari
        from minari.dataset.minari_dataset import MinariDataset
    except ImportError as exc:  # pragma: no cover - minari is a dependency
        raise DatasetError(f"minari is not installed ({exc}). Fix: pip install 'minari[hdf5]'.") from exc

    data_path = _local_data_path(dataset_id_or_path)
    name = str(dataset_id_or_path)
    try:
        if data_path is not None:
            return MinariDataset(data_path), data_path
        from minari.storage.datasets_root_dir import get_dataset_path

        data_path = get_dataset_path(name) / "data"
        if not (data_path / "metadata.json").is_file() and not download:
            root = get_dataset_path()
            raise DatasetError(
                f"Dataset '{name}' is not in the local Minari root {root}. "
                f"Fix: load_dataset('{name}', download=True) (or `minari download {name}`) to fetch it, "
                "create it with `sb3-active collect`, or set MINARI_DATASETS_PATH to the folder that holds it. "
                "`sb3-active datasets` lists the local ones."
            )
        dataset = minari.load_dataset(name, download=download)
        return dataset, (get_dataset_path(name) / "data").resolve()
    except DatasetError:
        raise
    except ImportError as exc:
        if download and any(word in str(exc).lower() for word in ("huggingface", "google", "gcs", "[hf]")):
            raise DatasetError(
                f"Downloading '{name}' needs Minari's remote client, which is not installed ({exc}). "
                "Fix: pip install 'sb3-active[remote]' (Minari's hf and gcs extras), or download it elsewhere "
                "with `minari download` and copy it into MINARI_DATASETS_PATH."
            ) from exc
        raise DatasetError(
            f"Dataset '{name}' needs a Minari storage backend that is not installed ({exc}). "
            "Fix: pip install 'minari[hdf5]' (HDF5 datasets) or 'minari[arrow]' (Arrow datasets)."
        ) from exc
    except (ValueError, KeyError) as exc:
        message = str(exc)
        if "storage" in message.lower() or "format" in message.lower():
            raise DatasetError(
                f"Dataset '{name}': its storage backend is unavailable ({message}). "
                "Fix: pip install 'minari[hdf5]' or 'minari[arrow]'."
            ) from exc
        raise DatasetError(
            f"Dataset '{name}' could not be opened: {message}. "
            "Fix: check the id (`sb3-active datasets` lists local ones; remote ids look like "
            "'mujoco/hopper/medium-v0') and, for a remote dataset, use download=True."
        ) from exc
    except FileNotFoundError as exc:
        raise DatasetError(
            f"Dataset '{name}' not found ({exc}). Fix: load_dataset('{name}', download=True), or create it "
            "with `sb3-active collect`."
        ) from exc
    except Exception as exc:  # a download that failed (no network, a proxy, a server error)
        if not download:
            raise
        raise DatasetError(
            f"Dataset '{name}' could not be downloaded ({type(exc).__name__}: {str(exc)[:200]}). Fix: check the "
            "network (and any proxy) and try again, or download it on a machine that can (`minari download "
            f"{name}`) and copy it into MINARI_DATASETS_PATH ({os.environ.get('MINARI_DATASETS_PATH', '~/.minari/datasets')})."
        ) from None


def _env_spaces(env_spec, name: str) -> tuple[gym.Space, gym.Space] | None:
    """The env's (flattened) observation space and action space, or None if it cannot be built."""
    if env_spec is None:
        return None
    try:
        env = make_env(env_spec)
    except Exception as exc:  # noqa: BLE001 - any failure to build means "cannot check"
        warnings.warn(
            f"Dataset '{name}': its environment '{getattr(env_spec, 'id', env_spec)}' could not be built "
            f"({exc}); observation/action spaces are checked against the dataset's own spaces only.",
            stacklevel=3,
        )
        return None
    try:
        return env.observation_space, env.action_space
    finally:
        env.close()


# ---------------------------------------------------------------------------------- public API
def load_dataset(dataset_id_or_path: str | os.PathLike, download: bool = False) -> OfflineData:
    """Load a Minari dataset as ``OfflineData`` (float32, aligned, flattened, validated).

    :param dataset_id_or_path: a Minari id (``"mujoco/hopper/medium-v0"``,
        ``"sb3active/hopper/medium-v0"``) looked up in the local Minari root
        (``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets``), or the path of a dataset folder
    :param download: fetch a remote dataset that is not local yet (needs internet)
    :return: the transitions; the same object for the same dataset within a process
    :raises DatasetError: unknown id / missing dataset, empty dataset, NaN/inf values,
        actions outside the action space, observation shape not matching the env,
        missing storage backend — each message names the dataset and the fix
    """
    if not isinstance(dataset_id_or_path, (str, os.PathLike)):
        raise DatasetError(
            f"load_dataset takes a Minari dataset id or a dataset folder, got {type(dataset_id_or_path).__name__} "
            f"{dataset_id_or_path!r}. Fix: pass e.g. 'sb3active/hopper/medium-v0'."
        )
    dataset, data_path = _open_minari(dataset_id_or_path, download)
    metadata_file = Path(data_path) / "metadata.json"
    key = (str(data_path), metadata_file.stat().st_mtime_ns if metadata_file.exists() else 0)
    with _CACHE_LOCK:
        cached = _CACHE.get(key)
        if cached is not None:
            return cached
        data = _to_offline_data(dataset, str(dataset_id_or_path))
        _CACHE[key] = data
        return data


def _to_offline_data(dataset, name: str) -> OfflineData:
    if dataset.total_episodes == 0 or dataset.total_steps == 0:
        raise DatasetError(
            f"Dataset '{name}' is empty (0 episodes). Fix: re-create it with `sb3-active collect ... --steps N`."
        )
    obs_space = dataset.observation_space
    act_space = dataset.action_space
    if not isinstance(act_space, spaces.Box):
        raise DatasetError(
            f"Dataset '{name}' has action space {act_space}; sb3-active's algorithms need a continuous Box. "
            "Fix: use a dataset of a continuous-control environment."
        )
    flatten = needs_flattening(obs_space)
    flat_obs_space = spaces.flatten_space(obs_space) if flatten else obs_space

    env_spaces = _env_spaces(dataset.env_spec, name)
    if env_spaces is not None:
        env_obs_space, env_act_space = env_spaces
        if env_obs_space.shape != flat_obs_space.shape:
            raise DatasetError(
                f"Dataset '{name}': observations have shape {flat_obs_space.shape} per step but its environment "
                f"'{dataset.env_spec.id}' has observations of shape {env_obs_space.shape}. Fix: use the env "
                "version the dataset was made with (see the dataset's env_spec), or re-collect the dataset."
            )
        if isinstance(env_act_space, spaces.Box):
            act_space = env_act_space

    episode_meta = list(dataset.storage.get_episode_metadata(dataset.episode_indices))
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("obs", "next_obs", "act", "rew", "term", "trunc", "ep")}
    lengths: list[int] = []
    for ep_index, episode in enumerate(dataset.storage.get_episodes(dataset.episode_indices)):
        rewards = np.asarray(episode["rewards"], dtype=np.float64).reshape(-1)
        steps = len(rewards)
        if steps == 0:
            continue
        obs = flatten_batch(obs_space, episode["observations"])
        if obs.shape[0] != steps + 1:
            raise DatasetError(
                f"Dataset '{name}': episode {episode['id']} has {steps} steps but {obs.shape[0]} observations "
                f"(Minari stores steps + 1). Fix: re-create the dataset."
            )
        parts["obs"].append(obs[:-1])
        parts["next_obs"].append(obs[1:])
        parts["act"].append(np.asarray(episode["actions"], dtype=np.float64).reshape(steps, -1))
        parts["rew"].append(rewards)
        parts["term"].append(np.asarray(episode["terminations"], dtype=bool).reshape(-1))
        parts["trunc"].append(np.asarray(episode["truncations"], dtype=bool).reshape(-1))
        parts["ep"].append(np.full(steps, len(lengths), dtype=np.int64))
        lengths.append(steps)
    if not lengths:
        raise DatasetError(
            f"Dataset '{name}' has episodes but no steps. Fix: re-create it with `sb3-active collect`."
        )

    raw_meta = dict(dataset.storage.metadata)
    metadata = {
        k: v for k, v in raw_meta.items() if k not in ("observation_space", "action_space", "env_spec", "eval_env_spec")
    }
    metadata["episode_seeds"] = [m.get("seed") for m in episode_meta]
    metadata["episode_lengths"] = lengths
    return OfflineData(
        observations=np.concatenate(parts["obs"]),
        actions=np.concatenate(parts["act"]),
        rewards=np.concatenate(parts["rew"]),
        next_observations=np.concatenate(parts["next_obs"]),
        terminations=np.concatenate(parts["term"]),
        truncations=np.concatenate(parts["trunc"]),
        episode_ids=np.concatenate(parts["ep"]),
        observation_space=spaces.Box(
            low=flat_obs_space.low.astype(np.float32),
            high=flat_obs_space.high.astype(np.float32),
            dtype=np.float32,
        ),
        action_space=act_space,
        dataset_id=str(raw_meta.get("dataset_id", name)),
        env_spec=dataset.env_spec,
        eval_env_spec=getattr(dataset, "_eval_env_spec", None),
        flatten_observations=flatten,
        metadata=metadata,
    )
