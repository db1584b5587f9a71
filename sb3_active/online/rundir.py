"""The run directory of ``ActiveO2O``: file names, the commit, stale-file cleanup, the best-policy snapshot
and the readers resume uses. The online counterpart of ``sb3_active.experiments.layout.RunPaths``.

Run directory (every file written atomically: temp file, fsync, ``os.replace``)::

    .lock                       the exclusive flock of the process using the run dir (``sb3_active.locking``)
    config.json                 what the run is: lineage names, classes, policy fingerprints, rule,
                                step counts, evaluation protocol, seed, env id, budget, offline-data fingerprints
    envs.json                   the envs declared as JSON (EnvSpec + reset seed), so ``ActiveO2O.load(run_dir)``
                                needs no env and unpickles nothing
    env_factories.pkl           only for factories JSON cannot declare: opened by ``load(trust_pickles=True)`` only
    pseudo_value.json           v_R as measured once (outside the budget; see ``sb3_active.online.evaluation``)
    state.json                  the commit point: selection state, ledger, history, best, per-lineage manifests
                                (file names only, checked on resume: see ``manifest_files``), and the plan of
                                the iteration in progress (so a lost ``inflight.json`` still charges it)
    history.json                the history alone (a copy of state.json's, for readers)
    inflight.json               the iteration in progress (lineage, transitions spent so far); absent between iterations
    lineages/<lineage>/         model_it<t>.zip (weights, optimizers, counters), rng_it<t>.json (RNG streams),
                                buffer_it<k>.npz for k = 0..t (rows of its online replay buffer each iteration added)
    best/<lineage>_it<t>.zip    the best policy so far
    policies/<lineage>/it<t>.zip  every policy, with keep_policies=True

A lineage's new files are written before ``state.json`` names them; a run killed at any instant
resumes from the last ``state.json``: finished iterations are never repeated, and the interrupted
one's transitions — read from ``inflight.json``, rounded up to the next journal mark — are charged
to the ledger as ``lost`` (or, with ``charge_lost=False``, only reported, which reproduces the
uninterrupted run exactly).
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sb3_active.errors import RunDirError
from sb3_active.online.envs import EnvFactory
from sb3_active.online.evaluation import EvaluationProtocol
from sb3_active.online.fingerprints import import_class
from sb3_active.online.lineage import Lineage, safe_dirname
from sb3_active.storage import atomic_write, atomic_write_json, check_zip_file, read_json_file, temp_path

__all__ = [
    "IDENTITY_KEYS",
    "RUN_FORMAT",
    "RUN_VERSION",
    "SB3_ZIP",
    "RunDir",
    "check_lineage_files",
    "config_differences",
    "manifest_files",
    "resolved_path",
    "stored_path",
]

RUN_FORMAT = "sb3-active/run"
RUN_VERSION = 1
#: members every SB3 model zip holds
SB3_ZIP = ("data", "policy.pth")

#: config keys that must match for a run dir to be resumed
IDENTITY_KEYS = (
    "names",
    "classes",
    "fingerprints",
    "rule",
    "train_steps",
    "eval_steps",
    "eval_episodes",
    "deterministic",
    "seed",
    "pseudo_value",
    "pseudo_value_episodes",
    "fixed_reset_seed",
    "env_id",
    "env_spec",
    "eval_env_spec",
    "evaluate_pretrained",
)


def config_differences(saved: Mapping[str, Any], current: Mapping[str, Any]) -> list[str]:
    """Human-readable list of the identity keys on which two run configs differ."""
    diffs = []
    for key in IDENTITY_KEYS:
        if saved.get(key) != current.get(key):
            a, b = json.dumps(saved.get(key)), json.dumps(current.get(key))
            if key == "fingerprints":
                a, b = "<weights of the run's pretrained models>", "<weights of the models given now>"
            diffs.append(f"{key}: run dir has {a[:200]}, given {b[:200]}")
    return diffs


def link_or_copy(src: Path, dst: Path) -> None:
    """Place ``src``'s content at ``dst`` atomically (hard link if possible, else copy)."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(dst)
    tmp.unlink(missing_ok=True)
    try:
        os.link(src, tmp)  # the same inode: its content was already written and fsynced
    except OSError:
        with open(src, "rb") as f:
            atomic_write(dst, lambda out: shutil.copyfileobj(f, out))
        return
    os.replace(tmp, dst)


