"""The import direction of architecture.md, checked on the source: planner ← comms ←
replay ← agent ← agent/cli, and agent's runtime never imports plots, the simulator or
the command line."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent

# package (a folder, relative to the repository) -> module prefixes it may not import
FORBIDDEN: dict[str, tuple[str, ...]] = {
    "planner": ("comms", "replay", "agent", "zenoh", "mavsdk", "pymavlink", "mcap",
                "matplotlib", "socket", "asyncio", "time"),
    "comms": ("replay", "agent", "mavsdk", "pymavlink"),
    "replay": ("agent",),
    "agent": ("agent.cli", "replay.sim", "replay.plots", "replay.mission_plot", "matplotlib"),
}


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def _files(package: str) -> list[Path]:
    files = sorted((REPO / package).rglob("*.py"))
    if package == "agent":  # agent/cli/ is the one part of agent/ that may
        files = [f for f in files if "cli" not in f.relative_to(REPO / "agent").parts[:1]]
    return files


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_no_import_runs_back_up(package: str) -> None:
    bad = []
    for f in _files(package):
        for name in _imports(f):
            if any(name == p or name.startswith(p + ".") for p in FORBIDDEN[package]):
                bad.append(f"{f.relative_to(REPO)} imports {name}")
    assert _files(package), package
    assert bad == []


def test_the_check_sees_a_forbidden_import(tmp_path: Path) -> None:
    f = tmp_path / "m.py"
    f.write_text("import os\nfrom agent.cli.main import main\n")
    assert "agent.cli.main" in _imports(f)
