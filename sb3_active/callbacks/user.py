"""Users' own SB3 callbacks in the online stage: checked once, copied per lineage.

``ActiveO2O(..., callbacks=[...])`` and ``ActiveO2O.learn(budget, callback=...)`` take SB3
callbacks as ``model.learn`` does (one callback, a list or a ``CallbackList``) and apply them
to every iteration of every lineage, with these rules:

* **One copy per lineage.** Each lineage gets its own deep copy of each callback, made when
  ``learn`` starts, and keeps it for that whole call (its counters go on from iteration to
  iteration, as one SB3 callback's do over several ``learn`` calls). The user's object is a
  template and holds nothing afterwards: the copies are ``ActiveO2O.callbacks[<lineage name>]``
  (a list, in the order given). The copy's save paths (``save_path``, ``best_model_save_path``,
  ``log_path``) are rewritten to ``<path>/<lineage folder>``, so two lineages'
  ``CheckpointCallback`` files never overwrite each other.
* **A callback may stop an iteration.** ``StopTrainingOnMaxEpisodes``, or any ``_on_step``
  returning ``False``, ends that lineage's iteration early; the transitions it took are
  charged, and the iteration is evaluated and recorded as usual. ``StopTrainingOnMaxEpisodes``
  counts per iteration (:func:`start_iteration` sets its count back to 0 before each one): in
  SB3 its count spans every ``learn`` call, so after the first stop every later iteration would
  train on one transition. ``ActiveO2O.learn`` warns when iterations stopped early left part of
  the budget unspent.
* **No callback may step an env of its own.** A callback holding an env (``EvalCallback``, or
  any callback with a ``gym.Env`` / ``VecEnv`` / ``gymnasium.vector.VectorEnv`` anywhere in its
  attributes: in a list, tuple, set or dict, in another object's attributes, in a
  ``functools.partial``, a bound method or a closure, searched up to :data:`SEARCH_DEPTH` levels)
  is refused with a :class:`~sb3_active.errors.CallbackError` before anything is spent: its
  transitions would be real interactions the budget did not plan for (``N = budget //
  (train_steps + eval cost)``), could overrun the budget in the middle of an iteration, and would
  draw from the lineage's RNG streams (a live run would no longer replay on a curve bank). The run
  already evaluates every policy it trains, charged, and keeps the best one (``ActiveO2O.best``).
  An env the search cannot see (a module-level global, one made inside ``_on_step``, one deeper
  than the bound) is not refused: user callbacks must not step envs, and such transitions are
  not charged.
* **No callback that needs an** ``EvalCallback`` **parent.** ``StopTrainingOnRewardThreshold``
  and ``StopTrainingOnNoModelImprovement`` read their parent ``EvalCallback``'s results, and
  ``EvalCallback`` is refused (above): they are refused too, before anything is spent (SB3 would
  fail inside the first iteration with an ``AssertionError``).
"""

from __future__ import annotations

import copy
import functools
import os
import types
from collections import deque
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.callbacks import (
    BaseCallback,
    CallbackList,
    StopTrainingOnMaxEpisodes,
    StopTrainingOnNoModelImprovement,
    StopTrainingOnRewardThreshold,
)
from stable_baselines3.common.vec_env import VecEnv

from sb3_active.callbacks.selection import SelectionCallback
from sb3_active.errors import CallbackError

__all__ = [
    "PATH_ATTRIBUTES",
    "callback_tree",
    "callbacks_of_call",
    "check_user_callbacks",
    "copy_for_lineage",
    "find_env",
    "flatten_callbacks",
    "split_callbacks",
    "start_iteration",
]

#: callback attributes holding a folder (or file stem) the callback writes to
PATH_ATTRIBUTES = ("save_path", "best_model_save_path", "log_path")
_CHILD_ATTRIBUTES = ("callback", "callback_on_new_best", "callback_after_eval")


def flatten_callbacks(callback: Any) -> list[Any]:
    """``None``, one callback, a list / tuple (nested allowed) -> a flat list (a ``CallbackList`` stays one item)."""
    if callback is None:
        return []
    if isinstance(callback, (list, tuple)):
        return [c for item in callback for c in flatten_callbacks(item)]
    return [callback]


def callback_tree(callback: BaseCallback) -> Iterator[BaseCallback]:
    """``callback`` and every callback nested in it (``CallbackList`` items, ``EventCallback`` children)."""
    yield callback
    children: list[Any] = list(callback.callbacks) if isinstance(callback, CallbackList) else []
    children += [vars(callback).get(name) for name in _CHILD_ATTRIBUTES]
    for child in children:
        if isinstance(child, BaseCallback):
            yield from callback_tree(child)