def stored_path(path: str | os.PathLike | None, run_dir: Path) -> str | None:
    """``path`` as ``config.json`` stores it: relative to ``run_dir`` when it lies in the run dir's folder
    (``run_dir`` itself or beside it, e.g. ``<seed dir>/tb`` beside ``<seed dir>/online``), so a run dir
    moved or copied with its folder resumes writing into its new place; else absolute."""
    if path is None:
        return None
    target, home = Path(os.path.abspath(path)), Path(os.path.abspath(run_dir))
    if target == home.parent or home.parent in target.parents:
        return Path(os.path.relpath(target, home)).as_posix()
    return str(target)


def resolved_path(stored: str | None, run_dir: Path) -> str | None:
    """A path of ``config.json`` back in this file system: relative ones are relative to ``run_dir``."""
    if stored is None:
        return None
    return stored if os.path.isabs(stored) else os.path.normpath(os.path.join(run_dir, stored))


@dataclass(frozen=True)
class RunDir:
    """Where one online run keeps its files (the module docstring's layout), and how it commits and reads them."""

    root: Path

    @property
    def config_file(self) -> Path:
        return self.root / "config.json"

    @property
    def state_file(self) -> Path:
        """The commit point."""
        return self.root / "state.json"

    @property
    def history_file(self) -> Path:
        return self.root / "history.json"

    @property
    def inflight_file(self) -> Path:
        """The crash journal (``sb3_active.online.journal``)."""
        return self.root / "inflight.json"

    @property
    def pseudo_value_file(self) -> Path:
        return self.root / "pseudo_value.json"

    @property
    def best_dir(self) -> Path:
        return self.root / "best"

    def lineage_dir(self, dirname: str) -> Path:
        return self.root / "lineages" / dirname

    def model_file(self, dirname: str, iteration: int) -> Path:
        return self.lineage_dir(dirname) / f"model_it{iteration}.zip"

    def kept_policy_file(self, dirname: str, iteration: int) -> Path:
        """Where ``keep_policies=True`` keeps π^iteration of a lineage."""
        return self.root / "policies" / dirname / f"it{iteration}.zip"

    @staticmethod
    def best_name(dirname: str, iteration: int) -> str:
        """The file name (in ``best/``) of π^iteration of a lineage as the best policy."""
        return f"{dirname}_it{iteration}.zip"

    # ---------------------------------------------------------------------------------- writing
    def write_state(self, state: Mapping[str, Any]) -> None:
        """``state.json``: a commit, or the plan of the iteration starting (``sb3_active.online.journal``)."""
        atomic_write_json(self.state_file, state)

    def write_history(self, history: Sequence[Mapping[str, Any]]) -> None:
        """``history.json``, the committed history alone, for readers."""
        atomic_write_json(self.history_file, history)

    def snapshot_best(self, dirname: str, iteration: int) -> str:
        """Place π^iteration of a lineage in ``best/`` (before a commit names it); return its file name there."""
        name = self.best_name(dirname, iteration)
        link_or_copy(self.model_file(dirname, iteration), self.best_dir / name)
        return name

    def keep_policy(self, dirname: str, iteration: int) -> None:
        link_or_copy(self.model_file(dirname, iteration), self.kept_policy_file(dirname, iteration))

    def drop_stale_files(
        self, keep_best: str | None, manifests: Sequence[Mapping[str, Any] | None], dirnames: Sequence[str]
    ) -> None:
        """After a commit: drop every file the committed state no longer names (``keep_best``: the best policy's)."""
        best_dir = self.best_dir
        if best_dir.exists():
            for path in best_dir.iterdir():
                if path.name != keep_best and not path.name.startswith("."):
                    path.unlink()
        for manifest, dirname in zip(manifests, dirnames):
            if manifest is None:
                continue
            folder = self.lineage_dir(dirname)
            t = int(manifest["iteration"])
            for path in folder.glob("*_it*.*"):
                stem, _, rest = path.name.partition("_it")
                k = int(rest.split(".")[0]) if rest.split(".")[0].isdigit() else -1
                stale = (
                    (stem == "model" and k not in (0, t))  # π⁰ stays: it is what 'random' returns
                    or (stem == "rng" and k != t)
                    or (stem == "buffer" and k > t)  # rows of an iteration that was never committed
                )
                if stale:
                    path.unlink()

    # ---------------------------------------------------------------------------------- reading
    def read_config(self) -> dict[str, Any] | None:
        """``config.json`` (the run's identity), ``None`` if absent, or one clear error."""
        path = self.config_file
        if not path.exists():
            return None
        config = read_json_file(
            path, "the run's identity", "restore it from a backup, or start a new run_dir."
        )
        if not isinstance(config, dict) or config.get("format") != RUN_FORMAT:
            raise RunDirError(f"'{path}' is not an sb3-active run config (format {config.get('format') if isinstance(config, dict) else type(config).__name__!r}).")
        if config.get("version") != RUN_VERSION:
            raise RunDirError(
                f"'{path}' was written by run format version {config.get('version')}; this library reads "
                f"version {RUN_VERSION}. Fix: start a new run_dir."
            )
        return config

    def progress(self) -> list[str]:
        """Files showing that a run has spent budget past its start (finished iterations, best policy, journal).

        A run killed before its first commit leaves only ``config.json`` and the π⁰ files (``model_it0``,
        ``rng_it0``, ``buffer_it0``): nothing spent on iterations, so it may start again.
        """
        run_dir = self.root
        found = [name for name in ("history.json", "inflight.json") if (run_dir / name).exists()]
        best = run_dir / "best"
        if best.is_dir() and any(not p.name.startswith(".") for p in best.iterdir()):
            found.append("best/")
        lineages = run_dir / "lineages"
        if lineages.is_dir():
            for path in sorted(lineages.glob("*/*_it*.*")):
                k = path.name.partition("_it")[2].split(".")[0]
                if k.isdigit() and int(k) >= 1:
                    found.append(str(path.relative_to(run_dir)))
                    break
        return found

    def read_state(self) -> dict[str, Any]:
        """The committed ``state.json`` of a run dir, or one clear error with the way to recover.

        :raises RunDirError: missing while the run has progress (:meth:`progress`), unreadable, or another format
        """
        run_dir = self.root
        path = run_dir / "state.json"
        progress = self.progress()
        spent = ""
        history = run_dir / "history.json"
        if history.is_file():
            try:
                records = json.loads(history.read_text())
                if records:
                    spent = f" It had finished {len(records)} iterations ({records[-1].get('transitions_spent')} transitions)."
            except (OSError, ValueError, AttributeError):
                pass
        fix = (
            "state.json is the run's commit point (selection state, budget ledger, lineage manifests) and cannot be "
            "rebuilt from the other files: restore it from a backup (e.g. a copy of the whole run dir), or start a new "
            "run_dir (that run's budget would be spent again)." + spent
        )
        if not path.exists():
            raise RunDirError(
                f"'{path}' is missing but the run has made progress ({', '.join(progress[:3])} exist); resuming would "
                f"silently restart it and forget the budget already spent. Fix: {fix}"
            )
        state = read_json_file(path, "the run's commit point", fix)
        if not isinstance(state, dict) or state.get("format") != RUN_FORMAT:
            raise RunDirError(f"'{path}' is not an {RUN_FORMAT} state file. Fix: {fix}")
        return state

    def restore_lineages(
        self,
        manifests: Sequence[Mapping[str, Any]],
        classes: Sequence[str],
        env_factory: EnvFactory,
        eval_env_factory: EnvFactory,
        protocol: EvaluationProtocol,
        seed: int,
        offline_data: Sequence[Any],
        log_interval: int = 4,
        names: Sequence[str] | None = None,
    ) -> list[Lineage]:
        """Rebuild every lineage from the manifests of a committed ``state.json`` (their file names checked by
        :func:`manifest_files` first: nothing a manifest names outside the lineage's own files is opened).

        :param names: the lineage names of ``config.json`` (checked against the manifests)
        """
        if not isinstance(manifests, list) or len(manifests) != len(classes):
            raise RunDirError(
                f"'{self.state_file}' (the run's commit point) holds "
                f"{len(manifests) if isinstance(manifests, list) else 'no list of'} lineage manifests for the "
                f"{len(classes)} lineages of config.json. Fix: {_STATE_FIX}"
            )
        for i, manifest in enumerate(manifests):
            manifest_files(i, manifest, None if names is None else names[i])
        lineages = []
        for i, (manifest, cls_path) in enumerate(zip(manifests, classes)):
            folder = self.lineage_dir(manifest["dirname"])
            check_lineage_files(folder, manifest)
            try:
                lineage = Lineage.restore(
                    folder,
                    manifest,
                    import_class(cls_path),
                    i,
                    env_factory,
                    eval_env_factory,
                    protocol,
                    seed,
                    offline_data=offline_data[i],
                    log_interval=log_interval,
                )
            except RunDirError:
                raise
            except Exception as exc:  # noqa: BLE001 - one clear error naming the lineage's files, not a traceback
                raise RunDirError(
                    f"lineage '{manifest.get('name')}' cannot be restored from '{folder}' ({type(exc).__name__}: "
                    f"{str(exc)[:300]}). Its files passed the integrity checks, so they were written by another "
                    "library version or edited. Fix: restore the folder from a backup, or start a new run_dir."
                ) from None
            lineages.append(lineage)
        return lineages


