"""Which models and data a run was started with, so a run directory is never resumed with others.

:func:`policy_fingerprint` (class and weights), :func:`class_path` / :func:`import_class` (the class as
``config.json`` names it), :func:`dataset_fingerprint` of the offline data and the resume check
:func:`check_offline_fingerprints`.
"""

from __future__ import annotations

import hashlib
import importlib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from stable_baselines3.common.base_class import BaseAlgorithm

from sb3_active.errors import RunDirError

__all__ = [
    "check_offline_fingerprints",
    "class_path",
    "dataset_fingerprint",
    "fingerprint_differences",
    "import_class",
    "offline_fingerprints",
    "policy_fingerprint",
]


def class_path(obj: Any) -> str:
    cls = obj if isinstance(obj, type) else type(obj)
    return f"{cls.__module__}:{cls.__qualname__}"


def import_class(path: str) -> type:
    module, _, qualname = path.partition(":")
    target: Any = importlib.import_module(module)
    for part in qualname.split("."):
        target = getattr(target, part)
    return target


def policy_fingerprint(model: BaseAlgorithm) -> str:
    """sha256 of the model's class and policy parameters (which models a run was started with)."""
    digest = hashlib.sha256(class_path(model).encode())
    for key, tensor in model.policy.state_dict().items():
        digest.update(key.encode())
        digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


def dataset_fingerprint(data: Any) -> dict[str, Any]:
    """What identifies an ``OfflineData``'s content: id, transitions, episodes and a sha256 of its arrays.

    Recorded when a run starts; a dataset rewritten under the same id is then refused on resume.
    """
    digest = hashlib.sha256()
    for key in ("observations", "actions", "rewards", "next_observations", "terminations", "truncations"):
        array = getattr(data, key, None)
        if array is None:
            continue
        for part in array.values() if isinstance(array, Mapping) else (array,):
            digest.update(key.encode())
            digest.update(str(part.dtype).encode() + str(part.shape).encode())
            digest.update(memoryview(part.__array__()).cast("B") if part.flags.c_contiguous else part.tobytes())
    episode_ids = getattr(data, "episode_ids", None)
    return {
        "dataset_id": str(getattr(data, "dataset_id", "<in-memory>")),
        "transitions": len(data.rewards),
        "episodes": None if episode_ids is None else len(set(episode_ids.tolist())),
        "sha256": digest.hexdigest(),
    }


def fingerprint_differences(saved: Mapping[str, Any], current: Mapping[str, Any]) -> str | None:
    """``None`` when two :func:`dataset_fingerprint` s match, else what differs (for messages)."""
    diffs = [f"{k}: {saved.get(k)} then, {current.get(k)} now" for k in ("transitions", "episodes") if saved.get(k) != current.get(k)]
    if saved.get("sha256") != current.get("sha256"):
        diffs.append("content hash differs")
    return "; ".join(diffs) or None


def offline_fingerprints(offline: Sequence[Any]) -> list[dict[str, Any] | None]:
    """:func:`dataset_fingerprint` of each lineage's offline data (computed once per data object)."""
    seen: dict[int, dict[str, Any]] = {}
    out: list[dict[str, Any] | None] = []
    for data in offline:
        if data is None:
            out.append(None)
            continue
        if id(data) not in seen:
            seen[id(data)] = dataset_fingerprint(data)
        out.append(seen[id(data)])
    return out


def check_offline_fingerprints(
    run_dir: Path, saved: Mapping[str, Any], current: Sequence[dict[str, Any] | None], names: Sequence[str]
) -> None:
    """Refuse to resume on offline data other than the data the run started with (e.g. a dataset rewritten
    under the same id). Run dirs written before fingerprints were recorded are not checked."""
    for name, before, now in zip(names, saved.get("offline_fingerprints") or [], current):
        if before is None or now is None:
            continue
        diff = fingerprint_differences(before, now)
        if diff:
            raise RunDirError(
                f"lineage '{name}' of the run in '{run_dir}' was fine-tuned with dataset '{before.get('dataset_id')}' "
                f"as it was when the run started; the data given now differs ({diff}). Fix: restore that dataset "
                "(or pass the same OfflineData as offline_data=), or start a new run_dir."
            )
