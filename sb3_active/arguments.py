"""Command-line argument checking shared by every ``sb3-active`` command.

A mistake on the command line (an unknown env id, ``--steps 0``, ``--workers -1``, a malformed
``--snapshot``) is caught while the arguments are parsed and reported as one line on stderr with
exit status 2, the same way a config error is: ``sb3-active collect: error: argument --steps: must be
an integer >= 1, got '0' (see sb3-active collect --help)``. No traceback, nothing run.
"""

from __future__ import annotations

import argparse
import sys
from typing import NoReturn

__all__ = [
    "CommandParser",
    "add_no_progress",
    "directory",
    "env_id",
    "integer_at_least",
    "nonnegative_float",
    "nonnegative_int",
    "positive_int",
    "snapshot",
]


class CommandParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose errors are one line (no usage block) and exit status 2.

    Its subparsers are ``CommandParser`` too (``add_subparsers`` uses the parent's class).
    """

    def error(self, message: str) -> NoReturn:
        print(f"{self.prog}: error: {message} (see {self.prog} --help)", file=sys.stderr)
        sys.exit(2)


def integer_at_least(minimum: int):
    """An argparse ``type``: an integer ``>= minimum``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer >= {minimum}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be an integer >= {minimum}, got {text!r}")
        return value

    parse.__name__ = f"integer >= {minimum}"
    return parse


positive_int = integer_at_least(1)
nonnegative_int = integer_at_least(0)


def nonnegative_float(text: str) -> float:
    """An argparse ``type``: a finite number ``>= 0``."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text!r}") from None
    if not value >= 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text!r}")
    return value


def directory(text: str) -> str:
    """An argparse ``type``: a folder path, new or existing (not an existing file, nor under one)."""
    from sb3_active.locking import directory_problem

    problem = directory_problem(text)
    if problem is not None:
        raise argparse.ArgumentTypeError(f"{problem}; give a folder path (new or existing)")
    return text


def env_id(text: str) -> str:
    """An argparse ``type``: an env id registered with Gymnasium (gymnasium-robotics' envs included)."""
    import gymnasium as gym

    from sb3_active.data.envs import register_robotics

    register_robotics()
    try:
        gym.spec(text)
    except gym.error.Error as exc:
        raise argparse.ArgumentTypeError(
            f"unknown Gymnasium env {text!r} ({exc}); e.g. Hopper-v5, Pendulum-v1, PointMaze_UMazeDense-v3"
        ) from None
    return text


def snapshot(text: str) -> tuple[str, int]:
    """An argparse ``type``: ``LEVEL=STEPS`` (a level name and a positive step count)."""
    level, sep, steps = text.partition("=")
    if not sep or not level or not steps.isdigit() or int(steps) < 1:
        raise argparse.ArgumentTypeError(f"must look like LEVEL=STEPS (e.g. medium=90000), got {text!r}")
    return level, int(steps)


def add_no_progress(parser: argparse.ArgumentParser, help: str = "hide the progress bar") -> None:
    """Add the ``--no-progress`` flag every long-running command has (``args.no_progress``)."""
    parser.add_argument("--no-progress", action="store_true", help=help)