_STATE_FIX = "restore state.json from a backup, or start a new run_dir."


def manifest_files(index: int, manifest: Any, name: str | None = None) -> dict[str, str]:
    """The lineage folder and file names a committed manifest may name: exactly those a run writes.

    ``state.json`` is plain JSON, yet it names the files resume loads, and two of them are unpickled (the
    model zip's ``cloudpickle`` entries, a ``pickle``-mode replay buffer). So no name is taken from it as
    given: the folder must be the lineage's own (``lineages/<safe name>``), and each file the one
    :meth:`Lineage.save` writes for the manifest's iteration in that folder (no other name, no ``..``, no
    absolute path). The buffer's mode is cross-checked against the model's buffer in ``Lineage.restore``.

    :param name: the lineage's name in ``config.json`` (the manifest must carry the same)
    :raises RunDirError: a manifest naming anything else (an edited ``state.json``)
    """
    where = f"'state.json' (the run's commit point): the manifest of lineage {index}"
    if not isinstance(manifest, dict):
        raise RunDirError(f"{where} is not an object ({str(manifest)[:80]!r}). Fix: {_STATE_FIX}")
    for key in ("name", "dirname", "iteration", "model", "rng", "buffer", "buffer_mode", "num_timesteps"):
        if key not in manifest:
            raise RunDirError(f"{where} has no key {key!r}. Fix: {_STATE_FIX}")
    t = manifest["iteration"]
    if isinstance(t, bool) or not isinstance(t, int) or t < 0:
        raise RunDirError(f"{where} has iteration {str(t)[:40]!r}, not an integer >= 0. Fix: {_STATE_FIX}")
    if not isinstance(manifest["name"], str) or (name is not None and manifest["name"] != name):
        raise RunDirError(
            f"{where} names lineage {str(manifest['name'])[:60]!r}, but config.json names it {name!r}. "
            f"Fix: {_STATE_FIX}"
        )
    mode = manifest["buffer_mode"]
    if mode not in ("rows", "pickle"):
        raise RunDirError(
            f"{where} has buffer_mode {str(mode)[:40]!r} (a run writes 'rows' or 'pickle'). Fix: {_STATE_FIX}"
        )
    expected = {
        "dirname": safe_dirname(index, manifest["name"]),
        "model": f"model_it{t}.zip",
        "rng": f"rng_it{t}.json",
        "buffer": f"buffer_it{t}.{'npz' if mode == 'rows' else 'pkl'}",
    }
    for key, value in expected.items():
        if manifest[key] != value:
            raise RunDirError(
                f"{where} names {str(manifest[key])[:120]!r} as its {key}; a run writes {value!r} there (inside "
                f"lineages/{expected['dirname']}/), and resume opens no other file, since loading one may unpickle "
                f"its content. Fix: {_STATE_FIX}"
            )
    return expected


def check_lineage_files(folder: Path, manifest: Mapping[str, Any]) -> None:
    """Refuse, naming the file, a lineage whose committed files are missing, truncated or corrupt."""
    fix = "restore it from a backup, or start a new run_dir (a committed file cannot be rebuilt)."
    t = int(manifest["iteration"])
    check_zip_file(
        folder / manifest["model"], f"model of lineage '{manifest['name']}' after iteration {t}", fix, require=SB3_ZIP
    )
    rng = read_json_file(folder / manifest["rng"], f"RNG streams of lineage '{manifest['name']}'", fix)
    if not isinstance(rng, dict) or "rng" not in rng:
        raise RunDirError(f"'{folder / manifest['rng']}' is not an RNG-stream file (no 'rng' key). Fix: {fix}")
    if manifest["buffer_mode"] == "rows":
        for k in range(t + 1):
            check_zip_file(
                folder / f"buffer_it{k}.npz", f"replay-buffer rows of iteration {k}", fix, require=("__rows__.npy",)
            )
    elif not (folder / manifest["buffer"]).is_file():
        raise RunDirError(f"'{folder / manifest['buffer']}' (the replay buffer) is missing. Fix: {fix}")


