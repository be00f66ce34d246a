"""Imports point one way (docs/architecture.md): a test, so the arrows stay true."""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "tactile_studio"

# package -> the sibling packages it may import (errors.py, fileio.py, imageio.py, tasks.py, provenance.py and
# wording.py are leaves anyone may import)
ALLOWED = {
    "rig": set(),
    "data": {"rig"},
    "model": {"data"},  # only train.py / evaluate.py read data; the networks are torch-only (below)
    "control": {"model", "rig"},
    "bench": {"control", "model", "data", "rig"},
    "studio": {"bench", "control", "model", "data", "rig"},
    "commands": {"studio", "bench", "control", "model", "data", "rig"},
}


LEAVES = ("errors", "fileio", "imageio", "tasks", "provenance", "wording")


def imported_packages(path: Path) -> set[str]:
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module:
            names = [node.module]
        for name in names:
            parts = name.split(".")
            if parts[0] == "tactile_studio" and len(parts) > 1:
                found.add(parts[1])
    return found


def test_imports_point_one_way():
    bad = []
    for package, allowed in ALLOWED.items():
        folder = PACKAGE / package
        if not folder.exists():
            continue
        for path in folder.rglob("*.py"):
            for target in imported_packages(path) - allowed - {package, *LEAVES, "__init__"}:
                if target in ALLOWED:
                    bad.append(f"{path.relative_to(PACKAGE)} imports tactile_studio.{target}")
    assert not bad, "\n".join(bad)


def test_the_leaves_import_only_leaves():
    for name in LEAVES:
        found = imported_packages(PACKAGE / f"{name}.py") - {name}
        assert found <= set(LEAVES), f"{name}.py is a leaf: it imports tactile_studio.{sorted(found)}"


def test_the_networks_import_torch_and_nothing_else_of_ours():
    for name in ("predictor.py", "layers.py"):
        path = PACKAGE / "model" / name
        if path.exists():
            assert imported_packages(path) <= {"model"}, f"model/{name} must stay torch-only"


def test_no_ui_in_drivers_and_jobs():
    offenders = []
    for package in ("rig", "data", "model", "control"):
        for path in (PACKAGE / package).rglob("*.py") if (PACKAGE / package).exists() else []:
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in ("print", "input"):
                    offenders.append(f"{path.relative_to(PACKAGE)}:{node.lineno} calls {node.func.id}()")
    assert not offenders, "\n".join(offenders)
