"""A recorded lineage's checkpoint: what :func:`~sb3_active.online.recording.record_lineage` needs to resume a
lineage at its last finished iteration, after a kill, exactly as if it had never stopped.

A lineage of a curve bank can take hours (e.g. 50 iterations of Cal-QL); without a checkpoint a stop loses
all of it. After each iteration (and its evaluation) the lineage's state is written with the live run's own
persistence (:meth:`~sb3_active.online.lineage.Lineage.save`: the model with its optimizers and counters,
the training RNG streams, the rows the iteration added to the replay buffer), then ``progress.json`` is
replaced atomically: it is the commit point, naming the newest state, the values recorded so far and the
transitions charged. Every iteration starts a fresh, seeded episode and restores its own RNG streams, so a
lineage restored from iteration ``t`` takes iterations ``t+1 .. N`` bit for bit as the uninterrupted one.

Folder layout (``t``: the newest committed iteration)::

    progress.json        # the commit point: fingerprint, iteration t, lineage manifest, values, ledger
    model_it<t>.zip      # older models and RNG files are removed once a newer one is committed
    rng_it<t>.json
    buffer_it<k>.npz     # k = 0 .. t: each iteration's new replay-buffer rows (restore loads them all)

A checkpoint made with other settings (another model to start from, dataset, seed, lineage index, iteration
count or evaluation protocol: its *fingerprint*) is never resumed: it is discarded with a warning.
"""

from __future__ import annotations

import os
import shutil
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from sb3_active.callbacks.budget import BudgetLedger
from sb3_active.errors import RunDirError
from sb3_active.storage import atomic_write_json, read_json_file, to_jsonable

__all__ = ["PROGRESS_FILE", "RecordingCheckpoint", "clear_checkpoint", "matching_progress", "restored_arrays"]

#: the checkpoint's commit point
PROGRESS_FILE = "progress.json"


class RecordingCheckpoint:
    """The checkpoint folder of one recorded lineage.

    :param folder: where the checkpoint lives (created on the first :meth:`commit`)
    :param fingerprint: what the recording was started with (JSON-able); a checkpoint whose fingerprint
        differs is discarded
    """

    def __init__(self, folder: str | os.PathLike[str], fingerprint: Mapping[str, Any]) -> None:
        self.folder = Path(folder)
        self.fingerprint = to_jsonable(dict(fingerprint), finite=True)

    @property
    def progress_path(self) -> Path:
        return self.folder / PROGRESS_FILE

    def load(self) -> dict[str, Any] | None:
        """The committed progress to resume from, or ``None`` (no checkpoint, or one made with other settings:
        then the folder is emptied, with a warning naming what differs)."""
        return matching_progress(
            self.folder, self.fingerprint, ("fingerprint", "iteration", "lineage", "values", "ledger"),
            what="checkpoint", description="a recorded lineage's checkpoint",
            restart="the lineage is recorded from its start", fix="record the lineage from its start", stacklevel=4,
        )

    def commit(
        self,
        iteration: int,
        lineage_manifest: Mapping[str, Any],
        values: np.ndarray,
        true_values: np.ndarray | None,
        ledger: BudgetLedger,
        seconds: float,
    ) -> None:
        """Make the state :meth:`Lineage.save` just wrote for ``iteration`` the one a resume starts from,
        then remove the model and RNG files of the iterations before it (their buffer rows stay).

        :param seconds: wall time the recording has spent on iterations ``0 .. iteration``, over every process
        """
        atomic_write_json(self.progress_path, {
            "seconds": float(seconds),
            "fingerprint": self.fingerprint,
            "iteration": int(iteration),
            "lineage": dict(lineage_manifest),
            "values": to_jsonable(values[: iteration + 1], finite=True),
            "true_values": None if true_values is None else to_jsonable(true_values[: iteration + 1], finite=True),
            "ledger": ledger.to_dict(),
        })
        for t in range(iteration):
            for stale in (f"model_it{t}.zip", f"rng_it{t}.json"):
                (self.folder / stale).unlink(missing_ok=True)


def matching_progress(
    folder: Path,
    fingerprint: Mapping[str, Any],
    keys: tuple[str, ...],
    *,
    what: str,
    description: str,
    restart: str,
    fix: str,
    stacklevel: int = 3,
) -> dict[str, Any] | None:
    """A checkpoint folder's committed ``progress.json`` when it was made with ``fingerprint``; ``None`` when there
    is none, or when it was made with other settings: the folder is then emptied, with a warning naming what
    differs (``f"the {what} in '<folder>' ... it is discarded and {restart}."``). Lineage recordings and
    pretrainings (``experiments.stages.pretrain_checkpoint``) resume through it.

    :param keys: the keys ``progress.json`` must hold (else :func:`~sb3_active.storage.read_json_file`'s error,
        ``description`` naming the file and ``fix`` completing "delete the folder ... to")
    :param stacklevel: the warning's, counted from this function
    """
    path = folder / PROGRESS_FILE
    if not path.exists():
        return None
    saved = read_json_file(path, description, fix=f"delete the folder '{folder}' to {fix}.", keys=keys)
    differs = sorted(k for k in {*saved["fingerprint"], *fingerprint}
                     if saved["fingerprint"].get(k) != fingerprint.get(k))
    if differs:
        warnings.warn(f"the {what} in '{folder}' was made with other settings ({', '.join(differs)} differ): it is "
                      f"discarded and {restart}.", stacklevel=stacklevel)
        clear_checkpoint(folder)
        return None
    return saved


def restored_arrays(saved: Mapping[str, Any], n_iterations: int, with_true: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """The ``(N+1,)`` value arrays of a resumed recording: the committed values, ``nan`` after them."""
    def expand(stored: Any) -> np.ndarray:
        out = np.full(n_iterations + 1, np.nan)
        if stored is not None:
            out[: len(stored)] = [np.nan if v is None else float(v) for v in stored]
        return out

    if with_true and saved.get("true_values") is None:
        raise RunDirError("a recorded lineage's checkpoint has no true values although its fingerprint asks for "
                          "them: the checkpoint is corrupt. Fix: delete its folder to record the lineage again.")
    return expand(saved["values"]), expand(saved.get("true_values")) if with_true else None


def clear_checkpoint(folder: str | os.PathLike[str]) -> None:
    """Remove a checkpoint folder (the lineage's record has been written, or the checkpoint is stale)."""
    shutil.rmtree(folder, ignore_errors=True)
