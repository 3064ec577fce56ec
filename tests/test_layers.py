"""DESIGN.md's layering: imports only point down, and runtime code never imports `sim` (only the CLI does)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ALLOWED = {
    "rig": set(),
    "sim": {"rig"},
    "capture": {"rig"},
    "calibrate": {"rig", "capture"},
    "pipeline": {"rig", "capture", "calibrate"},
}


def imports_of(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module))
    return found


def test_imports_only_point_down() -> None:
    violations, files = [], 0
    for package, allowed in ALLOWED.items():
        for path in sorted((ROOT / package).rglob("*.py")):
            relative = path.relative_to(ROOT)
            if relative.parts[:2] == ("rig", "cli"):
                continue  # the composition root may import everything
            files += 1
            for line, name in imports_of(path):
                top = name.split(".")[0]
                if top in ALLOWED and top != package and top not in allowed:
                    violations.append(f"{relative}:{line} imports {name}")
    assert files > 20
    assert violations == []


def test_runtime_modules_do_not_load_sim() -> None:
    code = (
        "import sys, capture.runner, capture.store, capture.catalog, capture.plans, rig.geometry, rig.config, "
        "rig.protocols; print(sorted(m for m in sys.modules if m == 'sim' or m.startswith('sim.')))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_cli_help_does_not_load_heavy_modules() -> None:
    heavy = "('cv2', 'embreex', 'sim', 'capture', 'scipy')"
    code = f"import sys, rig.cli; print(sorted(m for m in {heavy} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