#: how many attribute / item levels below a callback the search for an env goes (``find_env``)
SEARCH_DEPTH = 8
_ENV_TYPES = (gym.Env, VecEnv, gym.vector.VectorEnv)
#: values that cannot hold an env (not searched)
_LEAVES = (
    str, bytes, bytearray, int, float, complex, bool, type(None), range, type, types.ModuleType,
    np.ndarray, np.generic, torch.Tensor, torch.dtype, torch.device,
)
#: a callback's references to the model training it and SB3's learn() frame (the lineage's own env), and to
#: its parent callback (checked as a callback itself)
_OWN_REFERENCES = ("model", "locals", "globals", "parent")
#: callbacks that read their parent ``EvalCallback``'s results (SB3 asserts that parent in ``_on_step``)
_NEEDS_EVAL_PARENT = (StopTrainingOnRewardThreshold, StopTrainingOnNoModelImprovement)


def _children(value: Any) -> Iterator[tuple[str, Any]]:
    """``(path suffix, value)`` of what ``value`` holds: items, attributes, a partial's or a closure's contents."""
    if isinstance(value, Mapping):
        for key, item in list(value.items()):
            yield f"[{key!r}]", item
        return
    if isinstance(value, (list, tuple, set, frozenset, deque)):
        for k, item in enumerate(list(value)):
            yield f"[{k}]", item
        return
    if isinstance(value, functools.partial):
        yield ".func", value.func
        for k, item in enumerate(value.args):
            yield f".args[{k}]", item
        for key, item in value.keywords.items():
            yield f".keywords[{key!r}]", item
        return
    if isinstance(value, types.MethodType):
        yield ".__self__", value.__self__
        yield ".__func__", value.__func__
        return
    if isinstance(value, types.FunctionType):
        for name, cell in zip(value.__code__.co_freevars, value.__closure__ or ()):
            try:
                yield f".<closure {name}>", cell.cell_contents
            except ValueError:  # an empty cell
                continue
        for k, item in enumerate(value.__defaults__ or ()):
            yield f".__defaults__[{k}]", item
        for key, item in (value.__kwdefaults__ or {}).items():
            yield f".__kwdefaults__[{key!r}]", item
        return
    attributes = getattr(value, "__dict__", None)
    if isinstance(attributes, Mapping):
        for name, item in list(attributes.items()):
            yield f".{name}", item
    for cls in type(value).__mro__:
        slots = vars(cls).get("__slots__", ())
        for name in (slots,) if isinstance(slots, str) else slots:
            if name not in ("__dict__", "__weakref__") and hasattr(value, name):
                yield f".{name}", getattr(value, name)


def find_env(callback: BaseCallback, found_callbacks: list[BaseCallback] | None = None) -> str | None:
    """The path (``eval_env``, ``envs[0]``, ``store['eval']``, ``helper.env`` ...) of an env ``callback`` holds
    in its attributes, searched through containers, objects, partials, bound methods and closures up to
    :data:`SEARCH_DEPTH` levels (cycle-safe); ``None`` if there is none.

    The callback's own ``model``, ``locals``, ``globals`` and ``parent`` are not searched (the lineage's model and
    env, once used). Callbacks met on the way are not searched either: they are appended to ``found_callbacks``
    so the caller checks them as callbacks of their own.
    """
    seen = {id(callback)}
    alive: list[Any] = []  # what was seen stays referenced, so no id in ``seen`` is reused during the search

    def search(value: Any, path: str, depth: int) -> str | None:
        if isinstance(value, _ENV_TYPES):
            return path
        if isinstance(value, _LEAVES) or depth > SEARCH_DEPTH or id(value) in seen:
            return None
        seen.add(id(value))
        alive.append(value)
        if isinstance(value, BaseCallback):
            if found_callbacks is not None:
                found_callbacks.append(value)
            return None
        for suffix, item in _children(value):
            hit = search(item, path + suffix, depth + 1)
            if hit is not None:
                return hit
        return None

    for name, value in list(vars(callback).items()):
        if name in _OWN_REFERENCES:
            continue
        hit = search(value, name, 1)
        if hit is not None:
            return hit
    return None


