"""The import layering of STYLE.md, checked on the source (no import at test time)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN_IN_CORE = {"threading", "socket", "asyncio", "textual", "pymavlink", "cflib", "mcap"}


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize(
    "path", sorted((ROOT / "groundstation" / "control").glob("*.py")), ids=lambda p: p.name
)
def test_control_core_imports_no_io_or_ui(path: Path) -> None:
    assert not (_imports(path) & FORBIDDEN_IN_CORE)


@pytest.mark.parametrize("path", sorted((ROOT / "sim").glob("*.py")), ids=lambda p: p.name)
def test_sim_imports_no_ui_or_log(path: Path) -> None:
    assert not (_imports(path) & {"textual", "mcap", "matplotlib"})


def test_only_the_log_module_imports_mcap() -> None:
    users = {
        p.relative_to(ROOT).as_posix()
        for p in (ROOT / "groundstation").rglob("*.py")
        if "mcap" in _imports(p)
    }
    assert users == {"groundstation/log/mcap_log.py"}
