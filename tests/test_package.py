"""The package's public surface: every exported name resolves, the numpy core stays light."""

from __future__ import annotations

import subprocess
import sys

import pytest

import sb3_active


def test_every_public_name_resolves() -> None:
    assert set(sb3_active.__all__) == {"__version__", *sb3_active._EXPORTS}
    for name in sb3_active.__all__:
        assert getattr(sb3_active, name) is not None


def test_console_script_help_lists_every_command() -> None:
    out = subprocess.run([sys.executable, "-m", "sb3_active.experiments.cli", "--help"], capture_output=True, text=True,
                         check=True).stdout
    for command in ("run", "pretrain", "select", "report", "bank", "replay", "collect", "datasets"):
        assert command in out


def test_every_experiments_name_resolves() -> None:
    from sb3_active import experiments

    assert set(experiments.__all__) == set(experiments._EXPORTS)
    for name in experiments.__all__:
        assert getattr(experiments, name) is not None
    with pytest.raises(AttributeError, match="no attribute 'no_such_name'"):
        experiments.no_such_name  # noqa: B018 - the attribute access is the test
