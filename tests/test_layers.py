"""DESIGN.md's layering: imports only point down (the import-linter contracts in pyproject.toml, with no
exemption: the composition root `rigctl` is the top layer), runtime code never imports `sim`, there is no import
loop, and `rig --help` loads none of the heavy modules."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("rigctl", "pipeline", "calibrate", "capture", "sim", "rig")
ALLOWED = {
    "rig": set(),
    "sim": {"rig"},
    "capture": {"rig"},
    "calibrate": {"rig", "capture"},
    "pipeline": {"rig", "capture", "calibrate"},
    "rigctl": {"rig", "sim", "capture", "calibrate", "pipeline"},
}


def test_import_linter_contracts_are_kept() -> None:
    lint = Path(sys.executable).with_name("lint-imports")
    result = subprocess.run(
        [str(lint), "--no-cache"], cwd=ROOT, capture_output=True, text=True, timeout=120, check=False
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert "2 kept, 0 broken" in result.stdout


def imports_of(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module))
    return found


def test_every_import_points_down_with_no_exemption() -> None:
    """The same rule read from the source (every `import`, at any depth, TYPE_CHECKING ones included), so that a
    misconfigured contract cannot hide a violation."""
    violations, files = [], 0
    for package, allowed in ALLOWED.items():
        for path in sorted((ROOT / package).rglob("*.py")):
            files += 1
            for line, name in imports_of(path):
                top = name.split(".")[0]
                if top in ALLOWED and top != package and top not in allowed:
                    violations.append(f"{path.relative_to(ROOT)}:{line} imports {name}")
    assert files > 100
    assert violations == []


def test_no_import_loop() -> None:
    import grimp

    graph = grimp.build_graph(*PACKAGES, cache_dir=None)
    loops = sorted(
        f"{module} -> {imported}"
        for module in graph.modules
        for imported in graph.find_modules_directly_imported_by(module)
        if graph.find_shortest_chain(importer=imported, imported=module)
    )
    assert loops == []


def test_runtime_modules_do_not_load_sim() -> None:
    code = (
        "import sys, capture.runner, capture.store, capture.catalog, capture.plans, rig.geometry, rig.config, "
        "rig.protocols; print(sorted(m for m in sys.modules if m == 'sim' or m.startswith('sim.')))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_cli_help_does_not_load_heavy_modules() -> None:
    heavy = "('cv2', 'embreex', 'sim', 'capture', 'scipy', 'pipeline', 'calibrate')"
    code = f"import sys, rigctl.main; print(sorted(m for m in {heavy} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
