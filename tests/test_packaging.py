"""What a built wheel holds: the code, the example configs that `--help` points to (package data),
and the console script; the shipped configs are the repository's zoo_configs/, byte for byte."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from sb3_active.configs import config_files
from sb3_active.experiments.cli import main

REPO = Path(__file__).resolve().parent.parent


def test_shipped_configs_equal_zoo_configs():
    zoo = {p.name: p.read_bytes() for p in sorted((REPO / "zoo_configs").glob("*.yml"))}
    shipped = {name: path.read_bytes() for name, path in config_files().items()}
    assert "demo.yml" in shipped
    assert shipped == zoo, "sb3_active/configs/ is out of date: run `make configs`"


def test_configs_command_writes_them_out(tmp_path: Path, capsys):
    assert main(["configs", "--out", str(tmp_path / "cfg")]) == 0
    written = sorted(p.name for p in (tmp_path / "cfg").glob("*.yml"))
    assert written == sorted(config_files())
    (tmp_path / "cfg" / "demo.yml").write_text("mine")
    assert main(["configs", "--out", str(tmp_path / "cfg")]) == 0
    assert (tmp_path / "cfg" / "demo.yml").read_text() == "mine"  # kept without --overwrite
    assert "kept" in capsys.readouterr().out
    from sb3_active.experiments.config import load_configs

    for path in (tmp_path / "cfg").glob("*-medium.yml"):
        assert load_configs(path)


@pytest.mark.timeout(600)
def test_wheel_contains_the_code_the_configs_and_the_script(tmp_path: Path):
    src = tmp_path / "src"  # a clean copy of the tracked tree, so the build leaves the checkout alone
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=REPO, capture_output=True,
                           text=True, check=True).stdout.split()
    for name in files:
        if (REPO / name).is_file() and not name.startswith(("benchmarks/", "tests/")):
            (src / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(REPO / name, src / name)
    out = tmp_path / "wheel"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(out),
                    str(src)], check=True, capture_output=True, timeout=540)
    (wheel,) = out.glob("sb3_active-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    for config in config_files():
        assert f"sb3_active/configs/{config}" in names
    assert "sb3_active/experiments/cli.py" in names and "sb3_active/arguments.py" in names
    entry_points = next(n for n in names if n.endswith("entry_points.txt"))
    assert "sb3-active = sb3_active.experiments.cli:main" in zipfile.ZipFile(wheel).read(entry_points).decode()
    assert not any(n.startswith(("tests/", "benchmarks/", "zoo_configs/")) for n in names)
