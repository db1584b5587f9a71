"""The README's and docs/'s Python examples run, in a tiny setting, so the documentation cannot rot.

Every ```` ```yaml ```` block that is a whole experiment loads through the config validator, and every
```` ```python ```` block of ``README.md`` and ``docs/*.md`` is executed; the blocks of one file run in
order in one fresh Python process (later blocks may use earlier names), in a temporary folder, with this
session's Minari root. An HTML comment on the line before a block steers it:

* ``<!-- docs-test: set k=v k=v -->``: every ``k=<number>`` in the block becomes ``k=v`` (the tiny setting:
  fewer gradient steps, a smaller budget), the code otherwise as printed;
* ``<!-- docs-test: ...; setup: <python> -->``: run ``<python>`` first (e.g. make the local dataset the example
  loads); ``setup:`` comes last;
* ``<!-- docs-test: skip: <reason> -->``: not run (a reason is required: e.g. it downloads from the internet).
"""

from __future__ import annotations

import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
_FENCE = re.compile(r"^```python\n(.*?)^```$", re.MULTILINE | re.DOTALL)
_YAML_FENCE = re.compile(r"^```yaml\n(.*?)^```$", re.MULTILINE | re.DOTALL)
_DIRECTIVE = re.compile(r"<!--\s*docs-test:(.*?)-->\s*$")


@dataclass
class Block:
    page: Path
    line: int
    code: str
    settings: dict[str, str]
    setup: str
    skip: str | None


def blocks(page: Path) -> list[Block]:
    text = page.read_text(encoding="utf-8")
    out = []
    for m in _FENCE.finditer(text):
        line = text.count("\n", 0, m.start()) + 1
        before = text[: m.start()].rstrip("\n").rsplit("\n", 1)[-1]
        settings, setup, skip = {}, "", None
        d = _DIRECTIVE.search(before)
        if d is not None:
            head, _, setup = d.group(1).partition("setup:")  # the setup code (last) may hold semicolons
            setup = setup.strip()
            for part in (p.strip() for p in head.split(";")):
                if part.startswith("skip"):
                    skip = part.partition(":")[2].strip()
                    assert skip, f"{page.name}:{line}: a skipped block must say why (skip: <reason>)"
                elif part.startswith("set "):
                    settings.update(kv.split("=", 1) for kv in part[4:].split())
                elif part:
                    raise AssertionError(f"{page.name}:{line}: unknown docs-test directive {part!r}")
        out.append(Block(page, line, m.group(1), settings, setup, skip))
    return out


def tiny(block: Block) -> str:
    code = block.code
    for key, value in block.settings.items():
        code, n = re.subn(rf"\b{re.escape(key)}\s*=\s*[0-9][0-9_.eE+]*", f"{key}={value}", code)
        assert n, f"{block.page.name}:{block.line}: 'set {key}=' matches nothing in the block"
    return code


def test_every_page_with_code_is_collected_and_skips_say_why():
    found = {p.name: blocks(p) for p in PAGES}
    assert sum(len(b) for b in found.values()) >= 6
    assert found["README.md"] and not any(b.skip for b in found["README.md"])
    assert {"online.md", "offline.md", "selection.md", "data.md"} <= {n for n, b in found.items() if b}
    experiments = {p.name for p in PAGES for m in _YAML_FENCE.finditer(p.read_text(encoding="utf-8"))
                   if "env_id:" in m.group(1)}
    assert {"README.md", "configs.md"} <= experiments  # the YAML examples test_the_whole_experiments_of_a_page_load loads


@pytest.mark.timeout(600)
@pytest.mark.parametrize("page", [p for p in PAGES if any(not b.skip for b in blocks(p))], ids=lambda p: p.name)
def test_the_examples_of_a_page_run(page: Path, tmp_path: Path):
    parts = []
    for block in blocks(page):
        if block.skip:
            continue
        if block.setup:
            parts.append(block.setup)
        parts.append(f"# --- {page.name}, line {block.line}\n" + tiny(block))
    script = tmp_path / f"{page.stem}_examples.py"
    script.write_text("\n\n".join(parts) + "\n", encoding="utf-8")
    proc = subprocess.run([sys.executable, str(script)], check=False, cwd=tmp_path, capture_output=True, text=True, timeout=590)
    assert proc.returncode == 0, f"{page.name}'s examples failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_the_whole_experiments_of_a_page_load(page: Path, tmp_path: Path, monkeypatch):
    """Every YAML block that is a whole experiment (it names an ``env_id``) loads and passes validation."""
    from sb3_active.experiments.config import load_config

    monkeypatch.setenv("SB3ACTIVE_BEHAVIOR_DIR", str(tmp_path))
    for k, text in enumerate(m.group(1) for m in _YAML_FENCE.finditer(page.read_text(encoding="utf-8"))):
        if "env_id:" not in text:
            continue
        path = tmp_path / f"{page.stem}_{k}.yml"
        path.write_text(text, encoding="utf-8")
        config = load_config(path)
        assert config.candidates and config.n_iterations >= 1


def test_every_name_the_documentation_imports_from_the_package_top_is_exported():
    """``from sb3_active import X`` in any page (skipped blocks included) names an ``X`` of ``sb3_active.__all__``
    that resolves: the top-level API the documentation teaches is the one the package exports."""
    import ast

    import sb3_active

    imported: dict[str, str] = {}
    for page in PAGES:
        for block in blocks(page):
            for node in ast.walk(ast.parse(block.code)):
                if isinstance(node, ast.ImportFrom) and node.module == "sb3_active":
                    for alias in node.names:
                        imported.setdefault(alias.name, f"{page.name}:{block.line}")
    assert {"ActiveO2O", "RuleSpec"} <= set(imported)  # the README's and docs/selection.md's examples
    missing = {name: where for name, where in imported.items() if name not in sb3_active.__all__}
    assert not missing, f"imported from sb3_active but not in its __all__: {missing}"
    for name in imported:
        assert getattr(sb3_active, name) is not None