def check_user_callbacks(callbacks: Sequence[BaseCallback]) -> None:
    """Refuse (``CallbackError``) a callback that steps an env of its own, or that needs an ``EvalCallback``
    parent; see the module docstring."""
    pending = list(callbacks)
    checked: set[int] = set()
    while pending:
        top = pending.pop(0)
        for callback in callback_tree(top):
            if id(callback) in checked:
                continue
            checked.add(id(callback))
            nested: list[BaseCallback] = []
            path = find_env(callback, nested)
            if path is not None:
                raise CallbackError(
                    f"{type(callback).__name__} steps an env of its own ({path}=), and those transitions would not "
                    "be charged to the budget. ActiveO2O refuses such callbacks: it already evaluates every policy "
                    "it trains (eval_steps= or eval_episodes=, charged to the budget) and keeps the best one "
                    "(selector.best, run_dir/best/). Fix: drop the callback, and read selector.history and "
                    "selector.best instead; to score policies on more episodes without spending the budget, "
                    "record a curve bank with true_eval_episodes=."
                )
            if isinstance(callback, _NEEDS_EVAL_PARENT):
                raise CallbackError(
                    f"{type(callback).__name__} works only as an EvalCallback's callback (it reads the parent "
                    "EvalCallback's best mean reward), and ActiveO2O refuses EvalCallback: it steps an env of its "
                    "own, uncharged. Fix: drop it; the run evaluates every policy it trains and keeps the best one "
                    "(selector.best). To end a lineage's iteration on a condition of your own, use a callback whose "
                    "_on_step returns False (it may read self.locals['infos'], or selector.history between runs)."
                )
            pending.extend(nested)


def start_iteration(callbacks: Sequence[BaseCallback]) -> None:
    """Before each iteration (one ``model.learn`` call): set the count of every ``StopTrainingOnMaxEpisodes``
    in ``callbacks`` back to 0, so ``max_episodes`` bounds each iteration (see the module docstring)."""
    for top in callbacks:
        for callback in callback_tree(top):
            if isinstance(callback, StopTrainingOnMaxEpisodes):
                callback.n_episodes = 0


def copy_for_lineage(callback: BaseCallback, dirname: str) -> BaseCallback:
    """A deep copy of ``callback`` for one lineage, its save paths moved under ``<path>/<dirname>``.

    A callback already used elsewhere keeps sharing its model and env references (not copied).
    """
    memo: dict[int, Any] = {}
    for node in callback_tree(callback):
        for name in ("model", "locals", "globals"):  # a fresh callback has no model and empty dicts: all copied
            value = vars(node).get(name)
            if value:
                memo[id(value)] = value
    clone = copy.deepcopy(callback, memo)
    for node in callback_tree(clone):
        for name in PATH_ATTRIBUTES:
            value = vars(node).get(name)
            if isinstance(value, (str, os.PathLike)):
                setattr(node, name, os.path.join(os.fspath(value), dirname))
    return clone


def split_callbacks(callbacks: Any) -> tuple[list[SelectionCallback], list[BaseCallback]]:
    """One callback, a list or a ``CallbackList`` -> (run-level, SB3) callbacks; refuse anything else."""
    items = flatten_callbacks(callbacks)
    others = [c for c in items if not isinstance(c, (SelectionCallback, BaseCallback))]
    if others:
        raise CallbackError(
            f"callbacks must be SelectionCallback or SB3 BaseCallback instances, got {type(others[0]).__name__}."
        )
    sb3 = [c for c in items if isinstance(c, BaseCallback)]
    check_user_callbacks(sb3)
    return [c for c in items if isinstance(c, SelectionCallback)], sb3


def callbacks_of_call(
    callback: Any, names: Sequence[str]
) -> tuple[list[SelectionCallback], list[BaseCallback], dict[int, list[BaseCallback]]]:
    """``learn``'s ``callback`` -> (run-level, every lineage's, ``{lineage index: its own}``), all checked
    (``names``: the run's lineage names, index order)."""
    if not isinstance(callback, Mapping):
        return (*split_callbacks(callback), {})
    unknown = [name for name in callback if name not in names]
    if unknown:
        raise CallbackError(
            f"callback= maps lineage names this run does not have: {unknown}. Its lineages: {list(names)}. "
            "Fix: key the mapping by lineage name (the keys of the models mapping, or ActiveO2O.models)."
        )
    own: dict[int, list[BaseCallback]] = {}
    for name, value in callback.items():
        selection, sb3 = split_callbacks(value)
        if selection:
            raise CallbackError(
                f"callback=: {type(selection[0]).__name__} under lineage '{name}' is a SelectionCallback, which "
                "sees the whole run. Fix: pass it outside the mapping (callback=[..., selection_callback])."
            )
        own[list(names).index(name)] = sb3
    return [], [], own
