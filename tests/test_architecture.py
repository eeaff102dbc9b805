"""The layering of docs/architecture.md, checked on the source: who may import whom at module level."""

from __future__ import annotations

import ast
from pathlib import Path

from .conftest import ROOT

CORE = ROOT / "dcc_core"
# Package -> the dcc_core packages its modules may import at module level (itself always).
ALLOWED = {
    "world": set(),
    "data": {"world"},
    "planning": {"world"},
    "policy": {"world"},
    "episode": {"world", "data", "planning"},
    "render": {"world", "data"},
    "evaluate": {"world", "data", "planning", "policy", "episode"},
    "pogema": {"world", "data", "planning", "policy", "episode", "evaluate"},
    "train": {"world", "data", "planning", "policy", "episode", "evaluate"},
}
ROS = ("rclpy", "dcc_ros", "dcc_msgs", "rosidl", "geometry_msgs", "nav_msgs", "std_msgs")


def package_of(path: Path) -> str:
    rel = path.relative_to(CORE)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def imported(tree: ast.AST, top_level: bool) -> list[str]:
    nodes = tree.body if top_level else list(ast.walk(tree))
    names = []
    for node in nodes:
        if isinstance(node, ast.Import):
            names += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names += [node.module] if node.module != "dcc_core" else [f"dcc_core.{a.name}" for a in node.names]
    return names


def core_modules() -> list[Path]:
    return [p for p in CORE.rglob("*.py") if p.name != "__init__.py" or p.parent != CORE]


def test_dcc_core_never_imports_ros() -> None:
    offenders = [(str(p.relative_to(ROOT)), name) for p in core_modules()
                 for name in imported(ast.parse(p.read_text()), top_level=False) if name.split(".")[0] in ROS]
    assert not offenders


def test_each_package_imports_only_the_layers_below_it() -> None:
    offenders = []
    for path in core_modules():
        package = package_of(path)
        for name in imported(ast.parse(path.read_text()), top_level=True):
            parts = name.split(".")
            if parts[0] != "dcc_core" or len(parts) < 2:
                continue
            if parts[1] != package and parts[1] not in ALLOWED.get(package, set()):
                offenders.append((str(path.relative_to(ROOT)), name))
    assert not offenders


def test_every_package_has_a_rule() -> None:
    assert {package_of(p) for p in core_modules()} <= set(ALLOWED), "a new package needs its line in ALLOWED"


def test_ros_nodes_never_import_training() -> None:
    offenders = [(str(p.relative_to(ROOT)), name) for p in (ROOT / "dcc_ros" / "dcc_ros").rglob("*.py")
                 for name in imported(ast.parse(p.read_text()), top_level=False) if name.startswith("dcc_core.train")]
    assert not offenders
